//! What the handles share: a client beside the node it borrows, and opening into and
//! freeing from the caller's pointers.

use std::mem::ManuallyDrop;
use std::panic::{catch_unwind, AssertUnwindSafe};

use lmoe_client::{ClientError, Peer};

use crate::error::{guard, out, Fail};
use crate::{lmoe_code, LMOE_OK};

/// A client together with the node it borrows: the peer lives in a box of its own, never
/// moved or borrowed mutably, and is freed after the client.
pub(crate) struct WithPeer<C> {
    pub(crate) client: ManuallyDrop<C>,
    pub(crate) peer: *mut Peer,
}

impl<C> WithPeer<C> {
    /// A node `role` in `ns` and the client `make` builds on it.
    pub(crate) fn open(
        ns: &str,
        role: &str,
        make: impl FnOnce(&'static Peer) -> Result<C, ClientError>,
    ) -> Result<Self, Fail> {
        let peer = Box::into_raw(Box::new(Peer::new(ns, role)?));
        // SAFETY: the box stays allocated until `drop` below, after the client is gone; the
        // `'static` borrow never escapes this struct.
        match make(unsafe { &*peer }) {
            Ok(c) => Ok(Self { client: ManuallyDrop::new(c), peer }),
            Err(e) => {
                // SAFETY: nothing borrows the peer any more.
                drop(unsafe { Box::from_raw(peer) });
                Err(e.into())
            }
        }
    }
}

impl<C> Drop for WithPeer<C> {
    fn drop(&mut self) {
        // SAFETY: dropped once, here; the client that borrows the peer goes first.
        unsafe {
            ManuallyDrop::drop(&mut self.client);
            drop(Box::from_raw(self.peer));
        }
    }
}

/// Box `value` into `*out` (NULL first, so a failed open leaves NULL).
///
/// # Safety
/// `out` is NULL or valid for a write.
pub(crate) unsafe fn open_into<T>(
    out_ptr: *mut *mut T,
    what: &str,
    make: impl FnOnce() -> Result<T, Fail>,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let o = unsafe { out(out_ptr, what) }?;
        o.write(std::ptr::null_mut());
        o.write(Box::into_raw(Box::new(make()?)));
        Ok(LMOE_OK)
    })
}

/// Free a handle from [`open_into`]; NULL is ignored.
///
/// # Safety
/// `p` is NULL or from `open_into`, freed once.
pub(crate) unsafe fn free_box<T>(p: *mut T) {
    if !p.is_null() {
        // SAFETY: the caller's contract.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(p) })));
    }
}
