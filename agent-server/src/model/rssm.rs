//! Recurrent state-space model with a Gaussian stochastic latent (DreamerV1/PlaNet),
//! a LayerNorm GRU on the deterministic path, and the transition conditioned on the
//! residual `δa_t` (or on `a_t` in the absolute variant: the caller decides what
//! `input_action` is).
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::nets::{Dense, Mlp};
use crate::config::ModelConfig;

/// One time step of the model state for a batch.
#[derive(Debug)]
pub struct State {
    pub deter: Tensor, // [B, D]
    pub stoch: Tensor, // [B, S]
    pub mean: Tensor,  // [B, S]
    pub std: Tensor,   // [B, S]
}

impl State {
    /// The features every head reads: `[deter, stoch]`.
    pub fn feat(&self) -> Tensor {
        Tensor::cat(&[&self.deter, &self.stoch], -1)
    }

    pub fn shallow(&self) -> State {
        self.map(|t| t.shallow_clone())
    }

    fn map(&self, f: impl Fn(&Tensor) -> Tensor) -> State {
        State { deter: f(&self.deter), stoch: f(&self.stoch), mean: f(&self.mean), std: f(&self.std) }
    }

    /// [B, L, ...] → [B·L, ...], e.g. to start one imagined rollout per posterior state.
    pub fn flatten_batch(&self) -> State {
        self.map(|t| t.flatten(0, 1))
    }

    /// Row `i` of a batch, as a batch of one.
    pub fn row(&self, i: i64) -> State {
        self.map(|t| t.narrow(0, i, 1))
    }

    /// The batch rows `index` [K] names, as a batch of K.
    pub fn rows(&self, index: &Tensor) -> State {
        self.map(|t| t.index_select(0, index))
    }

    /// Concatenates batches along the batch dimension.
    pub fn cat(states: &[State]) -> State {
        let part = |f: fn(&State) -> &Tensor| Tensor::cat(&states.iter().map(f).collect::<Vec<_>>(), 0);
        State { deter: part(|s| &s.deter), stoch: part(|s| &s.stoch), mean: part(|s| &s.mean), std: part(|s| &s.std) }
    }

    /// Stacks per-step batches [B, ...] into [B, L, ...].
    pub fn stack_time(states: &[State]) -> State {
        let part = |f: fn(&State) -> &Tensor| Tensor::stack(&states.iter().map(f).collect::<Vec<_>>(), 1);
        State { deter: part(|s| &s.deter), stoch: part(|s| &s.stoch), mean: part(|s| &s.mean), std: part(|s| &s.std) }
    }

    pub fn detach(&self) -> State {
        self.map(|t| t.detach())
    }
}

/// GRU cell with LayerNorm on the gates' pre-activations (DreamerV2's variant);
/// the update gate starts biased towards keeping the state.
#[derive(Debug)]
struct NormGru {
    lin: Dense,
    ln: nn::LayerNorm,
    size: i64,
}

impl NormGru {
    fn new(vs: nn::Path, input: i64, size: i64, dtype: Kind) -> Self {
        NormGru {
            lin: Dense::new(&vs / "lin", input + size, 3 * size, false, dtype),
            ln: nn::layer_norm(&vs / "ln", vec![3 * size], Default::default()),
            size,
        }
    }

    fn step(&self, x: &Tensor, h: &Tensor) -> Tensor {
        let parts = Tensor::cat(&[x, h], -1).apply(&self.lin).apply(&self.ln);
        let parts = parts.split(self.size, -1);
        let reset = parts[0].sigmoid();
        let cand = (&reset * &parts[1]).tanh();
        let update = (&parts[2] - 1.0).sigmoid();
        &update * cand + (1.0 - &update) * h
    }
}

#[derive(Debug)]
pub struct Rssm {
    img_in: Dense,
    img_in_ln: nn::LayerNorm,
    gru: NormGru,
    prior: Mlp,
    posterior: Mlp,
    pub deter: i64,
    pub stoch: i64,
    min_std: f64,
}

impl Rssm {
    pub fn new(vs: nn::Path, cfg: &ModelConfig, action_dim: i64) -> Self {
        let (d, s, u, dtype) = (cfg.deter, cfg.stoch, cfg.mlp_units, cfg.dense_dtype.kind());
        Rssm {
            img_in: Dense::new(&vs / "img_in", s + action_dim, u, true, dtype),
            img_in_ln: nn::layer_norm(&vs / "img_in_ln", vec![u], Default::default()),
            gru: NormGru::new(&vs / "gru", u, d, dtype),
            prior: Mlp::new(&vs / "prior", d, u, 1, 2 * s, dtype),
            posterior: Mlp::new(&vs / "posterior", d + cfg.embed, u, 1, 2 * s, dtype),
            deter: d,
            stoch: s,
            min_std: cfg.min_std,
        }
    }

    /// The all-zero state an episode starts from.
    pub fn initial(&self, batch: i64, device: tch::Device) -> State {
        let z = |n| Tensor::zeros([batch, n], (tch::Kind::Float, device));
        State { deter: z(self.deter), stoch: z(self.stoch), mean: z(self.stoch), std: z(self.stoch) + 1.0 }
    }

    fn dist(&self, stats: Tensor, sample: bool) -> (Tensor, Tensor, Tensor) {
        let parts = stats.chunk(2, -1);
        let mean = parts[0].shallow_clone();
        let std = parts[1].softplus() + self.min_std;
        let stoch = if sample { &mean + &std * std.randn_like() } else { mean.shallow_clone() };
        (stoch, mean, std)
    }

    /// The prior's mean and standard deviation at deterministic state `deter`.
    pub fn prior_stats(&self, deter: &Tensor) -> (Tensor, Tensor) {
        let (_, mean, std) = self.dist(self.prior.forward(deter), false);
        (mean, std)
    }

    /// Prior `p(s_t | s_{t-1}, u_{t-1})` where `u` is the transition's action input.
    pub fn img_step(&self, prev: &State, input_action: &Tensor, sample: bool) -> State {
        let x = Tensor::cat(&[&prev.stoch, input_action], -1).apply(&self.img_in).apply(&self.img_in_ln).silu();
        let deter = self.gru.step(&x, &prev.deter);
        let (stoch, mean, std) = self.dist(self.prior.forward(&deter), sample);
        State { deter, stoch, mean, std }
    }

    /// Posterior `q(s_t | h_t, z_t)` from the prior's deterministic state and the ODL embedding.
    pub fn obs_step(&self, prior: &State, embed: &Tensor, sample: bool) -> State {
        let x = Tensor::cat(&[&prior.deter, embed], -1);
        let (stoch, mean, std) = self.dist(self.posterior.forward(&x), sample);
        State { deter: prior.deter.shallow_clone(), stoch, mean, std }
    }
}
