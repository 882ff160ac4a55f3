//! lmoe's CPU kernels: plain functions over f32 slices, knowing nothing of tensors or
//! layers (the layers in [`crate::nn`] decide when to call them). Exact in what they
//! compute: the same f32 products and sums as candle's ops, summed in another order.
//!
//! - [`linear`]: `act(x W^T + b)`, one `gemm` call for many rows and register-blocked
//!   AVX-512 tiles for few rows, bias and activation in one parallel pass;
//! - [`attention`]: softmax attention reading heads in place (grouped-query, causal);
//! - [`patch`]: the ViT's patch unfolding, a contiguous copy per patch row;
//! - [`norm`]: LayerNorm and RMSNorm over 16-lane reductions;
//! - [`rope`]: rotary position embedding of rows of heads;
//! - [`bf16`]: the opt-in bf16 backbone's products (AMX, AVX512-BF16 or FMA, chosen at
//!   run time; [`amx`] holds the tile code);
//! - [`int8`]: the opt-in int8 backbone's products (AVX512-VNNI, AVX2 or scalar, chosen at
//!   run time, bit-identical to each other);
//! - [`math`]: the vectorised `exp`, `erf` and lane reductions the others share.
//!
//! Every public function checks the lengths and layouts it is given (and panics on a
//! mismatch, a bug in the caller) before any `unsafe` code reads the slices; every
//! `unsafe` block says why it is sound.
//!
//! Adding a kernel: a file here with its own unit test against a naive definition, a
//! `pub mod` line below, a micro-benchmark row in `bench/src/kernels.rs`, and the layer
//! in `crate::nn` that calls it in [`Mode::Kernel`](crate::nn::Mode::Kernel).

/// `$vis fn $name(args) -> R` that runs `$body(args)` compiled for AVX-512 or AVX2 + FMA
/// when the CPU has them (detected at run time), and for the build's baseline otherwise.
/// `$body` must be `#[inline(always)]` so each copy is vectorised for its own target.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)? => $body:ident) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            {
                /// # Safety
                /// The CPU has AVX-512F and FMA.
                #[target_feature(enable = "avx512f,fma")]
                unsafe fn v4($($a: $t),*) $(-> $r)? {
                    $body($($a),*)
                }
                /// # Safety
                /// The CPU has AVX2 and FMA.
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($a: $t),*) $(-> $r)? {
                    $body($($a),*)
                }
                if is_x86_feature_detected!("avx512f") {
                    // SAFETY: the features were detected at run time.
                    return unsafe { v4($($a),*) };
                }
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    // SAFETY: the features were detected at run time.
                    return unsafe { v3($($a),*) };
                }
            }
            $body($($a),*)
        }
    };
}

/// A family of kernels for one product, fastest first, of which a CPU runs some: how the
/// reduced-precision modes choose theirs at run time and let a test or a comparison force one.
pub trait KernelFamily: Copy + PartialEq + 'static {
    /// Every kernel, fastest first; the last runs everywhere.
    const ALL: &'static [Self];
    /// The environment variable that names a kernel to use instead of the fastest.
    const FORCE_ENV: &'static str;
    /// What the family is, in errors (`a bf16 kernel`).
    const WHAT: &'static str;
    /// Whether this CPU (and OS) runs the kernel.
    fn available(self) -> bool;
    /// The kernel's name in labels and in [`Self::FORCE_ENV`].
    fn name(self) -> &'static str;

    /// The kernel [`Self::FORCE_ENV`] names, if it is set: an error names an unknown kernel
    /// or one this CPU does not run.
    fn forced_kernel() -> Result<Option<Self>, String> {
        let Some(v) = std::env::var_os(Self::FORCE_ENV) else { return Ok(None) };
        let v = v.to_string_lossy();
        let names: Vec<&str> = Self::ALL.iter().map(|k| k.name()).collect();
        let k = Self::ALL
            .iter()
            .copied()
            .find(|k| k.name() == v)
            .ok_or_else(|| format!("{}={v}: not {} ({})", Self::FORCE_ENV, Self::WHAT, names.join(", ")))?;
        if !k.available() {
            return Err(format!("{}={v}: this CPU does not run that kernel", Self::FORCE_ENV));
        }
        Ok(Some(k))
    }

    /// The forced kernel when this CPU runs it, else the fastest this CPU runs.
    fn choose() -> Self {
        match Self::forced_kernel() {
            Ok(Some(k)) => k,
            _ => Self::ALL.iter().copied().find(|k| k.available()).unwrap_or(Self::ALL[Self::ALL.len() - 1]),
        }
    }
}

pub mod amx;
pub mod attention;
pub mod bf16;
pub mod int8;
pub mod linear;
pub mod math;
pub mod norm;
pub mod patch;
pub mod rope;
pub mod softmax;

pub use attention::{attention, packed_self_attention, HeadLayout};
pub use linear::{linear, linear_bf16, linear_in_samples, linear_int8, Act};
pub use norm::{layer_norm, rms_norm};
pub use rope::rope_rows;
