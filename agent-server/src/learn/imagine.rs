//! Imagined rollouts in the residual-action space: from start states `s_0` with
//! their previous actions `a_{-1}`, the actor draws `δa_k`, the env action
//! `a_k = tanh(a_{k-1} + δa_k)` is carried along, and the transition sees `δa_k`.
use tch::{Kind, Tensor};

use crate::model::actor::PolicyDist;
use crate::model::residual;
use crate::model::rssm::State;
use crate::model::ResWm;

/// The policy at every imagined step, stacked to [H, N, ...].
#[derive(Debug)]
pub enum Policy {
    Gaussian { mean: Tensor, std: Tensor },
    /// `logits` composed, `residual` the δℓ part; `index` [H, N] the drawn actions.
    Categorical { logits: Tensor, residual: Tensor, index: Tensor },
}

#[derive(Debug)]
pub struct Imagination {
    pub feat: Tensor,        // [H+1, N, F]: s_0 … s_H
    pub prev_action: Tensor, // [H+1, N, A]: a_{k-1} beside s_k
    pub residual: Tensor,    // [H, N, A]: δa_k (reparametrised) or δℓ_k
    pub policy: Policy,
}

/// Rolls the actor and the prior for `horizon` steps. Gradients flow from the
/// features back into the actor through the dynamics (for continuous actions);
/// the start states are detached.
pub fn imagine(m: &ResWm, start: &State, start_prev_action: &Tensor, horizon: i64) -> Imagination {
    let mut state = start.detach();
    let mut prev = start_prev_action.detach();
    let (mut feats, mut prevs, mut residuals) = (vec![state.feat()], vec![prev.shallow_clone()], vec![]);
    let (mut a_, mut b_, mut c_) = (vec![], vec![], vec![]);
    for _ in 0..horizon {
        let feat = feats.last().expect("non-empty").shallow_clone();
        let (res, action) = match m.actor.dist(&feat, &prev) {
            PolicyDist::Gaussian { mean, std } => {
                let res = &mean + &std * mean.randn_like();
                let action = residual::compose(&prev, &res);
                a_.push(mean);
                b_.push(std);
                (res, action)
            }
            PolicyDist::Categorical { residual: res, logits } => {
                let n = logits.size()[1];
                let index = logits.detach().softmax(-1, Kind::Float).multinomial(1, true).squeeze_dim(-1);
                let action = index.one_hot(n).to_kind(Kind::Float);
                a_.push(logits);
                b_.push(res.shallow_clone());
                c_.push(index);
                (res, action)
            }
        };
        state = m.rssm.img_step(&state, &res, true);
        feats.push(state.feat());
        residuals.push(res);
        prevs.push(action.shallow_clone());
        prev = action;
    }
    let stack = |v: &[Tensor]| Tensor::stack(v, 0);
    let policy = if c_.is_empty() {
        Policy::Gaussian { mean: stack(&a_), std: stack(&b_) }
    } else {
        Policy::Categorical { logits: stack(&a_), residual: stack(&b_), index: stack(&c_) }
    };
    Imagination { feat: stack(&feats), prev_action: stack(&prevs), residual: stack(&residuals), policy }
}
