//! Every loss term of ResWM, in one place.
//!
//! World model (per replayed window, averaged over batch and time):
//!   recon   = ½‖dec(s_t) − o_t‖²            (unit-variance Gaussian, summed over pixels)
//!   reward  = ½(r(s_t, u_t) − r_t)²          (steps that have an action)
//!   cont    = BCE(c(s_t), cont_t)
//!   kl      = β_dyn·max(F, KL[sg(q) ‖ p]) + β_rep·max(F, KL[q ‖ sg(p)])   (KL balancing, free nats F)
//!
//! Behaviour (per imagined step k < H, weighted by w_k = c_0·Π_{j<k} γ·c_{j+1}, detached;
//! c_0 the start state's continue flag from replay):
//!   R_k     = r_k + γ·c_{k+1}·((1 − λ)·v'(s_{k+1}) + λ·R_{k+1}),  R_H = v'(s_H)   (v' the slow critic)
//!   actor   = −R_k / max(1, S)               continuous: gradient through the dynamics
//!           = −log π(a_k)·sg(R_k − v'(s_k)) / max(1, S)   discrete: REINFORCE
//!             − η·H[π]                         entropy bonus
//!             + β_KL·KL(π(δa|·) ‖ N(0, σ²I)) + λ_Δ·‖δa_k‖²   residual regularizers (full, no-odl)
//!   critic  = ½(v(s_k) − sg(R_k))²
//! S is an EMA of the 5th–95th percentile range of R (DreamerV3's return normalisation).
//! Discrete: the KL regularizer is KL(π ‖ softmax(κ·onehot(a_{k−1}))), the pull towards
//! "keep the last action" that N(0, σ²) is for continuous residuals; the energy term is ‖δℓ‖².
//!
//! Model-free plug-in agents (SAC, RAD, DeepMDP; per replayed transition, averaged):
//!   critic  = (Q1(z_t, a) − y)² + (Q2(z_t, a) − y)²,
//!             y = r_t + γ·(1 − d_{t+1})·(min Q̄(z̄_{t+1}, a') − α·log π(a'|z_{t+1}))   (Q̄ the slow critic)
//!   actor   = α·log π(a|z_t) − min Q(sg z_t, a)      a ~ π, through the reparameterised sample
//!             + β_KL·KL(π(δa|·) ‖ N(0, σ²I)) + λ_Δ·‖δa‖²   with the ResWM regularizers
//!   alpha   = α·(−log π − H̄),  H̄ = −|A|            the temperature
//!   latent  = ‖T(z_t, u_t) − sg(z_{t+1})‖² + (R(z_t, u_t) − r_t)²   DeepMDP, ResWM's latent model
//! `a` is the action the critic sees: a_t, or [a_t, a_{t−1}] when it sees the last action;
//! log π is of the env action a_t = tanh(x), x the Gaussian's sample (with residual
//! actions x = a_{t−1} + δa_t), so log π = log N(x) − Σ log(1 − a_t²).
use std::collections::BTreeMap;

use tch::nn::Module;
use tch::{Kind, Reduction, Tensor};

use super::imagine::{Imagination, Policy};
use super::replay::Batch;
use crate::checkpoint::{self, Component};
use crate::config::{TrainConfig, Variant};
use crate::model::nets::preprocess;
use crate::model::rssm::State;
use crate::model::ResWm;

/// KL(N(m1, s1) ‖ N(m2, s2)) of diagonal Gaussians, summed over the last dim.
pub fn gaussian_kl(m1: &Tensor, s1: &Tensor, m2: &Tensor, s2: &Tensor) -> Tensor {
    let var_ratio = (s1 / s2).square();
    let t = ((m1 - m2) / s2).square();
    ((&var_ratio + t - 1.0 - var_ratio.log()) * 0.5).sum_dim_intlist(-1, false, Kind::Float)
}

/// Posterior and prior states over a window, stacked to [B, L, ...].
pub struct Rollout {
    pub post: State,
    pub prior: State,
}

/// Runs the ODL and the RSSM posterior over a replayed window, starting from the
/// zero state (as acting does at an episode's first step).
pub fn observe(m: &ResWm, batch: &Batch) -> Rollout {
    let size = batch.obs.size();
    let (b, l) = (size[0], size[1]);
    let flat = |t: &Tensor| {
        let mut s = vec![b * l];
        s.extend_from_slice(&t.size()[2..]);
        preprocess(&t.reshape(s.as_slice()), &m.spec.obs)
    };
    let embed = m.odl.forward(&flat(&batch.obs), &flat(&batch.prev_obs)).view([b, l, -1]);
    let mut state = m.rssm.initial(b, batch.obs.device());
    let (mut posts, mut priors) = (Vec::new(), Vec::new());
    for t in 0..l {
        let prior = m.rssm.img_step(&state, &batch.prev_input.select(1, t), true);
        let post = m.rssm.obs_step(&prior, &embed.select(1, t), true);
        state = post.shallow();
        priors.push(prior);
        posts.push(post);
    }
    Rollout { post: State::stack_time(&posts), prior: State::stack_time(&priors) }
}

/// The world model's loss and its terms (as plain numbers, for status).
pub fn world_model_loss(m: &ResWm, batch: &Batch, cfg: &TrainConfig) -> (Tensor, Rollout, BTreeMap<String, f64>) {
    let roll = observe(m, batch);
    let feat = roll.post.feat(); // [B, L, F]
    let size = feat.size();
    let (b, l) = (size[0], size[1]);
    let flat_feat = feat.view([b * l, -1]);

    let target = {
        let mut s = vec![b * l];
        s.extend_from_slice(&batch.obs.size()[2..]);
        preprocess(&batch.obs.reshape(s.as_slice()), &m.spec.obs)
    };
    let recon = (m.decode(&flat_feat) - &target).square().flatten(1, -1).sum_dim_intlist(-1, false, Kind::Float) * 0.5;
    let recon = recon.mean(Kind::Float);

    let valid = &batch.valid;
    let reward_pred = m.reward.forward(&Tensor::cat(&[&feat, &batch.input], -1)).squeeze_dim(-1);
    let reward_fit = explained_variance(&reward_pred, &batch.reward, valid);
    let reward = (((reward_pred - &batch.reward).square() * 0.5) * valid).sum(Kind::Float)
        / valid.sum(Kind::Float).clamp_min(1.0);

    let cont_logit = m.cont.forward(&feat).squeeze_dim(-1);
    let cont = cont_logit.binary_cross_entropy_with_logits::<Tensor>(&batch.cont, None, None, Reduction::Mean);

    let (kl, kl_value) = kl_balance(&roll.post, &roll.prior, cfg);

    let total = &recon + &reward + &cont + &kl;
    let mut terms = BTreeMap::new();
    terms.insert("wm/recon".into(), recon.double_value(&[]));
    terms.insert("wm/reward".into(), reward.double_value(&[]));
    if let Some(fit) = reward_fit {
        terms.insert("wm/reward_fit".into(), fit);
    }
    terms.insert("wm/cont".into(), cont.double_value(&[]));
    terms.insert("wm/kl".into(), kl_value);
    terms.insert("wm/total".into(), total.double_value(&[]));
    (total, roll, terms)
}

/// The share of the targets' variance over valid steps that `pred` explains, `1 − SSE/SST`:
/// 1 for exact predictions, 0 for the batch mean everywhere, below 0 for worse. A reward
/// loss alone cannot say whether the head has learned when rewards come (sparse Atari
/// rewards make its MSE about their variance either way). `None` where the targets are
/// constant (a variance under 1e-8, which float32 rounding alone can leave).
pub fn explained_variance(pred: &Tensor, target: &Tensor, valid: &Tensor) -> Option<f64> {
    tch::no_grad(|| {
        let n = valid.sum(Kind::Float).clamp_min(1.0);
        let mean = (target * valid).sum(Kind::Float) / &n;
        let sst = ((target - mean).square() * valid).sum(Kind::Float).double_value(&[]);
        let sse = ((pred - target).square() * valid).sum(Kind::Float).double_value(&[]);
        (sst > 1e-8 * n.double_value(&[])).then(|| 1.0 - sse / sst)
    })
}

/// KL balancing with free nats: `β_dyn·max(F, KL[sg(q) ‖ p]) + β_rep·max(F, KL[q ‖ sg(p)])`,
/// averaged; and the KL's value, for status.
pub fn kl_balance(post: &State, prior: &State, cfg: &TrainConfig) -> (Tensor, f64) {
    let kl_dyn = gaussian_kl(&post.mean.detach(), &post.std.detach(), &prior.mean, &prior.std);
    let kl_rep = gaussian_kl(&post.mean, &post.std, &prior.mean.detach(), &prior.std.detach());
    let value = kl_dyn.mean(Kind::Float).double_value(&[]);
    let loss = kl_dyn.clamp_min(cfg.free_nats).mean(Kind::Float) * cfg.kl_dyn_scale
        + kl_rep.clamp_min(cfg.free_nats).mean(Kind::Float) * cfg.kl_rep_scale;
    (loss, value)
}

/// λ-returns over [H, N]: `reward` r_0..r_{H-1}, `value` v_0..v_H, `discount` γ·c_1..γ·c_H.
pub fn lambda_return(reward: &Tensor, value: &Tensor, discount: &Tensor, lambda: f64) -> Tensor {
    let h = reward.size()[0];
    let mut next = value.get(h);
    let mut out = Vec::with_capacity(h as usize);
    for k in (0..h).rev() {
        let bootstrap = value.get(k + 1) * (1.0 - lambda) + &next * lambda;
        next = reward.get(k) + discount.get(k) * bootstrap;
        out.push(next.shallow_clone());
    }
    out.reverse();
    Tensor::stack(&out, 0)
}

/// `KL(N(mean, std²) ‖ N(0, σ²))` per row.
pub fn residual_kl(mean: &Tensor, std: &Tensor, sigma: f64) -> Tensor {
    let zeros = mean.zeros_like();
    gaussian_kl(mean, std, &zeros, &(zeros.ones_like() * sigma))
}

/// `λ_Δ·‖δa‖²` per row; its gradient is `2·λ_Δ·δa`.
pub fn energy_penalty(residual: &Tensor, weight: f64) -> Tensor {
    residual.square().sum_dim_intlist(-1, false, Kind::Float) * weight
}

/// `log π(a)` of a tanh-squashed Gaussian whose sample was `mean + std·noise`, and
/// `a = tanh(·)` of it (plus any offset): per row.
pub fn squashed_log_prob(noise: &Tensor, std: &Tensor, action: &Tensor) -> Tensor {
    let gauss = (noise.square() * -0.5 - std.log() - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(
        -1,
        false,
        Kind::Float,
    );
    gauss - (action.square().neg() + 1.0 + 1e-6).log().sum_dim_intlist(-1, false, Kind::Float)
}

/// The twin critics' squared TD errors against the (detached) target `y`.
pub fn critic_loss(q1: &Tensor, q2: &Tensor, y: &Tensor) -> Tensor {
    let y = y.detach();
    (q1 - &y).square().mean(Kind::Float) + (q2 - &y).square().mean(Kind::Float)
}

/// `α·log π − min(Q1, Q2)`, α detached.
pub fn sac_actor_loss(log_pi: &Tensor, q1: &Tensor, q2: &Tensor, alpha: &Tensor) -> Tensor {
    (alpha.detach() * log_pi - q1.minimum(q2)).mean(Kind::Float)
}

/// The temperature's loss: α rises while the policy's entropy is below `target_entropy`.
pub fn temperature_loss(log_alpha: &Tensor, log_pi: &Tensor, target_entropy: f64) -> Tensor {
    (log_alpha.exp() * (-log_pi.detach() - target_entropy)).mean(Kind::Float)
}

/// DeepMDP's latent losses: the transition's squared error against the next features
/// (detached, so the encoder is not pulled towards whatever the transition predicts)
/// and the reward head's.
pub fn latent_losses(next_pred: &Tensor, next: &Tensor, reward_pred: &Tensor, reward: &Tensor) -> (Tensor, Tensor) {
    let transition = (next_pred - next.detach()).square().sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
    (transition, (reward_pred - reward).square().mean(Kind::Float))
}

/// EMA of the 5th–95th percentile range of returns; the actor divides by max(1, S).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReturnNorm {
    pub range: f64,
    pub decay: f64,
    pub initialised: bool,
}

impl ReturnNorm {
    pub fn new(decay: f64) -> Self {
        ReturnNorm { range: 0.0, decay, initialised: false }
    }

    pub fn update(&mut self, returns: &Tensor) -> f64 {
        let flat = returns.detach().flatten(0, -1).to_kind(Kind::Float);
        let lo = flat.quantile_scalar(0.05, None, false, "linear").double_value(&[]);
        let hi = flat.quantile_scalar(0.95, None, false, "linear").double_value(&[]);
        let range = hi - lo;
        self.range = if self.initialised { self.decay * self.range + (1.0 - self.decay) * range } else { range };
        self.initialised = true;
        self.scale()
    }

    pub fn scale(&self) -> f64 {
        self.range.max(1.0)
    }
}

/// The return scale's EMA; `decay` comes from the config.
impl Component for ReturnNorm {
    fn save(&self, state: &mut checkpoint::State) -> anyhow::Result<()> {
        state.put("range", self.range)?;
        state.put("initialised", self.initialised)
    }

    fn load(&mut self, state: &checkpoint::State) -> anyhow::Result<()> {
        self.range = state.get("range")?;
        self.initialised = state.get("initialised")?;
        Ok(())
    }
}

pub struct BehaviorLosses {
    /// The sum of `parts`' terms that this variant trains with.
    pub actor: Tensor,
    pub parts: ActorParts,
    pub critic: Tensor,
    pub terms: BTreeMap<String, f64>,
}

/// The actor's loss term by term, each weighted as it enters `actor`
/// (`learn/actor_gradients.rs` measures what each pulls).
pub struct ActorParts {
    /// −R/S (continuous) or −log π·sg(A)/S (discrete).
    pub returns: Tensor,
    /// −η·H[π].
    pub entropy: Tensor,
    /// β_KL·KL and the energy penalty; in `actor` only where `regularized`.
    pub kl: Tensor,
    pub energy: Tensor,
    pub regularized: bool,
}

/// What the model predicts along an imagined rollout, each [H, N] (`target_v` [H+1, N]).
pub struct Returns {
    pub reward: Tensor,
    /// γ·c(s_{k+1}).
    pub discount: Tensor,
    /// v'(s_k, a_{k−1}), the slow critic.
    pub target_v: Tensor,
    /// R_k, the λ-returns.
    pub returns: Tensor,
}

/// The λ-returns of a rollout: `feat` [H+1, N, F] s_0 … s_H, `input` [H, N, U] u_k and
/// `prev_action` [H+1, N, A] a_{k−1} beside s_k.
pub fn imagined_returns(m: &ResWm, feat: &Tensor, input: &Tensor, prev_action: &Tensor, cfg: &TrainConfig) -> Returns {
    let h = input.size()[0];
    let reward = m.reward.forward(&Tensor::cat(&[&feat.narrow(0, 0, h), input], -1)).squeeze_dim(-1);
    let discount = m.cont.forward(&feat.narrow(0, 1, h)).squeeze_dim(-1).sigmoid() * cfg.gamma;
    let seen = m.actor.seen(prev_action);
    let target_v = m.critic_target.forward(&Tensor::cat(&[feat, &seen], -1)).squeeze_dim(-1);
    let returns = lambda_return(&reward, &target_v, &discount, cfg.lambda);
    Returns { reward, discount, target_v, returns }
}

/// Actor and critic losses on an imagined rollout.
pub fn behavior_losses(
    m: &ResWm,
    imag: &Imagination,
    variant: Variant,
    cfg: &TrainConfig,
    norm: &mut ReturnNorm,
) -> BehaviorLosses {
    let h = imag.residual.size()[0];
    let feat_now = imag.feat.narrow(0, 0, h);
    let seen = m.actor.seen(&imag.prev_action);
    let Returns { reward, discount, target_v, returns } =
        imagined_returns(m, &imag.feat, &imag.input, &imag.prev_action, cfg);
    // w_k = c_0 · Π_{j<k} γ·c_{j+1}: the chain starts with the start state's own flag
    // (DreamerV2 and V3 do the same), so a rollout from a terminal state weighs nothing.
    let weight = {
        let d = discount.detach();
        let ones = d.narrow(0, 0, 1).ones_like();
        Tensor::cat(&[ones, d.narrow(0, 0, h - 1)], 0).cumprod(0, Kind::Float) * imag.start_cont.unsqueeze(0)
    };
    let scale = norm.update(&returns);
    let wmean = |x: &Tensor| (&weight * x).mean(Kind::Float);

    let (objective, entropy, reg_kl) = match &imag.policy {
        Policy::Gaussian { mean, std } => {
            let entropy = std.log().sum_dim_intlist(-1, false, Kind::Float)
                + 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln() * mean.size()[2] as f64;
            (wmean(&returns) / scale, entropy, residual_kl(mean, std, cfg.residual_sigma))
        }
        Policy::Categorical { logits, index, .. } => {
            let logp = logits.log_softmax(-1, Kind::Float);
            let taken = logp.gather(-1, &index.unsqueeze(-1), false).squeeze_dim(-1);
            let advantage = (&returns - target_v.narrow(0, 0, h)).detach() / scale;
            let entropy = -(logp.exp() * &logp).sum_dim_intlist(-1, false, Kind::Float);
            let prev = imag.prev_action.narrow(0, 0, h);
            let keep = (prev * m.actor.kappa).log_softmax(-1, Kind::Float);
            let kl = (logp.exp() * (&logp - keep)).sum_dim_intlist(-1, false, Kind::Float);
            (wmean(&(taken * advantage)), entropy, kl)
        }
    };
    let parts = ActorParts {
        returns: -objective,
        entropy: wmean(&entropy) * -cfg.actor_entropy,
        kl: wmean(&reg_kl) * cfg.residual_kl_weight,
        energy: wmean(&energy_penalty(&imag.residual, cfg.energy_weight)),
        // The regularizers act on residuals: `absolute` and `no-reg` have none.
        regularized: cfg.residual_reg.unwrap_or(variant.regularized()),
    };
    let mut actor = &parts.returns + &parts.entropy;
    let mut regularizer = 0.0;
    if parts.regularized {
        let reg = &parts.kl + &parts.energy;
        regularizer = reg.double_value(&[]);
        actor += reg;
    }

    let value = m.critic.forward(&Tensor::cat(&[feat_now.detach(), seen.narrow(0, 0, h).detach()], -1)).squeeze_dim(-1);
    let critic = wmean(&((value - returns.detach()).square() * 0.5));

    let mut terms = BTreeMap::new();
    terms.insert("actor/loss".into(), actor.double_value(&[]));
    terms.insert("actor/entropy".into(), entropy.mean(Kind::Float).double_value(&[]));
    terms.insert("actor/residual_kl".into(), reg_kl.mean(Kind::Float).double_value(&[]));
    terms.insert(
        "actor/residual_sq".into(),
        imag.residual.square().sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float).double_value(&[]),
    );
    terms.insert("actor/return_scale".into(), scale);
    // What the residual regularizers added to the actor's loss (0 where the variant has none).
    terms.insert("actor/regularizer".into(), regularizer);
    terms.insert("critic/loss".into(), critic.double_value(&[]));
    terms.insert("imag/return".into(), returns.mean(Kind::Float).double_value(&[]));
    terms.insert("imag/reward".into(), reward.mean(Kind::Float).double_value(&[]));
    BehaviorLosses { actor, parts, critic, terms }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn as nn_vs;
    use tch::Device;

    fn state(mean: &Tensor, std: &Tensor) -> State {
        let z = mean.zeros_like();
        State { deter: z.shallow_clone(), stoch: z, mean: mean.shallow_clone(), std: std.shallow_clone() }
    }

    /// A discrete rollout with a known sign of advantage: the reward head outputs the
    /// constant `reward`, the slow critic 0, so every advantage has `reward`'s sign.
    fn discrete_rollout(reward: f64) -> (crate::model::ResWm, nn_vs::VarStore, Imagination) {
        let spec = crate::spec::EnvSpec {
            obs: crate::spec::ObsSpec::Vector { dim: 3 },
            action: crate::spec::ActionSpace::Discrete { n: 4 },
        };
        let cfg = crate::config::Config::preset("tiny").unwrap();
        let (vs, m) = crate::model::build(&cfg.model, &spec, Device::Cpu);
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                if name.starts_with("reward.") || name.starts_with("critic_target.") {
                    let bias = name.starts_with("reward.") && name.ends_with("out.bias");
                    let _ = t.fill_(if bias { reward } else { 0.0 });
                }
            }
        });
        let (h, n, a) = (3, 5, 4);
        let feat = Tensor::randn([h + 1, n, m.rssm.deter + m.rssm.stoch], (Kind::Float, Device::Cpu));
        let index = Tensor::randint(a, [h, n], (Kind::Int64, Device::Cpu));
        let onehot = index.one_hot(a).to_kind(Kind::Float);
        let prev = Tensor::cat(&[Tensor::zeros([1, n, a], (Kind::Float, Device::Cpu)), onehot.shallow_clone()], 0);
        let logits = Tensor::randn([h, n, a], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let imag = Imagination {
            feat,
            prev_action: prev,
            residual: logits.shallow_clone(),
            input: onehot.shallow_clone(),
            policy: Policy::Categorical { logits: logits.shallow_clone(), residual: logits, index },
            start_cont: Tensor::ones([n], (Kind::Float, Device::Cpu)),
        };
        (m, vs, imag)
    }

    /// REINFORCE: a positive advantage makes the taken action likelier (the loss falls as
    /// its logit rises), a negative one less likely.
    #[test]
    fn the_discrete_actor_climbs_the_advantage() {
        let _rng = crate::torch_rng_lock();
        let mut t = crate::config::Config::preset("tiny").unwrap().train;
        (t.actor_entropy, t.energy_weight, t.residual_kl_weight) = (0.0, 0.0, 0.0);
        for (reward, sign) in [(1.0, -1.0), (-1.0, 1.0)] {
            let (m, _vs, imag) = discrete_rollout(reward);
            let Policy::Categorical { logits, index, .. } = &imag.policy else { unreachable!() };
            let b = behavior_losses(&m, &imag, Variant::NoReg, &t, &mut ReturnNorm::new(0.99));
            let g = Tensor::run_backward(&[&b.actor], &[logits], false, false).remove(0);
            let taken = g.gather(-1, &index.unsqueeze(-1), false);
            let agrees = (taken * sign).gt(0.0).all().int64_value(&[]);
            assert_eq!(agrees, 1, "reward {reward}: d loss / d logit of the taken action must have sign {sign}");
        }
    }

    /// Imagined returns discount each step by γ·c(ŝ_{k+1}), the continue head at the next
    /// state: with r = 1, v' = 0 and c = 1 they are the λ-returns 1 + γλ + (γλ)² …; with
    /// c = 0 each is its own reward.
    #[test]
    fn imagined_returns_discount_by_the_next_states_continue_flag() {
        let _rng = crate::torch_rng_lock();
        let t = crate::config::Config::preset("tiny").unwrap().train;
        let gl = t.gamma * t.lambda;
        for (cont_logit, want) in [(100.0, (3.0 + 2.0 * gl + gl * gl) / 3.0), (-100.0, 1.0)] {
            let (m, vs, imag) = discrete_rollout(1.0);
            tch::no_grad(|| {
                for (name, mut w) in vs.variables() {
                    if name.starts_with("cont.") {
                        let _ = w.fill_(if name.ends_with("out.bias") { cont_logit } else { 0.0 });
                    }
                }
            });
            let b = behavior_losses(&m, &imag, Variant::NoReg, &t, &mut ReturnNorm::new(0.99));
            let got = b.terms["imag/return"];
            assert!((got - want).abs() < 1e-5, "continue logit {cont_logit}: mean return {got}, want {want}");
        }
    }

    /// The discrete regularizer is KL(π ‖ softmax(κ·onehot(a_{k−1}))), not the reverse.
    #[test]
    fn the_discrete_residual_kl_is_of_the_policy_from_keep_the_last_action() {
        let _rng = crate::torch_rng_lock();
        let t = crate::config::Config::preset("tiny").unwrap().train;
        let (m, _vs, imag) = discrete_rollout(0.0);
        let Policy::Categorical { logits, .. } = &imag.policy else { unreachable!() };
        let b = behavior_losses(&m, &imag, Variant::Full, &t, &mut ReturnNorm::new(0.99));
        let logp = logits.log_softmax(-1, Kind::Float);
        let keep = (imag.prev_action.narrow(0, 0, 3) * m.actor.kappa).log_softmax(-1, Kind::Float);
        let forward = (logp.exp() * (&logp - &keep)).sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
        let reverse = (keep.exp() * (&keep - &logp)).sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
        let got = b.terms["actor/residual_kl"];
        assert!((got - forward.double_value(&[])).abs() < 1e-5, "{got} vs KL(π‖keep) {forward}");
        assert!((got - reverse.double_value(&[])).abs() > 1e-3, "it is not KL(keep‖π)");
    }

    /// Which side of each term is stop-gradiented, the β scales, and the free-nats floor.
    #[test]
    fn kl_balancing_sends_beta_dyn_to_the_prior_and_beta_rep_to_the_posterior() {
        let _rng = crate::torch_rng_lock();
        let mut cfg = crate::config::Config::preset("tiny").unwrap().train;
        (cfg.kl_dyn_scale, cfg.kl_rep_scale, cfg.free_nats) = (0.5, 0.1, 1.0);
        let leaf = |v: &[f32]| Tensor::from_slice(v).view([1, -1]).set_requires_grad(true);
        // Far apart: the KL is above the floor.
        let (qm, qs) = (leaf(&[2.0, -1.0]), leaf(&[0.5, 0.7]));
        let (pm, ps) = (leaf(&[-1.0, 1.0]), leaf(&[1.0, 1.2]));
        let (loss, value) = kl_balance(&state(&qm, &qs), &state(&pm, &ps), &cfg);
        let plain = gaussian_kl(&qm, &qs, &pm, &ps).sum(Kind::Float);
        assert!((value - plain.double_value(&[])).abs() < 1e-5 && value > cfg.free_nats);
        let g = Tensor::run_backward(&[&loss], &[&qm, &pm], false, false);
        let p = Tensor::run_backward(&[&plain], &[&qm, &pm], false, false);
        assert!(g[0].allclose(&(&p[0] * 0.1), 1e-5, 1e-6, false), "the posterior gets β_rep: {} vs {}", g[0], p[0]);
        assert!(g[1].allclose(&(&p[1] * 0.5), 1e-5, 1e-6, false), "the prior gets β_dyn: {} vs {}", g[1], p[1]);
        assert!(((loss.double_value(&[])) - 0.6 * value).abs() < 1e-5);
        // Close together: below the floor, a constant (β_dyn + β_rep)·F, and no gradient.
        let (qm, pm) = (leaf(&[0.1, 0.0]), leaf(&[0.0, 0.0]));
        let ones = Tensor::ones([1, 2], (Kind::Float, Device::Cpu));
        let (loss, _) = kl_balance(&state(&qm, &ones), &state(&pm, &ones), &cfg);
        assert!((loss.double_value(&[]) - 0.6).abs() < 1e-6);
        let g = Tensor::run_backward(&[&loss], &[&qm, &pm], false, true);
        assert!(g.iter().all(|g| !g.defined() || g.abs().sum(Kind::Float).double_value(&[]) == 0.0));
    }

    #[test]
    fn gaussian_kl_matches_the_closed_form() {
        let _rng = crate::torch_rng_lock();
        // KL(N(μ, s²) ‖ N(0, σ²)) = log(σ/s) + (s² + μ²)/(2σ²) − ½, per dimension.
        let (mu, s, sigma) = ([0.3f32, -1.2], [0.5f32, 2.0], 0.7f32);
        let want: f32 =
            mu.iter().zip(s).map(|(m, s)| (sigma / s).ln() + (s * s + m * m) / (2.0 * sigma * sigma) - 0.5).sum();
        let m1 = Tensor::from_slice(&mu);
        let s1 = Tensor::from_slice(&s);
        let m2 = Tensor::zeros([2], (Kind::Float, Device::Cpu));
        let s2 = Tensor::full([2], sigma as f64, (Kind::Float, Device::Cpu));
        let got = gaussian_kl(&m1, &s1, &m2, &s2).double_value(&[]) as f32;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        assert!(gaussian_kl(&m1, &s1, &m1, &s1).double_value(&[]).abs() < 1e-7);
        let got = residual_kl(&m1, &s1, sigma as f64).double_value(&[]) as f32;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    fn col(v: &[f32]) -> Tensor {
        Tensor::from_slice(v).view([-1, 1])
    }

    #[test]
    fn explained_variance_by_hand() {
        let target = Tensor::from_slice(&[0.0f32, 21.0, 0.0, 0.0, 5.0]).view([1, 5]);
        let valid = Tensor::from_slice(&[1.0f32, 1.0, 1.0, 1.0, 0.0]).view([1, 5]);
        let fit = |p: &[f32]| explained_variance(&Tensor::from_slice(p).view([1, 5]), &target, &valid).unwrap();
        // Valid targets 0, 21, 0, 0: mean 5.25, SST = 3·5.25² + 15.75² = 330.75; the masked
        // step's prediction never counts.
        assert!((fit(&[0.0, 21.0, 0.0, 0.0, 99.0]) - 1.0).abs() < 1e-6);
        assert!(fit(&[5.25, 5.25, 5.25, 5.25, -7.0]).abs() < 1e-6);
        assert!((fit(&[0.0, 0.0, 0.0, 0.0, 5.0]) - (1.0 - 441.0 / 330.75)).abs() < 1e-5);
        assert!((fit(&[1.0, 20.0, 1.0, 1.0, 0.0]) - (1.0 - 4.0 / 330.75)).abs() < 1e-5);
        let flat = Tensor::from_slice(&[3.0f32; 5]).view([1, 5]);
        assert_eq!(explained_variance(&flat, &flat, &valid), None);
        // Seven rewards of 0.1 leave a float32 SST of ~4e-16, not 0: still constant.
        let tenth = Tensor::from_slice(&[0.1f32; 7]).view([1, 7]);
        assert_eq!(explained_variance(&(&tenth * 0.0), &tenth, &tenth.ones_like()), None);
    }

    #[test]
    fn lambda_return_by_hand() {
        let _rng = crate::torch_rng_lock();
        // H = 3, γ = 0.9, λ = 0.5; rewards 1, 2, 3; values v_0..v_3 = 10, 20, 30, 40.
        let (r, v) = (col(&[1.0, 2.0, 3.0]), col(&[10.0, 20.0, 30.0, 40.0]));
        let d = col(&[0.9, 0.9, 0.9]);
        // R_2 = 3 + 0.9·40 = 39
        // R_1 = 2 + 0.9·(0.5·30 + 0.5·39) = 33.05
        // R_0 = 1 + 0.9·(0.5·20 + 0.5·33.05) = 24.8725
        let got: Vec<f32> = lambda_return(&r, &v, &d, 0.5).view([-1]).try_into().unwrap();
        for (g, w) in got.iter().zip([24.8725f32, 33.05, 39.0]) {
            assert!((g - w).abs() < 1e-4, "{got:?}");
        }
        // A terminal after step 1 (c_2 = 0): R_1 = 2 and nothing past it counts.
        let d = col(&[0.9, 0.0, 0.9]);
        let got: Vec<f32> = lambda_return(&r, &v, &d, 0.5).view([-1]).try_into().unwrap();
        // R_0 = 1 + 0.9·(0.5·20 + 0.5·2) = 10.9
        for (g, w) in got.iter().zip([10.9f32, 2.0, 39.0]) {
            assert!((g - w).abs() < 1e-4, "{got:?}");
        }
        // λ = 1: discounted Monte-Carlo return bootstrapped at the end.
        let d = col(&[0.9, 0.9, 0.9]);
        let got: Vec<f32> = lambda_return(&r, &v, &d, 1.0).view([-1]).try_into().unwrap();
        assert!((got[0] - (1.0 + 0.9 * 2.0 + 0.81 * 3.0 + 0.729 * 40.0)).abs() < 1e-3);
    }

    #[test]
    fn energy_penalty_gradient_is_two_lambda_delta() {
        let _rng = crate::torch_rng_lock();
        let delta = Tensor::from_slice(&[0.5f32, -1.5, 2.0]).view([1, 3]).set_requires_grad(true);
        let pen = energy_penalty(&delta, 0.1);
        assert!((pen.double_value(&[0]) - 0.1 * (0.25 + 2.25 + 4.0)).abs() < 1e-6);
        pen.sum(Kind::Float).backward();
        let grad: Vec<f32> = delta.grad().view([-1]).try_into().unwrap();
        assert_eq!(grad, vec![0.1, -0.3, 0.4]);
    }

    #[test]
    fn return_norm_tracks_the_percentile_range() {
        let _rng = crate::torch_rng_lock();
        let mut n = ReturnNorm::new(0.5);
        let r = Tensor::arange(101, (Kind::Float, Device::Cpu)); // 0..=100: range 5..95 = 90
        assert!((n.update(&r) - 90.0).abs() < 1e-4);
        let small = Tensor::zeros([10], (Kind::Float, Device::Cpu));
        assert!((n.update(&small) - 45.0).abs() < 1e-4);
        // Small ranges do not blow returns up: the scale never drops below 1.
        let mut n = ReturnNorm::new(0.5);
        assert_eq!(n.update(&small), 1.0);
    }
}
