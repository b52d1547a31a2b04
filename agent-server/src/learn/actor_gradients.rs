//! How hard each term of the actor's loss pulls on the actor, and how much of the return
//! term's pull is signal rather than sampling noise. K disjoint sets of start states, each
//! the size of a training step's, give K independent estimates g_i of the return term's
//! gradient: their noise is independent, so the mean of g_i·g_j over pairs estimates
//! ‖E g‖², the signal that steps follow on average. A regularizer (the KL to the starting
//! policy, the entropy bonus, the energy penalty) whose gradient has a component against
//! that signal as large as the signal itself holds the actor where it is, whatever the
//! advantages say.
//!
//! Plain gradients over all the actor's parameters: Adam rescales each coordinate, so
//! this is the first-order picture, not the step Adam takes.
use anyhow::{bail, Result};
use tch::{Kind, Tensor};

use super::imagine::imagine;
use super::learner::{tensors, DreamerLearner};
use super::losses::behavior_losses;
use crate::model::rssm::State;
use crate::model::Group;

/// Gradient norms over the actor's parameters of each term as it enters the actor's loss
/// (its weight included), as one training step's batch of start states gives them (the
/// mean over the sets).
#[derive(Debug, Clone, PartialEq)]
pub struct ActorGradients {
    /// The sets, and the start states in each.
    pub sets: i64,
    pub states: i64,
    /// The return term (−R/S, or −log π·A/S for discrete actions).
    pub returns: f64,
    /// mean g_i·g_j over mean ‖g_i‖² of the return term: the share of one step's squared
    /// norm that is signal (1: all signal; around 0: noise, within a band that narrows
    /// with more pairs).
    pub agreement: f64,
    /// √max(0, mean g_i·g_j): the signal's norm.
    pub signal: f64,
    pub entropy: f64,
    pub kl: f64,
    pub energy: f64,
    /// −ḡ·ḡ_returns / signal² for the entropy bonus, the KL and the energy penalty (ḡ the
    /// mean over sets): the share of the return signal each cancels along its direction
    /// (1 cancels it; below 0 it pushes the same way). NaN where there is no signal.
    pub against: [f64; 3],
    /// Whether this variant trains with the KL and the energy penalty.
    pub regularized: bool,
}

/// At `learner`'s weights, from `start` [N] posterior states that continue, with their
/// `prev_action`: `sets` disjoint sets of `per_set` of them, drawn with libtorch's
/// generator. The return scale is the learner's, updated on each set's returns as a
/// training step would (on a copy).
pub fn actor_gradients(
    learner: &DreamerLearner,
    start: &State,
    prev_action: &Tensor,
    sets: i64,
    per_set: i64,
) -> Result<ActorGradients> {
    let (m, cfg, variant) = (&learner.model, &learner.cfg.train, learner.cfg.model.variant);
    let actor = tensors(&learner.vs, Group::Actor);
    let n = prev_action.size()[0];
    if sets < 2 || per_set < 1 || n < sets * per_set {
        let need = sets * per_set;
        bail!("{sets} sets of {per_set} start states need at least 2 sets and {need} states; there are {n}");
    }
    let device = prev_action.device();
    let order = Tensor::randperm(n, (Kind::Int64, device));
    let grad = |t: &Tensor| flat_gradient(t, &actor);
    let mut grads: Vec<[Tensor; 4]> = Vec::with_capacity(sets as usize);
    let mut regularized = false;
    for k in 0..sets {
        let idx = order.narrow(0, k * per_set, per_set);
        let cont = Tensor::ones([per_set], (Kind::Float, device));
        let imag = imagine(m, &start.rows(&idx), &prev_action.index_select(0, &idx), &cont, cfg.horizon);
        let p = behavior_losses(m, &imag, variant, cfg, &mut learner.norm.clone()).parts;
        regularized = p.regularized;
        grads.push([grad(&p.returns), grad(&p.entropy), grad(&p.kl), grad(&p.energy)]);
    }
    let dot = |a: &Tensor, b: &Tensor| a.dot(b).double_value(&[]);
    let k = sets as f64;
    let per_step = |i: usize| grads.iter().map(|g| dot(&g[i], &g[i]).sqrt()).sum::<f64>() / k;
    let mean = |i: usize| grads.iter().map(|g| g[i].shallow_clone()).reduce(|a, b| a + b).expect("2 sets or more") / k;
    let square = grads.iter().map(|g| dot(&g[0], &g[0])).sum::<f64>() / k;
    let mut pairs = (0.0, 0.0);
    for i in 0..grads.len() {
        for j in i + 1..grads.len() {
            pairs = (pairs.0 + dot(&grads[i][0], &grads[j][0]), pairs.1 + 1.0);
        }
    }
    let signal_sq = pairs.0 / pairs.1;
    let returns = mean(0);
    let against = |i: usize| if signal_sq > 0.0 { -dot(&mean(i), &returns) / signal_sq } else { f64::NAN };
    Ok(ActorGradients {
        sets,
        states: per_set,
        returns: per_step(0),
        agreement: if square > 0.0 { signal_sq / square } else { f64::NAN },
        signal: signal_sq.max(0.0).sqrt(),
        entropy: per_step(1),
        kl: per_step(2),
        energy: per_step(3),
        against: [against(1), against(2), against(3)],
        regularized,
    })
}

/// d`term`/d`params`, concatenated. A term with no path to the actor (the energy of
/// `absolute`'s discrete actions, which reports a_t − a_{t−1}) pulls with 0, and so does it
/// on a parameter it does not reach: libtorch returns no gradient for either.
fn flat_gradient(term: &Tensor, params: &[Tensor]) -> Tensor {
    let zeros = |p: &Tensor| Tensor::zeros([p.numel() as i64], (Kind::Float, p.device()));
    if !term.requires_grad() {
        return Tensor::cat(&params.iter().map(zeros).collect::<Vec<_>>(), 0);
    }
    let g = Tensor::run_backward(&[term], params, true, false);
    let flat =
        g.iter().zip(params).map(|(g, p)| if g.defined() { g.flatten(0, -1).to_kind(Kind::Float) } else { zeros(p) });
    Tensor::cat(&flat.collect::<Vec<_>>(), 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Config, Variant};
    use crate::learn::action_values::tests::{absolute, blind_to_actions, reward_for_action_two, spec, N};
    use tch::Device;

    /// Fresh states with a random last action each, so the KL to "keep it" is not 0.
    fn fresh_starts(learner: &DreamerLearner, n: i64) -> (State, Tensor) {
        let prev = Tensor::randint(N, [n], (Kind::Int64, Device::Cpu)).one_hot(N).to_kind(Kind::Float);
        (learner.model.rssm.initial(n, Device::Cpu), prev)
    }

    fn learner(cfg: &Config) -> DreamerLearner {
        DreamerLearner::new(cfg, &spec(), None)
    }

    /// A model whose imagination ignores the actions has advantages that do not depend on
    /// them: the return term's gradient is noise, and sets agree on little of it. Trained
    /// to pay for action 2, nearly all of it is signal.
    #[test]
    fn the_signal_is_what_sets_agree_on() {
        let _rng = crate::torch_rng_lock();
        tch::set_num_threads(1);
        let mut cfg = absolute();
        cfg.model.mlp_units = 128;
        tch::manual_seed(0);
        let blinded = learner(&cfg);
        blind_to_actions(&blinded.vs);
        let (start, prev) = fresh_starts(&blinded, 512);
        let g = actor_gradients(&blinded, &start, &prev, 16, 32).unwrap();
        assert!(g.returns > 0.0 && g.agreement.abs() < 0.3, "an action-blind model's return gradient is noise: {g:?}");

        let (paid, start, prev) = reward_for_action_two();
        let g = actor_gradients(&paid, &start, &prev, 4, 32).unwrap();
        assert!(g.agreement > 0.75, "a reward for one action is signal: {g:?}");
        assert!((g.signal / g.returns - g.agreement.sqrt()).abs() < 0.1, "{g:?}");
    }

    /// The KL pulls towards keeping the last action: where that is the paid-for action 2 it
    /// pushes the way the returns do, where it is action 0 against them.
    #[test]
    fn the_kl_is_against_the_returns_where_it_keeps_another_action() {
        let _rng = crate::torch_rng_lock();
        let (mut paid, start, prev) = reward_for_action_two();
        (paid.cfg.train.residual_kl_weight, paid.cfg.model.variant) = (1.0, Variant::Full);
        let kept = |i: i64| {
            let prev = Tensor::full([prev.size()[0]], i, (Kind::Int64, Device::Cpu)).one_hot(N).to_kind(Kind::Float);
            tch::manual_seed(1);
            actor_gradients(&paid, &start, &prev, 4, 32).unwrap()
        };
        let (zero, two) = (kept(0), kept(2));
        assert!(zero.against[1] > 0.0 && two.against[1] < 0.0, "keeping 0: {zero:?}; keeping 2: {two:?}");
    }

    /// Each regularizer's norm carries its weight (linear in it, 0 at 0), the return
    /// term's does not; whether it trains follows the variant, and it is measured either way.
    #[test]
    fn each_term_carries_its_weight() {
        let _rng = crate::torch_rng_lock();
        tch::set_num_threads(1);
        let mut l = learner(&absolute());
        let (start, prev) = fresh_starts(&l, 64);
        let mut at = |kl: f64, entropy: f64, variant| {
            (l.cfg.train.residual_kl_weight, l.cfg.train.actor_entropy, l.cfg.model.variant) = (kl, entropy, variant);
            tch::manual_seed(3);
            actor_gradients(&l, &start, &prev, 2, 32).unwrap()
        };
        let one = at(0.01, 3e-4, Variant::Full);
        let ten = at(0.1, 0.0, Variant::Full);
        assert!(one.kl > 0.0 && one.entropy > 0.0 && one.regularized, "{one:?}");
        assert!((ten.kl / one.kl - 10.0).abs() < 1e-3, "KL ×10: {} against {}", ten.kl, one.kl);
        assert_eq!(ten.entropy, 0.0);
        assert!((ten.returns - one.returns).abs() < 1e-6 * one.returns, "{} against {}", ten.returns, one.returns);
        assert!(!at(0.01, 3e-4, Variant::Absolute).regularized);
    }

    /// A parameter the term does not reach gets zeros, in its place in the concatenation.
    #[test]
    fn an_unreached_parameter_pulls_with_zero() {
        let (a, b) = (
            Tensor::ones([2], (Kind::Float, Device::Cpu)).set_requires_grad(true),
            Tensor::ones([3], (Kind::Float, Device::Cpu)).set_requires_grad(true),
        );
        let g = flat_gradient(&(&a * 2.0).sum(Kind::Float), &[b.shallow_clone(), a.shallow_clone()]);
        assert_eq!(Vec::<f32>::try_from(&g).unwrap(), vec![0.0, 0.0, 0.0, 2.0, 2.0]);
        let constant = Tensor::ones([], (Kind::Float, Device::Cpu));
        assert_eq!(flat_gradient(&constant, &[a, b]).size(), [5]);
    }

    /// Too few start states for two sets is an error, not a panic.
    #[test]
    fn too_few_states_is_an_error() {
        let _rng = crate::torch_rng_lock();
        let l = learner(&absolute());
        let (start, prev) = fresh_starts(&l, 5);
        let err = actor_gradients(&l, &start, &prev, 2, 3).unwrap_err();
        assert!(err.to_string().contains("and 6 states"), "{err}");
    }
}
