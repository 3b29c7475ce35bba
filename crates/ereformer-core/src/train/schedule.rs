//! The one-cycle learning-rate schedule (architecture §15.6: PyTorch's `OneCycleLR`, stepped every
//! batch, with its defaults: two phases, cosine annealing, `pct_start` 0.3).

/// `OneCycleLR(max_lr, total_steps, pct_start, div_factor, final_div_factor,
/// anneal_strategy='cos', three_phase=False)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OneCycle {
    pub max_lr: f64,
    pub total_steps: u64,
    /// Fraction of the steps spent warming up (0.3).
    pub pct_start: f64,
    /// The first learning rate is `max_lr / div_factor` (25).
    pub div_factor: f64,
    /// The last is that divided again by `final_div_factor` (100).
    pub final_div_factor: f64,
}

impl OneCycle {
    /// The reference's factors for `max_lr` over `total_steps`.
    pub fn new(max_lr: f64, total_steps: u64) -> Self {
        Self {
            max_lr,
            total_steps,
            pct_start: 0.3,
            div_factor: 25.0,
            final_div_factor: 100.0,
        }
    }

    pub fn initial_lr(&self) -> f64 {
        self.max_lr / self.div_factor
    }

    pub fn min_lr(&self) -> f64 {
        self.initial_lr() / self.final_div_factor
    }

    /// The learning rate of step `step` (0-based); steps past the end keep the last value.
    pub fn lr(&self, step: u64) -> f64 {
        // PyTorch's phase ends: warm-up ends at step pct·total − 1, annealing at total − 1.
        let warm_end = self.pct_start * self.total_steps as f64 - 1.0;
        let last = self.total_steps.saturating_sub(1) as f64;
        let s = (step as f64).min(last);
        let cos = |start: f64, end: f64, pct: f64| {
            end + (start - end) / 2.0 * ((std::f64::consts::PI * pct).cos() + 1.0)
        };
        if s <= warm_end {
            let pct = if warm_end > 0.0 { s / warm_end } else { 1.0 };
            cos(self.initial_lr(), self.max_lr, pct)
        } else {
            let span = last - warm_end;
            let pct = if span > 0.0 {
                (s - warm_end) / span
            } else {
                1.0
            };
            cos(self.max_lr, self.min_lr(), pct)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_cycle_by_hand() {
        // max 1e-3 over 100 steps: start 1e-3/25 = 4e-5, peak at step 0.3·100 − 1 = 29, end at
        // step 99 at 4e-5/100 = 4e-7; half-way through the annealing (step 64) the cosine
        // is at its middle, (1e-3 + 4e-7)/2.
        let s = OneCycle::new(1e-3, 100);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(s.lr(0), 4e-5));
        assert!(close(s.lr(29), 1e-3));
        assert!(close(s.lr(99), 4e-7));
        assert!(close(s.lr(500), 4e-7));
        assert!(close(s.lr(64), (1e-3 + 4e-7) / 2.0));
        // Step 10 of the warm-up: pct 10/29, lr = 1e-3 + (4e-5 − 1e-3)/2·(cos(π·10/29) + 1).
        let expected =
            1e-3 + (4e-5 - 1e-3) / 2.0 * ((std::f64::consts::PI * 10.0 / 29.0).cos() + 1.0);
        assert!(close(s.lr(10), expected));
        assert!(s.lr(10) > s.lr(5) && s.lr(40) < s.lr(30));
    }

    #[test]
    fn tiny_runs_do_not_divide_by_zero() {
        let s = OneCycle::new(1e-3, 1);
        assert!(s.lr(0).is_finite());
        let s = OneCycle::new(1e-3, 2);
        assert!(s.lr(0).is_finite() && s.lr(1).is_finite());
    }
}
