//! TensorBoard: the run's scalars as event files in `--logdir`, written with the `tboard`
//! crate by a thread of its own every `--log-every-s` (a slow disk holds up neither Act
//! nor training), and once more when the server stops. The x axis is env steps ingested.
//!
//! - `loss/<term>`: every loss term, the mean over the gradient steps since the last write
//!   (and `time/<phase>`, the learner's phase timings, likewise);
//! - `train/ratio` (held), `train/gradient_steps`, `train/gradient_steps_per_s`,
//!   `train/model_version`, `replay/steps`, `replay/episodes`;
//! - `act/latency_ms_p50|p90|p99|max` (the server's handling of each Act call),
//!   `act/calls_per_s`, `act/sessions_per_pass`;
//! - `episode/return|length|mean_abs_change|smoothness|energy` of every stored training
//!   episode (a long one's chunks each count), at the step it was stored.
use std::path::Path;
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::control::control;
use crate::stats::{Pending, Stats};

pub struct Board {
    stop: mpsc::Sender<()>,
    thread: JoinHandle<()>,
}

impl Board {
    /// Creates the folder and its event file, then writes every `every`.
    pub fn start(dir: &Path, every: Duration, stats: Arc<Stats>) -> Result<Board> {
        let writer = tboard::EventWriter::create(dir)
            .map_err(|e| anyhow::anyhow!("{e}"))
            .with_context(|| format!("TensorBoard event file in {}", dir.display()))?;
        stats.board_on.store(true, Ordering::SeqCst);
        let (stop, stopped) = mpsc::channel();
        let counters =
            (Stats::get(&stats.gradient_steps), Stats::get(&stats.act_forward_passes), Stats::get(&stats.act_items));
        let mut w =
            Writer { writer, stats, last: (Instant::now(), counters.0, counters.1, counters.2), failing: false };
        let thread = std::thread::Builder::new()
            .name("tensorboard".into())
            .spawn(move || loop {
                let last_time = !matches!(stopped.recv_timeout(every), Err(mpsc::RecvTimeoutError::Timeout));
                w.write();
                if last_time {
                    break;
                }
            })
            .context("spawning the TensorBoard thread")?;
        Ok(Board { stop, thread })
    }

    /// Writes what is pending and stops.
    pub fn stop(self) {
        let _ = self.stop.send(());
        let _ = self.thread.join();
    }
}

struct Writer {
    writer: tboard::EventWriter<std::fs::File>,
    stats: Arc<Stats>,
    /// When the last write (or the start) was, and the counters then (for the rates).
    last: (Instant, u64, u64, u64),
    /// The last write failed (logged once per run of failures).
    failing: bool,
}

impl Writer {
    fn write(&mut self) {
        let pending = self.stats.take_pending();
        match self.scalars(pending) {
            Ok(()) if self.failing => {
                tracing::info!("TensorBoard: writing again");
                self.failing = false;
            }
            Ok(()) => {}
            Err(e) if !self.failing => {
                tracing::warn!("TensorBoard: {e:#} (what this write held is lost; training goes on)");
                self.failing = true;
            }
            Err(_) => {}
        }
    }

    fn scalars(&mut self, p: Pending) -> Result<()> {
        let s = &self.stats;
        let step = Stats::get(&s.steps_ingested);
        let (grads, calls, items) =
            (Stats::get(&s.gradient_steps), Stats::get(&s.act_forward_passes), Stats::get(&s.act_items));
        let mut out: Vec<(u64, String, f64)> = vec![];
        let mut put = |at: u64, tag: &str, v: f64| out.push((at, tag.to_string(), v));
        for (term, (sum, n)) in &p.losses {
            // The learners' phase timings (time/*) are not losses.
            let tag = if term.starts_with("time/") { term.clone() } else { format!("loss/{term}") };
            put(step, &tag, sum / f64::from((*n).max(1)));
        }
        put(step, "train/ratio", s.train_ratio());
        put(step, "train/gradient_steps", grads as f64);
        put(step, "train/model_version", Stats::get(&s.model_version) as f64);
        put(step, "replay/steps", Stats::get(&s.replay_steps) as f64);
        put(step, "replay/episodes", Stats::get(&s.episodes_stored) as f64);
        let now = Instant::now();
        let (then, g0, c0, i0) = self.last;
        let secs = now.duration_since(then).as_secs_f64().max(1e-9);
        put(step, "train/gradient_steps_per_s", grads.saturating_sub(g0) as f64 / secs);
        put(step, "act/calls_per_s", p.act_ms.len() as f64 / secs);
        if calls > c0 {
            put(step, "act/sessions_per_pass", items.saturating_sub(i0) as f64 / (calls - c0) as f64);
        }
        self.last = (now, grads, calls, items);
        if !p.act_ms.is_empty() {
            let mut ms = p.act_ms;
            ms.sort_by(f32::total_cmp);
            for (name, q) in [("p50", 0.5), ("p90", 0.9), ("p99", 0.99), ("max", 1.0)] {
                put(step, &format!("act/latency_ms_{name}"), f64::from(quantile(&ms, q)));
            }
        }
        for e in &p.episodes {
            let c = control(&e.actions, e.dim);
            put(e.at, "episode/return", e.ret);
            put(e.at, "episode/length", e.len as f64);
            put(e.at, "episode/mean_abs_change", c.mean_abs_change);
            put(e.at, "episode/smoothness", c.smoothness);
            put(e.at, "episode/energy", c.energy);
        }
        for (at, tag, v) in out {
            self.writer.write_scalar(at as i64, &tag, v as f32).map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        self.writer.flush().map_err(|e| anyhow::anyhow!("{e}"))
    }
}

/// The `q` quantile of sorted values (nearest rank).
fn quantile(sorted: &[f32], q: f64) -> f32 {
    let i = ((sorted.len() as f64 * q).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_by_nearest_rank() {
        let v: Vec<f32> = (1..=100).map(|x| x as f32).collect();
        assert_eq!((quantile(&v, 0.5), quantile(&v, 0.99), quantile(&v, 1.0)), (50.0, 99.0, 100.0));
        assert_eq!(quantile(&[7.0], 0.5), 7.0);
    }
}
