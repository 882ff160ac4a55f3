//! The opt-in bf16 backbone: CLIP's linear layers as Intel AMX tile products (bf16 inputs,
//! f32 accumulation), about ten times the f32 FMA rate of the same cores.
//!
//! Weights are rounded to bf16 once, at load, and stored in the tiles' pair-interleaved
//! layout; activations are rounded to bf16 (nearest, ties to even) on every call. The sums
//! stay f32. Only the frozen backbone uses this, and only when asked for
//! ([`crate::Backbone::set_precision`]); attention, norms and the policy heads stay f32.
//!
//! The AMX instructions are written as inline assembly: Rust's AMX intrinsics and feature
//! detection are not stable. Detection reads CPUID and asks Linux for the tile-data
//! permission (`arch_prctl(ARCH_REQ_XCOMP_PERM)`), which every process must do once.

use rayon::prelude::*;

/// Tiles are 16 rows of 64 bytes: 16 x 32 bf16 (A, B) or 16 x 16 f32 (C).
const TK: usize = 32;
/// One kernel call computes a 32 x 32 block of C (2 x 2 tiles).
const BLOCK: usize = 32;
/// Rows of A per parallel task: its bf16 rows stay in L2 while every column panel passes.
const TASK_ROWS: usize = 128;

/// Whether this CPU and OS run AMX-BF16 (checked once per process).
pub fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(detect)
}

#[cfg(target_arch = "x86_64")]
fn detect() -> bool {
    // SAFETY: CPUID leaf 7 exists on every x86_64 CPU this builds for (the intrinsic is
    // safe to call in newer Rust releases; `unsafe` keeps the declared rust-version).
    #[allow(unused_unsafe)]
    let l7 = unsafe { std::arch::x86_64::__cpuid_count(7, 0) };
    let (amx_bf16, amx_tile) = (l7.edx >> 22 & 1 == 1, l7.edx >> 24 & 1 == 1);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    linux_tile_permission()
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> bool {
    false
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn linux_tile_permission() -> bool {
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: asks the kernel for a process-wide permission; no memory is passed.
    unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn linux_tile_permission() -> bool {
    false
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

/// A weight `W` (n x k) rounded to bf16 and laid out as AMX B tiles of `W^T`: for each
/// 32-column panel and each 32-deep slice of k, two 1 KiB tiles (columns 0-15, 16-31),
/// row `r` of a tile holding the pairs `W[col][2r], W[col][2r + 1]`. Zero-padded to
/// multiples of 32 in n and k.
#[derive(Debug, Clone)]
pub struct PackedBf16 {
    n: usize,
    k: usize,
    n_pad: usize,
    k_pad: usize,
    tiles: Vec<u16>,
}

impl PackedBf16 {
    pub fn pack(w: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), n * k, "weight is n x k");
        let (n_pad, k_pad) = (n.next_multiple_of(BLOCK), k.next_multiple_of(TK));
        let kb = k_pad / TK;
        let mut tiles = vec![0u16; n_pad * k_pad];
        tiles.par_chunks_mut(kb * 2 * 512).enumerate().for_each(|(p, panel)| {
            for b in 0..kb {
                for h in 0..2 {
                    let tile = &mut panel[(b * 2 + h) * 512..][..512];
                    for c in 0..16 {
                        let col = p * BLOCK + h * 16 + c;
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
        Self { n, k, n_pad, k_pad, tiles }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn k(&self) -> usize {
        self.k
    }

    /// The bf16-rounded weight back as f32 (n x k): what the tiles multiply by.
    pub fn unpack(&self) -> Vec<f32> {
        let kb = self.k_pad / TK;
        let mut w = vec![0f32; self.n * self.k];
        for col in 0..self.n {
            let (p, h, c) = (col / BLOCK, col % BLOCK / 16, col % 16);
            for kk in 0..self.k {
                let (b, r, j) = (kk / TK, kk % TK / 2, kk % 2);
                w[col * self.k + kk] = from_bf16(self.tiles[((p * kb + b) * 2 + h) * 512 + r * 32 + c * 2 + j]);
            }
        }
        w
    }
}

/// Rows of `x` (rows x k) rounded to bf16, zero-padded to `rows_pad x k_pad`.
fn activations_bf16(x: &[f32], rows: usize, k: usize, rows_pad: usize, k_pad: usize) -> Vec<u16> {
    let mut a = vec![0u16; rows_pad * k_pad];
    a.par_chunks_mut(k_pad * 16).enumerate().for_each(|(i, chunk)| {
        for (r, dst) in chunk.chunks_exact_mut(k_pad).enumerate() {
            let row = i * 16 + r;
            if row < rows {
                for (d, &v) in dst.iter_mut().zip(&x[row * k..(row + 1) * k]) {
                    *d = to_bf16(v);
                }
            }
        }
    });
    a
}

/// Tile configuration: palette 1, tiles 0-7 all 16 rows x 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

impl TileConfig {
    fn all_full() -> Self {
        let mut c = [0u8; 64];
        c[0] = 1;
        for t in 0..8 {
            c[16 + 2 * t] = 64; // bytes per row (u16, little-endian)
            c[48 + t] = 16; // rows
        }
        Self(c)
    }
}

/// `x W^T` (rows x n) with bf16 inputs and f32 sums. Panics if AMX is not
/// [`available`]: callers check first.
pub fn matmul(x: &[f32], rows: usize, k: usize, w: &PackedBf16) -> Vec<f32> {
    assert!(available(), "AMX-BF16 is not available");
    assert_eq!(k, w.k, "activation width matches the weight");
    assert_eq!(x.len(), rows * k, "activations are rows x k");
    let rows_pad = rows.next_multiple_of(BLOCK);
    let (n_pad, k_pad) = (w.n_pad, w.k_pad);
    let a = activations_bf16(x, rows, k, rows_pad, k_pad);
    let mut c: Vec<f32> = Vec::with_capacity(rows_pad * n_pad);
    let kb = k_pad / TK;
    let panels = n_pad / BLOCK;
    {
        // SAFETY: every element of the rows_pad x n_pad block is written by exactly one
        // tile store below before the vector is read (32 x 32 blocks tile it exactly).
        let spare = c.spare_capacity_mut();
        let c_ptr = spare.as_mut_ptr() as usize;
        (0..rows_pad.div_ceil(TASK_ROWS)).into_par_iter().for_each(|task| {
            let cfg = TileConfig::all_full();
            let r_end = ((task + 1) * TASK_ROWS).min(rows_pad);
            // SAFETY: AMX is available (asserted) and the tile-data permission was granted;
            // the configuration is loaded on this thread before any tile instruction.
            unsafe { load_config(&cfg) };
            for p in 0..panels {
                let b = w.tiles[p * kb * 2 * 512..].as_ptr();
                let mut r0 = task * TASK_ROWS;
                while r0 < r_end {
                    // SAFETY: A rows r0..r0+32 and k_pad columns exist (padded); the B
                    // panel holds kb slices of two tiles; C rows r0..r0+32 and columns
                    // p*32..p*32+32 lie inside rows_pad x n_pad and belong to this task.
                    unsafe {
                        block(
                            a[r0 * k_pad..].as_ptr(),
                            k_pad * 2,
                            b,
                            kb,
                            (c_ptr as *mut f32).add(r0 * n_pad + p * BLOCK),
                            n_pad * 4,
                        )
                    };
                    r0 += BLOCK;
                }
            }
            // SAFETY: releases this thread's tile state.
            unsafe { release() };
        });
        // SAFETY: all rows_pad * n_pad elements were written above.
        unsafe { c.set_len(rows_pad * n_pad) };
    }
    if n_pad == w.n {
        c.truncate(rows * w.n);
        return c;
    }
    let mut y = Vec::with_capacity(rows * w.n);
    for r in 0..rows {
        y.extend_from_slice(&c[r * n_pad..r * n_pad + w.n]);
    }
    y
}

/// Load the tile configuration on this thread.
///
/// # Safety
/// AMX is [`available`] (and its tile-data permission granted to this process).
#[cfg(target_arch = "x86_64")]
unsafe fn load_config(cfg: &TileConfig) {
    // SAFETY: the caller guarantees AMX; cfg is a valid 64-byte palette-1 configuration.
    unsafe { std::arch::asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
}

/// Release this thread's tile state.
///
/// # Safety
/// AMX is [`available`].
#[cfg(target_arch = "x86_64")]
unsafe fn release() {
    // SAFETY: the caller guarantees AMX.
    unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
}

/// C[0..32, 0..32] = A[0..32, 0..32 kb] * B for one column panel: tiles 0-3 accumulate the
/// 2 x 2 C tiles, 4-5 hold A's two row halves, 6-7 B's two column halves.
///
/// # Safety
/// AMX is available and configured on this thread ([`load_config`]); `a` covers 32 rows of
/// `kb * 32` bf16 at `a_stride`, `b` covers `kb` pairs of 512-value B tiles, and `c` covers
/// 32 rows of 32 f32 at `c_stride`, written by no other thread meanwhile.
#[cfg(target_arch = "x86_64")]
unsafe fn block(a: *const u16, a_stride: usize, b: *const u16, kb: usize, c: *mut f32, c_stride: usize) {
    // SAFETY: the caller guarantees the pointers cover 32 rows x kb*32 bf16 of A, kb pairs
    // of B tiles, and 32 rows x 32 f32 of C at the given strides, and a loaded config.
    unsafe {
        std::arch::asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            "2:",
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm5, [{a1} + {sa}*1]",
            "tileloadd tmm6, [{b} + {s64}*1]",
            "tileloadd tmm7, [{b} + {s64}*1 + 1024]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "add {a0}, 64",
            "add {a1}, 64",
            "add {b}, 2048",
            "dec {n}",
            "jnz 2b",
            "tilestored [{c0} + {sc}*1], tmm0",
            "tilestored [{c0} + {sc}*1 + 64], tmm1",
            "tilestored [{c1} + {sc}*1], tmm2",
            "tilestored [{c1} + {sc}*1 + 64], tmm3",
            a0 = inout(reg) a => _,
            a1 = inout(reg) a.byte_add(16 * a_stride) => _,
            b = inout(reg) b => _,
            n = inout(reg) kb => _,
            sa = in(reg) a_stride,
            s64 = in(reg) 64usize,
            c0 = in(reg) c,
            c1 = in(reg) c.byte_add(16 * c_stride),
            sc = in(reg) c_stride,
            options(nostack),
        );
    }
}

/// # Safety
/// Never called: [`available`] is false off x86_64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn load_config(_: &TileConfig) {}
/// # Safety
/// Never called: [`available`] is false off x86_64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn release() {}
/// # Safety
/// Never called: [`available`] is false off x86_64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn block(_: *const u16, _: usize, _: *const u16, _: usize, _: *mut f32, _: usize) {
    unreachable!("AMX is x86_64 only; available() is false elsewhere")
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

    #[test]
    fn tile_products_equal_f32_sums_of_the_rounded_inputs() {
        if !available() {
            eprintln!("SKIP: this CPU or OS has no AMX-BF16");
            return;
        }
        let mut rng = crate::rng::SeededRng::new(4);
        for (rows, k, n) in [(1, 32, 32), (37, 70, 45), (200, 96, 64), (130, 768, 96)] {
            let x = rng.normals(rows * k);
            let w = rng.normals(n * k);
            let p = PackedBf16::pack(&w, n, k);
            let wr = p.unpack();
            let xr: Vec<f32> = x.iter().map(|&v| from_bf16(to_bf16(v))).collect();
            let got = matmul(&x, rows, k, &p);
            assert_eq!(got.len(), rows * n);
            for r in 0..rows {
                for j in 0..n {
                    let want: f64 = (0..k).map(|i| xr[r * k + i] as f64 * wr[j * k + i] as f64).sum();
                    let d = (got[r * n + j] as f64 - want).abs();
                    assert!(d < 1e-3 * (1.0 + want.abs()), "{rows}x{k}x{n} at ({r},{j}): {} vs {want}", got[r * n + j]);
                }
            }
        }
    }
}
