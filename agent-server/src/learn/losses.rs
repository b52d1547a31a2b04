//! Every loss term of ResWM, in one place.
//!
//! World model (per replayed window, averaged over batch and time):
//!   recon   = ½‖dec(s_t) − o_t‖²            (unit-variance Gaussian, summed over pixels)
//!   reward  = ½(r(s_t, u_t) − r_t)²          (steps that have an action)
//!   cont    = BCE(c(s_t), cont_t)
//!   kl      = β_dyn·max(F, KL[sg(q) ‖ p]) + β_rep·max(F, KL[q ‖ sg(p)])   (KL balancing, free nats F)
use std::collections::BTreeMap;

use tch::nn::Module;
use tch::{Kind, Reduction, Tensor};

use super::replay::Batch;
use crate::config::TrainConfig;
use crate::model::nets::preprocess;
use crate::model::rssm::State;
use crate::model::ResWm;

/// KL(N(m1, s1) ‖ N(m2, s2)) of diagonal Gaussians, summed over the last dim.
pub fn gaussian_kl(m1: &Tensor, s1: &Tensor, m2: &Tensor, s2: &Tensor) -> Tensor {
    let var_ratio = (s1 / s2).square();
    let t = ((m1 - m2) / s2).square();
    ((&var_ratio + t - 1.0 - var_ratio.log()) * 0.5).sum_dim_intlist(-1, false, Kind::Float)
}

/// Posterior and prior states over a window, stacked to [B, L, ...].
pub struct Rollout {
    pub post: State,
    pub prior: State,
}

fn stack(states: &[State], f: impl Fn(&State) -> &Tensor) -> Tensor {
    Tensor::stack(&states.iter().map(f).collect::<Vec<_>>(), 1)
}

/// Runs the ODL and the RSSM posterior over a replayed window, starting from the
/// zero state (as acting does at an episode's first step).
pub fn observe(m: &ResWm, batch: &Batch) -> Rollout {
    let size = batch.obs.size();
    let (b, l) = (size[0], size[1]);
    let flat = |t: &Tensor| {
        let mut s = vec![b * l];
        s.extend_from_slice(&t.size()[2..]);
        preprocess(&t.reshape(s.as_slice()), &m.spec.obs)
    };
    let embed = m.odl.forward(&flat(&batch.obs), &flat(&batch.prev_obs)).view([b, l, -1]);
    let mut state = m.rssm.initial(b, batch.obs.device());
    let (mut posts, mut priors) = (Vec::new(), Vec::new());
    for t in 0..l {
        let prior = m.rssm.img_step(&state, &batch.prev_input.select(1, t), true);
        let post = m.rssm.obs_step(&prior, &embed.select(1, t), true);
        state = post.shallow();
        priors.push(prior);
        posts.push(post);
    }
    let stack_all = |v: &[State]| State {
        deter: stack(v, |s| &s.deter),
        stoch: stack(v, |s| &s.stoch),
        mean: stack(v, |s| &s.mean),
        std: stack(v, |s| &s.std),
    };
    Rollout { post: stack_all(&posts), prior: stack_all(&priors) }
}

/// The world model's loss and its terms (as plain numbers, for status).
pub fn world_model_loss(m: &ResWm, batch: &Batch, cfg: &TrainConfig) -> (Tensor, Rollout, BTreeMap<String, f64>) {
    let roll = observe(m, batch);
    let feat = roll.post.feat(); // [B, L, F]
    let size = feat.size();
    let (b, l) = (size[0], size[1]);
    let flat_feat = feat.view([b * l, -1]);

    let target = {
        let mut s = vec![b * l];
        s.extend_from_slice(&batch.obs.size()[2..]);
        preprocess(&batch.obs.reshape(s.as_slice()), &m.spec.obs)
    };
    let recon = (m.decode(&flat_feat) - &target).square().flatten(1, -1).sum_dim_intlist(-1, false, Kind::Float) * 0.5;
    let recon = recon.mean(Kind::Float);

    let valid = &batch.valid;
    let reward_pred = m.reward.forward(&Tensor::cat(&[&feat, &batch.input], -1)).squeeze_dim(-1);
    let reward = (((reward_pred - &batch.reward).square() * 0.5) * valid).sum(Kind::Float)
        / valid.sum(Kind::Float).clamp_min(1.0);

    let cont_logit = m.cont.forward(&feat).squeeze_dim(-1);
    let cont = cont_logit.binary_cross_entropy_with_logits::<Tensor>(&batch.cont, None, None, Reduction::Mean);

    let (post, prior) = (&roll.post, &roll.prior);
    let kl_dyn = gaussian_kl(&post.mean.detach(), &post.std.detach(), &prior.mean, &prior.std);
    let kl_rep = gaussian_kl(&post.mean, &post.std, &prior.mean.detach(), &prior.std.detach());
    let kl_value = kl_dyn.mean(Kind::Float).double_value(&[]);
    let kl = kl_dyn.clamp_min(cfg.free_nats).mean(Kind::Float) * cfg.kl_dyn_scale
        + kl_rep.clamp_min(cfg.free_nats).mean(Kind::Float) * cfg.kl_rep_scale;

    let total = &recon + &reward + &cont + &kl;
    let mut terms = BTreeMap::new();
    terms.insert("wm/recon".into(), recon.double_value(&[]));
    terms.insert("wm/reward".into(), reward.double_value(&[]));
    terms.insert("wm/cont".into(), cont.double_value(&[]));
    terms.insert("wm/kl".into(), kl_value);
    terms.insert("wm/total".into(), total.double_value(&[]));
    (total, roll, terms)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn gaussian_kl_matches_the_closed_form() {
        // KL(N(μ, s²) ‖ N(0, σ²)) = log(σ/s) + (s² + μ²)/(2σ²) − ½, per dimension.
        let (mu, s, sigma) = ([0.3f32, -1.2], [0.5f32, 2.0], 0.7f32);
        let want: f32 = mu
            .iter()
            .zip(s)
            .map(|(m, s)| (sigma / s).ln() + (s * s + m * m) / (2.0 * sigma * sigma) - 0.5)
            .sum();
        let m1 = Tensor::from_slice(&mu);
        let s1 = Tensor::from_slice(&s);
        let m2 = Tensor::zeros([2], (Kind::Float, Device::Cpu));
        let s2 = Tensor::full([2], sigma as f64, (Kind::Float, Device::Cpu));
        let got = gaussian_kl(&m1, &s1, &m2, &s2).double_value(&[]) as f32;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        assert!(gaussian_kl(&m1, &s1, &m1, &s1).double_value(&[]).abs() < 1e-7);
    }
}
