//! The plug-in agents' networks, as SAC-AE and RAD build them: a conv encoder of a frame
//! stack (stride 2, then stride 1, 3x3 kernels, ReLU) with an FC → LayerNorm → tanh head;
//! twin Q networks and a Gaussian actor, MLPs with ReLU. (RAD's code drops the head's
//! tanh: `sac.head_tanh = false`.) The ResWM parts, each a switch
//! (`SacParts`):
//! - the ODL encoder: the head takes `f(o_t) − f'(o_{t−1})` of two conv stacks (or of one,
//!   f' = f, with `odl_shared`), so it is `LN(FC(f(o_t) − f'(o_{t−1})))`, the paper's ODL,
//!   then the head's tanh where the plain encoder has one;
//! - `a_{t−1}` as an input of actor and critic;
//! - the latent model: a transition `z_{t+1} ≈ T(z_t, u_t)` and a reward head `R(z_t, u_t)`
//!   on the encoder's features (DeepMDP's losses; `u_t` is δa_t with residual actions).
//!
//! The actor shares the critic's conv layers but has its own head, and sees their output
//! detached (SAC-AE: the encoder learns through the critic alone). Weights start as
//! `sac.init` says (SAC-AE's orthogonal init by default).
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::config::{SacConfig, SacParts, WeightInit};

/// A linear layer, its weights started as `cfg.init` says.
fn linear(vs: nn::Path, input: i64, output: i64, cfg: &SacConfig) -> nn::Linear {
    let c = match cfg.init {
        WeightInit::Orthogonal => nn::LinearConfig {
            ws_init: nn::Init::Orthogonal { gain: 1.0 },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        },
        WeightInit::Torch => Default::default(),
    };
    nn::linear(vs, input, output, c)
}

/// A 3x3 convolution; with the orthogonal init, delta-orthogonal (Xiao et al. 2018, as
/// SAC-AE starts its convolutions): only the centre tap is non-zero, an orthogonal
/// [out, in] matrix times ReLU's gain, so each layer starts as an orthogonal 1x1 map.
fn conv3x3(vs: nn::Path, input: i64, output: i64, stride: i64, cfg: &SacConfig) -> nn::Conv2D {
    let mut c = nn::ConvConfig { stride, ..Default::default() };
    if cfg.init == WeightInit::Torch {
        return nn::conv2d(vs, input, output, 3, c);
    }
    (c.ws_init, c.bs_init) = (nn::Init::Const(0.0), nn::Init::Const(0.0));
    let conv = nn::conv2d(vs, input, output, 3, c);
    let centre = nn::init::init(nn::Init::Orthogonal { gain: 2f64.sqrt() }, &[output, input], conv.ws.device());
    tch::no_grad(|| conv.ws.narrow(2, 1, 1).narrow(3, 1, 1).copy_(&centre.view([output, input, 1, 1])));
    conv
}

#[derive(Debug)]
pub struct Convs {
    layers: Vec<nn::Conv2D>,
    /// What the convolutions compute in (`model.conv_dtype`); weights stay float32.
    dtype: Kind,
}

impl Convs {
    fn new(vs: nn::Path, channels: i64, cfg: &SacConfig, dtype: Kind) -> Self {
        let layers = (0..cfg.conv_layers)
            .map(|i| {
                let input = if i == 0 { channels } else { cfg.filters };
                conv3x3(&vs / format!("c{i}"), input, cfg.filters, if i == 0 { 2 } else { 1 }, cfg)
            })
            .collect();
        Convs { layers, dtype }
    }

    /// [B, C, S, S] in [0, 1] → the last layer's feature maps, [B, filters, s, s] float32.
    /// Input and weights go in channels-last: NCHW frame stacks cost oneDNN a reorder on
    /// every pass (README, Speed).
    fn maps(&self, x: &Tensor) -> Tensor {
        let mut x = channels_last(&x.to_kind(self.dtype));
        for (i, c) in self.layers.iter().enumerate() {
            let stride = if i == 0 { 2 } else { 1 };
            let (w, b) = (channels_last(&c.ws.to_kind(self.dtype)), c.bs.as_ref().map(|b| b.to_kind(self.dtype)));
            x = x.conv2d(&w, b.as_ref(), [stride; 2], [0; 2], [1; 2], 1).relu();
        }
        x.to_kind(Kind::Float)
    }
}

/// `x` [N, C, H, W] with channels-last strides: the same values, laid out as oneDNN's
/// convolutions want them. A copy unless it has them.
fn channels_last(x: &Tensor) -> Tensor {
    x.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// Side of the conv stack's output for an input of side `side`.
pub fn conv_side(side: i64, layers: i64) -> i64 {
    (1..layers).fold((side - 3) / 2 + 1, |s, _| s - 2)
}

/// The conv features an encoder head takes: `f(o_t)`, or `f(o_t) − f'(o_{t−1})` (ODL).
#[derive(Debug)]
pub struct Encoder {
    f: Convs,
    prev: Prev,
}

/// What the encoder subtracts from `f(o_t)`.
#[derive(Debug)]
enum Prev {
    Nothing,
    /// `f(o_{t−1})`: f' is f.
    Shared,
    /// `f'(o_{t−1})` of a conv stack of its own.
    Own(Convs),
}

impl Encoder {
    fn new(vs: nn::Path, channels: i64, cfg: &SacConfig, parts: &SacParts, dtype: Kind) -> Self {
        let convs = |name| Convs::new(&vs / name, channels, cfg, dtype);
        // f first: a seed starts f and f' as it did before f' could be f.
        let f = convs("f");
        let prev = match (parts.odl, parts.odl_shared) {
            (false, _) => Prev::Nothing,
            (true, true) => Prev::Shared,
            (true, false) => Prev::Own(convs("f_prev")),
        };
        Encoder { f, prev }
    }

    /// The maps the head reads, before flattening: `f(o_t) − f'(o_{t−1})`, or `f(o_t)`.
    pub fn maps(&self, obs: &Tensor, prev: &Tensor) -> Tensor {
        match &self.prev {
            Prev::Nothing => self.f.maps(obs),
            Prev::Shared => self.f.maps(obs) - self.f.maps(prev),
            Prev::Own(f_prev) => self.f.maps(obs) - f_prev.maps(prev),
        }
    }

    /// `obs`, `prev`: stacks [B, C·k, S, S] in [0, 1].
    pub fn features(&self, obs: &Tensor, prev: &Tensor) -> Tensor {
        self.maps(obs, prev).flatten(1, -1)
    }
}

/// FC → LayerNorm → tanh (SAC-AE), or FC → LayerNorm (RAD's code; `sac.head_tanh`).
#[derive(Debug)]
pub struct Head {
    fc: nn::Linear,
    ln: nn::LayerNorm,
    tanh: bool,
}

impl Head {
    fn new(vs: nn::Path, input: i64, cfg: &SacConfig) -> Self {
        Head {
            fc: linear(&vs / "fc", input, cfg.feature_dim, cfg),
            ln: nn::layer_norm(&vs / "ln", vec![cfg.feature_dim], Default::default()),
            tanh: cfg.head_tanh,
        }
    }
}

impl Module for Head {
    fn forward(&self, xs: &Tensor) -> Tensor {
        let h = xs.apply(&self.fc).apply(&self.ln);
        if self.tanh {
            h.tanh()
        } else {
            h
        }
    }
}

/// Linear → ReLU layers, then a linear output.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
    out: nn::Linear,
}

impl Mlp {
    fn new(vs: nn::Path, input: i64, cfg: &SacConfig, output: i64) -> Self {
        let layers = (0..cfg.hidden_layers)
            .map(|i| linear(&vs / format!("l{i}"), if i == 0 { input } else { cfg.hidden }, cfg.hidden, cfg))
            .collect();
        Mlp { layers, out: linear(&vs / "out", cfg.hidden, output, cfg) }
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Tensor {
        let mut x = xs.shallow_clone();
        for l in &self.layers {
            x = x.apply(l).relu();
        }
        x.apply(&self.out)
    }
}

/// An encoder with its head and twin Qs: the critic, and (under `target/`) its slow copy.
#[derive(Debug)]
pub struct Critic {
    pub encoder: Encoder,
    pub head: Head,
    q1: Mlp,
    q2: Mlp,
}

impl Critic {
    fn new(
        vs: nn::Path,
        channels: i64,
        conv_out: i64,
        q_in: i64,
        cfg: &SacConfig,
        parts: &SacParts,
        dtype: Kind,
    ) -> Self {
        Critic {
            encoder: Encoder::new(&vs / "enc", channels, cfg, parts, dtype),
            head: Head::new(&vs / "enc" / "head", conv_out, cfg),
            q1: Mlp::new(&vs / "q1", q_in, cfg, 1),
            q2: Mlp::new(&vs / "q2", q_in, cfg, 1),
        }
    }

    /// Both Qs of features `z` and action input `a` ([a_t] or [a_t, a_{t−1}]): [B] each.
    pub fn q(&self, z: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        let x = Tensor::cat(&[z, a], -1);
        (self.q1.forward(&x).squeeze_dim(-1), self.q2.forward(&x).squeeze_dim(-1))
    }
}

/// The actor: its own head over the critic's conv features, then mean and log-std of
/// the Gaussian whose sample is squashed by tanh (after `a_{t−1}` is added, with residual
/// actions).
#[derive(Debug)]
pub struct Actor {
    pub head: Head,
    mlp: Mlp,
    log_std_min: f64,
    log_std_max: f64,
}

impl Actor {
    /// Mean and std over the pre-tanh value (δa, or u with a_t = tanh(u)).
    pub fn forward(&self, conv_features: &Tensor, prev_action: Option<&Tensor>) -> (Tensor, Tensor) {
        let z = self.head.forward(conv_features);
        let x = match prev_action {
            Some(p) => Tensor::cat(&[&z, p], -1),
            None => z,
        };
        let out = self.mlp.forward(&x).chunk(2, -1);
        let (lo, hi) = (self.log_std_min, self.log_std_max);
        // SAC-AE's bounded log-std: tanh, rescaled into [lo, hi].
        let log_std = (out[1].tanh() + 1.0) * (0.5 * (hi - lo)) + lo;
        (out[0].shallow_clone(), log_std.exp())
    }
}

/// DeepMDP's latent transition and reward heads.
#[derive(Debug)]
pub struct LatentModel {
    pub transition: Mlp,
    pub reward: Mlp,
}

/// Every network of a plug-in agent, in one VarStore: `critic/`, `target/` (the slow
/// critic), `actor/`, `latent/` and the temperature `log_alpha`.
#[derive(Debug)]
pub struct SacNets {
    pub critic: Critic,
    pub target: Critic,
    pub actor: Actor,
    pub latent: Option<LatentModel>,
    pub log_alpha: Tensor,
    pub parts: SacParts,
    pub action_dim: i64,
}

impl SacNets {
    /// For frames of `channels` channels, `frame_stack` of them stacked, `cfg.crop` square.
    /// `dtype`: what the convolutions compute in.
    pub fn new(
        vs: &nn::VarStore,
        channels: i64,
        action_dim: i64,
        cfg: &SacConfig,
        parts: SacParts,
        dtype: Kind,
    ) -> Self {
        let root = vs.root();
        let c = channels * cfg.frame_stack as i64;
        let side = conv_side(cfg.crop, cfg.conv_layers);
        let conv_out = cfg.filters * side * side;
        let a_in = if parts.prev_action_input { 2 * action_dim } else { action_dim };
        let q_in = cfg.feature_dim + a_in;
        let actor_in = cfg.feature_dim + if parts.prev_action_input { action_dim } else { 0 };
        let critic = Critic::new(&root / "critic", c, conv_out, q_in, cfg, &parts, dtype);
        let target = Critic::new(&root / "target", c, conv_out, q_in, cfg, &parts, dtype);
        let actor = Actor {
            head: Head::new(&root / "actor" / "head", conv_out, cfg),
            mlp: Mlp::new(&root / "actor" / "mlp", actor_in, cfg, 2 * action_dim),
            log_std_min: cfg.log_std_min,
            log_std_max: cfg.log_std_max,
        };
        let latent = parts.latent_model.then(|| LatentModel {
            transition: Mlp::new(&root / "latent" / "transition", cfg.feature_dim + action_dim, cfg, cfg.feature_dim),
            reward: Mlp::new(&root / "latent" / "reward", cfg.feature_dim + action_dim, cfg, 1),
        });
        let log_alpha = root.var("log_alpha", &[], nn::Init::Const(cfg.init_temperature.ln()));
        let nets = SacNets { critic, target, actor, latent, log_alpha, parts, action_dim };
        // The slow critic starts as the critic.
        soft_update(vs, 1.0, 1.0);
        nets
    }
}

/// `target ← (1 − τ)·target + τ·critic`: `encoder_tau` for the encoder, `q_tau` for the Qs.
pub fn soft_update(vs: &nn::VarStore, q_tau: f64, encoder_tau: f64) {
    let vars = vs.variables();
    tch::no_grad(|| {
        for (name, t) in &vars {
            let Some(rest) = name.strip_prefix("target.") else { continue };
            let src = &vars[&format!("critic.{rest}")];
            let tau = if rest.starts_with("enc.") { encoder_tau } else { q_tau };
            let mut t = t.shallow_clone();
            t.copy_(&(&t * (1.0 - tau) + src * tau));
        }
    });
}

/// Which parameters each optimiser steps: the critic's (with the latent model, whose
/// losses train the encoder beside the critic's), the actor's, and the temperature.
pub fn params(vs: &nn::VarStore, group: &str) -> Vec<Tensor> {
    let mut vars: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter(|(name, _)| match group {
            "critic" => name.starts_with("critic.") || name.starts_with("latent."),
            "actor" => name.starts_with("actor."),
            "alpha" => name == "log_alpha",
            _ => false,
        })
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars.into_iter().map(|(_, t)| t).collect()
}

/// A frame stack's uint8 [B, S, S, C·k] as the encoder's [B, C·k, S, S] in [0, 1].
pub fn preprocess(stack: &Tensor) -> Tensor {
    stack.to_kind(Kind::Float).permute([0, 3, 1, 2]) / 255.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use tch::Device;

    #[test]
    fn conv_side_matches_the_layers() {
        let _rng = crate::torch_rng_lock();
        let cfg = SacConfig { filters: 4, ..Default::default() };
        let vs = nn::VarStore::new(Device::Cpu);
        let convs = Convs::new(vs.root(), 9, &cfg, Kind::Float);
        for side in [64, 84, 20] {
            let out = convs.maps(&Tensor::zeros([2, 9, side, side], (Kind::Float, Device::Cpu)));
            let s = conv_side(side, cfg.conv_layers);
            assert_eq!(out.size(), vec![2, 4, s, s], "side {side}");
        }
        assert_eq!(conv_side(84, 4), 35);
    }

    #[test]
    fn the_odl_subtracts_f_prime_of_the_previous_stack_and_the_shared_one_is_one_stack() {
        let _rng = crate::torch_rng_lock();
        let mut cfg = Config::preset("tiny").unwrap();
        cfg.sac.filters = 4;
        let (obs, prev) = (
            Tensor::rand([2, 9, 20, 20], (Kind::Float, Device::Cpu)),
            Tensor::rand([2, 9, 20, 20], (Kind::Float, Device::Cpu)),
        );
        let max = |t: &Tensor| t.abs().max().double_value(&[]);
        let mut encoder = |odl, shared| {
            cfg.sac.odl = Some(odl);
            cfg.model.shared_odl_encoder = shared;
            let vs = nn::VarStore::new(Device::Cpu);
            let e = Encoder::new(vs.root(), 9, &cfg.sac, &cfg.sac_parts(), Kind::Float);
            let mut names: Vec<String> = vs.variables().into_keys().collect();
            names.sort();
            (e, names, vs)
        };
        let (plain, plain_vars, _vs) = encoder(false, true);
        assert_eq!(max(&(plain.maps(&obs, &prev) - plain.f.maps(&obs))), 0.0, "plain: f(o_t) alone");
        let (shared, shared_vars, _vs) = encoder(true, true);
        assert_eq!(shared_vars, plain_vars, "f' = f: no second stack");
        assert_eq!(max(&shared.maps(&obs, &obs)), 0.0, "f(o) − f(o)");
        let d = shared.maps(&obs, &prev) - (shared.f.maps(&obs) - shared.f.maps(&prev));
        assert_eq!(max(&d), 0.0);
        let (own, own_vars, _vs) = encoder(true, false);
        assert_eq!(own_vars.len(), 2 * plain_vars.len(), "f and f' each a stack");
        let Prev::Own(f_prev) = &own.prev else { panic!("{:?}", own.prev) };
        assert!(max(&own.maps(&obs, &obs)) > 1e-3, "f and f' start apart");
        let d = own.maps(&obs, &prev) - (own.f.maps(&obs) - f_prev.maps(&prev));
        assert_eq!(max(&d), 0.0, "f(o_t) − f'(o_{{t−1}}), in that order");
        assert_eq!(max(&(own.features(&obs, &prev) - own.maps(&obs, &prev).flatten(1, -1))), 0.0);
    }

    #[test]
    fn the_orthogonal_init_is_sac_aes_and_torch_keeps_libtorchs() {
        let _rng = crate::torch_rng_lock();
        let init = |init| {
            let cfg = SacConfig { filters: 8, hidden: 16, feature_dim: 6, init, ..Default::default() };
            let vs = nn::VarStore::new(Device::Cpu);
            let _nets = SacNets::new(&vs, 3, 2, &cfg, Config::preset("tiny").unwrap().sac_parts(), Kind::Float);
            vs.variables()
        };
        let close = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]) < 1e-5;
        let vars = init(WeightInit::Orthogonal);
        // The first conv: [8, 9, 3, 3]; its centre [8, 9] has orthogonal rows of norm √2.
        let w = &vars["critic.enc.f.c0.weight"];
        let centre = w.select(3, 1).select(2, 1);
        assert!(close(&centre.mm(&centre.tr()), &(Tensor::eye(8, (Kind::Float, Device::Cpu)) * 2.0)));
        let rest = w.copy();
        let _ = rest.narrow(2, 1, 1).narrow(3, 1, 1).fill_(0.0);
        assert_eq!(rest.abs().max().double_value(&[]), 0.0, "off-centre taps");
        let w = &vars["critic.enc.f.c1.weight"].select(3, 1).select(2, 1);
        assert!(close(&w.tr().mm(w), &(Tensor::eye(8, (Kind::Float, Device::Cpu)) * 2.0)));
        // Linear weights: orthonormal rows or columns, whichever are fewer.
        for (name, rows_fewer) in [("critic.q1.l0.weight", false), ("actor.mlp.out.weight", true)] {
            let w = &vars[name];
            let g = if rows_fewer { w.mm(&w.tr()) } else { w.tr().mm(w) };
            assert!(close(&g, &Tensor::eye(g.size()[0], (Kind::Float, Device::Cpu))), "{name}");
        }
        for (name, t) in &vars {
            if name.ends_with(".bias") {
                assert_eq!(t.abs().max().double_value(&[]), 0.0, "{name}");
            }
        }
        assert_eq!(vars["critic.enc.head.ln.weight"].min().double_value(&[]), 1.0, "LayerNorm gains stay 1");

        let vars = init(WeightInit::Torch);
        let w = &vars["critic.enc.f.c0.weight"];
        assert!(w.select(3, 0).abs().min().double_value(&[]) > 0.0, "libtorch's init fills every tap");
        assert!(vars["critic.q1.l0.bias"].abs().max().double_value(&[]) > 0.0);
    }

    #[test]
    fn the_head_ends_in_tanh_only_where_asked() {
        let _rng = crate::torch_rng_lock();
        let x = Tensor::randn([64, 30], (Kind::Float, Device::Cpu));
        let head = |tanh| {
            let cfg = SacConfig { feature_dim: 12, head_tanh: tanh, ..Default::default() };
            let vs = nn::VarStore::new(Device::Cpu);
            tch::manual_seed(3);
            let h = Head::new(vs.root(), 30, &cfg);
            let ln = x.apply(&h.fc).apply(&h.ln);
            (h.forward(&x), ln, vs)
        };
        let max = |t: &Tensor| t.abs().max().double_value(&[]);
        let (rad, ln, _vs) = head(false);
        assert_eq!(max(&(&rad - &ln)), 0.0, "RAD's head: LayerNorm's output as it is");
        assert!(max(&rad) > 1.5, "LayerNorm's output leaves [-1, 1]: {}", max(&rad));
        let (sac_ae, ln_too, _vs) = head(true);
        assert_eq!(max(&(&ln_too - &ln)), 0.0, "the same weights");
        assert!(max(&(sac_ae - ln.tanh())) < 1e-6, "SAC-AE's head: tanh of it");
    }

    #[test]
    fn the_target_starts_as_the_critic_and_moves_by_tau() {
        let _rng = crate::torch_rng_lock();
        let mut cfg = Config::preset("tiny").unwrap();
        cfg.agent = crate::config::AgentKind::Sac;
        let vs = nn::VarStore::new(Device::Cpu);
        let _nets = SacNets::new(&vs, 3, 2, &cfg.sac, cfg.sac_parts(), Kind::Float);
        let vars = vs.variables();
        let (enc, q) = ("enc.head.fc.weight", "q1.out.weight");
        for name in [enc, q] {
            let d = (&vars[&format!("target.{name}")] - &vars[&format!("critic.{name}")]).abs().max().double_value(&[]);
            assert_eq!(d, 0.0, "{name}");
        }
        tch::no_grad(|| {
            for name in [enc, q] {
                let mut t = vars[&format!("critic.{name}")].shallow_clone();
                let _ = t.fill_(1.0);
                let _ = vars[&format!("target.{name}")].shallow_clone().fill_(0.0);
            }
        });
        soft_update(&vs, 0.1, 0.5);
        let mean = |n: &str| vars[&format!("target.{n}")].mean(Kind::Float).double_value(&[]);
        assert!((mean(q) - 0.1).abs() < 1e-6 && (mean(enc) - 0.5).abs() < 1e-6);
    }
}
