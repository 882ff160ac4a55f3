//! The guidance form of real-time chunking (Black et al. 2025, section 4) on this
//! epsilon-prediction DDIM policy.
//!
//! At every DDIM step the `x0` estimate's disagreement with the prefix, weighted by the soft
//! mask `W`, is differentiated through the denoiser and the top-1 expert (the step's expert
//! and each row's most likely component fixed, as in the forward), and the estimate is
//! moved along it:
//!
//! `x0' = x0 + (1 - tau) min(beta, (1 - tau) / (tau r^2)) s g`,
//! `g = (Y - x0)^T diag(W) d x0 / d x_t`,
//!
//! with the step mapped to the paper's flow time by `s = sqrt(ab) + sqrt(1 - ab)`,
//! `tau = sqrt(ab) / s` (`x_t / s` is the flow sample `A_tau`, so `s g` is the gradient with
//! respect to it) and `r^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2)`. The step then continues from
//! `x0'` with its implied noise, `eps' = (x_t - sqrt(ab) x0') / sqrt(1 - ab)`, as an ordinary
//! DDIM step. Unlike the gradient-free form nothing is replaced: held rows come out close to
//! the prefix, not equal to it.
//!
//! It needs the heads in [`Mode::Differentiable`](crate::Mode) (the serving kernels cut the
//! graph) and one backward pass per DDIM step.

use candle_core::{Device, Tensor, Var};

use crate::checkpoint::Policy;
use crate::ddim::{NoiseEstimate, Start};
use crate::error::{CandleContext, ModelError, Result};
use crate::policy::{most_likely_components, PolicyHeads, StepInfo};
use crate::weights::to_vec_f32;

/// The guidance factor at a step of `alpha_bar` `ab`, and `s` (see the module docs).
pub fn factor(ab: f32, beta: f32) -> (f32, f32) {
    let s = ab.sqrt() + (1.0 - ab).sqrt();
    let tau = ab.sqrt() / s;
    if tau <= 0.0 {
        return (beta, s);
    }
    let r2 = (1.0 - tau).powi(2) / (tau * tau + (1.0 - tau).powi(2));
    let c = if r2 > 0.0 { beta.min((1.0 - tau) / (tau * r2)) } else { beta };
    ((1.0 - tau) * c, s)
}

/// The DDIM loop with guidance towards `known` (normalised rows, `weights` per row from the
/// chunk's row 0; rows past them are free). `guide` must be in differentiable mode.
#[allow(clippy::too_many_arguments)]
pub fn sample(
    guide: &Policy,
    dev: &Device,
    z: &[f32],
    proprio: &[f32],
    noise: Vec<f32>,
    known: &[f32],
    weights: &[f32],
    beta: f32,
) -> Result<(Vec<f32>, Vec<StepInfo>)> {
    let c = &guide.config;
    let (l, da, m) = (c.horizon, c.action_dim, c.moe.components);
    let h = &guide.heads;
    let (_, cond_obs) = h.conditioning(z, proprio, dev)?;
    // The target and the mask over the whole chunk (zero past the prefix).
    let mut y = vec![0.0f32; l * da];
    let mut w = vec![0.0f32; l * da];
    for (r, &wr) in weights.iter().enumerate().take(l) {
        w[r * da..(r + 1) * da].fill(wr);
        y[r * da..(r + 1) * da].copy_from_slice(&known[r * da..(r + 1) * da]);
    }
    let y_t = Tensor::from_vec(y, (l, da), dev).ctx("guidance target")?;
    let w_t = Tensor::from_vec(w, (l, da), dev).ctx("guidance mask")?;
    let mut est = Guided {
        heads: h,
        cond_obs: &cond_obs,
        dev,
        alphas: guide.ddim.alphas_cumprod(),
        shape: (l, da, m),
        target: (y_t, w_t),
        beta,
        steps: Vec::with_capacity(guide.ddim.timesteps().len()),
    };
    // Nothing is replaced: the prefix enters through the guided noise alone.
    let x = guide.ddim.sample(vec![Start::free(noise)], &mut est)?;
    Ok((x.into_iter().next().unwrap_or_default(), est.steps))
}

/// The guided noise estimate: the served one (top-1 expert, most likely component), then
/// moved by the prefix's weighted disagreement differentiated through them.
struct Guided<'a> {
    heads: &'a PolicyHeads,
    cond_obs: &'a Tensor,
    dev: &'a Device,
    alphas: &'a [f32],
    /// Horizon, action dimension, mixture components.
    shape: (usize, usize, usize),
    /// The prefix over the whole chunk and its mask (zero past the prefix).
    target: (Tensor, Tensor),
    beta: f32,
    steps: Vec<StepInfo>,
}

impl NoiseEstimate for Guided<'_> {
    /// One request's sample: its prefix and conditioning are the estimate's own.
    fn estimate(&mut self, xs: &[Vec<f32>], k: usize) -> Result<Vec<Vec<f32>>> {
        assert_eq!(xs.len(), 1, "guidance estimates one request's sample");
        Ok(vec![self.one(&xs[0], k)?])
    }
}

impl Guided<'_> {
    fn one(&mut self, x: &[f32], k: usize) -> Result<Vec<f32>> {
        let (l, da, m) = self.shape;
        let (dev, h) = (self.dev, self.heads);
        let (y_t, w_t) = &self.target;
        let xv = Var::from_slice(x, (l, da), dev).ctx("sample")?;
        let (_, x_feat) = h.denoiser.forward(xv.as_tensor(), k, self.cond_obs).ctx("denoiser forward")?;
        let routed = h.moe.route(&x_feat)?;
        // Each row's most likely component's mean, gathered so the backward reaches it.
        let comps = most_likely_components(&to_vec_f32(&routed.out)?, m, m * (1 + 2 * da));
        let idx: Vec<u32> = comps.iter().flat_map(|&comp| (0..da).map(move |j| (m + comp * da + j) as u32)).collect();
        let idx = Tensor::from_vec(idx, (l, da), dev).ctx("component index")?;
        let eps = routed.out.gather(&idx, 1).ctx("component means")?;
        let ab = self.alphas[k];
        let terms = || -> candle_core::Result<(Tensor, Tensor)> {
            let x0 = ((xv.as_tensor() - (&eps * (1.0 - ab as f64).sqrt())?)? / (ab as f64).sqrt())?;
            let loss = ((y_t - &x0)?.sqr()?.mul(w_t)?.sum_all()? * 0.5)?;
            Ok((x0, loss))
        };
        let (x0, loss) = terms().ctx("guidance loss")?;
        let grads = loss.backward().ctx("guidance backward")?;
        let dx = grads.get(xv.as_tensor()).ok_or(ModelError::NonFinite("guidance gradient (none)"))?;
        let dx = to_vec_f32(dx)?;
        let eps = to_vec_f32(&eps)?;
        let x0 = to_vec_f32(&x0)?;
        if dx.iter().chain(&eps).any(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite("guidance"));
        }
        let (f, sc) = factor(ab, self.beta);
        let (sqrt_ab, sqrt_1m_ab) = (ab.sqrt(), (1.0 - ab).sqrt());
        // g = -dL/dx; x0' = x0 + f s g; eps' from x0'.
        let guided = x
            .iter()
            .zip(x0.iter().zip(&dx))
            .map(|(&xt, (&x0i, &d))| {
                let x0g = x0i - f * sc * d;
                (xt - sqrt_ab * x0g) / sqrt_1m_ab
            })
            .collect();
        self.steps.push(routed.into_info(k));
        Ok(guided)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_factor_is_clipped_at_beta_and_small_near_the_clean_end() {
        // Pure noise: tau 0, the clip. Clean: tau 1, (1 - tau) -> 0.
        assert_eq!(factor(0.0, 5.0).0, 5.0);
        let (f, s) = factor(0.999, 5.0);
        assert!(f < 0.2 && s > 1.0, "{f} {s}");
        // Between, never above beta.
        for ab in [0.02f32, 0.2, 0.5, 0.8] {
            let (f, _) = factor(ab, 5.0);
            assert!(f > 0.0 && f <= 5.0, "{ab}: {f}");
        }
    }
}
