//! The background trainer: its own copy of the model, fed by replay at a fixed
//! train ratio, publishing versioned weight snapshots to the acting path.
use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use super::losses;
use super::optim::AdamW;
use super::replay::{assemble, Replay, Rng};
use crate::config::Config;
use crate::model::{self, Snapshot};
use crate::pb::TrainerState;
use crate::spec::EnvSpec;
use crate::stats::Stats;

/// Where the trainer leaves its newest weights; the acting path takes them between batches.
pub type Mailbox = Arc<Mutex<Option<Snapshot>>>;

/// What the acting path hands the trainer once the env spec is known.
pub struct Start {
    pub spec: EnvSpec,
    pub weights: Snapshot,
}

pub struct Trainer {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

struct Shared {
    cfg: Config,
    replay: Arc<Mutex<Replay>>,
    stats: Arc<Stats>,
    mailbox: Mailbox,
    stop: Arc<AtomicBool>,
}

impl Trainer {
    pub fn spawn(
        cfg: Config,
        replay: Arc<Mutex<Replay>>,
        stats: Arc<Stats>,
        mailbox: Mailbox,
        start: Receiver<Start>,
    ) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let shared = Shared { cfg, replay, stats, mailbox, stop: stop.clone() };
        let thread = std::thread::Builder::new()
            .name("trainer".into())
            .spawn(move || {
                let stats = shared.stats.clone();
                match panic::catch_unwind(AssertUnwindSafe(|| run(&shared, start))) {
                    Ok(Ok(())) => stats.set_trainer(TrainerState::Stopped, "stopped"),
                    Ok(Err(err)) => {
                        tracing::error!("trainer failed: {err:#}");
                        stats.set_trainer(TrainerState::Failed, format!("{err:#}"));
                    }
                    Err(panic) => {
                        let msg = panic
                            .downcast_ref::<String>()
                            .cloned()
                            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                            .unwrap_or_else(|| "unknown panic".into());
                        tracing::error!("trainer panicked: {msg}");
                        stats.set_trainer(TrainerState::Failed, format!("panic: {msg}"));
                    }
                }
            })
            .expect("spawn trainer thread");
        Trainer { stop, thread: Some(thread) }
    }

    /// Asks the thread to stop after its current step and waits for it.
    pub fn join(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn run(sh: &Shared, start: Receiver<Start>) -> anyhow::Result<()> {
    tch::set_num_threads(sh.cfg.train.threads);
    // Wait for the first session to fix the env spec.
    let start = loop {
        if sh.stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        match start.recv_timeout(Duration::from_millis(50)) {
            Ok(s) => break s,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => return Ok(()),
        }
    };
    let cfg = &sh.cfg;
    let device = cfg.device();
    let (vs, model) = model::build(&cfg.model, &start.spec, device);
    start.weights.load_into(&vs);
    let mut version = start.weights.version;
    let params: Vec<_> = vs.trainable_variables();
    let t = &cfg.train;
    let mut opt = AdamW::new(params, t.lr_model, t.adam_eps, t.weight_decay, t.grad_clip);
    let mut rng = Rng::new(cfg.seed.wrapping_add(1));
    let (b, l) = (t.batch_size as usize, t.seq_len as usize);
    let per_step = (b * l) as f64;

    while !sh.stop.load(Ordering::SeqCst) {
        let ingested = Stats::get(&sh.stats.steps_ingested);
        let in_replay = sh.replay.lock().expect("replay lock").steps();
        if in_replay < t.prefill_steps {
            sh.stats.set_trainer(
                TrainerState::Prefilling,
                format!("prefill: {in_replay} of {} steps in replay", t.prefill_steps),
            );
            std::thread::sleep(Duration::from_millis(20));
            continue;
        }
        // Keep replayed/ingested at the train ratio, counting only steps past prefill.
        let done = Stats::get(&sh.stats.gradient_steps);
        let due = ((ingested.saturating_sub(t.prefill_steps)) as f64 * t.train_ratio / per_step) as u64 + 1;
        if done >= due {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        }
        let picks = sh.replay.lock().expect("replay lock").pick(b, l, &mut rng);
        let Some(picks) = picks else {
            sh.stats.set_trainer(
                TrainerState::Prefilling,
                format!("no episode of {l} observations in replay yet"),
            );
            std::thread::sleep(Duration::from_millis(20));
            continue;
        };
        let batch = assemble(&picks, l, &start.spec, device);
        let (loss, _roll, mut terms) = losses::world_model_loss(&model, &batch, t);
        if !loss.double_value(&[]).is_finite() {
            anyhow::bail!("world-model loss is not finite at gradient step {done}: {terms:?}");
        }
        opt.zero_grad();
        loss.backward();
        terms.insert("wm/grad_norm".into(), opt.step());
        let steps = sh.stats.gradient_steps.fetch_add(1, Ordering::SeqCst) + 1;
        sh.stats.replayed_steps.fetch_add(per_step as u64, Ordering::SeqCst);
        {
            let mut status = sh.stats.trainer.lock().expect("stats lock");
            status.state = TrainerState::Training;
            status.message = format!("gradient step {steps}");
            status.losses = terms;
        }
        if steps % cfg.train.publish_every.max(1) == 0 {
            version += 1;
            *sh.mailbox.lock().expect("mailbox lock") = Some(Snapshot::of(&vs, version));
        }
    }
    Ok(())
}
