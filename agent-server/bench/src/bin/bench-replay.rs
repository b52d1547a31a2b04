//! Replay: bytes per stored 64x64x3 step (as replay counts them, and as the process's
//! resident memory grows) and sequence-sampling throughput.
//!
//!   cargo run --release -p reswm-bench --bin bench-replay -- [--steps 20000] [--episode 500]
//!       [--frames FILE]   (raw 64x64x3 uint8 frames of a real env for the replay log rows)
use std::time::Instant;

use agent_server::learn::replay::{assemble, EpisodeBuilder, Frames, Replay};
use agent_server::rng::Rng;
use agent_server::spec::{ActionSpace, EnvSpec, ObsSpec};
use tch::Device;

use clap::Parser;
use reswm_bench::proc_bytes;

#[derive(Parser)]
#[command(about = "Replay's bytes per stored step and its sampling throughput")]
struct Args {
    /// Steps stored before measuring.
    #[arg(long, default_value_t = 20000)]
    steps: usize,
    /// Steps per episode.
    #[arg(long, default_value_t = 500)]
    episode: usize,
    /// Steps written through the replay log on disk (then reloaded), in parts of 100
    /// steps as the engine flushes an open episode; 0 skips it.
    #[arg(long, default_value_t = 100_000)]
    log_steps: usize,
    /// Folder the log is written in (removed after).
    #[arg(long, default_value = "/tmp/reswm-bench-replay-log")]
    log_dir: std::path::PathBuf,
    /// Frames for the log rows: raw 64x64x3 uint8 frames, one after another (as
    /// `python -m reswm_client.bench frames` writes them); random bytes without.
    #[arg(long)]
    frames: Option<std::path::PathBuf>,
    /// zstd levels the log rows are measured at (0: raw).
    #[arg(long, value_delimiter = ',', default_value = "0,1,3")]
    zstd_levels: Vec<i32>,
}

fn rss() -> u64 {
    proc_bytes("VmRSS")
}

fn main() -> anyhow::Result<()> {
    agent_server::keep_freed_memory();
    let Args { steps, episode: ep_len, log_steps, log_dir, frames: frames_file, zstd_levels } = Args::parse();
    let obs = ObsSpec::Pixels { height: 64, width: 64, channels: 3 };
    let a = 6; // cheetah's action dimension: the largest of the cheap dm-control tasks
    let spec = EnvSpec { obs: obs.clone(), action: ActionSpace::Box { low: vec![-1.0; a], high: vec![1.0; a] } };
    let frame_bytes = obs.numel();
    let mut rng = Rng::new(0);
    let frame = |rng: &mut Rng| Frames::U8((0..frame_bytes).map(|_| rng.next_u64() as u8).collect());
    let frames: Vec<Frames> = (0..64).map(|_| frame(&mut rng)).collect();

    let mut replay = Replay::new(u64::MAX);
    let before = rss();
    let mut k = 0;
    while (replay.steps() as usize) < steps {
        // Step by step, as the acting engine collects an episode.
        let mut ep = EpisodeBuilder::new(&obs);
        for _ in 0..ep_len {
            ep.push_step(&frames[k % frames.len()], &[0.5; 6], &[0.1; 6]);
            ep.push_reward(1.0);
            k += 1;
        }
        replay.add(ep.finish(frames[k % frames.len()].clone(), false, true));
    }
    let grown = rss().saturating_sub(before);
    let n = replay.steps() as f64;
    println!(
        "| replay, {} steps of 64x64x3 uint8 + {a}-dim actions, {ep_len}-step episodes | bytes / step | KiB / step |",
        n
    );
    println!("|---|---:|---:|");
    println!(
        "| counted by replay (frames, actions, inputs, rewards) | {:.0} | {:.2} |",
        replay.bytes() as f64 / n,
        replay.bytes() as f64 / n / 1024.0
    );
    println!("| resident memory growth of the process | {:.0} | {:.2} |", grown as f64 / n, grown as f64 / n / 1024.0);
    println!("| one 64x64x3 uint8 frame | {frame_bytes} | {:.2} |", frame_bytes as f64 / 1024.0);

    println!("\n| sampling (pick + assemble into tensors) | batch x len | ms / batch | batches / s | steps / s |");
    println!("|---|---|---:|---:|---:|");
    for (b, l) in [(16usize, 50usize), (16, 64), (50, 50)] {
        let iters = 30;
        let start = Instant::now();
        for _ in 0..iters {
            let picks = replay.pick(b, l, &mut rng).expect("long enough");
            let batch = assemble(&picks, l, &spec, Device::Cpu);
            std::hint::black_box(&batch);
        }
        let per = start.elapsed().as_secs_f64() / iters as f64;
        println!(
            "| {} episodes | {b} x {l} | {:.2} | {:.0} | {:.0} |",
            replay.episodes(),
            per * 1e3,
            1.0 / per,
            (b * l) as f64 / per
        );
    }
    if log_steps > 0 {
        let (source, frames) = match &frames_file {
            Some(path) => {
                let bytes = std::fs::read(path)?;
                anyhow::ensure!(bytes.len() >= frame_bytes, "{} holds no whole 64x64x3 frame", path.display());
                let real: Vec<Frames> = bytes.chunks_exact(frame_bytes).map(|c| Frames::U8(c.to_vec())).collect();
                (format!("{} frames of {}", real.len(), path.display()), real)
            }
            None => ("random bytes: incompressible".to_string(), frames),
        };
        println!("\n| replay log on disk, {log_steps} steps of 64x64x3 ({source}), parts of 100 steps | zstd level | bytes on disk / step | write MB/s of frames (steps/s) | reload at start, s |");
        println!("|---|---:|---:|---:|---:|");
        for level in zstd_levels {
            log(&log_dir, log_steps, ep_len, &frames, level)?;
        }
    }
    Ok(())
}

/// The replay log: bytes on disk per step, write throughput, and the time a start takes
/// to reload what it wrote.
fn log(dir: &std::path::Path, steps: usize, ep_len: usize, frames: &[Frames], level: i32) -> anyhow::Result<()> {
    use agent_server::learn::replay::log::{Record, ReplayLog, Steps};
    let _ = std::fs::remove_dir_all(dir);
    let (mut log, _) = ReplayLog::open(dir, steps as u64, level)?;
    let part = 100.min(ep_len);
    let (mut written, mut key) = (0usize, 0u64);
    let start = Instant::now();
    while written < steps {
        key += 1;
        for first in (0..ep_len).step_by(part) {
            let n = part.min(ep_len - first);
            let mut obs = Frames::U8(Vec::with_capacity(n * frames[0].len()));
            for t in first..first + n {
                obs.extend(&frames[t % frames.len()]);
            }
            let steps = Steps {
                first: first as u32,
                obs,
                actions: vec![0.5; 6 * n],
                inputs: vec![0.1; 6 * n],
                rewards: vec![1.0; n],
            };
            log.append(&Record::Part { key, ingested: (written + first + n) as u64, steps, carried: None })?;
        }
        let tail =
            Steps { first: ep_len as u32, obs: Frames::U8(vec![]), actions: vec![], inputs: vec![], rewards: vec![] };
        let last = frames[ep_len % frames.len()].clone();
        log.append(&Record::End {
            key,
            ingested: (written + ep_len) as u64,
            steps: tail,
            len: ep_len as u32,
            last,
            terminated: false,
            truncated: true,
            carried: None,
        })?;
        written += ep_len;
    }
    let write_s = start.elapsed().as_secs_f64();
    drop(log);
    let disk: u64 = std::fs::read_dir(dir)?.filter_map(|e| e.ok()?.metadata().ok()).map(|m| m.len()).sum();
    let start = Instant::now();
    let (_, loaded) = ReplayLog::open(dir, steps as u64, level)?;
    let reload_s = start.elapsed().as_secs_f64();
    let reloaded: usize = loaded.episodes.iter().map(|e| e.len()).sum();
    anyhow::ensure!(reloaded == written, "{reloaded} of {written} steps came back");
    let frame_bytes = frames[0].len();
    println!(
        "| {written} steps | {level} | {:.0} | {:.0} ({:.0}) | {reload_s:.2} |",
        disk as f64 / written as f64,
        (written * frame_bytes) as f64 / write_s / 1e6,
        written as f64 / write_s
    );
    std::fs::remove_dir_all(dir)?;
    Ok(())
}
