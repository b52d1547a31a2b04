//! Episode recording: each training session's episode, step by step, and where finished
//! episodes go. An episode that never ends is stored in chunks of
//! `replay.max_episode_steps`, each truncated; the session and its model state go on
//! across a chunk boundary.
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use crate::learn::replay::{Episode, EpisodeBuilder, Frames, Replay};
use crate::spec::{ObsSpec, RawObs};
use crate::stats::Stats;

pub struct Recorder {
    episode: EpisodeBuilder,
    obs: ObsSpec,
    max_steps: usize,
}

impl Recorder {
    pub fn new(obs: &ObsSpec, max_steps: usize) -> Self {
        Recorder { episode: EpisodeBuilder::new(obs), obs: obs.clone(), max_steps }
    }

    /// `o_t` and what was chosen at it. An episode at its maximum length is cut here: the
    /// chunk returned ends in `o_t`, and the next chunk starts at it.
    pub fn step(&mut self, obs: Frames, action: &[f32], input: &[f32]) -> Option<Episode> {
        let chunk = (self.episode.len() >= self.max_steps).then(|| {
            let full = std::mem::replace(&mut self.episode, EpisodeBuilder::new(&self.obs));
            full.finish(obs.clone(), false, true)
        });
        self.episode.push_step(&obs, action, input);
        chunk
    }

    /// The reward that followed the last step.
    pub fn reward(&mut self, reward: f32) {
        self.episode.push_reward(reward);
    }

    /// The episode, ended by `final_obs`; the next one starts empty.
    pub fn finish(&mut self, final_obs: Frames, terminated: bool, truncated: bool) -> Episode {
        let ep = std::mem::replace(&mut self.episode, EpisodeBuilder::new(&self.obs));
        ep.finish(final_obs, terminated, truncated)
    }

    /// What a session that ends mid-episode leaves (see [`EpisodeBuilder::into_partial`]).
    pub fn into_partial(self) -> Option<Episode> {
        self.episode.into_partial()
    }
}

/// An observation's values as replay keeps them.
pub fn frames(obs: RawObs) -> Frames {
    if obs.float.is_empty() {
        Frames::U8(obs.uint8)
    } else {
        Frames::F32(obs.float)
    }
}

/// Where recorded episodes go: the replay store, with the counters `Status` reports.
#[derive(Clone)]
pub struct Store {
    pub replay: Arc<Mutex<Replay>>,
    pub stats: Arc<Stats>,
}

impl Store {
    pub fn add(&self, episode: Episode) {
        let mut replay = self.replay.lock().expect("replay lock");
        replay.add(episode);
        self.stats.episodes_stored.store(replay.episodes_added(), Ordering::SeqCst);
        self.stats.replay_steps.store(replay.steps(), Ordering::SeqCst);
    }

    pub fn count_step(&self) {
        self.stats.steps_ingested.fetch_add(1, Ordering::SeqCst);
    }

    pub fn steps_ingested(&self) -> u64 {
        Stats::get(&self.stats.steps_ingested)
    }

    pub fn count_sessions(&self, open: usize) {
        self.stats.open_sessions.store(open as u32, Ordering::SeqCst);
    }

    pub fn count_reclaimed(&self) {
        self.stats.sessions_reclaimed.fetch_add(1, Ordering::Relaxed);
    }

    pub fn count_pass(&self, sessions: usize) {
        self.stats.act_forward_passes.fetch_add(1, Ordering::Relaxed);
        self.stats.act_items.fetch_add(sessions as u64, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(r: &mut Recorder, t: usize) -> Option<Episode> {
        r.step(Frames::F32(vec![t as f32]), &[0.5], &[0.1])
    }

    #[test]
    fn long_episodes_are_cut_into_truncated_chunks_that_share_a_frame() {
        let mut r = Recorder::new(&ObsSpec::Vector { dim: 1 }, 3);
        let mut chunks = vec![];
        for t in 0..8 {
            chunks.extend(step(&mut r, t));
            r.reward(t as f32);
        }
        let ep = r.finish(Frames::F32(vec![8.0]), true, false);
        // Steps 0-2, 3-5 and 6-7: each chunk ends in the observation the next starts with.
        let obs = |e: &Episode| match &e.obs {
            Frames::F32(v) => v.clone(),
            Frames::U8(_) => unreachable!(),
        };
        assert_eq!(chunks.len(), 2);
        assert_eq!(obs(&chunks[0]), vec![0.0, 1.0, 2.0, 3.0]);
        assert_eq!(obs(&chunks[1]), vec![3.0, 4.0, 5.0, 6.0]);
        assert_eq!(obs(&ep), vec![6.0, 7.0, 8.0]);
        assert!(chunks.iter().all(|c| c.truncated && !c.terminated && c.len() == 3));
        assert_eq!(chunks[1].rewards, vec![3.0, 4.0, 5.0]);
        assert!(ep.terminated && ep.len() == 2);
    }
}
