//! Observation Difference Encoder (ODL):
//!
//! `z_t = LayerNorm(FC(f(o_t) - f'(o_{t-1})))`
//!
//! `f` and `f'` are CNNs for pixels and MLPs for vectors, with independent weights
//! unless `shared_odl_encoder` is set. At an episode's first step the caller passes
//! `o_{t-1} = o_t`. The `no-odl` variant drops the difference: `z_t = LN(FC(f(o_t)))`.
use tch::nn::{self, Module};
use tch::Tensor;

use super::nets::{Dense, ObsNet};
use crate::config::ModelConfig;
use crate::spec::ObsSpec;

#[derive(Debug)]
pub struct Odl {
    f: ObsNet,
    /// `None` when `f'` shares `f`'s weights (or when there is no difference to take).
    f_prev: Option<ObsNet>,
    difference: bool,
    fc: Dense,
    ln: nn::LayerNorm,
}

impl Odl {
    pub fn new(vs: nn::Path, obs: &ObsSpec, cfg: &ModelConfig) -> Self {
        let net = |p: nn::Path| ObsNet::new(p, obs, cfg);
        let f = net(&vs / "f");
        let difference = cfg.difference_encoder();
        let f_prev = (difference && !cfg.shared_odl_encoder).then(|| net(&vs / "f_prev"));
        let fc = Dense::new(&vs / "fc", f.out_dim(), cfg.embed, true, cfg.dense_dtype.kind());
        let ln = nn::layer_norm(&vs / "ln", vec![cfg.embed], Default::default());
        Odl { f, f_prev, difference, fc, ln }
    }

    /// `obs`, `prev_obs`: preprocessed, [B, ...] → `z`: [B, embed].
    pub fn forward(&self, obs: &Tensor, prev_obs: &Tensor) -> Tensor {
        self.embed(obs, self.prev_features(prev_obs).as_ref())
    }

    /// The feature maps the FC reads, before flattening: `f(o_t) − f'(o_{t−1})` of the
    /// last conv layers (or `f(o_t)` without the difference); `None` for vectors.
    pub fn maps(&self, obs: &Tensor, prev_obs: &Tensor) -> Option<Tensor> {
        let now = self.f.maps(obs)?;
        Some(match self.difference {
            true => now - self.f_prev.as_ref().unwrap_or(&self.f).maps(prev_obs)?,
            false => now,
        })
    }

    /// `f'(o_{t-1})`, which acting computes before `o_t` arrives; `None` without the difference.
    pub fn prev_features(&self, prev_obs: &Tensor) -> Option<Tensor> {
        self.difference.then(|| self.f_prev.as_ref().unwrap_or(&self.f).forward(prev_obs))
    }

    /// `z_t` from `o_t` and [`Odl::prev_features`] of `o_{t-1}`.
    pub fn embed(&self, obs: &Tensor, prev_features: Option<&Tensor>) -> Tensor {
        let features = match prev_features {
            Some(prev) => self.f.forward(obs) - prev,
            None => self.f.forward(obs),
        };
        features.apply(&self.fc).apply(&self.ln)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Config, Variant};
    use tch::{Device, Kind};

    fn odl(obs: &ObsSpec, shared: bool) -> (nn::VarStore, Odl) {
        odl_of(obs, shared, Variant::Full)
    }

    fn odl_of(obs: &ObsSpec, shared: bool, variant: Variant) -> (nn::VarStore, Odl) {
        let mut cfg = Config::preset("tiny").unwrap().model;
        cfg.shared_odl_encoder = shared;
        cfg.variant = variant;
        let vs = nn::VarStore::new(Device::Cpu);
        let odl = Odl::new(vs.root(), obs, &cfg);
        (vs, odl)
    }

    #[test]
    fn pixel_and_vector_shapes() {
        let _rng = crate::torch_rng_lock();
        let embed = Config::preset("tiny").unwrap().model.embed;
        let pixels = ObsSpec::Pixels { height: 64, width: 64, channels: 3 };
        let (_vs, m) = odl(&pixels, false);
        let o = Tensor::rand([5, 3, 64, 64], (Kind::Float, Device::Cpu)) - 0.5;
        assert_eq!(m.forward(&o, &o.roll([1], [0])).size(), vec![5, embed]);

        let vector = ObsSpec::Vector { dim: 7 };
        let (_vs, m) = odl(&vector, false);
        let o = Tensor::randn([3, 7], (Kind::Float, Device::Cpu));
        assert_eq!(m.forward(&o, &o).size(), vec![3, embed]);
    }

    #[test]
    fn shared_weights_make_equal_frames_cancel() {
        let _rng = crate::torch_rng_lock();
        let pixels = ObsSpec::Pixels { height: 32, width: 48, channels: 1 };
        let o = Tensor::rand([2, 1, 32, 48], (Kind::Float, Device::Cpu)) - 0.5;
        let other = Tensor::rand([2, 1, 32, 48], (Kind::Float, Device::Cpu)) - 0.5;
        // With f = f', the difference of a frame with itself is zero, so z is FC's
        // bias through LayerNorm, the same for every input frame.
        let (vs, shared) = odl(&pixels, true);
        let z1 = shared.forward(&o, &o);
        let z2 = shared.forward(&other, &other);
        assert!(z1.allclose(&z2, 1e-5, 1e-5, false));
        // f' really is f: fewer parameters than the independent encoder.
        let (vs2, independent) = odl(&pixels, false);
        assert!(vs.variables().len() < vs2.variables().len());
        let z1 = independent.forward(&o, &o);
        let z2 = independent.forward(&other, &other);
        assert!(!z1.allclose(&z2, 1e-5, 1e-5, false));
    }

    #[test]
    fn previous_frame_changes_the_embedding() {
        let _rng = crate::torch_rng_lock();
        let vector = ObsSpec::Vector { dim: 4 };
        let (_vs, m) = odl(&vector, false);
        let o = Tensor::randn([1, 4], (Kind::Float, Device::Cpu));
        let p = Tensor::randn([1, 4], (Kind::Float, Device::Cpu));
        let a = m.forward(&o, &o);
        let b = m.forward(&o, &p);
        assert!((a - b).abs().max().double_value(&[]) > 1e-4);
    }

    /// `z_t = LN(FC(f(o_t) − f'(o_{t−1})))`, checked number by number: f with o_t, f'
    /// with o_{t−1}, f minus f' (not the reverse), FC before LN. LayerNorm's own affine
    /// part is the identity at initialisation, so LN is computed by hand here.
    #[test]
    fn the_odl_is_ln_of_fc_of_f_now_minus_f_prime_before() {
        let _rng = crate::torch_rng_lock();
        let vector = ObsSpec::Vector { dim: 4 };
        let (_vs, m) = odl(&vector, false);
        let o = Tensor::randn([3, 4], (Kind::Float, Device::Cpu));
        let p = Tensor::randn([3, 4], (Kind::Float, Device::Cpu));
        let f_prev = m.f_prev.as_ref().expect("independent f'");
        let diff = m.f.forward(&o) - f_prev.forward(&p);
        let x = diff.apply(&m.fc);
        let mean = x.mean_dim(-1, true, Kind::Float);
        let var = (&x - &mean).square().mean_dim(-1, true, Kind::Float);
        let want = (&x - &mean) / (var + 1e-5).sqrt();
        let got = m.forward(&o, &p);
        assert!(got.allclose(&want, 1e-4, 1e-4, false), "{got} vs {want}");
        // Each of the other readings gives other numbers.
        let swapped = (f_prev.forward(&o) - m.f.forward(&p)).apply(&m.fc);
        let negated = (f_prev.forward(&p) - m.f.forward(&o)).apply(&m.fc);
        for wrong in [swapped, negated] {
            let z = wrong.apply(&m.ln);
            assert!(!got.allclose(&z, 1e-3, 1e-3, false));
        }
    }

    #[test]
    fn without_odl_the_previous_frame_is_ignored() {
        let _rng = crate::torch_rng_lock();
        let pixels = ObsSpec::Pixels { height: 32, width: 32, channels: 3 };
        let o = Tensor::rand([2, 3, 32, 32], (Kind::Float, Device::Cpu)) - 0.5;
        let p = Tensor::rand([2, 3, 32, 32], (Kind::Float, Device::Cpu)) - 0.5;
        let (_vs, no_odl) = odl_of(&pixels, false, Variant::NoOdl);
        assert!(no_odl.forward(&o, &o).equal(&no_odl.forward(&o, &p)));
        let (_vs, full) = odl_of(&pixels, false, Variant::Full);
        assert!(!full.forward(&o, &o).allclose(&full.forward(&o, &p), 1e-5, 1e-5, false));
    }
}
