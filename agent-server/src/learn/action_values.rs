//! What the world model says each discrete action is worth. For a start state s and
//! every action i, `Q(s, i)` is the λ-return of a rollout that takes i first and then
//! follows the actor for H − 1 steps, bootstrapped with the slow critic: behaviour
//! learning's R_0 with the first action chosen. The discrete actor's REINFORCE gradient
//! can only prefer an action where these differ by more than one rollout's noise; a
//! model whose imagination ignores the actions gives it nothing to learn from.
//!
//! Each seed's rollouts of the n actions share their random draws (common random
//! numbers), so the differences between actions are theirs more than the sampler's.
//!
//! Beside the values, how far the first action moves the imagined state itself, right
//! after it and at the horizon: the spread over actions of the prior's mean in units of
//! its standard deviation. Near 0 the next latents of all actions overlap, so the
//! transition ignores the action; states apart with values alike point at the reward
//! head and critic instead.
use anyhow::{bail, Result};
use tch::{Kind, Tensor};

use super::imagine::imagine;
use super::losses::imagined_returns;
use crate::config::TrainConfig;
use crate::model::actor::PolicyDist;
use crate::model::rssm::State;
use crate::model::ResWm;

pub struct ActionValues {
    /// [seeds, n, N]: Q(s, i) of each seed's rollout.
    pub q: Tensor,
    /// [N, n]: the actor's π(i | s).
    pub probs: Tensor,
    /// [2]: after the first step and at the horizon, the prior mean's standard deviation
    /// over the first actions (one seed's rollouts) over the prior's standard deviation,
    /// per latent dimension; the mean over seeds, states and dimensions.
    pub state_gap: Tensor,
}

/// Q(s, i) for the `start` states [N] with their `prev_action` [N, n] (one-hot), over
/// `seeds` rollouts each; an error for a continuous actor. Call under `no_grad`; it
/// reseeds libtorch's generator.
pub fn action_values(
    m: &ResWm,
    start: &State,
    prev_action: &Tensor,
    cfg: &TrainConfig,
    seeds: i64,
) -> Result<ActionValues> {
    let feat0 = start.feat();
    let PolicyDist::Categorical { logits, .. } = m.actor.dist(&feat0, prev_action) else {
        bail!("action values are of discrete actions; this actor's are continuous");
    };
    let (n_states, n) = (prev_action.size()[0], prev_action.size()[1]);
    let ones = Tensor::ones([n_states], (Kind::Float, prev_action.device()));
    let mut q = Vec::with_capacity((seeds * n) as usize);
    let mut state_gap = Tensor::zeros([2], (Kind::Float, prev_action.device()));
    for seed in 0..seeds {
        let (mut means, mut stds) = (Vec::with_capacity(n as usize), Vec::with_capacity(n as usize));
        for i in 0..n {
            tch::manual_seed(seed);
            let first =
                Tensor::full([n_states], i, (Kind::Int64, prev_action.device())).one_hot(n).to_kind(Kind::Float);
            let u0 = m.actor.transition_input(&first, &first, prev_action);
            let next = m.rssm.img_step(start, &u0, true);
            let rest = imagine(m, &next, &first, &ones, cfg.horizon - 1);
            let feat = Tensor::cat(&[feat0.unsqueeze(0), rest.feat], 0);
            let (mean, std) = m.rssm.prior_stats(&feat.get(cfg.horizon).narrow(-1, 0, m.rssm.deter));
            means.push(Tensor::stack(&[&next.mean, &mean], 0));
            stds.push(Tensor::stack(&[&next.std, &std], 0));
            let input = Tensor::cat(&[u0.unsqueeze(0), rest.input], 0);
            let prev = Tensor::cat(&[prev_action.unsqueeze(0), rest.prev_action], 0);
            q.push(imagined_returns(m, &feat, &input, &prev, cfg).returns.get(0));
        }
        // [n, 2, N, S] each: the spread over actions against the prior's own.
        let (means, stds) = (Tensor::stack(&means, 0), Tensor::stack(&stds, 0));
        let gap = means.std_dim(0, true, false) / stds.mean_dim(0, false, Kind::Float);
        state_gap += gap.mean_dim(&[1i64, 2][..], false, Kind::Float) / seeds as f64;
    }
    Ok(ActionValues {
        q: Tensor::stack(&q, 0).view([seeds, n, n_states]),
        probs: logits.softmax(-1, Kind::Float),
        state_gap,
    })
}

/// The summary the `action-values` command prints: means over the start states, the Q's
/// in units of the return scale S (what divides the actor's advantages).
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// max_i Q̄ − min_i Q̄, Q̄ the mean over seeds.
    pub range: f64,
    /// The standard deviation of one rollout's Q over seeds: the noise of one sample.
    pub noise: f64,
    /// Σ_i π_i·Q̄_i − mean_i Q̄_i: how much better than uniform the actor's choice is.
    pub gain: f64,
    /// π of the best and of the worst action by Q̄.
    pub p_best: f64,
    pub p_worst: f64,
    /// Per action: mean of Q̄_i − mean_j Q̄_j, and of π_i.
    pub per_action: Vec<(f64, f64)>,
    /// How far the first action moves the imagined state, after it and at the horizon,
    /// in the prior's standard deviations (`ActionValues::state_gap`).
    pub state_gap: [f64; 2],
}

pub fn summarize(v: &ActionValues, scale: f64) -> Summary {
    let mean = v.q.mean_dim(0, false, Kind::Float).transpose(0, 1); // [N, n]
    let centred = &mean - mean.mean_dim(-1, true, Kind::Float);
    let avg = |t: &Tensor| t.mean(Kind::Float).double_value(&[]) / scale;
    let at = |idx: Tensor| v.probs.gather(-1, &idx.unsqueeze(-1), false).mean(Kind::Float).double_value(&[]);
    let seeds = v.q.size()[0];
    let per_action = (0..mean.size()[1])
        .map(|i| (avg(&centred.select(1, i)), v.probs.select(1, i).mean(Kind::Float).double_value(&[])))
        .collect();
    Summary {
        range: avg(&(mean.amax(-1, false) - mean.amin(-1, false))),
        noise: if seeds > 1 { avg(&v.q.std_dim(0, true, false)) } else { 0.0 },
        gain: avg(&(&v.probs * &centred).sum_dim_intlist(-1, false, Kind::Float)),
        p_best: at(mean.argmax(-1, false)),
        p_worst: at(mean.argmin(-1, false)),
        per_action,
        state_gap: [v.state_gap.double_value(&[0]), v.state_gap.double_value(&[1])],
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::config::{Config, Variant};
    use crate::learn::learner::DreamerLearner;
    use crate::learn::losses;
    use crate::learn::replay::{assemble, Episode, Frames};
    use crate::rng::Rng;
    use crate::spec::{ActionSpace, EnvSpec, ObsSpec};
    use tch::Device;

    pub(crate) const N: i64 = 3;

    pub(crate) fn spec() -> EnvSpec {
        EnvSpec { obs: ObsSpec::Vector { dim: 3 }, action: ActionSpace::Discrete { n: N } }
    }

    pub(crate) fn absolute() -> Config {
        let mut cfg = Config::preset("tiny").unwrap();
        cfg.model.variant = Variant::Absolute;
        cfg
    }

    /// Start states with their previous actions: fresh states, no action before.
    fn starts(m: &ResWm, n: i64) -> (State, Tensor) {
        (m.rssm.initial(n, Device::Cpu), Tensor::zeros([n, N], (Kind::Float, Device::Cpu)))
    }

    /// Zeroes the weights of `layer`'s last `n` input columns: it no longer reads them.
    fn blind(vs: &tch::nn::VarStore, layer: &str, n: i64) {
        tch::no_grad(|| {
            for (name, w) in vs.variables() {
                if name == format!("{layer}.weight") {
                    let cols = w.size()[1];
                    let _ = w.narrow(1, cols - n, n).zero_();
                }
            }
        });
    }

    /// The transition, the reward head and the slow critic no longer read the action: the
    /// last `N` input columns of their first layers, where the action comes in.
    pub(crate) fn blind_to_actions(vs: &tch::nn::VarStore) {
        blind(vs, "rssm.img_in", N);
        blind(vs, "reward.l0", N);
        blind(vs, "critic_target.l0", N);
    }

    /// A model whose transition, reward head and slow critic do not read the action gives
    /// every first action the same Q and the same imagined states in each seed (the draws
    /// are shared), while Q still varies between seeds (the noise is measured, not zero).
    /// The same model before it is blinded puts the actions' next states apart.
    #[test]
    fn an_action_blind_model_values_every_action_alike() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let cfg = absolute();
        let (vs, m) = crate::model::build(&cfg.model, &spec(), Device::Cpu);
        let (start, prev) = starts(&m, 6);
        let seeing = tch::no_grad(|| action_values(&m, &start, &prev, &cfg.train, 3)).unwrap();
        let [first, last] = summarize(&seeing, 1.0).state_gap;
        assert!(first > 0.05 && last > 0.05, "a fresh model reads the action: state gaps {first}, {last}");
        blind_to_actions(&vs);
        let v = tch::no_grad(|| action_values(&m, &start, &prev, &cfg.train, 3)).unwrap();
        assert_eq!(v.q.size(), [3, N, 6]);
        let s = summarize(&v, 1.0);
        assert!(s.range < 1e-5, "action-blind range {}", s.range);
        assert!(s.noise > 1e-4, "seeds differ: noise {}", s.noise);
        assert!(s.gain.abs() < 1e-5, "gain {}", s.gain);
        assert_eq!(s.state_gap.map(|x| x < 1e-5), [true, true], "{:?}", s.state_gap);
    }

    /// A learner trained on data where the reward is 1 exactly when the action is 2, its
    /// slow critic at 0; with the posterior states of that data (16 windows of 8 steps) and
    /// their previous actions.
    pub(crate) fn reward_for_action_two() -> (DreamerLearner, State, Tensor) {
        tch::set_num_threads(1);
        tch::manual_seed(0);
        let cfg = absolute();
        let mut learner = DreamerLearner::new(&cfg, &spec(), None);
        let mut rng = Rng::new(5);
        let picks: Vec<_> = (0..16)
            .map(|_| {
                let (mut obs, mut actions, mut rewards) = (vec![], vec![], vec![]);
                for _ in 0..=8 {
                    obs.extend((0..3).map(|_| rng.below(100) as f32 / 100.0));
                }
                for _ in 0..8 {
                    let a = rng.below(N as u64) as usize;
                    let mut onehot = vec![0f32; N as usize];
                    onehot[a] = 1.0;
                    actions.extend(onehot);
                    rewards.push(if a == 2 { 1.0 } else { 0.0 });
                }
                let ep = Episode::truncated(Frames::F32(obs), actions, rewards);
                (std::sync::Arc::new(ep), 0)
            })
            .collect();
        let batch = assemble(&picks, 8, &spec(), Device::Cpu);
        for _ in 0..300 {
            let (loss, _, _) = losses::world_model_loss(&learner.model, &batch, &cfg.train);
            learner.opt_model.minimize(&loss);
        }
        tch::no_grad(|| {
            for (name, mut t) in learner.vs.variables() {
                if name.starts_with("critic_target.") {
                    let _ = t.zero_();
                }
            }
        });
        let (start, prev) = tch::no_grad(|| {
            let roll = losses::observe(&learner.model, &batch);
            (roll.post.flatten_batch(), batch.prev_action.flatten(0, 1))
        });
        (learner, start, prev)
    }

    /// Trained to pay for action 2, the model values action 2 about 1 above the others,
    /// and the summary says so by action.
    #[test]
    fn a_learnt_reward_for_one_action_makes_it_the_best() {
        let _rng = crate::torch_rng_lock();
        let (learner, start, prev) = reward_for_action_two();
        let cfg = absolute();
        let v = tch::no_grad(|| action_values(&learner.model, &start, &prev, &cfg.train, 2)).unwrap();
        let s = summarize(&v, 1.0);
        let best = s.per_action[2].0;
        assert!(s.range > 0.6 && s.range < 1.4, "range {}", s.range);
        for (i, (q, _)) in s.per_action.iter().enumerate().take(2) {
            assert!(best - q > 0.6, "action 2 ({best}) against action {i} ({q})");
        }
        let p_sum: f64 = s.per_action.iter().map(|(_, p)| p).sum();
        assert!((p_sum - 1.0).abs() < 1e-5, "the actor's π sums to {p_sum}");
    }

    /// The summary by hand: two states, two actions, one seed.
    #[test]
    fn the_summary_by_hand() {
        // Q̄ per state: [1, 3] and [2, 2]; π: [0.25, 0.75] and [0.5, 0.5].
        let q = Tensor::from_slice(&[1f32, 2.0, 3.0, 2.0]).view([1, 2, 2]);
        let probs = Tensor::from_slice(&[0.25f32, 0.75, 0.5, 0.5]).view([2, 2]);
        let v = ActionValues { q, probs, state_gap: Tensor::from_slice(&[0.5f32, 0.25]) };
        let s = summarize(&v, 2.0);
        // range: (2 + 0)/2 states/S; gain: state 1 0.25·(−1) + 0.75·1 = 0.5, state 2 0.
        assert!((s.range - 0.5).abs() < 1e-6 && (s.gain - 0.125).abs() < 1e-6, "{s:?}");
        // state 2's tie: argmax and argmin both give its first action.
        assert!((s.p_best - 0.625).abs() < 1e-6 && (s.p_worst - 0.375).abs() < 1e-6, "{s:?}");
        assert_eq!(s.noise, 0.0);
        assert_eq!(s.state_gap, [0.5, 0.25]);
        assert!((s.per_action[0].0 + 0.25).abs() < 1e-6 && (s.per_action[1].1 - 0.625).abs() < 1e-6, "{s:?}");
    }
}
