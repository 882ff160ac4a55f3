//! Layers shared by the CLIP towers and the policy heads.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

use crate::amx::PackedBf16;
use crate::cpu::{self, with_cpu_f32, Act};
use crate::error::{CandleContext, Result};

// ------------------------------------------------------------------------------------

/// `y = x W^T + b` over the last dimension of a tensor of any rank.
#[derive(Debug, Clone)]
pub struct Linear {
    w: Tensor,
    b: Option<Tensor>,
    /// The weight as bf16 AMX tiles, when the layer runs in bf16 ([`Self::use_bf16`]).
    bf16: Option<Arc<PackedBf16>>,
}

impl Linear {
    pub fn new(w: Tensor, b: Option<Tensor>) -> Self {
        Self { w, b, bf16: None }
    }

    pub fn load(vb: &VarBuilder, name: &str, bias: bool) -> Result<Self> {
        let w = vb.get_unchecked(&format!("{name}.weight")).ctx("loading a linear weight")?;
        let b = if bias { Some(vb.get_unchecked(&format!("{name}.bias")).ctx("loading a linear bias")?) } else { None };
        Ok(Self::new(w, b))
    }

    /// Run this layer's product in bf16 on AMX from now on (CPU only; the caller checks
    /// [`crate::amx::available`]). The f32 weight stays for the portable path.
    pub fn use_bf16(&mut self) -> Result<()> {
        let (n, k) = self.w.dims2().ctx("linear weight shape")?;
        let w = crate::weights::to_vec_f32(&self.w)?;
        self.bf16 = Some(Arc::new(PackedBf16::pack(&w, n, k)));
        Ok(())
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_act(x, Act::None)
    }

    /// `act(x W^T + b)`; on CPU one fused pass (see [`crate::cpu`]), elsewhere candle ops.
    pub fn forward_act(&self, x: &Tensor, act: Act) -> candle_core::Result<Tensor> {
        let dims = x.dims();
        let k = dims[dims.len() - 1];
        let rows = x.elem_count() / k;
        let n = self.w.dim(0)?;
        let mut out = dims.to_vec();
        *out.last_mut().expect("rank >= 1") = n;
        if x.device().is_cpu() {
            let x = x.contiguous()?;
            let bias = |f: &dyn Fn(Option<&[f32]>) -> Vec<f32>| match &self.b {
                Some(b) => with_cpu_f32(b, |bs| f(Some(bs))),
                None => Some(f(None)),
            };
            let fast = match &self.bf16 {
                Some(p) => with_cpu_f32(&x, |xs| Some(bias(&|b| cpu::linear_bf16(xs, rows, k, p, b, act)))),
                None => with_cpu_f32(&x, |xs| {
                    with_cpu_f32(&self.w, |ws| bias(&|b| cpu::linear(xs, rows, k, ws, n, b, act)))
                }),
            };
            if let Some(Some(Some(y))) = fast {
                return Tensor::from_vec(y, out, x.device());
            }
        }
        let y = x.reshape((rows, k))?.matmul(&self.w.t()?)?;
        let y = match &self.b {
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

/// LayerNorm over the last dimension: [`cpu::layer_norm`] on CPU, candle's fused op elsewhere.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    w: Tensor,
    b: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn load(vb: &VarBuilder, name: &str, eps: f64) -> Result<Self> {
        Ok(Self {
            w: vb.get_unchecked(&format!("{name}.weight")).ctx("loading a layer norm")?,
            b: vb.get_unchecked(&format!("{name}.bias")).ctx("loading a layer norm")?,
            eps: eps as f32,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        let d = self.w.elem_count();
        if x.dim(candle_core::D::Minus1)? == d {
            let fast = with_cpu_f32(&x, |xs| {
                with_cpu_f32(&self.w, |w| with_cpu_f32(&self.b, |b| cpu::layer_norm(xs, d, w, b, self.eps)))
            });
            if let Some(Some(Some(y))) = fast {
                return Tensor::from_vec(y, x.shape(), x.device());
            }
        }
        candle_nn::ops::layer_norm(&x, &self.w, &self.b, self.eps)
    }
}

/// `softmax(q k^T * scale + mask) v` for q (B, Sq, hd), k and v (B, Sk, hd).
pub fn attend(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, mask: Option<&Tensor>) -> candle_core::Result<Tensor> {
    let w = (q.matmul(&k.t()?)? * scale)?;
    let w = match mask {
        Some(m) => w.broadcast_add(m)?,
        None => w,
    };
    candle_nn::ops::softmax_last_dim(&w)?.matmul(v)
}

/// `(B, S, H*hd)` -> `(B*H, S, hd)` contiguous.
pub fn split_heads(x: &Tensor, heads: usize) -> candle_core::Result<Tensor> {
    let (b, s, d) = x.dims3()?;
    x.reshape((b, s, heads, d / heads))?.transpose(1, 2)?.contiguous()?.reshape((b * heads, s, d / heads))
}

/// `(B*H, S, hd)` -> `(B, S, H*hd)`.
pub fn merge_heads(x: &Tensor, b: usize) -> candle_core::Result<Tensor> {
    let (bh, s, hd) = x.dims3()?;
    let h = bh / b;
    x.reshape((b, h, s, hd))?.transpose(1, 2)?.reshape((b, s, h * hd))
}

/// Causal mask `(S, S)`: 0 where j <= i, -inf above the diagonal.
pub fn causal_mask(s: usize, device: &Device) -> candle_core::Result<Tensor> {
    let m: Vec<f32> = (0..s * s).map(|i| if i % s > i / s { f32::NEG_INFINITY } else { 0.0 }).collect();
    Tensor::from_vec(m, (s, s), device)
}
