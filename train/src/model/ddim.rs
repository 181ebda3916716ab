//! DDIM utilities over the truncated scaled-linear schedule of `config`
//! (1000 steps, betas = linspace(√0.00085, √0.012, 1000)², diffusers'
//! `scaled_linear`; x0 prediction; ᾱ of "t = −1" is 1, diffusers'
//! `set_alpha_to_one`). Everything acts on normalised trajectories.

use candle_core::{Result, Tensor};
use diffrefiner::config::{ddim_alpha_cumprod, ddim_timestep, DDIM_TRUNC_STEPS};

/// ᾱ_t as f64 (`config::ddim_alpha_cumprod`), an error for t out of range.
pub fn alpha_bar(t: usize) -> Result<f64> {
    ddim_alpha_cumprod(t)
        .ok_or_else(|| candle_core::Error::Msg(format!("timestep {t} out of range")))
}

/// The timesteps of a `steps`-step refinement, in execution order.
pub fn schedule(steps: usize) -> Result<Vec<usize>> {
    if steps == 0 {
        candle_core::bail!("unsupported DDIM steps 0");
    }
    (0..steps)
        .map(|k| {
            ddim_timestep(steps, k)
                .ok_or_else(|| candle_core::Error::Msg(format!("unsupported DDIM steps {steps}")))
        })
        .collect()
}

/// Forward diffusion q(x_t | x0) = √ᾱ_t x0 + √(1−ᾱ_t) ε, clamped to [−1, 1];
/// `x0`, `noise` [B, ...], one `t` per batch element.
pub fn q_sample(x0: &Tensor, noise: &Tensor, ts: &[usize]) -> Result<Tensor> {
    let b = x0.dim(0)?;
    if ts.len() != b {
        candle_core::bail!("{} timesteps for batch {b}", ts.len());
    }
    let mut a = Vec::with_capacity(b);
    let mut s = Vec::with_capacity(b);
    for &t in ts {
        if t >= DDIM_TRUNC_STEPS {
            candle_core::bail!("training timestep {t} outside the truncated schedule");
        }
        let ab = alpha_bar(t)?;
        a.push(ab.sqrt() as f32);
        s.push((1.0 - ab).sqrt() as f32);
    }
    let mut shape = vec![b];
    shape.extend(std::iter::repeat_n(1, x0.rank() - 1));
    let a = Tensor::from_vec(a, shape.as_slice(), x0.device())?;
    let s = Tensor::from_vec(s, shape.as_slice(), x0.device())?;
    (x0.broadcast_mul(&a)? + noise.broadcast_mul(&s)?)?.clamp(-1f32, 1f32)
}

/// One deterministic DDIM update (η = 0) from x_t to x_{t_prev} given the
/// predicted x0: ε̂ = (x_t − √ᾱ_t x̂0)/√(1−ᾱ_t), x_prev = √ᾱ_prev x̂0 + √(1−ᾱ_prev) ε̂,
/// clamped to [−1, 1]. `t_prev = None` means the end (ᾱ = 1: returns x̂0).
pub fn ddim_step(x_t: &Tensor, x0_hat: &Tensor, t: usize, t_prev: Option<usize>) -> Result<Tensor> {
    let ab = alpha_bar(t)?;
    let ab_prev = match t_prev {
        Some(tp) => alpha_bar(tp)?,
        None => 1.0,
    };
    let eps = ((x_t - (x0_hat * ab.sqrt())?)? / (1.0 - ab).sqrt())?;
    ((x0_hat * ab_prev.sqrt())? + (eps * (1.0 - ab_prev).sqrt())?)?.clamp(-1f32, 1f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fmath::DetMath;
    use candle_core::Device;

    #[test]
    fn scaled_linear_schedule_values() {
        // Independent expectations: ᾱ_0 = 1 − β_0, and the known end of the
        // Stable-Diffusion schedule, ᾱ_999 ≈ 0.00466.
        assert!((alpha_bar(0).unwrap() - (1.0 - 0.00085)).abs() < 1e-12);
        let b1 = ((0.00085f64.sqrt() * 998.0 + 0.012f64.sqrt()) / 999.0).dpowi(2);
        assert!((alpha_bar(1).unwrap() - (1.0 - 0.00085) * (1.0 - b1)).abs() < 1e-12);
        assert!(
            (alpha_bar(999).unwrap() - 0.00466).abs() < 2e-4,
            "{}",
            alpha_bar(999).unwrap()
        );
        assert!(alpha_bar(1000).is_err());
        assert!(alpha_bar(49).unwrap() > 0.9 && alpha_bar(49).unwrap() < alpha_bar(48).unwrap());
    }

    #[test]
    fn schedules_descend_to_zero() {
        assert_eq!(schedule(1).unwrap(), vec![0]);
        // DiffusionDrive: round(arange(steps) · 20 / steps)[::-1].
        assert_eq!(schedule(2).unwrap(), vec![10, 0]);
        assert_eq!(schedule(3).unwrap(), vec![13, 7, 0]);
        assert_eq!(schedule(4).unwrap(), vec![15, 10, 5, 0]);
        assert_eq!(schedule(5).unwrap(), vec![16, 12, 8, 4, 0]);
        for n in 1..=5 {
            let s = schedule(n).unwrap();
            assert!(s.windows(2).all(|w| w[0] > w[1]) && s[n - 1] == 0 && s[0] < DDIM_TRUNC_STEPS);
        }
        assert!(schedule(0).is_err() && schedule(6).is_err());
    }

    #[test]
    fn ddim_step_is_consistent_with_q_sample() {
        // If x_t was produced from x0 with noise ε, a perfect x0 prediction
        // steps to exactly the x_{t'} the same ε gives.
        let dev = Device::Cpu;
        let x0 = Tensor::new(&[[0.1f32, -0.3, 0.5, 0.2]], &dev).unwrap();
        let eps = Tensor::new(&[[0.5f32, 1.0, -0.7, 0.1]], &dev).unwrap();
        let xt = q_sample(&x0, &eps, &[40]).unwrap();
        let prev = ddim_step(&xt, &x0, 40, Some(10))
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let want = q_sample(&x0, &eps, &[10])
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (a, b) in prev[0].iter().zip(want[0].iter()) {
            assert!((a - b).abs() < 1e-5);
        }
        let end = ddim_step(&xt, &x0, 40, None)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert!((end[0][2] - 0.5).abs() < 1e-6);
        assert!(q_sample(&x0, &eps, &[50]).is_err());
    }
}
