//! CPU fast paths for the linear layers, exact in what they compute (the same f32 dot
//! products, summed in another order):
//!
//! - many rows (CLIP, LCVR): one `gemm` call whose destination is pre-filled with the
//!   bias, then the activation in one parallel pass, instead of candle's zero-filled
//!   matmul, a broadcast add and two or three single-threaded element-wise passes;
//! - few rows (the denoiser's 16-token sequences): `gemm` repacks the whole weight on
//!   every call, which costs more than the product itself; a memory-bound kernel that
//!   reads each weight row once, parallel over output features, does not.
//!
//! Other devices (CUDA) use candle's ops.

use candle_core::{CpuStorage, Storage, Tensor};
use rayon::prelude::*;

/// Element-wise activation fused after a linear layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    None,
    /// `x * sigmoid(1.702 x)` (CLIP).
    QuickGelu,
    /// The exact erf GELU.
    GeluErf,
}

/// Rows at or below this use the weight-streaming kernel.
const SMALL_ROWS: usize = 32;

/// Run `f` on the contiguous f32 data of a CPU tensor; `None` on other devices, dtypes or
/// layouts.
pub fn with_cpu_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(CpuStorage::F32(v)) => {
            let (start, end) = layout.contiguous_offsets()?;
            Some(f(&v[start..end]))
        }
        _ => None,
    }
}

/// `y = act(x W^T + b)` for `x` (rows, k), `w` (n, k) row-major, `b` (n).
pub fn linear(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize, b: Option<&[f32]>, act: Act) -> Vec<f32> {
    let mut y = if rows <= SMALL_ROWS { small_rows(x, rows, k, w, n) } else { gemm_rows(x, rows, k, w, n) };
    if b.is_none() && act == Act::None {
        return y;
    }
    let rows_per_task = (4096 / n).max(1);
    y.par_chunks_mut(n * rows_per_task).for_each(|c| {
        for row in c.chunks_exact_mut(n) {
            if let Some(b) = b {
                for (v, bb) in row.iter_mut().zip(b) {
                    *v += bb;
                }
            }
            match act {
                Act::None => {}
                Act::QuickGelu => row.iter_mut().for_each(|z| *z *= 1.0 / (1.0 + (-1.702 * *z).exp())),
                Act::GeluErf => row.iter_mut().for_each(|z| *z = 0.5 * *z * (1.0 + erf(*z / std::f32::consts::SQRT_2))),
            }
        }
    });
    y
}

fn gemm_rows(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize) -> Vec<f32> {
    let mut y: Vec<f32> = Vec::with_capacity(rows * n);
    let threads = rayon::current_num_threads();
    let par = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: dst has rows*n capacity and read_dst = false, so gemm only writes it; the
    // strides describe x (rows x k, row-major), W^T (k x n) read from W (n x k) and y.
    unsafe {
        gemm::gemm(
            rows,
            n,
            k,
            y.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        );
        y.set_len(rows * n);
    }
    y
}

/// Dot product with 16 independent lanes (vectorises; order differs from a serial sum).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (ca, ra) = a.as_chunks::<16>();
    let (cb, rb) = b.as_chunks::<16>();
    for (x, y) in ca.iter().zip(cb) {
        for l in 0..16 {
            acc[l] = x[l].mul_add(y[l], acc[l]);
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s = x.mul_add(*y, s);
    }
    s
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn block_avx512(x: &[f32], rows: usize, k: usize, w: &[f32], out: &mut [f32], n0: usize, n: usize) {
    block_generic(x, rows, k, w, out, n0, n)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_avx2(x: &[f32], rows: usize, k: usize, w: &[f32], out: &mut [f32], n0: usize, n: usize) {
    block_generic(x, rows, k, w, out, n0, n)
}

/// Output features `n0..n0 + out.len() / rows` (stored transposed: feature-major).
#[inline(always)]
fn block_generic(x: &[f32], rows: usize, k: usize, w: &[f32], out: &mut [f32], n0: usize, _n: usize) {
    for (j, o) in out.chunks_exact_mut(rows).enumerate() {
        let wr = &w[(n0 + j) * k..(n0 + j + 1) * k];
        for (r, v) in o.iter_mut().enumerate() {
            *v = dot(&x[r * k..(r + 1) * k], wr);
        }
    }
}

fn small_rows(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize) -> Vec<f32> {
    // Feature-major scratch (n, rows) so each task owns a contiguous slice.
    let mut t = vec![0f32; n * rows];
    let per = 16usize;
    #[cfg(target_arch = "x86_64")]
    let (v4, v3) =
        (is_x86_feature_detected!("avx512f"), is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"));
    t.par_chunks_mut(per * rows).enumerate().for_each(|(ci, out)| {
        let n0 = ci * per;
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: the features were detected at run time.
            if v4 {
                return unsafe { block_avx512(x, rows, k, w, out, n0, n) };
            }
            if v3 {
                return unsafe { block_avx2(x, rows, k, w, out, n0, n) };
            }
        }
        block_generic(x, rows, k, w, out, n0, n)
    });
    let mut y = vec![0f32; rows * n];
    for j in 0..n {
        for r in 0..rows {
            y[r * n + j] = t[j * rows + r];
        }
    }
    y
}

/// erf with |error| < 1.2e-7 (Numerical Recipes' erfc Chebyshev fit), f64 inside.
fn erf(x: f32) -> f32 {
    let z = (x as f64).abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    let v = 1.0 - r;
    (if x >= 0.0 { v } else { -v }) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize, b: &[f32]) -> Vec<f32> {
        let mut y = vec![0f32; rows * n];
        for r in 0..rows {
            for j in 0..n {
                let mut s = 0f64;
                for i in 0..k {
                    s += x[r * k + i] as f64 * w[j * k + i] as f64;
                }
                y[r * n + j] = s as f32 + b[j];
            }
        }
        y
    }

    #[test]
    fn both_kernels_match_a_naive_product() {
        let mut rng = crate::rng::SeededRng::new(3);
        for (rows, k, n) in [(5, 37, 19), (16, 512, 70), (33, 64, 130), (200, 96, 48)] {
            let x = rng.normals(rows * k);
            let w = rng.normals(n * k);
            let b = rng.normals(n);
            let want = naive(&x, rows, k, &w, n, &b);
            let got = linear(&x, rows, k, &w, n, Some(&b), Act::None);
            let d = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(d < 1e-4, "{rows}x{k}x{n}: {d}");
        }
    }

    #[test]
    fn activations_match_their_definitions() {
        let x = [-3.0f32, -0.5, 0.0, 0.7, 2.5];
        let w = [1.0f32];
        for (i, &v) in x.iter().enumerate() {
            let qg = linear(&[v], 1, 1, &w, 1, None, Act::QuickGelu)[0];
            assert!((qg - v / (1.0 + (-1.702 * v).exp())).abs() < 1e-7, "{i}");
        }
        // GELU(1) = 0.8413447460685429, GELU(-1) = -0.15865525393145707.
        assert!((linear(&[1.0], 1, 1, &w, 1, None, Act::GeluErf)[0] - 0.841_344_7).abs() < 1e-6);
        assert!((linear(&[-1.0], 1, 1, &w, 1, None, Act::GeluErf)[0] + 0.158_655_25).abs() < 1e-6);
    }
}
