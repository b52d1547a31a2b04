//! The acting engine: one OS thread that owns the acting policy, every session's state
//! and the episodes being recorded. Handlers talk to it over a channel, so no tensor is
//! ever shared between threads and no lock guards a session.
//!
//! - this file: the commands, the handle, the thread's loop and its polling;
//! - `batching.rs`: `Act`s of different sessions merged into one forward pass;
//! - `session.rs`: the session state machine (Open, Act/Observe alternating, Close) and
//!   the reclaiming of idle sessions;
//! - `acting.rs`: the policy with its weights, and a batch of `Act`s through it;
//! - `recorder.rs`: each training session's episode, step by step, into replay;
//! - `predict.rs`: the model's open-loop prediction over an episode a client sends,
//!   checked here and computed by a thread of its own.
mod acting;
mod batching;
mod predict;
mod recorder;
mod session;

use std::panic::{self, AssertUnwindSafe};
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::agent::{Agent, Policy};
use crate::config::Config;
use crate::error::{self, Error};
use crate::learn::trainer::TrainerHandle;
use crate::publish::{Publication, Snapshot};
use crate::spec::{EnvSpec, RawObs};
use acting::Acting;
use batching::Host;
use predict::Predictor;
pub use predict::{PredictIn, PredictOut};
pub use recorder::Store;
use session::Sessions;

#[derive(Debug)]
pub struct TransitionIn {
    pub session: u64,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub final_obs: Option<RawObs>,
}

#[derive(Debug, Clone)]
pub struct ActionOut {
    pub session: u64,
    pub action: Vec<f32>,
    pub residual: Vec<f32>,
    pub env_action: Vec<f32>,
    pub discrete: u32,
    pub version: u64,
}

pub type Reply<T> = oneshot::Sender<Result<T, Error>>;

pub enum Command {
    /// `peer`: the connection it came over.
    Open {
        spec: EnvSpec,
        eval: bool,
        peer: Option<std::net::SocketAddr>,
        reply: Reply<(u64, EnvSpec)>,
    },
    /// `trusted`: the caller holds the server's token.
    Close {
        session: u64,
        peer: Option<std::net::SocketAddr>,
        trusted: bool,
        reply: Reply<()>,
    },
    Act {
        items: Vec<(u64, RawObs)>,
        reply: Reply<Vec<ActionOut>>,
    },
    Observe {
        items: Vec<TransitionIn>,
        reply: Reply<u64>,
    },
    Predict {
        request: PredictIn,
        reply: Reply<PredictOut>,
    },
}

/// Cloneable handle the gRPC handlers use.
#[derive(Clone)]
pub struct EngineHandle {
    tx: mpsc::Sender<Command>,
}

impl EngineHandle {
    pub async fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, Error> {
        let (reply, rx) = oneshot::channel();
        self.tx.send(make(reply)).map_err(|_| Error::ShuttingDown)?;
        // The thread drops a reply unanswered only when it failed on that command.
        rx.await.map_err(|_| Error::Internal("the acting thread failed on this request (see the server log)".into()))?
    }
}

pub struct Engine<A: Agent> {
    cfg: Config,
    /// `cfg.device()`, resolved once: `auto` asks libtorch for CUDA, not on every Act.
    device: tch::Device,
    acting: Option<Acting<A::Policy>>,
    sessions: Sessions<<A::Policy as Policy>::Memory>,
    store: Store,
    publication: Arc<Publication>,
    trainer: TrainerHandle,
    predictor: Predictor,
    last_reap: Instant,
}

/// How often idle sessions are looked for.
const REAP_EVERY: Duration = Duration::from_secs(1);

impl<A: Agent> Engine<A> {
    fn new(cfg: Config, store: Store, publication: Arc<Publication>, trainer: TrainerHandle) -> Self {
        let predictor = Predictor::spawn::<A>(cfg.clone());
        Engine {
            device: cfg.device(),
            cfg,
            acting: None,
            sessions: Sessions::default(),
            store,
            publication,
            trainer,
            predictor,
            last_reap: Instant::now(),
        }
    }

    /// Starts the acting thread. `resumed` is a checkpoint's spec and weights: the
    /// server then acts before any session opens.
    pub fn spawn(
        cfg: Config,
        store: Store,
        publication: Arc<Publication>,
        trainer: TrainerHandle,
        resumed: Option<(EnvSpec, Snapshot)>,
    ) -> (EngineHandle, JoinHandle<()>) {
        let (tx, rx) = mpsc::channel();
        let (ready, installed) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("acting".into())
            .spawn(move || {
                crate::torch_threads::set_for_this_thread(cfg.act.threads);
                let mut engine = Engine::<A>::new(cfg, store, publication, trainer);
                if let Some((spec, weights)) = resumed {
                    engine.install(&spec, Some(&weights));
                }
                let _ = ready.send(());
                engine.run(rx)
            })
            .expect("spawn acting thread");
        // A resumed model is in place (and `Status` shows its spec) before anyone can call.
        let _ = installed.recv();
        (EngineHandle { tx }, thread)
    }

    /// Serves commands until every handle is dropped.
    fn run(&mut self, rx: mpsc::Receiver<Command>) {
        let mut pending: Option<Command> = None;
        loop {
            if self.last_reap.elapsed() >= REAP_EVERY {
                self.reap_idle();
            }
            if pending.is_none() {
                pending = self.poll(&rx);
            }
            let cmd = match pending.take() {
                Some(c) => c,
                None => match rx.recv_timeout(REAP_EVERY) {
                    Ok(c) => c,
                    Err(mpsc::RecvTimeoutError::Timeout) => continue,
                    Err(mpsc::RecvTimeoutError::Disconnected) => return,
                },
            };
            // A panic (a libtorch error) fails the commands it was serving, whose replies
            // drop unanswered, and not the thread that serves every other session.
            let served = panic::catch_unwind(AssertUnwindSafe(|| {
                self.take_weights();
                match cmd {
                    Command::Act { items, reply } => {
                        let window = Duration::from_micros(self.cfg.act.batch_window_us);
                        let gathered = batching::gather(self, (reply, items), &rx, window, self.cfg.act.max_batch);
                        pending = gathered.left;
                        self.act(gathered.calls);
                    }
                    other => self.serve(other),
                }
            }));
            if let Err(panic) = served {
                tracing::error!("the acting thread failed on a command: {}", error::panic_message(&*panic));
            }
        }
    }

    /// Waits `act.poll_us` for a command without sleeping: on an idle machine a sleeping
    /// thread's wake-up is the largest cost of `Act` after the model itself. Never while
    /// the trainer computes: then the cores are busy anyway, and polling would take time
    /// from it and from the clients.
    fn poll(&self, rx: &mpsc::Receiver<Command>) -> Option<Command> {
        let until = Instant::now() + Duration::from_micros(self.cfg.act.poll_us);
        while Instant::now() < until && !self.publication.trainer_busy() {
            if let Ok(cmd) = rx.try_recv() {
                return Some(cmd);
            }
            std::thread::yield_now();
        }
        None
    }
}

impl<A: Agent> Host for Engine<A> {
    fn others_may_act(&self, batch: &std::collections::HashSet<u64>) -> bool {
        self.sessions.others_may_act(batch)
    }

    fn serve(&mut self, cmd: Command) {
        match cmd {
            Command::Act { items, reply } => self.act(vec![(reply, items)]),
            Command::Open { spec, eval, peer, reply } => {
                let _ = reply.send(self.open(spec, eval, peer));
            }
            Command::Close { session, peer, trusted, reply } => {
                let _ = reply.send(self.close(session, peer, trusted));
            }
            Command::Observe { items, reply } => {
                let _ = reply.send(self.observe(items));
            }
            Command::Predict { request, reply } => self.predict(request, reply),
        }
    }
}

#[cfg(test)]
mod tests;
