//! FAMO (Liu et al. 2023, "FAMO: Fast Adaptive Multitask Optimization"), offered beside
//! MGDA and named as such. The paper this project implements calls its modulation FAMO,
//! but what it describes is MGDA's min-norm (docs/model.md section 10); this is the real FAMO.
//!
//! Tasks are the active experts' losses `L_i` (section 10). FAMO keeps task logits `xi`,
//! weights `z = softmax(xi)`, and steps the shared parameters along
//! `sum_i c_i grad L_i` with `c_i = (z_i / D_i) / sum_j (z_j / D_j)`: the gradient of
//! `sum_i z_i log D_i` up to scale, one backward pass. After the step it moves `xi` by
//! Adam (lr 0.025, L2 decay 0.001: the paper's defaults) along `J_z^T delta`, where
//! `delta_i = log D_i(before) - log D_i(after)` on the same batch.
//!
//! `D_i = L_i - floor + 1e-8` needs `L_i > floor`. FAMO assumes non-negative losses; a
//! mixture NLL is not (an expert's density exceeds one when it fits). Ours (*ours*): the
//! floor is the MDN's own bound, `-L Da ln(1 / (sigma_min sqrt(2 pi)))`, the log-density
//! of a chunk whose every coordinate sits on a component mean with `sigma = sigma_min`;
//! `L_i` can never go below it. With the tiny config that floor is about -464 nats, so
//! `D_i` is dominated by it early in training and FAMO's weights move slowly there.
//! Experts active before the step but not after it get `delta_i = 0`.

use crate::PolicyConfig;

/// FAMO's defaults (the paper's code): logits' learning rate and L2 decay.
pub const LOGIT_LR: f64 = 0.025;
pub const LOGIT_DECAY: f64 = 0.001;

/// The lowest value an expert's section-10 loss `L_i` can take under `config`.
pub fn likelihood_floor(c: &PolicyConfig) -> f64 {
    let per_dim = (1.0 / (c.moe.sigma_min * (2.0 * std::f64::consts::PI).sqrt())).ln();
    -((c.horizon * c.action_dim) as f64) * per_dim.max(0.0)
}

/// FAMO's state: task logits and their Adam moments.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Famo {
    pub logits: Vec<f64>,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
    pub floor: f64,
}

impl Famo {
    /// Equal weights over `experts` tasks.
    pub fn new(experts: usize, floor: f64) -> Self {
        Self { logits: vec![0.0; experts], m: vec![0.0; experts], v: vec![0.0; experts], t: 0, floor }
    }

    /// `softmax(xi)` over the `active` experts (in that order).
    pub fn weights(&self, active: &[usize]) -> Vec<f64> {
        let mx = active.iter().map(|&i| self.logits[i]).fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = active.iter().map(|&i| (self.logits[i] - mx).exp()).collect();
        let s: f64 = e.iter().sum();
        e.iter().map(|x| x / s).collect()
    }

    fn shifted(&self, loss: f64) -> f64 {
        (loss - self.floor).max(0.0) + 1e-8
    }

    /// The loss coefficients `c_i = (z_i / D_i) / sum_j (z_j / D_j)` of `losses` (the
    /// `active` experts' `L_i`, in order).
    pub fn coefficients(&self, active: &[usize], losses: &[f64]) -> Vec<f64> {
        let z = self.weights(active);
        let r: Vec<f64> = z.iter().zip(losses).map(|(z, l)| z / self.shifted(*l)).collect();
        let s: f64 = r.iter().sum();
        r.iter().map(|x| x / s).collect()
    }

    /// Move the logits after a step: `before` are the `active` experts' losses the step
    /// used, `after` the same batch's losses after it (`None` for an expert no longer
    /// active).
    pub fn update(&mut self, active: &[usize], before: &[f64], after: &[Option<f64>]) {
        let z = self.weights(active);
        let delta: Vec<f64> = before
            .iter()
            .zip(after)
            .map(|(b, a)| a.map_or(0.0, |a| self.shifted(*b).ln() - self.shifted(a).ln()))
            .collect();
        let zd: f64 = z.iter().zip(&delta).map(|(z, d)| z * d).sum();
        let mut grad = vec![0.0; self.logits.len()];
        for (k, &i) in active.iter().enumerate() {
            grad[i] = z[k] * (delta[k] - zd);
        }
        // Adam with L2 decay (torch.optim.Adam's weight_decay), betas (0.9, 0.999).
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8);
        self.t += 1;
        let (bc1, bc2) = (1.0 - b1.powi(self.t), 1.0 - b2.powi(self.t));
        for (((x, m), v), g) in self.logits.iter_mut().zip(&mut self.m).zip(&mut self.v).zip(grad) {
            let g = g + LOGIT_DECAY * *x;
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *x -= LOGIT_LR * (*m / bc1) / ((*v / bc2).sqrt() + eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_floor_bounds_the_mdn_log_likelihood() {
        let c = PolicyConfig::tiny();
        let f = likelihood_floor(&c);
        // -(8 x 7) ln(1 / (1e-4 sqrt(2 pi))) = -56 x 8.2914...
        assert!((f - -56.0 * (1.0 / (1e-4 * (2.0 * std::f64::consts::PI).sqrt())).ln()).abs() < 1e-9);
        assert!(f < -460.0 && f > -470.0, "{f}");
    }

    #[test]
    fn coefficients_and_the_logit_step_follow_the_definitions() {
        let mut famo = Famo::new(4, -10.0);
        famo.logits = vec![0.3, -0.2, 0.5, 0.0];
        let active = [0usize, 2, 3];
        let before = [2.0, 5.0, -1.0];
        // z over the active logits.
        let e: Vec<f64> = [0.3f64, 0.5, 0.0].iter().map(|x| x.exp()).collect();
        let z: Vec<f64> = e.iter().map(|x| x / e.iter().sum::<f64>()).collect();
        let d: Vec<f64> = before.iter().map(|l| l + 10.0 + 1e-8).collect();
        let r: Vec<f64> = z.iter().zip(&d).map(|(z, d)| z / d).collect();
        let c = famo.coefficients(&active, &before);
        for k in 0..3 {
            assert!((c[k] - r[k] / r.iter().sum::<f64>()).abs() < 1e-12);
        }
        assert!((c.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        // One logit step: delta on experts 0 and 2, expert 3 no longer active.
        let after = [Some(1.5), Some(4.0), None];
        let delta = [d[0].ln() - (1.5f64 + 10.0 + 1e-8).ln(), d[1].ln() - (4.0f64 + 10.0 + 1e-8).ln(), 0.0];
        let zd: f64 = z.iter().zip(&delta).map(|(z, d)| z * d).sum();
        let mut want = famo.logits.clone();
        let mut grad = [0.0; 4];
        for (k, &i) in active.iter().enumerate() {
            grad[i] = z[k] * (delta[k] - zd);
        }
        for i in 0..4 {
            let g = grad[i] + LOGIT_DECAY * want[i];
            // First Adam step: m_hat = g, v_hat = g^2.
            want[i] -= LOGIT_LR * g / (g.abs() + 1e-8);
        }
        famo.update(&active, &before, &after);
        for i in 0..4 {
            assert!((famo.logits[i] - want[i]).abs() < 1e-12, "{:?} vs {want:?}", famo.logits);
        }
        // The expert whose loss fell most (in log terms) loses weight; the unchanged one gains.
        assert!(famo.logits[2] < 0.5 && famo.logits[3] > 0.0, "{:?}", famo.logits);
    }
}
