//! `act(x W^T + b)` over the last dimension of a tensor of any rank.

use std::sync::Arc;

use candle_core::Tensor;

use super::{with_cpu_f32, Mode};
use crate::error::{CandleContext, Result};
use crate::kernels::{self, amx::PackedBf16};
use crate::weights::{Role, Weights};

pub use crate::kernels::Act;

/// A weight or bias: one tensor, or parts stacked along the first dimension. Parts are
/// stacked at construction except in [`Mode::Differentiable`], which stacks them in every
/// forward pass so it reads the parts' current values.
#[derive(Debug, Clone)]
enum Param {
    One(Tensor),
    Stack(Vec<Tensor>),
}

impl Param {
    fn get(&self) -> candle_core::Result<Tensor> {
        match self {
            Self::One(t) => Ok(t.clone()),
            Self::Stack(parts) => Tensor::cat(parts, 0),
        }
    }

    fn stack(parts: Vec<Tensor>, mode: Mode) -> Result<Self> {
        match mode {
            Mode::Differentiable => Ok(Self::Stack(parts)),
            Mode::Kernel | Mode::Portable => Ok(Self::One(Tensor::cat(&parts, 0).ctx("stacking weights")?)),
        }
    }

    fn parts(&self) -> Vec<Tensor> {
        match self {
            Self::One(t) => vec![t.clone()],
            Self::Stack(p) => p.clone(),
        }
    }
}

/// `y = act(x W^T + b)`, `W` (out, in).
#[derive(Debug, Clone)]
pub struct Linear {
    w: Param,
    b: Option<Param>,
    /// The weight as bf16 AMX tiles, when the layer runs in bf16 ([`Self::use_bf16`]).
    bf16: Option<Arc<PackedBf16>>,
    mode: Mode,
}

impl Linear {
    /// `weight` (out, in) and, with `bias`, `bias` (out) under `vb`.
    pub fn new(vb: &Weights, out: usize, inp: usize, bias: bool) -> Result<Self> {
        let w = vb.get(&[out, inp], "weight", Role::Weight)?;
        let b = if bias { Some(vb.get(&[out], "bias", Role::Bias)?) } else { None };
        Ok(Self::from_tensors(w, b, vb.mode()))
    }

    /// A layer over tensors the caller already has (reshaped or packed weights).
    pub fn from_tensors(w: Tensor, b: Option<Tensor>, mode: Mode) -> Self {
        Self { w: Param::One(w), b: b.map(Param::One), bf16: None, mode }
    }

    /// One layer computing `parts` side by side (their outputs concatenated), for inputs
    /// that several projections read (q, k and v; gate and up).
    pub fn stack(parts: &[Linear]) -> Result<Self> {
        let mode = parts.first().map_or(Mode::Kernel, |p| p.mode);
        let w = Param::stack(parts.iter().flat_map(|p| p.w.parts()).collect(), mode)?;
        let b = match parts.iter().map(|p| p.b.as_ref().map(Param::parts)).collect::<Option<Vec<_>>>() {
            Some(bs) => Some(Param::stack(bs.concat(), mode)?),
            None => None,
        };
        Ok(Self { w, b, bf16: None, mode })
    }

    /// Output features `start .. start + len` only: a view of the same weights (the q or
    /// k|v block of a packed `in_proj`).
    pub fn rows(&self, start: usize, len: usize) -> Result<Self> {
        let w = self.w.get().and_then(|w| w.narrow(0, start, len)).ctx("a block of a packed weight")?;
        let b = match &self.b {
            Some(b) => Some(b.get().and_then(|b| b.narrow(0, start, len)).ctx("a block of a packed bias")?),
            None => None,
        };
        Ok(Self::from_tensors(w, b, self.mode))
    }

    /// Run this layer's product in bf16 on AMX from now on (CPU only; the caller checks
    /// [`crate::kernels::amx::available`]). The f32 weight stays for other devices.
    pub fn use_bf16(&mut self) -> Result<()> {
        let w = self.w.get().ctx("linear weight")?;
        let (n, k) = w.dims2().ctx("linear weight shape")?;
        let w = crate::weights::to_vec_f32(&w)?;
        self.bf16 = Some(Arc::new(PackedBf16::pack(&w, n, k)));
        Ok(())
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_act(x, Act::None)
    }

    /// `act(x W^T + b)`.
    pub fn forward_act(&self, x: &Tensor, act: Act) -> candle_core::Result<Tensor> {
        let w = self.w.get()?;
        let b = self.b.as_ref().map(Param::get).transpose()?;
        let dims = x.dims();
        let k = dims[dims.len() - 1];
        let rows = x.elem_count() / k;
        let n = w.dim(0)?;
        let mut out = dims.to_vec();
        *out.last_mut().expect("rank >= 1") = n;
        if self.mode == Mode::Kernel {
            let x = x.contiguous()?;
            let mut ts = vec![&x, &w];
            ts.extend(b.as_ref());
            let fast = with_cpu_f32(&ts, |s| {
                let bias = b.as_ref().map(|_| s[2]);
                match &self.bf16 {
                    Some(p) => kernels::linear_bf16(s[0], rows, k, p, bias, act),
                    None => kernels::linear(s[0], rows, k, s[1], n, bias, act),
                }
            });
            if let Some(y) = fast {
                return Tensor::from_vec(y, out, x.device());
            }
        }
        let y = x.reshape((rows, k))?.matmul(&w.t()?)?;
        let y = match &b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let y = match act {
            Act::None => y,
            Act::QuickGelu => (&y * candle_nn::ops::sigmoid(&(&y * 1.702)?)?)?,
            Act::GeluErf => y.gelu_erf()?,
        };
        y.reshape(out)
    }
}
