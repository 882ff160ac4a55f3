//! The layers every model file is built from. Each layer decides, from its [`Mode`] and
//! the tensor it is given, how it computes; model code only calls `layer.forward(x)`.
//!
//! | mode | CPU f32 tensors | other devices (CUDA) | gradients |
//! |---|---|---|---|
//! | [`Mode::Kernel`] | lmoe's kernels ([`crate::kernels`]) | candle's fused ops | cut (kernels return fresh tensors) |
//! | [`Mode::Portable`] | candle's fused ops | candle's fused ops | partly absent (fused ops have no backward) |
//! | [`Mode::Differentiable`] | lmoe's fused ops, each with its own one-pass backward: linear, activations, LayerNorm, RMSNorm, attention (probabilities recomputed in the backward), softmax; candle's differentiable ops for the rest | compositions of candle ops | complete |
//!
//! The mode is fixed when a model is built (from [`Target`]), never process-wide, so a
//! server and a trainer, or a kernel-mode and a differentiable-mode copy of one model,
//! run side by side in one process. Differentiable layers also keep fused weights (the
//! q|k|v and gate|up stacks) as their parts and stack them inside `forward`, so that
//! weights a trainer updates in place are never read through a stale copy.
//!
//! Adding a layer: a type here with `new(vb, ..)` taking its tensors from
//! [`Weights`](crate::weights::Weights) and a `forward` with one arm per mode.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Storage, Tensor};

mod attention;
mod linear;
mod norm;
mod rope;

pub use attention::{causal_mask, Attention, Cols};
pub use linear::{swiglu, Act, Linear};
pub use norm::{LayerNorm, RmsNorm};
pub use rope::Rope;

pub use crate::target::{Mode, Target};

/// Softmax over the last dimension: candle's fused op; in differentiable mode, lmoe's
/// fused op with its own backward on CPU f32, candle's differentiable composition elsewhere.
pub fn softmax_last_dim(x: &Tensor, mode: Mode) -> candle_core::Result<Tensor> {
    match mode {
        Mode::Differentiable if x.device().is_cpu() && x.dtype() == DType::F32 => {
            x.contiguous()?.apply_op1(SoftmaxRows)
        }
        Mode::Differentiable => candle_nn::ops::softmax(x, candle_core::D::Minus1),
        Mode::Kernel | Mode::Portable => candle_nn::ops::softmax_last_dim(x),
    }
}

/// The rows' contiguous f32 values and the row length, or an error naming the op.
fn f32_rows<'a>(op: &str, s: &'a CpuStorage, l: &Layout) -> candle_core::Result<(&'a [f32], usize)> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{op}: f32 only") };
    let Some((a, b)) = l.contiguous_offsets() else { candle_core::bail!("{op}: contiguous input only") };
    Ok((&v[a..b], l.dims().last().copied().unwrap_or(1)))
}

/// Softmax over the last dimension, one pass forward and one backward.
struct SoftmaxRows;

impl CustomOp1 for SoftmaxRows {
    fn name(&self) -> &'static str {
        "lmoe-softmax-rows"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, n) = f32_rows(self.name(), s, l)?;
        Ok((CpuStorage::F32(crate::kernels::softmax::softmax_rows(x, n)), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad_res.contiguous()?, &SoftmaxRowsBackward)?))
    }
}

/// `dx = y * (g - sum(g * y))` from the softmax output `y` and its gradient `g`.
struct SoftmaxRowsBackward;

impl CustomOp2 for SoftmaxRowsBackward {
    fn name(&self) -> &'static str {
        "lmoe-softmax-rows-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (y, n) = f32_rows(self.name(), s1, l1)?;
        let (g, _) = f32_rows(self.name(), s2, l2)?;
        if l1.shape() != l2.shape() {
            candle_core::bail!("{}: output {:?} and gradient {:?} differ", self.name(), l1.shape(), l2.shape());
        }
        Ok((CpuStorage::F32(crate::kernels::softmax::softmax_rows_backward(y, g, n)), l1.shape().clone()))
    }
}

/// [`with_cpu_f32`] for a fused op's backward, where any other tensor is an error naming
/// the op (its forward only ever made CPU f32 tensors).
fn on_cpu_f32<R>(op: &str, ts: &[&Tensor], f: impl FnOnce(&[&[f32]]) -> R) -> candle_core::Result<R> {
    with_cpu_f32(ts, f).ok_or_else(|| candle_core::Error::Msg(format!("{op}: CPU f32 contiguous tensors only")))
}

/// Run a kernel on the contiguous f32 values of CPU tensors; `None` unless every tensor is
/// one (other devices, dtypes or layouts: the layer then uses candle's ops).
fn with_cpu_f32<R>(ts: &[&Tensor], f: impl FnOnce(&[&[f32]]) -> R) -> Option<R> {
    let guards: Vec<_> = ts.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(ts.len());
    for (storage, layout) in &guards {
        match &**storage {
            Storage::Cpu(CpuStorage::F32(v)) => {
                let (start, end) = layout.contiguous_offsets()?;
                slices.push(&v[start..end]);
            }
            _ => return None,
        }
    }
    Some(f(&slices))
}

/// A ViT's patches of `x` (B, C, S, S): (B G G, C P P) rows, `G = S / P`. On CPU f32 one
/// contiguous copy per patch row ([`crate::kernels::patch::patchify`]); elsewhere candle's
/// permute. Both give the same values (a copy).
pub fn patchify(x: &Tensor, p: usize) -> candle_core::Result<Tensor> {
    let (b, c, s, _) = x.dims4()?;
    let g = s / p;
    if let Some(v) = with_cpu_f32(&[x], |v| crate::kernels::patch::patchify(v[0], (b, c, s), p)) {
        return Tensor::from_vec(v, (b * g * g, c * p * p), x.device());
    }
    x.reshape((b, c, g, p, g, p))?.permute((0, 2, 4, 1, 3, 5))?.contiguous()?.reshape((b * g * g, c * p * p))
}

/// The largest absolute difference of two tensors of one shape (the fused ops' tests).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    let d = (a - b).and_then(|d| d.abs()).and_then(|d| d.flatten_all()).and_then(|d| d.max(0));
    d.and_then(|d| d.to_scalar()).expect("two f32 tensors of one shape")
}
