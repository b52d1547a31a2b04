//! Control metrics of one episode's actions `a_t` (the paper's RQ2: smoother, cheaper
//! control), as `py-client/src/reswm_client/metrics.py` defines them, so that TensorBoard
//! shows for training episodes what the evaluations report.
use rustfft::num_complex::Complex;
use rustfft::FftPlanner;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Control {
    /// Mean over steps and dimensions of |a_t − a_{t−1}|.
    pub mean_abs_change: f64,
    /// `2·Σ f·|A(f)| / n` over the one-sided spectrum (f in cycles per step), averaged
    /// over dimensions: 0 for a constant, in proportion to frequency for a sinusoid.
    pub smoothness: f64,
    /// Σ_t ‖a_t‖².
    pub energy: f64,
}

/// `actions`: `[T, dim]`, row-major.
pub fn control(actions: &[f32], dim: usize) -> Control {
    let n = actions.len().checked_div(dim).unwrap_or(0);
    let energy = actions.iter().map(|&a| f64::from(a) * f64::from(a)).sum();
    if n < 2 {
        return Control { mean_abs_change: 0.0, smoothness: 0.0, energy };
    }
    let at = |t: usize, d: usize| f64::from(actions[t * dim + d]);
    let mut change = 0.0;
    for t in 1..n {
        for d in 0..dim {
            change += (at(t, d) - at(t - 1, d)).abs();
        }
    }
    let fft = FftPlanner::<f64>::new().plan_fft_forward(n);
    let mut smooth = 0.0;
    for d in 0..dim {
        let mut buf: Vec<Complex<f64>> = (0..n).map(|t| Complex::new(at(t, d), 0.0)).collect();
        fft.process(&mut buf);
        // rfft keeps bins 0..=n/2; numpy's rfftfreq gives them k / n cycles per step.
        let weighted: f64 = buf[..=n / 2].iter().enumerate().map(|(k, c)| k as f64 / n as f64 * c.norm()).sum();
        smooth += 2.0 * weighted / n as f64;
    }
    Control { mean_abs_change: change / ((n - 1) * dim) as f64, smoothness: smooth / dim as f64, energy }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_constant_is_smooth_and_an_alternation_is_not() {
        let c = control(&[0.5; 8], 2);
        assert_eq!((c.mean_abs_change, c.smoothness), (0.0, 0.0));
        assert!((c.energy - 8.0 * 0.25).abs() < 1e-12);
        // [1, -1, 1, -1]: |A| = [0, 0, 4] at f = [0, 1/4, 1/2], so 2 · (1/2 · 4) / 4 = 1.
        let c = control(&[1.0, -1.0, 1.0, -1.0], 1);
        assert_eq!(c.mean_abs_change, 2.0);
        assert!((c.smoothness - 1.0).abs() < 1e-12, "{c:?}");
        assert_eq!(c.energy, 4.0);
    }

    #[test]
    fn smoothness_grows_with_frequency_as_numpy_computes_it() {
        // numpy: 2 * (rfftfreq(n) * |rfft(sin(2π k t / n))|).sum() / n = 2 · (k/n · n/2) / n = k / n.
        let n = 64;
        for k in [1usize, 4, 9] {
            let a: Vec<f32> =
                (0..n).map(|t| (2.0 * std::f64::consts::PI * (k * t) as f64 / n as f64).sin() as f32).collect();
            let s = control(&a, 1).smoothness;
            assert!((s - k as f64 / n as f64).abs() < 1e-6, "k {k}: {s}");
        }
    }
}
