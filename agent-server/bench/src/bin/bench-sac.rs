//! Seconds per update of the model-free plug-in agents (sac, rad, deepmdp), without and
//! with the ResWM module, at a preset's sizes on random 64x64x3 frames (76x76 for rad,
//! which crops them to 64), and what 100K env steps cost at an action repeat: one update
//! per agent step, so 100K / repeat updates (the env and acting not counted).
//!
//!   cargo run --release -p reswm-bench --bin bench-sac -- [--preset cpu] [--updates 10] [--repeat 8]
use std::sync::Arc;
use std::time::Instant;

use agent_server::agent::Learner;
use agent_server::config::{AgentKind, Config, Variant};
use agent_server::learn::replay::{Episode, Frames};
use agent_server::learn::sac::SacLearner;
use agent_server::rng::Rng;
use agent_server::spec::{ActionSpace, EnvSpec, ObsSpec};
use clap::Parser;

#[derive(Parser)]
#[command(about = "Seconds per update of the plug-in agents")]
struct Args {
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Timed updates per row, after two warm-up ones.
    #[arg(long, default_value_t = 10)]
    updates: usize,
    /// Action repeat for the wall-clock column (RAD's for cartpole: 8).
    #[arg(long, default_value_t = 8)]
    repeat: u64,
    /// libtorch intra-op threads (the trainer's: train.threads).
    #[arg(long, default_value_t = 1)]
    threads: i32,
    /// Config override for every row (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    tch::set_num_threads(args.threads);
    let phases = ["crop", "target", "critic_forward", "critic_backward", "actor"];
    println!(
        "| agent | variant | frames | batch | conv dtype | s / update | h per 100K env steps (repeat {}) | {} |",
        args.repeat,
        phases.map(|p| format!("{p} s")).join(" | ")
    );
    println!("|---|---|---|---:|---|---:|---:|{}", "---:|".repeat(phases.len()));
    for agent in [AgentKind::Sac, AgentKind::Rad, AgentKind::Deepmdp] {
        for variant in [Variant::Absolute, Variant::Full] {
            // The agent goes in before the sets, so that its defaults (the head) follow it.
            let sets: Vec<String> =
                [format!("agent=\"{}\"", agent.name())].into_iter().chain(args.sets.clone()).collect();
            let mut cfg = Config::load(&args.preset, None, &sets)?;
            cfg.model.variant = variant;
            let side = if agent == AgentKind::Rad { cfg.sac.crop + 12 } else { cfg.sac.crop };
            let spec = EnvSpec {
                obs: ObsSpec::Pixels { height: side, width: side, channels: 3 },
                action: ActionSpace::Box { low: vec![-1.0; 6], high: vec![1.0; 6] },
            };
            let learner = SacLearner::build(&cfg, &spec, None);
            let mut rng = Rng::new(0);
            let len = 200usize;
            let px = (side * side * 3) as usize;
            let ep = Arc::new(Episode {
                obs: Frames::U8((0..(len + 1) * px).map(|_| rng.next_u64() as u8).collect()),
                actions: vec![0.1; 6 * len],
                inputs: vec![0.1; 6 * len],
                rewards: vec![0.5; len],
                terminated: false,
                truncated: true,
                carried: None,
            });
            let b = cfg.sac.batch_size;
            let picks: Vec<_> = (0..b).map(|_| (ep.clone(), rng.below(len as u64) as usize)).collect();
            let batch = learner.assemble(&picks);
            let mut learner = learner;
            for _ in 0..2 {
                learner.train_step(&batch)?;
            }
            let start = Instant::now();
            let mut spent = std::collections::BTreeMap::<String, f64>::new();
            for _ in 0..args.updates {
                for (k, v) in learner.train_step(&batch)? {
                    if let Some(p) = k.strip_prefix("time/") {
                        *spent.entry(p.to_string()).or_default() += v / args.updates as f64;
                    }
                }
            }
            let per = start.elapsed().as_secs_f64() / args.updates as f64;
            // The actor's phase is the mean over all updates (it runs every actor_update_every).
            let cells: Vec<String> = phases.iter().map(|p| format!("{:.3}", spent.get(*p).unwrap_or(&0.0))).collect();
            println!(
                "| {} | {} | {side}x{side} | {b} | {:?} | {per:.3} | {:.2} | {} |",
                agent.name(),
                variant.name(),
                cfg.model.conv_dtype.kind(),
                per * (100_000 / args.repeat) as f64 / 3600.0,
                cells.join(" | ")
            );
        }
    }
    Ok(())
}
