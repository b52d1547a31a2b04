//! Episode recording: each training session's episode, step by step, and where finished
//! episodes go. An episode that never ends is stored in chunks of
//! `replay.max_episode_steps`, each truncated; the session and its model state go on
//! across a chunk boundary.
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use crate::learn::replay::log::{Record, Steps};
use crate::learn::replay::writer::LogWriter;
use crate::learn::replay::{Carried, Episode, EpisodeBuilder, Frames, Replay};
use crate::spec::{ObsSpec, RawObs};
use crate::stats::{EpisodeRecord, Stats};

pub struct Recorder {
    episode: EpisodeBuilder,
    obs: ObsSpec,
    max_steps: usize,
    /// Observations a chunk carries from the one before it (what the agent looks back).
    carry_frames: usize,
    /// Names the episode's records in the replay log.
    key: u64,
    /// Steps already handed to the log as parts.
    flushed: usize,
}

/// A finished episode (or chunk, or what a closed session left), with what the replay
/// log needs to write its end.
pub struct Finished {
    pub episode: Episode,
    key: u64,
    flushed: usize,
}

/// Keys unique across restarts: a random start per process, counted up.
fn new_key() -> u64 {
    static BASE: OnceLock<u64> = OnceLock::new();
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let base =
        *BASE.get_or_init(|| std::hash::BuildHasher::hash_one(&std::collections::hash_map::RandomState::new(), 0u8));
    base.wrapping_add(NEXT.fetch_add(1, Ordering::Relaxed))
}

impl Recorder {
    pub fn new(obs: &ObsSpec, max_steps: usize, carry_frames: usize) -> Self {
        Recorder {
            episode: EpisodeBuilder::new(obs),
            obs: obs.clone(),
            max_steps,
            carry_frames,
            key: new_key(),
            flushed: 0,
        }
    }

    /// `o_t` and what was chosen at it. An episode at its maximum length is cut here: the
    /// chunk returned ends in `o_t`, and the next chunk starts at it, carrying the
    /// observations, action and input before it (as acting carried them).
    pub fn step(&mut self, obs: Frames, action: &[f32], input: &[f32]) -> Option<Finished> {
        let chunk = (self.episode.len() >= self.max_steps).then(|| {
            let next = self.episode.continued(&self.obs, self.carry_frames);
            self.finish_into(next, obs.clone(), false, true)
        });
        self.episode.push_step(&obs, action, input);
        chunk
    }

    /// The reward that followed the last step.
    pub fn reward(&mut self, reward: f32) {
        self.episode.push_reward(reward);
    }

    /// The steps since the last part, once there are `every` of them; the first part of
    /// a chunk also carries what came before it.
    pub fn part(&mut self, every: usize) -> Option<(u64, Steps, Option<Carried>)> {
        let n = self.episode.len();
        (n - self.flushed >= every).then(|| {
            let steps = self.episode.steps_from(self.flushed);
            let carried = if self.flushed == 0 { self.episode.carried().cloned() } else { None };
            self.flushed = n;
            (self.key, steps, carried)
        })
    }

    /// The episode, ended by `final_obs`; the next one starts empty.
    pub fn finish(&mut self, final_obs: Frames, terminated: bool, truncated: bool) -> Finished {
        self.finish_into(EpisodeBuilder::new(&self.obs), final_obs, terminated, truncated)
    }

    fn finish_into(&mut self, next: EpisodeBuilder, final_obs: Frames, terminated: bool, truncated: bool) -> Finished {
        let ep = std::mem::replace(&mut self.episode, next);
        let done =
            Finished { episode: ep.finish(final_obs, terminated, truncated), key: self.key, flushed: self.flushed };
        (self.key, self.flushed) = (new_key(), 0);
        done
    }

    /// What a session that ends mid-episode leaves (see [`EpisodeBuilder::into_partial`]).
    pub fn into_partial(self) -> Option<Finished> {
        let (key, flushed) = (self.key, self.flushed);
        self.episode.into_partial().map(|episode| Finished { episode, key, flushed })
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

/// Where recorded episodes go: the replay store and, with a checkpoint folder, the
/// replay log on disk; with the counters `Status` reports.
#[derive(Clone)]
pub struct Store {
    pub replay: Arc<Mutex<Replay>>,
    pub stats: Arc<Stats>,
    pub log: Option<Arc<LogWriter>>,
}

impl Store {
    pub fn add(&self, done: Finished) {
        // The end record copies what no part holds: only with a log to write it to.
        if let Some(log) = &self.log {
            let ep = &done.episode;
            log.send(Record::End {
                key: done.key,
                ingested: self.steps_ingested(),
                steps: ep.steps_from(done.flushed),
                len: ep.len() as u32,
                last: ep.last_obs(),
                terminated: ep.terminated,
                truncated: ep.truncated,
                carried: if done.flushed == 0 { ep.carried.clone() } else { None },
            });
        }
        self.stats.note_episode(|| {
            let ep = &done.episode;
            let dim = ep.actions.len().checked_div(ep.len()).unwrap_or(0);
            EpisodeRecord {
                at: self.steps_ingested(),
                ret: ep.rewards.iter().map(|&r| f64::from(r)).sum(),
                len: ep.len(),
                actions: ep.actions.clone(),
                dim,
            }
        });
        let mut replay = self.replay.lock().expect("replay lock");
        replay.add(done.episode);
        self.stats.count_replay(&replay);
    }

    /// An open episode's steps since its last part.
    pub fn add_part(&self, key: u64, steps: Steps, carried: Option<Carried>) {
        if let Some(log) = &self.log {
            log.send(Record::Part { key, ingested: self.steps_ingested(), steps, carried });
        }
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
        r.step(Frames::F32(vec![t as f32]), &[0.5], &[0.1]).map(|f| f.episode)
    }

    #[test]
    fn long_episodes_are_cut_into_truncated_chunks_that_share_a_frame() {
        let mut r = Recorder::new(&ObsSpec::Vector { dim: 1 }, 3, 1);
        let mut chunks = vec![];
        for t in 0..8 {
            chunks.extend(step(&mut r, t));
            r.reward(t as f32);
        }
        let ep = r.finish(Frames::F32(vec![8.0]), true, false).episode;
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

    /// Acting carries a_{t−1}, u_{t−1} and o_{t−1} across a chunk boundary; replay must
    /// give the next chunk's first step the same, not an episode start's zeros.
    #[test]
    fn a_chunk_starts_with_what_acting_carried_into_it() {
        use crate::learn::replay::stacks::{stack, transitions};
        use crate::learn::replay::{assemble, Carried};
        use crate::spec::{ActionSpace, EnvSpec};
        use std::sync::Arc;
        // a_t = t/10 + 0.05, u_t = -a_t, o_t = t; chunks of 3 steps; 3 frames looked back.
        let mut r = Recorder::new(&ObsSpec::Vector { dim: 1 }, 3, 3);
        let mut chunks = vec![];
        for t in 0..8 {
            let a = t as f32 / 10.0 + 0.05;
            chunks.extend(r.step(Frames::F32(vec![t as f32]), &[a], &[-a]).map(|f| f.episode));
            r.reward(t as f32);
        }
        assert_eq!(chunks[0].carried, None, "an episode's real start carries nothing");
        let second = &chunks[1];
        assert_eq!(
            second.carried,
            Some(Carried { obs: Frames::F32(vec![0.0, 1.0, 2.0]), action: vec![0.25], input: vec![-0.25] })
        );
        let spec =
            EnvSpec { obs: ObsSpec::Vector { dim: 1 }, action: ActionSpace::Box { low: vec![-1.0], high: vec![1.0] } };
        let b = assemble(&[(Arc::new(second.clone()), 0)], 2, &spec, tch::Device::Cpu);
        let first = |t: &tch::Tensor| -> Vec<f32> { t.narrow(1, 0, 1).reshape([-1]).try_into().unwrap() };
        assert_eq!(first(&b.prev_obs), vec![2.0], "o_{{-1}} of the chunk is o_2");
        assert_eq!(first(&b.prev_action), vec![0.25]);
        assert_eq!(first(&b.prev_input), vec![-0.25]);
        assert_eq!(first(&b.is_first), vec![0.0]);
        // The plug-in agents' stacks reach back into the carried frames too.
        let pixels = |e: &Episode| {
            let to_u8 = |f: &Frames| match f {
                Frames::F32(v) => Frames::U8(v.iter().map(|x| *x as u8).collect()),
                Frames::U8(v) => Frames::U8(v.clone()),
            };
            let carried = e.carried.as_ref().map(|c| Carried { obs: to_u8(&c.obs), ..c.clone() });
            Episode { obs: to_u8(&e.obs), carried, ..e.clone() }
        };
        let px = ObsSpec::Pixels { height: 1, width: 1, channels: 1 };
        let s = transitions(&[(Arc::new(pixels(second)), 0)], 3, &px, tch::Device::Cpu);
        let values = |t: tch::Tensor| -> Vec<i64> { t.to_kind(tch::Kind::Int64).reshape([-1]).try_into().unwrap() };
        assert_eq!(values(stack(&s.frames, 1, 3)), vec![1, 2, 3], "the stack at the chunk's first step");
        assert_eq!(values(stack(&s.frames, 0, 3)), vec![0, 1, 2], "and at the step before it");
        assert_eq!(Vec::<f32>::try_from(s.prev_action.reshape([-1])).unwrap(), vec![0.25]);
    }
}
