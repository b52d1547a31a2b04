//! The policy `π(· | s_t, a_{t-1})`.
//!
//! Continuous: a diagonal Gaussian whose std is squashed into
//! `[actor_min_std, actor_max_std]` (DreamerV3's parametrisation). In the residual
//! variants it is the law of `δa_t`; in `absolute` that of the pre-tanh action.
//! Discrete: the network's logits are the residual `δℓ_t`, composed with the previous
//! action in [`residual::compose_logits`] (or used as they are in `absolute`).
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::nets::Mlp;
use super::residual;
use crate::config::ModelConfig;

#[derive(Debug)]
pub struct Actor {
    net: Mlp,
    discrete: bool,
    residual: bool,
    prev_in_transition: bool,
    /// Whether it sees `a_{t−1}` beside the state (off: zeros in its place).
    pub sees_prev: bool,
    min_std: f64,
    max_std: f64,
    pub kappa: f64,
    /// Deterministic (eval) rows draw discrete actions too (`model.discrete_eval_sample`).
    eval_sample_discrete: bool,
}

/// The policy's distribution at one step, for a batch.
#[derive(Debug)]
pub enum PolicyDist {
    Gaussian {
        mean: Tensor,
        std: Tensor,
    },
    /// `residual` is the network's output δℓ; `logits` the composed ones actions are drawn from.
    Categorical {
        residual: Tensor,
        logits: Tensor,
    },
}

/// What the policy chose at one step.
#[derive(Debug)]
pub struct Choice {
    /// `a_t`: in (-1, 1) for continuous, one-hot for discrete.
    pub action: Tensor,
    /// What the reply reports as the residual: δa_t, or δℓ_t for discrete; in
    /// `absolute`, the change `a_t − a_{t−1}`.
    pub residual: Tensor,
    /// What the transition and the reward head see (see [`residual::transition_input`]).
    pub input: Tensor,
}

impl Actor {
    /// `a_{t−1}` as actor and critic see it: itself, or zeros where they see the state alone.
    pub fn seen(&self, prev_action: &Tensor) -> Tensor {
        if self.sees_prev {
            prev_action.shallow_clone()
        } else {
            prev_action.zeros_like()
        }
    }

    pub fn new(vs: nn::Path, cfg: &ModelConfig, feat: i64, action_dim: i64, discrete: bool) -> Self {
        let out = if discrete { action_dim } else { 2 * action_dim };
        Actor {
            net: Mlp::new(vs, feat + action_dim, cfg.mlp_units, cfg.mlp_layers, out, cfg.dense_dtype.kind()),
            discrete,
            residual: cfg.variant.residual_actions(),
            prev_in_transition: cfg.transition_prev_action,
            sees_prev: cfg.policy_sees_prev_action(),
            min_std: cfg.actor_min_std,
            max_std: cfg.actor_max_std,
            kappa: cfg.discrete_kappa,
            eval_sample_discrete: cfg.discrete_eval_sample,
        }
    }

    pub fn dist(&self, feat: &Tensor, prev_action: &Tensor) -> PolicyDist {
        let out = self.net.forward(&Tensor::cat(&[feat, &self.seen(prev_action)], -1));
        if self.discrete {
            let logits = if self.residual {
                residual::compose_logits(prev_action, &out, self.kappa)
            } else {
                out.shallow_clone()
            };
            PolicyDist::Categorical { residual: out, logits }
        } else {
            let parts = out.chunk(2, -1);
            let std = (self.max_std - self.min_std) * (&parts[1] + 2.0).sigmoid() + self.min_std;
            PolicyDist::Gaussian { mean: parts[0].shallow_clone(), std }
        }
    }

    /// Draws from `dist` (reparametrised for continuous actions, so gradients flow
    /// through the sample) and composes `a_t`. Rows where `deterministic` is true take
    /// the mode instead: the Gaussian's mean; for discrete actions only with
    /// `model.discrete_eval_sample = false`, since the argmax of `κ·onehot(a_{t−1}) + δℓ_t`
    /// holds `a_{t−1}` until one residual logit beats the others by κ (README).
    pub fn choose(&self, dist: &PolicyDist, prev_action: &Tensor, deterministic: &Tensor) -> Choice {
        let det = deterministic.view([-1, 1]);
        let (action, residual) = match dist {
            PolicyDist::Gaussian { mean, std } => {
                let sample = mean + std * mean.randn_like();
                let x = mean.where_self(&det, &sample);
                if self.residual {
                    (residual::compose(prev_action, &x), x)
                } else {
                    let action = residual::squash(&x);
                    let change = &action - prev_action;
                    (action, change)
                }
            }
            PolicyDist::Categorical { residual, logits } => {
                let n = logits.size()[1];
                let drawn = logits.detach().softmax(-1, Kind::Float).multinomial(1, true);
                let index =
                    if self.eval_sample_discrete { drawn } else { logits.argmax(-1, true).where_self(&det, &drawn) };
                let action = index.squeeze_dim(-1).one_hot(n).to_kind(Kind::Float);
                let reported = if self.residual { residual.shallow_clone() } else { &action - prev_action };
                (action, reported)
            }
        };
        let input = self.transition_input(&action, &residual, prev_action);
        Choice { action, residual, input }
    }

    /// `u_t` of an action taken: `a_t`, the residual the reply reported, `a_{t−1}`.
    pub fn transition_input(&self, action: &Tensor, residual: &Tensor, prev_action: &Tensor) -> Tensor {
        residual::transition_input(action, residual, prev_action, self.discrete, self.residual, self.prev_in_transition)
    }
}
