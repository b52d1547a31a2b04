//! Transition batches for the model-free plug-in agents: uniform transitions `t` of the
//! episodic store (picked as windows of two observations), each with the frames its
//! stacks need. Replay keeps single uint8 frames; stacks are built here, with an
//! episode's first frame repeated before its start, as a frame-stack wrapper fills them
//! at reset (acting does the same).
use std::sync::Arc;

use tch::{Device, Tensor};

use super::{Carried, Episode, Frames};
use crate::spec::ObsSpec;

/// `k` stacked frames: frames `t−k ..= t+1` of each transition, [B, k+2, H, W, C] uint8,
/// so that the stacks at `t−1`, `t` and `t+1` are `frames[:, 0..k]`, `[1..k+1]` and
/// `[2..k+2]`.
#[derive(Debug)]
pub struct Transitions {
    pub frames: Tensor,
    pub prev_action: Tensor, // a_{t-1} [B, A], zero at an episode's first step
    pub action: Tensor,      // a_t [B, A]
    pub input: Tensor,       // u_t [B, U]: δa_t with residual actions, else a_t
    pub reward: Tensor,      // r_t [B]
    pub not_done: Tensor,    // 0 where o_{t+1} is terminal [B]
}

/// `picks` are (episode, t) with t < the episode's length.
pub fn transitions(picks: &[(Arc<Episode>, usize)], k: usize, obs: &ObsSpec, device: Device) -> Transitions {
    let ObsSpec::Pixels { height, width, channels } = *obs else {
        panic!("frame stacks are of pixel observations");
    };
    let n = (height * width * channels) as usize;
    let b = picks.len();
    let a = picks.first().map(|(ep, _)| ep.actions.len() / ep.len().max(1)).unwrap_or(1);
    let u = picks.first().map(|(ep, _)| ep.inputs.len() / ep.len().max(1)).unwrap_or(a);
    let mut frames = Vec::with_capacity(b * (k + 2) * n);
    let (mut prev_action, mut action, mut input) =
        (Vec::with_capacity(b * a), Vec::with_capacity(b * a), Vec::with_capacity(b * u));
    let (mut reward, mut not_done) = (Vec::with_capacity(b), Vec::with_capacity(b));
    for (ep, t) in picks {
        let t = *t;
        let Frames::U8(src) = &ep.obs else { panic!("pixel episodes hold uint8 frames") };
        // Before a chunk's first frame come the frames acting carried (the earliest of
        // them repeated, where it carried fewer); before an episode's, its first frame.
        let before = match &ep.carried {
            Some(c @ Carried { obs: Frames::U8(v), .. }) if c.frames(n) > 0 => Some((v, c.frames(n))),
            _ => None,
        };
        for j in 0..k + 2 {
            let i = t as isize + j as isize - k as isize;
            let frame = match (i, before) {
                (i, _) if i >= 0 => &src[i as usize * n..(i as usize + 1) * n],
                (i, Some((v, m))) => {
                    let c = (m as isize + i).max(0) as usize;
                    &v[c * n..(c + 1) * n]
                }
                (_, None) => &src[..n],
            };
            frames.extend_from_slice(frame);
        }
        match (t, &ep.carried) {
            (0, Some(c)) => prev_action.extend_from_slice(&c.action),
            (0, None) => prev_action.extend(std::iter::repeat_n(0f32, a)),
            _ => prev_action.extend_from_slice(&ep.actions[(t - 1) * a..t * a]),
        }
        action.extend_from_slice(&ep.actions[t * a..(t + 1) * a]);
        input.extend_from_slice(&ep.inputs[t * u..(t + 1) * u]);
        reward.push(ep.rewards[t]);
        not_done.push(if t + 1 == ep.len() && ep.terminated { 0f32 } else { 1f32 });
    }
    let (bl, kl) = (b as i64, k as i64 + 2);
    let mat = |v: Vec<f32>, w: usize| Tensor::from_slice(&v).view([bl, w as i64]).to_device(device);
    Transitions {
        frames: Tensor::from_slice(&frames).view([bl, kl, height, width, channels]).to_device(device),
        prev_action: mat(prev_action, a),
        action: mat(action, a),
        input: mat(input, u),
        reward: Tensor::from_slice(&reward).to_device(device),
        not_done: Tensor::from_slice(&not_done).to_device(device),
    }
}

/// Frames `from..from+k` of each row as one stack, channels last: [B, H, W, C·k].
pub fn stack(frames: &Tensor, from: i64, k: i64) -> Tensor {
    let s = frames.size();
    frames.narrow(1, from, k).permute([0, 2, 3, 1, 4]).reshape([s[0], s[2], s[3], k * s[4]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    /// An episode of `len` steps whose frame t is 1x1x1 of value t; a_t = u_t = t/10, r_t = t.
    fn episode(len: usize, terminated: bool) -> Arc<Episode> {
        Arc::new(Episode {
            obs: Frames::U8((0..=len as u8).collect()),
            actions: (0..len).map(|t| t as f32 / 10.0).collect(),
            inputs: (0..len).map(|t| t as f32 / 10.0).collect(),
            rewards: (0..len).map(|t| t as f32).collect(),
            terminated,
            truncated: !terminated,
            carried: None,
        })
    }

    fn values(t: &Tensor) -> Vec<i64> {
        t.to_kind(Kind::Int64).view([-1]).try_into().unwrap()
    }

    #[test]
    fn stacks_repeat_the_first_frame_and_line_up_with_actions() {
        let obs = ObsSpec::Pixels { height: 1, width: 1, channels: 1 };
        let ep = episode(5, true);
        let b = transitions(&[(ep.clone(), 0), (ep.clone(), 3), (ep, 4)], 3, &obs, Device::Cpu);
        assert_eq!(b.frames.size(), vec![3, 5, 1, 1, 1]);
        // t = 0: stacks at t-1, t and t+1 are [0 0 0], [0 0 0], [0 0 1].
        assert_eq!(values(&stack(&b.frames, 0, 3).get(0)), vec![0, 0, 0]);
        assert_eq!(values(&stack(&b.frames, 1, 3).get(0)), vec![0, 0, 0]);
        assert_eq!(values(&stack(&b.frames, 2, 3).get(0)), vec![0, 0, 1]);
        // t = 3: [0 1 2], [1 2 3], [2 3 4].
        assert_eq!(values(&stack(&b.frames, 1, 3).get(1)), vec![1, 2, 3]);
        assert_eq!(values(&stack(&b.frames, 2, 3).get(1)), vec![2, 3, 4]);
        let prev: Vec<f32> = b.prev_action.view([-1]).try_into().unwrap();
        let act: Vec<f32> = b.action.view([-1]).try_into().unwrap();
        assert_eq!((prev, act), (vec![0.0, 0.2, 0.3], vec![0.0, 0.3, 0.4]));
        // Only the last transition of a terminated episode ends in a terminal state.
        let not_done: Vec<f32> = b.not_done.try_into().unwrap();
        assert_eq!(not_done, vec![1.0, 1.0, 0.0]);
        let truncated = transitions(&[(episode(5, false), 4)], 3, &obs, Device::Cpu);
        assert_eq!(Vec::<f32>::try_from(truncated.not_done).unwrap(), vec![1.0]);
    }
}
