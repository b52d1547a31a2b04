//! Batch assembly: picked windows of episodes into the tensors a training step reads.
use std::sync::Arc;

use tch::{Device, Tensor};

use super::{Episode, Frames};
use crate::spec::{EnvSpec, ObsSpec};

/// A batch of windows, every tensor [B, L, ...]. Position t of a window holds
/// `o_t`, `o_{t-1}`, the inputs around it and masks for the steps past the episode's end.
#[derive(Debug)]
pub struct Batch {
    pub obs: Tensor,         // raw o_t (uint8 HWC or float)
    pub prev_obs: Tensor,    // raw o_{t-1}; o_0 at an episode's first step
    pub prev_input: Tensor,  // u_{t-1}, zero at the first step
    pub prev_action: Tensor, // a_{t-1}, zero at the first step
    pub input: Tensor,       // u_t, zero at the final observation
    pub action: Tensor,      // a_t, zero at the final observation
    pub reward: Tensor,      // r_t
    pub valid: Tensor,       // 1 where step t has an action (not the final observation)
    pub cont: Tensor,        // 0 where o_t is terminal
    pub is_first: Tensor,    // 1 at an episode's first observation
}

/// Assembles the tensors of a batch from picked windows (outside the replay lock).
pub fn assemble(picks: &[(Arc<Episode>, usize)], len: usize, spec: &EnvSpec, device: Device) -> Batch {
    let b = picks.len();
    let n = spec.obs.numel();
    let a = spec.action.dim() as usize;
    let mut frames = match spec.obs {
        ObsSpec::Pixels { .. } => Frames::U8(Vec::with_capacity(b * (len + 1) * n)),
        ObsSpec::Vector { .. } => Frames::F32(Vec::with_capacity(b * (len + 1) * n)),
    };
    // u_t's width: the action's, or twice it when the transition also sees a_{t-1}.
    let u = picks.first().map(|(ep, _)| ep.inputs.len() / ep.len().max(1)).unwrap_or(a);
    let cap = b * len;
    let (mut prev_input, mut prev_action) = (Vec::with_capacity(cap * u), Vec::with_capacity(cap * a));
    let (mut input, mut action) = (Vec::with_capacity(cap * u), Vec::with_capacity(cap * a));
    let (mut reward, mut valid, mut cont, mut is_first) =
        (Vec::with_capacity(cap), Vec::with_capacity(cap), Vec::with_capacity(cap), Vec::with_capacity(cap));
    let (zeros_a, zeros_u) = (vec![0f32; a], vec![0f32; u]);
    for (ep, start) in picks {
        // Frames start-1 ..= start+len-1. Before an episode's start, the first frame is
        // repeated; before a chunk's, the frame acting carried.
        let before = ep.carried.as_ref().filter(|c| c.frames(n) > 0);
        for t in (*start as isize - 1)..(*start + len) as isize {
            let (src, t) = match (t, before) {
                (-1, Some(c)) => (&c.obs, c.frames(n) - 1),
                (t, _) => (&ep.obs, t.max(0) as usize),
            };
            match (&mut frames, src) {
                (Frames::U8(dst), Frames::U8(src)) => dst.extend_from_slice(&src[t * n..(t + 1) * n]),
                (Frames::F32(dst), Frames::F32(src)) => dst.extend_from_slice(&src[t * n..(t + 1) * n]),
                _ => unreachable!("replay holds the spec's dtype"),
            }
        }
        for t in *start..start + len {
            let row = |v: &[f32], i: usize, w: usize| v[i * w..(i + 1) * w].to_vec();
            if t == 0 {
                match &ep.carried {
                    Some(c) => {
                        prev_input.extend_from_slice(&c.input);
                        prev_action.extend_from_slice(&c.action);
                    }
                    None => {
                        prev_input.extend_from_slice(&zeros_u);
                        prev_action.extend_from_slice(&zeros_a);
                    }
                }
            } else {
                prev_input.extend(row(&ep.inputs, t - 1, u));
                prev_action.extend(row(&ep.actions, t - 1, a));
            }
            if t < ep.len() {
                input.extend(row(&ep.inputs, t, u));
                action.extend(row(&ep.actions, t, a));
                reward.push(ep.rewards[t]);
                valid.push(1f32);
                cont.push(1f32);
            } else {
                input.extend_from_slice(&zeros_u);
                action.extend_from_slice(&zeros_a);
                reward.push(0f32);
                valid.push(0f32);
                cont.push(if ep.terminated { 0f32 } else { 1f32 });
            }
            // A chunk that continues an episode does not begin one.
            is_first.push(if t == 0 && ep.carried.is_none() { 1f32 } else { 0f32 });
        }
    }
    let (bl, l1) = (b as i64, len as i64 + 1);
    let obs_shape: Vec<i64> = spec.obs.shape().iter().map(|&d| d as i64).collect();
    let mut frame_shape = vec![bl, l1];
    frame_shape.extend(&obs_shape);
    let frames = match frames {
        Frames::U8(v) => Tensor::from_slice(&v),
        Frames::F32(v) => Tensor::from_slice(&v),
    }
    .view(frame_shape.as_slice())
    .to_device(device);
    let mat = |v: Vec<f32>, w: usize| Tensor::from_slice(&v).view([bl, len as i64, w as i64]).to_device(device);
    let col = |v: Vec<f32>| Tensor::from_slice(&v).view([bl, len as i64]).to_device(device);
    Batch {
        obs: frames.narrow(1, 1, len as i64),
        prev_obs: frames.narrow(1, 0, len as i64),
        prev_input: mat(prev_input, u),
        prev_action: mat(prev_action, a),
        input: mat(input, u),
        action: mat(action, a),
        reward: col(reward),
        valid: col(valid),
        cont: col(cont),
        is_first: col(is_first),
    }
}
