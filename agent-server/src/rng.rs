//! A small seedable PRNG, so that sampling and the tests replay exactly per seed.
use anyhow::Context;

use crate::checkpoint::{Component, State};

/// Small, seedable PRNG (SplitMix64) so that sampling is reproducible per seed.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// Resumes a generator at a state `state()` returned.
    pub fn from_state(state: u64) -> Self {
        Rng(state)
    }

    pub fn state(&self) -> u64 {
        self.0
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0).
    pub fn below(&mut self, n: u64) -> u64 {
        ((self.next_u64() as u128 * n as u128) >> 64) as u64
    }
}

/// The sampler's RNG. Its state is a full u64, which TOML integers (i64) cannot hold.
impl Component for Rng {
    fn save(&self, state: &mut State) -> anyhow::Result<()> {
        state.put("state", format!("{:016x}", self.state()))
    }

    fn load(&mut self, state: &State) -> anyhow::Result<()> {
        let hex: String = state.get("state")?;
        *self = Rng::from_state(u64::from_str_radix(&hex, 16).context("the sampler state is not hex")?);
        Ok(())
    }
}
