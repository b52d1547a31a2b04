//! The acting forward pass alone (ODL → RSSM posterior → residual actor), without
//! gRPC or the engine: the floor under `Act`'s latency. No autograd, `act.threads`
//! intra-op threads, as the acting thread runs it. Two columns: the whole pass, and
//! what an `Act` waits for once the engine prepared its step ahead (the prior and
//! `f'(o_{t-1})`, computed after the previous reply; `ResWm::prepare`).
//!
//!   cargo run --release -p reswm-bench --bin bench-act -- [--preset cpu] [--iters 300] [--set key=value ...]
use std::time::Instant;

use agent_server::config::Config;
use agent_server::model::{self, ActInput, ActOutput};
use agent_server::spec::{ActionSpace, EnvSpec, ObsSpec};
use tch::{Device, Kind, Tensor};

use clap::Parser;
use reswm_bench::{dtype_name, percentile};

#[derive(Parser)]
#[command(about = "The acting forward pass alone, whole and prepared ahead")]
struct Args {
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Timed passes per row.
    #[arg(long, default_value_t = 300)]
    iters: usize,
    /// Config override (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

fn main() -> anyhow::Result<()> {
    agent_server::keep_freed_memory();
    let Args { preset, iters, sets } = Args::parse();
    let cfg = Config::load(&preset, None, &sets)?;
    tch::set_num_threads(cfg.act.threads);
    println!(
        "| preset | obs | conv / dense dtype | sessions per pass | whole pass p50 ms | p99 ms | prepared ahead p50 ms | p99 ms | µs per session (prepared, p50) |"
    );
    println!("|---|---|---|---:|---:|---:|---:|---:|---:|");
    for (label, obs) in [
        ("pixels 64x64x3", ObsSpec::Pixels { height: 64, width: 64, channels: 3 }),
        ("vector 5", ObsSpec::Vector { dim: 5 }),
    ] {
        let spec = EnvSpec { obs: obs.clone(), action: ActionSpace::Box { low: vec![-1.0], high: vec![1.0] } };
        tch::manual_seed(0);
        let (_vs, m) = model::build(&cfg.model, &spec, Device::Cpu);
        for b in [1i64, 8, 32] {
            let mut shape = vec![b];
            shape.extend(obs.shape().iter().map(|&d| d as i64));
            let o = match obs {
                ObsSpec::Pixels { .. } => Tensor::randint(256, shape.as_slice(), (Kind::Uint8, Device::Cpu)),
                ObsSpec::Vector { .. } => Tensor::randn(shape.as_slice(), (Kind::Float, Device::Cpu)),
            };
            let state = m.rssm.initial(b, Device::Cpu);
            let prev_input = Tensor::zeros([b, m.input_dim], (Kind::Float, Device::Cpu));
            let prev_action = Tensor::zeros([b, 1], (Kind::Float, Device::Cpu));
            let det = Tensor::zeros([b], (Kind::Bool, Device::Cpu));
            let input = ActInput {
                obs: &o,
                prev_obs: &o,
                prev_state: &state,
                prev_input: &prev_input,
                prev_action: &prev_action,
                deterministic: &det,
            };
            let whole = time(iters, || m.act(&input));
            // What an Act waits for once the engine prepared its step ahead.
            let prepared = tch::no_grad(|| m.prepare(&state, &prev_input, &o));
            let critical = time(iters, || m.act_prepared(&o, &prepared, &prev_action, &det));
            println!(
                "| {preset} | {label} | {} | {b} | {:.3} | {:.3} | {:.3} | {:.3} | {:.0} |",
                dtypes(&cfg),
                percentile(&whole, 0.5),
                percentile(&whole, 0.99),
                percentile(&critical, 0.5),
                percentile(&critical, 0.99),
                percentile(&critical, 0.5) * 1e3 / b as f64
            );
        }
    }
    Ok(())
}

/// Milliseconds per call of `f` under `no_grad`, sorted, after 20 warm-up calls.
fn time(iters: usize, f: impl Fn() -> ActOutput) -> Vec<f64> {
    let mut times = Vec::with_capacity(iters);
    for i in 0..iters + 20 {
        let start = Instant::now();
        let out = tch::no_grad(&f);
        std::hint::black_box(out.action.double_value(&[0, 0]));
        if i >= 20 {
            times.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    times
}

fn dtypes(cfg: &Config) -> String {
    format!("{} / {}", dtype_name(cfg.model.conv_dtype.kind()), dtype_name(cfg.model.dense_dtype.kind()))
}
