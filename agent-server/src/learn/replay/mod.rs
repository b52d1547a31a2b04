//! Episodic replay: whole episodes, frames kept as uint8, oldest evicted first;
//! fixed-length windows sampled uniformly over every valid start.
mod batch;
mod episode;
mod frames;
pub mod log;
pub mod stacks;
pub mod writer;

use std::collections::VecDeque;
use std::sync::Arc;

pub use batch::{assemble, Batch};
pub use episode::{Carried, Episode, EpisodeBuilder};
pub use frames::Frames;

use crate::rng::Rng;

#[derive(Debug)]
pub struct Replay {
    episodes: VecDeque<Arc<Episode>>,
    capacity_steps: u64,
    steps: u64,
    bytes: u64,
    added: u64,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::{ActionSpace, EnvSpec, ObsSpec};
    use tch::Device;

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
            carried: None,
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
