//! Seconds per full training step (world model + actor + critic) and peak memory, at
//! each preset, on pixels (64x64x3) and on vectors (dm-control cartpole's 5 floats),
//! with where a step's time goes (the learner's `time/*` phases). Each row runs in a
//! child process of its own, so its peak resident memory is its own.
//!
//!   cargo run --release -p reswm-bench --bin bench-train -- [--presets "tiny cpu dv3-small dv3-default"]
//!       [--obs pixels,vector] [--steps 5] [--threads 2] [--set key=value ...]
//!   cargo run --release -p reswm-bench --bin bench-train -- --wm-parts cpu/pixels
//!
//! Besides the presets, `dv3-small` and `dv3-default` are the DreamerV3 reference sizes
//! of `sizes.toml`. `--wm-parts` times forward + backward of each world-model part alone
//! (ODL, decoder, the RSSM loop): the profile under the phase table's `wm_*` columns.
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use agent_server::config::Config;
use agent_server::learn::learner::DreamerLearner;
use agent_server::learn::replay::{assemble, Batch, Episode, Frames};
use agent_server::rng::Rng;
use agent_server::spec::{ActionSpace, EnvSpec, ObsSpec};
use clap::Parser;
use reswm_bench::{config, dtype_name, proc_bytes};
use serde::{Deserialize, Serialize};

#[derive(Parser)]
#[command(about = "Seconds per training step and peak memory, per preset")]
struct Args {
    /// Presets or reference sizes, space-separated.
    #[arg(long, default_value = "tiny cpu")]
    presets: String,
    /// Observation kinds, comma-separated: pixels, vector.
    #[arg(long, default_value = "pixels,vector")]
    obs: String,
    /// Timed steps per row, after one warm-up step.
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Config override for every row (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Only the world-model parts' forward + backward, for one PRESET/OBS.
    #[arg(long, value_name = "PRESET/OBS")]
    wm_parts: Option<String>,
    /// With --wm-parts: print the row without the table header.
    #[arg(long)]
    no_header: bool,
    /// One row in this process, printed as JSON (how the parent runs each row).
    #[arg(long, hide = true, value_name = "PRESET/OBS")]
    child: Option<String>,
}

/// One row, as a child process reports it.
#[derive(Serialize, Deserialize)]
struct Row {
    name: String,
    obs: String,
    sizes: String,
    batch: String,
    dtypes: String,
    seconds: f64,
    peak_gib: f64,
    phases: BTreeMap<String, f64>,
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
        carried: None,
    }
}

fn obs_spec(obs: &str) -> ObsSpec {
    match obs {
        "pixels" => ObsSpec::Pixels { height: 64, width: 64, channels: 3 },
        _ => ObsSpec::Vector { dim: 5 },
    }
}

/// The config, a spec, one batch of random episodes and a fresh learner, seeded.
fn setup(name: &str, obs: &str, args: &Args) -> anyhow::Result<(Config, EnvSpec, Batch, DreamerLearner)> {
    let cfg = config(name, &args.sets)?;
    tch::set_num_threads(args.threads);
    let spec = EnvSpec { obs: obs_spec(obs), action: ActionSpace::Box { low: vec![-1.0], high: vec![1.0] } };
    let (b, l) = (cfg.train.batch_size as usize, cfg.train.seq_len as usize);
    let mut rng = Rng::new(0);
    let eps: Vec<_> = (0..b).map(|_| (Arc::new(episode(&spec, l, &mut rng)), 0)).collect();
    let batch = assemble(&eps, l, &spec, cfg.device());
    tch::manual_seed(0);
    let learner = DreamerLearner::new(&cfg, &spec, None);
    Ok((cfg, spec, batch, learner))
}

/// Seconds per forward + backward of `f`'s output summed, after one warm-up.
fn fwd_bwd_seconds(steps: usize, f: &dyn Fn() -> tch::Tensor) -> f64 {
    f().sum(tch::Kind::Float).backward();
    let start = Instant::now();
    for _ in 0..steps {
        f().sum(tch::Kind::Float).backward();
    }
    start.elapsed().as_secs_f64() / steps as f64
}

/// Forward + backward of each part of the world model alone, on one batch: the
/// profile behind the phase table (`--wm-parts preset/obs`).
fn wm_parts(name: &str, obs: &str, args: &Args) -> anyhow::Result<()> {
    use agent_server::model::nets::preprocess;
    use tch::{Kind, Tensor};
    let (cfg, spec, batch, learner) = setup(name, obs, args)?;
    let steps = args.steps;
    let (b, l) = (cfg.train.batch_size as usize, cfg.train.seq_len as usize);
    let m = &learner.model;
    let n = (b * l) as i64;
    let flat = |t: &Tensor| {
        let mut s = vec![n];
        s.extend_from_slice(&t.size()[2..]);
        preprocess(&t.reshape(s.as_slice()), &spec.obs)
    };
    let (o, p) = (flat(&batch.obs), flat(&batch.prev_obs));
    let feat_dim = cfg.model.deter + cfg.model.stoch;
    let feat = Tensor::randn([n, feat_dim], (Kind::Float, cfg.device())).set_requires_grad(true);
    let time = |f: &dyn Fn() -> tch::Tensor| fwd_bwd_seconds(steps, f);
    let odl = time(&|| m.odl.forward(&o, &p));
    let decoder = time(&|| m.decode(&feat));
    let embed = m.odl.forward(&o, &p).detach().view([b as i64, l as i64, -1]);
    let rssm = time(&|| {
        let mut state = m.rssm.initial(b as i64, cfg.device());
        let mut out = Vec::new();
        for t in 0..l as i64 {
            let prior = m.rssm.img_step(&state, &batch.prev_input.select(1, t), true);
            state = m.rssm.obs_step(&prior, &embed.select(1, t), true);
            out.push(state.feat());
        }
        Tensor::stack(&out, 0)
    });
    let (conv, dense) = (dtype_name(cfg.model.conv_dtype.kind()), dtype_name(cfg.model.dense_dtype.kind()));
    println!("| {name} | {obs} | {conv} / {dense} | {n} | {odl:.3} | {decoder:.3} | {rssm:.3} |");
    Ok(())
}

/// One row, in this process: a warm-up step, then `steps` timed ones.
fn child(name: &str, obs: &str, args: &Args) -> anyhow::Result<()> {
    let (cfg, spec, batch, mut learner) = setup(name, obs, args)?;
    learner.train_step(&batch)?; // warm-up
    let start = Instant::now();
    let mut phases: BTreeMap<String, f64> = Default::default();
    for _ in 0..args.steps {
        for (k, v) in learner.train_step(&batch)? {
            if let Some(phase) = k.strip_prefix("time/") {
                *phases.entry(phase.to_string()).or_default() += v / args.steps as f64;
            }
        }
    }
    let m = &cfg.model;
    let row = Row {
        name: name.into(),
        obs: match spec.obs {
            ObsSpec::Pixels { .. } => "pixels 64x64x3".into(),
            ObsSpec::Vector { .. } => "vector 5".into(),
        },
        sizes: format!("{}/{}/{}", m.deter, m.mlp_units, m.cnn_depth),
        batch: format!("{} x {}", cfg.train.batch_size, cfg.train.seq_len),
        dtypes: format!("{} / {}", dtype_name(m.conv_dtype.kind()), dtype_name(m.dense_dtype.kind())),
        seconds: start.elapsed().as_secs_f64() / args.steps as f64,
        peak_gib: proc_bytes("VmHWM") as f64 / (1u64 << 30) as f64,
        phases,
    };
    println!("{}", serde_json::to_string(&row)?);
    Ok(())
}

fn main() -> anyhow::Result<()> {
    agent_server::keep_freed_memory();
    let args = Args::parse();
    if let Some(one) = &args.wm_parts {
        let (name, obs) = one.split_once('/').ok_or_else(|| anyhow::anyhow!("--wm-parts takes PRESET/OBS"))?;
        if !args.no_header {
            println!(
                "| preset | obs | conv / dense dtype | frames | ODL (f and f') | decoder | RSSM loop over the window |"
            );
            println!("|---|---|---|---:|---:|---:|---:|");
        }
        return wm_parts(name, obs, &args);
    }
    if let Some(one) = &args.child {
        let (name, obs) = one.split_once('/').ok_or_else(|| anyhow::anyhow!("--child takes PRESET/OBS"))?;
        return child(name, obs, &args);
    }
    println!("| preset | obs | deter/units/depth | batch x len | conv / dense dtype | s / step | grad steps / s | peak GiB |");
    println!("|---|---|---|---|---|---:|---:|---:|");
    let mut rows = Vec::new();
    for name in args.presets.split_whitespace() {
        config(name, &args.sets)?; // a bad name or --set fails here, once
        for o in args.obs.split(',') {
            if !["pixels", "vector"].contains(&o) {
                anyhow::bail!("--obs takes pixels and vector, got {o:?}");
            }
            let mut cmd = std::process::Command::new(std::env::current_exe()?);
            cmd.args(["--child", &format!("{name}/{o}"), "--steps", &args.steps.to_string()]);
            cmd.args(["--threads", &args.threads.to_string()]);
            for s in &args.sets {
                cmd.args(["--set", s]);
            }
            let out = cmd.output()?;
            let text = String::from_utf8_lossy(&out.stdout);
            let Some(row) = text.lines().find_map(|l| serde_json::from_str::<Row>(l).ok()) else {
                anyhow::bail!("{name}/{o} failed: {}", String::from_utf8_lossy(&out.stderr));
            };
            println!(
                "| {} | {} | {} | {} | {} | {:.3} | {:.2} | {:.2} |",
                row.name,
                row.obs,
                row.sizes,
                row.batch,
                row.dtypes,
                row.seconds,
                1.0 / row.seconds,
                row.peak_gib
            );
            rows.push(row);
        }
    }
    // Where a step's time goes, per phase (seconds, mean over the timed steps).
    if let Some(first) = rows.first() {
        let names: Vec<&String> = first.phases.keys().collect();
        println!("\n| preset, obs | {} |", names.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(" | "));
        println!("|---|{}", "---:|".repeat(names.len()));
        for row in &rows {
            let cells: Vec<String> =
                names.iter().map(|k| format!("{:.4}", row.phases.get(*k).unwrap_or(&f64::NAN))).collect();
            println!("| {} {} | {} |", row.name, row.obs, cells.join(" | "));
        }
    }
    Ok(())
}
