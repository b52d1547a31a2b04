//! Seconds per full training step (world model + actor + critic) at each preset,
//! on pixels (64x64x3) and on vectors (dm-control cartpole's 5 floats).
//!
//!   cargo run --release --bin bench-train -- [--presets "tiny cpu cpu,dmc-proprio"] [--steps 5] [--threads 2]
use std::sync::Arc;
use std::time::Instant;

use agent_server::config::Config;
use agent_server::learn::learner::Learner;
use agent_server::learn::replay::{assemble, Episode, Frames, Rng};
use agent_server::spec::{ActionSpace, EnvSpec, ObsSpec};

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
        .unwrap_or_else(|| default.to_string())
}

fn episode(spec: &EnvSpec, len: usize, rng: &mut Rng) -> Episode {
    let n = spec.obs.numel() * (len + 1);
    let a = spec.action.dim() as usize;
    let obs = match spec.obs {
        ObsSpec::Pixels { .. } => Frames::U8((0..n).map(|_| rng.below(256) as u8).collect()),
        ObsSpec::Vector { .. } => Frames::F32((0..n).map(|_| rng.below(2000) as f32 / 1000.0 - 1.0).collect()),
    };
    let acts: Vec<f32> = (0..len * a).map(|_| rng.below(2000) as f32 / 1000.0 - 1.0).collect();
    Episode {
        obs,
        actions: acts.clone(),
        inputs: acts,
        rewards: (0..len).map(|_| rng.below(100) as f32 / 100.0).collect(),
        terminated: false,
        truncated: true,
    }
}

fn main() -> anyhow::Result<()> {
    let presets = arg("--presets", "tiny cpu");
    let steps: usize = arg("--steps", "5").parse()?;
    let threads: i32 = arg("--threads", "2").parse()?;
    tch::set_num_threads(threads);
    println!("| preset | obs | batch x len | horizon | s / step | grad steps / s |");
    println!("|---|---|---|---|---|---|");
    let mut breakdown = Vec::new();
    for preset in presets.split_whitespace() {
        let cfg = Config::load(preset, None, &[])?;
        for (label, obs) in [
            ("pixels 64x64x3", ObsSpec::Pixels { height: 64, width: 64, channels: 3 }),
            ("vector 5", ObsSpec::Vector { dim: 5 }),
        ] {
            let spec = EnvSpec { obs, action: ActionSpace::Box { low: vec![-1.0], high: vec![1.0] } };
            let (b, l) = (cfg.train.batch_size as usize, cfg.train.seq_len as usize);
            let mut rng = Rng::new(0);
            let eps: Vec<_> = (0..b).map(|_| (Arc::new(episode(&spec, l, &mut rng)), 0)).collect();
            let batch = assemble(&eps, l, &spec, cfg.device());
            tch::manual_seed(0);
            let mut learner = Learner::new(&cfg, &spec, None);
            learner.train_step(&batch)?; // warm-up
            let start = Instant::now();
            let mut phases: std::collections::BTreeMap<String, f64> = Default::default();
            for _ in 0..steps {
                for (k, v) in learner.train_step(&batch)? {
                    if let Some(phase) = k.strip_prefix("time/") {
                        *phases.entry(phase.to_string()).or_default() += v / steps as f64;
                    }
                }
            }
            let per = start.elapsed().as_secs_f64() / steps as f64;
            println!("| {preset} | {label} | {b} x {l} | {} | {per:.3} | {:.2} |", cfg.train.horizon, 1.0 / per);
            breakdown.push((format!("{preset} {label}"), phases));
        }
    }
    // Where a step's time goes, per phase (seconds, mean over the timed steps).
    if let Some((_, first)) = breakdown.first() {
        let names: Vec<&String> = first.keys().collect();
        println!("\n| preset, obs | {} |", names.iter().map(|n| n.as_str()).collect::<Vec<_>>().join(" | "));
        println!("|---|{}", "---:|".repeat(names.len()));
        for (label, phases) in &breakdown {
            let cells: Vec<String> = names.iter().map(|n| format!("{:.3}", phases[*n])).collect();
            println!("| {label} | {} |", cells.join(" | "));
        }
    }
    Ok(())
}
