//! What a Dreamer checkpoint's world model says each discrete action is worth
//! (`learn/action_values.rs`), from the posterior states of its run's newest stored
//! episodes: one row per checkpoint, in units of the return scale S that divides the
//! actor's advantages. A range well under the noise means the imagined returns barely
//! depend on the action, so REINFORCE has little to climb. The state columns say how far
//! the first action moves the imagined state (after it, and at the horizon), in the
//! prior's standard deviations: near 0, the transition ignores the action.
//!
//! A second table says how hard each term of the actor's loss pulls on the actor
//! (`learn/actor_gradients.rs`): the return term's gradient, how much of it up to four batches
//! the size of a training step's agree on, and each regularizer's gradient with the share
//! of that signal it cancels.
//!
//!   cargo run --release -p agent-server --bin action-values -- --checkpoint RUN/ckpt --all
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Parser;

use agent_server::checkpoint::{self, Saved};
use agent_server::config::AgentKind;
use agent_server::learn::action_values::{action_values, summarize, Summary};
use agent_server::learn::actor_gradients::{actor_gradients, ActorGradients};
use agent_server::learn::learner::DreamerLearner;
use agent_server::learn::losses::observe;
use agent_server::learn::replay::assemble;
use agent_server::learn::replay::log::ReplayLog;
use agent_server::learn::trainer::Run;
use agent_server::spec::ActionSpace;

#[derive(Parser)]
#[command(about = "What a Dreamer checkpoint's world model says each discrete action is worth")]
struct Args {
    /// A checkpoint folder (ckpt-N), or a --checkpoint-dir (its latest; with --all, every
    /// checkpoint in it).
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long)]
    all: bool,
    /// The replay log to take states from (default: the checkpoint dir's replay).
    #[arg(long)]
    replay: Option<PathBuf>,
    /// How many of the newest stored episodes give start states.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..))]
    episodes: u32,
    /// Rollouts per start state and action.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(i64).range(1..))]
    seeds: i64,
}

fn main() {
    if let Err(err) = run() {
        eprintln!("action-values: error: {err:#}");
        std::process::exit(1);
    }
}

/// The checkpoints to read, oldest first, and the folder that holds them.
fn checkpoints(path: &Path, all: bool) -> Result<(Vec<PathBuf>, PathBuf)> {
    let latest = checkpoint::latest(path)?;
    if latest.is_none() {
        if !path.join("meta.toml").is_file() {
            bail!("{} is neither a checkpoint folder (ckpt-N) nor a checkpoint dir", path.display());
        }
        let dir = path.parent().context("a checkpoint folder has a parent")?;
        return Ok((vec![path.to_path_buf()], dir.into()));
    }
    let mut found: Vec<PathBuf> = if all {
        std::fs::read_dir(path)?
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                let name = p.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
                name.starts_with("ckpt-") && p.join("meta.toml").is_file()
            })
            .collect()
    } else {
        latest.into_iter().collect()
    };
    found.sort();
    Ok((found, path.to_path_buf()))
}

fn run() -> Result<()> {
    let args = Args::parse();
    let (paths, dir) = checkpoints(&args.checkpoint, args.all)?;
    let replay = args.replay.clone().unwrap_or_else(|| dir.join("replay"));
    let loaded = ReplayLog::read(&replay).with_context(|| format!("reading {}", replay.display()))?;
    let episodes: Vec<_> = loaded.episodes.iter().rev().take(args.episodes as usize).cloned().map(Arc::new).collect();
    if episodes.is_empty() {
        bail!("{} holds no stored episode", replay.display());
    }
    println!("| gradient steps | start states | S | range | noise | gain | π(best) | π(worst) | 1/n | state, step 1 | state, step H |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let mut per_action = vec![];
    let mut gradients: Vec<(u64, Option<ActorGradients>)> = vec![];
    for path in &paths {
        let saved = Saved::open(path)?;
        let cfg = saved.config.clone();
        let ActionSpace::Discrete { n } = saved.meta.spec.action else {
            bail!("action values are of discrete actions; {} acts in a box", path.display());
        };
        if cfg.agent != AgentKind::Dreamer {
            bail!("action values are of the world model; {} is of agent {}", path.display(), cfg.agent.name());
        }
        let run = Run::<DreamerLearner>::restore(path, &cfg)?;
        let len = cfg.train.seq_len as usize;
        let picks: Vec<_> = episodes
            .iter()
            .flat_map(|ep| (0..ep.len().saturating_sub(len) + 1).step_by(len).map(move |s| (ep.clone(), s)))
            .filter(|(ep, s)| s + len <= ep.len())
            .collect();
        if picks.is_empty() {
            bail!("the newest episodes are shorter than a window ({len} steps)");
        }
        let m = &run.learner.model;
        let (start, prev) = tch::no_grad(|| -> Result<_> {
            tch::manual_seed(0);
            let batch = assemble(&picks, len, &saved.meta.spec, tch::Device::Cpu);
            let roll = observe(m, &batch);
            let keep = (batch.valid.flatten(0, 1) * batch.cont.flatten(0, 1)).gt(0.5).nonzero().squeeze_dim(-1);
            if keep.size()[0] == 0 {
                bail!("the newest episodes have no state that continues to start from");
            }
            let start = roll.post.flatten_batch().rows(&keep);
            let prev = batch.prev_action.flatten(0, 1).index_select(0, &keep);
            Ok((start, prev))
        })?;
        let states = prev.size()[0];
        let s: Summary = tch::no_grad(|| -> Result<_> {
            let v = action_values(m, &start, &prev, &cfg.train, args.seeds)?;
            Ok(summarize(&v, run.learner.norm.scale()))
        })?;
        // Up to 4 sets the size of a training step's batch of start states; 2 halves where
        // there are fewer.
        let per_set = (cfg.train.batch_size * cfg.train.seq_len).min(states / 2);
        let sets = (states / per_set.max(1)).min(4);
        tch::manual_seed(1);
        let g = if states >= 2 { Some(actor_gradients(&run.learner, &start, &prev, sets, per_set)?) } else { None };
        gradients.push((saved.meta.gradient_steps, g));
        println!(
            "| {} | {} | {:.2} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            saved.meta.gradient_steps,
            states,
            run.learner.norm.scale(),
            s.range,
            s.noise,
            s.gain,
            s.p_best,
            s.p_worst,
            1.0 / n as f64,
            s.state_gap[0],
            s.state_gap[1]
        );
        per_action.push((saved.meta.gradient_steps, s.per_action));
    }
    let n = per_action.first().map_or(0, |(_, row)| row.len());
    println!("\nPer action: mean of Q̄_i − mean_j Q̄_j (in S) / mean π_i\n");
    println!("| gradient steps |{}", (0..n).map(|i| format!(" {i} |")).collect::<String>());
    println!("|---|{}", "---|".repeat(n));
    for (steps, row) in per_action {
        let cells: String = row.iter().map(|(q, p)| format!(" {q:+.3} / {p:.3} |")).collect();
        println!("| {steps} |{cells}");
    }
    println!("\nActor gradient by term (norms over the actor's parameters, one training step's; agreement: the share of the return term's that is signal; against: the share of that signal each regularizer cancels)\n");
    println!("| gradient steps | sets × states | returns | agreement | signal | entropy | KL | energy | entropy against | KL against | energy against | KL, energy trained |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (steps, g) in gradients {
        let Some(g) = g else {
            println!("| {steps} | one start state: no two sets | – | – | – | – | – | – | – | – | – | – |");
            continue;
        };
        let [e, k, en] = g.against;
        println!(
            "| {steps} | {} × {} | {:.2e} | {:.3} | {:.2e} | {:.2e} | {:.2e} | {:.2e} | {e:.3} | {k:.3} | {en:.3} | {} |",
            g.sets,
            g.states,
            g.returns,
            g.agreement,
            g.signal,
            g.entropy,
            g.kl,
            g.energy,
            if g.regularized { "yes" } else { "no" }
        );
    }
    Ok(())
}
