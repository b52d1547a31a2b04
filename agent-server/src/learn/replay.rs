//! Episodic replay: whole episodes, frames kept as uint8, oldest evicted first;
//! fixed-length windows sampled uniformly over every valid start.
use std::collections::VecDeque;
use std::sync::Arc;

use tch::{Device, Tensor};

use crate::spec::{EnvSpec, ObsSpec};

/// Observations of one episode, flat and row-major.
#[derive(Debug, Clone, PartialEq)]
pub enum Frames {
    U8(Vec<u8>),
    F32(Vec<f32>),
}

impl Frames {
    pub fn empty_for(obs: &ObsSpec) -> Self {
        match obs {
            ObsSpec::Pixels { .. } => Frames::U8(Vec::new()),
            ObsSpec::Vector { .. } => Frames::F32(Vec::new()),
        }
    }

    /// Appends `other` (of the same kind) to `self`.
    pub fn extend(&mut self, other: &Frames) {
        match (self, other) {
            (Frames::U8(a), Frames::U8(b)) => a.extend_from_slice(b),
            (Frames::F32(a), Frames::F32(b)) => a.extend_from_slice(b),
            _ => unreachable!("frames of one episode share a dtype"),
        }
    }

    pub fn bytes(&self) -> usize {
        match self {
            Frames::U8(v) => v.len(),
            Frames::F32(v) => v.len() * 4,
        }
    }

    /// Values held (bytes or floats).
    pub fn len(&self) -> usize {
        match self {
            Frames::U8(v) => v.len(),
            Frames::F32(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn truncate(&mut self, values: usize) {
        match self {
            Frames::U8(v) => v.truncate(values),
            Frames::F32(v) => v.truncate(values),
        }
    }

    fn shrink_to_fit(&mut self) {
        match self {
            Frames::U8(v) => v.shrink_to_fit(),
            Frames::F32(v) => v.shrink_to_fit(),
        }
    }
}

/// One finished episode: `len` transitions and `len + 1` observations.
/// Step t holds `o_t`, the action `a_t` chosen at it, the transition input `u_t`
/// (δa_t for the continuous residual variants) and the reward `r_t` that followed.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub obs: Frames,
    pub actions: Vec<f32>,
    pub inputs: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: bool,
    pub truncated: bool,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn bytes(&self) -> usize {
        self.obs.bytes() + 4 * (self.actions.len() + self.inputs.len() + self.rewards.len())
    }
}

/// An episode in progress, as the acting engine collects it step by step.
#[derive(Debug)]
pub struct EpisodeBuilder {
    obs: Frames,
    actions: Vec<f32>,
    inputs: Vec<f32>,
    rewards: Vec<f32>,
    /// Observations pushed (one per Act).
    steps: usize,
}

impl EpisodeBuilder {
    pub fn new(obs: &ObsSpec) -> Self {
        EpisodeBuilder { obs: Frames::empty_for(obs), actions: vec![], inputs: vec![], rewards: vec![], steps: 0 }
    }

    /// `o_t` and what was chosen at it.
    pub fn push_step(&mut self, obs: &Frames, action: &[f32], input: &[f32]) {
        self.obs.extend(obs);
        self.actions.extend_from_slice(action);
        self.inputs.extend_from_slice(input);
        self.steps += 1;
    }

    /// The reward that followed the last step.
    pub fn push_reward(&mut self, reward: f32) {
        self.rewards.push(reward);
    }

    /// Complete transitions so far.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Appends the last observation `o_T` and stores nothing more.
    pub fn finish(mut self, final_obs: Frames, terminated: bool, truncated: bool) -> Episode {
        self.obs.extend(&final_obs);
        self.seal(terminated, truncated)
    }

    /// An episode cut short (its client closed the session or vanished), as its complete
    /// transitions, truncated; `None` without one. After an Act the action has no
    /// outcome yet, so it goes; after an Observe the next observation never came, so
    /// the last transition goes.
    pub fn into_partial(mut self) -> Option<Episode> {
        let (steps, r) = (self.steps, self.rewards.len());
        let keep = if steps > r { r } else { r.saturating_sub(1) };
        if keep == 0 {
            return None;
        }
        let per_step = |n: usize| n / steps;
        let (a, u, o) = (per_step(self.actions.len()), per_step(self.inputs.len()), per_step(self.obs.len()));
        self.actions.truncate(keep * a);
        self.inputs.truncate(keep * u);
        self.rewards.truncate(keep);
        self.obs.truncate((keep + 1) * o);
        Some(self.seal(false, true))
    }

    /// The buffers grew by doubling; shrinking them keeps replay at its nominal bytes
    /// per step instead of up to twice that.
    fn seal(mut self, terminated: bool, truncated: bool) -> Episode {
        self.obs.shrink_to_fit();
        for v in [&mut self.actions, &mut self.inputs, &mut self.rewards] {
            v.shrink_to_fit();
        }
        Episode {
            obs: self.obs,
            actions: self.actions,
            inputs: self.inputs,
            rewards: self.rewards,
            terminated,
            truncated,
        }
    }
}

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

#[derive(Debug)]
pub struct Replay {
    episodes: VecDeque<Arc<Episode>>,
    capacity_steps: u64,
    steps: u64,
    bytes: u64,
    added: u64,
}

/// Small, seedable PRNG (SplitMix64) so that sampling is reproducible per seed.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// Resumes a generator at a state `state()` returned.
    pub fn from_state(state: u64) -> Self {
        Rng(state)
    }

    pub fn state(&self) -> u64 {
        self.0
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0).
    pub fn below(&mut self, n: u64) -> u64 {
        ((self.next_u64() as u128 * n as u128) >> 64) as u64
    }
}

impl Replay {
    pub fn new(capacity_steps: u64) -> Self {
        Replay { episodes: VecDeque::new(), capacity_steps, steps: 0, bytes: 0, added: 0 }
    }

    pub fn add(&mut self, episode: Episode) {
        self.steps += episode.len() as u64;
        self.bytes += episode.bytes() as u64;
        self.added += 1;
        self.episodes.push_back(Arc::new(episode));
        while self.steps > self.capacity_steps && self.episodes.len() > 1 {
            let old = self.episodes.pop_front().expect("non-empty");
            self.steps -= old.len() as u64;
            self.bytes -= old.bytes() as u64;
        }
    }

    /// Transitions held now.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Episodes ever added, evicted ones included.
    pub fn episodes_added(&self) -> u64 {
        self.added
    }

    pub fn iter(&self) -> impl Iterator<Item = &Arc<Episode>> {
        self.episodes.iter()
    }

    /// Windows of `len` observations one episode can give.
    fn windows(ep: &Episode, len: usize) -> u64 {
        (ep.len() + 1).saturating_sub(len - 1) as u64
    }

    /// Picks `batch` windows uniformly over all valid starts; `None` while no
    /// episode is long enough. The lock is held only while this picks episodes.
    pub fn pick(&self, batch: usize, len: usize, rng: &mut Rng) -> Option<Vec<(Arc<Episode>, usize)>> {
        let total: u64 = self.episodes.iter().map(|e| Self::windows(e, len)).sum();
        if total == 0 {
            return None;
        }
        let picks = (0..batch)
            .map(|_| {
                let mut k = rng.below(total);
                for ep in &self.episodes {
                    let w = Self::windows(ep, len);
                    if k < w {
                        return (ep.clone(), k as usize);
                    }
                    k -= w;
                }
                unreachable!("k < total")
            })
            .collect();
        Some(picks)
    }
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
        // Frames start-1 ..= start+len-1, the one before an episode's start repeated.
        for t in (*start as isize - 1)..(*start + len) as isize {
            let t = t.max(0) as usize;
            match (&mut frames, &ep.obs) {
                (Frames::U8(dst), Frames::U8(src)) => dst.extend_from_slice(&src[t * n..(t + 1) * n]),
                (Frames::F32(dst), Frames::F32(src)) => dst.extend_from_slice(&src[t * n..(t + 1) * n]),
                _ => unreachable!("replay holds the spec's dtype"),
            }
        }
        for t in *start..start + len {
            let row = |v: &[f32], i: usize, w: usize| v[i * w..(i + 1) * w].to_vec();
            if t == 0 {
                prev_input.extend_from_slice(&zeros_u);
                prev_action.extend_from_slice(&zeros_a);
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
            is_first.push(if t == 0 { 1f32 } else { 0f32 });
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::ActionSpace;

    fn spec() -> EnvSpec {
        EnvSpec { obs: ObsSpec::Vector { dim: 2 }, action: ActionSpace::Box { low: vec![-1.0], high: vec![1.0] } }
    }

    /// An episode of `len` steps whose observation at t is [t, -t] and a_t = u_t = t/100.
    fn episode(len: usize, terminated: bool) -> Episode {
        Episode {
            obs: Frames::F32((0..=len).flat_map(|t| [t as f32, -(t as f32)]).collect()),
            actions: (0..len).map(|t| t as f32 / 100.0).collect(),
            inputs: (0..len).map(|t| t as f32 / 100.0).collect(),
            rewards: (0..len).map(|t| t as f32).collect(),
            terminated,
            truncated: !terminated,
        }
    }

    /// Steps 0..n pushed as the engine does (obs [t, -t], a_t = u_t = t/100, r_t = t),
    /// with `rewards` of them answered.
    fn builder(n: usize, rewards: usize) -> EpisodeBuilder {
        let mut b = EpisodeBuilder::new(&ObsSpec::Vector { dim: 2 });
        for t in 0..n {
            b.push_step(&Frames::F32(vec![t as f32, -(t as f32)]), &[t as f32 / 100.0], &[t as f32 / 100.0]);
            if t < rewards {
                b.push_reward(t as f32);
            }
        }
        b
    }

    #[test]
    fn a_finished_builder_is_the_episode() {
        let b = builder(5, 5);
        assert_eq!(b.len(), 5);
        assert_eq!(b.finish(Frames::F32(vec![5.0, -5.0]), true, false), episode(5, true));
    }

    #[test]
    fn a_partial_episode_keeps_its_complete_transitions() {
        // After an Act (5 observations, 4 rewards): the unanswered action goes.
        assert_eq!(builder(5, 4).into_partial(), Some(episode(4, false)));
        // After an Observe (5 observations, 5 rewards): o_5 never came, so step 4 goes.
        assert_eq!(builder(5, 5).into_partial(), Some(episode(4, false)));
        // Nothing complete to keep.
        assert_eq!(builder(1, 1).into_partial(), None);
        assert_eq!(builder(1, 0).into_partial(), None);
        assert_eq!(builder(0, 0).into_partial(), None);
    }

    #[test]
    fn evicts_oldest_beyond_capacity() {
        let mut r = Replay::new(10);
        r.add(episode(6, true));
        r.add(episode(6, true));
        assert_eq!((r.episodes(), r.steps(), r.episodes_added()), (1, 6, 2));
    }

    #[test]
    fn windows_line_up_observations_with_their_inputs() {
        let mut r = Replay::new(100);
        r.add(episode(3, true));
        let mut rng = Rng::new(0);
        // 4 observations, windows of 3: starts 0 and 1.
        let mut starts = std::collections::BTreeSet::new();
        for _ in 0..50 {
            for (_, s) in r.pick(1, 3, &mut rng).unwrap() {
                starts.insert(s);
            }
        }
        assert_eq!(starts.into_iter().collect::<Vec<_>>(), vec![0, 1]);

        let ep = Arc::new(episode(3, true));
        let b = assemble(&[(ep, 1)], 3, &spec(), Device::Cpu);
        let obs: Vec<f32> = b.obs.select(2, 0).view([-1]).try_into().unwrap();
        let prev: Vec<f32> = b.prev_obs.select(2, 0).view([-1]).try_into().unwrap();
        assert_eq!(obs, vec![1.0, 2.0, 3.0]);
        assert_eq!(prev, vec![0.0, 1.0, 2.0]);
        let prev_input: Vec<f32> = b.prev_input.view([-1]).try_into().unwrap();
        assert_eq!(prev_input, vec![0.0, 0.01, 0.02]);
        let valid: Vec<f32> = b.valid.view([-1]).try_into().unwrap();
        assert_eq!(valid, vec![1.0, 1.0, 0.0]);
        let cont: Vec<f32> = b.cont.view([-1]).try_into().unwrap();
        assert_eq!(cont, vec![1.0, 1.0, 0.0]);

        let first = assemble(&[(Arc::new(episode(3, false)), 0)], 4, &spec(), Device::Cpu);
        let prev: Vec<f32> = first.prev_obs.select(2, 0).view([-1]).try_into().unwrap();
        assert_eq!(prev, vec![0.0, 0.0, 1.0, 2.0]);
        let is_first: Vec<f32> = first.is_first.view([-1]).try_into().unwrap();
        assert_eq!(is_first, vec![1.0, 0.0, 0.0, 0.0]);
        // A truncated episode's last observation still continues: the value bootstraps.
        let cont: Vec<f32> = first.cont.view([-1]).try_into().unwrap();
        assert_eq!(cont, vec![1.0; 4]);
    }

    #[test]
    fn too_short_episodes_give_no_window() {
        let mut r = Replay::new(100);
        r.add(episode(2, true));
        assert!(r.pick(4, 5, &mut Rng::new(1)).is_none());
    }
}
