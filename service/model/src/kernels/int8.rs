//! int8 products for the opt-in int8 backbone: weights quantized once per output channel
//! (symmetric, scale `max |w| / 127`), activations per row on every call (scale
//! `max |x| / 127`, stored as `u8` with zero point 128), integer dot products summed exactly
//! in i32, then scaled back to f32. Three kernels compute the same integers, chosen at run
//! time ([`Int8Kernel::best`]):
//!
//! - [`Int8Kernel::Avx512Vnni`]: AVX512-VNNI's `vpdpbusd`, four u8 x i8 products summed into
//!   each i32 lane per instruction (AMD Zen 4 and later, Intel Ice Lake and later);
//! - [`Int8Kernel::Avx2`]: AVX2's `vpsignb`, `vpmaddubsw` and `vpmaddwd` on re-centred
//!   activations, four products per i32 lane as with VNNI and exact (the sign trick keeps
//!   `vpmaddubsw`'s pair sums from saturating), for CPUs without AVX-512;
//! - [`Int8Kernel::Scalar`]: plain integer loops, for any other CPU.
//!
//! Integer sums are exact in any order, so the three give **bit-identical** outputs, and a
//! row's outputs do not depend on the other rows of its batch (its scale is its own). Only
//! the frozen backbone uses this, and only when asked for
//! ([`crate::Backbone::set_precision`]); attention, norms and the policy heads stay f32.

use std::sync::OnceLock;

use rayon::prelude::*;

use super::KernelFamily;

/// Weight columns per panel: one AVX-512 vector of 16 i32 sums.
const PANEL: usize = 16;
/// Columns per task: two panels, so that each broadcast activation feeds two products.
const PAIR: usize = 2 * PANEL;
/// Rows per micro-block: MR accumulators, a weight vector and a broadcast fit the registers.
const MR: usize = 12;
/// Rows per parallel task (a multiple of [`MR`]).
const TASK_ROWS: usize = 8 * MR;
/// The activations' zero point: `u8 = round(x / scale) + 128`.
const ZERO: i32 = 128;

/// Names a kernel the int8 mode must use (`avx512-vnni`, `avx2` or `scalar`) instead of the
/// fastest: how a test or a comparison runs a slower kernel on a CPU that has a faster one.
pub const FORCE_ENV: &str = "LMOE_INT8_KERNEL";

/// The int8 product kernels, fastest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Int8Kernel {
    Avx512Vnni,
    Avx2,
    Scalar,
}

impl Int8Kernel {
    /// Every kernel, fastest first.
    pub const ALL: [Int8Kernel; 3] = [Self::Avx512Vnni, Self::Avx2, Self::Scalar];

    /// Whether this CPU runs the kernel.
    pub fn available(self) -> bool {
        match self {
            Self::Avx512Vnni => has_vnni(),
            Self::Avx2 => has_avx2(),
            Self::Scalar => true,
        }
    }

    /// The kernel the int8 mode runs on (chosen once per process): the one [`FORCE_ENV`]
    /// names when this CPU runs it, else the fastest this CPU runs.
    pub fn best() -> Self {
        static BEST: OnceLock<Int8Kernel> = OnceLock::new();
        *BEST.get_or_init(<Self as KernelFamily>::choose)
    }

    /// The kernel [`FORCE_ENV`] names, if set: an error names an unknown kernel or one this
    /// CPU does not run (what [`crate::Backbone::set_precision`] refuses).
    pub fn forced() -> Result<Option<Self>, String> {
        Self::forced_kernel()
    }

    /// The kernel's name in labels (`lmoe info`, `status`, benchmarks).
    pub fn name(self) -> &'static str {
        match self {
            Self::Avx512Vnni => "avx512-vnni",
            Self::Avx2 => "avx2",
            Self::Scalar => "scalar",
        }
    }
}

impl KernelFamily for Int8Kernel {
    const ALL: &'static [Self] = &Self::ALL;
    const FORCE_ENV: &'static str = FORCE_ENV;
    const WHAT: &'static str = "an int8 kernel";
    fn available(self) -> bool {
        Int8Kernel::available(self)
    }
    fn name(self) -> &'static str {
        Int8Kernel::name(self)
    }
}

#[cfg(target_arch = "x86_64")]
fn has_vnni() -> bool {
    is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vnni")
}
#[cfg(not(target_arch = "x86_64"))]
fn has_vnni() -> bool {
    false
}
#[cfg(target_arch = "x86_64")]
fn has_avx2() -> bool {
    is_x86_feature_detected!("avx2")
}
#[cfg(not(target_arch = "x86_64"))]
fn has_avx2() -> bool {
    false
}

/// A weight `W` (n x k) quantized per output channel and laid out for the kernels: panels of
/// 16 columns; in a panel, for each group of four k, 64 bytes: each column's four weights in
/// turn. Zero-padded to multiples of 32 in n (whole pairs of panels) and 4 in k.
#[derive(Debug, Clone)]
pub struct PackedInt8 {
    n: usize,
    k: usize,
    n_pad: usize,
    k_pad: usize,
    q: Vec<i8>,
    /// Per column: `max |W[c]| / 127` (1 for an all-zero column).
    scales: Vec<f32>,
    /// Per column: the sum of its quantized weights (for the activations' zero point).
    sums: Vec<i32>,
}

impl PackedInt8 {
    pub fn pack(w: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), n * k, "weight is n x k");
        let (n_pad, k_pad) = (n.next_multiple_of(PAIR), k.next_multiple_of(4));
        let scales: Vec<f32> = (0..n)
            .map(|c| {
                let m = w[c * k..(c + 1) * k].iter().fold(0f32, |m, v| m.max(v.abs()));
                if m > 0.0 {
                    m / 127.0
                } else {
                    1.0
                }
            })
            .collect();
        let quant = |c: usize, kk: usize| -> i8 {
            if c >= n || kk >= k {
                return 0;
            }
            (w[c * k + kk] / scales[c]).round().clamp(-127.0, 127.0) as i8
        };
        let mut q = vec![0i8; n_pad * k_pad];
        q.par_chunks_mut(PANEL * k_pad).enumerate().for_each(|(p, panel)| {
            for g in 0..k_pad / 4 {
                for c in 0..PANEL {
                    for j in 0..4 {
                        panel[g * 64 + c * 4 + j] = quant(p * PANEL + c, g * 4 + j);
                    }
                }
            }
        });
        let sums = (0..n).map(|c| (0..k).map(|kk| quant(c, kk) as i32).sum()).collect();
        Self { n, k, n_pad, k_pad, q, scales, sums }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn k(&self) -> usize {
        self.k
    }

    /// The quantized weight back as f32 (n x k): what the integer products multiply by.
    pub fn unpack(&self) -> Vec<f32> {
        let mut w = vec![0f32; self.n * self.k];
        for c in 0..self.n {
            let (p, cc) = (c / PANEL, c % PANEL);
            for kk in 0..self.k {
                let v = self.q[p * PANEL * self.k_pad + (kk / 4) * 64 + cc * 4 + kk % 4];
                w[c * self.k + kk] = v as f32 * self.scales[c];
            }
        }
        w
    }
}

/// Rows of `x` (rows x k) quantized per row: `u8` values (rows_pad x k_pad, padding 128,
/// i.e. zero) and each row's scale.
fn quantize_rows(x: &[f32], rows: usize, k: usize, rows_pad: usize, k_pad: usize) -> (Vec<u8>, Vec<f32>) {
    let mut a = vec![ZERO as u8; rows_pad * k_pad];
    let mut scales = vec![1f32; rows_pad];
    a.par_chunks_mut(k_pad).zip(scales.par_iter_mut()).enumerate().for_each(|(r, (dst, s))| {
        if r < rows {
            *s = quantize_row(&mut dst[..k], &x[r * k..(r + 1) * k]);
        }
    });
    (a, scales)
}

multiversion! {
    /// Quantize one row into `dst`; returns its scale. Compiled for the widest vectors this
    /// CPU has (the same IEEE operations in every lane, so every build quantizes alike).
    fn quantize_row(dst: &mut [u8], src: &[f32]) -> f32 => quantize_row_body
}

/// 1.5 x 2^23: adding and subtracting it rounds an f32 below 2^22 to the nearest integer
/// (ties to even) in plain arithmetic, which vectorizes where `f32::round` is a call.
const ROUND: f32 = 12_582_912.0;

#[inline(always)]
fn quantize_row_body(dst: &mut [u8], src: &[f32]) -> f32 {
    let m = src.iter().fold(0f32, |m, v| m.max(v.abs()));
    let s = if m > 0.0 { m / 127.0 } else { 1.0 };
    let inv = 1.0 / s;
    for (d, &v) in dst.iter_mut().zip(src) {
        let x = (v * inv).clamp(-127.0, 127.0);
        // `x + ROUND` lies in [2^23, 2^24), where consecutive floats are one apart: its bits
        // minus ROUND's are the rounded integer. The same value as `(x + ROUND - ROUND) as
        // i32`, in integer lanes, where `as i32` (saturating, NaN to 0) is scalar code.
        let q = ((x + ROUND).to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
        // NaN (a bug upstream, not a value) quantizes to zero, as the cast did.
        let q = if x.is_nan() { 0 } else { q };
        *d = (q + ZERO) as u8;
    }
    s
}

/// The quantized activations of [`quantize_rows`] back as f32: what the products multiply.
pub fn dequantized_rows(x: &[f32], rows: usize, k: usize) -> Vec<f32> {
    let (a, s) = quantize_rows(x, rows, k, rows, k);
    a.iter().enumerate().map(|(i, &v)| (v as i32 - ZERO) as f32 * s[i / k.max(1)]).collect()
}

/// `x W^T` (rows x n) with int8 products on the [best](Int8Kernel::best) kernel.
pub fn matmul(x: &[f32], rows: usize, k: usize, w: &PackedInt8) -> Vec<f32> {
    matmul_with(Int8Kernel::best(), x, rows, k, w)
}

/// [`matmul`] on a given kernel. Panics if this CPU does not run it.
pub fn matmul_with(kernel: Int8Kernel, x: &[f32], rows: usize, k: usize, w: &PackedInt8) -> Vec<f32> {
    assert!(kernel.available(), "the {} kernel does not run on this CPU", kernel.name());
    assert_eq!(k, w.k, "activation width matches the weight");
    assert_eq!(x.len(), rows * k, "activations are rows x k");
    let (n, k_pad) = (w.n, w.k_pad);
    let rows_pad = rows.next_multiple_of(MR);
    let (a, row_scales) = quantize_rows(x, rows, k, rows_pad, k_pad);
    let signed = if kernel == Int8Kernel::Avx2 { signed_rows(&a) } else { Default::default() };
    let n_pairs = w.n_pad / PAIR;
    let row_tasks = rows_pad.div_ceil(TASK_ROWS);
    // Per padded column: the zero point's share of its sums, and its scale (0 and 1 past n).
    let mut zero_sums = vec![0i32; w.n_pad];
    let mut col_scales = vec![1f32; w.n_pad];
    for c in 0..n {
        (zero_sums[c], col_scales[c]) = (ZERO * w.sums[c], w.scales[c]);
    }
    let mut y: Vec<f32> = Vec::with_capacity(rows * n);
    let y_ptr = y.spare_capacity_mut().as_mut_ptr() as usize;
    (0..row_tasks * n_pairs).into_par_iter().for_each(|t| {
        let (rt, p) = (t / n_pairs, t % n_pairs);
        let pair = &w.q[p * PAIR * k_pad..(p + 1) * PAIR * k_pad];
        let (zs, cs) = (&zero_sums[p * PAIR..(p + 1) * PAIR], &col_scales[p * PAIR..(p + 1) * PAIR]);
        let cols = (n - p * PAIR).min(PAIR);
        let r_end = ((rt + 1) * TASK_ROWS).min(rows_pad);
        let mut block = [0f32; MR * PAIR];
        for r0 in (rt * TASK_ROWS..r_end).step_by(MR) {
            let span = r0 * k_pad..(r0 + MR) * k_pad;
            let a = &a[span.clone()];
            let s = &row_scales[r0..r0 + MR];
            match kernel {
                // SAFETY: the kernel is available (asserted above); the operands are MR rows
                // of k_pad bytes and two panels of k_pad / 4 groups of 64 bytes.
                Int8Kernel::Avx512Vnni => unsafe { block_vnni(a, k_pad, pair, (zs, cs, s), &mut block) },
                // SAFETY: as above, AVX2.
                Int8Kernel::Avx2 => unsafe {
                    block_avx2((&signed.0[span.clone()], &signed.1[span]), k_pad, pair, (zs, cs, s), &mut block)
                },
                Int8Kernel::Scalar => block_scalar(a, k_pad, pair, (zs, cs, s), &mut block),
            }
            for i in 0..MR.min(rows.saturating_sub(r0)) {
                // SAFETY: row r0 + i < rows and columns p*32 .. p*32 + cols < n belong to this
                // task alone; `y` has rows * n capacity and outlives the loop.
                unsafe {
                    let dst = (y_ptr as *mut f32).add((r0 + i) * n + p * PAIR);
                    std::ptr::copy_nonoverlapping(block[i * PAIR..].as_ptr(), dst, cols);
                }
            }
        }
    });
    // SAFETY: every (row, column) of rows x n was written above.
    unsafe { y.set_len(rows * n) };
    y
}

/// What turns a block's integer sums into outputs: per column of the pair its zero-point
/// term (`128 * sum of its weights`) and scale, per row its scale. Every kernel computes
/// `(dot - zero) as f32 * (row_scale * column_scale)`, the same IEEE operations (the AVX2
/// kernel sums `dot - zero` directly from re-centred activations and ignores the term).
type Epilogue<'a> = (&'a [i32], &'a [f32], &'a [f32]);

/// MR rows by a pair of panels in plain integers.
fn block_scalar(a: &[u8], k_pad: usize, pair: &[i8], (zs, cs, rs): Epilogue<'_>, out: &mut [f32; MR * PAIR]) {
    let mut dots = [0i32; MR * PAIR];
    for h in 0..2 {
        let panel = &pair[h * PANEL * k_pad..(h + 1) * PANEL * k_pad];
        for g in 0..k_pad / 4 {
            let wg = &panel[g * 64..(g + 1) * 64];
            for i in 0..MR {
                let ai = &a[i * k_pad + g * 4..i * k_pad + g * 4 + 4];
                for c in 0..PANEL {
                    let s: i32 = (0..4).map(|j| ai[j] as i32 * wg[c * 4 + j] as i32).sum();
                    dots[i * PAIR + h * PANEL + c] += s;
                }
            }
        }
    }
    for i in 0..MR {
        for c in 0..PAIR {
            out[i * PAIR + c] = (dots[i * PAIR + c] - zs[c]) as f32 * (rs[i] * cs[c]);
        }
    }
}

/// MR rows by a pair of panels with `vpdpbusd`: per group of four k, the two panels' 64
/// weight bytes against each row's four activation bytes broadcast (one broadcast, two
/// products), then the epilogue in vectors.
///
/// # Safety
/// The CPU has AVX-512F and AVX512-VNNI.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
unsafe fn block_vnni(a: &[u8], k_pad: usize, pair: &[i8], (zs, cs, rs): Epilogue<'_>, out: &mut [f32; MR * PAIR]) {
    use std::arch::x86_64::*;
    assert!(a.len() >= MR * k_pad && pair.len() >= k_pad * PAIR && k_pad.is_multiple_of(4), "block operands");
    assert!(zs.len() >= PAIR && cs.len() >= PAIR && rs.len() >= MR, "epilogue operands");
    let second = k_pad * PANEL;
    let mut acc = [[_mm512_setzero_si512(); 2]; MR];
    for g in 0..k_pad / 4 {
        // SAFETY: group g's 64 bytes of each panel lie inside the pair (asserted above).
        let (w0, w1) = unsafe {
            (
                _mm512_loadu_si512(pair.as_ptr().add(g * 64).cast()),
                _mm512_loadu_si512(pair.as_ptr().add(second + g * 64).cast()),
            )
        };
        for (i, acc) in acc.iter_mut().enumerate() {
            // SAFETY: row i's bytes 4g .. 4g + 4 lie inside `a` (asserted above).
            let quad = unsafe { a.as_ptr().add(i * k_pad + g * 4).cast::<i32>().read_unaligned() };
            let av = _mm512_set1_epi32(quad);
            acc[0] = _mm512_dpbusd_epi32(acc[0], av, w0);
            acc[1] = _mm512_dpbusd_epi32(acc[1], av, w1);
        }
    }
    for (i, acc) in acc.iter().enumerate() {
        for (h, v) in acc.iter().enumerate() {
            // SAFETY: 16 values at h * 16 of the 32-long epilogue slices and of row i of `out`.
            unsafe {
                let z = _mm512_loadu_si512(zs.as_ptr().add(h * PANEL).cast());
                let scale = _mm512_mul_ps(_mm512_set1_ps(rs[i]), _mm512_loadu_ps(cs.as_ptr().add(h * PANEL)));
                let y = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_sub_epi32(*v, z)), scale);
                _mm512_storeu_ps(out.as_mut_ptr().add(i * PAIR + h * PANEL), y);
            }
        }
    }
}

/// # Safety
/// Never called: [`Int8Kernel::Avx512Vnni`] is unavailable off x86_64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn block_vnni(_: &[u8], _: usize, _: &[i8], _: Epilogue<'_>, _: &mut [f32; MR * PAIR]) {
    unreachable!("AVX512-VNNI is x86_64 only")
}

/// MR rows by a pair of panels with AVX2, on the VNNI layout as it is: per group of four k,
/// each 32-byte half of a panel holds eight columns' four weights, so lane `j` of a vector is
/// column `j`'s dot product over the group, as with `vpdpbusd`. The activations arrive
/// re-centred (`s = u8 - 128`, in `[-127, 127]`) with their magnitudes beside them
/// ([`signed_rows`]); `vpsignb` moves each activation's sign onto the weights and
/// `vpmaddubsw` multiplies `|s|` by them, `|s| * sign(s) * w = s * w`. Its pair sums stay
/// within `2 * 127 * 127 < 2^15`, so it never saturates; `vpmaddwd` by ones widens them
/// to the group's four-product i32 sums. The result is `sum(s * w)`, which is VNNI's
/// `sum(u8 * w) - 128 * sum(w)` exactly: the same integers, the same epilogue.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn block_avx2(
    (s, mag): (&[i8], &[u8]),
    k_pad: usize,
    pair: &[i8],
    (_, cs, rs): Epilogue<'_>,
    out: &mut [f32; MR * PAIR],
) {
    use std::arch::x86_64::*;
    assert!(s.len() >= MR * k_pad && mag.len() >= MR * k_pad, "activation operands");
    assert!(pair.len() >= k_pad * PAIR && k_pad.is_multiple_of(4), "weight operands");
    assert!(cs.len() >= PAIR && rs.len() >= MR, "epilogue operands");
    // AVX2 has 16 vector registers: four rows by one panel (eight accumulators, two weight
    // vectors, two broadcasts, the ones and a product).
    const R: usize = 4;
    let ones = _mm256_set1_epi16(1);
    for h in 0..2 {
        let panel = &pair[h * PANEL * k_pad..(h + 1) * PANEL * k_pad];
        for i0 in (0..MR).step_by(R) {
            let mut acc = [[_mm256_setzero_si256(); 2]; R];
            for g in 0..k_pad / 4 {
                // SAFETY: group g's 64 bytes lie inside the panel (asserted above).
                let w = unsafe {
                    [
                        _mm256_loadu_si256(panel.as_ptr().add(g * 64).cast()),
                        _mm256_loadu_si256(panel.as_ptr().add(g * 64 + 32).cast()),
                    ]
                };
                for (r, acc) in acc.iter_mut().enumerate() {
                    let at = (i0 + r) * k_pad + g * 4;
                    // SAFETY: row i0 + r's bytes 4g .. 4g + 4 lie inside both arrays.
                    let (sv, mv) = unsafe {
                        (
                            _mm256_set1_epi32(s.as_ptr().add(at).cast::<i32>().read_unaligned()),
                            _mm256_set1_epi32(mag.as_ptr().add(at).cast::<i32>().read_unaligned()),
                        )
                    };
                    for (acc, w) in acc.iter_mut().zip(w) {
                        let prod = _mm256_maddubs_epi16(mv, _mm256_sign_epi8(w, sv));
                        *acc = _mm256_add_epi32(*acc, _mm256_madd_epi16(prod, ones));
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                let i = i0 + r;
                for (half, v) in acc.iter().enumerate() {
                    let c0 = h * PANEL + half * 8;
                    // SAFETY: 8 values at c0 of the 32-long scale slice and of row i of `out`.
                    unsafe {
                        let scale = _mm256_mul_ps(_mm256_set1_ps(rs[i]), _mm256_loadu_ps(cs.as_ptr().add(c0)));
                        let y = _mm256_mul_ps(_mm256_cvtepi32_ps(*v), scale);
                        _mm256_storeu_ps(out.as_mut_ptr().add(i * PAIR + c0), y);
                    }
                }
            }
        }
    }
}

/// The AVX2 kernel's activations: each quantized byte re-centred (`u8 - 128`, an i8 in
/// `[-127, 127]`; padding becomes 0) and its magnitude.
fn signed_rows(a: &[u8]) -> (Vec<i8>, Vec<u8>) {
    let s: Vec<i8> = a.iter().map(|&v| (v as i32 - ZERO) as i8).collect();
    let mag = s.iter().map(|v| v.unsigned_abs()).collect();
    (s, mag)
}

/// # Safety
/// Never called: [`Int8Kernel::Avx2`] is unavailable off x86_64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn block_avx2(_: (&[i8], &[u8]), _: usize, _: &[i8], _: Epilogue<'_>, _: &mut [f32; MR * PAIR]) {
    unreachable!("AVX2 is x86_64 only")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shapes() -> [(usize, usize, usize); 7] {
        [(1, 4, 16), (5, 7, 3), (37, 70, 45), (13, 64, 33), (200, 96, 64), (130, 768, 96), (3, 3072, 20)]
    }

    /// Every kernel this CPU runs gives exactly the scalar kernel's outputs (integer sums are
    /// exact), on ragged rows, columns and depth.
    #[test]
    fn every_available_kernel_equals_the_scalar_kernel_bit_for_bit() {
        let mut rng = crate::rng::SeededRng::new(8);
        let mut ran = Vec::new();
        for kernel in Int8Kernel::ALL {
            if !kernel.available() {
                eprintln!("SKIP {}: this CPU does not run it", kernel.name());
                continue;
            }
            ran.push(kernel.name());
            for (rows, k, n) in shapes() {
                let mut x = rng.normals(rows * k);
                x[0] = 40.0; // an outlier: its row's scale is its own
                let p = PackedInt8::pack(&rng.normals(n * k), n, k);
                let got = matmul_with(kernel, &x, rows, k, &p);
                let want = matmul_with(Int8Kernel::Scalar, &x, rows, k, &p);
                assert_eq!(got.len(), rows * n);
                let (g, w): (Vec<u32>, Vec<u32>) =
                    (got.iter().map(|v| v.to_bits()).collect(), want.iter().map(|v| v.to_bits()).collect());
                assert_eq!(g, w, "{}: {rows}x{k}x{n}", kernel.name());
            }
        }
        assert!(ran.contains(&"scalar"), "the fallback always runs");
    }

    /// The products' extremes: every activation at +-127 against every weight at +-127, in
    /// all four sign combinations, so each pair sum of the AVX2 kernel's `vpmaddubsw` is
    /// `+-2 * 127 * 127`, its largest. Every kernel gives the exact integer `k * 127 * 127`
    /// (with its sign) times the scales, bit for bit alike.
    #[test]
    fn the_largest_products_do_not_saturate() {
        let (rows, k, n) = (12, 64, 32);
        for (xs, ws) in [(1.0f32, 1.0f32), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)] {
            let x = vec![xs; rows * k];
            let p = PackedInt8::pack(&vec![ws; n * k], n, k);
            let want = (xs * ws) * (k as f32 * 127.0 * 127.0) * ((1.0f32 / 127.0) * (1.0 / 127.0));
            for kernel in Int8Kernel::ALL.into_iter().filter(|k| k.available()) {
                let got = matmul_with(kernel, &x, rows, k, &p);
                assert!(got.iter().all(|v| (v - want).abs() <= 1e-4 * want.abs()), "{}: {xs} x {ws}", kernel.name());
                assert_eq!(got, matmul_with(Int8Kernel::Scalar, &x, rows, k, &p), "{}", kernel.name());
            }
        }
    }

    /// The row quantizer gives `round_ties_even(x / scale)` clamped to +-127, plus 128, on
    /// ties, the extremes, zero and NaN (which quantizes to zero).
    #[test]
    fn quantizing_rounds_half_to_even_and_clamps() {
        let mut src: Vec<f32> = (-300..=300).map(|i| i as f32 * 0.5).collect(); // every tie
        src.extend([127.0, -127.0, 0.0, -0.0, 126.5, -126.5, 0.49999997, f32::NAN]);
        let mut dst = vec![0u8; src.len()];
        let scale = quantize_row(&mut dst, &src);
        assert_eq!(scale, 150.0 / 127.0, "max |x| / 127");
        for (&v, &d) in src.iter().zip(&dst) {
            let want = if v.is_nan() { 0 } else { (v * (1.0 / scale)).clamp(-127.0, 127.0).round_ties_even() as i32 };
            assert_eq!(d as i32 - ZERO, want, "{v}");
        }
        let mut one = [0u8; 3];
        quantize_row(&mut one, &[1.0, -1.0, 0.5]);
        assert_eq!(one, [255, 1, 192], "the largest value maps to 127, half of it to 64 (63.5, to even)");
    }

    /// The scalar kernel against f64 sums of the dequantized inputs: the integer path
    /// computes exactly the product of the quantized values.
    #[test]
    fn the_products_are_those_of_the_quantized_inputs() {
        let mut rng = crate::rng::SeededRng::new(3);
        for (rows, k, n) in shapes() {
            let x = rng.normals(rows * k);
            let p = PackedInt8::pack(&rng.normals(n * k), n, k);
            let (xq, wq) = (dequantized_rows(&x, rows, k), p.unpack());
            let got = matmul_with(Int8Kernel::Scalar, &x, rows, k, &p);
            for r in 0..rows {
                for c in 0..n {
                    let want: f64 = (0..k).map(|i| xq[r * k + i] as f64 * wq[c * k + i] as f64).sum();
                    let d = (got[r * n + c] as f64 - want).abs();
                    assert!(
                        d <= 1e-5 * (1.0 + want.abs()),
                        "{rows}x{k}x{n} at ({r},{c}): {} vs {want}",
                        got[r * n + c]
                    );
                }
            }
        }
    }

    /// Quantization's own error on Gaussian inputs: within 2% of the f32 product's norm.
    #[test]
    fn int8_products_stay_close_to_f32() {
        let mut rng = crate::rng::SeededRng::new(11);
        let (rows, k, n) = (50, 768, 64);
        let (x, w) = (rng.normals(rows * k), rng.normals(n * k));
        let got = matmul(&x, rows, k, &PackedInt8::pack(&w, n, k));
        let want: Vec<f32> = (0..rows * n).map(|i| (0..k).map(|j| x[i / n * k + j] * w[i % n * k + j]).sum()).collect();
        let cos = super::super::bf16::cosine(&got, &want);
        assert!(cos > 0.9998, "cosine {cos}");
    }

    /// A row's outputs do not depend on the other rows of its batch.
    #[test]
    fn a_rows_outputs_do_not_depend_on_its_batch() {
        let mut rng = crate::rng::SeededRng::new(5);
        let (k, n) = (96, 40);
        let p = PackedInt8::pack(&rng.normals(n * k), n, k);
        let x = rng.normals(30 * k);
        let all = matmul(&x, 30, k, &p);
        for r in [0, 11, 12, 29] {
            let one = matmul(&x[r * k..(r + 1) * k], 1, k, &p);
            assert_eq!(one, all[r * n..(r + 1) * n].to_vec(), "row {r}");
        }
    }

    #[test]
    fn packing_keeps_each_columns_scale_and_zero_columns_stay_zero() {
        let (n, k) = (18, 10);
        let mut w: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.37).sin()).collect();
        w[3 * k..4 * k].fill(0.0);
        let p = PackedInt8::pack(&w, n, k);
        let back = p.unpack();
        for c in 0..n {
            let m = w[c * k..(c + 1) * k].iter().fold(0f32, |m, v| m.max(v.abs()));
            for kk in 0..k {
                assert!((back[c * k + kk] - w[c * k + kk]).abs() <= m / 254.0 + 1e-7, "({c},{kk})");
            }
        }
        assert!(back[3 * k..4 * k].iter().all(|v| *v == 0.0));
    }

    #[test]
    fn the_best_kernel_is_the_first_available_one() {
        let best = Int8Kernel::best();
        assert!(best.available());
        assert_eq!(best, Int8Kernel::ALL.into_iter().find(|k| k.available()).unwrap());
    }
}
