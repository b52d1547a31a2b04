//! The model-free pixel agents (sac, rad, deepmdp) behind the agent interface. Acting
//! keeps each session's last frames as a stack (the episode's first frame repeated
//! before its start, as replay's stacks are built), crops its centre and runs the
//! encoder and actor; with residual actions it composes `a_t = tanh(a_{t−1} + δa_t)` as
//! the world model's policy does. Until the trainer publishes its first weights, actions
//! are uniform at random (SAC-AE's and RAD's random first steps, here the prefill).
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

use anyhow::Result;
use tch::{nn, Device, Kind, Tensor};

use super::{to_vec, Agent, Choice, Learner, Policy, Sampling, Step};
use crate::checkpoint::Component;
use crate::config::Config;
use crate::learn::augment::center_crop;
use crate::learn::replay::stacks::{transitions, Transitions};
use crate::learn::replay::Episode;
use crate::learn::sac::{channels, SacLearner};
use crate::model::residual;
use crate::model::sac::{preprocess, SacNets};
use crate::publish::Snapshot;
use crate::spec::{ActionSpace, EnvSpec, ObsSpec};

pub struct Sac;

impl Agent for Sac {
    type Policy = SacPolicy;
    type Learner = SacLearner;
}

pub struct SacPolicy {
    vs: nn::VarStore,
    nets: SacNets,
    version: u64,
    cfg: Config,
    device: Device,
}

/// What a session carries from one `Act` to the next.
pub struct Memory {
    /// The last `frame_stack` frames, oldest first, each [1, H, W, C] uint8.
    frames: VecDeque<Tensor>,
    /// The stack at the last step, [1, H, W, C·k].
    stack: Tensor,
    prev_action: Tensor,
}

impl Policy for SacPolicy {
    type Memory = Memory;

    fn unsupported(cfg: &Config, spec: &EnvSpec) -> Option<String> {
        let ObsSpec::Pixels { height, width, .. } = spec.obs else {
            return Some("the plug-in agents take pixel observations".into());
        };
        if !matches!(spec.action, ActionSpace::Box { .. }) {
            return Some("SAC takes continuous (Box) actions".into());
        }
        let side = height.min(width);
        if side < cfg.sac.crop || (cfg.sac_parts().augment && side == cfg.sac.crop) {
            return Some(format!(
                "frames of {height}x{width} for sac.crop = {}: render them at least that large{}",
                cfg.sac.crop,
                if cfg.sac_parts().augment { ", and larger for RAD's random crop (e.g. 76 for 64)" } else { "" }
            ));
        }
        None
    }

    fn with_random_weights(cfg: &Config, spec: &EnvSpec) -> Self {
        let device = cfg.device();
        let vs = nn::VarStore::new(device);
        let dtype = cfg.model.conv_dtype.kind();
        let nets = SacNets::new(&vs, channels(spec), spec.action.dim(), &cfg.sac, cfg.sac_parts(), dtype);
        SacPolicy { vs, nets, version: 0, cfg: cfg.clone(), device }
    }

    fn weights(&self) -> Snapshot {
        Snapshot::of(&self.vs, self.version)
    }

    fn load(&mut self, weights: &Snapshot) {
        weights.load_into(&self.vs);
        self.version = weights.version;
    }

    fn version(&self) -> u64 {
        self.version
    }

    fn parameters(&self) -> usize {
        self.vs.trainable_variables().iter().map(|t| t.numel()).sum()
    }

    fn act(&self, steps: &[Step<'_, Memory>]) -> Vec<Choice<Memory>> {
        let (k, a) = (self.cfg.sac.frame_stack, self.nets.action_dim);
        let parts = self.nets.parts;
        let mut memories = Vec::with_capacity(steps.len());
        let (mut stacks, mut prev_stacks, mut prev_actions) = (vec![], vec![], vec![]);
        for step in steps {
            let (frames, prev_stack, prev_action) = match step.memory {
                Some(m) => {
                    let mut frames = m.frames.iter().skip(1).map(|f| f.shallow_clone()).collect::<VecDeque<_>>();
                    frames.push_back(step.obs.shallow_clone());
                    (frames, m.stack.shallow_clone(), m.prev_action.shallow_clone())
                }
                None => {
                    let frames = (0..k).map(|_| step.obs.shallow_clone()).collect::<VecDeque<_>>();
                    (frames, Tensor::new(), Tensor::zeros([1, a], (Kind::Float, self.device)))
                }
            };
            let stack = Tensor::cat(&frames.iter().collect::<Vec<_>>(), -1);
            // At an episode's start o_{−1} = o_0, as replay's stacks have it.
            let prev_stack = if prev_stack.defined() { prev_stack } else { stack.shallow_clone() };
            stacks.push(stack.shallow_clone());
            prev_stacks.push(prev_stack);
            prev_actions.push(prev_action);
            memories.push((frames, stack));
        }
        let prev_action = Tensor::cat(&prev_actions, 0);
        let view = |s: &[Tensor]| preprocess(&center_crop(&Tensor::cat(s, 0), self.cfg.sac.crop));
        let (action, x) = tch::no_grad(|| {
            if self.version == 0 {
                let action = Tensor::rand([steps.len() as i64, a], (Kind::Float, self.device)) * 2.0 - 1.0;
                let pre = action.clamp(-0.999_999, 0.999_999).atanh();
                let x = if parts.residual { pre - &prev_action } else { pre };
                return (action, x);
            }
            let conv = self.nets.critic.encoder.features(&view(&stacks), &view(&prev_stacks));
            let (mean, std) = self.nets.actor.forward(&conv, parts.prev_action_input.then_some(&prev_action));
            let det: Vec<f32> = steps.iter().map(|s| if s.deterministic { 0.0 } else { 1.0 }).collect();
            let noise = mean.randn_like() * Tensor::from_slice(&det).to_device(self.device).view([-1, 1]);
            let x = &mean + &std * noise;
            let action = if parts.residual { residual::compose(&prev_action, &x) } else { residual::squash(&x) };
            (action, x)
        });
        // The reply's residual: δa_t, or (absolute, as the world model's) the change a_t − a_{t−1}.
        let residual = if parts.residual { x } else { &action - &prev_action };
        let (actions, residuals) = (to_vec(&action), to_vec(&residual));
        let a = a as usize;
        memories
            .into_iter()
            .enumerate()
            .map(|(i, (frames, stack))| {
                let row = |v: &[f32]| v[i * a..(i + 1) * a].to_vec();
                Choice {
                    action: row(&actions),
                    residual: row(&residuals),
                    // u_t: what the latent model is conditioned on.
                    input: if parts.residual { row(&residuals) } else { row(&actions) },
                    memory: Memory { frames, stack, prev_action: action.narrow(0, i as i64, 1) },
                }
            })
            .collect()
    }
}

impl Learner for SacLearner {
    type Batch = Transitions;

    fn build(cfg: &Config, spec: &EnvSpec, weights: Option<&Snapshot>) -> Self {
        SacLearner::new(cfg, spec, weights)
    }

    /// Uniform transitions (windows of two observations); the ratio counts transitions,
    /// so `sac.updates_per_step` gradient steps are due per env step.
    fn sampling(cfg: &Config) -> Sampling {
        let b = cfg.sac.batch_size;
        Sampling { batch: b, len: 2, replayed: b as u64, ratio: cfg.sac.updates_per_step * b as f64 }
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn assemble(&self, picks: &[(Arc<Episode>, usize)]) -> Transitions {
        transitions(picks, self.cfg.sac.frame_stack, &self.spec.obs, self.cfg.device())
    }

    fn train_step(&mut self, batch: &Transitions) -> Result<BTreeMap<String, f64>> {
        SacLearner::train_step(self, batch)
    }

    fn snapshot(&self, version: u64) -> Snapshot {
        Snapshot::of(&self.vs, version)
    }

    fn components(&self) -> Vec<(&'static str, &dyn Component)> {
        vec![
            ("weights", &self.vs),
            ("optim_critic", &self.opt_critic),
            ("optim_actor", &self.opt_actor),
            ("optim_alpha", &self.opt_alpha),
            ("crops", &self.crops),
        ]
    }

    fn components_mut(&mut self) -> Vec<(&'static str, &mut dyn Component)> {
        vec![
            ("weights", &mut self.vs),
            ("optim_critic", &mut self.opt_critic),
            ("optim_actor", &mut self.opt_actor),
            ("optim_alpha", &mut self.opt_alpha),
            ("crops", &mut self.crops),
        ]
    }
}
