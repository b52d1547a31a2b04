//! One config type, loaded from a TOML preset, optionally overlaid by a TOML file
//! and by `--set key.path=value` overrides. Unknown keys are errors, so a typo
//! never silently falls back to a default.
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// Model sizes: complete configs. Exactly one comes first in `--preset`.
const PRESETS: &[(&str, &str)] = &[
    ("tiny", include_str!("../presets/tiny.toml")),
    ("cpu", include_str!("../presets/cpu.toml")),
    ("paper", include_str!("../presets/paper.toml")),
];

/// Task presets: partial configs laid over a size, e.g. `--preset cpu,dmc-proprio`.
const TASK_PRESETS: &[(&str, &str)] = &[
    ("dmc-vision", include_str!("../presets/dmc-vision.toml")),
    ("dmc-proprio", include_str!("../presets/dmc-proprio.toml")),
    ("atari", include_str!("../presets/atari.toml")),
];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub preset: String,
    pub seed: u64,
    pub device: String,
    /// Which agent the server holds (absent from older configs: dreamer).
    #[serde(default)]
    pub agent: AgentKind,
    pub model: ModelConfig,
    pub train: TrainConfig,
    pub replay: ReplayConfig,
    pub act: ActConfig,
    /// The model-free plug-in agents' settings (sac, rad, deepmdp).
    #[serde(default)]
    pub sac: SacConfig,
}

/// The agent families, and the model-free baselines the paper plugs ResWM into.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AgentKind {
    /// The ResWM world model with a Dreamer-style actor-critic.
    #[default]
    Dreamer,
    /// Pixel SAC (SAC-AE's encoder, trained through the critic).
    Sac,
    /// SAC with RAD's random crop.
    Rad,
    /// SAC with DeepMDP's latent reward and transition losses on the encoder.
    Deepmdp,
}

impl AgentKind {
    pub fn name(self) -> &'static str {
        match self {
            AgentKind::Dreamer => "dreamer",
            AgentKind::Sac => "sac",
            AgentKind::Rad => "rad",
            AgentKind::Deepmdp => "deepmdp",
        }
    }
}

/// Pixel SAC as SAC-AE and RAD run it, and the parts of ResWM it can take. Each ResWM
/// part is a switch; unset, it follows `model.variant` (README, The plug-in agents).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Frames stacked into one observation.
    pub frame_stack: usize,
    /// Side of the square the encoder sees; larger frames are cropped to it (rad: at a
    /// random place in training, at the centre in acting; otherwise at the centre).
    pub crop: i64,
    pub batch_size: usize,
    /// Gradient steps per env step (after prefill); RAD and SAC-AE take one.
    pub updates_per_step: f64,
    pub conv_layers: i64,
    pub filters: i64,
    pub feature_dim: i64,
    pub hidden: i64,
    pub hidden_layers: i64,
    pub lr: f64,
    pub alpha_lr: f64,
    /// Adam's β1 for the temperature (SAC-AE and RAD use 0.5).
    pub alpha_beta1: f64,
    pub init_temperature: f64,
    pub gamma: f64,
    pub critic_tau: f64,
    pub encoder_tau: f64,
    pub actor_update_every: u64,
    pub target_update_every: u64,
    pub log_std_min: f64,
    pub log_std_max: f64,
    /// Weight of the latent transition and reward losses (deepmdp, and ResWM's latent model).
    pub latent_weight: f64,
    /// How the networks' weights start. A config that does not say (a checkpoint or run
    /// folder from before this setting) started from libtorch's defaults.
    #[serde(default = "WeightInit::before_it_was_a_setting")]
    pub init: WeightInit,
    /// The encoder heads end in tanh, as SAC-AE's do. RAD's code (CURL's, which it forks)
    /// builds its actor's and critic's encoders without it: LN's output goes on as it is.
    /// Where the presets, overlay and sets leave it unset, `load` gives rad RAD's head and
    /// sac and deepmdp SAC-AE's; a saved config that does not say ran with the tanh.
    pub head_tanh: bool,
    /// ResWM parts, unset: from `model.variant`.
    pub residual: Option<bool>,
    pub prev_action_input: Option<bool>,
    pub odl: Option<bool>,
    pub residual_reg: Option<bool>,
    pub latent_model: Option<bool>,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            frame_stack: 3,
            crop: 64,
            batch_size: 128,
            updates_per_step: 1.0,
            conv_layers: 4,
            filters: 32,
            feature_dim: 50,
            hidden: 1024,
            hidden_layers: 2,
            lr: 1e-3,
            alpha_lr: 1e-4,
            alpha_beta1: 0.5,
            init_temperature: 0.1,
            gamma: 0.99,
            critic_tau: 0.01,
            encoder_tau: 0.05,
            actor_update_every: 2,
            target_update_every: 2,
            log_std_min: -10.0,
            log_std_max: 2.0,
            latent_weight: 1.0,
            init: WeightInit::Orthogonal,
            head_tanh: true,
            residual: None,
            prev_action_input: None,
            odl: None,
            residual_reg: None,
            latent_model: None,
        }
    }
}

/// How a plug-in agent's weights start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WeightInit {
    /// SAC-AE's, which RAD and DrQ keep: orthogonal linear weights, delta-orthogonal
    /// convolutions (an orthogonal centre tap with ReLU's gain √2, zero elsewhere), zero biases.
    Orthogonal,
    /// libtorch's defaults (Kaiming-uniform weights, uniform biases); the plug-in runs
    /// before 2026-12-18 started so.
    Torch,
}

impl WeightInit {
    fn before_it_was_a_setting() -> Self {
        WeightInit::Torch
    }
}

/// The ResWM parts a plug-in agent runs with, resolved from its switches and the variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SacParts {
    /// The actor outputs δa and `a_t = tanh(a_{t-1} + δa_t)`.
    pub residual: bool,
    /// Actor and critic see `a_{t-1}`.
    pub prev_action_input: bool,
    /// The encoder is the ODL, `LN(FC(f(o_t) − f'(o_{t−1})))`.
    pub odl: bool,
    /// f' is f, one conv stack (`model.shared_odl_encoder`, as for the world model).
    pub odl_shared: bool,
    /// The δa KL to N(0, σ²) and the energy penalty join the actor loss.
    pub residual_reg: bool,
    /// A latent transition and reward head on the encoder (conditioned on δa with
    /// `residual`, on a_t without): DeepMDP's own losses, ResWM's world-model part.
    pub latent_model: bool,
    /// RAD's random crop in training.
    pub augment: bool,
}

impl Config {
    /// Observations before o_t the agent looks at: o_{t−1} for the ODL, a frame stack's
    /// k − 1 and the stack at t−1 for the plug-in agents.
    pub fn look_back(&self) -> usize {
        match self.agent {
            AgentKind::Dreamer => 1,
            AgentKind::Sac | AgentKind::Rad | AgentKind::Deepmdp => self.sac.frame_stack,
        }
    }

    pub fn sac_parts(&self) -> SacParts {
        let (v, s) = (self.model.variant, &self.sac);
        let residual = s.residual.unwrap_or(v.residual_actions());
        let odl = s.odl.unwrap_or(v.residual_actions() && v.difference_encoder());
        SacParts {
            residual,
            prev_action_input: s.prev_action_input.unwrap_or(v.residual_actions()),
            odl,
            odl_shared: odl && self.model.shared_odl_encoder,
            residual_reg: s.residual_reg.unwrap_or(v.regularized()),
            latent_model: s.latent_model.unwrap_or(self.agent == AgentKind::Deepmdp || v.residual_actions()),
            augment: self.agent == AgentKind::Rad,
        }
    }
}

/// The paper's ablations, as switches of one code path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// V4: residual policy, ODL, both residual regularizers.
    Full,
    /// V1: the policy outputs `a_t`; the transition sees `a_t`; no residual regularizers.
    Absolute,
    /// V2: `z_t = LN(FC(f(o_t)))`.
    NoOdl,
    /// V3: neither residual regularizer.
    NoReg,
    /// The conventional Dreamer agent: absolute actions, a plain encoder `LN(FC(f(o_t)))`,
    /// actor and critic on the model state alone, no residual regularizers.
    Plain,
}

impl Variant {
    pub fn residual_actions(self) -> bool {
        !matches!(self, Variant::Absolute | Variant::Plain)
    }
    pub fn difference_encoder(self) -> bool {
        !matches!(self, Variant::NoOdl | Variant::Plain)
    }
    /// Actor and critic see `a_{t−1}` beside the model state.
    pub fn policy_sees_prev_action(self) -> bool {
        self != Variant::Plain
    }
    pub fn regularized(self) -> bool {
        matches!(self, Variant::Full | Variant::NoOdl)
    }
    pub fn name(self) -> &'static str {
        match self {
            Variant::Full => "full",
            Variant::Absolute => "absolute",
            Variant::NoOdl => "no-odl",
            Variant::NoReg => "no-reg",
            Variant::Plain => "plain",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub variant: Variant,
    /// Give the transition `a_{t-1}` beside its action input.
    pub transition_prev_action: bool,
    pub cnn_depth: i64,
    pub mlp_units: i64,
    pub mlp_layers: i64,
    pub deter: i64,
    pub stoch: i64,
    pub embed: i64,
    pub min_std: f64,
    pub shared_odl_encoder: bool,
    pub discrete_kappa: f64,
    /// Eval sessions draw discrete actions as training does (off: the argmax, which keeps
    /// `a_{t−1}` wherever no residual logit beats the others by κ). Absent from configs
    /// written before it existed: on.
    #[serde(default = "defaults::yes")]
    pub discrete_eval_sample: bool,
    pub actor_min_std: f64,
    pub actor_max_std: f64,
    /// What the convolutions compute in; the weights are float32 either way.
    pub conv_dtype: Dtype,
    /// What the dense layers' matmuls compute in (float32 weights, inputs and outputs).
    /// Absent from configs written before it existed: float32.
    #[serde(default = "Dtype::float32")]
    pub dense_dtype: Dtype,
    /// What each variant changes, as switches: unset, each follows `variant`.
    /// The ODL's difference `f(o_t) − f'(o_{t−1})` (off: `LN(FC(f(o_t)))`).
    #[serde(default)]
    pub odl: Option<bool>,
    /// Actor and critic see `a_{t−1}` beside the model state.
    #[serde(default)]
    pub policy_prev_action: Option<bool>,
}

impl ModelConfig {
    pub fn difference_encoder(&self) -> bool {
        self.odl.unwrap_or(self.variant.difference_encoder())
    }
    pub fn policy_sees_prev_action(&self) -> bool {
        self.policy_prev_action.unwrap_or(self.variant.policy_sees_prev_action())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    Float32,
    Bfloat16,
    /// bfloat16 where the CPU has bf16 instructions (AVX512-BF16, AMX), else float32.
    Auto,
}

impl Dtype {
    fn float32() -> Dtype {
        Dtype::Float32
    }

    pub fn kind(self) -> tch::Kind {
        let bf16 = match self {
            Dtype::Float32 => false,
            Dtype::Bfloat16 => true,
            Dtype::Auto => cpu_has_bf16(),
        };
        if bf16 {
            tch::Kind::BFloat16
        } else {
            tch::Kind::Float
        }
    }
}

fn cpu_has_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // CPUs with AMX have AVX512-BF16 too (Sapphire Rapids and later).
        std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub batch_size: i64,
    pub seq_len: i64,
    pub train_ratio: f64,
    pub prefill_steps: u64,
    pub publish_every: u64,
    pub lr_model: f64,
    pub weight_decay: f64,
    pub grad_clip: f64,
    pub adam_eps: f64,
    pub free_nats: f64,
    pub kl_dyn_scale: f64,
    pub kl_rep_scale: f64,
    pub threads: i32,
    pub horizon: i64,
    pub gamma: f64,
    pub lambda: f64,
    pub lr_actor: f64,
    pub lr_critic: f64,
    pub actor_entropy: f64,
    pub critic_ema: f64,
    pub return_norm_decay: f64,
    pub residual_sigma: f64,
    pub residual_kl_weight: f64,
    pub energy_weight: f64,
    /// The residual regularizers in the actor's loss; unset, as `model.variant` has them.
    #[serde(default)]
    pub residual_reg: Option<bool>,
    pub checkpoint_every: u64,
    /// Gradient steps in a row with a non-finite loss before the trainer fails.
    #[serde(default = "defaults::max_skipped_steps")]
    pub max_skipped_steps: u64,
    /// Longest a checkpoint may take to write or to read before it is given up on.
    #[serde(default = "defaults::io_timeout_s")]
    pub io_timeout_s: u64,
    /// A trainer thread that has not come round its loop for this long is stalled:
    /// health turns NOT_SERVING, and a stop waits for it no longer than this.
    #[serde(default = "defaults::stall_s")]
    pub stall_s: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayConfig {
    pub capacity_steps: u64,
    pub max_episode_steps: usize,
    /// Steps of an open episode between its writes to the replay log.
    #[serde(default = "defaults::flush_every")]
    pub flush_every: usize,
    /// zstd level of uint8 frames in the replay log; 0 stores them raw.
    #[serde(default = "defaults::zstd_level")]
    pub zstd_level: i32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActConfig {
    pub threads: i32,
    pub batch_window_us: u64,
    pub max_batch: usize,
    pub session_idle_s: u64,
    /// After each command the acting thread polls for the next one this long before
    /// it sleeps (absent from older configs: 0, sleep at once).
    #[serde(default)]
    pub poll_us: u64,
    /// Largest magnitude accepted in float observations and rewards.
    #[serde(default = "defaults::max_abs_value")]
    pub max_abs_value: f64,
    /// Open sessions at most.
    #[serde(default = "defaults::max_sessions")]
    pub max_sessions: usize,
}

/// Values of keys that configs written before them lack.
mod defaults {
    pub fn max_abs_value() -> f64 {
        1e6
    }
    pub fn max_sessions() -> usize {
        256
    }
    pub fn max_skipped_steps() -> u64 {
        10
    }
    pub fn flush_every() -> usize {
        100
    }
    pub fn zstd_level() -> i32 {
        1
    }
    pub fn io_timeout_s() -> u64 {
        120
    }
    pub fn stall_s() -> u64 {
        300
    }
    pub fn yes() -> bool {
        true
    }
}

impl Config {
    pub fn preset_names() -> Vec<&'static str> {
        PRESETS.iter().map(|(n, _)| *n).collect()
    }

    pub fn preset(name: &str) -> Result<Self> {
        Self::load(name, None, &[])
    }

    pub fn task_preset_names() -> Vec<&'static str> {
        TASK_PRESETS.iter().map(|(n, _)| *n).collect()
    }

    /// `presets` is a size preset, optionally followed by task presets
    /// (`cpu,dmc-proprio`); then the overlay file, then each `key.path=value` in order.
    pub fn load(presets: &str, overlay: Option<&std::path::Path>, sets: &[String]) -> Result<Self> {
        let mut names = presets.split(',').map(str::trim);
        let size = names.next().unwrap_or_default();
        let Some((_, text)) = PRESETS.iter().find(|(n, _)| *n == size) else {
            bail!(
                "unknown size preset {size:?}; expected one of {:?}, optionally followed by task presets {:?} \
                 (e.g. cpu,dmc-proprio)",
                Self::preset_names(),
                Self::task_preset_names()
            );
        };
        let mut value: toml::Table = toml::from_str(text).context("built-in preset")?;
        for task in names {
            let Some((_, text)) = TASK_PRESETS.iter().find(|(n, _)| *n == task) else {
                bail!("unknown task preset {task:?}; expected one of {:?}", Self::task_preset_names());
            };
            merge(&mut value, toml::from_str(text).context("built-in task preset")?);
        }
        value.insert("preset".into(), toml::Value::String(presets.to_string()));
        if let Some(path) = overlay {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
            let over: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
            merge(&mut value, over);
        }
        for set in sets {
            apply_set(&mut value, set)?;
        }
        default_head_tanh(&mut value);
        let cfg: Config = toml::Value::Table(value).try_into().context("invalid config")?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        let m = &self.model;
        let t = &self.train;
        for (name, v) in [
            ("model.cnn_depth", m.cnn_depth),
            ("model.mlp_units", m.mlp_units),
            ("model.mlp_layers", m.mlp_layers),
            ("model.deter", m.deter),
            ("model.stoch", m.stoch),
            ("model.embed", m.embed),
            ("train.batch_size", t.batch_size),
            ("train.seq_len", t.seq_len),
            ("train.horizon", t.horizon),
        ] {
            if v < 1 {
                bail!("{name} must be >= 1, got {v}");
            }
        }
        if t.seq_len < 2 {
            bail!("train.seq_len must be >= 2, got {}", t.seq_len);
        }
        if !(t.train_ratio >= 0.0 && t.train_ratio.is_finite()) {
            bail!("train.train_ratio must be finite and >= 0, got {}", t.train_ratio);
        }
        if !(0.0 < m.actor_min_std && m.actor_min_std < m.actor_max_std) {
            bail!(
                "need 0 < model.actor_min_std < model.actor_max_std, got {} and {}",
                m.actor_min_std,
                m.actor_max_std
            );
        }
        for (name, v) in [("train.gamma", t.gamma), ("train.lambda", t.lambda), ("train.critic_ema", t.critic_ema)] {
            if !(0.0..=1.0).contains(&v) {
                bail!("{name} must be in [0, 1], got {v}");
            }
        }
        if t.residual_sigma.is_nan() || t.residual_sigma <= 0.0 {
            bail!("train.residual_sigma must be > 0, got {}", t.residual_sigma);
        }
        if !["cpu", "cuda", "auto"].contains(&self.device.as_str()) {
            bail!("device must be cpu, cuda or auto, got {:?}", self.device);
        }
        if self.act.threads < 1 || t.threads < 1 {
            bail!("act.threads and train.threads must be >= 1");
        }
        if !(0..=19).contains(&self.replay.zstd_level) {
            bail!("replay.zstd_level must be in 0..=19 (0: raw), got {}", self.replay.zstd_level);
        }
        if self.replay.max_episode_steps < 1 {
            bail!("replay.max_episode_steps must be >= 1, got {}", self.replay.max_episode_steps);
        }
        let limit = self.act.max_abs_value;
        if limit.is_nan() || limit <= 0.0 || limit > f32::MAX as f64 {
            bail!("act.max_abs_value must be in (0, {:e}], got {}", f32::MAX, self.act.max_abs_value);
        }
        if self.act.max_sessions < 1 || t.max_skipped_steps < 1 || t.io_timeout_s < 1 || t.stall_s < 1 {
            bail!("act.max_sessions, train.max_skipped_steps, train.io_timeout_s and train.stall_s must be >= 1");
        }
        let s = &self.sac;
        if s.frame_stack < 1 || s.crop < 8 || s.batch_size < 1 || s.filters < 1 || s.feature_dim < 1 || s.hidden < 1 {
            bail!("sac.frame_stack, sac.batch_size, sac.filters, sac.feature_dim and sac.hidden must be >= 1, sac.crop >= 8");
        }
        if s.conv_layers < 1 || s.hidden_layers < 1 || s.actor_update_every < 1 || s.target_update_every < 1 {
            bail!(
                "sac.conv_layers, sac.hidden_layers, sac.actor_update_every and sac.target_update_every must be >= 1"
            );
        }
        if !(s.updates_per_step >= 0.0 && s.updates_per_step.is_finite() && (0.0..=1.0).contains(&s.gamma)) {
            bail!("sac.updates_per_step must be finite and >= 0, sac.gamma in [0, 1]");
        }
        if self.act.max_batch < 1 {
            bail!("act.max_batch must be >= 1, got {}", self.act.max_batch);
        }
        Ok(())
    }

    pub fn device(&self) -> tch::Device {
        match self.device.as_str() {
            "cuda" => tch::Device::Cuda(0),
            "auto" => tch::Device::cuda_if_available(),
            _ => tch::Device::Cpu,
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("config serialises")
    }
}

/// Fills in `sac.head_tanh` where the presets, overlay and sets leave it out: each agent's
/// head as its authors' code builds it (README, The plug-in agents).
fn default_head_tanh(root: &mut toml::Table) {
    let rad = root.get("agent").and_then(toml::Value::as_str) == Some(AgentKind::Rad.name());
    let sac = root.entry("sac").or_insert_with(|| toml::Table::new().into());
    if let toml::Value::Table(sac) = sac {
        sac.entry("head_tanh").or_insert((!rad).into());
    } // (not a table: the parse after says so)
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Keys no preset sets (unset, they follow another), which `--set` may still set.
const OPTIONAL: &[&str] = &[
    "sac.head_tanh",
    "sac.residual",
    "sac.prev_action_input",
    "sac.odl",
    "sac.residual_reg",
    "sac.latent_model",
    "model.odl",
    "model.policy_prev_action",
    "train.residual_reg",
];

fn apply_set(root: &mut toml::Table, set: &str) -> Result<()> {
    let Some((path, raw)) = set.split_once('=') else {
        bail!("--set expects key.path=value, got {set:?}");
    };
    // A TOML literal if it parses as one (numbers, bools, quoted strings), else a bare string.
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let keys: Vec<&str> = path.trim().split('.').collect();
    let (last, parents) = keys.split_last().expect("split yields one item");
    let mut table = root;
    for k in parents {
        table = match table.get_mut(*k) {
            Some(toml::Value::Table(t)) => t,
            _ => bail!("--set {path}: no section {k:?}"),
        };
    }
    if !table.contains_key(*last) && !OPTIONAL.contains(&path.trim()) {
        bail!("--set {path}: no key {last:?} in that section");
    }
    table.insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// DreamerV1 trains 100 updates of 50 x 50 every 1000 env frames after 5000 prefill
    /// frames, at action repeat 2; our counts are agent steps.
    #[test]
    fn the_paper_preset_holds_dreamer_v1s_ratio_per_agent_step() {
        let (updates, batch, seq, frames, prefill, repeat) = (100.0, 50.0, 50.0, 1000.0, 5000.0, 2.0);
        let cfg = Config::preset("paper").unwrap();
        assert_eq!((cfg.train.batch_size, cfg.train.seq_len), (50, 50));
        assert_eq!(cfg.train.train_ratio, updates * batch * seq / (frames / repeat));
        assert_eq!(cfg.train.prefill_steps as f64, prefill / repeat);
    }

    #[test]
    fn every_preset_loads() {
        for name in Config::preset_names() {
            let cfg = Config::preset(name).unwrap();
            assert_eq!(cfg.preset, name);
        }
    }

    #[test]
    fn set_overrides_and_rejects_typos() {
        let sets = vec!["train.batch_size=7".to_string(), "device=cuda".to_string()];
        let cfg = Config::load("tiny", None, &sets).unwrap();
        assert_eq!(cfg.train.batch_size, 7);
        assert_eq!(cfg.device, "cuda");
        let err = Config::load("tiny", None, &["train.batchsize=7".into()]).unwrap_err();
        assert!(err.to_string().contains("batchsize"), "{err}");
        let err = Config::load("tiny", None, &["train.batch_size=0".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("batch_size"), "{err:#}");
    }

    #[test]
    fn task_presets_lay_over_a_size() {
        for task in Config::task_preset_names() {
            let cfg = Config::load(&format!("tiny,{task}"), None, &[]).unwrap();
            assert_eq!(cfg.preset, format!("tiny,{task}"));
            assert_eq!(cfg.model.deter, Config::preset("tiny").unwrap().model.deter);
        }
        let cfg = Config::load("cpu,dmc-proprio", None, &[]).unwrap();
        assert_eq!(cfg.train.train_ratio, 256.0);
        assert!(Config::load("dmc-proprio", None, &[]).is_err());
        assert!(Config::load("cpu,dmc-nothing", None, &[]).is_err());
        let cfg = Config::load("tiny", None, &["model.variant=no-odl".into()]).unwrap();
        assert_eq!(cfg.model.variant, Variant::NoOdl);
        assert!(Config::load("tiny", None, &["model.variant=half".into()]).is_err());
    }

    #[test]
    fn a_config_from_before_sac_init_reads_as_the_torch_init_it_ran_with() {
        let cfg = Config::preset("cpu").unwrap();
        assert_eq!(cfg.sac.init, WeightInit::Orthogonal);
        let text = cfg.to_toml();
        let old: String = text.lines().filter(|l| !l.starts_with("init =")).map(|l| format!("{l}\n")).collect();
        assert_eq!(old.lines().count() + 1, text.lines().count(), "one init line, in [sac]");
        let old: Config = toml::from_str(&old).unwrap();
        assert_eq!(old.sac, SacConfig { init: WeightInit::Torch, ..cfg.sac.clone() });
        let set = Config::load("cpu", None, &["sac.init=torch".into()]).unwrap();
        assert_eq!(set.sac, old.sac);
    }

    #[test]
    fn a_config_from_before_sac_head_tanh_keeps_the_tanh_it_ran_with() {
        let cfg = Config::load("cpu", None, &["sac.head_tanh=false".into()]).unwrap();
        assert!(!cfg.sac.head_tanh);
        let text = cfg.to_toml();
        let old: String = text.lines().filter(|l| !l.starts_with("head_tanh =")).map(|l| format!("{l}\n")).collect();
        assert_eq!(old.lines().count() + 1, text.lines().count(), "one head_tanh line");
        let old: Config = toml::from_str(&old).unwrap();
        assert_eq!(old.sac, SacConfig { head_tanh: true, ..cfg.sac.clone() });
    }

    #[test]
    fn rad_gets_rads_head_and_the_others_sac_aes_unless_a_config_says() {
        let head = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
            Config::load("tiny", None, &sets).unwrap().sac.head_tanh
        };
        assert!(!head(&["agent=\"rad\""]));
        assert!(head(&["agent=\"sac\""]));
        assert!(head(&["agent=\"deepmdp\""]));
        assert!(head(&[]));
        assert!(head(&["agent=\"rad\"", "sac.head_tanh=true"]));
        assert!(!head(&["agent=\"sac\"", "sac.head_tanh=false"]));
        // A run's saved config says which head it ran with, so a resume keeps it.
        let ran = Config::load("tiny", None, &["agent=\"rad\"".into(), "sac.head_tanh=true".into()]).unwrap();
        let path = std::env::temp_dir().join(format!("reswm-head-{}.toml", std::process::id()));
        std::fs::write(&path, ran.to_toml()).unwrap();
        assert!(Config::load("tiny", Some(&path), &[]).unwrap().sac.head_tanh);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn round_trips_through_toml() {
        let cfg = Config::preset("cpu").unwrap();
        let back: Config = toml::from_str(&cfg.to_toml()).unwrap();
        assert_eq!(cfg, back);
    }
}
