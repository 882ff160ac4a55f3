//! bf16 products for the opt-in bf16 backbone: bf16 inputs, f32 sums, on whichever of
//! three kernels this CPU runs best, chosen at run time ([`Bf16Kernel::best`]):
//!
//! - [`Bf16Kernel::Amx`]: Intel AMX tiles (`tdpbf16ps`, [`super::amx`]);
//! - [`Bf16Kernel::Avx512Bf16`]: AVX512-BF16's `vdpbf16ps`, two bf16 products summed into
//!   each f32 lane per instruction (AMD Zen 4 and later, Intel Cooper Lake and later);
//! - [`Bf16Kernel::Widened`]: any other CPU: the same bf16-rounded inputs widened to f32
//!   and multiplied by the f32 kernel ([`super::linear`]), so the bf16 mode runs everywhere
//!   and computes the same products, at f32's speed.
//!
//! Weights are rounded to bf16 once, at load, and stored in one pair-interleaved layout that
//! every kernel reads ([`PackedBf16`]); activations are rounded to bf16 (nearest, ties to
//! even) on every call. Only the frozen backbone uses this, and only when asked for
//! ([`crate::Backbone::set_precision`]); attention, norms and the policy heads stay f32.
//!
//! The kernels sum a value's products in different orders (and `vdpbf16ps` rounds its pair
//! sums its own way), so they agree to f32 rounding, not bit for bit; each is tested against
//! f64 sums of the rounded inputs.

use std::sync::OnceLock;

use rayon::prelude::*;

use super::KernelFamily;

/// One 32-deep slice of k per tile: 16 rows of pairs.
pub(super) const TK: usize = 32;
/// Weight columns per panel: two tiles of 16.
pub(super) const PANEL: usize = 32;

/// Names a kernel the bf16 mode must use (`amx`, `avx512-bf16` or `widened`) instead of the
/// fastest: how a test or a comparison runs a slower kernel on a CPU that has a faster one.
pub const FORCE_ENV: &str = "LMOE_BF16_KERNEL";

/// The bf16 product kernels, fastest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Kernel {
    Amx,
    Avx512Bf16,
    Widened,
}

impl Bf16Kernel {
    /// Every kernel, fastest first.
    pub const ALL: [Bf16Kernel; 3] = [Self::Amx, Self::Avx512Bf16, Self::Widened];

    /// Whether this CPU (and OS) runs the kernel.
    pub fn available(self) -> bool {
        match self {
            Self::Amx => super::amx::available(),
            Self::Avx512Bf16 => avx512_bf16(),
            Self::Widened => true,
        }
    }

    /// The kernel the bf16 mode runs on (chosen once per process): the one
    /// [`FORCE_ENV`] names when this CPU runs it, else the fastest this CPU runs.
    pub fn best() -> Self {
        static BEST: OnceLock<Bf16Kernel> = OnceLock::new();
        *BEST.get_or_init(<Self as KernelFamily>::choose)
    }

    /// The kernel [`FORCE_ENV`] names, if it is set: an error names an unknown kernel or one
    /// this CPU does not run (what [`crate::Backbone::set_precision`] refuses).
    pub fn forced() -> Result<Option<Self>, String> {
        Self::forced_kernel()
    }

    /// The kernel's name in labels (`lmoe info`, `status`, benchmarks).
    pub fn name(self) -> &'static str {
        match self {
            Self::Amx => "amx",
            Self::Avx512Bf16 => "avx512-bf16",
            Self::Widened => "widened",
        }
    }
}

impl KernelFamily for Bf16Kernel {
    const ALL: &'static [Self] = &Self::ALL;
    const FORCE_ENV: &'static str = FORCE_ENV;
    const WHAT: &'static str = "a bf16 kernel";
    fn available(self) -> bool {
        Bf16Kernel::available(self)
    }
    fn name(self) -> &'static str {
        Bf16Kernel::name(self)
    }
}

#[cfg(target_arch = "x86_64")]
fn avx512_bf16() -> bool {
    is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16")
}
#[cfg(not(target_arch = "x86_64"))]
fn avx512_bf16() -> bool {
    false
}

/// `x W^T` (rows x n) with bf16 inputs and f32 sums, on the [best](Bf16Kernel::best) kernel.
pub fn matmul(x: &[f32], rows: usize, k: usize, w: &PackedBf16) -> Vec<f32> {
    matmul_with(Bf16Kernel::best(), x, rows, k, w)
}

/// [`matmul`] on a given kernel. Panics if this CPU does not run it
/// ([`Bf16Kernel::available`]): callers check first.
pub fn matmul_with(kernel: Bf16Kernel, x: &[f32], rows: usize, k: usize, w: &PackedBf16) -> Vec<f32> {
    matmul_in_samples(kernel, x, (rows, rows), k, w)
}

/// [`matmul_with`] of a batch of samples, `rows = (total, per_sample)`: every kernel sums
/// each output over k in an order that does not depend on the rows, and the widened one
/// picks its f32 kernel by the rows of one sample, so a sample's outputs do not depend on
/// its batch (see [`super::linear::linear_in_samples`]).
pub fn matmul_in_samples(
    kernel: Bf16Kernel,
    x: &[f32],
    (rows, per_sample): (usize, usize),
    k: usize,
    w: &PackedBf16,
) -> Vec<f32> {
    assert!(kernel.available(), "the {} kernel does not run on this CPU", kernel.name());
    assert_eq!(k, w.k, "activation width matches the weight");
    assert_eq!(x.len(), rows * k, "activations are rows x k");
    match kernel {
        Bf16Kernel::Amx => super::amx::matmul(x, rows, k, w),
        Bf16Kernel::Avx512Bf16 => dot_pairs(x, rows, k, w),
        Bf16Kernel::Widened => {
            let xr: Vec<f32> = x.iter().map(|&v| from_bf16(to_bf16(v))).collect();
            super::linear::linear_in_samples(&xr, (rows, per_sample), k, w.widened(), w.n, None, super::Act::None)
        }
    }
}

/// Rows of activations per micro-block: 2 x MR accumulators, two weight vectors and a
/// broadcast fit AVX-512's 32 registers.
const MR: usize = 12;
/// Rows per parallel task (a multiple of [`MR`]): its bf16 rows stay in L1/L2 while one
/// weight panel passes over them.
const TASK_ROWS: usize = 10 * MR;

/// The `vdpbf16ps` kernel's driver: tasks of [`TASK_ROWS`] rows by one 32-column panel,
/// each micro-block [`MR`] rows of the panel summed over all of k, then copied into the
/// output's rows and columns that exist.
fn dot_pairs(x: &[f32], rows: usize, k: usize, w: &PackedBf16) -> Vec<f32> {
    let (n, k_pad) = (w.n, w.k_pad);
    let rows_pad = rows.next_multiple_of(MR);
    let a = activations_bf16(x, rows, k, rows_pad, k_pad);
    let n_panels = w.n_pad / PANEL;
    let row_tasks = rows_pad.div_ceil(TASK_ROWS);
    let mut y: Vec<f32> = Vec::with_capacity(rows * n);
    let y_ptr = y.spare_capacity_mut().as_mut_ptr() as usize;
    (0..row_tasks * n_panels).into_par_iter().for_each(|t| {
        let (rt, p) = (t / n_panels, t % n_panels);
        let panel = &w.tiles[p * (k_pad / TK) * 1024..][..(k_pad / TK) * 1024];
        let cols = (n - p * PANEL).min(PANEL);
        let r_end = ((rt + 1) * TASK_ROWS).min(rows_pad);
        let mut block = [0f32; MR * PANEL];
        for r0 in (rt * TASK_ROWS..r_end).step_by(MR) {
            // SAFETY: the kernel is available (asserted by the caller: AVX-512F and
            // AVX512-BF16); the block holds MR rows of k_pad, the panel k_pad/32 tile pairs.
            unsafe { block_avx512(&a[r0 * k_pad..(r0 + MR) * k_pad], k_pad, panel, &mut block) };
            for i in 0..MR.min(rows.saturating_sub(r0)) {
                // SAFETY: row r0 + i < rows and columns p*32 .. p*32 + cols < n of the
                // rows x n output belong to this task alone (tasks split rows by TASK_ROWS
                // and columns by panel); `y` outlives the loop and has rows * n capacity.
                unsafe {
                    let dst = (y_ptr as *mut f32).add((r0 + i) * n + p * PANEL);
                    std::ptr::copy_nonoverlapping(block[i * PANEL..].as_ptr(), dst, cols);
                }
            }
        }
    });
    // SAFETY: every (row, column) of rows x n was written above: each row < rows lies in one
    // task's block, and each column < n in one panel's first `cols`.
    unsafe { y.set_len(rows * n) };
    y
}

/// MR rows by one panel with `vdpbf16ps`: per pair of k, the two tiles' rows (16 columns'
/// pairs each) against each row's pair broadcast; `out` gets MR rows of 32 sums.
///
/// # Safety
/// The CPU has AVX-512F and AVX512-BF16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn block_avx512(a: &[u16], k_pad: usize, b: &[u16], out: &mut [f32; MR * PANEL]) {
    use std::arch::x86_64::*;
    use std::mem::transmute;
    assert!(a.len() >= MR * k_pad && b.len() >= k_pad / TK * 1024 && k_pad.is_multiple_of(TK), "block operands");
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    for kb in 0..k_pad / TK {
        let tiles = &b[kb * 1024..(kb + 1) * 1024];
        for r in 0..16 {
            // SAFETY: each tile row is 32 bf16 (64 bytes) inside `tiles` (1024 values).
            let (b0, b1) = unsafe {
                (
                    _mm512_loadu_si512(tiles.as_ptr().add(r * 32).cast()),
                    _mm512_loadu_si512(tiles.as_ptr().add(512 + r * 32).cast()),
                )
            };
            // SAFETY: __m512i and __m512bh are both 64 bytes of vector register.
            let (b0, b1) = unsafe { (transmute::<__m512i, __m512bh>(b0), transmute::<__m512i, __m512bh>(b1)) };
            let kk = kb * TK + 2 * r;
            for (i, acc) in acc.iter_mut().enumerate() {
                // The row's pair (k = kk, kk + 1) as one little-endian u32, in every lane.
                // SAFETY: i < MR and kk + 1 < k_pad, inside `a` (asserted above); the read
                // is unaligned-safe.
                let pair = unsafe { a.as_ptr().add(i * k_pad + kk).cast::<i32>().read_unaligned() };
                // SAFETY: as above, a vector reinterpreted.
                let av = unsafe { transmute::<__m512i, __m512bh>(_mm512_set1_epi32(pair)) };
                acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
            }
        }
    }
    for (i, acc) in acc.iter().enumerate() {
        // SAFETY: row i of `out` has 32 f32 at i * 32.
        unsafe {
            _mm512_storeu_ps(out.as_mut_ptr().add(i * PANEL), acc[0]);
            _mm512_storeu_ps(out.as_mut_ptr().add(i * PANEL + 16), acc[1]);
        }
    }
}

/// # Safety
/// Never called: [`Bf16Kernel::Avx512Bf16`] is unavailable off x86_64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn block_avx512(_: &[u16], _: usize, _: &[u16], _: &mut [f32; MR * PANEL]) {
    unreachable!("AVX512-BF16 is x86_64 only")
}

/// Cosine similarity, summed in f64: the measure the bf16 backbone's features are held to
/// against f32's (at least 0.999).
pub fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let norm = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    dot / (norm(a) * norm(b))
}

/// f32 to bf16, round to nearest, ties to even (finite inputs).
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// bf16 to f32 (exact).
#[inline(always)]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// A weight `W` (n x k) rounded to bf16 and laid out as AMX B tiles of `W^T` (the layout
/// every kernel here reads): for each
/// 32-column panel and each 32-deep slice of k, two 1 KiB tiles (columns 0-15, 16-31),
/// row `r` of a tile holding the pairs `W[col][2r], W[col][2r + 1]`. Zero-padded to
/// multiples of 32 in n and k.
#[derive(Debug, Clone)]
pub struct PackedBf16 {
    pub(super) n: usize,
    pub(super) k: usize,
    pub(super) n_pad: usize,
    pub(super) k_pad: usize,
    pub(super) tiles: Vec<u16>,
    /// The rounded weight as f32 (n x k), made on first use by the widened kernel.
    widened: OnceLock<Vec<f32>>,
}

impl PackedBf16 {
    pub fn pack(w: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), n * k, "weight is n x k");
        let (n_pad, k_pad) = (n.next_multiple_of(PANEL), k.next_multiple_of(TK));
        let kb = k_pad / TK;
        let mut tiles = vec![0u16; n_pad * k_pad];
        tiles.par_chunks_mut(kb * 2 * 512).enumerate().for_each(|(p, panel)| {
            for b in 0..kb {
                for h in 0..2 {
                    let tile = &mut panel[(b * 2 + h) * 512..][..512];
                    for c in 0..16 {
                        let col = p * PANEL + h * 16 + c;
                        if col >= n {
                            continue;
                        }
                        for r in 0..16 {
                            for j in 0..2 {
                                let kk = b * TK + 2 * r + j;
                                if kk < k {
                                    tile[r * 32 + c * 2 + j] = to_bf16(w[col * k + kk]);
                                }
                            }
                        }
                    }
                }
            }
        });
        Self { n, k, n_pad, k_pad, tiles, widened: OnceLock::new() }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn k(&self) -> usize {
        self.k
    }

    /// The bf16-rounded weight as f32 (n x k), kept after the first call: the widened
    /// kernel's operand.
    pub(super) fn widened(&self) -> &[f32] {
        self.widened.get_or_init(|| self.unpack())
    }

    /// The bf16-rounded weight back as f32 (n x k): what the tiles multiply by.
    pub fn unpack(&self) -> Vec<f32> {
        let kb = self.k_pad / TK;
        let mut w = vec![0f32; self.n * self.k];
        for col in 0..self.n {
            let (p, h, c) = (col / PANEL, col % PANEL / 16, col % 16);
            for kk in 0..self.k {
                let (b, r, j) = (kk / TK, kk % TK / 2, kk % 2);
                w[col * self.k + kk] = from_bf16(self.tiles[((p * kb + b) * 2 + h) * 512 + r * 32 + c * 2 + j]);
            }
        }
        w
    }
}

/// Rows of `x` (rows x k) rounded to bf16, zero-padded to `rows_pad x k_pad`.
pub(super) fn activations_bf16(x: &[f32], rows: usize, k: usize, rows_pad: usize, k_pad: usize) -> Vec<u16> {
    let mut a = vec![0u16; rows_pad * k_pad];
    a.par_chunks_mut(k_pad * 16).enumerate().for_each(|(i, chunk)| {
        for (r, dst) in chunk.chunks_exact_mut(k_pad).enumerate() {
            let row = i * 16 + r;
            if row < rows {
                round_row(&mut dst[..k], &x[row * k..(row + 1) * k]);
            }
        }
    });
    a
}

multiversion! {
    /// `dst[i] = to_bf16(src[i])`, compiled for the widest vectors this CPU has (the same
    /// integer rounding in every lane).
    fn round_row(dst: &mut [u16], src: &[f32]) => round_row_body
}

#[inline(always)]
fn round_row_body(dst: &mut [u16], src: &[f32]) {
    for (d, &v) in dst.iter_mut().zip(src) {
        *d = to_bf16(v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounds_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3F80);
        // 1 + 2^-8 is halfway between two bf16 values: ties go to the even one (1.0).
        assert_eq!(to_bf16(1.0 + 2f32.powi(-8)), 0x3F80);
        assert_eq!(to_bf16(1.0 + 3.0 * 2f32.powi(-8)), 0x3F82);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
    }

    #[test]
    fn activation_rows_round_each_value_as_to_bf16_does_and_pad_with_zeros() {
        let mut rng = crate::rng::SeededRng::new(5);
        let (rows, k) = (21, 37);
        let mut x = rng.normals(rows * k);
        // Ties at both parities, and magnitudes far from 1.
        x[0] = 1.0 + 2f32.powi(-8);
        x[1] = 1.0 + 3.0 * 2f32.powi(-8);
        x[2] = 3.0e38;
        x[3] = -1.0e-30;
        let a = activations_bf16(&x, rows, k, 24, 64);
        for r in 0..24 {
            for c in 0..64 {
                let want = if r < rows && c < k { to_bf16(x[r * k + c]) } else { 0 };
                assert_eq!(a[r * 64 + c], want, "({r},{c})");
            }
        }
    }

    #[test]
    fn packing_round_trips_the_rounded_weight() {
        let mut rng = crate::rng::SeededRng::new(9);
        let (n, k) = (45, 70);
        let w = rng.normals(n * k);
        let p = PackedBf16::pack(&w, n, k);
        let back = p.unpack();
        for (a, b) in w.iter().zip(&back) {
            assert_eq!(from_bf16(to_bf16(*a)), *b);
        }
    }

    /// Every kernel this CPU runs (the FMA fallback always) against f64 sums of the rounded
    /// inputs, on shapes with ragged rows, columns and depth.
    #[test]
    fn every_available_kernel_equals_f64_sums_of_the_rounded_inputs() {
        let mut rng = crate::rng::SeededRng::new(4);
        let mut ran = Vec::new();
        for kernel in Bf16Kernel::ALL {
            if !kernel.available() {
                eprintln!("SKIP {}: this CPU does not run it", kernel.name());
                continue;
            }
            ran.push(kernel.name());
            for (rows, k, n) in [(1, 32, 32), (5, 7, 3), (37, 70, 45), (13, 64, 33), (200, 96, 64), (130, 768, 96)] {
                let x = rng.normals(rows * k);
                let w = rng.normals(n * k);
                let p = PackedBf16::pack(&w, n, k);
                let wr = p.unpack();
                let xr: Vec<f32> = x.iter().map(|&v| from_bf16(to_bf16(v))).collect();
                let got = matmul_with(kernel, &x, rows, k, &p);
                assert_eq!(got.len(), rows * n);
                for r in 0..rows {
                    for j in 0..n {
                        let want: f64 = (0..k).map(|i| xr[r * k + i] as f64 * wr[j * k + i] as f64).sum();
                        let d = (got[r * n + j] as f64 - want).abs();
                        assert!(
                            d < 1e-4 * (k as f64).sqrt() * (1.0 + want.abs()),
                            "{}: {rows}x{k}x{n} at ({r},{j}): {} vs {want}",
                            kernel.name(),
                            got[r * n + j]
                        );
                    }
                }
            }
        }
        assert!(ran.contains(&Bf16Kernel::Widened.name()), "the fallback always runs");
    }

    #[test]
    fn the_best_kernel_is_the_first_available_one() {
        let best = Bf16Kernel::best();
        assert!(best.available());
        let first = Bf16Kernel::ALL.into_iter().find(|k| k.available()).unwrap();
        assert_eq!(best, first);
    }
}
