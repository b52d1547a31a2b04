//! The ResWM world model with a Dreamer-style actor-critic, behind the agent interface.
//! Acting runs ODL → RSSM posterior → residual actor; half of each step is prepared ahead
//! (see [`Prepared`]). Training is [`DreamerLearner`]'s step.
use std::collections::BTreeMap;

use anyhow::Result;
use tch::{nn, Device, Kind, Tensor};

use super::{to_vec, Agent, Choice, Learner, Policy, Prediction, Sampling, Step, Taken};
use crate::checkpoint::Component;
use crate::config::Config;
use crate::learn::learner::DreamerLearner;
use crate::learn::replay::{assemble, Batch, Episode};
use crate::model::rssm::State;
use crate::model::{self, openloop, Prepared, ResWm};
use crate::publish::Snapshot;
use crate::spec::{EnvSpec, ObsSpec};

pub struct Dreamer;

impl Agent for Dreamer {
    type Policy = DreamerPolicy;
    type Learner = DreamerLearner;
}

/// The acting copy of the model, with the version of its weights.
pub struct DreamerPolicy {
    vs: nn::VarStore,
    model: ResWm,
    version: u64,
    device: Device,
}

/// What a session carries from one `Act` to the next.
pub struct Memory {
    state: State,
    prev_input: Tensor,
    prev_action: Tensor,
    prev_obs: Tensor,
    /// The next step prepared ahead, with the weights' version it was computed with.
    ahead: Option<(u64, Prepared)>,
}

impl Policy for DreamerPolicy {
    type Memory = Memory;

    /// Four stride-2 convolutions and their transposes: sides must divide by 16.
    fn unsupported(_cfg: &Config, spec: &EnvSpec) -> Option<String> {
        match spec.obs {
            ObsSpec::Pixels { height, width, .. } if height % 16 != 0 || width % 16 != 0 => {
                Some(format!("pixel observations need height and width that are multiples of 16, got {height}x{width}"))
            }
            _ => None,
        }
    }

    fn with_random_weights(cfg: &Config, spec: &EnvSpec) -> Self {
        let device = cfg.device();
        let (vs, model) = model::build(&cfg.model, spec, device);
        DreamerPolicy { vs, model, version: 0, device }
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

    /// A step prepared with weights replaced since is computed again, so the actions are
    /// exactly those of the model's whole acting pass.
    fn act(&self, steps: &[Step<'_, Memory>]) -> Vec<Choice<Memory>> {
        let (m, device) = (&self.model, self.device);
        let a = m.spec.action.dim();
        // Rows whose step was prepared ahead with these weights reuse it; the others
        // (episode starts, or new weights since) prepare now, in one batch.
        let mut prepared: Vec<Option<Prepared>> = Vec::with_capacity(steps.len());
        let mut prev_actions = Vec::with_capacity(steps.len());
        let (mut missing, mut states, mut inputs, mut prev_obs) = (vec![], vec![], vec![], vec![]);
        for (i, step) in steps.iter().enumerate() {
            match step.memory {
                Some(c) => {
                    prev_actions.push(c.prev_action.shallow_clone());
                    if let Some((version, p)) = &c.ahead {
                        if *version == self.version {
                            prepared.push(Some(p.shallow()));
                            continue;
                        }
                    }
                    states.push(c.state.shallow());
                    inputs.push(c.prev_input.shallow_clone());
                    prev_obs.push(c.prev_obs.shallow_clone());
                }
                None => {
                    // Episode start: zero state, a_{-1} = 0, u_{-1} = 0 and o_{-1} = o_0.
                    prev_actions.push(Tensor::zeros([1, a], (Kind::Float, device)));
                    states.push(m.rssm.initial(1, device));
                    inputs.push(Tensor::zeros([1, m.input_dim], (Kind::Float, device)));
                    prev_obs.push(step.obs.shallow_clone());
                }
            }
            prepared.push(None);
            missing.push(i);
        }
        if !missing.is_empty() {
            let now =
                tch::no_grad(|| m.prepare(&State::cat(&states), &Tensor::cat(&inputs, 0), &Tensor::cat(&prev_obs, 0)));
            for (k, i) in missing.into_iter().enumerate() {
                prepared[i] = Some(now.row(k as i64));
            }
        }
        let prepared: Vec<Prepared> = prepared.into_iter().map(|p| p.expect("every row prepared")).collect();
        let det: Vec<bool> = steps.iter().map(|s| s.deterministic).collect();
        let obs: Vec<&Tensor> = steps.iter().map(|s| &s.obs).collect();
        let out = tch::no_grad(|| {
            m.act_prepared(
                &Tensor::cat(&obs, 0),
                &Prepared::cat(&prepared),
                &Tensor::cat(&prev_actions, 0),
                &Tensor::from_slice(&det).to_device(device),
            )
        });
        let (actions, residuals, inputs) = (to_vec(&out.action), to_vec(&out.residual), to_vec(&out.input));
        let (a, u) = (a as usize, m.input_dim as usize);
        steps
            .iter()
            .enumerate()
            .map(|(i, step)| {
                let r = i as i64;
                Choice {
                    action: actions[i * a..(i + 1) * a].to_vec(),
                    residual: residuals[i * a..(i + 1) * a].to_vec(),
                    input: inputs[i * u..(i + 1) * u].to_vec(),
                    memory: Memory {
                        state: out.state.row(r),
                        prev_input: out.input.narrow(0, r, 1),
                        prev_action: out.action.narrow(0, r, 1),
                        prev_obs: step.obs.shallow_clone(),
                        ahead: None,
                    },
                }
            })
            .collect()
    }

    fn predict(&self, obs: &Tensor, taken: &[Taken], context: usize) -> Result<Prediction, String> {
        let (m, device) = (&self.model, self.device);
        let a = m.spec.action.dim();
        let rows = |f: fn(&Taken) -> &Vec<f32>| {
            let flat: Vec<f32> = taken.iter().flat_map(|t| f(t).iter().copied()).collect();
            Tensor::from_slice(&flat).view([taken.len() as i64, a]).to_device(device)
        };
        let (actions, residuals) = (rows(|t| &t.action), rows(|t| &t.residual));
        // a_{t−1}: zero before the first step.
        let prev = Tensor::cat(&[Tensor::zeros([1, a], (Kind::Float, device)), actions.shallow_clone()], 0).narrow(
            0,
            0,
            taken.len() as i64,
        );
        tch::no_grad(|| {
            let inputs = m.actor.transition_input(&actions, &residuals, &prev);
            let decoded = m.open_loop(obs, &inputs, context as i64);
            let truth = crate::model::nets::preprocess(obs, &m.spec.obs);
            let errors = openloop::step_errors(&decoded, &truth);
            Ok(Prediction { obs: openloop::to_raw(&decoded, &m.spec.obs), errors })
        })
    }

    /// The prior `p(s_{t+1} | s_t, u_t)` and `f'(o_t)`.
    fn prepare(&self, mut memories: Vec<&mut Memory>) {
        if memories.is_empty() {
            return;
        }
        let states: Vec<State> = memories.iter().map(|c| c.state.shallow()).collect();
        let inputs: Vec<&Tensor> = memories.iter().map(|c| &c.prev_input).collect();
        let obs: Vec<&Tensor> = memories.iter().map(|c| &c.prev_obs).collect();
        let next =
            tch::no_grad(|| self.model.prepare(&State::cat(&states), &Tensor::cat(&inputs, 0), &Tensor::cat(&obs, 0)));
        for (i, c) in memories.iter_mut().enumerate() {
            c.ahead = Some((self.version, next.row(i as i64)));
        }
    }
}

impl Learner for DreamerLearner {
    type Batch = Batch;

    fn build(cfg: &Config, spec: &EnvSpec, weights: Option<&Snapshot>) -> Self {
        DreamerLearner::new(cfg, spec, weights)
    }

    /// Windows of `seq_len` observations; the ratio counts every one of them.
    fn sampling(cfg: &Config) -> Sampling {
        let t = &cfg.train;
        Sampling {
            batch: t.batch_size as usize,
            len: t.seq_len as usize,
            replayed: (t.batch_size * t.seq_len) as u64,
            ratio: t.train_ratio,
        }
    }

    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn assemble(&self, picks: &[(std::sync::Arc<Episode>, usize)]) -> Batch {
        assemble(picks, self.cfg.train.seq_len as usize, &self.spec, self.cfg.device())
    }

    fn train_step(&mut self, batch: &Batch) -> Result<BTreeMap<String, f64>> {
        DreamerLearner::train_step(self, batch)
    }

    fn snapshot(&self, version: u64) -> Snapshot {
        Snapshot::of(&self.vs, version)
    }

    fn components(&self) -> Vec<(&'static str, &dyn Component)> {
        vec![
            ("weights", &self.vs),
            ("optim_model", &self.opt_model),
            ("optim_actor", &self.opt_actor),
            ("optim_critic", &self.opt_critic),
            ("return_norm", &self.norm),
        ]
    }

    fn components_mut(&mut self) -> Vec<(&'static str, &mut dyn Component)> {
        vec![
            ("weights", &mut self.vs),
            ("optim_model", &mut self.opt_model),
            ("optim_actor", &mut self.opt_actor),
            ("optim_critic", &mut self.opt_critic),
            ("return_norm", &mut self.norm),
        ]
    }
}
