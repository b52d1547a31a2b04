//! Seconds per full training step (world model + actor + critic) and peak memory, at
//! each preset, on pixels (64x64x3) and on vectors (dm-control cartpole's 5 floats).
//! Each row runs in a child process of its own, so its peak resident memory is its own.
//!
//!   cargo run --release --bin bench-train -- [--presets "tiny cpu dv3-small dv3-default"]
//!       [--obs pixels,vector] [--steps 5] [--threads 2] [--set key=value ...]
//!   cargo run --release --bin bench-train -- --wm-parts cpu/pixels   # seconds of fwd+bwd per world-model part
//!   cargo run --release --bin bench-train -- --norms cpu   # the conv stack's LayerNorm + SiLU, per feature map
//!
//! Besides the presets, `dv3-small` and `dv3-default` are the sizes of the DreamerV3
//! reference figures in issue 6 (laid over `cpu`): deter 200 / 512, MLP units 200 / 512,
//! CNN depth 16 / 32, batch 16 x 50 / 16 x 64. Our latent stays 32 Gaussian dims.
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use agent_server::config::Config;
use agent_server::learn::learner::Learner;
use agent_server::learn::replay::{assemble, Batch, Episode, Frames, Rng};
use agent_server::spec::{ActionSpace, EnvSpec, ObsSpec};

#[path = "common/flags.rs"]
mod flags;
use flags::{all, arg, dtype_name, has};

/// A preset name, or one of the DreamerV3 reference sizes, as a config.
fn config(name: &str, sets: &[String]) -> anyhow::Result<Config> {
    let extra: &[&str] = match name {
        "dv3-small" => &["model.deter=200", "model.mlp_units=200", "model.cnn_depth=16", "train.batch_size=16", "train.seq_len=50"],
        // At 512 units bfloat16 matmuls pay for their casts (at 200 they do not).
        "dv3-default" => &[
            "model.deter=512",
            "model.mlp_units=512",
            "model.cnn_depth=32",
            "train.batch_size=16",
            "train.seq_len=64",
            "model.dense_dtype=\"auto\"",
        ],
        _ => &[],
    };
    let preset = if extra.is_empty() { name } else { "cpu" };
    let mut all: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    all.extend(sets.iter().cloned());
    Config::load(preset, None, &all)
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

fn obs_spec(obs: &str) -> ObsSpec {
    match obs {
        "pixels" => ObsSpec::Pixels { height: 64, width: 64, channels: 3 },
        _ => ObsSpec::Vector { dim: 5 },
    }
}

/// Peak resident memory of this process, in bytes (VmHWM).
fn peak_rss() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

/// The config, a spec, one batch of random episodes and a fresh learner, seeded.
fn setup(name: &str, obs: &str, sets: &[String]) -> anyhow::Result<(Config, EnvSpec, Batch, Learner)> {
    let cfg = config(name, sets)?;
    tch::set_num_threads(arg("--threads", "2").parse()?);
    let spec = EnvSpec { obs: obs_spec(obs), action: ActionSpace::Box { low: vec![-1.0], high: vec![1.0] } };
    let (b, l) = (cfg.train.batch_size as usize, cfg.train.seq_len as usize);
    let mut rng = Rng::new(0);
    let eps: Vec<_> = (0..b).map(|_| (Arc::new(episode(&spec, l, &mut rng)), 0)).collect();
    let batch = assemble(&eps, l, &spec, cfg.device());
    tch::manual_seed(0);
    let learner = Learner::new(&cfg, &spec, None);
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
fn wm_parts(name: &str, obs: &str, steps: usize, sets: &[String]) -> anyhow::Result<()> {
    use agent_server::model::nets::preprocess;
    use tch::{Kind, Tensor};
    let (cfg, spec, batch, learner) = setup(name, obs, sets)?;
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

/// Forward + backward of the conv stack's channel LayerNorm + SiLU on each of the
/// encoder's feature maps for one batch of frames, beside SiLU alone on the same map
/// (the harness's own cost): the largest single term of a pixel step, and how its cost
/// per element depends on the channel count.
fn norms(name: &str, steps: usize, sets: &[String]) -> anyhow::Result<()> {
    use tch::{nn, Tensor};
    let cfg = config(name, sets)?;
    tch::set_num_threads(arg("--threads", "2").parse()?);
    let (n, kind) = (cfg.train.batch_size * cfg.train.seq_len, cfg.model.conv_dtype.kind());
    let vs = nn::VarStore::new(cfg.device());
    let time = |f: &dyn Fn() -> tch::Tensor| fwd_bwd_seconds(steps, f);
    println!(
        "| {name}, {n} frames, {} | channels | map | LayerNorm + SiLU ms | ns / element | SiLU alone ms | ns / element |",
        dtype_name(kind)
    );
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for i in 0..4 {
        let (c, side) = (cfg.model.cnn_depth << i, 64 >> (i + 1));
        let ln = nn::layer_norm(&vs.root() / format!("n{i}"), vec![c], Default::default());
        // NHWC, the layout `nets::channel_norm` normalises in.
        let x = Tensor::randn([n, side, side, c], (kind, cfg.device())).set_requires_grad(true);
        let (norm, silu) = (time(&|| x.apply(&ln).silu()), time(&|| x.silu()));
        let per = 1e9 / x.numel() as f64;
        println!("| | {c} | {side}x{side} | {:.1} | {:.2} | {:.1} | {:.2} |", norm * 1e3, norm * per, silu * 1e3, silu * per);
    }
    Ok(())
}

/// One row, in this process: a warm-up step, then `steps` timed ones.
fn child(name: &str, obs: &str, steps: usize, sets: &[String]) -> anyhow::Result<()> {
    let (cfg, spec, batch, mut learner) = setup(name, obs, sets)?;
    let (b, l) = (cfg.train.batch_size as usize, cfg.train.seq_len as usize);
    learner.train_step(&batch)?; // warm-up
    let start = Instant::now();
    let mut phases: BTreeMap<String, f64> = Default::default();
    for _ in 0..steps {
        for (k, v) in learner.train_step(&batch)? {
            if let Some(phase) = k.strip_prefix("time/") {
                *phases.entry(phase.to_string()).or_default() += v / steps as f64;
            }
        }
    }
    let per = start.elapsed().as_secs_f64() / steps as f64;
    let m = &cfg.model;
    let label = match spec.obs {
        ObsSpec::Pixels { .. } => "pixels 64x64x3",
        ObsSpec::Vector { .. } => "vector 5",
    };
    let phases: Vec<String> = phases.iter().map(|(k, v)| format!("{k}={v:.4}")).collect();
    println!(
        "ROW|{name}|{label}|{}/{}/{}|{b} x {l}|{} / {}|{per:.3}|{:.2}|{:.2}|{}",
        m.deter,
        m.mlp_units,
        m.cnn_depth,
        dtype_name(m.conv_dtype.kind()),
        dtype_name(m.dense_dtype.kind()),
        1.0 / per,
        peak_rss() as f64 / (1u64 << 30) as f64,
        phases.join(",")
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    agent_server::keep_freed_memory();
    let steps: usize = arg("--steps", "5").parse()?;
    let sets = all("--set");
    if let Some(one) = all("--wm-parts").first() {
        let (name, obs) = one.split_once('/').expect("--wm-parts preset/obs");
        if !has("--no-header") {
            println!("| preset | obs | conv / dense dtype | frames | ODL (f and f') | decoder | RSSM loop over the window |");
            println!("|---|---|---|---:|---:|---:|---:|");
        }
        return wm_parts(name, obs, steps, &sets);
    }
    if let Some(name) = all("--norms").first() {
        return norms(name, steps, &sets);
    }
    if let Some(one) = all("--child").first() {
        let (name, obs) = one.split_once('/').expect("--child preset/obs");
        return child(name, obs, steps, &sets);
    }
    let presets = arg("--presets", "tiny cpu");
    let obs = arg("--obs", "pixels,vector");
    println!("| preset | obs | deter/units/depth | batch x len | conv / dense dtype | s / step | grad steps / s | peak GiB |");
    println!("|---|---|---|---|---|---:|---:|---:|");
    let mut breakdown = Vec::new();
    for name in presets.split_whitespace() {
        config(name, &sets)?; // a bad name or --set fails here, once
        for o in obs.split(',') {
            let mut cmd = std::process::Command::new(std::env::current_exe()?);
            cmd.args(["--child", &format!("{name}/{o}"), "--steps", &steps.to_string()]);
            cmd.args(["--threads", &arg("--threads", "2")]);
            for s in &sets {
                cmd.args(["--set", s]);
            }
            let out = cmd.output()?;
            let text = String::from_utf8_lossy(&out.stdout);
            let Some(row) = text.lines().find_map(|l| l.strip_prefix("ROW|")) else {
                anyhow::bail!("{name}/{o} failed: {}", String::from_utf8_lossy(&out.stderr));
            };
            let cells: Vec<&str> = row.split('|').collect();
            println!("| {} |", cells[..8].join(" | "));
            breakdown.push((format!("{} {}", cells[0], cells[1]), cells[8].to_string()));
        }
    }
    // Where a step's time goes, per phase (seconds, mean over the timed steps).
    if let Some((_, first)) = breakdown.first() {
        let names: Vec<&str> = first.split(',').filter_map(|kv| kv.split_once('=')).map(|(k, _)| k).collect();
        println!("\n| preset, obs | {} |", names.join(" | "));
        println!("|---|{}", "---:|".repeat(names.len()));
        for (label, phases) in &breakdown {
            let cells: Vec<&str> = phases.split(',').filter_map(|kv| kv.split_once('=')).map(|(_, v)| v).collect();
            println!("| {label} | {} |", cells.join(" | "));
        }
    }
    Ok(())
}
