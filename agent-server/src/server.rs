//! The server: the trainer and acting threads behind the gRPC service, served on a
//! listener until a shutdown signal, then stopped in order (the trainer writes its final
//! checkpoint). `agent-server` parses flags and calls [`run`]; the load test and the
//! integration tests run the same server.
use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{Context, Result};
use tokio::net::TcpListener;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::server::TcpIncoming;

use crate::agent::dreamer::Dreamer;
use crate::agent::sac::Sac;
use crate::agent::{Agent, Learner};
use crate::auth;
use crate::board::Board;
use crate::checkpoint;
use crate::config::AgentKind;
use crate::config::Config;
use crate::engine::{Engine, Store};
use crate::folder_lock::{self, FolderLock};
use crate::learn::limiter::Limiter;
use crate::learn::replay::log::ReplayLog;
use crate::learn::replay::writer::LogWriter;
use crate::learn::replay::Replay;
use crate::learn::trainer::{self, Trainer};
use crate::pb::agent_server::AgentServer;
use crate::pb::TrainerState;
use crate::publish::Publication;
use crate::service::AgentService;
use crate::stats::Stats;

/// Everything a server is started with, besides its listener.
#[derive(Debug, Clone)]
pub struct Options {
    pub cfg: Config,
    /// Where checkpoints go; a folder that holds one is resumed from.
    pub checkpoint_dir: Option<PathBuf>,
    /// Where the replay log goes: `checkpoint_dir/replay` unless set; none without either.
    pub replay_dir: Option<PathBuf>,
    /// The shared token every Agent call must carry, where set.
    pub token: Option<String>,
    /// Largest request decoded; bigger ones get OUT_OF_RANGE.
    pub max_message_bytes: usize,
    /// Where TensorBoard event files go (none without it), and how often they are written.
    pub logdir: Option<PathBuf>,
    pub log_every: Duration,
    /// How long a start waits for another server to let go of the run's folders.
    pub folder_wait: Duration,
}

impl Options {
    /// The replay log's folder: `--replay-dir`, else the checkpoint folder's `replay/`.
    pub fn replay_folder(&self) -> Option<PathBuf> {
        self.replay_dir.clone().or_else(|| self.checkpoint_dir.as_ref().map(|d| d.join("replay")))
    }

    pub fn new(cfg: Config) -> Self {
        Options {
            cfg,
            checkpoint_dir: None,
            replay_dir: None,
            token: None,
            max_message_bytes: 64 << 20,
            logdir: None,
            log_every: Duration::from_secs(10),
            folder_wait: Duration::from_secs(30),
        }
    }
}

/// Serves on `listener` until `shutdown` resolves, then stops the threads.
pub async fn run(listener: TcpListener, options: Options, shutdown: impl Future<Output = ()>) -> Result<()> {
    Server::start(options)?.serve(listener, shutdown).await
}

/// A started server, before it serves: its threads run, and the replay store and the
/// counters can be looked at (the load test checks what was stored).
pub struct Server {
    service: AgentService,
    options: Options,
    pub stats: Arc<Stats>,
    pub replay: Arc<Mutex<Replay>>,
    trainer: Trainer,
    acting: JoinHandle<()>,
    board: Option<Board>,
    /// The checkpoint and replay folders, this server's alone until it has joined its threads.
    locks: Vec<FolderLock>,
}

impl Server {
    /// Resumes from the checkpoint folder's latest checkpoint, if it has one, and starts
    /// the trainer and the acting engine over one replay store and weight publication.
    pub fn start(options: Options) -> Result<Server> {
        match options.cfg.agent {
            AgentKind::Dreamer => Self::start_agent::<Dreamer>(options),
            AgentKind::Sac | AgentKind::Rad | AgentKind::Deepmdp => Self::start_agent::<Sac>(options),
        }
    }

    fn start_agent<A: Agent>(options: Options) -> Result<Server> {
        let cfg = &options.cfg;
        let stats = Arc::new(Stats::default());
        let publication = Arc::new(Publication::default());
        let folders: Vec<PathBuf> = options.checkpoint_dir.iter().cloned().chain(options.replay_folder()).collect();
        let locks = folder_lock::acquire_all(folders.iter().map(|d| d.as_path()), options.folder_wait)?;
        if let Some(dir) = &options.checkpoint_dir {
            let removed = checkpoint::clean(dir);
            if removed > 0 {
                tracing::info!(
                    "removed {removed} temporary checkpoint folders that interrupted saves left in {}",
                    dir.display()
                );
            }
        }
        let latest = options.checkpoint_dir.as_deref().map(checkpoint::latest).transpose()?.flatten();
        let resumed = match latest {
            Some(path) => {
                let run = trainer::resume::<A>(&path, cfg)?;
                tracing::info!("resuming from {}: {:?}", path.display(), run.counters);
                stats.restore(&run.counters);
                publication.resume_at(run.counters.model_version);
                Some(run)
            }
            None => None,
        };
        let acting_start =
            resumed.as_ref().map(|r| (r.learner.spec().clone(), r.learner.snapshot(r.counters.model_version)));
        let (replay, log) = replay_store(&options, &stats)?;
        let replay = Arc::new(Mutex::new(replay));
        // After the resume: its rates start from the counters the run resumed at.
        let board = options.logdir.as_deref().map(|d| Board::start(d, options.log_every, stats.clone())).transpose()?;
        let (trainer, handle) = Trainer::spawn::<A>(
            cfg.clone(),
            options.checkpoint_dir.clone(),
            resumed,
            replay.clone(),
            stats.clone(),
            publication.clone(),
        );
        let store = Store { replay: replay.clone(), stats: stats.clone(), log };
        let (engine, acting) = Engine::<A>::spawn(cfg.clone(), store, publication, handle.clone(), acting_start);
        let limiter = Limiter::new(&<A::Learner as Learner>::sampling(cfg), cfg.train.prefill_steps);
        let name = cfg.agent.name();
        let service =
            AgentService::new(engine, handle, stats.clone(), cfg.clone(), name, limiter, options.token.is_some());
        Ok(Server { service, options, stats, replay, trainer, acting, board, locks })
    }

    /// Serves until `shutdown`, then stops accepting calls, lets the trainer finish its
    /// step and write its final checkpoint, and joins both threads. Logs
    /// `listening on ADDR` (tests and scripts wait for that line) once ready.
    pub async fn serve(self, listener: TcpListener, shutdown: impl Future<Output = ()>) -> Result<()> {
        let Server { service, options, stats, trainer, acting, board, locks, .. } = self;
        let (health, health_service) = tonic_health::server::health_reporter();
        let stall = Duration::from_secs(options.cfg.train.stall_s);
        let reporting = tokio::spawn(report_health(health, stats, stall));
        tracing::info!("listening on {}", listener.local_addr()?);
        let served = tonic::transport::Server::builder()
            .layer(tower::util::MapResponseLayer::new(name_unimplemented))
            // Health stays open to probes without the token; it tells only SERVING or not.
            .add_service(health_service)
            .add_service(InterceptedService::new(
                AgentServer::new(service).max_decoding_message_size(options.max_message_bytes),
                auth::CheckToken::new(options.token),
            ))
            .serve_with_incoming_shutdown(incoming(listener), shutdown)
            .await;
        reporting.abort();
        tracing::info!("shutting down: joining the trainer");
        // The service, and with it the engine's last handle, is gone once serving ends.
        let limit = Duration::from_secs(options.cfg.train.stall_s);
        if !trainer.join(limit) {
            // Exiting ends the blocked thread; its final checkpoint is not written.
            tracing::error!(
                "the trainer did not stop within {} s (train.stall_s): exiting without its final checkpoint",
                limit.as_secs()
            );
            if let Some(board) = board {
                board.stop();
            }
            served.context("serving")?;
            return Ok(());
        }
        let acting = acting.join();
        // Last: it writes what the trainer's final steps left.
        if let Some(board) = board {
            board.stop();
        }
        drop(locks);
        served.context("serving")?;
        if acting.is_err() {
            anyhow::bail!("the acting thread panicked");
        }
        tracing::info!("trainer joined; bye");
        Ok(())
    }
}

/// The replay store, reloaded from its log where there is one (`--replay-dir`, else the
/// checkpoint folder's `replay/`), and the log to go on appending to.
fn replay_store(options: &Options, stats: &Arc<Stats>) -> Result<(Replay, Option<Arc<LogWriter>>)> {
    let capacity = options.cfg.replay.capacity_steps;
    let mut replay = Replay::new(capacity);
    let Some(dir) = options.replay_folder() else { return Ok((replay, None)) };
    let (log, loaded) = ReplayLog::open(&dir, capacity, options.cfg.replay.zstd_level)?;
    for why in &loaded.dropped {
        tracing::warn!("replay log: {why}");
    }
    if let Some(e) = loaded.write_error {
        tracing::error!("replay log: {e}; serving on, new episodes are kept in memory only until it can write");
        *stats.replay_log_error.lock().expect("stats lock") = e;
    }
    let episodes = loaded.episodes.len();
    for ep in loaded.episodes {
        replay.add(ep);
    }
    // Steps that reached the log after the last checkpoint count too.
    let counted = Stats::get(&stats.steps_ingested).max(loaded.ingested);
    stats.steps_ingested.store(counted, Ordering::SeqCst);
    stats.count_replay(&replay);
    tracing::info!("replay log {}: reloaded {episodes} episodes, {} steps in replay", dir.display(), replay.steps());
    Ok((replay, Some(Arc::new(LogWriter::spawn(log, stats.clone())))))
}

/// Standard gRPC health (grpc.health.v1): SERVING for "" and "reswm.v1.Agent" while the
/// trainer is alive and the run is durable; NOT_SERVING once the trainer has failed,
/// while it is stalled, or while checkpoints or the replay log fail to reach the disk.
/// Acting still answers meanwhile, but a run whose training stopped, or that a restart
/// would not bring back whole, should not look healthy to a probe.
async fn report_health(health: tonic_health::server::HealthReporter, stats: Arc<Stats>, stall: Duration) {
    use tonic_health::ServingStatus;
    let mut last = None;
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    loop {
        tick.tick().await;
        let failed = stats.trainer().state == TrainerState::Failed;
        let status = if failed || stats.trainer_stalled(stall).is_some() || stats.not_durable().is_some() {
            ServingStatus::NotServing
        } else {
            ServingStatus::Serving
        };
        if last != Some(status) {
            health.set_service_status("", status).await;
            health.set_service_status(<AgentServer<AgentService> as tonic::server::NamedService>::NAME, status).await;
            last = Some(status);
        }
    }
}

/// tonic answers a method or service it does not know with UNIMPLEMENTED and no message;
/// this one says what the server does serve.
fn name_unimplemented<B>(mut response: http::Response<B>) -> http::Response<B> {
    let headers = response.headers_mut();
    let unimplemented = headers.get("grpc-status").is_some_and(|s| s == "12");
    if unimplemented && headers.get("grpc-message").is_none_or(|m| m.is_empty()) {
        headers.insert(
            "grpc-message",
            http::HeaderValue::from_static(
                "unknown method: this server serves reswm.v1.Agent (OpenSession, CloseSession, Act, Observe, \
                 Status, SaveCheckpoint, LoadCheckpoint, Predict) and grpc.health.v1.Health (Check, Watch)",
            ),
        );
    }
    response
}

/// Accepted connections with TCP_NODELAY: without it, a reply's small second write
/// waits for the client's delayed ACK (Linux delays it up to 40 ms).
fn incoming(listener: TcpListener) -> TcpIncoming {
    TcpIncoming::from(listener).with_nodelay(Some(true))
}
