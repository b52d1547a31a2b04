//! Building blocks: MLP, conv encoder and decoder. Every hidden layer is
//! Linear/Conv → LayerNorm → SiLU, as in DreamerV3; LayerNorm keeps the tiny and
//! the large presets equally well conditioned.
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::spec::ObsSpec;

#[derive(Debug)]
pub struct Mlp {
    hidden: Vec<(nn::Linear, nn::LayerNorm)>,
    out: nn::Linear,
}

impl Mlp {
    pub fn new(vs: nn::Path, input: i64, units: i64, layers: i64, output: i64) -> Self {
        let mut hidden = Vec::new();
        let mut width = input;
        for i in 0..layers {
            let lin = nn::linear(&vs / format!("l{i}"), width, units, Default::default());
            let ln = nn::layer_norm(&vs / format!("n{i}"), vec![units], Default::default());
            hidden.push((lin, ln));
            width = units;
        }
        let out = nn::linear(&vs / "out", width, output, Default::default());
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

/// A convolution computed in `dtype` (weights stay float32 and are cast per call, as
/// autocast does). Activations stay in `dtype` through the LayerNorms (whose statistics
/// libtorch accumulates in float32) up to the network's output, which is float32: a cast
/// per layer would cost as much memory traffic as it saves. With bfloat16, oneDNN runs the
/// convolutions on the CPU's bf16 units (AMX / AVX512-BF16).
fn conv(x: &Tensor, c: &nn::Conv2D, dtype: Kind) -> Tensor {
    if dtype == Kind::Float {
        return x.apply(c);
    }
    let (w, b) = (c.ws.to_kind(dtype), c.bs.as_ref().map(|b| b.to_kind(dtype)));
    x.to_kind(dtype).conv2d(&w, b.as_ref(), [STRIDE; 2], [PADDING; 2], [1, 1], 1)
}

fn deconv(x: &Tensor, c: &nn::ConvTranspose2D, dtype: Kind) -> Tensor {
    if dtype == Kind::Float {
        return x.apply(c);
    }
    let (w, b) = (c.ws.to_kind(dtype), c.bs.as_ref().map(|b| b.to_kind(dtype)));
    x.to_kind(dtype)
        .conv_transpose2d(&w, b.as_ref(), [STRIDE; 2], [PADDING; 2], [0, 0], 1, [1, 1])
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
        let mut x = xs.shallow_clone();
        for (conv, ln) in &self.convs {
            x = channel_norm(self::conv(&x, conv, self.dtype), ln).silu();
        }
        x.flatten(1, -1).to_kind(Kind::Float)
    }
}

/// The encoder mirrored: a linear layer to [8·depth, H/16, W/16], then four
/// transposed convolutions back to [C, H, W]. Outputs the image mean.
#[derive(Debug)]
pub struct ConvDecoder {
    input: nn::Linear,
    deconvs: Vec<(nn::ConvTranspose2D, Option<nn::LayerNorm>)>,
    start: [i64; 3],
    dtype: Kind,
}

impl ConvDecoder {
    pub fn new(vs: nn::Path, feat: i64, height: i64, width: i64, channels: i64, depth: i64, dtype: Kind) -> Self {
        let start = [depth * 8, height / 16, width / 16];
        let input = nn::linear(&vs / "in", feat, start.iter().product(), Default::default());
        let cfg = nn::ConvTransposeConfig { stride: STRIDE, padding: PADDING, ..Default::default() };
        let mut deconvs = Vec::new();
        for i in 0..4 {
            let c_in = depth << (3 - i);
            let last = i == 3;
            let c_out = if last { channels } else { depth << (2 - i) };
            let deconv = nn::conv_transpose2d(&vs / format!("d{i}"), c_in, c_out, 4, cfg);
            let ln = (!last)
                .then(|| nn::layer_norm(&vs / format!("n{i}"), vec![c_out], Default::default()));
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
    pub fn new(vs: nn::Path, obs: &ObsSpec, depth: i64, units: i64, layers: i64, dtype: Kind) -> Self {
        match *obs {
            ObsSpec::Pixels { height, width, channels } => {
                ObsNet::Conv(ConvEncoder::new(vs, height, width, channels, depth, dtype))
            }
            ObsSpec::Vector { dim } => ObsNet::Mlp(Mlp::new(vs, dim, units, layers, units), units),
        }
    }

    pub fn out_dim(&self) -> i64 {
        match self {
            ObsNet::Conv(c) => c.out_dim,
            ObsNet::Mlp(_, units) => *units,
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
        ObsSpec::Pixels { .. } => {
            obs.to_kind(tch::Kind::Float).permute([0, 3, 1, 2]) / 255.0 - 0.5
        }
        ObsSpec::Vector { .. } => obs.to_kind(tch::Kind::Float),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// bfloat16 convolutions compute nearly what float32 ones do with the same weights,
    /// and their gradients reach the float32 weights.
    #[test]
    fn bf16_convolutions_match_float32_and_train_float32_weights() {
        let _rng = crate::torch_rng_lock();
        let build = |dtype| {
            let vs = nn::VarStore::new(Device::Cpu);
            let enc = ConvEncoder::new(&vs.root() / "e", 32, 32, 3, 8, dtype);
            let dec = ConvDecoder::new(&vs.root() / "d", enc.out_dim, 32, 32, 3, 8, dtype);
            (vs, enc, dec)
        };
        let (vs32, enc32, dec32) = build(Kind::Float);
        let (mut vs16, enc16, dec16) = build(Kind::BFloat16);
        vs16.copy(&vs32).unwrap();
        let x = Tensor::rand([4, 3, 32, 32], (Kind::Float, Device::Cpu)) - 0.5;
        let y32 = dec32.forward(&enc32.forward(&x));
        let y16 = dec16.forward(&enc16.forward(&x));
        assert_eq!(y16.kind(), Kind::Float);
        let rel = (&y16 - &y32).norm().double_value(&[]) / y32.norm().double_value(&[]);
        assert!(rel < 0.05, "relative difference {rel}");
        assert!(rel > 0.0, "bfloat16 was not used");
        y16.square().mean(Kind::Float).backward();
        for (name, w) in vs16.variables() {
            let g = w.grad();
            assert!(g.defined() && g.kind() == Kind::Float, "{name}");
            assert!(g.abs().sum(Kind::Float).double_value(&[]) > 0.0, "{name} got no gradient");
        }
    }
}
