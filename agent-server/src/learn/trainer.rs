//! The background trainer thread: owns the learner, samples replay at the train
//! ratio, publishes versioned weight snapshots for acting, writes checkpoints.
use std::panic::{self, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, TryRecvError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use tokio::sync::oneshot;

use super::learner::{Counters, Learner};
use super::replay::{assemble, Replay, Rng};
use crate::config::Config;
use crate::error::Error;
use crate::model::Snapshot;
use crate::pb::TrainerState;
use crate::spec::EnvSpec;
use crate::stats::Stats;

/// Where the trainer leaves its newest weights; the acting path takes them between batches.
pub type Mailbox = Arc<Mutex<Option<Snapshot>>>;

pub enum Request {
    /// The first session fixed the spec; these are the acting path's initial weights.
    Start { spec: EnvSpec, weights: Snapshot },
    /// Write a checkpoint now; replies with its folder and gradient step.
    Save { reply: oneshot::Sender<Result<(PathBuf, u64), Error>> },
    /// Replace the learner's state with a checkpoint's; replies with the new model version.
    Load { path: PathBuf, reply: oneshot::Sender<Result<u64, Error>> },
}

/// Cloneable sender of requests to the trainer thread.
#[derive(Clone)]
pub struct TrainerHandle {
    tx: mpsc::Sender<Request>,
}

impl TrainerHandle {
    /// A handle whose requests the caller receives, in place of a trainer thread.
    #[cfg(test)]
    pub(crate) fn detached() -> (Self, Receiver<Request>) {
        let (tx, rx) = mpsc::channel();
        (TrainerHandle { tx }, rx)
    }

    pub fn send(&self, request: Request) {
        let _ = self.tx.send(request);
    }

    pub async fn call<T>(&self, make: impl FnOnce(oneshot::Sender<Result<T, Error>>) -> Request) -> Result<T, Error> {
        let (reply, rx) = oneshot::channel();
        self.tx.send(make(reply)).map_err(|_| Error::ShuttingDown)?;
        rx.await.map_err(|_| Error::ShuttingDown)?
    }
}

pub struct Trainer {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

struct Shared {
    cfg: Config,
    checkpoint_dir: Option<PathBuf>,
    replay: Arc<Mutex<Replay>>,
    stats: Arc<Stats>,
    mailbox: Mailbox,
    stop: Arc<AtomicBool>,
}

impl Trainer {
    /// Starts the thread; `resumed` is a learner loaded from a checkpoint, if any.
    pub fn spawn(
        cfg: Config,
        checkpoint_dir: Option<PathBuf>,
        resumed: Option<(Learner, Counters)>,
        replay: Arc<Mutex<Replay>>,
        stats: Arc<Stats>,
        mailbox: Mailbox,
    ) -> (Self, TrainerHandle) {
        let (tx, rx) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let shared = Shared { cfg, checkpoint_dir, replay, stats, mailbox, stop: stop.clone() };
        let thread = std::thread::Builder::new()
            .name("trainer".into())
            .spawn(move || {
                let stats = shared.stats.clone();
                match panic::catch_unwind(AssertUnwindSafe(|| run(&shared, resumed, rx))) {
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
        (Trainer { stop, thread: Some(thread) }, TrainerHandle { tx })
    }

    /// Asks the thread to stop after its current step (writing a final checkpoint
    /// where a folder is configured) and waits for it.
    pub fn join(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct Run {
    learner: Learner,
    rng: Rng,
}

impl Shared {
    fn counters(&self, run: &Run) -> Counters {
        Counters {
            gradient_steps: Stats::get(&self.stats.gradient_steps),
            model_version: Stats::get(&self.stats.model_version).max(Stats::get(&self.stats.published_version)),
            steps_ingested: Stats::get(&self.stats.steps_ingested),
            replayed_steps: Stats::get(&self.stats.replayed_steps),
            sampler_rng: run.rng.state(),
            ..Counters::default()
        }
    }

    fn save(&self, run: &Run) -> Result<(PathBuf, u64), Error> {
        let dir = self.checkpoint_dir.as_ref().ok_or_else(|| {
            Error::precondition("this server was started without --checkpoint-dir: nowhere to save")
        })?;
        let counters = self.counters(run);
        let path = run.learner.save(dir, &counters).map_err(|e| Error::Internal(format!("{e:#}")))?;
        tracing::info!("checkpoint {} at gradient step {}", path.display(), counters.gradient_steps);
        Ok((path, counters.gradient_steps))
    }

    fn publish(&self, run: &Run) -> u64 {
        let version = self.stats.published_version.fetch_add(1, Ordering::SeqCst) + 1;
        *self.mailbox.lock().expect("mailbox lock") = Some(run.learner.snapshot(version));
        version
    }

    fn load(&self, run: &mut Option<Run>, path: PathBuf) -> Result<u64, Error> {
        let (learner, counters) =
            Learner::load(&path, &self.cfg).map_err(|e| Error::precondition(format!("{e:#}")))?;
        if let Some(r) = run.as_ref() {
            if r.learner.spec != learner.spec {
                return Err(Error::precondition(format!(
                    "checkpoint is for [{}]; this server holds [{}]",
                    learner.spec, r.learner.spec
                )));
            }
        } else {
            return Err(Error::precondition("open a session first: the server has no model yet"));
        }
        self.stats.gradient_steps.store(counters.gradient_steps, Ordering::SeqCst);
        let loaded = Run { learner, rng: Rng::from_state(counters.sampler_rng) };
        let version = self.publish(&loaded);
        *run = Some(loaded);
        tracing::info!("loaded {} as model version {version}", path.display());
        Ok(version)
    }

    /// Answers a request from the service or the acting engine.
    fn handle(&self, run: &mut Option<Run>, request: Request) {
        match request {
            Request::Start { spec, weights } => {
                if run.is_none() {
                    let learner = Learner::new(&self.cfg, &spec, Some(&weights));
                    *run = Some(Run { learner, rng: Rng::new(self.cfg.seed.wrapping_add(1)) });
                }
            }
            Request::Save { reply } => {
                let result = match run.as_ref() {
                    Some(r) => self.save(r),
                    None => Err(Error::precondition("no model yet: open a session first")),
                };
                let _ = reply.send(result);
            }
            Request::Load { path, reply } => {
                let _ = reply.send(self.load(run, path));
            }
        }
    }
}

fn run(sh: &Shared, resumed: Option<(Learner, Counters)>, rx: Receiver<Request>) -> anyhow::Result<()> {
    tch::set_num_threads(sh.cfg.train.threads);
    let mut run = resumed.map(|(learner, c)| Run { learner, rng: Rng::from_state(c.sampler_rng) });
    let t = &sh.cfg.train;
    let (b, l) = (t.batch_size as usize, t.seq_len as usize);
    let per_step = (b * l) as u64;

    while !sh.stop.load(Ordering::SeqCst) {
        // Requests first, so Save and Load never wait behind a long prefill.
        loop {
            match rx.try_recv() {
                Ok(req) => sh.handle(&mut run, req),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => break,
            }
        }
        let Some(r) = run.as_mut() else {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(req) => sh.handle(&mut run, req),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => std::thread::sleep(Duration::from_millis(50)),
            }
            continue;
        };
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
        // Replayed steps per env step held at train_ratio, counted from the end of prefill.
        let done = Stats::get(&sh.stats.gradient_steps);
        let due = (ingested.saturating_sub(t.prefill_steps) as f64 * t.train_ratio / per_step as f64) as u64 + 1;
        if done >= due {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        }
        let picks = sh.replay.lock().expect("replay lock").pick(b, l, &mut r.rng);
        let Some(picks) = picks else {
            sh.stats.set_trainer(TrainerState::Prefilling, format!("no episode of {l} observations in replay yet"));
            std::thread::sleep(Duration::from_millis(20));
            continue;
        };
        sh.stats.trainer_busy.store(true, Ordering::Relaxed);
        let batch = assemble(&picks, l, &r.learner.spec, r.learner.cfg.device());
        let terms = r.learner.train_step(&batch);
        sh.stats.trainer_busy.store(false, Ordering::Relaxed);
        let terms = terms?;
        let steps = sh.stats.gradient_steps.fetch_add(1, Ordering::SeqCst) + 1;
        sh.stats.replayed_steps.fetch_add(per_step, Ordering::SeqCst);
        {
            let mut status = sh.stats.trainer.lock().expect("stats lock");
            status.state = TrainerState::Training;
            status.message = format!("gradient step {steps}");
            status.losses = terms;
        }
        let r = run.as_ref().expect("present");
        if steps % t.publish_every.max(1) == 0 {
            sh.publish(r);
        }
        if t.checkpoint_every > 0 && steps % t.checkpoint_every == 0 && sh.checkpoint_dir.is_some() {
            sh.save(r).map_err(|e| anyhow::anyhow!("periodic checkpoint: {e}"))?;
        }
    }
    if let (Some(r), Some(_)) = (run.as_ref(), sh.checkpoint_dir.as_ref()) {
        sh.save(r).map_err(|e| anyhow::anyhow!("final checkpoint: {e}"))?;
    }
    Ok(())
}
