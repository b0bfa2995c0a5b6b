//! The learning-rate schedule for a fixed step budget: linear warm-up from `lr_min` to the peak,
//! then a half cosine down to `lr_min` at the last step. It is a pure function of the step, so
//! a checkpoint's schedule state is its step count.

use crate::config::ScheduleConfig;

/// Warm-up then cosine over `total_steps` steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LrSchedule {
    /// Peak learning rate, reached at the end of the warm-up.
    pub lr_max: f64,
    /// Learning rate of the first and the last step.
    pub lr_min: f64,
    /// Steps of the linear warm-up.
    pub warmup_steps: usize,
    /// The budget.
    pub total_steps: usize,
}

impl LrSchedule {
    /// The schedule of `config` with peak `lr_max` over `total_steps`.
    pub fn new(config: &ScheduleConfig, lr_max: f64, total_steps: usize) -> Self {
        Self {
            lr_max,
            lr_min: config.lr_min,
            warmup_steps: config.warmup_steps,
            total_steps,
        }
    }

    /// The learning rate of step `step` (0-based: the update that makes `step + 1` steps).
    ///
    /// Warm-up (`step < warmup_steps`): `lr_min + (lr_max - lr_min) * step / warmup_steps`.
    /// Then `lr_min + (lr_max - lr_min) * (1 + cos(pi * p)) / 2` with
    /// `p = (step - warmup) / (total - 1 - warmup)`, so the peak is at `step = warmup` and `lr_min`
    /// at the last step. A warm-up longer than the budget is cut short by it.
    pub fn lr(&self, step: usize) -> f64 {
        let span = self.lr_max - self.lr_min;
        let last = self.total_steps.saturating_sub(1);
        let warmup = self.warmup_steps.min(last);
        if step < warmup {
            return self.lr_min + span * step as f64 / warmup as f64;
        }
        let decay = last - warmup;
        let progress = if decay == 0 {
            0.0
        } else {
            (step.min(last) - warmup) as f64 / decay as f64
        };
        self.lr_min + span * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(warmup_steps: usize, total_steps: usize) -> LrSchedule {
        LrSchedule::new(
            &ScheduleConfig {
                lr_min: 1e-5,
                warmup_steps,
            },
            1e-4,
            total_steps,
        )
    }

    #[test]
    fn warms_up_linearly_then_decays_by_a_cosine_to_the_minimum_at_the_last_step() {
        let s = schedule(10, 111);
        assert_eq!(s.lr(0), 1e-5);
        assert!((s.lr(5) - 5.5e-5).abs() < 1e-15);
        assert!((s.lr(10) - 1e-4).abs() < 1e-15);
        // Halfway through the cosine: the midpoint.
        assert!((s.lr(60) - 5.5e-5).abs() < 1e-15);
        assert!((s.lr(110) - 1e-5).abs() < 1e-15);
        let lrs: Vec<f64> = (0..111).map(|k| s.lr(k)).collect();
        assert!(lrs[..=10].windows(2).all(|w| w[1] > w[0]));
        assert!(lrs[10..].windows(2).all(|w| w[1] < w[0]));
    }

    #[test]
    fn short_budgets_do_not_divide_by_zero() {
        assert_eq!(schedule(0, 1).lr(0), 1e-4);
        let s = schedule(300, 3);
        let lrs: Vec<f64> = (0..3).map(|k| s.lr(k)).collect();
        assert!(
            lrs.iter()
                .all(|lr| lr.is_finite() && (1e-5..=1e-4).contains(lr))
        );
        assert!((lrs[2] - 1e-4).abs() < 1e-15, "{lrs:?}");
    }
}
