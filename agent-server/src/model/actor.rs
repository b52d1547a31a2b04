//! The residual policy `π(δa_t | s_t, a_{t-1})`.
//!
//! Continuous: a diagonal Gaussian over `δa_t`; its std is squashed into
//! `[actor_min_std, actor_max_std]` (DreamerV3's parametrisation). Discrete: the
//! network outputs residual logits `δℓ_t`, composed with the previous action in
//! [`residual::compose_logits`].
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::nets::Mlp;
use super::residual;
use crate::config::ModelConfig;

#[derive(Debug)]
pub struct Actor {
    net: Mlp,
    discrete: bool,
    min_std: f64,
    max_std: f64,
    pub kappa: f64,
}

/// The policy's distribution at one step, for a batch.
#[derive(Debug)]
pub enum PolicyDist {
    Gaussian { mean: Tensor, std: Tensor },
    /// `residual` is δℓ; `logits` the composed ones actions are drawn from.
    Categorical { residual: Tensor, logits: Tensor },
}

/// What the policy chose: the residual, and the action after composition.
#[derive(Debug)]
pub struct Choice {
    pub residual: Tensor,
    pub action: Tensor,
}

impl Actor {
    pub fn new(vs: nn::Path, cfg: &ModelConfig, feat: i64, action_dim: i64, discrete: bool) -> Self {
        let out = if discrete { action_dim } else { 2 * action_dim };
        Actor {
            net: Mlp::new(vs, feat + action_dim, cfg.mlp_units, cfg.mlp_layers, out),
            discrete,
            min_std: cfg.actor_min_std,
            max_std: cfg.actor_max_std,
            kappa: cfg.discrete_kappa,
        }
    }

    pub fn dist(&self, feat: &Tensor, prev_action: &Tensor) -> PolicyDist {
        let out = self.net.forward(&Tensor::cat(&[feat, prev_action], -1));
        if self.discrete {
            let logits = residual::compose_logits(prev_action, &out, self.kappa);
            PolicyDist::Categorical { residual: out, logits }
        } else {
            let parts = out.chunk(2, -1);
            let std = (self.max_std - self.min_std) * (&parts[1] + 2.0).sigmoid() + self.min_std;
            PolicyDist::Gaussian { mean: parts[0].shallow_clone(), std }
        }
    }

    /// Draws `δa_t` (or a discrete index) and composes `a_t`. Rows where
    /// `deterministic` is true take the mode instead of a sample.
    pub fn choose(&self, dist: &PolicyDist, prev_action: &Tensor, deterministic: &Tensor) -> Choice {
        let det = deterministic.view([-1, 1]);
        match dist {
            PolicyDist::Gaussian { mean, std } => {
                let sample = mean + std * mean.randn_like();
                let residual = mean.where_self(&det, &sample);
                let action = residual::compose(prev_action, &residual);
                Choice { residual, action }
            }
            PolicyDist::Categorical { residual, logits } => {
                let n = logits.size()[1];
                let drawn = logits.softmax(-1, Kind::Float).multinomial(1, true);
                let mode = logits.argmax(-1, true);
                let index = mode.where_self(&det, &drawn);
                let action = index.squeeze_dim(-1).one_hot(n).to_kind(Kind::Float);
                Choice { residual: residual.shallow_clone(), action }
            }
        }
    }
}
