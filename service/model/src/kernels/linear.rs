//! `y = act(x W^T + b)`: many rows through `gemm`, few rows (the denoiser's 16-token
//! sequences, where `gemm` would repack the whole weight on every call) through
//! register-blocked AVX-512 tiles that read each weight row once.

use rayon::prelude::*;

use super::bf16::PackedBf16;
use super::int8::PackedInt8;
use super::math::{dot, erf, exp_in_place};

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

/// `y = act(x W^T + b)` for `x` (rows, k), `w` (n, k) row-major, `b` (n).
///
/// # Panics
/// If a slice's length does not match its shape.
pub fn linear(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize, b: Option<&[f32]>, act: Act) -> Vec<f32> {
    linear_in_samples(x, (rows, rows), k, w, n, b, act)
}

/// [`linear`] of a batch: `rows = (total, per_sample)`, `x` being `total / per_sample`
/// samples of `per_sample` rows each. The kernel is chosen by the rows of one sample, never
/// by the batch, and both kernels sum each output in an order that depends on `k` alone
/// (the weight-streaming tiles and `gemm`'s blocks over k alike), so a sample's outputs are
/// bit-identical whatever else is in its batch and wherever it sits (batch invariance:
/// what lets a served chunk be replayed exactly under any load).
///
/// # Panics
/// If a slice's length does not match its shape.
pub fn linear_in_samples(
    x: &[f32],
    (rows, per_sample): (usize, usize),
    k: usize,
    w: &[f32],
    n: usize,
    b: Option<&[f32]>,
    act: Act,
) -> Vec<f32> {
    assert_eq!(x.len(), rows * k, "x is rows x k");
    assert_eq!(w.len(), n * k, "w is n x k");
    assert!(b.is_none_or(|b| b.len() == n), "b has n values");
    let small = per_sample.min(rows) <= SMALL_ROWS;
    let mut y = if small { small_rows(x, rows, k, w, n) } else { gemm_rows(x, rows, k, w, n) };
    bias_act(&mut y, n, b, act);
    y
}

/// [`linear_in_samples`] with bf16 inputs and f32 sums on this CPU's best bf16 kernel: see
/// [`super::bf16`].
///
/// # Panics
/// If a slice's length does not match its shape.
pub fn linear_bf16(x: &[f32], rows: (usize, usize), k: usize, w: &PackedBf16, b: Option<&[f32]>, act: Act) -> Vec<f32> {
    assert_eq!(k, w.k(), "x is as wide as the weight");
    assert!(b.is_none_or(|b| b.len() == w.n()), "b has n values");
    let mut y = super::bf16::matmul_in_samples(super::bf16::Bf16Kernel::best(), x, rows, k, w);
    bias_act(&mut y, w.n(), b, act);
    y
}

/// `act(x W^T + b)` with int8 products on this CPU's best int8 kernel: see [`super::int8`].
/// Each row is quantized on its own, so a row's outputs do not depend on its batch.
///
/// # Panics
/// If a slice's length does not match its shape.
pub fn linear_int8(x: &[f32], k: usize, w: &PackedInt8, b: Option<&[f32]>, act: Act) -> Vec<f32> {
    assert_eq!(k, w.k(), "x is as wide as the weight");
    assert!(b.is_none_or(|b| b.len() == w.n()), "b has n values");
    let mut y = super::int8::matmul(x, x.len() / k.max(1), k, w);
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
            act_in_place(row, act);
        }
    });
}

/// `y = act(y)` in place: the epilogue of [`linear`] and the forward of [`act_forward`], so
/// the fused and the separate activation compute the same values.
#[inline(always)]
fn act_in_place(y: &mut [f32], act: Act) {
    match act {
        Act::None => {}
        Act::QuickGelu => {
            let mut t = [0f32; 256];
            for c in y.chunks_mut(256) {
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
        Act::GeluErf => y.iter_mut().for_each(|z| *z = 0.5 * *z * (1.0 + erf(*z / std::f32::consts::SQRT_2))),
    }
}

/// `dst (m x n) = lhs (m x k) * rhs (k x n)` through `gemm` on every rayon thread, each
/// operand given by its pointer and (column, row) strides.
///
/// # Safety
/// Every element the strides reach for these sizes lies inside its slice; `dst` has room
/// for `m * n` values and is written only.
unsafe fn product(
    (m, n, k): (usize, usize, usize),
    dst: &mut Vec<f32>,
    lhs: (&[f32], usize, usize),
    rhs: (&[f32], usize, usize),
) {
    let threads = rayon::current_num_threads();
    let par = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the caller's contract; read_dst = false, so dst is only written.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.0.as_ptr(),
            lhs.1 as isize,
            lhs.2 as isize,
            rhs.0.as_ptr(),
            rhs.1 as isize,
            rhs.2 as isize,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        );
        dst.set_len(m * n);
    }
}

/// The gradients of `z = x W^T (+ b)` for `x` (rows, k) and `w` (n, k), from `g` (rows,
/// n), the gradient of `z`: `dx = g W` (rows, k), `dW = g^T x` (n, k) and, with `bias`,
/// `db` = the column sums of `g`. `dx` only `with_dx` (an input that is not trained and
/// not computed from trained tensors, such as frozen features, needs none).
///
/// # Panics
/// If a slice's length does not match its shape.
pub fn linear_backward(
    x: &[f32],
    (rows, k, n): (usize, usize, usize),
    w: &[f32],
    g: &[f32],
    bias: bool,
    with_dx: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Option<Vec<f32>>) {
    assert!(x.len() == rows * k && w.len() == n * k && g.len() == rows * n, "x, w and g match (rows, k, n)");
    let mut dw = Vec::with_capacity(n * k);
    // SAFETY: g is rows x n (row stride n), W is n x k (row stride k), x is rows x k: the
    // strides below stay inside them, and dx, dw have the capacity of their products.
    let dx = with_dx.then(|| {
        let mut dx = Vec::with_capacity(rows * k);
        // SAFETY: as for the first block of this group: the same buffers and layouts.
        unsafe { product((rows, k, n), &mut dx, (g, 1, n), (w, 1, k)) };
        dx
    });
    // SAFETY: as for the first block of this group: the same buffers and layouts.
    unsafe { product((n, k, rows), &mut dw, (g, n, 1), (x, 1, k)) };
    // Summed in f64 (grouped_column_sums): a batch puts thousands of rows into one column
    // sum, and a bias gradient is often a small difference of large terms.
    let db = bias.then(|| grouped_column_sums(g, n, 1, 1));
    (dx, dw, db)
}

/// Column sums of the rows of `g` (rows of `n`) by group: row `r` adds into group
/// `(r / group_rows) % groups`; `(groups, n)`, summed in f64.
///
/// # Panics
/// If `g` is not whole rows of `n`, or `group_rows` is 0.
pub fn grouped_column_sums(g: &[f32], n: usize, group_rows: usize, groups: usize) -> Vec<f32> {
    assert!(n > 0 && g.len().is_multiple_of(n) && group_rows > 0, "g is rows of n, groups of rows");
    let mut s = vec![0f64; groups * n];
    for (r, gr) in g.chunks_exact(n).enumerate() {
        let o = (r / group_rows) % groups * n;
        for (d, &v) in s[o..o + n].iter_mut().zip(gr) {
            *d += v as f64;
        }
    }
    s.into_iter().map(|v| v as f32).collect()
}

/// One block of [`act_backward`].
#[inline(always)]
fn act_backward_body(z: &[f32], g: &[f32], d: &mut [f32], act: Act) {
    match act {
        Act::None => d.copy_from_slice(g),
        Act::GeluErf => {
            let k = 1.0 / (2.0 * std::f32::consts::PI).sqrt();
            for ((d, &z), &g) in d.iter_mut().zip(z).zip(g) {
                let cdf = 0.5 * (1.0 + erf(z / std::f32::consts::SQRT_2));
                *d = g * (cdf + z * k * (-0.5 * z * z).exp());
            }
        }
        Act::QuickGelu => {
            for ((d, &z), &g) in d.iter_mut().zip(z).zip(g) {
                let s = 1.0 / (1.0 + (-1.702 * z).exp());
                *d = g * (s + 1.702 * z * s * (1.0 - s));
            }
        }
    }
}

/// One block of [`act_forward`], in place.
#[inline(always)]
fn act_forward_body(y: &mut [f32], act: Act) {
    act_in_place(y, act)
}

// erf's polynomial uses mul_add: compiled for FMA, not as calls to libm's fmaf.
multiversion!(fn act_backward_block(z: &[f32], g: &[f32], d: &mut [f32], act: Act) => act_backward_body);
multiversion!(fn act_forward_block(y: &mut [f32], act: Act) => act_forward_body);

/// `dz = g * act'(z)`, the gradient through an activation from its input `z`.
pub fn act_backward(z: &[f32], g: &[f32], act: Act) -> Vec<f32> {
    assert_eq!(z.len(), g.len(), "z and g have one value each");
    let c = 16 * 1024;
    let mut dz = vec![0f32; z.len()];
    dz.par_chunks_mut(c)
        .zip(z.par_chunks(c).zip(g.par_chunks(c)))
        .for_each(|(d, (z, g))| act_backward_block(z, g, d, act));
    dz
}

/// `act(z)` element-wise (the activation of [`linear`], on its own).
pub fn act_forward(z: &[f32], act: Act) -> Vec<f32> {
    let mut y = z.to_vec();
    y.par_chunks_mut(16 * 1024).for_each(|b| act_forward_block(b, act));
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

/// A row-major `(rows, n)` output that parallel tasks write into, each its own columns.
#[derive(Clone, Copy)]
struct Columns {
    ptr: *mut f32,
    rows: usize,
    n: usize,
}

// SAFETY: tasks write disjoint columns (see `Columns::set`), and the buffer outlives them.
unsafe impl Send for Columns {}
// SAFETY: as above.
unsafe impl Sync for Columns {}

impl Columns {
    /// Write `v` at `(r, j)`.
    ///
    /// # Safety
    /// `r < rows`, `j < n`, the buffer is alive, and no other task writes column `j`.
    #[inline(always)]
    unsafe fn set(self, r: usize, j: usize, v: f32) {
        debug_assert!(r < self.rows && j < self.n);
        // SAFETY: in bounds by the caller's contract; the column is this task's alone.
        unsafe { *self.ptr.add(r * self.n + j) = v };
    }
}

multiversion!(
    /// Output features `cols.0..cols.1` of every row, one dot product at a time (CPUs
    /// without AVX-512).
    fn block_fallback(x: &[f32], k: usize, w: &[f32], out: Columns, cols: (usize, usize)) => block_generic
);

#[inline(always)]
fn block_generic(x: &[f32], k: usize, w: &[f32], out: Columns, (n0, n1): (usize, usize)) {
    assert!(x.len() >= out.rows * k && w.len() >= n1 * k && n1 <= out.n, "operands shorter than their shapes");
    for j in n0..n1 {
        let wr = &w[j * k..(j + 1) * k];
        for r in 0..out.rows {
            // SAFETY: r < rows and j < n (asserted); the caller gives this task columns n0..n1.
            unsafe { out.set(r, j, dot(&x[r * k..(r + 1) * k], wr)) };
        }
    }
}

/// AVX-512 tiles of `F` features by `R` rows: `F * R` independent accumulators, so the
/// FMA units are not left waiting on one dependency chain per dot product (a single
/// 16-lane accumulator runs at a quarter of the FMA rate), and each loaded weight vector
/// serves `R` rows. Every output is summed in one order whatever the tile (16-lane partial
/// sums over k, then one lane reduction), so a row's outputs do not depend on how many
/// rows there are.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::Columns;

    /// Dot products of weight rows `w[f]` with input rows `x[r]`, all `k` long.
    ///
    /// # Safety
    /// The CPU has AVX-512F, and every pointer addresses at least `k` readable floats.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile<const F: usize, const R: usize>(w: [*const f32; F], x: [*const f32; R], k: usize) -> [[f32; R]; F] {
        let mut acc = [[_mm512_setzero_ps(); R]; F];
        let mut i = 0;
        // Every pointer addresses a row of at least `k` floats (the caller's contract): the
        // full loads below stay under `k`, and the tail loads are masked to what is left.
        while i + 16 <= k {
            // SAFETY: i + 16 <= k floats of each row are readable.
            let xv: [__m512; R] = std::array::from_fn(|r| unsafe { _mm512_loadu_ps(x[r].add(i)) });
            for f in 0..F {
                // SAFETY: as above, for the weight rows.
                let wv = unsafe { _mm512_loadu_ps(w[f].add(i)) };
                for r in 0..R {
                    acc[f][r] = _mm512_fmadd_ps(wv, xv[r], acc[f][r]);
                }
            }
            i += 16;
        }
        if i < k {
            let m: __mmask16 = (1u32 << (k - i)) as u16 - 1;
            // SAFETY: the mask enables only the k - i lanes that are inside each row.
            let xv: [__m512; R] = std::array::from_fn(|r| unsafe { _mm512_maskz_loadu_ps(m, x[r].add(i)) });
            for f in 0..F {
                // SAFETY: as above, for the weight rows.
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

    /// Features `f..f + F` of rows `r..r + R` into `out`.
    ///
    /// # Safety
    /// The CPU has AVX-512F; the rows and features exist in `x`, `w` and `out` (each `k`
    /// wide), and these columns are this task's.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn put<const F: usize, const R: usize>(x: &[f32], k: usize, w: &[f32], out: Columns, f: usize, r: usize) {
        let (wr, xr): ([*const f32; F], [*const f32; R]) = (
            std::array::from_fn(|a| w[(f + a) * k..(f + a + 1) * k].as_ptr()),
            std::array::from_fn(|b| x[(r + b) * k..(r + b + 1) * k].as_ptr()),
        );
        // SAFETY: AVX-512F is enabled; each pointer starts a slice of k floats (bounds
        // checked just above).
        let t = unsafe { tile::<F, R>(wr, xr, k) };
        for (a, col) in t.iter().enumerate() {
            for (b, &v) in col.iter().enumerate() {
                // SAFETY: row r + b and feature f + a exist; the columns are this task's.
                unsafe { out.set(r + b, f + a, v) };
            }
        }
    }

    /// Features `f..f + F` of every row: tiles of 6 rows (4 x 6 accumulators, six input
    /// vectors and one weight vector fill 31 of the 32 registers), then the rows left.
    ///
    /// # Safety
    /// As for [`put`].
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn features<const F: usize>(x: &[f32], k: usize, w: &[f32], out: Columns, f: usize) {
        let mut r = 0;
        while r < out.rows {
            // SAFETY: rows r..r + the tile's exist (r + R <= rows in each arm).
            unsafe {
                match out.rows - r {
                    1 => put::<F, 1>(x, k, w, out, f, r),
                    2 => put::<F, 2>(x, k, w, out, f, r),
                    3 => put::<F, 3>(x, k, w, out, f, r),
                    4 => put::<F, 4>(x, k, w, out, f, r),
                    5 => put::<F, 5>(x, k, w, out, f, r),
                    _ => put::<F, 6>(x, k, w, out, f, r),
                }
            }
            r += (out.rows - r).min(6);
        }
    }

    /// Features `n0..n1` of every row, written into `out`.
    ///
    /// # Safety
    /// The CPU has AVX-512F, and columns `n0..n1` of `out` are this task's. (Slice lengths
    /// are checked here.)
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block(x: &[f32], k: usize, w: &[f32], out: Columns, (n0, n1): (usize, usize)) {
        assert!(x.len() >= out.rows * k && w.len() >= n1 * k && n1 <= out.n, "operands shorter than their shapes");
        let mut f = n0;
        while f < n1 {
            // SAFETY: features f..f + F exist (f + F <= n1 in each arm); the columns are ours.
            unsafe {
                match n1 - f {
                    1 => features::<1>(x, k, w, out, f),
                    2 => features::<2>(x, k, w, out, f),
                    3 => features::<3>(x, k, w, out, f),
                    _ => features::<4>(x, k, w, out, f),
                }
            }
            f += (n1 - f).min(4);
        }
    }
}

/// The weight-streaming product: tasks of 16 output features, each reading its weight
/// rows once per tile of rows and writing its columns of the row-major output in place.
fn small_rows(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize) -> Vec<f32> {
    let mut y = vec![0f32; rows * n];
    let out = Columns { ptr: y.as_mut_ptr(), rows, n };
    let per = 16usize;
    #[cfg(target_arch = "x86_64")]
    let v4 = is_x86_feature_detected!("avx512f");
    (0..n.div_ceil(per)).into_par_iter().for_each(|ci| {
        let cols = (ci * per, ((ci + 1) * per).min(n));
        #[cfg(target_arch = "x86_64")]
        if v4 {
            // SAFETY: the feature was detected at run time; each task writes its own columns
            // of `y`, which outlives the iteration.
            return unsafe { avx512::block(x, k, w, out, cols) };
        }
        block_fallback(x, k, w, out, cols)
    });
    y
}

/// Rows per parallel task of the elementwise kernels below.
const ROWS_PER_TASK: usize = 64;

/// SwiGLU over rows of `[gate | up]`, each `hidden` wide: `silu(gate) * up`, (rows, hidden).
///
/// # Panics
/// If `gu` is not rows of `2 * hidden`.
pub fn swiglu(gu: &[f32], hidden: usize) -> Vec<f32> {
    assert!(hidden > 0 && gu.len().is_multiple_of(2 * hidden), "gu is rows of 2 * hidden");
    let mut y = vec![0f32; gu.len() / 2];
    let rows = ROWS_PER_TASK;
    y.par_chunks_mut(rows * hidden).zip(gu.par_chunks(rows * 2 * hidden)).for_each(|(y, gu)| {
        for (yr, r) in y.chunks_exact_mut(hidden).zip(gu.chunks_exact(2 * hidden)) {
            let (g, u) = r.split_at(hidden);
            for ((y, &g), &u) in yr.iter_mut().zip(g).zip(u) {
                *y = g / (1.0 + (-g).exp()) * u;
            }
        }
    });
    y
}

/// The gradient of [`swiglu`] from `dy` (rows, hidden): `[d gate | d up]` in `gu`'s layout,
/// `d gate = dy u s (1 + g (1 - s))`, `d up = dy g s` with `s = sigmoid(g)`.
///
/// # Panics
/// If the lengths do not match.
pub fn swiglu_backward(gu: &[f32], dy: &[f32], hidden: usize) -> Vec<f32> {
    assert!(hidden > 0 && gu.len() == 2 * dy.len() && dy.len().is_multiple_of(hidden), "gu and dy match");
    let mut d = vec![0f32; gu.len()];
    let rows = ROWS_PER_TASK;
    d.par_chunks_mut(rows * 2 * hidden)
        .zip(gu.par_chunks(rows * 2 * hidden).zip(dy.par_chunks(rows * hidden)))
        .for_each(|(d, (gu, dy))| {
            for ((dr, r), dyr) in
                d.chunks_exact_mut(2 * hidden).zip(gu.chunks_exact(2 * hidden)).zip(dy.chunks_exact(hidden))
            {
                let (g, u) = r.split_at(hidden);
                let (dg, du) = dr.split_at_mut(hidden);
                for i in 0..hidden {
                    let s = 1.0 / (1.0 + (-g[i]).exp());
                    dg[i] = dyr[i] * u[i] * s * (1.0 + g[i] * (1.0 - s));
                    du[i] = dyr[i] * g[i] * s;
                }
            }
        });
    d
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
    fn a_samples_outputs_do_not_depend_on_its_batch() {
        // Sizes on both sides of SMALL_ROWS per sample (the denoiser's 16 tokens, a ViT's
        // 197), batches that cross it in total, the sample at every position.
        let mut rng = crate::rng::SeededRng::new(5);
        for (per, k, n) in [(16usize, 128usize, 128usize), (2, 64, 96), (50, 32, 40), (197, 96, 64)] {
            let w = rng.normals(n * k);
            let b = rng.normals(n);
            let x1 = rng.normals(per * k);
            let alone = linear(&x1, per, k, &w, n, Some(&b), Act::GeluErf);
            for batch in [2usize, 3, 8] {
                for pos in 0..batch {
                    let mut xs = Vec::new();
                    for i in 0..batch {
                        xs.extend(if i == pos { x1.clone() } else { rng.normals(per * k) });
                    }
                    let y = linear_in_samples(&xs, (per * batch, per), k, &w, n, Some(&b), Act::GeluErf);
                    let got = &y[pos * per * n..(pos + 1) * per * n];
                    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(got), bits(&alone), "{per} rows x {k} -> {n}, batch {batch}, at {pos}");
                }
            }
        }
    }

    #[test]
    fn the_portable_weight_streaming_block_matches_a_naive_product() {
        // What CPUs without AVX-512 run (this host may take the AVX-512 tiles instead).
        let mut rng = crate::rng::SeededRng::new(11);
        let (rows, k, n) = (7usize, 37usize, 21usize);
        let (x, w) = (rng.normals(rows * k), rng.normals(n * k));
        let mut y = vec![0f32; rows * n];
        let out = Columns { ptr: y.as_mut_ptr(), rows, n };
        block_fallback(&x, k, &w, out, (0, 16));
        block_fallback(&x, k, &w, out, (16, n));
        let want = naive(&x, rows, k, &w, n, &vec![0.0; n]);
        let d = want.iter().zip(&y).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(d < 1e-4, "{d}");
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

    #[test]
    fn linear_backward_matches_the_definitions() {
        let mut rng = crate::rng::SeededRng::new(17);
        let (rows, k, n) = (37, 19, 23);
        let (x, w, g) = (rng.normals(rows * k), rng.normals(n * k), rng.normals(rows * n));
        let (dx, dw, db) = linear_backward(&x, (rows, k, n), &w, &g, true, true);
        let (dx, db) = (dx.expect("input gradient"), db.expect("bias gradient"));
        assert!(linear_backward(&x, (rows, k, n), &w, &g, false, false).0.is_none());
        for r in 0..rows {
            for i in 0..k {
                let want: f64 = (0..n).map(|o| g[r * n + o] as f64 * w[o * k + i] as f64).sum();
                assert!((dx[r * k + i] as f64 - want).abs() < 1e-4, "dx {r} {i}");
            }
        }
        for o in 0..n {
            for i in 0..k {
                let want: f64 = (0..rows).map(|r| g[r * n + o] as f64 * x[r * k + i] as f64).sum();
                assert!((dw[o * k + i] as f64 - want).abs() < 1e-4, "dw {o} {i}");
            }
            let want: f64 = (0..rows).map(|r| g[r * n + o] as f64).sum();
            assert!((db[o] as f64 - want).abs() < 1e-4, "db {o}");
        }
    }

    #[test]
    fn activation_gradients_match_finite_differences() {
        let z: Vec<f32> = (-40..=40).map(|i| i as f32 * 0.1).collect();
        let g = vec![1.0f32; z.len()];
        for act in [Act::GeluErf, Act::QuickGelu, Act::None] {
            let dz = act_backward(&z, &g, act);
            let h = 1e-3f32;
            let up: Vec<f32> = z.iter().map(|v| v + h).collect();
            let down: Vec<f32> = z.iter().map(|v| v - h).collect();
            let (yu, yd) = (act_forward(&up, act), act_forward(&down, act));
            for i in 0..z.len() {
                let num = (yu[i] - yd[i]) / (2.0 * h);
                assert!((num - dz[i]).abs() < 2e-3, "{act:?} at {}: {num} vs {}", z[i], dz[i]);
            }
            // The standalone activation equals the one fused into `linear`.
            let fused = linear(&z, z.len(), 1, &[1.0], 1, None, act);
            let alone = act_forward(&z, act);
            assert!(fused.iter().zip(&alone).all(|(a, b)| (a - b).abs() < 1e-6), "{act:?}");
        }
    }
}
