//! Imagined rollouts in the policy's action space: from start states `s_0` with
//! their previous actions `a_{-1}`, the actor draws `δa_k` (or `a_k` in `absolute`),
//! `a_k = tanh(a_{k-1} + δa_k)` is carried along, and the transition steps on `u_k`.
use tch::{Kind, Tensor};

use crate::model::actor::PolicyDist;
use crate::model::rssm::State;
use crate::model::ResWm;

/// The policy at every imagined step, stacked to [H, N, ...].
#[derive(Debug)]
pub enum Policy {
    Gaussian {
        mean: Tensor,
        std: Tensor,
    },
    /// `logits` composed, `residual` the network's δℓ; `index` [H, N] the drawn actions.
    Categorical {
        logits: Tensor,
        residual: Tensor,
        index: Tensor,
    },
}

#[derive(Debug)]
pub struct Imagination {
    pub feat: Tensor,        // [H+1, N, F]: s_0 … s_H
    pub prev_action: Tensor, // [H+1, N, A]: a_{k-1} beside s_k
    pub residual: Tensor,    // [H, N, A]: δa_k (reparametrised) or δℓ_k, as the actor reports it
    pub input: Tensor,       // [H, N, U]: u_k, what the transition and the reward head see
    pub policy: Policy,
    /// [N]: whether each start state continues (0 at a terminal final observation): every
    /// weight of its rollout carries it, so nothing is learnt from acting past a terminal.
    pub start_cont: Tensor,
}

/// Rolls the actor and the prior for `horizon` steps. For continuous actions the
/// sample is reparametrised, so gradients flow from the features back into the actor
/// through the dynamics; the start states are detached. `start_cont` [N] is each start
/// state's continue flag (replay's: 0 where it is terminal).
pub fn imagine(m: &ResWm, start: &State, start_prev_action: &Tensor, start_cont: &Tensor, horizon: i64) -> Imagination {
    let n = start.deter.size()[0];
    let stochastic = Tensor::zeros([n], (Kind::Bool, start.deter.device()));
    let mut state = start.detach();
    let mut prev = start_prev_action.detach();
    let (mut feats, mut prevs) = (vec![state.feat()], vec![prev.shallow_clone()]);
    let (mut residuals, mut inputs, mut dists, mut actions) = (vec![], vec![], vec![], vec![]);
    for _ in 0..horizon {
        let feat = feats.last().expect("non-empty").shallow_clone();
        let dist = m.actor.dist(&feat, &prev);
        let choice = m.actor.choose(&dist, &prev, &stochastic);
        state = m.rssm.img_step(&state, &choice.input, true);
        feats.push(state.feat());
        residuals.push(choice.residual);
        inputs.push(choice.input);
        prevs.push(choice.action.shallow_clone());
        prev = choice.action.shallow_clone();
        actions.push(choice.action);
        dists.push(dist);
    }
    let stack = |v: &[Tensor]| Tensor::stack(v, 0);
    let policy = match dists.first() {
        Some(PolicyDist::Categorical { .. }) => {
            let (mut logits, mut res) = (vec![], vec![]);
            for d in dists {
                if let PolicyDist::Categorical { residual, logits: l } = d {
                    logits.push(l);
                    res.push(residual);
                }
            }
            let index = stack(&actions).argmax(-1, false);
            Policy::Categorical { logits: stack(&logits), residual: stack(&res), index }
        }
        _ => {
            let (mut means, mut stds) = (vec![], vec![]);
            for d in dists {
                if let PolicyDist::Gaussian { mean, std } = d {
                    means.push(mean);
                    stds.push(std);
                }
            }
            Policy::Gaussian { mean: stack(&means), std: stack(&stds) }
        }
    };
    Imagination {
        feat: stack(&feats),
        prev_action: stack(&prevs),
        residual: stack(&residuals),
        input: stack(&inputs),
        policy,
        start_cont: start_cont.detach(),
    }
}
