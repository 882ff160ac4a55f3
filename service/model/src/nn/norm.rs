//! LayerNorm and RMSNorm over the last dimension.

use candle_core::{Tensor, D};

use super::{with_cpu_f32, Mode};
use crate::error::Result;
use crate::kernels;
use crate::weights::{Role, Weights};

/// LayerNorm with `weight` and `bias` of width `d`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    w: Tensor,
    b: Tensor,
    eps: f32,
    mode: Mode,
}

impl LayerNorm {
    pub fn new(vb: &Weights, d: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            w: vb.get(&[d], "weight", Role::NormWeight)?,
            b: vb.get(&[d], "bias", Role::Bias)?,
            eps: eps as f32,
            mode: vb.mode(),
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        let d = self.w.elem_count();
        match self.mode {
            Mode::Kernel if x.dim(D::Minus1)? == d => {
                match with_cpu_f32(&[&x, &self.w, &self.b], |s| kernels::layer_norm(s[0], d, s[1], s[2], self.eps)) {
                    Some(y) => Tensor::from_vec(y, x.shape(), x.device()),
                    None => candle_nn::ops::layer_norm(&x, &self.w, &self.b, self.eps),
                }
            }
            Mode::Kernel | Mode::Portable => candle_nn::ops::layer_norm(&x, &self.w, &self.b, self.eps),
            Mode::Differentiable => candle_nn::ops::layer_norm_slow(&x, &self.w, &self.b, self.eps),
        }
    }
}

/// RMSNorm with `weight` of width `d`.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    w: Tensor,
    eps: f32,
    mode: Mode,
}

impl RmsNorm {
    pub fn new(vb: &Weights, d: usize, eps: f64) -> Result<Self> {
        Ok(Self { w: vb.get(&[d], "weight", Role::NormWeight)?, eps: eps as f32, mode: vb.mode() })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        let d = self.w.elem_count();
        match self.mode {
            Mode::Kernel if x.dim(D::Minus1)? == d => {
                match with_cpu_f32(&[&x, &self.w], |s| kernels::rms_norm(s[0], d, s[1], self.eps)) {
                    Some(y) => Tensor::from_vec(y, x.shape(), x.device()),
                    None => candle_nn::ops::rms_norm(&x, &self.w, self.eps),
                }
            }
            Mode::Kernel | Mode::Portable => candle_nn::ops::rms_norm(&x, &self.w, self.eps),
            Mode::Differentiable => candle_nn::ops::rms_norm_slow(&x, &self.w, self.eps),
        }
    }
}
