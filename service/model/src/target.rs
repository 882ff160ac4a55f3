//! Where a model lives and how its layers compute: chosen when a model is built, read by
//! every layer ([`crate::nn`]) and by the weights builder that hands layers their tensors.

use candle_core::Device;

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
