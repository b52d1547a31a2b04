//! The ResWM model: ODL encoder, RSSM, heads, residual actor and critic, all under
//! one `VarStore` so that a snapshot of it is a snapshot of everything.
pub mod actor;
pub mod attention;
pub mod nets;
pub mod odl;
pub mod openloop;
pub mod residual;
pub mod rssm;
pub mod sac;

use tch::nn::{self, Module};
use tch::{Device, Tensor};

use crate::config::ModelConfig;
use crate::spec::{EnvSpec, ObsSpec};
use actor::Actor;
use nets::{ConvDecoder, Mlp};
use odl::Odl;
use rssm::{Rssm, State};

#[derive(Debug)]
pub enum Decoder {
    Image(ConvDecoder),
    Vector(Mlp),
}

#[derive(Debug)]
pub struct ResWm {
    pub spec: EnvSpec,
    pub odl: Odl,
    pub rssm: Rssm,
    pub decoder: Decoder,
    /// `r(s_t, δa_t)`.
    pub reward: Mlp,
    /// Logit of "the episode continues after s_t".
    pub cont: Mlp,
    pub actor: Actor,
    /// `v(s_t, a_{t-1})`: the previous action is part of a residual policy's state.
    pub critic: Mlp,
    /// Slow copy of the critic that the λ-returns bootstrap from.
    pub critic_target: Mlp,
    /// Width of the transition's action input `u_t`.
    pub input_dim: i64,
}

/// Which optimiser a variable belongs to, by its path in the `VarStore`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    WorldModel,
    Actor,
    Critic,
    /// Not trained by gradient (the slow target critic).
    Target,
}

impl Group {
    pub fn of(name: &str) -> Group {
        match name.split('.').next() {
            Some("actor") => Group::Actor,
            Some("critic") => Group::Critic,
            Some("critic_target") => Group::Target,
            _ => Group::WorldModel,
        }
    }
}

/// The variables of one group, in a stable (name) order.
pub fn params(vs: &nn::VarStore, group: Group) -> Vec<(String, Tensor)> {
    let mut vars: Vec<_> = vs.variables().into_iter().filter(|(n, _)| Group::of(n) == group).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// The acting path's input for a batch of sessions at step t.
pub struct ActInput<'a> {
    /// Raw observations `o_t`, [B, H, W, C] uint8 or [B, D] float.
    pub obs: &'a Tensor,
    /// Raw `o_{t-1}` (equal to `o_t` at an episode's first step).
    pub prev_obs: &'a Tensor,
    /// Posterior state after step t-1 (the initial state at step 0).
    pub prev_state: &'a State,
    /// The transition's input `u_{t-1}` that led to `o_t` (zeros at step 0).
    pub prev_input: &'a Tensor,
    /// `a_{t-1}` (zeros at step 0).
    pub prev_action: &'a Tensor,
    /// [B] bool: take the policy's mode instead of a sample.
    pub deterministic: &'a Tensor,
}

/// The part of step t's acting pass that step t−1 already determines: the prior
/// `p(s_t | s_{t-1}, u_{t-1})` and `f'(o_{t-1})`. The engine computes it right after
/// answering step t−1, so step t's `Act` waits only for what needs `o_t`.
pub struct Prepared {
    pub prior: State,
    /// `None` in the `no-odl` variant.
    pub prev_features: Option<Tensor>,
}

impl Prepared {
    pub fn shallow(&self) -> Prepared {
        Prepared { prior: self.prior.shallow(), prev_features: self.prev_features.as_ref().map(|f| f.shallow_clone()) }
    }

    pub fn row(&self, i: i64) -> Prepared {
        Prepared { prior: self.prior.row(i), prev_features: self.prev_features.as_ref().map(|f| f.narrow(0, i, 1)) }
    }

    pub fn cat(rows: &[Prepared]) -> Prepared {
        let priors: Vec<State> = rows.iter().map(|r| r.prior.shallow()).collect();
        let features: Option<Vec<&Tensor>> = rows.iter().map(|r| r.prev_features.as_ref()).collect();
        Prepared { prior: State::cat(&priors), prev_features: features.map(|f| Tensor::cat(&f, 0)) }
    }
}

pub struct ActOutput {
    pub state: State,
    pub residual: Tensor,
    pub action: Tensor,
    /// `u_t`, for the next step's transition.
    pub input: Tensor,
}

impl ResWm {
    pub fn new(vs: nn::Path, cfg: &ModelConfig, spec: &EnvSpec) -> Self {
        let a = spec.action.dim();
        let u = residual::input_dim(a, cfg.transition_prev_action);
        let feat = cfg.deter + cfg.stoch;
        let (units, layers, dtype) = (cfg.mlp_units, cfg.mlp_layers, cfg.dense_dtype.kind());
        let decoder = match spec.obs {
            ObsSpec::Pixels { height, width, channels } => {
                Decoder::Image(ConvDecoder::new(&vs / "decoder", feat, [height, width, channels], cfg))
            }
            ObsSpec::Vector { dim } => Decoder::Vector(Mlp::new(&vs / "decoder", feat, units, layers, dim, dtype)),
        };
        ResWm {
            spec: spec.clone(),
            odl: Odl::new(&vs / "odl", &spec.obs, cfg),
            rssm: Rssm::new(&vs / "rssm", cfg, u),
            decoder,
            reward: Mlp::new(&vs / "reward", feat + u, units, layers, 1, dtype),
            cont: Mlp::new(&vs / "cont", feat, units, layers, 1, dtype),
            actor: Actor::new(&vs / "actor", cfg, feat, a, spec.action.is_discrete()),
            critic: Mlp::new(&vs / "critic", feat + a, units, layers, 1, dtype),
            critic_target: Mlp::new(&vs / "critic_target", feat + a, units, layers, 1, dtype),
            input_dim: u,
        }
    }

    /// ODL → RSSM posterior → residual actor → `a_t`: [`ResWm::prepare`] then
    /// [`ResWm::act_prepared`]. Call under `no_grad`.
    pub fn act(&self, input: &ActInput) -> ActOutput {
        let prepared = self.prepare(input.prev_state, input.prev_input, input.prev_obs);
        self.act_prepared(input.obs, &prepared, input.prev_action, input.deterministic)
    }

    /// From step t−1's posterior, transition input and raw observation. The prior's
    /// sample is never used (the posterior reads its deterministic state), so none is drawn.
    pub fn prepare(&self, prev_state: &State, prev_input: &Tensor, prev_obs: &Tensor) -> Prepared {
        let prev_obs = nets::preprocess(prev_obs, &self.spec.obs);
        Prepared {
            prior: self.rssm.img_step(prev_state, prev_input, false),
            prev_features: self.odl.prev_features(&prev_obs),
        }
    }

    /// The rest of step t from the raw `o_t`: ODL embedding, posterior, actor.
    pub fn act_prepared(&self, obs: &Tensor, prepared: &Prepared, prev_action: &Tensor, det: &Tensor) -> ActOutput {
        let obs = nets::preprocess(obs, &self.spec.obs);
        let embed = self.odl.embed(&obs, prepared.prev_features.as_ref());
        // Eval rows take the posterior's mean too, so they are fully deterministic.
        let sampled = self.rssm.obs_step(&prepared.prior, &embed, true);
        let d = det.view([-1, 1]);
        let state = State {
            stoch: sampled.mean.where_self(&d, &sampled.stoch),
            deter: sampled.deter,
            mean: sampled.mean,
            std: sampled.std,
        };
        let dist = self.actor.dist(&state.feat(), prev_action);
        let choice = self.actor.choose(&dist, prev_action, det);
        ActOutput { state, residual: choice.residual, action: choice.action, input: choice.input }
    }

    /// Image (or vector) reconstruction mean from features.
    pub fn decode(&self, feat: &Tensor) -> Tensor {
        match &self.decoder {
            Decoder::Image(d) => d.forward(feat),
            Decoder::Vector(m) => m.forward(feat),
        }
    }
}

/// Builds a model in a fresh `VarStore` on `device`.
pub fn build(cfg: &ModelConfig, spec: &EnvSpec, device: Device) -> (nn::VarStore, ResWm) {
    let vs = nn::VarStore::new(device);
    let model = ResWm::new(vs.root(), cfg, spec);
    update_target(&vs, 1.0);
    (vs, model)
}

/// `θ' ← (1 − τ)·θ' + τ·θ` for the slow critic; `τ = 1` copies.
pub fn update_target(vs: &nn::VarStore, tau: f64) {
    let critic = params(vs, Group::Critic);
    let target = params(vs, Group::Target);
    tch::no_grad(|| {
        for ((cn, c), (tn, mut t)) in critic.into_iter().zip(target) {
            debug_assert_eq!(cn.strip_prefix("critic."), tn.strip_prefix("critic_target."));
            t.copy_(&(&t * (1.0 - tau) + c * tau));
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::spec::ActionSpace;
    use tch::Kind;

    struct Inputs {
        obs: Tensor,
        state: State,
        input_action: Tensor,
        prev_action: Tensor,
    }

    fn inputs(m: &ResWm, b: i64) -> Inputs {
        let spec = &m.spec;
        let obs = match spec.obs {
            ObsSpec::Pixels { height, width, channels } => {
                Tensor::randint(256, [b, height, width, channels], (Kind::Uint8, Device::Cpu))
            }
            ObsSpec::Vector { dim } => Tensor::randn([b, dim], (Kind::Float, Device::Cpu)),
        };
        let a = spec.action.dim();
        let prev_action = if spec.action.is_discrete() {
            Tensor::zeros([b, a], (Kind::Float, Device::Cpu))
        } else {
            Tensor::rand([b, a], (Kind::Float, Device::Cpu)) * 2.0 - 1.0
        };
        let state = m.rssm.initial(b, Device::Cpu);
        let input_action = Tensor::zeros([b, m.input_dim], (Kind::Float, Device::Cpu));
        Inputs { obs, state, input_action, prev_action }
    }

    fn act(m: &ResWm, x: &Inputs, deterministic: bool) -> ActOutput {
        let b = x.obs.size()[0];
        let det = Tensor::full([b], deterministic as i64, (Kind::Bool, Device::Cpu));
        tch::no_grad(|| {
            m.act(&ActInput {
                obs: &x.obs,
                prev_obs: &x.obs,
                prev_state: &x.state,
                prev_input: &x.input_action,
                prev_action: &x.prev_action,
                deterministic: &det,
            })
        })
    }

    fn run_act(spec: &EnvSpec, deterministic: bool) -> (ResWm, Tensor, ActOutput) {
        let cfg = Config::preset("tiny").unwrap().model;
        let (_vs, m) = build(&cfg, spec, Device::Cpu);
        let x = inputs(&m, 3);
        let out = act(&m, &x, deterministic);
        (m, x.prev_action, out)
    }

    #[test]
    fn continuous_act_composes_the_residual() {
        let _rng = crate::torch_rng_lock();
        let spec = EnvSpec {
            obs: ObsSpec::Pixels { height: 64, width: 64, channels: 3 },
            action: ActionSpace::Box { low: vec![-1.0; 2], high: vec![1.0; 2] },
        };
        let (m, prev, out) = run_act(&spec, true);
        assert_eq!(out.action.size(), vec![3, 2]);
        assert_eq!(out.state.deter.size(), vec![3, m.rssm.deter]);
        // Deterministic rows take the mode: δa_t is the policy's mean at (s_t, a_{t−1}),
        // and a_t = tanh(a_{t−1} + δa_t), computed here in f64 from the numbers.
        let actor::PolicyDist::Gaussian { mean, .. } = m.actor.dist(&out.state.feat(), &prev) else {
            panic!("continuous")
        };
        assert!(out.residual.allclose(&mean, 1e-6, 1e-6, false));
        let v = |t: &Tensor| Vec::<f32>::try_from(t.reshape([-1])).unwrap();
        let (prev, res, got) = (v(&prev), v(&out.residual), v(&out.action));
        for i in 0..got.len() {
            let want = (prev[i] as f64 + res[i] as f64).tanh();
            assert!((got[i] as f64 - want).abs() < 1e-6, "{i}: {} vs {want}", got[i]);
        }
        // What replay stores as u_t, the transition's input, is δa_t itself.
        assert!(out.input.equal(&out.residual));
    }

    #[test]
    fn eval_rows_are_deterministic_and_train_rows_sample() {
        let _rng = crate::torch_rng_lock();
        let spec =
            EnvSpec { obs: ObsSpec::Vector { dim: 5 }, action: ActionSpace::Box { low: vec![-1.0], high: vec![1.0] } };
        let cfg = Config::preset("tiny").unwrap().model;
        let (_vs, m) = build(&cfg, &spec, Device::Cpu);
        let x = inputs(&m, 4);
        let (a, b) = (act(&m, &x, true), act(&m, &x, true));
        assert!(a.action.equal(&b.action));
        let (c, d) = (act(&m, &x, false), act(&m, &x, false));
        assert!(!c.action.equal(&d.action));
    }

    #[test]
    fn absolute_acts_with_the_policy_output_itself() {
        let _rng = crate::torch_rng_lock();
        let spec = EnvSpec {
            obs: ObsSpec::Vector { dim: 5 },
            action: ActionSpace::Box { low: vec![-1.0; 2], high: vec![1.0; 2] },
        };
        let mut cfg = Config::preset("tiny").unwrap().model;
        cfg.variant = crate::config::Variant::Absolute;
        let (_vs, m) = build(&cfg, &spec, Device::Cpu);
        let x = inputs(&m, 3);
        let out = act(&m, &x, true);
        // Deterministic: a_t = tanh(mean of π(·|s_t, a_{t-1})), with no composition.
        let dist = m.actor.dist(&out.state.feat(), &x.prev_action);
        let actor::PolicyDist::Gaussian { mean, .. } = dist else { panic!("continuous") };
        assert!(out.action.allclose(&mean.tanh(), 1e-6, 1e-6, false));
        assert!(!out.action.allclose(&residual::compose(&x.prev_action, &mean), 1e-3, 1e-3, false));
        // The transition sees a_t itself.
        assert!(out.input.equal(&out.action));
    }

    /// The plain Dreamer's actor acts on the model state alone; the others (and plain with
    /// `model.policy_prev_action = true`) see a_{t−1} too. Plain has no f' either.
    #[test]
    fn only_the_plain_agent_acts_on_the_state_alone() {
        let _rng = crate::torch_rng_lock();
        let spec = EnvSpec {
            obs: ObsSpec::Vector { dim: 5 },
            action: ActionSpace::Box { low: vec![-1.0; 2], high: vec![1.0; 2] },
        };
        let mean_at = |variant, switch: Option<bool>| {
            let mut cfg = Config::preset("tiny").unwrap().model;
            (cfg.variant, cfg.policy_prev_action) = (variant, switch);
            let (vs, m) = build(&cfg, &spec, Device::Cpu);
            let feat = Tensor::randn([3, m.rssm.deter + m.rssm.stoch], (Kind::Float, Device::Cpu));
            let mean = |prev: f64| {
                let prev = Tensor::full([3, 2], prev, (Kind::Float, Device::Cpu));
                let actor::PolicyDist::Gaussian { mean, .. } = m.actor.dist(&feat, &prev) else { panic!() };
                mean
            };
            let f_prev = vs.variables().keys().any(|k| k.contains("f_prev"));
            (mean(-0.5).equal(&mean(0.7)), f_prev)
        };
        use crate::config::Variant;
        assert_eq!(mean_at(Variant::Plain, None), (true, false));
        assert_eq!(mean_at(Variant::Absolute, None), (false, true));
        assert_eq!(mean_at(Variant::Full, None), (false, true));
        assert!(!mean_at(Variant::Plain, Some(true)).0);
        assert!(mean_at(Variant::Absolute, Some(false)).0);
    }

    #[test]
    fn discrete_act_is_one_hot() {
        let _rng = crate::torch_rng_lock();
        let spec = EnvSpec {
            obs: ObsSpec::Pixels { height: 64, width: 64, channels: 1 },
            action: ActionSpace::Discrete { n: 6 },
        };
        let (_, _, out) = run_act(&spec, false);
        assert_eq!(out.action.size(), vec![3, 6]);
        let sums: Vec<f32> = out.action.sum_dim_intlist(-1, false, Kind::Float).try_into().unwrap();
        assert_eq!(sums, vec![1.0; 3]);
        assert_eq!(out.residual.size(), vec![3, 6]);
    }

    /// Eval rows draw discrete actions from the composed logits (as training rows do); with
    /// `discrete_eval_sample = false` they take the argmax.
    #[test]
    fn discrete_eval_rows_sample_unless_told_to_take_the_argmax() {
        let _rng = crate::torch_rng_lock();
        let spec = EnvSpec { obs: ObsSpec::Vector { dim: 5 }, action: ActionSpace::Discrete { n: 4 } };
        for sample in [true, false] {
            let mut cfg = Config::preset("tiny").unwrap().model;
            cfg.discrete_eval_sample = sample;
            let (_vs, m) = build(&cfg, &spec, Device::Cpu);
            let mut x = inputs(&m, 1);
            x.obs = x.obs.repeat([2000, 1]); // one state, many draws
            x.state = m.rssm.initial(2000, Device::Cpu);
            x.input_action = x.input_action.repeat([2000, 1]);
            x.prev_action = Tensor::full([2000], 2, (Kind::Int64, Device::Cpu)).one_hot(4).to_kind(Kind::Float);
            let out = act(&m, &x, true);
            let actor::PolicyDist::Categorical { logits, .. } = m.actor.dist(&out.state.feat(), &x.prev_action) else {
                panic!("discrete")
            };
            let p: Vec<f64> = Vec::try_from(logits.get(0).softmax(-1, Kind::Double)).unwrap();
            let freq: Vec<f64> = Vec::try_from(out.action.mean_dim(0, false, Kind::Double)).unwrap();
            let best = (0..4).max_by(|&i, &j| p[i].total_cmp(&p[j])).unwrap();
            if sample {
                // Each action as often as softmax(κ·onehot(a_{t−1}) + δℓ) says (4 sigma).
                for i in 0..4 {
                    let sigma = (p[i] * (1.0 - p[i]) / 2000.0).sqrt();
                    assert!((freq[i] - p[i]).abs() < 4.0 * sigma + 1e-9, "{i}: {freq:?} vs {p:?}");
                }
                assert!(p[best] < 0.9, "the test needs a policy that is not near-deterministic: {p:?}");
            } else {
                assert_eq!(freq[best], 1.0, "{freq:?} vs {p:?}");
            }
        }
    }

    #[test]
    fn snapshot_round_trips_weights() {
        let _rng = crate::torch_rng_lock();
        let cfg = Config::preset("tiny").unwrap().model;
        let spec = EnvSpec { obs: ObsSpec::Vector { dim: 3 }, action: ActionSpace::Discrete { n: 2 } };
        let (a, _) = build(&cfg, &spec, Device::Cpu);
        let (b, _) = build(&cfg, &spec, Device::Cpu);
        crate::publish::Snapshot::of(&a, 1).load_into(&b);
        let va = a.variables();
        for (name, t) in b.variables() {
            assert!(t.equal(&va[&name]), "{name} differs");
        }
    }
}
