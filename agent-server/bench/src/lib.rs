//! What the benchmark binaries share: configs by name (the presets and the DreamerV3
//! reference sizes of `sizes.toml`), percentiles and memory readings.
use std::collections::BTreeMap;

use agent_server::config::Config;
use anyhow::{Context, Result};
use serde::Deserialize;

#[derive(Deserialize)]
struct Size {
    sets: Vec<String>,
}

fn sizes() -> Result<BTreeMap<String, Size>> {
    toml::from_str(include_str!("../sizes.toml")).context("bench/sizes.toml")
}

/// A preset (`cpu`, `tiny,dmc-proprio`, ...) or a reference size of `sizes.toml` (laid
/// over `cpu`), then `sets`.
pub fn config(name: &str, sets: &[String]) -> Result<Config> {
    let mut all = vec![];
    let preset = match sizes()?.remove(name) {
        Some(size) => {
            all = size.sets;
            "cpu"
        }
        None => name,
    };
    all.extend(sets.iter().cloned());
    Config::load(preset, None, &all)
}

/// The `p`-quantile (0..=1) of ascending `sorted`, nearest rank.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// How the tables name what a layer computes in.
pub fn dtype_name(kind: tch::Kind) -> &'static str {
    if kind == tch::Kind::BFloat16 {
        "bf16"
    } else {
        "f32"
    }
}

/// A `/proc/self/status` field in bytes (`VmHWM`: peak resident memory; `VmRSS`: now).
pub fn proc_bytes(field: &str) -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_sizes_lay_over_cpu_and_presets_pass_through() {
        let small = config("dv3-small", &[]).unwrap();
        assert_eq!((small.preset.as_str(), small.model.deter, small.train.seq_len), ("cpu", 200, 50));
        let default = config("dv3-default", &["train.batch_size=2".into()]).unwrap();
        assert_eq!((default.model.mlp_units, default.train.batch_size), (512, 2));
        assert_eq!(config("tiny", &[]).unwrap().preset, "tiny");
        assert!(config("dv3-huge", &[]).is_err());
    }

    #[test]
    fn nearest_rank_percentiles() {
        let xs = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!((percentile(&xs, 0.0), percentile(&xs, 0.5), percentile(&xs, 1.0)), (1.0, 3.0, 5.0));
        assert!(proc_bytes("VmHWM") > 0);
    }
}
