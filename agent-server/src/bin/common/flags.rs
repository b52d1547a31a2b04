//! Helpers the benchmark binaries share (flags, percentiles, dtype names); each includes this file with
//! `#[path = "common/flags.rs"] mod flags;` (not every binary uses every helper).
#![allow(dead_code)]

/// The value after `--name`, or `default`.
pub fn arg(name: &str, default: &str) -> String {
    let a: Vec<String> = std::env::args().collect();
    a.iter().position(|x| x == name).and_then(|i| a.get(i + 1).cloned()).unwrap_or_else(|| default.to_string())
}

/// Every value given after a repeatable `--name`.
pub fn all(name: &str) -> Vec<String> {
    let a: Vec<String> = std::env::args().collect();
    a.windows(2).filter(|w| w[0] == name).map(|w| w[1].clone()).collect()
}

/// Whether the bare flag `--name` was given.
pub fn has(name: &str) -> bool {
    std::env::args().any(|a| a == name)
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
