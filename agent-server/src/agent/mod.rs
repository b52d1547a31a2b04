//! The agent interface: what the acting engine and the trainer need of an agent family,
//! so that a second family plugs in without touching the engine, the trainer, the
//! service or the wire contract. Two families: the ResWM world model with its
//! Dreamer-style actor-critic ([`dreamer::Dreamer`]), and the model-free pixel agents the
//! paper plugs the ResWM module into, SAC, RAD and DeepMDP ([`sac::Sac`]).
pub mod dreamer;
pub mod sac;

use std::collections::BTreeMap;
use std::sync::Arc;

use anyhow::Result;
use tch::Tensor;

use crate::checkpoint::Component;
use crate::config::Config;
use crate::learn::replay::Episode;
use crate::publish::Snapshot;
use crate::spec::EnvSpec;

/// An agent family: its acting half and its training half. `Status` and checkpoints
/// name the agent by `cfg.agent` (one family serves sac, rad and deepmdp).
pub trait Agent: 'static {
    type Policy: Policy;
    type Learner: Learner;
}

/// One session's step in a batch of `Act`s.
pub struct Step<'a, M> {
    /// `o_t` as a [1, ...] tensor (uint8 frames or float32 vectors), already checked.
    pub obs: Tensor,
    /// What the session's last step left; `None` at an episode's start.
    pub memory: Option<&'a M>,
    /// Take the policy's mode (eval sessions) instead of a sample.
    pub deterministic: bool,
}

/// What the policy chose at one step.
pub struct Choice<M> {
    /// `a_t` in the policy's space: in (-1, 1) per dimension, or one-hot.
    pub action: Vec<f32>,
    /// `δa_t` (the residual logits for discrete actions), as the reply reports it.
    pub residual: Vec<f32>,
    /// What replay stores beside the action for training: the transition's input `u_t`.
    pub input: Vec<f32>,
    /// What the session carries to its next step.
    pub memory: M,
}

/// The acting half, owned by the acting thread (so it need not be `Send`).
pub trait Policy: Sized {
    /// What one session carries from one step to the next.
    type Memory;

    /// Why this agent cannot act in an env of `spec`, if it cannot (asked before the
    /// first session's policy is built).
    fn unsupported(_cfg: &Config, _spec: &EnvSpec) -> Option<String> {
        None
    }
    /// A fresh policy for `spec`, initialised from `cfg.seed`, at version 0.
    fn build(cfg: &Config, spec: &EnvSpec) -> Self {
        tch::manual_seed(cfg.seed as i64);
        Self::with_random_weights(cfg, spec)
    }
    /// A policy for `spec` whose weights are drawn from libtorch's RNG as it stands, for
    /// one that loads its weights next: reseeding that process-wide RNG mid-run (the
    /// predict thread's copy) would restart the trainer's random draws from their start.
    fn with_random_weights(cfg: &Config, spec: &EnvSpec) -> Self;
    /// Its weights, for the trainer to start from.
    fn weights(&self) -> Snapshot;
    /// New weights from the trainer (or a checkpoint), with their version.
    fn load(&mut self, weights: &Snapshot);
    fn version(&self) -> u64;
    fn parameters(&self) -> usize;
    /// One forward pass for a batch of sessions.
    fn act(&self, steps: &[Step<'_, Self::Memory>]) -> Vec<Choice<Self::Memory>>;
    /// Work for these sessions' next steps that needs nothing new from their envs, done
    /// once the replies are out, while the clients step their envs.
    fn prepare(&self, _memories: Vec<&mut Self::Memory>) {}
    /// The world model's open-loop prediction (`model/openloop.rs`): `obs` `[T, ...]` from
    /// an episode's start, `taken` the actions at the first `T − 1` of them (`a_t` and the
    /// residual Act reported), `context` observed. Agents without a decoder say why not.
    fn predict(&self, _obs: &Tensor, _taken: &[Taken], _context: usize) -> Result<Prediction, String> {
        Err("this agent has no observation model to predict with (the world model has: --agent dreamer)".into())
    }
}

/// One action taken, as `Act` answered it: `a_t` and `δa_t`.
#[derive(Debug, Clone)]
pub struct Taken {
    pub action: Vec<f32>,
    pub residual: Vec<f32>,
}

/// Decoded observations `[T, ...]` in raw units (uint8 frames HWC, or float vectors), and
/// each step's mean squared error against the truth (frames on [0, 1]'s scale).
pub struct Prediction {
    pub obs: Tensor,
    pub errors: Vec<f32>,
}

/// What one gradient step replays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sampling {
    /// Windows picked from replay, and the observations in each.
    pub batch: usize,
    pub len: usize,
    /// Replayed steps the train ratio counts for one gradient step.
    pub replayed: u64,
    /// Replayed steps per ingested env step the trainer holds.
    pub ratio: f64,
}

/// The training half, owned by the trainer thread.
pub trait Learner: Sized + Send + 'static {
    /// What a gradient step trains on.
    type Batch;
    /// A fresh learner for `spec`; with `weights`, it starts from them.
    fn build(cfg: &Config, spec: &EnvSpec, weights: Option<&Snapshot>) -> Self;
    /// What a gradient step replays, for this config.
    fn sampling(cfg: &Config) -> Sampling;
    fn spec(&self) -> &EnvSpec;
    /// Picked windows into the tensors of a batch (outside the replay lock).
    fn assemble(&self, picks: &[(Arc<Episode>, usize)]) -> Self::Batch;
    /// One gradient step on a replayed batch; returns what it reports (loss terms,
    /// gradient norms, `time/*` phases). A [`NonFinite`] error means the step was
    /// skipped (the trainer counts it and goes on); any other error stops the trainer.
    fn train_step(&mut self, batch: &Self::Batch) -> Result<BTreeMap<String, f64>>;
    fn snapshot(&self, version: u64) -> Snapshot;
    /// The state a checkpoint holds, by name.
    fn components(&self) -> Vec<(&'static str, &dyn Component)>;
    fn components_mut(&mut self) -> Vec<(&'static str, &mut dyn Component)>;
}

/// A gradient step whose loss or gradient was not finite, and so was not taken.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct NonFinite(pub String);

/// A tensor's values as float32, on the CPU: what a reply carries.
pub(crate) fn to_vec(t: &Tensor) -> Vec<f32> {
    t.to_device(tch::Device::Cpu).to_kind(tch::Kind::Float).contiguous().view([-1]).try_into().expect("float tensor")
}
