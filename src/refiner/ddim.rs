//! Deterministic DDIM over the truncated scaled-linear schedule (trainer
//! `model/ddim.rs`): x0 prediction, η = 0, ᾱ of the step after the last is 1.
//! Everything acts on normalised trajectory coordinates.

use crate::config::{ddim_alpha_cumprod, ddim_timestep};
use crate::error::Error;

/// The coefficients of one update x_t → x_{t'} given x̂0, as the trainer's
/// f32 tensor ops see them (f64 square roots rounded to f32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct DdimStep {
    /// The step's timestep t.
    pub t: usize,
    sqrt_ab: f32,
    inv_sqrt_one_minus_ab: f32,
    sqrt_ab_prev: f32,
    sqrt_one_minus_ab_prev: f32,
}

impl DdimStep {
    /// Step `k` (0-based, execution order) of a `steps`-step run; an error
    /// for steps ∉ 1..=DDIM_MAX_STEPS.
    pub fn new(steps: usize, k: usize) -> Result<Self, Error> {
        let bad = Error::Steps { steps };
        let t = ddim_timestep(steps, k).ok_or(bad)?;
        let ab = ddim_alpha_cumprod(t).ok_or(bad)?;
        let ab_prev = match ddim_timestep(steps, k + 1) {
            Some(tp) => ddim_alpha_cumprod(tp).ok_or(bad)?,
            None => 1.0,
        };
        Ok(Self {
            t,
            sqrt_ab: libm::sqrt(ab) as f32,
            inv_sqrt_one_minus_ab: (1.0 / libm::sqrt(1.0 - ab)) as f32,
            sqrt_ab_prev: libm::sqrt(ab_prev) as f32,
            sqrt_one_minus_ab_prev: libm::sqrt(1.0 - ab_prev) as f32,
        })
    }

    /// ε̂ = (x_t − √ᾱ_t x̂0)/√(1−ᾱ_t), x_prev = √ᾱ_prev x̂0 + √(1−ᾱ_prev) ε̂,
    /// clamped to [−1, 1] (the trainer's `ddim_step`, in its op order).
    pub fn apply(&self, x_t: f32, x0_hat: f32) -> f32 {
        let eps = (x_t - x0_hat * self.sqrt_ab) * self.inv_sqrt_one_minus_ab;
        (x0_hat * self.sqrt_ab_prev + eps * self.sqrt_one_minus_ab_prev).clamp(-1.0, 1.0)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn perfect_prediction_steps_along_the_forward_process() {
        // If x_t = √ᾱ_t x0 + √(1−ᾱ_t) ε, a perfect x̂0 = x0 lands on
        // √ᾱ_prev x0 + √(1−ᾱ_prev) ε (computed here in f64 from the schedule).
        let (x0, eps) = (0.3f64, -0.8f64);
        for steps in 1..=5 {
            for k in 0..steps {
                let s = DdimStep::new(steps, k).unwrap();
                let ab = ddim_alpha_cumprod(s.t).unwrap();
                let ab_prev =
                    ddim_timestep(steps, k + 1).map_or(1.0, |t| ddim_alpha_cumprod(t).unwrap());
                let xt = libm::sqrt(ab) * x0 + libm::sqrt(1.0 - ab) * eps;
                let want = libm::sqrt(ab_prev) * x0 + libm::sqrt(1.0 - ab_prev) * eps;
                let got = s.apply(xt as f32, x0 as f32);
                assert!(
                    (f64::from(got) - want).abs() < 1e-5,
                    "{steps} {k}: {got} vs {want}"
                );
            }
            // The last step returns x̂0 itself (ᾱ = 1 after it).
            let last = DdimStep::new(steps, steps - 1).unwrap();
            assert_eq!(last.t, 0);
            assert_eq!(last.apply(0.9, -0.25), -0.25);
        }
        assert_eq!(DdimStep::new(0, 0), Err(Error::Steps { steps: 0 }));
        assert_eq!(DdimStep::new(6, 0), Err(Error::Steps { steps: 6 }));
        // Clamped to the normalised box.
        assert_eq!(DdimStep::new(2, 0).unwrap().apply(5.0, 3.0), 1.0);
    }
}
