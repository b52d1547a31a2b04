//! Metrics shared by the service, the acting engine and the trainer. Status reads them
//! without waiting on either thread.
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::Mutex;

use crate::checkpoint::{Component, State};
use crate::pb::TrainerState;
use crate::spec::EnvSpec;

#[derive(Debug, Default)]
pub struct Stats {
    pub steps_ingested: AtomicU64,
    pub gradient_steps: AtomicU64,
    pub replayed_steps: AtomicU64,
    /// Version of the weights the acting path uses now.
    pub model_version: AtomicU64,
    pub open_sessions: AtomicU32,
    pub episodes_stored: AtomicU64,
    pub replay_steps: AtomicU64,
    /// Acting forward passes, and the session steps they served (dynamic batching's effect).
    pub act_forward_passes: AtomicU64,
    pub act_items: AtomicU64,
    /// Sessions closed because no call named them for `act.session_idle_s`.
    pub sessions_reclaimed: AtomicU64,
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

    /// The counters a checkpoint keeps; `model_version` is the newest published one.
    pub fn counters(&self, model_version: u64) -> Counters {
        Counters {
            gradient_steps: Self::get(&self.gradient_steps),
            model_version,
            steps_ingested: Self::get(&self.steps_ingested),
            replayed_steps: Self::get(&self.replayed_steps),
        }
    }

    /// Counters of a resumed run.
    pub fn restore(&self, c: &Counters) {
        self.steps_ingested.store(c.steps_ingested, Ordering::SeqCst);
        self.gradient_steps.store(c.gradient_steps, Ordering::SeqCst);
        self.replayed_steps.store(c.replayed_steps, Ordering::SeqCst);
        self.model_version.store(c.model_version, Ordering::SeqCst);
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

/// Where a run stands: what a resumed run continues from.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Counters {
    pub gradient_steps: u64,
    pub model_version: u64,
    pub steps_ingested: u64,
    pub replayed_steps: u64,
}

impl Component for Counters {
    fn save(&self, state: &mut State) -> anyhow::Result<()> {
        for (key, v) in self.fields() {
            state.put(key, i64::try_from(v)?)?;
        }
        Ok(())
    }

    fn load(&mut self, state: &State) -> anyhow::Result<()> {
        let get = |key: &str| -> anyhow::Result<u64> { Ok(u64::try_from(state.get::<i64>(key)?)?) };
        *self = Counters {
            gradient_steps: get("gradient_steps")?,
            model_version: get("model_version")?,
            steps_ingested: get("steps_ingested")?,
            replayed_steps: get("replayed_steps")?,
        };
        Ok(())
    }
}

impl Counters {
    fn fields(&self) -> [(&'static str, u64); 4] {
        [
            ("gradient_steps", self.gradient_steps),
            ("model_version", self.model_version),
            ("steps_ingested", self.steps_ingested),
            ("replayed_steps", self.replayed_steps),
        ]
    }
}
