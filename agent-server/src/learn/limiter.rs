//! The train-ratio rule, in one place (as dreamerv3's `SamplesPerInsert`): the trainer
//! takes gradient steps while they are due, and a client that wants the ratio held waits
//! while the trainer is behind (`Status.trainer_behind`). The server never makes an `Act`
//! wait for training; holding the ratio is the client's choice.
//!
//! It keeps no state of its own: everything follows from the run's counters (env steps
//! ingested, gradient steps taken), which checkpoints save, so a resumed run holds the
//! same ratio.
use crate::agent::Sampling;

/// How far the trainer may fall behind, as a fraction of the replayed steps due, before
/// clients should wait: without it a client would stop at every episode end, for a
/// trainer only a step or two behind.
const SLACK: f64 = 0.1;

/// Replayed steps (batch × window length per gradient step) per ingested env step held
/// at `ratio`, counted from the end of a `prefill`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limiter {
    pub ratio: f64,
    pub prefill: u64,
    /// Replayed steps per gradient step.
    pub per_step: u64,
}

impl Limiter {
    pub fn new(sampling: &Sampling, prefill: u64) -> Self {
        Limiter { ratio: sampling.ratio, prefill, per_step: sampling.replayed }
    }

    /// Gradient steps due after `ingested` env steps: none during prefill, one as soon as
    /// it ends, then one per `per_step / ratio` env steps.
    pub fn due(&self, ingested: u64) -> u64 {
        if ingested < self.prefill {
            return 0;
        }
        ((ingested - self.prefill) as f64 * self.ratio / self.per_step as f64) as u64 + 1
    }

    /// Whether the trainer should take another gradient step now.
    pub fn may_train(&self, ingested: u64, gradient_steps: u64) -> bool {
        gradient_steps < self.due(ingested)
    }

    /// Whether the trainer is behind the ratio by more than the slack. Never before its
    /// first gradient step: until replay holds a window long enough, no step can be taken,
    /// and clients waiting for one would wait forever.
    pub fn trainer_behind(&self, ingested: u64, gradient_steps: u64) -> bool {
        if gradient_steps == 0 || ingested <= self.prefill {
            return false;
        }
        let due = (ingested - self.prefill) as f64 * self.ratio;
        ((gradient_steps * self.per_step) as f64) < (1.0 - SLACK) * due
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ratio 64 with 32 replayed steps per gradient step: one gradient step per half env step.
    fn limiter() -> Limiter {
        Limiter { ratio: 64.0, prefill: 100, per_step: 32 }
    }

    #[test]
    fn steps_are_due_from_the_end_of_prefill_at_the_ratio() {
        let l = limiter();
        assert_eq!(l.due(0), 0);
        assert_eq!(l.due(99), 0);
        assert_eq!(l.due(100), 1);
        assert_eq!(l.due(110), 21);
        assert!(!l.may_train(99, 0));
        assert!(l.may_train(100, 0));
        assert!(!l.may_train(100, 1));
        assert!(l.may_train(110, 20));
        assert!(!l.may_train(110, 21));
        // Ratio 0: one step when prefill ends, none after.
        let zero = Limiter { ratio: 0.0, ..l };
        assert_eq!((zero.due(100), zero.due(1_000_000)), (1, 1));
    }

    #[test]
    fn clients_wait_only_past_the_slack_and_never_before_the_first_step() {
        let l = limiter();
        // 1000 env steps past prefill ask for 64 000 replayed steps, 2000 gradient steps.
        assert!(!l.trainer_behind(1100, 1800), "10% behind is within the slack");
        assert!(l.trainer_behind(1100, 1799));
        assert!(!l.trainer_behind(1100, 2000));
        assert!(!l.trainer_behind(1100, 0), "no step taken yet: nobody waits");
        assert!(!l.trainer_behind(100, 5));
    }

    #[test]
    fn held_ratio_matches_the_clients_old_rule() {
        // What experiment.py computed itself before: behind while
        // train_ratio < 0.9 · target · (1 − prefill / ingested).
        let l = limiter();
        for ingested in [101u64, 150, 1000, 5000] {
            for grad in [1u64, 10, 100, 1000, 5000, 20_000] {
                let held = (grad * l.per_step) as f64 / ingested as f64;
                let old = held < 0.9 * l.ratio * (1.0 - l.prefill as f64 / ingested as f64);
                assert_eq!(l.trainer_behind(ingested, grad), old, "ingested {ingested}, gradient steps {grad}");
            }
        }
    }
}
