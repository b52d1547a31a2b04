//! Counters shared by the service, the acting engine and the trainer. Status
//! reads them without waiting on either thread.
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Mutex;

use crate::pb::TrainerState;
use crate::spec::EnvSpec;

#[derive(Debug, Default)]
pub struct Stats {
    pub steps_ingested: AtomicU64,
    pub gradient_steps: AtomicU64,
    pub replayed_steps: AtomicU64,
    /// Version of the weights the acting path uses now.
    pub model_version: AtomicU64,
    /// Newest version the trainer has published (acting may not have taken it yet).
    pub published_version: AtomicU64,
    pub open_sessions: AtomicU32,
    pub episodes_stored: AtomicU64,
    pub replay_steps: AtomicU64,
    /// Acting forward passes, and the session steps they served (dynamic batching's effect).
    pub act_forward_passes: AtomicU64,
    pub act_items: AtomicU64,
    /// Sessions closed because no call named them for `act.session_idle_s`.
    pub sessions_reclaimed: AtomicU64,
    /// The trainer is inside a gradient step (the acting thread then never polls).
    pub trainer_busy: AtomicBool,
    pub trainer: Mutex<TrainerStatus>,
    pub spec: Mutex<Option<EnvSpec>>,
}

#[derive(Debug, Clone)]
pub struct TrainerStatus {
    pub state: TrainerState,
    pub message: String,
    pub losses: BTreeMap<String, f64>,
}

impl Default for TrainerStatus {
    fn default() -> Self {
        TrainerStatus {
            state: TrainerState::Prefilling,
            message: "waiting for the first session".into(),
            losses: BTreeMap::new(),
        }
    }
}

impl Stats {
    pub fn get(counter: &AtomicU64) -> u64 {
        counter.load(Ordering::Relaxed)
    }

    pub fn set_trainer(&self, state: TrainerState, message: impl Into<String>) {
        let mut t = self.trainer.lock().expect("stats lock");
        t.state = state;
        t.message = message.into();
    }

    pub fn trainer(&self) -> TrainerStatus {
        self.trainer.lock().expect("stats lock").clone()
    }

    /// Counters of a resumed run.
    pub fn restore(&self, c: &crate::learn::learner::Counters) {
        self.steps_ingested.store(c.steps_ingested, Ordering::SeqCst);
        self.gradient_steps.store(c.gradient_steps, Ordering::SeqCst);
        self.replayed_steps.store(c.replayed_steps, Ordering::SeqCst);
        self.model_version.store(c.model_version, Ordering::SeqCst);
        self.published_version.store(c.model_version, Ordering::SeqCst);
    }

    /// Replayed steps per ingested env step, so far.
    pub fn train_ratio(&self) -> f64 {
        let ingested = Self::get(&self.steps_ingested);
        if ingested == 0 {
            0.0
        } else {
            Self::get(&self.replayed_steps) as f64 / ingested as f64
        }
    }
}
