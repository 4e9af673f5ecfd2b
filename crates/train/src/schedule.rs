//! The learning rate per step: openpi's `CosineDecaySchedule`, i.e.
//! `optax.warmup_cosine_decay_schedule(init_value = lr / (warmup + 1), peak_value = lr,
//! warmup_steps, decay_steps, end_value = decay_lr)`:
//!
//! - `step < warmup`: linear from `lr / (warmup + 1)` (step 0) towards `lr`;
//! - `warmup ≤ step ≤ decay_steps`: `decay_lr + (lr − decay_lr) · ½(1 + cos(π·p))` with
//!   `p = (step − warmup) / (decay_steps − warmup)`;
//! - after `decay_steps`: `decay_lr`.
//!
//! `step` is the number of optimizer updates already applied (0 for the first update), as
//! optax counts.

use crate::config::{OptimizerConfig, ScheduleConfig};

/// A warmup + cosine-decay schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Schedule {
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warmup steps.
    pub warmup_steps: u64,
    /// End of the cosine (warmup included).
    pub decay_steps: u64,
    /// Final learning rate.
    pub decay_lr: f64,
}

impl Schedule {
    /// The schedule of a config.
    pub fn new(optimizer: &OptimizerConfig, schedule: &ScheduleConfig) -> Schedule {
        Schedule {
            lr: optimizer.lr,
            warmup_steps: schedule.warmup_steps,
            decay_steps: schedule.decay_steps,
            decay_lr: schedule.decay_lr,
        }
    }

    /// The learning rate of update number `step` (0-based).
    pub fn lr(&self, step: u64) -> f64 {
        let w = self.warmup_steps;
        if step < w {
            let init = self.lr / (w as f64 + 1.0);
            return init + (self.lr - init) * step as f64 / w as f64;
        }
        let span = self.decay_steps.saturating_sub(w);
        if span == 0 {
            return self.decay_lr;
        }
        let p = ((step - w) as f64 / span as f64).min(1.0);
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * p).cos());
        self.decay_lr + (self.lr - self.decay_lr) * cosine
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-15 + 1e-12 * b.abs()
    }

    #[test]
    fn hand_computed_values() {
        let s = Schedule {
            lr: 1e-3,
            warmup_steps: 9,
            decay_steps: 19,
            decay_lr: 1e-4,
        };
        // Warmup: init = 1e-3 / 10 = 1e-4, then + (9e-4 / 9) per step.
        assert!(close(s.lr(0), 1e-4));
        assert!(close(s.lr(1), 2e-4));
        assert!(close(s.lr(8), 9e-4));
        // Peak at the end of the warmup.
        assert!(close(s.lr(9), 1e-3));
        // Half way through the cosine (step 14 of 9..19): the mean of peak and end.
        assert!(close(s.lr(14), 5.5e-4));
        // A quarter: 1e-4 + 9e-4 · ½(1 + cos(π/4)).
        let quarter = 1e-4 + 9e-4 * 0.5 * (1.0 + std::f64::consts::FRAC_1_SQRT_2);
        let s2 = Schedule {
            warmup_steps: 0,
            decay_steps: 4,
            ..s
        };
        assert!(close(s2.lr(0), 1e-3));
        assert!(close(s2.lr(1), quarter));
        assert!(close(s2.lr(2), 5.5e-4));
        // The end and beyond.
        assert!(close(s.lr(19), 1e-4));
        assert!(close(s.lr(1000), 1e-4));
    }

    #[test]
    fn openpi_defaults() {
        let s = Schedule::new(&OptimizerConfig::default(), &ScheduleConfig::default());
        assert!(close(s.lr(0), 2.5e-5 / 1001.0));
        assert!(close(s.lr(1000), 2.5e-5));
        assert!(close(s.lr(15_500), (2.5e-5 + 2.5e-6) / 2.0));
        assert!(close(s.lr(30_000), 2.5e-6));
        // Monotone: up during the warmup, down after.
        assert!((1..1000).all(|t| s.lr(t) > s.lr(t - 1)));
        assert!((1001..30_000).step_by(97).all(|t| s.lr(t) < s.lr(t - 1)));
    }
}
