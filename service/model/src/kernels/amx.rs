//! The bf16 products on Intel AMX tiles (bf16 inputs, f32 accumulation), about ten times
//! the f32 FMA rate of the same cores: the fastest of [`super::bf16`]'s kernels, reading its
//! [`PackedBf16`] layout (which is the tiles' own).
//!
//! The AMX instructions are written as inline assembly: Rust's AMX intrinsics and feature
//! detection are not stable. Detection reads CPUID and asks Linux for the tile-data
//! permission (`arch_prctl(ARCH_REQ_XCOMP_PERM)`), which every process must do once.

use rayon::prelude::*;

use super::bf16::{activations_bf16, PackedBf16, PANEL, TK};

/// One kernel call computes a 32 x 32 block of C (2 x 2 tiles of 16 x 16 f32): 32 rows of A
/// against one 32-column panel of the packed weight.
const BLOCK: usize = 32;
const _: () = assert!(BLOCK == PANEL, "a block's columns are one packed panel");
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
/// [`available`]: callers check first ([`super::bf16::matmul_with`] does).
pub(super) fn matmul(x: &[f32], rows: usize, k: usize, w: &PackedBf16) -> Vec<f32> {
    assert!(available(), "AMX-BF16 is not available");
    assert_eq!(k, w.k, "activation width matches the weight");
    assert_eq!(x.len(), rows * k, "activations are rows x k");
    let rows_pad = rows.next_multiple_of(BLOCK);
    let (n_pad, k_pad) = (w.n_pad, w.k_pad);
    let a = activations_bf16(x, rows, k, rows_pad, k_pad);
    let mut c: Vec<f32> = Vec::with_capacity(rows_pad * n_pad);
    let kb = k_pad / TK;
    let panels = n_pad / PANEL;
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
                            (c_ptr as *mut f32).add(r0 * n_pad + p * PANEL),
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
