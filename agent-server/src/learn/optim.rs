//! Adam with decoupled weight decay (AdamW) and global-norm gradient clipping.
//! Our own rather than tch's, because its moments must be tensors we can save
//! in a checkpoint (tch's optimisers expose no way to read them).
use tch::Tensor;

use crate::checkpoint::{Component, State};

#[derive(Debug)]
pub struct AdamW {
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: i64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub clip: f64,
}

impl AdamW {
    pub fn new(params: Vec<Tensor>, lr: f64, eps: f64, weight_decay: f64, clip: f64) -> Self {
        let zeros = |ps: &[Tensor]| ps.iter().map(|p| p.zeros_like()).collect();
        AdamW {
            m: zeros(&params),
            v: zeros(&params),
            params,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps,
            weight_decay,
            clip,
        }
    }

    /// Steps on `loss`'s gradient with respect to this optimiser's parameters alone:
    /// nothing accumulates in any `.grad`, so no other network receives this loss's gradient.
    pub fn minimize(&mut self, loss: &Tensor) -> f64 {
        let grads = Tensor::run_backward(&[loss], &self.params, false, false);
        self.apply(&grads)
    }

    /// Clips `grads` to a global norm of `clip`, then takes one step; a non-finite norm
    /// takes none. Returns the gradient norm before clipping.
    pub fn apply(&mut self, grads: &[Tensor]) -> f64 {
        tch::no_grad(|| {
            let defined: Vec<&Tensor> = grads.iter().filter(|g| g.defined()).collect();
            if defined.is_empty() {
                return 0.0;
            }
            let norm = Tensor::stack(&defined.iter().map(|g| g.square().sum(tch::Kind::Float)).collect::<Vec<_>>(), 0)
                .sum(tch::Kind::Float)
                .sqrt()
                .double_value(&[]);
            // A non-finite gradient would make every weight it touches non-finite: no step.
            if !norm.is_finite() {
                return norm;
            }
            let scale = if norm > self.clip { self.clip / (norm + 1e-6) } else { 1.0 };
            self.step += 1;
            let bc1 = 1.0 - self.beta1.powi(self.step as i32);
            let bc2 = 1.0 - self.beta2.powi(self.step as i32);
            for ((p, g), (m, v)) in self.params.iter_mut().zip(grads).zip(self.m.iter_mut().zip(self.v.iter_mut())) {
                if !g.defined() {
                    continue;
                }
                let g = g * scale;
                *m *= self.beta1;
                *m += &g * (1.0 - self.beta1);
                *v *= self.beta2;
                *v += g.square() * (1.0 - self.beta2);
                let update = (&*m / bc1) / ((&*v / bc2).sqrt() + self.eps);
                if self.weight_decay > 0.0 {
                    *p *= 1.0 - self.lr * self.weight_decay;
                }
                *p -= update * self.lr;
            }
            norm
        })
    }
}

/// Its moments and step count.
impl Component for AdamW {
    fn save(&self, state: &mut State) -> anyhow::Result<()> {
        for (kind, moments) in [("m", &self.m), ("v", &self.v)] {
            for (i, t) in moments.iter().enumerate() {
                state.tensors.insert(format!("{kind}.{i}"), t.shallow_clone());
            }
        }
        state.put("step", self.step)
    }

    /// The shapes must match this optimiser's parameters.
    fn load(&mut self, state: &State) -> anyhow::Result<()> {
        for (kind, moments) in [("m", &mut self.m), ("v", &mut self.v)] {
            for (i, t) in moments.iter_mut().enumerate() {
                let name = format!("{kind}.{i}");
                let src = state.tensor(&name)?;
                anyhow::ensure!(src.size() == t.size(), "{name}: shape {:?}, expected {:?}", src.size(), t.size());
                tch::no_grad(|| t.copy_(src));
            }
        }
        self.step = state.get("step")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn first_step_moves_each_weight_by_lr_against_its_gradient_sign() {
        // Adam's first bias-corrected step is lr · g/|g| (up to eps).
        let p = Tensor::from_slice(&[1.0f32, -2.0, 3.0]).set_requires_grad(true);
        let mut opt = AdamW::new(vec![p.shallow_clone()], 0.1, 1e-8, 0.0, 1e9);
        let loss = (&p * Tensor::from_slice(&[2.0f32, -3.0, 0.5])).sum(Kind::Float);
        opt.minimize(&loss);
        let got: Vec<f32> = p.detach().try_into().unwrap();
        let want = [0.9f32, -1.9, 2.9];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{got:?}");
        }
    }

    #[test]
    fn decoupled_decay_shrinks_weights_without_gradient_scaling() {
        let p = Tensor::ones([4], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut opt = AdamW::new(vec![p.shallow_clone()], 0.1, 1e-8, 0.5, 1e9);
        // Zero gradient: the only change is p ← p·(1 − lr·wd).
        let loss = (&p * 0.0).sum(Kind::Float);
        opt.minimize(&loss);
        let got: Vec<f32> = p.detach().try_into().unwrap();
        assert!(got.iter().all(|&x| (x - 0.95).abs() < 1e-6), "{got:?}");
    }

    #[test]
    fn a_non_finite_gradient_moves_nothing() {
        let p = Tensor::ones([2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut opt = AdamW::new(vec![p.shallow_clone()], 0.1, 1e-8, 0.5, 1.0);
        let loss = (&p * Tensor::from_slice(&[f32::INFINITY, 1.0])).sum(Kind::Float);
        assert!(!opt.minimize(&loss).is_finite());
        let got: Vec<f32> = p.detach().try_into().unwrap();
        assert_eq!((got, opt.step), (vec![1.0, 1.0], 0));
    }

    #[test]
    fn reports_the_unclipped_norm() {
        let p = Tensor::zeros([2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut opt = AdamW::new(vec![p.shallow_clone()], 0.1, 1e-8, 0.0, 1.0);
        let loss = (&p * Tensor::from_slice(&[3.0f32, 4.0])).sum(Kind::Float);
        assert!((opt.minimize(&loss) - 5.0).abs() < 1e-5);
    }
}
