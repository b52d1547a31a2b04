//! Residual-action composition: the one place where the policy's residual and the
//! previous action become the action the env sees.
//!
//! Continuous (the paper's equation): `a_t = tanh(a_{t-1} + δa_t)`, `a_{-1} = 0`.
//!
//! Discrete (our choice; the paper gives none): residual logits
//! `logits_t = κ·onehot(a_{t-1}) + δℓ_t`, `a_t ~ Categorical(logits_t)`. `κ` sets how
//! strongly the last action persists when the residual is zero; `a_{-1}` is the
//! all-zero vector, so the first step's logits are the residual alone.
//!
//! What the transition (and the reward head) is conditioned on, `u_t`:
//! - continuous residual: `δa_t` (the paper's `g(s_{t+1} | s_t, δa_t)`);
//! - discrete residual: `onehot(a_t) − onehot(a_{t−1})`, the change of action. δℓ_t would
//!   not tell the model which action was drawn; the change does, exactly as δa_t does
//!   given a_{t−1};
//! - `absolute`: `a_t` (one-hot for discrete);
//! - with `transition_prev_action`, `[u_t, a_{t−1}]`.
use tch::Tensor;

/// The largest |a_t|. float32's tanh returns exactly ±1 from |x| ≈ 9 on; an action of
/// exactly ±1 has no finite pre-image (atanh), makes log(1 − a²) infinite and lies on the
/// box's edge. Saturated actions are held 2⁻²⁰ inside it instead: a change the env cannot
/// notice, and tanh's gradient there (below 2e-6) is all but gone either way.
pub const LIMIT: f64 = 1.0 - 1.0 / 1_048_576.0;

/// `tanh(x)`, held inside (−1, 1) by [`LIMIT`]: the absolute actions' squashing.
pub fn squash(x: &Tensor) -> Tensor {
    x.tanh().clamp(-LIMIT, LIMIT)
}

/// `a_t = tanh(a_{t-1} + δa_t)`, elementwise over [B, A], held inside (−1, 1) by [`LIMIT`].
pub fn compose(prev_action: &Tensor, residual: &Tensor) -> Tensor {
    squash(&(prev_action + residual))
}

/// `κ·onehot(a_{t-1}) + δℓ_t` over [B, n]; `prev_onehot` is all zeros at episode start.
pub fn compose_logits(prev_onehot: &Tensor, residual_logits: &Tensor, kappa: f64) -> Tensor {
    prev_onehot * kappa + residual_logits
}

/// `u_t`, the transition's action input (see the module docs).
pub fn transition_input(
    action: &Tensor,
    residual: &Tensor,
    prev_action: &Tensor,
    discrete: bool,
    residual_actions: bool,
    with_prev: bool,
) -> Tensor {
    let u = match (discrete, residual_actions) {
        (false, true) => residual.shallow_clone(),
        (true, true) => action - prev_action,
        (_, false) => action.shallow_clone(),
    };
    if with_prev {
        Tensor::cat(&[&u, prev_action], -1)
    } else {
        u
    }
}

/// Width of `u_t` for an action of `action_dim`.
pub fn input_dim(action_dim: i64, with_prev: bool) -> i64 {
    if with_prev {
        2 * action_dim
    } else {
        action_dim
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn compose_is_tanh_of_the_sum() {
        let _rng = crate::torch_rng_lock();
        let prev = Tensor::from_slice(&[0.0f32, 0.5, -0.9, 0.99]).view([1, 4]);
        let res = Tensor::from_slice(&[0.0f32, 0.25, 3.0, -10.0]).view([1, 4]);
        let a = compose(&prev, &res);
        let got: Vec<f32> = a.view([-1]).try_into().unwrap();
        let want = [0.0f32, 0.75f32.tanh(), 2.1f32.tanh(), (-9.01f32).tanh()];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn saturated_actions_stay_strictly_inside_and_can_be_left() {
        let _rng = crate::torch_rng_lock();
        // Where float32's tanh gives exactly ±1, the composition holds it at ±LIMIT.
        let big = Tensor::from_slice(&[20.0f32, -20.0, 9.5]);
        assert_eq!(big.tanh().abs().max().double_value(&[]), 1.0, "float32 tanh saturates");
        let prev = Tensor::from_slice(&[1.0f32, -1.0, 0.5]);
        let a = compose(&prev, &big);
        let got: Vec<f32> = a.shallow_clone().try_into().unwrap();
        assert_eq!(got, vec![LIMIT as f32, -LIMIT as f32, LIMIT as f32]);
        assert!(a.atanh().isfinite().all().int64_value(&[]) == 1, "a saturated action has a finite pre-image");
        assert!(((-a.square() + 1.0).log()).isfinite().all().int64_value(&[]) == 1);
        // From a saturated a_{t−1}, a finite δa reaches any action: δa = atanh(a) − a_{t−1}.
        let back = compose(&a, &(Tensor::from_slice(&[0.3f32, -0.3, 0.0]).atanh() - &a));
        let back: Vec<f32> = back.try_into().unwrap();
        assert!((back[0] - 0.3).abs() < 1e-6 && (back[1] + 0.3).abs() < 1e-6 && back[2].abs() < 1e-6, "{back:?}");
        // Below |x| ≈ 7.3 (where tanh passes LIMIT) nothing changes: exactly tanh.
        let x = Tensor::from_slice(&[0.5f32, -3.0, 6.0]);
        assert!(squash(&x).equal(&x.tanh()));
    }

    #[test]
    fn zero_residual_keeps_the_sign_and_shrinks() {
        let _rng = crate::torch_rng_lock();
        // With δa = 0 the action decays towards 0 but keeps its sign: tanh(x) < x for x > 0.
        let prev = Tensor::from_slice(&[0.8f32, -0.8]).view([1, 2]);
        let a = compose(&prev, &prev.zeros_like());
        let got: Vec<f32> = a.view([-1]).try_into().unwrap();
        assert!(got[0] > 0.0 && got[0] < 0.8 && got[1] < 0.0 && got[1] > -0.8);
    }

    #[test]
    fn residual_logits_favour_the_previous_action() {
        let _rng = crate::torch_rng_lock();
        let prev = Tensor::from_slice(&[0.0f32, 1.0, 0.0]).view([1, 3]);
        let res = Tensor::zeros([1, 3], (Kind::Float, Device::Cpu));
        let logits = compose_logits(&prev, &res, 2.0);
        let got: Vec<f32> = logits.view([-1]).try_into().unwrap();
        assert_eq!(got, vec![0.0, 2.0, 0.0]);
        let start = compose_logits(&prev.zeros_like(), &res, 2.0);
        assert_eq!(start.abs().sum(Kind::Float).double_value(&[]), 0.0);
    }

    #[test]
    fn transition_inputs_per_variant() {
        let prev = Tensor::from_slice(&[0.0f32, 1.0, 0.0]).view([1, 3]);
        let action = Tensor::from_slice(&[1.0f32, 0.0, 0.0]).view([1, 3]);
        let logits = Tensor::from_slice(&[0.5f32, -0.5, 0.0]).view([1, 3]);
        let v = |t: Tensor| Vec::<f32>::try_from(t.view([-1])).unwrap();
        // Discrete residual: the change of action, not the logits.
        assert_eq!(v(transition_input(&action, &logits, &prev, true, true, false)), vec![1.0, -1.0, 0.0]);
        // Absolute: the action itself.
        assert_eq!(v(transition_input(&action, &logits, &prev, true, false, false)), vec![1.0, 0.0, 0.0]);
        // Continuous residual: δa; with the switch, a_{t-1} beside it.
        let with_prev = v(transition_input(&action, &logits, &prev, false, true, true));
        assert_eq!(with_prev, vec![0.5, -0.5, 0.0, 0.0, 1.0, 0.0]);
        assert_eq!(input_dim(3, true), 6);
    }
}
