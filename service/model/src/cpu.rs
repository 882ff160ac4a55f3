//! CPU fast paths for the linear layers, exact in what they compute (the same f32 dot
//! products, summed in another order):
//!
//! - many rows (CLIP, LCVR): one `gemm` call, then bias and activation in one parallel
//!   pass, instead of candle's zero-filled matmul, a broadcast add and two or three
//!   single-threaded element-wise passes;
//! - few rows (the denoiser's 16-token sequences): `gemm` repacks the whole weight on
//!   every call, which costs more than the product itself; register-blocked AVX-512 tiles
//!   that read each weight row once, parallel over output features, do not.
//!
//! Also softmax attention, LayerNorm and RMSNorm over 16-lane reductions. Other devices
//! (CUDA), and CPU with [`set_kernels`]`(false)`, use candle's ops.

use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::{CpuStorage, Storage, Tensor};
use rayon::prelude::*;

/// `$vis fn $name(args) -> R` that runs `$body(args)` compiled for AVX-512 or AVX2 + FMA
/// when the CPU has them (detected at run time), and for the build's baseline otherwise.
/// `$body` must be `#[inline(always)]` so each copy is vectorised for its own target.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)? => $body:ident) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,fma")]
                unsafe fn v4($($a: $t),*) $(-> $r)? {
                    $body($($a),*)
                }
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

static KERNELS: AtomicBool = AtomicBool::new(true);

/// Turn this module's kernels off (or back on) for the whole process. Off, every layer runs
/// candle's portable ops on CPU too: the code path other devices (CUDA) take, which the
/// golden tests can then check on a machine without a GPU. On by default.
pub fn set_kernels(enabled: bool) {
    KERNELS.store(enabled, Ordering::Relaxed);
}

/// Whether the CPU kernels are in use (see [`set_kernels`]).
pub fn kernels_enabled() -> bool {
    KERNELS.load(Ordering::Relaxed)
}

/// Run `f` on the contiguous f32 data of a CPU tensor; `None` on other devices, dtypes or
/// layouts, and when the kernels are off: the caller then uses candle's ops.
pub fn with_cpu_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    if !kernels_enabled() {
        return None;
    }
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
    bias_act(&mut y, n, b, act);
    y
}

/// [`linear`] with bf16 inputs on AMX tiles (f32 sums): see [`crate::amx`].
pub fn linear_bf16(
    x: &[f32],
    rows: usize,
    k: usize,
    w: &crate::amx::PackedBf16,
    b: Option<&[f32]>,
    act: Act,
) -> Vec<f32> {
    let mut y = crate::amx::matmul(x, rows, k, w);
    bias_act(&mut y, w.n(), b, act);
    y
}

/// `y = act(y + b)` over rows of `n`, in one parallel pass.
fn bias_act(y: &mut [f32], n: usize, b: Option<&[f32]>, act: Act) {
    if b.is_none() && act == Act::None {
        return;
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
                Act::QuickGelu => {
                    let mut t = [0f32; 256];
                    for c in row.chunks_mut(256) {
                        let t = &mut t[..c.len()];
                        for (ti, &z) in t.iter_mut().zip(c.iter()) {
                            *ti = -1.702 * z;
                        }
                        exp_in_place(t);
                        for (z, &e) in c.iter_mut().zip(t.iter()) {
                            *z /= 1.0 + e;
                        }
                    }
                }
                Act::GeluErf => row.iter_mut().for_each(|z| *z = 0.5 * *z * (1.0 + erf(*z / std::f32::consts::SQRT_2))),
            }
        }
    });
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

multiversion!(
    /// Output features `n0..n0 + out.len() / rows` (stored transposed: feature-major),
    /// one dot product at a time (CPUs without AVX-512).
    fn block_fallback(x: &[f32], rows: usize, k: usize, w: &[f32], out: &mut [f32], n0: usize) => block_generic
);

#[inline(always)]
fn block_generic(x: &[f32], rows: usize, k: usize, w: &[f32], out: &mut [f32], n0: usize) {
    for (j, o) in out.chunks_exact_mut(rows).enumerate() {
        let wr = &w[(n0 + j) * k..(n0 + j + 1) * k];
        for (r, v) in o.iter_mut().enumerate() {
            *v = dot(&x[r * k..(r + 1) * k], wr);
        }
    }
}

/// AVX-512 tiles of `F` features by `R` rows: `F * R` independent accumulators, so the
/// FMA units are not left waiting on one dependency chain per dot product (a single
/// 16-lane accumulator runs at a quarter of the FMA rate), and each loaded weight vector
/// serves `R` rows.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// Dot products of weight rows `w[f]` with input rows `x[r]`, all `k` long.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile<const F: usize, const R: usize>(w: [*const f32; F], x: [*const f32; R], k: usize) -> [[f32; R]; F] {
        let mut acc = [[_mm512_setzero_ps(); R]; F];
        let mut i = 0;
        // SAFETY (whole body): every pointer addresses a row of at least `k` floats; the
        // full loads stay below `k`, and the tail load is masked to the remaining lanes.
        while i + 16 <= k {
            let xv: [__m512; R] = std::array::from_fn(|r| unsafe { _mm512_loadu_ps(x[r].add(i)) });
            for f in 0..F {
                let wv = unsafe { _mm512_loadu_ps(w[f].add(i)) };
                for r in 0..R {
                    acc[f][r] = _mm512_fmadd_ps(wv, xv[r], acc[f][r]);
                }
            }
            i += 16;
        }
        if i < k {
            let m: __mmask16 = (1u32 << (k - i)) as u16 - 1;
            let xv: [__m512; R] = std::array::from_fn(|r| unsafe { _mm512_maskz_loadu_ps(m, x[r].add(i)) });
            for f in 0..F {
                let wv = unsafe { _mm512_maskz_loadu_ps(m, w[f].add(i)) };
                for r in 0..R {
                    acc[f][r] = _mm512_fmadd_ps(wv, xv[r], acc[f][r]);
                }
            }
        }
        let mut out = [[0f32; R]; F];
        for f in 0..F {
            for r in 0..R {
                out[f][r] = _mm512_reduce_add_ps(acc[f][r]);
            }
        }
        out
    }

    /// Features `n0 .. n0 + out.len() / rows`, written feature-major into `out`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block(x: &[f32], rows: usize, k: usize, w: &[f32], out: &mut [f32], n0: usize) {
        const F: usize = 4;
        const R: usize = 4;
        let nf = out.len() / rows;
        assert!(x.len() >= rows * k && w.len() >= (n0 + nf) * k, "operands shorter than their shapes");
        let xr = |r: usize| x[r * k..].as_ptr();
        let wr = |f: usize| w[(n0 + f) * k..].as_ptr();
        let mut f = 0;
        while f < nf {
            let fw = (nf - f).min(F);
            let mut r = 0;
            while r < rows {
                let rw = (rows - r).min(R);
                // SAFETY: rows r..r+rw of x and features f..f+fw of w exist (checked above).
                unsafe {
                    if fw == F && rw == R {
                        let t = tile::<F, R>(std::array::from_fn(|a| wr(f + a)), std::array::from_fn(|b| xr(r + b)), k);
                        for a in 0..F {
                            out[(f + a) * rows + r..][..R].copy_from_slice(&t[a]);
                        }
                    } else {
                        for a in 0..fw {
                            for b in 0..rw {
                                out[(f + a) * rows + r + b] = tile::<1, 1>([wr(f + a)], [xr(r + b)], k)[0][0];
                            }
                        }
                    }
                }
                r += rw;
            }
            f += fw;
        }
    }
}

fn small_rows(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize) -> Vec<f32> {
    // Feature-major scratch (n, rows) so each task owns a contiguous slice.
    let mut t = vec![0f32; n * rows];
    let per = 16usize;
    #[cfg(target_arch = "x86_64")]
    let v4 = is_x86_feature_detected!("avx512f");
    t.par_chunks_mut(per * rows).enumerate().for_each(|(ci, out)| {
        let n0 = ci * per;
        #[cfg(target_arch = "x86_64")]
        if v4 {
            // SAFETY: the feature was detected at run time.
            return unsafe { avx512::block(x, rows, k, w, out, n0) };
        }
        block_fallback(x, rows, k, w, out, n0)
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
        for (rows, k, n) in [(5, 37, 19), (16, 512, 70), (32, 100, 37), (33, 64, 130), (200, 96, 48)] {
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

// ------------------------------------------------------------------------------------
// exp, softmax and attention
// ------------------------------------------------------------------------------------

/// `exp(x)`, Cephes' single-precision polynomial (relative error about 1e-7), written so
/// that it vectorises; `exp_in_place` picks AVX-512 or AVX2 at run time.
#[inline(always)]
fn expf_poly(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    let fx = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - fx * 0.693_359_4 - fx * -2.121_944_4e-4;
    let z = r * r;
    let p = ((((1.987_569_1e-4f32 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 0.166_666_65)
        * r
        + 0.5;
    let y = p * z + r + 1.0;
    // 2^fx without a float-to-int cast: `fx` is a small integer, so adding 1.5 * 2^23
    // leaves it in the low mantissa bits (two's complement once the constant's bits are
    // taken away). A saturating `as i32` cast would not vectorise, and this stays
    // defined for NaN.
    let n = (fx + 12_582_912.0).to_bits().wrapping_sub(0x4B40_0000);
    y * f32::from_bits(n.wrapping_add(127) << 23)
}

#[inline(always)]
fn exp_body(xs: &mut [f32]) {
    for x in xs {
        *x = expf_poly(*x);
    }
}

multiversion!(
    /// `x = exp(x)` element-wise.
    pub fn exp_in_place(xs: &mut [f32]) => exp_body
);

/// Largest value, over 16 independent lanes (a serial fold is one dependency chain).
#[inline(always)]
fn max_lanes(xs: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 16];
    let (c, r) = xs.as_chunks::<16>();
    for x in c {
        for l in 0..16 {
            acc[l] = acc[l].max(x[l]);
        }
    }
    r.iter().chain(acc.iter()).copied().fold(f32::NEG_INFINITY, f32::max)
}

/// Sum over 16 independent lanes.
#[inline(always)]
fn sum_lanes(xs: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (c, r) = xs.as_chunks::<16>();
    for x in c {
        for l in 0..16 {
            acc[l] += x[l];
        }
    }
    acc.iter().sum::<f32>() + r.iter().sum::<f32>()
}

/// In-place softmax of the first `valid` entries of each `sk`-long row; the rest (masked)
/// become 0. `causal` rows `i` keep `i + 1` entries.
#[inline(always)]
fn softmax_rows_body(scores: &mut [f32], sk: usize, causal: bool) {
    for (i, row) in scores.chunks_exact_mut(sk).enumerate() {
        let valid = if causal { (i + 1).min(sk) } else { sk };
        let m = max_lanes(&row[..valid]);
        for v in &mut row[..valid] {
            *v = expf_poly(*v - m);
        }
        let inv = 1.0 / sum_lanes(&row[..valid]);
        for v in &mut row[..valid] {
            *v *= inv;
        }
        row[valid..].fill(0.0);
    }
}

multiversion!(fn softmax_rows(scores: &mut [f32], sk: usize, causal: bool) => softmax_rows_body);

// ------------------------------------------------------------------------------------
// normalisation
// ------------------------------------------------------------------------------------

/// LayerNorm of each `d`-wide row: two-pass mean and variance (as PyTorch), over lanes.
#[inline(always)]
fn layer_norm_body(x: &[f32], y: &mut [f32], d: usize, w: &[f32], b: &[f32], eps: f32) {
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let mean = sum_lanes(xr) / d as f32;
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = v - mean;
        }
        let var = dot(yr, yr) / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for ((o, &g), &bb) in yr.iter_mut().zip(w).zip(b) {
            *o = (*o * inv).mul_add(g, bb);
        }
    }
}

/// RMSNorm of each `d`-wide row: `x * rsqrt(mean(x^2) + eps) * w`.
#[inline(always)]
fn rms_norm_body(x: &[f32], y: &mut [f32], d: usize, w: &[f32], eps: f32) {
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let ms = dot(xr, xr) / d as f32;
        let inv = 1.0 / (ms + eps).sqrt();
        for ((o, &v), &g) in yr.iter_mut().zip(xr).zip(w) {
            *o = v * inv * g;
        }
    }
}

multiversion!(fn layer_norm_rows(x: &[f32], y: &mut [f32], d: usize, w: &[f32], b: &[f32], eps: f32) => layer_norm_body);
multiversion!(fn rms_norm_rows(x: &[f32], y: &mut [f32], d: usize, w: &[f32], eps: f32) => rms_norm_body);

/// Rows per parallel task: about 16 K values.
fn norm_chunk(d: usize) -> usize {
    d * (16_384 / d.max(1)).max(1)
}

/// LayerNorm over the last dimension of `x` (rows of `d`), weight `w`, bias `b`.
pub fn layer_norm(x: &[f32], d: usize, w: &[f32], b: &[f32], eps: f32) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    let c = norm_chunk(d);
    y.par_chunks_mut(c).zip(x.par_chunks(c)).for_each(|(y, x)| layer_norm_rows(x, y, d, w, b, eps));
    y
}

/// RMSNorm over the last dimension of `x` (rows of `d`), weight `w`.
pub fn rms_norm(x: &[f32], d: usize, w: &[f32], eps: f32) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    let c = norm_chunk(d);
    y.par_chunks_mut(c).zip(x.par_chunks(c)).for_each(|(y, x)| rms_norm_rows(x, y, d, w, eps));
    y
}

#[cfg(test)]
mod norm_tests {
    use super::*;

    #[test]
    fn norms_match_their_definitions_in_f64() {
        let mut rng = crate::rng::SeededRng::new(5);
        for d in [7usize, 16, 33, 768] {
            let rows = 5;
            let x: Vec<f32> = rng.normals(rows * d).iter().map(|v| v * 3.0 + 1.5).collect();
            let w = rng.normals(d);
            let b = rng.normals(d);
            let ln = layer_norm(&x, d, &w, &b, 1e-5);
            let rms = rms_norm(&x, d, &w, 1e-6);
            for r in 0..rows {
                let xr: Vec<f64> = x[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
                let m = xr.iter().sum::<f64>() / d as f64;
                let var = xr.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / d as f64;
                let ms = xr.iter().map(|v| v * v).sum::<f64>() / d as f64;
                for i in 0..d {
                    let want_ln = (xr[i] - m) / (var + 1e-5).sqrt() * w[i] as f64 + b[i] as f64;
                    let want_rms = xr[i] / (ms + 1e-6).sqrt() * w[i] as f64;
                    assert!((ln[r * d + i] as f64 - want_ln).abs() < 1e-5, "ln d={d} r={r} i={i}");
                    assert!((rms[r * d + i] as f64 - want_rms).abs() < 1e-5, "rms d={d} r={r} i={i}");
                }
            }
        }
    }
}

/// Where the heads of q, k or v live: element `(b, h, s, d)` is at
/// `offset + b * batch_stride + h * head_stride + s * row_stride + d`.
#[derive(Debug, Clone, Copy)]
pub struct HeadLayout {
    pub offset: usize,
    pub batch_stride: usize,
    pub head_stride: usize,
    pub row_stride: usize,
}

struct SendPtr(*mut f32);
// SAFETY: every task writes a disjoint set of output elements (its own batch and head).
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// Multi-head attention `softmax(q k^T * scale [+ causal mask]) v`, read in place and
/// written as `(batch, sq, heads * hd)`. Query head `h` uses kv head `h / (heads /
/// kv_heads)` (grouped-query attention when `kv_heads < heads`).
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: (&[f32], HeadLayout),
    k: (&[f32], HeadLayout),
    v: (&[f32], HeadLayout),
    batch: usize,
    heads: usize,
    kv_heads: usize,
    sq: usize,
    sk: usize,
    hd: usize,
    scale: f32,
    causal: bool,
) -> Vec<f32> {
    let d_out = heads * hd;
    let mut out = vec![0f32; batch * sq * d_out];
    let dst = SendPtr(out.as_mut_ptr());
    let rep = heads / kv_heads;
    (0..batch * heads).into_par_iter().for_each_init(
        || vec![0f32; sq * sk],
        |scores, task| {
            let (b, h) = (task / heads, task % heads);
            let kvh = h / rep;
            let at = |(_, l): (&[f32], HeadLayout), head: usize| l.offset + b * l.batch_stride + head * l.head_stride;
            let (qo, ko, vo) = (at(q, h), at(k, kvh), at(v, kvh));
            // SAFETY: offsets and strides stay inside q, k and v (the callers build them
            // from the tensors' shapes); the output block (b, :, h*hd..(h+1)*hd) belongs to
            // this task alone.
            unsafe {
                gemm::gemm(
                    sq,
                    sk,
                    hd,
                    scores.as_mut_ptr(),
                    1,
                    sk as isize,
                    false,
                    q.0.as_ptr().add(qo),
                    1,
                    q.1.row_stride as isize,
                    k.0.as_ptr().add(ko),
                    k.1.row_stride as isize,
                    1,
                    0.0f32,
                    scale,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
            softmax_rows(scores, sk, causal);
            let dst = &dst;
            unsafe {
                gemm::gemm(
                    sq,
                    hd,
                    sk,
                    dst.0.add(b * sq * d_out + h * hd),
                    1,
                    d_out as isize,
                    false,
                    scores.as_ptr(),
                    1,
                    sk as isize,
                    v.0.as_ptr().add(vo),
                    1,
                    v.1.row_stride as isize,
                    0.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        },
    );
    out
}

/// Self-attention over packed `[q | k | v]` rows, `(batch, s, 3 d)`, as produced by one
/// fused projection; scale `1 / sqrt(head_dim)`.
pub fn packed_self_attention(qkv: &[f32], batch: usize, s: usize, d: usize, heads: usize, causal: bool) -> Vec<f32> {
    let hd = d / heads;
    let lay = |offset| HeadLayout { offset, batch_stride: s * 3 * d, head_stride: hd, row_stride: 3 * d };
    let scale = (hd as f32).powf(-0.5);
    attention((qkv, lay(0)), (qkv, lay(d)), (qkv, lay(2 * d)), batch, heads, heads, s, s, hd, scale, causal)
}

#[cfg(test)]
mod attn_tests {
    use super::*;

    #[test]
    fn exp_is_accurate() {
        for i in -2000..2000 {
            let x = i as f32 * 0.043;
            let (a, b) = (expf_poly(x), x.exp());
            assert!(((a - b) / b).abs() < 3e-7, "exp({x}) = {a} vs {b}");
        }
        assert_eq!(expf_poly(-1e30), expf_poly(-87.3));
        assert!(expf_poly(-87.3) < 1e-37);
    }

    /// Naive attention over (b, h, s, d) contiguous q, k, v.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        b: usize,
        h: usize,
        kvh: usize,
        sq: usize,
        sk: usize,
        hd: usize,
        causal: bool,
    ) -> Vec<f32> {
        let mut out = vec![0f32; b * sq * h * hd];
        let rep = h / kvh;
        for bi in 0..b {
            for hi in 0..h {
                let kh = hi / rep;
                for i in 0..sq {
                    let lim = if causal { i + 1 } else { sk };
                    let s: Vec<f64> = (0..lim)
                        .map(|j| {
                            (0..hd)
                                .map(|d| {
                                    q[((bi * h + hi) * sq + i) * hd + d] as f64
                                        * k[((bi * kvh + kh) * sk + j) * hd + d] as f64
                                })
                                .sum::<f64>()
                                / (hd as f64).sqrt()
                        })
                        .collect();
                    let m = s.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for d in 0..hd {
                        let o: f64 = (0..lim).map(|j| e[j] / z * v[((bi * kvh + kh) * sk + j) * hd + d] as f64).sum();
                        out[(bi * sq + i) * h * hd + hi * hd + d] = o as f32;
                    }
                }
            }
        }
        out
    }

    #[test]
    fn attention_matches_a_naive_one_with_gqa_and_causal_mask() {
        let mut rng = crate::rng::SeededRng::new(11);
        for (b, h, kvh, sq, sk, hd, causal) in
            [(2, 4, 4, 7, 7, 8, true), (1, 6, 2, 5, 9, 4, false), (3, 2, 1, 11, 11, 16, false)]
        {
            let q = rng.normals(b * h * sq * hd);
            let k = rng.normals(b * kvh * sk * hd);
            let v = rng.normals(b * kvh * sk * hd);
            let lay = |heads: usize, s: usize| HeadLayout {
                offset: 0,
                batch_stride: heads * s * hd,
                head_stride: s * hd,
                row_stride: hd,
            };
            let got = attention(
                (&q, lay(h, sq)),
                (&k, lay(kvh, sk)),
                (&v, lay(kvh, sk)),
                b,
                h,
                kvh,
                sq,
                sk,
                hd,
                1.0 / (hd as f32).sqrt(),
                causal,
            );
            let want = naive(&q, &k, &v, b, h, kvh, sq, sk, hd, causal);
            let d = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(d < 1e-5, "{b} {h} {kvh} {sq} {sk} {hd} {causal}: {d}");
        }
    }
}
