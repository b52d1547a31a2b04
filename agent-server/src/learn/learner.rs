//! The ResWM-Dreamer learner: the training copy of the model and its three optimisers.
//! One `train_step` trains world model, actor and critic together on one replayed batch.
use std::collections::BTreeMap;

use anyhow::Result;
use tch::{nn, Tensor};

use super::imagine::imagine;
use super::losses::{self, ReturnNorm};
use super::optim::AdamW;
use super::replay::Batch;
use crate::agent::NonFinite;
use crate::config::Config;
use crate::model::{self, Group, ResWm};
use crate::publish::Snapshot;
use crate::spec::EnvSpec;

pub struct DreamerLearner {
    pub cfg: Config,
    pub spec: EnvSpec,
    pub vs: nn::VarStore,
    pub model: ResWm,
    pub(crate) opt_model: AdamW,
    pub(crate) opt_actor: AdamW,
    pub(crate) opt_critic: AdamW,
    pub norm: ReturnNorm,
}

/// A group's parameters, in `model::params`' order.
pub(crate) fn tensors(vs: &nn::VarStore, group: Group) -> Vec<Tensor> {
    model::params(vs, group).into_iter().map(|(_, t)| t).collect()
}

impl DreamerLearner {
    /// A fresh learner; with `weights`, it starts from them (the acting path's initial weights).
    pub fn new(cfg: &Config, spec: &EnvSpec, weights: Option<&Snapshot>) -> Self {
        let (vs, model) = model::build(&cfg.model, spec, cfg.device());
        if let Some(w) = weights {
            w.load_into(&vs);
        }
        let t = &cfg.train;
        let opt = |g, lr| AdamW::new(tensors(&vs, g), lr, t.adam_eps, t.weight_decay, t.grad_clip);
        DreamerLearner {
            opt_model: opt(Group::WorldModel, t.lr_model),
            opt_actor: opt(Group::Actor, t.lr_actor),
            opt_critic: opt(Group::Critic, t.lr_critic),
            norm: ReturnNorm::new(t.return_norm_decay),
            cfg: cfg.clone(),
            spec: spec.clone(),
            vs,
            model,
        }
    }

    /// World model, then actor and critic on rollouts imagined from the batch's
    /// posterior states, each with its own optimiser; then the slow critic moves.
    /// Besides the loss terms, `time/*` says where the step's seconds went.
    pub fn train_step(&mut self, batch: &Batch) -> Result<BTreeMap<String, f64>> {
        let t = &self.cfg.train;
        let mut clock = Clock::start();
        let (wm_loss, roll, mut terms) = losses::world_model_loss(&self.model, batch, t);
        ensure_finite(&terms, "world-model")?;
        clock.lap(&mut terms, "time/wm_forward");
        terms.insert("wm/grad_norm".into(), self.opt_model.minimize(&wm_loss));
        ensure_finite(&terms, "world-model gradient")?;
        clock.lap(&mut terms, "time/wm_backward");

        // Every posterior state of the window starts a rollout, with its a_{t-1}.
        let start = roll.post.detach().flatten_batch();
        let imag = imagine(&self.model, &start, &batch.prev_action.flatten(0, 1), &batch.cont.flatten(0, 1), t.horizon);
        clock.lap(&mut terms, "time/imagine");
        let b = losses::behavior_losses(&self.model, &imag, self.cfg.model.variant, t, &mut self.norm);
        terms.extend(b.terms);
        ensure_finite(&terms, "behaviour")?;
        clock.lap(&mut terms, "time/behavior_losses");
        terms.insert("actor/grad_norm".into(), self.opt_actor.minimize(&b.actor));
        ensure_finite(&terms, "actor gradient")?;
        clock.lap(&mut terms, "time/actor_backward");
        terms.insert("critic/grad_norm".into(), self.opt_critic.minimize(&b.critic));
        ensure_finite(&terms, "critic gradient")?;
        model::update_target(&self.vs, t.critic_ema);
        clock.lap(&mut terms, "time/critic_backward");
        Ok(terms)
    }
}

/// Seconds between laps, recorded under a name. (libtorch on CPU runs each op to
/// completion, so wall-clock laps measure the phase itself.)
pub(crate) struct Clock(std::time::Instant);

impl Clock {
    pub(crate) fn start() -> Self {
        Clock(std::time::Instant::now())
    }

    pub(crate) fn lap(&mut self, terms: &mut BTreeMap<String, f64>, name: &str) {
        let now = std::time::Instant::now();
        terms.insert(name.into(), (now - self.0).as_secs_f64());
        self.0 = now;
    }
}

/// A non-finite term ends the step before the next update: a world-model term skips the
/// whole step, a behaviour term the actor's and the critic's updates.
pub(crate) fn ensure_finite(terms: &BTreeMap<String, f64>, what: &str) -> Result<()> {
    if let Some((k, v)) = terms.iter().find(|(_, v)| !v.is_finite()) {
        return Err(NonFinite(format!("{what} term {k} is {v}: not finite (all terms: {terms:?})")).into());
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::checkpoint;
    use crate::config::{Dtype, Variant};
    use crate::learn::losses::ReturnNorm;
    use crate::learn::replay::{assemble, Episode, Frames};
    use crate::learn::trainer::Run;
    use crate::model::ActInput;
    use crate::rng::Rng;
    use crate::spec::{ActionSpace, ObsSpec};
    use crate::stats::Counters;
    use tch::{Device, Kind};

    pub fn vector_spec() -> EnvSpec {
        EnvSpec { obs: ObsSpec::Vector { dim: 3 }, action: ActionSpace::Box { low: vec![-1.0; 2], high: vec![1.0; 2] } }
    }

    /// A fixed dataset with learnable structure: x_{t+1} = 0.9·x_t + [a, 0] (a = first action
    /// dimension, repeated), reward = x_0. Deterministic in `seed`.
    pub fn synthetic_batch(spec: &EnvSpec, seed: u64, batch: usize, len: usize) -> Batch {
        let mut rng = Rng::new(seed);
        let mut uniform = || (rng.next_u64() >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0;
        let episodes: Vec<_> = (0..batch)
            .map(|_| {
                let mut x = [uniform(), uniform(), uniform()];
                let (mut obs, mut actions, mut rewards) = (x.to_vec(), vec![], vec![]);
                for _ in 0..len {
                    let a = uniform();
                    actions.extend([a, a]);
                    x = [0.9 * x[0] + 0.5 * a, 0.9 * x[1] + 0.1 * x[0], 0.9 * x[2]];
                    rewards.push(x[0]);
                    obs.extend(x);
                }
                let ep = Episode::truncated(Frames::F32(obs), actions, rewards);
                (std::sync::Arc::new(ep), 0)
            })
            .collect();
        assemble(&episodes, len, spec, Device::Cpu)
    }

    fn tiny() -> Config {
        Config::preset("tiny").unwrap()
    }

    #[test]
    fn world_model_loss_falls_on_a_fixed_dataset() {
        let _rng = crate::torch_rng_lock();
        tch::set_num_threads(1);
        tch::manual_seed(0);
        let spec = vector_spec();
        let mut learner = DreamerLearner::new(&tiny(), &spec, None);
        let batch = synthetic_batch(&spec, 1, 8, 8);
        let wm = |l: &DreamerLearner| {
            let (loss, _, _) = losses::world_model_loss(&l.model, &batch, &l.cfg.train);
            loss.double_value(&[])
        };
        let before = wm(&learner);
        for _ in 0..150 {
            learner.train_step(&batch).unwrap();
        }
        let after = wm(&learner);
        // Recon + reward + cont + KL (floored by free nats) falls at least 3x.
        assert!(after * 3.0 < before, "world-model loss {before} -> {after}");
    }

    /// With bfloat16 convolutions and dense layers (`"auto"` resolves to them on bf16 CPUs),
    /// the pixel reconstruction still learns: frames are a fixed pattern scaled by a
    /// hidden state that follows the actions.
    #[test]
    fn pixel_reconstruction_falls_in_bf16() {
        let _rng = crate::torch_rng_lock();
        tch::set_num_threads(1);
        tch::manual_seed(0);
        let spec = EnvSpec {
            obs: ObsSpec::Pixels { height: 16, width: 16, channels: 3 },
            action: ActionSpace::Box { low: vec![-1.0], high: vec![1.0] },
        };
        let mut cfg = tiny();
        (cfg.model.conv_dtype, cfg.model.dense_dtype) = (Dtype::Bfloat16, Dtype::Bfloat16);
        let mut rng = Rng::new(3);
        let pattern: Vec<f32> = (0..16 * 16 * 3).map(|_| rng.below(256) as f32).collect();
        let episodes: Vec<_> = (0..4)
            .map(|_| {
                let (mut x, mut obs, mut actions) = (0.5f32, vec![], vec![]);
                for t in 0..=8 {
                    obs.extend(pattern.iter().map(|p| (p * x) as u8));
                    if t < 8 {
                        let a = rng.below(2000) as f32 / 1000.0 - 1.0;
                        actions.push(a);
                        x = (0.8 * x + 0.2 * (a + 1.0) / 2.0).clamp(0.0, 1.0);
                    }
                }
                let ep = Episode::truncated(Frames::U8(obs), actions, vec![0.0; 8]);
                (std::sync::Arc::new(ep), 0)
            })
            .collect();
        let batch = assemble(&episodes, 8, &spec, Device::Cpu);
        let mut learner = DreamerLearner::new(&cfg, &spec, None);
        let recon = |terms: BTreeMap<String, f64>| terms["wm/recon"];
        let before = recon(learner.train_step(&batch).unwrap());
        let mut after = before;
        for _ in 0..60 {
            after = recon(learner.train_step(&batch).unwrap());
        }
        assert!(after * 3.0 < before, "reconstruction {before} -> {after}");
    }

    #[test]
    fn actor_gradient_flows_through_the_dynamics_and_not_into_the_world_model() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let spec = vector_spec();
        let mut learner = DreamerLearner::new(&tiny(), &spec, None);
        let batch = synthetic_batch(&spec, 2, 4, 8);
        let (_, roll, _) = losses::world_model_loss(&learner.model, &batch, &learner.cfg.train);
        let start = roll.post.detach().flatten_batch();
        let imag = imagine(&learner.model, &start, &batch.prev_action.flatten(0, 1), &batch.cont.flatten(0, 1), 5);
        let actor_params = tensors(&learner.vs, Group::Actor);
        // s_1 depends on the actor only through δa_0 and the transition.
        let through_dynamics = Tensor::run_backward(&[imag.feat.get(1).sum(Kind::Float)], &actor_params, true, false);
        let norm: f64 = through_dynamics
            .iter()
            .filter(|g| g.defined())
            .map(|g| g.square().sum(Kind::Float).double_value(&[]))
            .sum();
        assert!(norm > 0.0, "no gradient from s_1 into the actor");

        let wm_before: Vec<Tensor> =
            tensors(&learner.vs, Group::WorldModel).iter().map(|t| t.detach().copy()).collect();
        let actor_before: Vec<Tensor> = actor_params.iter().map(|t| t.detach().copy()).collect();
        let b = losses::behavior_losses(
            &learner.model,
            &imag,
            learner.cfg.model.variant,
            &learner.cfg.train,
            &mut learner.norm,
        );
        learner.opt_actor.minimize(&b.actor);
        for (now, before) in tensors(&learner.vs, Group::WorldModel).iter().zip(&wm_before) {
            assert!(now.equal(before), "the actor loss moved a world-model weight");
            assert!(!now.grad().defined() || now.grad().abs().sum(Kind::Float).double_value(&[]) == 0.0);
        }
        let moved = actor_params.iter().zip(&actor_before).any(|(now, before)| !now.equal(before));
        assert!(moved, "the actor loss did not move the actor");
    }

    /// A rollout that starts at a terminal state (a terminated episode's final
    /// observation) teaches neither actor nor critic anything: its weights are all zero.
    #[test]
    fn rollouts_from_terminal_start_states_weigh_nothing() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let spec = vector_spec();
        let mut learner = DreamerLearner::new(&tiny(), &spec, None);
        let batch = synthetic_batch(&spec, 5, 4, 8);
        let (_, roll, _) = losses::world_model_loss(&learner.model, &batch, &learner.cfg.train);
        let start = roll.post.detach().flatten_batch();
        let prev = batch.prev_action.flatten(0, 1);
        let n = prev.size()[0];
        let cfg = learner.cfg.clone();
        let mut losses_from = |cont: f64| {
            tch::manual_seed(1);
            let start_cont = Tensor::full([n], cont, (Kind::Float, Device::Cpu));
            let imag = imagine(&learner.model, &start, &prev, &start_cont, 5);
            let b = losses::behavior_losses(&learner.model, &imag, cfg.model.variant, &cfg.train, &mut learner.norm);
            (b.actor.double_value(&[]), b.critic.double_value(&[]))
        };
        let (actor, critic) = losses_from(1.0);
        assert!(actor != 0.0 && critic > 0.0);
        assert_eq!(losses_from(0.0), (0.0, 0.0));
    }

    /// The residual regularizers join the actor's loss in full and no-odl only, as
    /// `β_KL·KL(π ‖ N(0, σ²)) + λ_Δ·‖δa‖²`: linear in each weight, and σ matters.
    #[test]
    fn the_residual_regularizers_enter_the_actor_loss_as_weighted() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let spec = vector_spec();
        let learner = DreamerLearner::new(&tiny(), &spec, None);
        let batch = synthetic_batch(&spec, 6, 4, 8);
        let (_, roll, _) = losses::world_model_loss(&learner.model, &batch, &learner.cfg.train);
        let start = roll.post.detach().flatten_batch();
        let imag = imagine(&learner.model, &start, &batch.prev_action.flatten(0, 1), &batch.cont.flatten(0, 1), 5);
        let actor = |variant: Variant, kl: f64, energy: f64, sigma: f64| {
            let mut t = learner.cfg.train.clone();
            (t.residual_kl_weight, t.energy_weight, t.residual_sigma) = (kl, energy, sigma);
            let mut norm = ReturnNorm::new(t.return_norm_decay);
            losses::behavior_losses(&learner.model, &imag, variant, &t, &mut norm).actor.double_value(&[])
        };
        // What full adds over no-reg, for given weights.
        let extra =
            |kl, energy, sigma| actor(Variant::Full, kl, energy, sigma) - actor(Variant::NoReg, kl, energy, sigma);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-5 * (1.0 + b.abs());
        assert!(close(extra(0.0, 0.0, 0.5), 0.0));
        let (kl, energy) = (extra(0.1, 0.0, 0.5), extra(0.0, 0.01, 0.5));
        assert!(kl > 0.0 && energy > 0.0);
        assert!(close(extra(0.2, 0.0, 0.5), 2.0 * kl) && close(extra(0.0, 0.02, 0.5), 2.0 * energy));
        assert!(close(extra(0.1, 0.01, 0.5), kl + energy));
        assert!(!close(extra(0.1, 0.0, 2.0), kl), "σ changes the KL's target");
        // no-odl keeps them; absolute and no-reg have none.
        assert!(close(actor(Variant::NoOdl, 0.1, 0.01, 0.5), actor(Variant::Full, 0.1, 0.01, 0.5)));
        assert!(close(actor(Variant::Absolute, 0.1, 0.01, 0.5), actor(Variant::Absolute, 0.0, 0.0, 0.5)));
    }

    /// Imagination carries `a_k = tanh(a_{k−1} + δa_k)` from the start's a_{−1}.
    #[test]
    fn imagination_carries_the_composed_action() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let spec = vector_spec();
        let learner = DreamerLearner::new(&tiny(), &spec, None);
        let batch = synthetic_batch(&spec, 7, 4, 8);
        let (_, roll, _) = losses::world_model_loss(&learner.model, &batch, &learner.cfg.train);
        let start = roll.post.detach().flatten_batch();
        let prev = batch.prev_action.flatten(0, 1);
        let imag = imagine(&learner.model, &start, &prev, &batch.cont.flatten(0, 1), 4);
        assert!(imag.prev_action.get(0).equal(&prev));
        for k in 0..4 {
            let want = (imag.prev_action.get(k) + imag.residual.get(k)).tanh();
            assert!(imag.prev_action.get(k + 1).allclose(&want, 1e-6, 1e-6, false), "step {k}");
            // The transition and the reward head see δa_k itself.
            assert!(imag.input.get(k).equal(&imag.residual.get(k)));
        }
    }

    #[test]
    fn transition_can_see_the_previous_action_too() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let spec = vector_spec();
        let mut cfg = tiny();
        cfg.model.transition_prev_action = true;
        let mut learner = DreamerLearner::new(&cfg, &spec, None);
        assert_eq!(learner.model.input_dim, 4);
        // The synthetic episodes store u_t = δa_t (width 2); widen them to [δa_t, a_{t-1}].
        let narrow = synthetic_batch(&spec, 4, 4, 8);
        let widen = |u: &Tensor, prev: &Tensor| Tensor::cat(&[u, prev], -1);
        let batch = Batch {
            prev_input: widen(&narrow.prev_input, &narrow.prev_action),
            input: widen(&narrow.input, &narrow.prev_action),
            ..narrow
        };
        let terms = learner.train_step(&batch).unwrap();
        assert!(terms.values().all(|v| v.is_finite()), "{terms:?}");
    }

    #[test]
    fn train_step_runs_for_discrete_pixels() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let spec = EnvSpec {
            obs: ObsSpec::Pixels { height: 32, width: 32, channels: 1 },
            action: ActionSpace::Discrete { n: 4 },
        };
        let mut learner = DreamerLearner::new(&tiny(), &spec, None);
        let ep = Episode {
            obs: Frames::U8((0..(9 * 32 * 32)).map(|i| (i % 251) as u8).collect()),
            actions: (0..8)
                .flat_map(|t| {
                    let mut v = vec![0.0; 4];
                    v[t % 4] = 1.0;
                    v
                })
                .collect(),
            inputs: (0..32).map(|i| (i as f32 * 0.1).sin()).collect(),
            rewards: (0..8).map(|t| t as f32).collect(),
            terminated: true,
            truncated: false,
            carried: None,
        };
        let batch = assemble(&[(std::sync::Arc::new(ep), 0)], 8, &spec, Device::Cpu);
        for _ in 0..3 {
            let terms = learner.train_step(&batch).unwrap();
            assert!(terms.values().all(|v| v.is_finite()), "{terms:?}");
        }
    }

    #[test]
    fn checkpoint_round_trip_gives_identical_actions_and_training() {
        let _rng = crate::torch_rng_lock();
        tch::set_num_threads(1);
        tch::manual_seed(0);
        let spec = vector_spec();
        let cfg = tiny();
        let mut learner = DreamerLearner::new(&cfg, &spec, None);
        let batch = synthetic_batch(&spec, 3, 4, 8);
        for _ in 0..3 {
            learner.train_step(&batch).unwrap();
        }
        let dir = std::env::temp_dir().join(format!("reswm-ckpt-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let counters = Counters { gradient_steps: 3, model_version: 1, steps_ingested: 40, replayed_steps: 96 };
        // A sampler state above i64::MAX, which a TOML integer could not hold.
        let run = Run { learner, sampler: Rng::new(9), counters };
        assert!(run.sampler.state() > i64::MAX as u64);
        let path = run.save("dreamer", &dir, &cfg).unwrap();
        assert_eq!(checkpoint::latest(&dir).unwrap(), Some(path.clone()));
        let back = Run::<DreamerLearner>::restore(&path, &cfg).unwrap();
        assert_eq!(back.counters, run.counters);
        assert_eq!(back.sampler.state(), run.sampler.state());
        assert_eq!(back.learner.norm, run.learner.norm);
        assert!(back.learner.norm.initialised);
        let (mut learner, mut loaded) = (run.learner, back.learner);

        let act = |l: &DreamerLearner| {
            tch::manual_seed(42);
            let obs = Tensor::from_slice(&[0.1f32, -0.2, 0.3, 0.5, 0.5, 0.5]).view([2, 3]);
            let state = l.model.rssm.initial(2, Device::Cpu);
            let zeros = Tensor::zeros([2, 2], (Kind::Float, Device::Cpu));
            let det = Tensor::from_slice(&[false, true]);
            let out = tch::no_grad(|| {
                l.model.act(&ActInput {
                    obs: &obs,
                    prev_obs: &obs,
                    prev_state: &state,
                    prev_input: &zeros,
                    prev_action: &zeros,
                    deterministic: &det,
                })
            });
            Vec::<f32>::try_from(out.action.view([-1])).unwrap()
        };
        assert_eq!(act(&learner), act(&loaded));
        // Optimiser moments came back too: the next step is the same step.
        let losses = |mut terms: BTreeMap<String, f64>| {
            terms.retain(|k, _| !k.starts_with("time/"));
            terms
        };
        tch::manual_seed(7);
        let a = losses(learner.train_step(&batch).unwrap());
        tch::manual_seed(7);
        let b = losses(loaded.train_step(&batch).unwrap());
        assert!(a.len() > 10);
        assert_eq!(a, b);

        // Another model's checkpoint is refused with the difference named.
        let mut other = cfg.clone();
        other.model.deter += 1;
        let err = Run::<DreamerLearner>::restore(&path, &other).err().expect("refused");
        assert!(format!("{err:#}").contains("model config differs"), "{err:#}");
        // Non-finite weights are never written.
        let _ = tch::no_grad(|| learner.vs.variables().values().next().unwrap().get(0).fill_(f64::NAN));
        let run = Run { learner, sampler: Rng::new(9), counters: Counters::default() };
        let err = run.save("dreamer", &dir, &cfg).expect_err("refused");
        assert!(format!("{err:#}").contains("non-finite"), "{err:#}");
        assert_eq!(checkpoint::latest(&dir).unwrap(), Some(path.clone()));
        // What the layers compute in is not part of the weights: that loads.
        let mut other = cfg.clone();
        let flip = |d| if d == Dtype::Float32 { Dtype::Bfloat16 } else { Dtype::Float32 };
        other.model.conv_dtype = flip(cfg.model.conv_dtype);
        other.model.dense_dtype = flip(cfg.model.dense_dtype);
        assert!(Run::<DreamerLearner>::restore(&path, &other).is_ok());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
