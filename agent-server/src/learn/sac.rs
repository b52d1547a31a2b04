//! The plug-in agents' learner: one SAC update per gradient step, as SAC-AE and RAD take
//! it: the critic (and the encoder through it, with the latent losses where configured)
//! every step; the actor and the temperature every `sac.actor_update_every`; the slow
//! critic every `sac.target_update_every`. RAD's crop applies to what the encoder sees.
use std::collections::BTreeMap;

use anyhow::Result;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::augment::{center_crop, random_crop};
use super::learner::{ensure_finite, Clock};
use super::losses;
use super::optim::AdamW;
use super::replay::stacks::Transitions;
use crate::config::Config;
use crate::model::residual;
use crate::model::sac::{self, SacNets};
use crate::publish::Snapshot;
use crate::rng::Rng;
use crate::spec::{EnvSpec, ObsSpec};

pub struct SacLearner {
    pub cfg: Config,
    pub spec: EnvSpec,
    pub vs: nn::VarStore,
    pub nets: SacNets,
    pub(crate) opt_critic: AdamW,
    pub(crate) opt_actor: AdamW,
    pub(crate) opt_alpha: AdamW,
    /// Where RAD's crops fall.
    pub(crate) crops: Rng,
    /// The terms of the last actor update, reported with every step (the actor updates
    /// every `actor_update_every` steps, the critic every step).
    actor_terms: BTreeMap<String, f64>,
}

/// The stacks a transition's update needs, as the encoder sees them ([B, C·k, S, S]):
/// `o_{t−1}`, `o_t` (one crop) and `o_t`, `o_{t+1}` (another, as RAD crops obs and
/// next obs apart).
pub struct Views {
    pub prev: Tensor,
    pub obs: Tensor,
    pub obs_for_next: Tensor,
    pub next: Tensor,
}

/// Frame channels of a pixel spec.
pub fn channels(spec: &EnvSpec) -> i64 {
    match spec.obs {
        ObsSpec::Pixels { channels, .. } => channels,
        ObsSpec::Vector { .. } => unreachable!("the plug-in agents take pixels (checked at OpenSession)"),
    }
}

impl SacLearner {
    pub fn new(cfg: &Config, spec: &EnvSpec, weights: Option<&Snapshot>) -> Self {
        let vs = nn::VarStore::new(cfg.device());
        let dtype = cfg.model.conv_dtype.kind();
        let nets = SacNets::new(&vs, channels(spec), spec.action.dim(), &cfg.sac, cfg.sac_parts(), dtype);
        if let Some(w) = weights {
            w.load_into(&vs);
        }
        let s = &cfg.sac;
        let opt = |group, lr| AdamW::new(sac::params(&vs, group), lr, 1e-8, 0.0, f64::INFINITY);
        let mut opt_alpha = opt("alpha", s.alpha_lr);
        opt_alpha.beta1 = s.alpha_beta1;
        SacLearner {
            opt_critic: opt("critic", s.lr),
            opt_actor: opt("actor", s.lr),
            opt_alpha,
            crops: Rng::new(cfg.seed ^ 0xC0FF_EE00),
            actor_terms: BTreeMap::new(),
            cfg: cfg.clone(),
            spec: spec.clone(),
            vs,
            nets,
        }
    }

    /// The batch's stacks, cropped: at random with RAD's augmentation, else at the centre.
    /// Each cropped sequence becomes floats once ([B, K, C, S, S], in what the convolutions
    /// compute in, as they would cast it); its stacks are slices of it, channels
    /// frame-major as acting's stacks are.
    pub fn views(&mut self, frames: &Tensor) -> Views {
        let (k, side) = (self.cfg.sac.frame_stack as i64, self.cfg.sac.crop);
        let dtype = self.cfg.model.conv_dtype.kind();
        let floats = |seq: &Tensor| (seq.permute([0, 1, 4, 2, 3]).to_kind(Kind::Float) / 255.0).to_kind(dtype);
        let slice = |x: &Tensor, from: i64| {
            let s = x.size();
            x.narrow(1, from, k).reshape([s[0], k * s[2], s[3], s[4]])
        };
        if self.nets.parts.augment {
            let (now, then) = (frames.narrow(1, 0, k + 1), frames.narrow(1, 1, k + 1));
            let a = floats(&random_crop(&now, side, &mut self.crops));
            let b = floats(&random_crop(&then, side, &mut self.crops));
            Views { prev: slice(&a, 0), obs: slice(&a, 1), obs_for_next: slice(&b, 0), next: slice(&b, 1) }
        } else {
            let x = floats(&center_crop(frames, side));
            Views { prev: slice(&x, 0), obs: slice(&x, 1), obs_for_next: slice(&x, 1), next: slice(&x, 2) }
        }
    }

    /// What the critic sees beside the features: `a`, or `[a, a_{t−1}]`.
    fn critic_input(&self, action: &Tensor, prev_action: &Tensor) -> Tensor {
        if self.nets.parts.prev_action_input {
            Tensor::cat(&[action, prev_action], -1)
        } else {
            action.shallow_clone()
        }
    }

    /// A sample of the policy at conv features `conv` after `prev_action`: the env
    /// action, its pre-tanh residual (or value), log π, and the Gaussian's mean and std.
    fn sample(&self, conv: &Tensor, prev_action: &Tensor) -> (Tensor, Tensor, Tensor, Tensor, Tensor) {
        let parts = self.nets.parts;
        let (mean, std) = self.nets.actor.forward(conv, parts.prev_action_input.then_some(prev_action));
        let noise = mean.randn_like();
        let x = &mean + &std * &noise;
        let action = if parts.residual { residual::compose(prev_action, &x) } else { residual::squash(&x) };
        let log_pi = losses::squashed_log_prob(&noise, &std, &action);
        (action, x, log_pi, mean, std)
    }

    pub fn train_step(&mut self, batch: &Transitions) -> Result<BTreeMap<String, f64>> {
        let s = self.cfg.sac.clone();
        let parts = self.nets.parts;
        let mut terms = BTreeMap::new();
        let mut clock = Clock::start();
        let v = self.views(&batch.frames);
        clock.lap(&mut terms, "time/crop");
        let alpha = self.nets.log_alpha.exp();

        let (y, conv_next) = tch::no_grad(|| {
            let conv_next = self.nets.critic.encoder.features(&v.next, &v.obs_for_next);
            let (a_next, _, log_pi, _, _) = self.sample(&conv_next, &batch.action);
            let target = &self.nets.target;
            let z_bar = target.head.forward(&target.encoder.features(&v.next, &v.obs_for_next));
            let (q1, q2) = target.q(&z_bar, &self.critic_input(&a_next, &batch.action));
            let soft = q1.minimum(&q2) - &alpha * log_pi;
            (&batch.reward + &batch.not_done * s.gamma * soft, conv_next)
        });
        clock.lap(&mut terms, "time/target");
        let conv = self.nets.critic.encoder.features(&v.obs, &v.prev);
        let z = self.nets.critic.head.forward(&conv);
        let (q1, q2) = self.nets.critic.q(&z, &self.critic_input(&batch.action, &batch.prev_action));
        let mut critic = losses::critic_loss(&q1, &q2, &y);
        terms.insert("sac/critic".into(), critic.double_value(&[]));
        terms.insert("sac/q".into(), q1.mean(Kind::Float).double_value(&[]));
        if let Some(latent) = &self.nets.latent {
            let z_next = tch::no_grad(|| self.nets.critic.head.forward(&conv_next));
            let zu = Tensor::cat(&[&z, &batch.input], -1);
            let (next_pred, reward_pred) = (latent.transition.forward(&zu), latent.reward.forward(&zu).squeeze_dim(-1));
            let (transition, reward) = losses::latent_losses(&next_pred, &z_next, &reward_pred, &batch.reward);
            terms.insert("latent/transition".into(), transition.double_value(&[]));
            terms.insert("latent/reward".into(), reward.double_value(&[]));
            if let Some(fit) = losses::explained_variance(&reward_pred, &batch.reward, &batch.reward.ones_like()) {
                terms.insert("latent/reward_fit".into(), fit);
            }
            critic += (transition + reward) * s.latent_weight;
        }
        ensure_finite(&terms, "critic")?;
        clock.lap(&mut terms, "time/critic_forward");
        terms.insert("critic/grad_norm".into(), self.opt_critic.minimize(&critic));
        ensure_finite(&terms, "critic gradient")?;
        clock.lap(&mut terms, "time/critic_backward");

        // The actor's step reuses this step's conv features, detached: the encoder as it
        // was before the critic's update (SAC-AE runs it again after).
        let step = self.opt_critic.step as u64;
        if step.is_multiple_of(s.actor_update_every) {
            let mut terms = BTreeMap::new();
            let conv = conv.detach();
            let (action, x, log_pi, mean, std) = self.sample(&conv, &batch.prev_action);
            let z = self.nets.critic.head.forward(&conv);
            let (q1, q2) = self.nets.critic.q(&z, &self.critic_input(&action, &batch.prev_action));
            let mut actor = losses::sac_actor_loss(&log_pi, &q1, &q2, &alpha);
            terms.insert("sac/actor".into(), actor.double_value(&[]));
            if parts.residual_reg {
                let t = &self.cfg.train;
                let kl = losses::residual_kl(&mean, &std, t.residual_sigma).mean(Kind::Float);
                let energy = losses::energy_penalty(&x, 1.0).mean(Kind::Float);
                terms.insert("actor/residual_kl".into(), kl.double_value(&[]));
                terms.insert("actor/energy".into(), energy.double_value(&[]));
                actor = actor + kl * t.residual_kl_weight + energy * t.energy_weight;
            }
            terms.insert("sac/entropy".into(), -log_pi.mean(Kind::Float).double_value(&[]));
            ensure_finite(&terms, "actor")?;
            terms.insert("actor/grad_norm".into(), self.opt_actor.minimize(&actor));
            let target_entropy = -(self.spec.action.dim() as f64);
            let temperature = losses::temperature_loss(&self.nets.log_alpha, &log_pi, target_entropy);
            self.opt_alpha.minimize(&temperature);
            ensure_finite(&terms, "actor gradient")?;
            self.actor_terms = terms;
        }
        terms.extend(self.actor_terms.clone());
        clock.lap(&mut terms, "time/actor");
        terms.insert("sac/alpha".into(), self.nets.log_alpha.exp().double_value(&[]));
        if step.is_multiple_of(s.target_update_every) {
            sac::soft_update(&self.vs, s.critic_tau, s.encoder_tau);
        }
        Ok(terms)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::{Learner, Policy, Step};
    use crate::config::{AgentKind, Variant};
    use crate::learn::replay::stacks::{stack, transitions};
    use crate::learn::replay::{Episode, Frames};
    use crate::learn::trainer::Run;
    use crate::model::sac::preprocess;
    use crate::spec::ActionSpace;
    use crate::stats::Counters;
    use std::sync::Arc;
    use tch::Device;

    const SIDE: i64 = 20;

    fn spec() -> EnvSpec {
        EnvSpec {
            obs: ObsSpec::Pixels { height: SIDE, width: SIDE, channels: 3 },
            action: ActionSpace::Box { low: vec![-1.0; 2], high: vec![1.0; 2] },
        }
    }

    fn cfg(agent: AgentKind, variant: Variant) -> Config {
        let mut cfg = Config::preset("tiny").unwrap();
        (cfg.agent, cfg.model.variant) = (agent, variant);
        cfg
    }

    /// Episodes whose frames are a grey level that follows the first action dimension,
    /// with the reward the level: something the latent model can learn to predict.
    fn batch(seed: u64, n: usize) -> Transitions {
        let mut rng = Rng::new(seed);
        let mut uniform = || (rng.next_u64() >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0;
        let px = (SIDE * SIDE * 3) as usize;
        let picks: Vec<_> = (0..n)
            .map(|_| {
                let len = 6;
                let mut level = uniform();
                let (mut obs, mut actions, mut rewards) = (vec![], vec![], vec![]);
                obs.extend(std::iter::repeat_n(((level + 1.0) * 127.0) as u8, px));
                for _ in 0..len {
                    let a = uniform();
                    actions.extend([a, -a]);
                    level = (0.7 * level + 0.3 * a).clamp(-1.0, 1.0);
                    rewards.push(level);
                    obs.extend(std::iter::repeat_n(((level + 1.0) * 127.0) as u8, px));
                }
                let ep = Episode::truncated(Frames::U8(obs), actions, rewards);
                (Arc::new(ep), (uniform().abs() * (len - 1) as f32) as usize)
            })
            .collect();
        transitions(&picks, 3, &spec().obs, Device::Cpu)
    }

    #[test]
    fn full_and_absolute_differ_where_they_should() {
        let _rng = crate::torch_rng_lock();
        tch::set_num_threads(1);
        let b = batch(0, 16);
        for (variant, full) in [(Variant::Full, true), (Variant::Absolute, false)] {
            let cfg = cfg(AgentKind::Sac, variant);
            let mut learner = SacLearner::new(&cfg, &spec(), None);
            // The critic sees [a_t, a_{t−1}] with ResWM, a_t without.
            let w = learner.vs.variables()["critic.q1.l0.weight"].size()[1];
            assert_eq!(w, cfg.sac.feature_dim + if full { 4 } else { 2 });
            // The ODL's second conv stack, and the latent model, only with ResWM.
            let names = learner.vs.variables();
            assert_eq!(names.contains_key("critic.enc.f_prev.c0.weight"), full);
            assert_eq!(names.contains_key("latent.transition.out.weight"), full);
            // The δa KL and the energy penalty join the actor's loss only in full.
            let mut terms = BTreeMap::new();
            for _ in 0..2 {
                terms.extend(learner.train_step(&b).unwrap());
            }
            assert_eq!(terms.contains_key("actor/residual_kl"), full, "{terms:?}");
            assert_eq!(terms.contains_key("actor/energy"), full);

            // Acting composes a_t = tanh(a_{t−1} + δa_t) in full, a_t = tanh(δa_t) without.
            let mut policy = <crate::agent::sac::SacPolicy as Policy>::build(&cfg, &spec());
            policy.load(&learner.snapshot(1));
            let frame = |v: u8| Tensor::full([1, 20, 20, 3], v as i64, (Kind::Uint8, Device::Cpu));
            let first = policy.act(&[Step { obs: frame(10), memory: None, deterministic: false }]);
            let prev = first[0].action.clone();
            let m = first.into_iter().next().unwrap().memory;
            let next = policy.act(&[Step { obs: frame(200), memory: Some(&m), deterministic: false }]);
            for (d, &p) in prev.iter().enumerate() {
                // full: a_t = tanh(a_{t−1} + δa_t); absolute reports the change a_t − a_{t−1}.
                let (got, residual) = (next[0].action[d], next[0].residual[d]);
                let want = if full { (p + residual).tanh() } else { p + residual };
                assert!((got - want).abs() < 1e-5, "{variant:?}: {:?} vs {want}", next[0].action);
            }
            assert_eq!(next[0].input, if full { next[0].residual.clone() } else { next[0].action.clone() });
        }
    }

    #[test]
    fn rads_crop_changes_what_the_encoder_sees_but_not_what_replay_holds() {
        let _rng = crate::torch_rng_lock();
        let b = batch(1, 8);
        let stored = b.frames.copy();
        let mut rad = SacLearner::new(&cfg(AgentKind::Rad, Variant::Full), &spec(), None);
        let mut sac = SacLearner::new(&cfg(AgentKind::Sac, Variant::Full), &spec(), None);
        // Frames with structure, so that where a crop falls shows.
        let frames = Tensor::arange(8 * 5 * 20 * 20 * 3, (Kind::Int64, Device::Cpu))
            .remainder(251)
            .to_kind(Kind::Uint8)
            .view([8, 5, 20, 20, 3]);
        let (a, c) = (rad.views(&frames), rad.views(&frames));
        assert_eq!(a.obs.size(), vec![8, 9, 16, 16]);
        assert!(!a.obs.equal(&c.obs), "two draws of RAD's crop differ");
        // obs and prev of one sample share a crop: the ODL's difference stays aligned.
        let (s1, s2) = (sac.views(&frames), sac.views(&frames));
        assert!(s1.obs.equal(&s2.obs) && s1.next.equal(&s2.next), "SAC takes the centre");
        // The stacks are those acting builds: frames cropped, stacked channels last, then NCHW.
        let acting = |from| {
            let kind = sac.cfg.model.conv_dtype.kind();
            preprocess(&stack(&center_crop(&frames, 16), from, 3)).to_kind(kind).to_kind(Kind::Float)
        };
        let f = |t: &Tensor| t.to_kind(Kind::Float);
        assert!(f(&s1.prev).allclose(&acting(0), 1e-6, 1e-6, false));
        assert!(f(&s1.obs).allclose(&acting(1), 1e-6, 1e-6, false) && s1.obs_for_next.equal(&s1.obs));
        assert!(f(&s1.next).allclose(&acting(2), 1e-6, 1e-6, false));
        assert!(a.prev.narrow(1, 3, 6).equal(&a.obs.narrow(1, 0, 6)), "shared frames, one crop");
        rad.train_step(&b).unwrap();
        assert!(b.frames.equal(&stored), "training leaves the replayed frames as they were");
    }

    #[test]
    fn deepmdps_latent_losses_fall() {
        let _rng = crate::torch_rng_lock();
        tch::set_num_threads(1);
        tch::manual_seed(0);
        let b = batch(2, 32);
        let mut learner = SacLearner::new(&cfg(AgentKind::Deepmdp, Variant::Absolute), &spec(), None);
        let first = learner.train_step(&b).unwrap();
        let mut last = first.clone();
        for _ in 0..200 {
            last = learner.train_step(&b).unwrap();
        }
        for k in ["latent/transition", "latent/reward"] {
            assert!(last[k] * 3.0 < first[k], "{k}: {} -> {}", first[k], last[k]);
        }
        let fit = |t: &BTreeMap<String, f64>| t["latent/reward_fit"];
        assert!(fit(&first) < 0.5 && fit(&last) > 0.9, "reward fit {} -> {}", fit(&first), fit(&last));
    }

    #[test]
    fn a_checkpoint_of_a_plug_in_agent_resumes_the_same_training() {
        let _rng = crate::torch_rng_lock();
        tch::set_num_threads(1);
        tch::manual_seed(0);
        let cfg = cfg(AgentKind::Rad, Variant::Full);
        let b = batch(3, 16);
        let mut learner = SacLearner::new(&cfg, &spec(), None);
        for _ in 0..3 {
            learner.train_step(&b).unwrap();
        }
        let dir = std::env::temp_dir().join(format!("reswm-sac-ckpt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let run = Run { learner, sampler: Rng::new(5), counters: Counters { gradient_steps: 3, ..Default::default() } };
        let path = run.save("rad", &dir, &cfg).unwrap();
        let mut back = Run::<SacLearner>::restore(&path, &cfg).unwrap();
        let mut learner = run.learner;
        assert_eq!(back.learner.crops.state(), learner.crops.state());
        let strip = |mut t: BTreeMap<String, f64>| {
            t.retain(|k, _| !k.contains("grad_norm") && !k.starts_with("time/"));
            t
        };
        tch::manual_seed(9);
        let a = strip(learner.train_step(&b).unwrap());
        tch::manual_seed(9);
        let c = strip(back.learner.train_step(&b).unwrap());
        assert_eq!(a, c);
        // A checkpoint of another agent is refused.
        let err = Run::<SacLearner>::restore(&path, &self::cfg(AgentKind::Sac, Variant::Full)).err().expect("refused");
        assert!(format!("{err:#}").contains("agent \"rad\""), "{err:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
