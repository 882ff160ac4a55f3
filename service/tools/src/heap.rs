//! The binary's global allocator: mimalloc (freed pages are reused, so candle's per-op
//! buffers are not page-faulted and zeroed by the kernel on every op), wrapped to count the
//! bytes live on the heap. RSS swings by about 10% on a timescale of a minute without a
//! leak, because the allocator keeps freed pages and hands them back when it sees fit; the
//! live count is exact, so `lmoe status` and the soak test can tell a leak from that.
//!
//! [`tune`] lengthens mimalloc's purge delay: with its default (1 s) the large activation
//! buffers freed at the end of the CLIP vision pass are handed back to the kernel while
//! the heads run, and the next step page-faults and zeroes them again (about 7% of a
//! default-size step on this machine, `lmoe-bench model`).

use std::alloc::{GlobalAlloc, Layout};
use std::sync::atomic::{AtomicU64, Ordering};

static LIVE: AtomicU64 = AtomicU64::new(0);

/// mimalloc with a live-bytes counter (two relaxed atomic adds per allocation).
pub struct Counting;

// SAFETY: every call forwards to mimalloc with the same arguments; the counter does not
// affect the memory handed out.
unsafe impl GlobalAlloc for Counting {
    /// # Safety
    /// GlobalAlloc's contract, which the caller keeps and mimalloc needs.
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        // SAFETY: the caller keeps GlobalAlloc's contract for `l`, which is mimalloc's.
        let p = unsafe { mimalloc::MiMalloc.alloc(l) };
        if !p.is_null() {
            LIVE.fetch_add(l.size() as u64, Ordering::Relaxed);
        }
        p
    }
    /// # Safety
    /// GlobalAlloc's contract, which the caller keeps and mimalloc needs.
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        // SAFETY: as for `alloc`.
        let p = unsafe { mimalloc::MiMalloc.alloc_zeroed(l) };
        if !p.is_null() {
            LIVE.fetch_add(l.size() as u64, Ordering::Relaxed);
        }
        p
    }
    /// # Safety
    /// GlobalAlloc's contract, which the caller keeps and mimalloc needs.
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: `p` came from this allocator (so from mimalloc) with layout `l`.
        unsafe { mimalloc::MiMalloc.dealloc(p, l) };
        LIVE.fetch_sub(l.size() as u64, Ordering::Relaxed);
    }
    /// # Safety
    /// GlobalAlloc's contract, which the caller keeps and mimalloc needs.
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        // SAFETY: `p` came from mimalloc with layout `l`; the caller keeps `new`'s contract.
        let q = unsafe { mimalloc::MiMalloc.realloc(p, l, new) };
        if !q.is_null() {
            LIVE.fetch_add(new as u64, Ordering::Relaxed);
            LIVE.fetch_sub(l.size() as u64, Ordering::Relaxed);
        }
        q
    }
}

/// Bytes allocated and not yet freed.
pub fn live_bytes() -> u64 {
    LIVE.load(Ordering::Relaxed)
}

/// `mi_option_purge_delay` in mimalloc v3's `mi_option_e` (`mimalloc.h`); libmimalloc-sys
/// exports the functions but not this constant.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Freed memory stays mapped this long before mimalloc may return it to the OS: longer
/// than a default-size step, so a busy server reuses its activation pages, while an idle
/// one still gives them back.
pub const PURGE_DELAY_MS: i64 = 10_000;

/// Apply [`PURGE_DELAY_MS`] unless the user set `MIMALLOC_PURGE_DELAY` themselves.
pub fn tune() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: mi_option_set only stores the value; any option id in range is valid.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, PURGE_DELAY_MS as _) };
    }
}

/// mimalloc's current purge delay, in ms.
#[cfg(test)]
fn purge_delay_ms() -> i64 {
    // SAFETY: reads an option value.
    unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) as i64 }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_option_id_is_mimallocs_purge_delay() {
        // mimalloc v3's documented default purge delay is 1000 ms; no neighbouring option
        // defaults to that, so this fails if the enum moved.
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            assert_eq!(super::purge_delay_ms(), 1000);
            super::tune();
            assert_eq!(super::purge_delay_ms(), super::PURGE_DELAY_MS);
        }
    }
}
