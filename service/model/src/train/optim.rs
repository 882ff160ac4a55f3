//! AdamW with decoupled weight decay on the parameters that take it, linear warm-up then
//! cosine decay, clipping by the global gradient norm, and an EMA of the weights (what a
//! trainer exports). Moments and EMA are plain tensors so `--resume` can save them.

use candle_core::Tensor;

use super::model::Param;
use crate::error::{CandleContext, Result};

/// The optimiser's settings (defaults after Diffusion Policy's transformer recipe).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OptimConfig {
    /// Peak learning rate.
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay, on matrices only (not biases, norms or embeddings).
    pub weight_decay: f64,
    /// Linear warm-up steps from 0 to `lr`.
    pub warmup: usize,
    /// Steps of the whole run: the cosine reaches `min_lr_ratio * lr` there.
    pub total_steps: usize,
    pub min_lr_ratio: f64,
    /// Clip the global gradient norm to this (0: no clipping).
    pub clip_norm: f64,
    /// EMA decay ceiling; the decay ramps up as `min(ema, (1 + n) / (10 + n))`.
    pub ema_decay: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 1e-3,
            warmup: 100,
            total_steps: 1000,
            min_lr_ratio: 0.0,
            clip_norm: 1.0,
            ema_decay: 0.999,
        }
    }
}

impl OptimConfig {
    /// The learning rate of (0-based) step `step`.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let span = self.total_steps.saturating_sub(self.warmup).max(1);
        let progress = ((step - self.warmup) as f64 / span as f64).min(1.0);
        let floor = self.lr * self.min_lr_ratio;
        floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

/// What one optimiser step did.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct OptimStep {
    pub lr: f64,
    /// Global norm of the update direction before clipping.
    pub grad_norm: f64,
    pub clipped: bool,
}

/// AdamW's state over a list of parameters.
pub struct AdamW {
    pub config: OptimConfig,
    /// Optimiser steps taken.
    pub step: usize,
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl AdamW {
    pub fn new(config: OptimConfig, params: &[Param]) -> Result<Self> {
        let zeros = |p: &Param| p.var.as_tensor().zeros_like().ctx("optimiser moments");
        Ok(Self {
            config,
            step: 0,
            m: params.iter().map(zeros).collect::<Result<_>>()?,
            v: params.iter().map(zeros).collect::<Result<_>>()?,
        })
    }

    /// Apply `grads` (one per parameter, in order) to `params`.
    pub fn apply(&mut self, params: &[Param], grads: &[Tensor]) -> Result<OptimStep> {
        let c = self.config;
        let mut sq = 0f64;
        for g in grads {
            sq += g.sqr().and_then(|t| t.sum_all()).and_then(|t| t.to_scalar::<f32>()).ctx("gradient norm")? as f64;
        }
        let grad_norm = sq.sqrt();
        let clipped = c.clip_norm > 0.0 && grad_norm > c.clip_norm;
        let scale = if clipped { c.clip_norm / grad_norm } else { 1.0 };
        let lr = c.lr_at(self.step);
        self.step += 1;
        let t = self.step as i32;
        let (bc1, bc2) = (1.0 - c.beta1.powi(t), 1.0 - c.beta2.powi(t));
        for (i, (p, g)) in params.iter().zip(grads).enumerate() {
            let g = (g * scale).ctx("clipped gradient")?;
            let m = ((&self.m[i] * c.beta1).ctx("m")? + (&g * (1.0 - c.beta1)).ctx("m")?).ctx("m")?;
            let v = ((&self.v[i] * c.beta2).ctx("v")? + (g.sqr().ctx("v")? * (1.0 - c.beta2)).ctx("v")?).ctx("v")?;
            let denom = ((&v / bc2).ctx("v hat")?.sqrt().ctx("v hat")? + c.eps).ctx("denominator")?;
            let step = ((&m / bc1).ctx("m hat")? / denom).ctx("adam step")?;
            let w = p.var.as_tensor();
            let decayed = if p.decay { (w * (1.0 - lr * c.weight_decay)).ctx("weight decay")? } else { w.clone() };
            let next = (decayed - (step * lr).ctx("scaled step")?).ctx("parameter update")?;
            p.var.set(&next.detach()).ctx("writing a parameter")?;
            self.m[i] = m.detach();
            self.v[i] = v.detach();
        }
        Ok(OptimStep { lr, grad_norm, clipped })
    }
}

/// Exponential moving average of the parameters.
pub struct Ema {
    pub decay: f64,
    pub updates: usize,
    pub values: Vec<Tensor>,
}

impl Ema {
    pub fn new(decay: f64, params: &[Param]) -> Result<Self> {
        let values = params.iter().map(|p| p.var.as_tensor().detach().copy().ctx("EMA copy")).collect::<Result<_>>()?;
        Ok(Self { decay, updates: 0, values })
    }

    /// The decay of the next update: `min(decay, (1 + n) / (10 + n))`.
    pub fn current_decay(&self) -> f64 {
        let n = self.updates as f64;
        self.decay.min((1.0 + n) / (10.0 + n))
    }

    pub fn update(&mut self, params: &[Param]) -> Result<()> {
        let d = self.current_decay();
        for (e, p) in self.values.iter_mut().zip(params) {
            *e = ((&*e * d).ctx("EMA")? + (p.var.as_tensor() * (1.0 - d)).ctx("EMA")?).ctx("EMA")?.detach();
        }
        self.updates += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn param(v: &[f32], decay: bool) -> Param {
        let var = Var::from_vec(v.to_vec(), v.len(), &Device::Cpu).unwrap();
        Param { name: "p".into(), var, shared: true, decay }
    }

    #[test]
    fn schedule_warms_up_linearly_then_follows_the_cosine() {
        let c = OptimConfig { lr: 1.0, warmup: 4, total_steps: 14, min_lr_ratio: 0.1, ..Default::default() };
        assert_eq!(c.lr_at(0), 0.25);
        assert_eq!(c.lr_at(3), 1.0);
        assert!((c.lr_at(4) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(9) - (0.1 + 0.9 * 0.5)).abs() < 1e-12, "half-way: {}", c.lr_at(9));
        assert!((c.lr_at(14) - 0.1).abs() < 1e-12 && (c.lr_at(100) - 0.1).abs() < 1e-12);
    }

    /// Two AdamW steps written out with scalars, with decay on one parameter only, and
    /// clipping of the global norm.
    #[test]
    fn adamw_matches_its_scalar_definition() {
        let c = OptimConfig {
            lr: 0.1,
            warmup: 0,
            total_steps: 1_000_000,
            weight_decay: 0.5,
            clip_norm: 1.0,
            ..Default::default()
        };
        let params = vec![param(&[1.0, -2.0], true), param(&[0.5], false)];
        let mut opt = AdamW::new(c, &params).unwrap();
        let grads = [[3.0f32, 4.0, 0.0], [0.3, -0.1, 0.2]];
        let mut want = [1.0f64, -2.0, 0.5];
        let (mut m, mut v) = ([0f64; 3], [0f64; 3]);
        for (t, g) in grads.iter().enumerate() {
            let gt = [Tensor::new(&g[..2], &Device::Cpu).unwrap(), Tensor::new(&g[2..], &Device::Cpu).unwrap()];
            let s = opt.apply(&params, &gt).unwrap();
            let norm = g.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
            assert!((s.grad_norm - norm).abs() < 1e-6 && s.clipped == (norm > 1.0));
            let scale = if norm > 1.0 { 1.0 / norm } else { 1.0 };
            let lr = c.lr_at(t);
            for k in 0..3 {
                let gk = g[k] as f64 * scale;
                m[k] = c.beta1 * m[k] + (1.0 - c.beta1) * gk;
                v[k] = c.beta2 * v[k] + (1.0 - c.beta2) * gk * gk;
                let mh = m[k] / (1.0 - c.beta1.powi(t as i32 + 1));
                let vh = v[k] / (1.0 - c.beta2.powi(t as i32 + 1));
                let decay = if k < 2 { 1.0 - lr * c.weight_decay } else { 1.0 };
                want[k] = want[k] * decay - lr * mh / (vh.sqrt() + c.eps);
            }
        }
        let got: Vec<f32> = params.iter().flat_map(|p| p.var.as_tensor().to_vec1::<f32>().unwrap()).collect();
        for (g, w) in got.iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-6, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn ema_ramps_its_decay_and_averages() {
        let params = vec![param(&[0.0], true)];
        let mut ema = Ema::new(0.9, &params).unwrap();
        assert!((ema.current_decay() - 0.1).abs() < 1e-12);
        params[0].var.set(&Tensor::new(&[1.0f32], &Device::Cpu).unwrap()).unwrap();
        ema.update(&params).unwrap();
        assert!((ema.values[0].to_vec1::<f32>().unwrap()[0] - 0.9).abs() < 1e-6);
        for _ in 0..200 {
            ema.update(&params).unwrap();
        }
        assert!((ema.current_decay() - 0.9).abs() < 1e-12);
        assert!((ema.values[0].to_vec1::<f32>().unwrap()[0] - 1.0).abs() < 1e-6);
    }
}
