//! The layers every model file is built from. Each layer decides, from its [`Mode`] and
//! the tensor it is given, how it computes; model code only calls `layer.forward(x)`.
//!
//! | mode | CPU f32 tensors | other devices (CUDA) | gradients |
//! |---|---|---|---|
//! | [`Mode::Kernel`] | lmoe's kernels ([`crate::kernels`]) | candle's fused ops | cut (kernels return fresh tensors) |
//! | [`Mode::Portable`] | candle's fused ops | candle's fused ops | partly absent (fused ops have no backward) |
//! | [`Mode::Differentiable`] | compositions of candle ops with a backward pass | the same | complete |
//!
//! The mode is fixed when a model is built (from [`Target`]), never process-wide, so a
//! server and a trainer, or a kernel-mode and a differentiable-mode copy of one model,
//! run side by side in one process. Differentiable layers also keep fused weights (the
//! q|k|v and gate|up stacks) as their parts and stack them inside `forward`, so that
//! weights a trainer updates in place are never read through a stale copy.
//!
//! Adding a layer: a type here with `new(vb, ..)` taking its tensors from
//! [`Weights`](crate::weights::Weights) and a `forward` with one arm per mode.

use candle_core::{CpuStorage, Device, Storage, Tensor};

mod attention;
mod linear;
mod norm;
mod rope;

pub use attention::{causal_mask, Attention, Cols};
pub use linear::{Act, Linear};
pub use norm::{LayerNorm, RmsNorm};
pub use rope::Rope;

/// How a model's layers compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// Serving: lmoe's CPU kernels on CPU f32 tensors, candle's fused ops elsewhere.
    #[default]
    Kernel,
    /// candle's fused ops everywhere, CPU included: the path a CUDA device takes, so the
    /// golden tests can check it on a machine without a GPU.
    Portable,
    /// Training: only candle ops that have a backward pass.
    Differentiable,
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Kernel => "kernel",
            Self::Portable => "portable",
            Self::Differentiable => "differentiable",
        })
    }
}

/// Where a model lives and how its layers compute.
#[derive(Debug, Clone)]
pub struct Target {
    pub device: Device,
    pub mode: Mode,
}

impl Target {
    pub fn new(device: &Device, mode: Mode) -> Self {
        Self { device: device.clone(), mode }
    }
}

/// A device alone means the serving mode, [`Mode::Kernel`].
impl From<&Device> for Target {
    fn from(device: &Device) -> Self {
        Self::new(device, Mode::Kernel)
    }
}

impl From<&Target> for Target {
    fn from(t: &Target) -> Self {
        t.clone()
    }
}

/// Softmax over the last dimension: candle's fused op, or its differentiable composition.
pub fn softmax_last_dim(x: &Tensor, mode: Mode) -> candle_core::Result<Tensor> {
    match mode {
        Mode::Differentiable => candle_nn::ops::softmax(x, candle_core::D::Minus1),
        Mode::Kernel | Mode::Portable => candle_nn::ops::softmax_last_dim(x),
    }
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
