//! `agent-server`: serves one ResWM agent over gRPC.
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Parser;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Server;

use agent_server::auth;
use agent_server::config::Config;
use agent_server::learn::learner::Learner;
use agent_server::pb::agent_server::AgentServer;
use agent_server::pb::TrainerState;
use agent_server::service::AgentService;
use agent_server::stats::Stats;

/// gRPC agent server holding a ResWM (residual-action world model) agent.
///
/// Clients open a session with their env's spec, then alternate Act (observation in,
/// action out) and Observe (reward, terminated, truncated). The server stores every
/// training session's episodes and trains the model in a background thread.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// Address to listen on. Loopback by default; any other address needs --allow-remote.
    #[arg(long, default_value = "127.0.0.1:50051")]
    addr: SocketAddr,

    /// Listen on a non-loopback address. Needs a token (--token-file or $RESWM_TOKEN),
    /// which every Agent call must then carry.
    #[arg(long)]
    allow_remote: bool,

    /// File holding the shared token (at least 16 characters). Without it, $RESWM_TOKEN
    /// is used where set. With a token, calls without it get UNAUTHENTICATED.
    #[arg(long)]
    token_file: Option<PathBuf>,

    /// Largest request the server decodes, in bytes (bigger ones get OUT_OF_RANGE).
    #[arg(long, default_value_t = 64 << 20)]
    max_message_bytes: usize,

    /// Built-in presets: a model size (tiny for tests, cpu, paper), optionally followed
    /// by task presets (dmc-vision, dmc-proprio, atari), e.g. --preset cpu,dmc-proprio.
    #[arg(long, default_value = "cpu")]
    preset: String,

    /// TOML file laid over the preset (same keys, any subset).
    #[arg(long)]
    config: Option<PathBuf>,

    /// Override one config value, e.g. --set train.batch_size=8 or --set model.variant=absolute
    /// (variants: full, absolute, no-odl, no-reg; repeatable; applied last).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,

    /// Shortcut for --set seed=N.
    #[arg(long)]
    seed: Option<u64>,

    /// Shortcut for --set model.variant=...: full, absolute, no-odl or no-reg.
    #[arg(long)]
    variant: Option<String>,

    /// Shortcut for --set device=...: cpu, cuda or auto.
    #[arg(long)]
    device: Option<String>,

    /// Folder for checkpoints. If it holds one, the server resumes from it (weights,
    /// optimiser state, counters; replay is not saved). A final one is written at exit.
    #[arg(long)]
    checkpoint_dir: Option<PathBuf>,

    /// Print the resolved config as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

fn main() {
    agent_server::keep_freed_memory();
    // Errors as one readable line (with their causes), not a backtrace.
    if let Err(err) = run() {
        eprintln!("agent-server: error: {err:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let args = Args::parse();
    let mut sets = args.sets.clone();
    if let Some(seed) = args.seed {
        sets.push(format!("seed={seed}"));
    }
    if let Some(variant) = &args.variant {
        sets.push(format!("model.variant=\"{variant}\""));
    }
    if let Some(device) = &args.device {
        sets.push(format!("device=\"{device}\""));
    }
    let cfg = Config::load(&args.preset, args.config.as_deref(), &sets)?;
    if args.print_config {
        print!("{}", cfg.to_toml());
        return Ok(());
    }
    let token = auth::load_token(args.token_file.as_deref())?;
    if !args.addr.ip().is_loopback() {
        if !args.allow_remote {
            bail!("refusing to listen on {} (not loopback) without --allow-remote", args.addr);
        }
        if token.is_none() {
            bail!(
                "listening on {} needs a shared token: put it in a file named by --token-file, or in ${}",
                args.addr,
                auth::TOKEN_ENV
            );
        }
    }
    tracing::info!("config:\n{}", cfg.to_toml());

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let limits = Limits { max_message_bytes: args.max_message_bytes, token };
    runtime.block_on(serve(args.addr, cfg, args.checkpoint_dir, limits))
}

struct Limits {
    max_message_bytes: usize,
    token: Option<String>,
}

async fn serve(addr: SocketAddr, cfg: Config, checkpoint_dir: Option<PathBuf>, limits: Limits) -> Result<()> {
    let stats = Arc::new(Stats::default());
    let resumed = match checkpoint_dir.as_deref().map(Learner::latest).transpose()?.flatten() {
        Some(path) => {
            let (learner, counters) =
                Learner::load(&path, &cfg).with_context(|| format!("resuming from {}", path.display()))?;
            tracing::info!("resuming from {}: {counters:?}", path.display());
            stats.restore(&counters);
            Some((learner, counters))
        }
        None => None,
    };
    let (service, running) = AgentService::start(&cfg, stats.clone(), checkpoint_dir, resumed);
    let (health, health_service) = tonic_health::server::health_reporter();
    tokio::spawn(report_health(health, stats));

    // Handlers first: a supervisor may send SIGTERM as soon as it reads "listening on",
    // and a signal that arrives before tokio has a listener for it would be lost (or kill
    // the process without its final checkpoint).
    let shutdown = shutdown_signal()?;
    let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("binding {addr}"))?;
    let local = listener.local_addr()?;
    // Tests and scripts wait for this exact line.
    tracing::info!("listening on {local}");
    Server::builder()
        // Health stays open to probes without the token; it tells only SERVING or not.
        .add_service(health_service)
        .add_service(InterceptedService::new(
            AgentServer::new(service).max_decoding_message_size(limits.max_message_bytes),
            auth::CheckToken::new(limits.token),
        ))
        .serve_with_incoming_shutdown(incoming(listener), shutdown)
        .await?;
    tracing::info!("shutting down: joining the trainer");
    // The service (and with it the engine's last handle) is gone once serve returns.
    running.join().ok();
    tracing::info!("trainer joined; bye");
    Ok(())
}

/// Standard gRPC health (grpc.health.v1): SERVING for "" and "reswm.v1.Agent" while the
/// trainer is alive, NOT_SERVING once it has failed (acting still answers, but a run
/// whose training stopped should not look healthy to a probe).
async fn report_health(health: tonic_health::server::HealthReporter, stats: Arc<Stats>) {
    use tonic_health::ServingStatus;
    let mut last = None;
    let mut tick = tokio::time::interval(std::time::Duration::from_millis(250));
    loop {
        tick.tick().await;
        let status = match stats.trainer().state {
            TrainerState::Failed => ServingStatus::NotServing,
            _ => ServingStatus::Serving,
        };
        if last != Some(status) {
            health.set_service_status("", status).await;
            health.set_service_status(<AgentServer<AgentService> as tonic::server::NamedService>::NAME, status).await;
            last = Some(status);
        }
    }
}

/// Accepted connections with TCP_NODELAY: without it, a reply's small second write
/// waits for the client's delayed ACK, about 40 ms on Linux, in ~1% of calls.
fn incoming(listener: tokio::net::TcpListener) -> tonic::transport::server::TcpIncoming {
    tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// Resolves at SIGTERM or SIGINT; both are registered before this returns.
fn shutdown_signal() -> Result<impl std::future::Future<Output = ()>> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).context("SIGTERM handler")?;
    let mut int = signal(SignalKind::interrupt()).context("SIGINT handler")?;
    Ok(async move {
        tokio::select! {
            _ = term.recv() => tracing::info!("SIGTERM"),
            _ = int.recv() => tracing::info!("SIGINT"),
        }
    })
}
