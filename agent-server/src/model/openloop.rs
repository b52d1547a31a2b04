//! Open-loop prediction (DreamerV3's "openl" videos): the posterior over an episode's
//! first `context` observations, then the prior alone under the transition inputs the
//! actions taken gave, each step's state decoded. Where the decoded frames stop matching
//! the truth is how far the model sees ahead. Every latent is its mean, so the same
//! episode gives the same prediction.
use tch::{Kind, Tensor};

use super::{nets, ResWm};
use crate::spec::ObsSpec;

impl ResWm {
    /// `obs`: `[T, ...]` raw observations from an episode's start; `inputs`: `[T − 1, U]`,
    /// `u_t` of the action taken at `o_t`. Returns the decoded means, `[T, ...]` in the
    /// model's units (as [`nets::preprocess`] gives them). Call under `no_grad`.
    pub fn open_loop(&self, obs: &Tensor, inputs: &Tensor, context: i64) -> Tensor {
        let steps = obs.size()[0];
        let device = obs.device();
        let x = nets::preprocess(obs, &self.spec.obs);
        // As acting starts an episode: zero state, u_{−1} = 0 and o_{−1} = o_0.
        let mut state = self.rssm.initial(1, device);
        let mut input = Tensor::zeros([1, self.input_dim], (Kind::Float, device));
        let mut prev = x.narrow(0, 0, 1);
        let mut decoded = Vec::with_capacity(steps as usize);
        for t in 0..steps {
            let prior = self.rssm.img_step(&state, &input, false);
            let now = x.narrow(0, t, 1);
            state = if t < context {
                let embed = self.odl.embed(&now, self.odl.prev_features(&prev).as_ref());
                self.rssm.obs_step(&prior, &embed, false)
            } else {
                prior
            };
            decoded.push(self.decode(&state.feat()));
            if t + 1 < steps {
                input = inputs.narrow(0, t, 1).to_kind(Kind::Float);
            }
            prev = now;
        }
        Tensor::cat(&decoded, 0)
    }
}

/// Mean squared error per step between decoded means and the truth, both `[T, ...]` in
/// the model's units (frames then differ on [0, 1]'s scale).
pub fn step_errors(decoded: &Tensor, truth: &Tensor) -> Vec<f32> {
    let d = (decoded - truth).square().flatten(1, -1).mean_dim(1, false, Kind::Float);
    crate::agent::to_vec(&d)
}

/// Decoded means back in raw units: uint8 frames `[T, H, W, C]` (undoing
/// [`nets::preprocess`]), or the vectors as they are.
pub fn to_raw(decoded: &Tensor, obs: &ObsSpec) -> Tensor {
    match obs {
        ObsSpec::Pixels { .. } => {
            ((decoded + 0.5) * 255.0).round().clamp(0.0, 255.0).to_kind(Kind::Uint8).permute([0, 2, 3, 1]).contiguous()
        }
        ObsSpec::Vector { .. } => decoded.to_kind(Kind::Float),
    }
}
