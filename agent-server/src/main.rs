//! `agent-server`: serves one ResWM agent over gRPC.
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;

use agent_server::auth;
use agent_server::config::Config;
use agent_server::server::{self, Options};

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
    /// (variants: full, absolute, no-odl, no-reg, plain; repeatable; applied last).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,

    /// Shortcut for --set seed=N.
    #[arg(long)]
    seed: Option<u64>,

    /// Shortcut for --set model.variant=...: full, absolute, no-odl, no-reg or plain.
    #[arg(long)]
    variant: Option<String>,

    /// Shortcut for --set agent=...: dreamer (the world model), or a model-free pixel agent
    /// the ResWM module plugs into: sac, rad or deepmdp (their settings: [sac]).
    #[arg(long)]
    agent: Option<String>,

    /// Shortcut for --set device=...: cpu, cuda or auto.
    #[arg(long)]
    device: Option<String>,

    /// Folder for checkpoints. If it holds one, the server resumes from it (weights,
    /// optimiser state, return normaliser, sampler, counters), and from the replay log
    /// in CHECKPOINT_DIR/replay. A final checkpoint is written at exit.
    #[arg(long)]
    checkpoint_dir: Option<PathBuf>,

    /// Folder for the replay log (default: CHECKPOINT_DIR/replay). Every stored episode,
    /// and an open one's steps every replay.flush_every steps, are written there, and a
    /// start reloads them.
    #[arg(long)]
    replay_dir: Option<PathBuf>,

    /// Folder for TensorBoard event files: losses, train ratio, gradient steps/s, Act
    /// latency, replay size, and every training episode's return, length and control
    /// metrics (`tensorboard --logdir DIR`).
    #[arg(long)]
    logdir: Option<PathBuf>,

    /// Seconds between TensorBoard writes (with --logdir).
    #[arg(long, default_value_t = 10.0)]
    log_every_s: f64,

    /// Shut down (as at SIGTERM, final checkpoint included) once the process that started
    /// this one exits, however it exits: for supervisors such as the Python runner, whose
    /// SIGKILL would otherwise leave this server running on without clients.
    #[arg(long)]
    exit_with_parent: bool,

    /// --exit-with-parent for a parent named by its pid, as a supervisor passes its own:
    /// where that process died before this one read its parent, the bare flag would wait on
    /// the process it was handed to (init), while this shuts down at once.
    #[arg(long, value_name = "PID")]
    parent_pid: Option<u32>,

    /// Seconds a start waits for another agent-server to let go of the checkpoint or
    /// replay folder (one still writing its final checkpoint) before it gives up.
    #[arg(long, default_value_t = 30.0)]
    folder_wait_s: f64,

    /// Print the resolved config as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

fn main() {
    agent_server::keep_freed_memory();
    // Errors as one readable line (with their causes), not a backtrace.
    if let Err(err) = run() {
        // Not eprintln!, which panics where stderr is a pipe nobody reads any more.
        let _ = writeln!(std::io::stderr(), "agent-server: error: {err:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        // Where the reader of stderr is gone (a killed supervisor's pipe), a failed write
        // would otherwise be reported by eprintln!, whose panic takes down the thread that
        // logged: the trainer, or the shutdown that writes the final checkpoint.
        .log_internal_errors(false)
        .init();
    let args = Args::parse();
    let mut sets = args.sets.clone();
    if let Some(seed) = args.seed {
        sets.push(format!("seed={seed}"));
    }
    if let Some(variant) = &args.variant {
        sets.push(format!("model.variant=\"{variant}\""));
    }
    if let Some(agent) = &args.agent {
        sets.push(format!("agent=\"{agent}\""));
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

    let options = Options {
        cfg,
        checkpoint_dir: args.checkpoint_dir,
        replay_dir: args.replay_dir,
        token,
        max_message_bytes: args.max_message_bytes,
        logdir: args.logdir,
        log_every: std::time::Duration::try_from_secs_f64(args.log_every_s)
            .ok()
            .filter(|d| !d.is_zero())
            .context("--log-every-s must be a positive number of seconds")?,
        folder_wait: std::time::Duration::try_from_secs_f64(args.folder_wait_s)
            .context("--folder-wait-s must be a number of seconds, 0 or more")?,
    };
    let runtime =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("tokio runtime")?;
    runtime.block_on(async {
        // Handlers first: a supervisor may send SIGTERM as soon as it reads "listening on",
        // and a signal that arrives before tokio listens for it would be lost (or kill the
        // process without its final checkpoint).
        let parent = match args.parent_pid {
            Some(pid) => Some(pid),
            None if args.exit_with_parent => Some(std::os::unix::process::parent_id()),
            None => None,
        };
        let shutdown = shutdown_signal(parent)?;
        let listener =
            tokio::net::TcpListener::bind(args.addr).await.with_context(|| format!("binding {}", args.addr))?;
        server::run(listener, options, shutdown).await
    })
}

/// Resolves at SIGTERM or SIGINT (both registered before this returns), and once the
/// process `parent` is no longer this one's parent.
fn shutdown_signal(parent: Option<u32>) -> Result<impl std::future::Future<Output = ()>> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).context("SIGTERM handler")?;
    let mut int = signal(SignalKind::interrupt()).context("SIGINT handler")?;
    if parent == Some(1) {
        tracing::warn!("--exit-with-parent: the parent is init already, so there is no exit to wait for");
    }
    Ok(async move {
        let orphaned = async {
            let Some(parent) = parent else {
                return std::future::pending().await;
            };
            // Polled, not PR_SET_PDEATHSIG: that fires when the parent's *thread* exits,
            // and a Python runner may start servers from threads that end before it does.
            let mut tick = tokio::time::interval(std::time::Duration::from_millis(500));
            while std::os::unix::process::parent_id() == parent {
                tick.tick().await;
            }
        };
        tokio::select! {
            _ = term.recv() => tracing::info!("SIGTERM"),
            _ = int.recv() => tracing::info!("SIGINT"),
            _ = orphaned => tracing::warn!(
                "the process that started this server (pid {}) is gone: shutting down",
                parent.unwrap_or_default()
            ),
        }
    })
}
