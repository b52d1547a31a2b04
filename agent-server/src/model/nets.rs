//! Building blocks: dense layer, MLP, conv encoder and decoder. Every hidden layer is
//! Linear/Conv → LayerNorm → SiLU, as in DreamerV3; LayerNorm keeps the tiny and
//! the large presets equally well conditioned.
//!
//! Convolutions compute in the model's `conv_dtype`, dense layers in its `dense_dtype`
//! (bfloat16 or float32), from float32 weights cast per call as autocast does, so the
//! optimiser, checkpoints and gradients stay float32. With bfloat16, oneDNN runs them on
//! the CPU's AMX / AVX512-BF16 units.
//! Dense layers gain from it only when they are wide (README, Speed): at 200 units the
//! casts around the matmul cost what it saves.
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::config::ModelConfig;
use crate::spec::ObsSpec;

/// A linear layer whose matmul runs in `dtype`; float32 in, float32 out, so the
/// LayerNorms and activations around it stay float32 (faster than bfloat16 ones on CPU).
#[derive(Debug)]
pub struct Dense {
    lin: nn::Linear,
    dtype: Kind,
}

impl Dense {
    pub fn new(vs: nn::Path, input: i64, output: i64, bias: bool, dtype: Kind) -> Self {
        let cfg = nn::LinearConfig { bias, ..Default::default() };
        Dense { lin: nn::linear(vs, input, output, cfg), dtype }
    }
}

impl Module for Dense {
    fn forward(&self, xs: &Tensor) -> Tensor {
        if self.dtype == Kind::Float {
            return xs.apply(&self.lin);
        }
        let (w, b) = (self.lin.ws.to_kind(self.dtype), self.lin.bs.as_ref().map(|b| b.to_kind(self.dtype)));
        xs.to_kind(self.dtype).linear(&w, b.as_ref()).to_kind(Kind::Float)
    }
}

#[derive(Debug)]
pub struct Mlp {
    hidden: Vec<(Dense, nn::LayerNorm)>,
    out: Dense,
}

impl Mlp {
    pub fn new(vs: nn::Path, input: i64, units: i64, layers: i64, output: i64, dtype: Kind) -> Self {
        let mut hidden = Vec::new();
        let mut width = input;
        for i in 0..layers {
            let lin = Dense::new(&vs / format!("l{i}"), width, units, true, dtype);
            let ln = nn::layer_norm(&vs / format!("n{i}"), vec![units], Default::default());
            hidden.push((lin, ln));
            width = units;
        }
        let out = Dense::new(&vs / "out", width, output, true, dtype);
        Mlp { hidden, out }
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Tensor {
        let mut x = xs.shallow_clone();
        for (lin, ln) in &self.hidden {
            x = x.apply(lin).apply(ln).silu();
        }
        x.apply(&self.out)
    }
}

/// Four stride-2 convolutions (kernel 4, padding 1): each halves the sides.
#[derive(Debug)]
pub struct ConvEncoder {
    convs: Vec<(nn::Conv2D, nn::LayerNorm)>,
    pub out_dim: i64,
    dtype: Kind,
}

// Every (transposed) convolution here: kernel 4, stride 2, padding 1.
const STRIDE: i64 = 2;
const PADDING: i64 = 1;

/// A convolution computed in `dtype`. Unlike [`Dense`], activations stay in `dtype`
/// through the LayerNorms (whose statistics libtorch accumulates in float32) up to the
/// network's output, which is float32: on feature maps a cast per layer would cost as
/// much memory traffic as it saves.
fn conv(x: &Tensor, c: &nn::Conv2D, dtype: Kind) -> Tensor {
    if dtype == Kind::Float {
        return x.apply(c);
    }
    let (w, b) = (c.ws.to_kind(dtype), c.bs.as_ref().map(|b| b.to_kind(dtype)));
    x.to_kind(dtype).conv2d(&w, b.as_ref(), [STRIDE; 2], [PADDING; 2], [1, 1], 1)
}

/// The bias is added outside the transposed convolution: oneDNN computes a transposed
/// convolution's bias gradient with its slow reference kernel (README, Speed), while a
/// broadcast add's gradient is a plain sum.
fn deconv(x: &Tensor, c: &nn::ConvTranspose2D, dtype: Kind) -> Tensor {
    let y = x.to_kind(dtype).conv_transpose2d(
        &c.ws.to_kind(dtype),
        None::<&Tensor>,
        [STRIDE; 2],
        [PADDING; 2],
        [0, 0],
        1,
        [1, 1],
    );
    match &c.bs {
        Some(b) => y + b.to_kind(dtype).view([1, -1, 1, 1]),
        None => y,
    }
}

/// Channel-wise LayerNorm over NCHW, through NHWC.
fn channel_norm(x: Tensor, ln: &nn::LayerNorm) -> Tensor {
    x.permute([0, 2, 3, 1]).apply(ln).permute([0, 3, 1, 2])
}

impl ConvEncoder {
    pub fn new(vs: nn::Path, height: i64, width: i64, channels: i64, depth: i64, dtype: Kind) -> Self {
        let cfg = nn::ConvConfig { stride: STRIDE, padding: PADDING, ..Default::default() };
        let mut convs = Vec::new();
        let mut c_in = channels;
        for i in 0..4 {
            let c_out = depth << i;
            let conv = nn::conv2d(&vs / format!("c{i}"), c_in, c_out, 4, cfg);
            let ln = nn::layer_norm(&vs / format!("n{i}"), vec![c_out], Default::default());
            convs.push((conv, ln));
            c_in = c_out;
        }
        ConvEncoder { convs, out_dim: c_in * (height / 16) * (width / 16), dtype }
    }
}

impl Module for ConvEncoder {
    /// `xs`: [B, C, H, W] floats in [-0.5, 0.5] → [B, out_dim].
    fn forward(&self, xs: &Tensor) -> Tensor {
        self.maps(xs).flatten(1, -1)
    }
}

impl ConvEncoder {
    /// The last layer's feature maps, [B, C, H/16, W/16] float32 (what `forward` flattens).
    pub fn maps(&self, xs: &Tensor) -> Tensor {
        let mut x = xs.shallow_clone();
        for (conv, ln) in &self.convs {
            x = channel_norm(self::conv(&x, conv, self.dtype), ln).silu();
        }
        x.to_kind(Kind::Float)
    }
}

/// The encoder mirrored: a linear layer to [8·depth, H/16, W/16], then four
/// transposed convolutions back to [C, H, W]. Outputs the image mean.
#[derive(Debug)]
pub struct ConvDecoder {
    input: Dense,
    deconvs: Vec<(nn::ConvTranspose2D, Option<nn::LayerNorm>)>,
    start: [i64; 3],
    dtype: Kind,
}

impl ConvDecoder {
    pub fn new(vs: nn::Path, feat: i64, obs: [i64; 3], cfg: &ModelConfig) -> Self {
        let ([height, width, channels], depth, dtype) = (obs, cfg.cnn_depth, cfg.conv_dtype.kind());
        let start = [depth * 8, height / 16, width / 16];
        let input = Dense::new(&vs / "in", feat, start.iter().product(), true, cfg.dense_dtype.kind());
        let cfg = nn::ConvTransposeConfig { stride: STRIDE, padding: PADDING, ..Default::default() };
        let mut deconvs = Vec::new();
        for i in 0..4 {
            let c_in = depth << (3 - i);
            let last = i == 3;
            let c_out = if last { channels } else { depth << (2 - i) };
            let deconv = nn::conv_transpose2d(&vs / format!("d{i}"), c_in, c_out, 4, cfg);
            let ln = (!last).then(|| nn::layer_norm(&vs / format!("n{i}"), vec![c_out], Default::default()));
            deconvs.push((deconv, ln));
        }
        ConvDecoder { input, deconvs, start, dtype }
    }
}

impl Module for ConvDecoder {
    /// `feat`: [B, feat] → [B, C, H, W].
    fn forward(&self, feat: &Tensor) -> Tensor {
        let b = feat.size()[0];
        let mut x = feat.apply(&self.input).reshape([b, self.start[0], self.start[1], self.start[2]]);
        for (deconv, ln) in &self.deconvs {
            x = self::deconv(&x, deconv, self.dtype);
            if let Some(ln) = ln {
                x = channel_norm(x, ln).silu();
            }
        }
        x.to_kind(Kind::Float)
    }
}

/// The per-observation network (`f` or `f'` of the ODL): a CNN for pixels, an MLP for vectors.
#[derive(Debug)]
pub enum ObsNet {
    Conv(ConvEncoder),
    Mlp(Mlp, i64),
}

impl ObsNet {
    pub fn new(vs: nn::Path, obs: &ObsSpec, cfg: &ModelConfig) -> Self {
        match *obs {
            ObsSpec::Pixels { height, width, channels } => {
                ObsNet::Conv(ConvEncoder::new(vs, height, width, channels, cfg.cnn_depth, cfg.conv_dtype.kind()))
            }
            ObsSpec::Vector { dim } => {
                let (units, layers) = (cfg.mlp_units, cfg.mlp_layers);
                ObsNet::Mlp(Mlp::new(vs, dim, units, layers, units, cfg.dense_dtype.kind()), units)
            }
        }
    }

    pub fn out_dim(&self) -> i64 {
        match self {
            ObsNet::Conv(c) => c.out_dim,
            ObsNet::Mlp(_, units) => *units,
        }
    }

    /// The last conv layer's feature maps; `None` for vectors.
    pub fn maps(&self, xs: &Tensor) -> Option<Tensor> {
        match self {
            ObsNet::Conv(c) => Some(c.maps(xs)),
            ObsNet::Mlp(..) => None,
        }
    }
}

impl Module for ObsNet {
    fn forward(&self, xs: &Tensor) -> Tensor {
        match self {
            ObsNet::Conv(c) => c.forward(xs),
            ObsNet::Mlp(m, _) => m.forward(xs),
        }
    }
}

/// uint8 HWC frames [B, H, W, C] → float NCHW in [-0.5, 0.5]; vectors pass through.
pub fn preprocess(obs: &Tensor, spec: &ObsSpec) -> Tensor {
    match spec {
        ObsSpec::Pixels { .. } => obs.to_kind(tch::Kind::Float).permute([0, 3, 1, 2]) / 255.0 - 0.5,
        ObsSpec::Vector { .. } => obs.to_kind(tch::Kind::Float),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Config, Dtype};
    use tch::Device;

    /// bfloat16 convolutions and dense layers compute nearly what float32 ones do with
    /// the same weights, and their gradients reach the float32 weights.
    #[test]
    fn bf16_layers_match_float32_and_train_float32_weights() {
        let _rng = crate::torch_rng_lock();
        let build = |dtype: Dtype| {
            let mut cfg = Config::preset("tiny").unwrap().model;
            (cfg.cnn_depth, cfg.conv_dtype, cfg.dense_dtype) = (8, dtype, dtype);
            let vs = nn::VarStore::new(Device::Cpu);
            let enc = ConvEncoder::new(&vs.root() / "e", 32, 32, 3, 8, cfg.conv_dtype.kind());
            let dec = ConvDecoder::new(&vs.root() / "d", enc.out_dim, [32, 32, 3], &cfg);
            let head = Mlp::new(&vs.root() / "h", enc.out_dim, 64, 2, 1, cfg.dense_dtype.kind());
            (vs, enc, dec, head)
        };
        let (vs32, enc32, dec32, head32) = build(Dtype::Float32);
        let (mut vs16, enc16, dec16, head16) = build(Dtype::Bfloat16);
        vs16.copy(&vs32).unwrap();
        let x = Tensor::rand([4, 3, 32, 32], (Kind::Float, Device::Cpu)) - 0.5;
        let (e32, e16) = (enc32.forward(&x), enc16.forward(&x));
        let (y32, y16) = (dec32.forward(&e32), dec16.forward(&e16));
        let (v32, v16) = (head32.forward(&e32), head16.forward(&e16));
        for (name, a, b) in [("decoder", &y16, &y32), ("mlp", &v16, &v32)] {
            assert_eq!(a.kind(), Kind::Float, "{name}");
            let rel = (a - b).norm().double_value(&[]) / b.norm().double_value(&[]);
            assert!(rel < 0.05, "{name}: relative difference {rel}");
            assert!(rel > 0.0, "{name}: bfloat16 was not used");
        }
        (y16.square().mean(Kind::Float) + v16.square().mean(Kind::Float)).backward();
        for (name, w) in vs16.variables() {
            let g = w.grad();
            assert!(g.defined() && g.kind() == Kind::Float, "{name}");
            assert!(g.abs().sum(Kind::Float).double_value(&[]) > 0.0, "{name} got no gradient");
        }
    }
}
