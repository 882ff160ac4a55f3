//! Rotary position embedding of rows of heads (the "half" layout of MODEL.md's LCVR).

use candle_core::Tensor;

use super::{with_cpu_f32, Mode, Target};
use crate::error::{CandleContext, Result};
use crate::kernels;

/// RoPE tables for `positions` positions of heads `head_dim` wide.
#[derive(Debug, Clone)]
pub struct Rope {
    cos: Tensor,
    sin: Tensor,
    head_dim: usize,
    mode: Mode,
}

impl Rope {
    /// Angles `p * theta^(-2i / head_dim)` in f64, rounded to f32 once (the reference's
    /// choice).
    pub fn new(head_dim: usize, positions: usize, theta: f64, target: &Target) -> Result<Self> {
        let half = head_dim / 2;
        let mut cos = Vec::with_capacity(positions * half);
        let mut sin = Vec::with_capacity(positions * half);
        for p in 0..positions {
            for i in 0..half {
                let a = p as f64 * theta.powf(-((2 * i) as f64) / head_dim as f64);
                cos.push(a.cos() as f32);
                sin.push(a.sin() as f32);
            }
        }
        Ok(Self {
            cos: Tensor::from_vec(cos, (positions, half), &target.device).ctx("rope table")?,
            sin: Tensor::from_vec(sin, (positions, half), &target.device).ctx("rope table")?,
            head_dim,
            mode: target.mode,
        })
    }

    /// Rotate rows `(S, heads * head_dim)`, row `r` at position `r`.
    pub fn forward(&self, x: &Tensor, heads: usize) -> candle_core::Result<Tensor> {
        let (s, w) = x.dims2()?;
        let hd = self.head_dim;
        if self.mode == Mode::Kernel {
            let x = x.contiguous()?;
            if let Some(y) =
                with_cpu_f32(&[&x, &self.cos, &self.sin], |t| kernels::rope_rows(t[0], s, heads, hd, t[1], t[2]))
            {
                return Tensor::from_vec(y, (s, w), x.device());
            }
        }
        let (cos, sin) = (self.cos.narrow(0, 0, s)?, self.sin.narrow(0, 0, s)?);
        let xh = x.reshape((1, s, heads, hd))?.transpose(1, 2)?.contiguous()?;
        let y = match self.mode {
            Mode::Differentiable => candle_nn::rotary_emb::rope_slow(&xh, &cos, &sin)?,
            Mode::Kernel | Mode::Portable => candle_nn::rotary_emb::rope(&xh, &cos, &sin)?,
        };
        y.transpose(1, 2)?.reshape((s, w))
    }
}
