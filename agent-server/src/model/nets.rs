//! Building blocks: MLP, conv encoder and decoder. Every hidden layer is
//! Linear/Conv → LayerNorm → SiLU, as in DreamerV3; LayerNorm keeps the tiny and
//! the large presets equally well conditioned.
use tch::nn::{self, Module};
use tch::Tensor;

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
}

/// Channel-wise LayerNorm over NCHW, through NHWC.
fn channel_norm(x: Tensor, ln: &nn::LayerNorm) -> Tensor {
    x.permute([0, 2, 3, 1]).apply(ln).permute([0, 3, 1, 2])
}

impl ConvEncoder {
    pub fn new(vs: nn::Path, height: i64, width: i64, channels: i64, depth: i64) -> Self {
        let cfg = nn::ConvConfig { stride: 2, padding: 1, ..Default::default() };
        let mut convs = Vec::new();
        let mut c_in = channels;
        for i in 0..4 {
            let c_out = depth << i;
            let conv = nn::conv2d(&vs / format!("c{i}"), c_in, c_out, 4, cfg);
            let ln = nn::layer_norm(&vs / format!("n{i}"), vec![c_out], Default::default());
            convs.push((conv, ln));
            c_in = c_out;
        }
        ConvEncoder { convs, out_dim: c_in * (height / 16) * (width / 16) }
    }
}

impl Module for ConvEncoder {
    /// `xs`: [B, C, H, W] floats in [-0.5, 0.5] → [B, out_dim].
    fn forward(&self, xs: &Tensor) -> Tensor {
        let mut x = xs.shallow_clone();
        for (conv, ln) in &self.convs {
            x = channel_norm(x.apply(conv), ln).silu();
        }
        x.flatten(1, -1)
    }
}

/// The encoder mirrored: a linear layer to [8·depth, H/16, W/16], then four
/// transposed convolutions back to [C, H, W]. Outputs the image mean.
#[derive(Debug)]
pub struct ConvDecoder {
    input: nn::Linear,
    deconvs: Vec<(nn::ConvTranspose2D, Option<nn::LayerNorm>)>,
    start: [i64; 3],
}

impl ConvDecoder {
    pub fn new(vs: nn::Path, feat: i64, height: i64, width: i64, channels: i64, depth: i64) -> Self {
        let start = [depth * 8, height / 16, width / 16];
        let input = nn::linear(&vs / "in", feat, start.iter().product(), Default::default());
        let cfg = nn::ConvTransposeConfig { stride: 2, padding: 1, ..Default::default() };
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
        ConvDecoder { input, deconvs, start }
    }
}

impl Module for ConvDecoder {
    /// `feat`: [B, feat] → [B, C, H, W].
    fn forward(&self, feat: &Tensor) -> Tensor {
        let b = feat.size()[0];
        let mut x = feat.apply(&self.input).reshape([b, self.start[0], self.start[1], self.start[2]]);
        for (deconv, ln) in &self.deconvs {
            x = x.apply(deconv);
            if let Some(ln) = ln {
                x = channel_norm(x, ln).silu();
            }
        }
        x
    }
}

/// The per-observation network (`f` or `f'` of the ODL): a CNN for pixels, an MLP for vectors.
#[derive(Debug)]
pub enum ObsNet {
    Conv(ConvEncoder),
    Mlp(Mlp, i64),
}

impl ObsNet {
    pub fn new(vs: nn::Path, obs: &ObsSpec, depth: i64, units: i64, layers: i64) -> Self {
        match *obs {
            ObsSpec::Pixels { height, width, channels } => {
                ObsNet::Conv(ConvEncoder::new(vs, height, width, channels, depth))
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
