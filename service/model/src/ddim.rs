//! DDIM sampling with epsilon prediction (docs/model.md section 7), f32 tables built in the
//! same order of operations as diffusers' `DDIMScheduler` (`squaredcos_cap_v2`,
//! "leading" spacing, `set_alpha_to_one`, eta = 0).
//!
//! [`Ddim::sample`] is the one DDIM loop; what differs between serving, tracing and
//! real-time chunking's guidance is how a step estimates the noise ([`NoiseEstimate`]) and
//! which rows are known.

use crate::error::Result;

/// How each step of [`Ddim::sample`] estimates the noise in its samples (a batch: several
/// requests' samples go through one denoiser pass per step).
pub trait NoiseEstimate {
    /// The noise estimates (each its sample's shape) of samples `xs` at timestep `k`.
    fn estimate(&mut self, xs: &[Vec<f32>], k: usize) -> Result<Vec<Vec<f32>>>;
    /// Told after each step sample `i`'s clipped `x0` and its new value (a trace keeps them).
    fn stepped(&mut self, _i: usize, _x0: Vec<f32>, _x: &[f32]) {}
}

/// One sample of a [`Ddim::sample`] batch: its initial noise `A^K` and the rows it knows
/// (real-time chunking's prefix, normalised, and their weights; both empty: none known).
#[derive(Debug, Clone)]
pub struct Start<'a> {
    pub noise: Vec<f32>,
    pub known: &'a [f32],
    pub weights: &'a [f32],
}

impl Start<'_> {
    /// A sample that knows no rows.
    pub fn free(noise: Vec<f32>) -> Start<'static> {
        Start { noise, known: &[], weights: &[] }
    }
}

/// The DDIM schedule of one configuration.
#[derive(Debug, Clone)]
pub struct Ddim {
    alphas_cumprod: Vec<f32>,
    stride: usize,
    timesteps: Vec<usize>,
    clip_sample: f32,
}

impl Ddim {
    /// `inference_steps` must be in 1..=train_timesteps (the config validation checks it).
    pub fn new(train_timesteps: usize, inference_steps: usize, clip_sample: f32) -> Self {
        let t = train_timesteps as f64;
        let f = |s: f64| ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let mut alphas_cumprod = Vec::with_capacity(train_timesteps);
        let mut acc = 1.0f32;
        for i in 0..train_timesteps {
            let beta = (1.0 - f((i + 1) as f64 / t) / f(i as f64 / t)).min(0.999) as f32;
            acc *= 1.0f32 - beta;
            alphas_cumprod.push(acc);
        }
        let stride = train_timesteps / inference_steps;
        let timesteps = (0..inference_steps).rev().map(|i| i * stride).collect();
        Self { alphas_cumprod, stride, timesteps, clip_sample }
    }

    /// `alpha_bar` for every training timestep.
    pub fn alphas_cumprod(&self) -> &[f32] {
        &self.alphas_cumprod
    }

    /// The inference timesteps, from noisiest to 0.
    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    /// One eta = 0 step from timestep `k`: updates `x` in place to `x_prev` and returns the
    /// clipped `x0`. `eps` is not recomputed from the clipped `x0` (diffusers' behaviour).
    pub fn step(&self, eps: &[f32], k: usize, x: &mut [f32]) -> Vec<f32> {
        self.step_inpainted(eps, k, x, &[], &[])
    }

    /// [`step`](Self::step) with a known prefix (real-time chunking, the gradient-free form):
    /// the clipped `x0` estimate is pulled towards `known` before `x_prev` is formed,
    /// `x0 <- w x0_known + (1 - w) x0`, with `weights[i]` for every value of row `i`.
    /// `known` holds `weights.len()` rows of `x.len() / rows` values (fewer rows than the
    /// sample: the rest are free). At `k = 0` the rows of weight 1 come out exactly `known`.
    pub fn step_inpainted(&self, eps: &[f32], k: usize, x: &mut [f32], known: &[f32], weights: &[f32]) -> Vec<f32> {
        let ab = self.alphas_cumprod[k];
        let ab_prev = if k >= self.stride { self.alphas_cumprod[k - self.stride] } else { 1.0 };
        let (sqrt_ab, sqrt_1m_ab) = (ab.sqrt(), (1.0 - ab).sqrt());
        let (sqrt_abp, sqrt_1m_abp) = (ab_prev.sqrt(), (1.0 - ab_prev).sqrt());
        let c = self.clip_sample;
        let width = if weights.is_empty() { 1 } else { known.len() / weights.len() };
        let mut x0 = Vec::with_capacity(x.len());
        for (i, (xi, &e)) in x.iter_mut().zip(eps).enumerate() {
            let mut v = ((*xi - sqrt_1m_ab * e) / sqrt_ab).clamp(-c, c);
            if let (Some(&w), Some(&y)) = (weights.get(i / width), known.get(i)) {
                v = w * y + (1.0 - w) * v;
            }
            x0.push(v);
            *xi = sqrt_abp * v + sqrt_1m_abp * e;
        }
        x0
    }

    /// The DDIM loop from each start's noise to its `A^0`: every step's noise for all the
    /// samples from one call of `est`, each sample's `x0` pulled towards its own known rows
    /// (see [`step_inpainted`](Self::step_inpainted)). The update is element by element, so
    /// a sample's result is the same in any batch when its estimates are.
    pub fn sample(&self, starts: Vec<Start<'_>>, est: &mut impl NoiseEstimate) -> Result<Vec<Vec<f32>>> {
        let (mut xs, mut masks) = (Vec::with_capacity(starts.len()), Vec::with_capacity(starts.len()));
        for s in starts {
            xs.push(s.noise);
            masks.push((s.known, s.weights));
        }
        for &k in &self.timesteps {
            let eps = est.estimate(&xs, k)?;
            assert_eq!(eps.len(), xs.len(), "one noise estimate per sample");
            for (i, ((x, e), (known, weights))) in xs.iter_mut().zip(&eps).zip(&masks).enumerate() {
                let x0 = self.step_inpainted(e, k, x, known, weights);
                est.stepped(i, x0, x);
            }
        }
        Ok(xs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alpha_bar_matches_model_md_reference_values() {
        let d = Ddim::new(100, 10, 1.0);
        let spec = [
            (0, 9.99368727e-01f64),
            (10, 9.66716647e-01),
            (50, 4.78264570e-01),
            (90, 1.95443742e-02),
            (99, 2.42854071e-07),
        ];
        for (i, v) in spec {
            let rel = (d.alphas_cumprod()[i] as f64 / v - 1.0).abs();
            assert!(rel < 1e-6, "alpha_bar[{i}] = {} vs {v} (rel {rel:e})", d.alphas_cumprod()[i]);
        }
    }

    #[test]
    fn an_inpainted_step_pulls_the_known_rows_and_leaves_the_rest() {
        let d = Ddim::new(100, 10, 1.0);
        let x = vec![0.3f32, -0.2, 0.5, 0.1, -0.4, 0.2];
        let eps = vec![0.1f32, 0.2, -0.1, 0.0, 0.3, -0.2];
        let (mut free, mut held) = (x.clone(), x.clone());
        let x0 = d.step(&eps, 0, &mut free);
        // Three rows of two; row 0 held (w 1), row 1 half way, row 2 free.
        let known = [0.9f32, -0.9, 0.0, 0.0];
        let x0h = d.step_inpainted(&eps, 0, &mut held, &known, &[1.0, 0.5]);
        assert_eq!(&held[..2], &[0.9, -0.9], "k = 0: a held row comes out as given");
        assert_eq!(x0h[2], 0.5 * x0[2]);
        assert_eq!(&held[4..], &free[4..]);
        // At a noisy step the held row's x_prev is the known x0 noised by eps.
        let mut h = x.clone();
        d.step_inpainted(&eps, 50, &mut h, &known, &[1.0, 0.0]);
        let ab_prev = d.alphas_cumprod()[40];
        assert!((h[0] - (ab_prev.sqrt() * 0.9 + (1.0 - ab_prev).sqrt() * 0.1)).abs() < 1e-6);
    }

    #[test]
    fn leading_spacing() {
        assert_eq!(Ddim::new(100, 10, 1.0).timesteps(), &[90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
        assert_eq!(Ddim::new(100, 8, 1.0).timesteps(), &[84, 72, 60, 48, 36, 24, 12, 0]);
        assert_eq!(Ddim::new(100, 1, 1.0).timesteps(), &[0]);
    }

    #[test]
    fn last_step_returns_clipped_x0_and_clip_range_is_used() {
        let d = Ddim::new(100, 10, 0.5);
        let mut x = vec![3.0f32, -3.0, 0.1];
        let x0 = d.step(&[0.0, 0.0, 0.0], 0, &mut x);
        // k = 0: ab_prev = 1, so x_prev = x0, clipped to [-0.5, 0.5].
        assert_eq!(x0, x);
        assert_eq!(x[0], 0.5);
        assert_eq!(x[1], -0.5);
        assert!((x[2] - 0.1 / d.alphas_cumprod()[0].sqrt()).abs() < 1e-6);
    }
}
