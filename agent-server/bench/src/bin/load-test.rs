//! Load test: N concurrent gRPC clients drive one in-process server (the server
//! `agent-server` runs, on a loopback port) while its trainer runs, then the program
//! checks that nothing was lost or reordered and reports Act latency under that load.
//!
//!   cargo run --release -p reswm-bench --bin load-test -- [--clients 32] [--steps 1000] [--preset cpu]
//!
//! Each client's observation is [client, episode, t, 0.5], so every stored episode can
//! be checked: one client and episode throughout, t = 0, 1, ..., len in order, and the
//! length that client sent. Episodes end at random lengths (terminated or truncated).
use std::time::Instant;

use agent_server::config::Config;
use agent_server::learn::replay::Frames;
use agent_server::pb::{self, agent_client::AgentClient};
use agent_server::rng::Rng;
use agent_server::server::{Options, Server};
use agent_server::stats::Stats;
use anyhow::{bail, ensure, Result};
use clap::Parser;
use reswm_bench::percentile;

#[derive(Parser)]
#[command(about = "Concurrent clients against one server while it trains: nothing lost or reordered")]
struct Args {
    #[arg(long, default_value_t = 32)]
    clients: usize,
    /// Env steps per client.
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    #[arg(long, default_value = "cpu")]
    preset: String,
}

fn spec() -> pb::EnvSpec {
    pb::EnvSpec {
        observation: Some(pb::ObservationSpec { shape: vec![4], dtype: pb::DType::Float32 as i32 }),
        action_space: Some(pb::env_spec::ActionSpace::Box(pb::BoxSpace { low: vec![-1.0; 2], high: vec![1.0; 2] })),
    }
}

fn obs(k: usize, e: usize, t: usize) -> pb::Observation {
    pb::Observation { shape: vec![4], uint8_data: vec![], float_data: vec![k as f32, e as f32, t as f32, 0.5] }
}

/// What one client sent: its steps, the lengths of the episodes it ended, Act latencies.
struct Sent {
    steps: u64,
    episodes: Vec<usize>,
    act_ms: Vec<f64>,
}

async fn client(addr: String, k: usize, steps: usize) -> Result<Sent> {
    let mut c = AgentClient::connect(addr).await?;
    let open = pb::OpenSessionRequest { spec: Some(spec()), eval: false };
    let id = c.open_session(open).await?.into_inner().session_id;
    let mut rng = Rng::new(k as u64 + 1);
    let mut sent = Sent { steps: 0, episodes: vec![], act_ms: vec![] };
    let (mut e, mut t) = (0usize, 0usize);
    let mut len = 20 + rng.below(60) as usize;
    for _ in 0..steps {
        let start = Instant::now();
        let act = pb::ActRequest { items: vec![pb::ActItem { session_id: id, observation: Some(obs(k, e, t)) }] };
        c.act(act).await?;
        sent.act_ms.push(start.elapsed().as_secs_f64() * 1e3);
        t += 1;
        let end = t == len;
        let terminated = end && rng.below(2) == 0;
        let tr = pb::Transition {
            session_id: id,
            reward: 1.0,
            terminated,
            truncated: end && !terminated,
            final_observation: end.then(|| obs(k, e, t)),
        };
        c.observe(pb::ObserveRequest { transitions: vec![tr] }).await?;
        sent.steps += 1;
        if end {
            sent.episodes.push(len);
            (e, t) = (e + 1, 0);
            len = 20 + rng.below(60) as usize;
        }
    }
    // The unfinished episode is stored, up to its last complete transition, at close.
    c.close_session(pb::CloseSessionRequest { session_id: id }).await?;
    if t >= 2 {
        sent.episodes.push(t - 1);
    }
    Ok(sent)
}

fn main() -> Result<()> {
    agent_server::keep_freed_memory();
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?.block_on(run())
}

async fn run() -> Result<()> {
    let Args { clients: n, steps, preset } = Args::parse();
    let cfg = Config::load(&preset, None, &["train.prefill_steps=200".into()])?;
    tch::set_num_threads(1);
    let server = Server::start(Options::new(cfg))?;
    let (stats, replay) = (server.stats.clone(), server.replay.clone());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = format!("http://{}", listener.local_addr()?);
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let serving = tokio::spawn(server.serve(listener, async {
        stopped.await.ok();
    }));

    let start = Instant::now();
    let tasks: Vec<_> = (0..n).map(|k| tokio::spawn(client(addr.clone(), k, steps))).collect();
    let mut sent = Vec::new();
    for t in tasks {
        sent.push(t.await??);
    }
    let wall = start.elapsed().as_secs_f64();
    let (sent_steps, grad) = (sent.iter().map(|s| s.steps).sum::<u64>(), Stats::get(&stats.gradient_steps));

    // Every step the clients sent was counted, and replay holds exactly their episodes.
    let ingested = Stats::get(&stats.steps_ingested);
    ensure!(ingested == sent_steps, "server counted {ingested} steps; clients sent {sent_steps}");
    let want: Vec<Vec<usize>> = sent.iter().map(|s| s.episodes.clone()).collect();
    let mut got: Vec<Vec<usize>> = vec![vec![]; n];
    let mut next_episode = vec![0usize; n];
    {
        let replay = replay.lock().expect("replay lock");
        for ep in replay.iter() {
            let Frames::F32(o) = &ep.obs else { bail!("vector episodes hold floats") };
            let (k, e) = (o[0] as usize, o[1] as usize);
            for (t, row) in o.chunks(4).enumerate() {
                ensure!(row[0] as usize == k && row[1] as usize == e, "episode mixes clients or episodes");
                ensure!(row[2] as usize == t, "client {k} episode {e}: step {t} holds t = {}", row[2]);
            }
            ensure!(ep.actions.len() == 2 * ep.len() && ep.rewards.iter().all(|&r| r == 1.0), "torn transitions");
            // Each client's episodes arrive whole and in the order it ended them.
            ensure!(e == next_episode[k], "client {k}: episode {e} stored before episode {}", next_episode[k]);
            next_episode[k] += 1;
            got[k].push(ep.len());
        }
    }
    ensure!(got == want, "stored episode lengths differ from those the clients sent");
    let episodes: usize = got.iter().map(Vec::len).sum();

    let mut ms: Vec<f64> = sent.iter().flat_map(|s| s.act_ms.iter().copied()).collect();
    ms.sort_by(f64::total_cmp);
    let pct = |p: f64| percentile(&ms, p);
    println!("| clients | steps sent = ingested | episodes stored, all whole and in order | gradient steps meanwhile | actions / s | Act p50 ms | p99 ms | max ms |");
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|");
    println!(
        "| {n} | {sent_steps} | {episodes} | {grad} | {:.0} | {:.2} | {:.2} | {:.2} |",
        sent_steps as f64 / wall,
        pct(0.5),
        pct(0.99),
        ms[ms.len() - 1]
    );
    ensure!(grad > 0, "the trainer did not train during the load test");
    stop.send(()).ok();
    serving.await??;
    Ok(())
}
