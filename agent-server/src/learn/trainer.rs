//! The background trainer thread: owns the learner, samples replay while the limiter says
//! gradient steps are due, publishes versioned weights for acting, writes checkpoints.
use std::panic::{self, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, TryRecvError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::Context;
use tokio::sync::oneshot;

use super::limiter::Limiter;
use super::replay::Replay;
use crate::agent::{Agent, Learner, NonFinite};
use crate::checkpoint::{self, Meta, Saved};
use crate::config::Config;
use crate::error::Error;
use crate::pb::TrainerState;
use crate::publish::{Publication, Snapshot};
use crate::rng::Rng;
use crate::spec::EnvSpec;
use crate::stats::{Counters, Stats};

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

/// A learner with the trainer's own state: what a checkpoint holds.
pub struct Run<L> {
    pub learner: L,
    /// Picks replay windows; saved, so a resumed run samples as the run would have.
    pub sampler: Rng,
    pub counters: Counters,
}

impl<L: Learner> Run<L> {
    /// Writes a checkpoint of this run into `dir`, within `train.io_timeout_s`.
    pub fn save(&self, agent: &str, dir: &Path, cfg: &Config) -> anyhow::Result<PathBuf> {
        let meta = Meta {
            agent: agent.into(),
            spec: self.learner.spec().clone(),
            gradient_steps: self.counters.gradient_steps,
        };
        let mut parts = self.learner.components();
        parts.push(("sampler", &self.sampler));
        parts.push(("counters", &self.counters));
        checkpoint::save(dir, &meta, cfg, &parts, Duration::from_secs(cfg.train.io_timeout_s))
    }

    /// Loads the checkpoint folder `path` for a server running agent `A` with `cfg`,
    /// within `train.io_timeout_s`.
    pub fn restore(path: &Path, cfg: &Config) -> anyhow::Result<Self> {
        let (owned, cfg) = (path.to_path_buf(), cfg.clone());
        let what = format!("reading the checkpoint {}", path.display());
        checkpoint::within(Duration::from_secs(cfg.train.io_timeout_s), &what, move || Self::read(&owned, &cfg))
    }

    fn read(path: &Path, cfg: &Config) -> anyhow::Result<Self> {
        let saved = Saved::open(path)?;
        saved.check(cfg.agent.name(), cfg)?;
        let mut run =
            Run { learner: L::build(cfg, &saved.meta.spec, None), sampler: Rng::new(0), counters: Counters::default() };
        let mut parts = run.learner.components_mut();
        parts.push(("sampler", &mut run.sampler));
        parts.push(("counters", &mut run.counters));
        saved.load(&mut parts, cfg.device())?;
        Ok(run)
    }
}

/// A run resumed from a checkpoint: the acting path starts from its weights.
pub fn resume<A: Agent>(path: &Path, cfg: &Config) -> anyhow::Result<Run<A::Learner>> {
    Run::<A::Learner>::restore(path, cfg).with_context(|| format!("resuming from {}", path.display()))
}

pub struct Trainer {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    /// Says when the thread is done, so a stop can wait for it with a limit.
    done: Receiver<()>,
}

struct Shared {
    cfg: Config,
    checkpoint_dir: Option<PathBuf>,
    replay: Arc<Mutex<Replay>>,
    stats: Arc<Stats>,
    publication: Arc<Publication>,
    stop: Arc<AtomicBool>,
}

impl Trainer {
    /// Starts the thread; `resumed` is a run loaded from a checkpoint, if any.
    pub fn spawn<A: Agent>(
        cfg: Config,
        checkpoint_dir: Option<PathBuf>,
        resumed: Option<Run<A::Learner>>,
        replay: Arc<Mutex<Replay>>,
        stats: Arc<Stats>,
        publication: Arc<Publication>,
    ) -> (Self, TrainerHandle) {
        let (tx, rx) = mpsc::channel();
        let (done_tx, done) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let shared = Shared { cfg, checkpoint_dir, replay, stats, publication, stop: stop.clone() };
        let thread = std::thread::Builder::new()
            .name("trainer".into())
            .spawn(move || {
                let stats = shared.stats.clone();
                match panic::catch_unwind(AssertUnwindSafe(|| run::<A>(&shared, resumed, rx))) {
                    Ok(Ok(())) => stats.set_trainer(TrainerState::Stopped, "stopped"),
                    Ok(Err(err)) => {
                        tracing::error!("trainer failed: {err:#}");
                        stats.set_trainer(TrainerState::Failed, format!("{err:#}"));
                    }
                    Err(panic) => {
                        let msg = crate::error::panic_message(&*panic);
                        tracing::error!("trainer panicked: {msg}");
                        stats.set_trainer(TrainerState::Failed, format!("panic: {msg}"));
                    }
                }
                let _ = done_tx.send(());
            })
            .expect("spawn trainer thread");
        (Trainer { stop, thread: Some(thread), done }, TrainerHandle { tx })
    }

    /// Asks the thread to stop after its current step (writing a final checkpoint where
    /// a folder is configured) and waits for it at most `limit`; false if it did not stop
    /// in time (it is blocked, and is left behind).
    pub fn join(mut self, limit: Duration) -> bool {
        self.stop.store(true, Ordering::SeqCst);
        if self.done.recv_timeout(limit).is_err() {
            return false;
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        true
    }
}

impl Shared {
    fn save<A: Agent>(&self, run: &mut Run<A::Learner>) -> Result<(PathBuf, u64), Error> {
        let dir = self
            .checkpoint_dir
            .as_ref()
            .ok_or_else(|| Error::precondition("this server was started without --checkpoint-dir: nowhere to save"))?;
        run.counters = self.stats.counters(self.publication.version());
        let saved = run.save(self.cfg.agent.name(), dir, &self.cfg);
        let mut error = self.stats.checkpoint_error.lock().expect("stats lock");
        let path = match saved {
            Ok(path) => path,
            Err(e) => {
                *error = format!("{e:#}");
                tracing::error!("checkpoint failed (the last good one stays; training goes on): {}", *error);
                return Err(Error::Internal(error.clone()));
            }
        };
        error.clear();
        let steps = run.counters.gradient_steps;
        tracing::info!("checkpoint {} at gradient step {steps}", path.display());
        Ok((path, steps))
    }

    fn publish<L: Learner>(&self, run: &Run<L>) -> u64 {
        self.publication.publish(|version| run.learner.snapshot(version))
    }

    fn load<A: Agent>(&self, run: &mut Option<Run<A::Learner>>, path: PathBuf) -> Result<u64, Error> {
        let loaded = Run::<A::Learner>::restore(&path, &self.cfg).map_err(|e| Error::precondition(format!("{e:#}")))?;
        let Some(current) = run.as_ref() else {
            return Err(Error::precondition("open a session first: the server has no model yet"));
        };
        if current.learner.spec() != loaded.learner.spec() {
            return Err(Error::precondition(format!(
                "checkpoint is for [{}]; this server holds [{}]",
                loaded.learner.spec(),
                current.learner.spec()
            )));
        }
        self.stats.gradient_steps.store(loaded.counters.gradient_steps, Ordering::SeqCst);
        let version = self.publish(&loaded);
        *run = Some(loaded);
        tracing::info!("loaded {} as model version {version}", path.display());
        Ok(version)
    }

    /// Answers a request from the service or the acting engine.
    fn handle<A: Agent>(&self, run: &mut Option<Run<A::Learner>>, request: Request) {
        match request {
            Request::Start { spec, weights } => {
                if run.is_none() {
                    let learner = A::Learner::build(&self.cfg, &spec, Some(&weights));
                    let sampler = Rng::new(self.cfg.seed.wrapping_add(1));
                    *run = Some(Run { learner, sampler, counters: Counters::default() });
                }
            }
            Request::Save { reply } => {
                let result = match run.as_mut() {
                    Some(r) => self.save::<A>(r),
                    None => Err(Error::precondition("no model yet: open a session first")),
                };
                let _ = reply.send(result);
            }
            Request::Load { path, reply } => {
                let _ = reply.send(self.load::<A>(run, path));
            }
        }
    }
}

fn run<A: Agent>(sh: &Shared, resumed: Option<Run<A::Learner>>, rx: Receiver<Request>) -> anyhow::Result<()> {
    crate::torch_threads::set_for_this_thread(sh.cfg.train.threads);
    let mut run = resumed;
    let t = &sh.cfg.train;
    let sampling = <A::Learner as Learner>::sampling(&sh.cfg);
    let (b, l) = (sampling.batch, sampling.len);
    let limiter = Limiter::new(&sampling, t.prefill_steps);
    let mut skipped_in_a_row = 0;

    while !sh.stop.load(Ordering::SeqCst) {
        sh.stats.trainer_alive();
        // Requests first, so Save and Load never wait behind a long prefill.
        loop {
            match rx.try_recv() {
                Ok(req) => sh.handle::<A>(&mut run, req),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => break,
            }
        }
        let Some(r) = run.as_mut() else {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(req) => sh.handle::<A>(&mut run, req),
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
        if !limiter.may_train(ingested, Stats::get(&sh.stats.gradient_steps)) {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        }
        let picks = sh.replay.lock().expect("replay lock").pick(b, l, &mut r.sampler);
        let Some(picks) = picks else {
            sh.stats.set_trainer(TrainerState::Prefilling, format!("no episode of {l} observations in replay yet"));
            std::thread::sleep(Duration::from_millis(20));
            continue;
        };
        sh.publication.set_trainer_busy(true);
        let batch = r.learner.assemble(&picks);
        let terms = r.learner.train_step(&batch);
        sh.publication.set_trainer_busy(false);
        let terms = match terms {
            Ok(terms) => {
                skipped_in_a_row = 0;
                terms
            }
            // One bad batch costs one step; a run of them means the model itself broke.
            Err(e) if e.is::<NonFinite>() => {
                skipped_in_a_row += 1;
                sh.stats.skipped_steps.fetch_add(1, Ordering::SeqCst);
                if skipped_in_a_row >= t.max_skipped_steps {
                    return Err(e.context(format!("{skipped_in_a_row} gradient steps in a row were not finite")));
                }
                tracing::warn!("skipped a gradient step: {e:#}");
                continue;
            }
            Err(e) => return Err(e),
        };
        let steps = sh.stats.gradient_steps.fetch_add(1, Ordering::SeqCst) + 1;
        sh.stats.replayed_steps.fetch_add(limiter.per_step, Ordering::SeqCst);
        sh.stats.note_losses(&terms);
        {
            let mut status = sh.stats.trainer.lock().expect("stats lock");
            status.state = TrainerState::Training;
            status.message = format!("gradient step {steps}");
            status.losses = terms;
        }
        if steps.is_multiple_of(t.publish_every.max(1)) {
            sh.publish(r);
        }
        if t.checkpoint_every > 0 && steps.is_multiple_of(t.checkpoint_every) && sh.checkpoint_dir.is_some() {
            // A full disk or a read-only folder: reported by save; the next one tries again.
            let _ = sh.save::<A>(r);
        }
    }
    if let (Some(r), Some(_)) = (run.as_mut(), sh.checkpoint_dir.as_ref()) {
        sh.save::<A>(r).map_err(|e| anyhow::anyhow!("final checkpoint: {e}"))?;
    }
    Ok(())
}
