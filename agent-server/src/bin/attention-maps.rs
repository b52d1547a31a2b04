//! Attention maps of a checkpoint's encoder over its run's own frames (the paper's
//! figure): for the first `--count` observations of an episode in the run's replay log,
//! the map `model::attention` gives, with the frames the encoder saw. Writes a JSON file
//! of maps and a raw uint8 file of frames; `python -m reswm_client.attention` draws them.
//!
//!   cargo run --release -p agent-server --bin attention-maps -- --checkpoint RUN/ckpt --out maps.json
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Parser;
use tch::{Kind, Tensor};

use agent_server::checkpoint::{self, Saved};
use agent_server::config::AgentKind;
use agent_server::learn::augment::center_crop;
use agent_server::learn::learner::DreamerLearner;
use agent_server::learn::replay::log::ReplayLog;
use agent_server::learn::replay::stacks::{stack, transitions};
use agent_server::learn::replay::Frames;
use agent_server::learn::sac::SacLearner;
use agent_server::learn::trainer::Run;
use agent_server::model::attention::attention;
use agent_server::model::nets::preprocess;
use agent_server::spec::ObsSpec;

#[derive(Parser)]
#[command(about = "Attention maps of a checkpoint's encoder over its run's frames")]
struct Args {
    /// A checkpoint folder (ckpt-N), or a --checkpoint-dir (its latest).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The replay log to take frames from (default: CHECKPOINT_DIR/replay).
    #[arg(long)]
    replay: Option<PathBuf>,
    /// Which stored episode, counted from the newest (0).
    #[arg(long, default_value_t = 0)]
    episode: usize,
    #[arg(long, default_value_t = 8)]
    count: usize,
    /// Where the JSON goes; the frames go beside it, as <out>.u8.
    #[arg(long)]
    out: PathBuf,
}

fn main() {
    if let Err(err) = run() {
        eprintln!("attention-maps: error: {err:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args = Args::parse();
    let (path, dir) = match checkpoint::latest(&args.checkpoint)? {
        Some(latest) => (latest, args.checkpoint.clone()),
        None => (args.checkpoint.clone(), args.checkpoint.parent().context("a checkpoint folder has a parent")?.into()),
    };
    let saved = Saved::open(&path)?;
    let cfg = saved.config.clone();
    let ObsSpec::Pixels { height, width, channels } = saved.meta.spec.obs else {
        bail!("attention maps are of pixel encoders; this checkpoint's observations are vectors");
    };
    let replay = args.replay.unwrap_or_else(|| dir.join("replay"));
    let loaded = ReplayLog::read(&replay).with_context(|| format!("reading {}", replay.display()))?;
    let Some(ep) = loaded.episodes.iter().rev().nth(args.episode).cloned() else {
        bail!("{} holds {} episodes; no episode {}", replay.display(), loaded.episodes.len(), args.episode);
    };
    let n = args.count.min(ep.len());
    let ep = Arc::new(ep);
    // Where the map's cells sit on the frame: the receptive-field centre of cell i is at
    // origin + cell·i + cell/2 (world model: four stride-2 layers, 16-pixel blocks;
    // plug-in agents: a stride-2 layer then stride-1 3x3 ones, 2-pixel steps).
    let (origin, cell) = match cfg.agent {
        AgentKind::Dreamer => (0, 16),
        _ => (2 * cfg.sac.conv_layers - 2, 2),
    };
    let (maps, shown) = tch::no_grad(|| -> Result<(Tensor, Tensor)> {
        Ok(match cfg.agent {
            AgentKind::Dreamer => {
                let run = Run::<DreamerLearner>::restore(&path, &cfg)?;
                let Frames::U8(v) = &ep.obs else { bail!("pixel episodes hold uint8 frames") };
                let all = Tensor::from_slice(v).view([-1, height, width, channels]);
                let now = all.narrow(0, 0, n as i64);
                let prev = Tensor::cat(&[all.narrow(0, 0, 1), all.narrow(0, 0, n as i64 - 1)], 0);
                let spec = &saved.meta.spec.obs;
                let maps = run.learner.model.odl.maps(&preprocess(&now, spec), &preprocess(&prev, spec));
                (maps.context("a pixel encoder has maps")?, now)
            }
            AgentKind::Sac | AgentKind::Rad | AgentKind::Deepmdp => {
                let run = Run::<SacLearner>::restore(&path, &cfg)?;
                let (k, side) = (cfg.sac.frame_stack, cfg.sac.crop);
                let picks: Vec<_> = (0..n).map(|t| (ep.clone(), t)).collect();
                let frames = center_crop(&transitions(&picks, k, &saved.meta.spec.obs, tch::Device::Cpu).frames, side);
                let pre = |from| agent_server::model::sac::preprocess(&stack(&frames, from, k as i64));
                let maps = run.learner.nets.critic.encoder.maps(&pre(1), &pre(0));
                // The newest frame of each stack: o_t, as the encoder saw it.
                (maps, frames.select(1, k as i64))
            }
        })
    })?;
    let a = attention(&maps);
    let (mh, mw) = (a.size()[1], a.size()[2]);
    let values: Vec<f32> = a.reshape([-1]).to_kind(Kind::Float).try_into()?;
    let frames_path = args.out.with_extension("u8");
    let bytes: Vec<u8> = shown.contiguous().reshape([-1]).try_into()?;
    std::fs::write(&frames_path, bytes)?;
    let s = shown.size();
    let json = format!(
        "{{\"agent\": \"{}\", \"variant\": \"{}\", \"checkpoint\": \"{}\", \"gradient_steps\": {}, \"count\": {n}, \
         \"frame\": [{}, {}, {}], \"map\": [{mh}, {mw}], \"map_origin\": {origin}, \"map_cell\": {cell}, \
         \"frames_file\": \"{}\", \"maps\": {:?}}}\n",
        cfg.agent.name(),
        cfg.model.variant.name(),
        path.display(),
        saved.meta.gradient_steps,
        s[1],
        s[2],
        s[3],
        frames_path.display(),
        values
    );
    std::fs::write(&args.out, json)?;
    println!("{n} maps of {mh}x{mw} into {} (frames in {})", args.out.display(), frames_path.display());
    Ok(())
}
