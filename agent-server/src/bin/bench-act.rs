//! The acting forward pass alone (ODL → RSSM posterior → residual actor), without
//! gRPC or the engine: the floor under `Act`'s latency. No autograd, `act.threads`
//! intra-op threads, as the acting thread runs it. Two columns: the whole pass, and
//! what an `Act` waits for once the engine prepared its step ahead (the prior and
//! `f'(o_{t-1})`, computed after the previous reply; `ResWm::prepare`). Then a table of
//! one dense layer's forward in float32 and bfloat16, what `model.dense_dtype` trades.
//!
//!   cargo run --release --bin bench-act -- [--preset cpu] [--iters 300] [--set key=value ...]
use std::time::Instant;

use agent_server::config::Config;
use agent_server::model::{self, ActInput, ActOutput};
use agent_server::spec::{ActionSpace, EnvSpec, ObsSpec};
use tch::{Device, Kind, Tensor};

#[path = "common/flags.rs"]
mod flags;
use flags::{all, arg, dtype_name, percentile};

fn main() -> anyhow::Result<()> {
    agent_server::keep_freed_memory();
    let preset = arg("--preset", "cpu");
    let iters: usize = arg("--iters", "300").parse()?;
    let cfg = Config::load(&preset, None, &all("--set"))?;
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
    matmuls(iters);
    Ok(())
}

/// What `model.dense_dtype` trades: one dense layer's forward at a few of the model's
/// shapes, float32 against bfloat16 (AMX where the CPU has it), on `act.threads` threads.
fn matmuls(iters: usize) {
    println!();
    println!("| dense layer forward, rows x in -> out | f32 ms | bf16 ms (incl. casts in and out) | bf16 ms (matmul alone) |");
    println!("|---|---:|---:|---:|");
    for (rows, input, output) in [(1i64, 2048i64, 256i64), (16, 432, 600), (800, 400, 600), (12800, 232, 200)] {
        let x = Tensor::randn([rows, input], (Kind::Float, Device::Cpu));
        let w = Tensor::randn([output, input], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([output], (Kind::Float, Device::Cpu));
        let (x16, w16, b16) = (x.to_kind(Kind::BFloat16), w.to_kind(Kind::BFloat16), b.to_kind(Kind::BFloat16));
        let ms = |f: &dyn Fn() -> Tensor| {
            let mut t: Vec<f64> = (0..iters.min(100) + 5)
                .map(|_| {
                    let start = Instant::now();
                    let _ = std::hint::black_box(f());
                    start.elapsed().as_secs_f64() * 1e3
                })
                .skip(5)
                .collect();
            t.sort_by(f64::total_cmp);
            percentile(&t, 0.5)
        };
        let f32 = ms(&|| x.linear(&w, Some(&b)));
        let cast = ms(&|| {
            x.to_kind(Kind::BFloat16)
                .linear(&w.to_kind(Kind::BFloat16), Some(&b.to_kind(Kind::BFloat16)))
                .to_kind(Kind::Float)
        });
        let bf16 = ms(&|| x16.linear(&w16, Some(&b16)));
        println!("| {rows} x {input} -> {output} | {f32:.3} | {cast:.3} | {bf16:.3} |");
    }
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
