//! What every call shares: the failure type, the thread's last error, the panic guard, and
//! the checks on pointers and text that come from C.

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::mem::MaybeUninit;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Duration;

use lmoe_client::ClientError;

use crate::{
    lmoe_code, LMOE_ERR_IPC, LMOE_ERR_NOT_UTF8, LMOE_ERR_NO_SERVER, LMOE_ERR_NULL_POINTER, LMOE_ERR_PANIC,
    LMOE_ERR_SERVER_GONE, LMOE_ERR_TIMEOUT, LMOE_ERR_TOO_LARGE, LMOE_ERR_WIRE, LMOE_TEXT,
};

/// A failed call: its code and message.
pub(crate) struct Fail {
    pub(crate) code: lmoe_code,
    pub(crate) message: String,
}

impl Fail {
    pub(crate) fn new(code: lmoe_code, message: impl Into<String>) -> Self {
        Self { code, message: message.into() }
    }
}

impl From<ClientError> for Fail {
    fn from(e: ClientError) -> Self {
        let code = match &e {
            ClientError::Ipc { .. } => LMOE_ERR_IPC,
            ClientError::Wire { .. } | ClientError::Rejected { .. } | ClientError::OtherProtocol { .. } => {
                LMOE_ERR_WIRE
            }
            ClientError::Timeout { .. } => LMOE_ERR_TIMEOUT,
            ClientError::NoServer { .. } => LMOE_ERR_NO_SERVER,
            ClientError::ServerGone { .. } => LMOE_ERR_SERVER_GONE,
            ClientError::FrameTooLarge { .. } => LMOE_ERR_TOO_LARGE,
        };
        Self::new(code, e.to_string())
    }
}

thread_local! {
    pub(crate) static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

pub(crate) fn set_last_error(message: &str) {
    let c = CString::new(message.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|l| *l.borrow_mut() = c);
}

/// Run `f`, catching panics; record the message of a failure for [`lmoe_last_error`].
pub(crate) fn guard(f: impl FnOnce() -> Result<lmoe_code, Fail>) -> lmoe_code {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(code)) => {
            set_last_error("");
            code
        }
        Ok(Err(fail)) => {
            set_last_error(&fail.message);
            fail.code
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            set_last_error(&format!("internal error (panic): {what}"));
            LMOE_ERR_PANIC
        }
    }
}

pub(crate) fn null(what: &str) -> Fail {
    Fail::new(LMOE_ERR_NULL_POINTER, format!("{what} is NULL"))
}

/// # Safety
/// `p` is NULL or a NUL-terminated string.
pub(crate) unsafe fn c_str<'a>(p: *const c_char, what: &str) -> Result<&'a str, Fail> {
    if p.is_null() {
        return Err(null(what));
    }
    // SAFETY: the caller's contract: a NUL-terminated string.
    unsafe { CStr::from_ptr(p) }.to_str().map_err(|e| Fail::new(LMOE_ERR_NOT_UTF8, format!("{what} is not UTF-8: {e}")))
}

/// # Safety
/// `p` is NULL or valid for `len` reads.
pub(crate) unsafe fn slice<'a, T>(p: *const T, len: usize, what: &str) -> Result<&'a [T], Fail> {
    if len == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err(null(what));
    }
    // SAFETY: the caller's contract: `len` readable values.
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

/// # Safety
/// `p` is NULL or valid for a write of `T`.
pub(crate) unsafe fn out<'a, T>(p: *mut T, what: &str) -> Result<&'a mut MaybeUninit<T>, Fail> {
    // SAFETY: the caller's contract; MaybeUninit makes no claim about the old contents.
    unsafe { p.cast::<MaybeUninit<T>>().as_mut() }.ok_or_else(|| null(what))
}

/// # Safety
/// `p` is NULL or a handle from the matching `*_open`, not yet freed.
pub(crate) unsafe fn handle<'a, T>(p: *mut T, what: &str) -> Result<&'a mut T, Fail> {
    // SAFETY: the caller's contract.
    unsafe { p.as_mut() }.ok_or_else(|| null(what))
}

pub(crate) fn text_field(s: &str) -> [c_char; LMOE_TEXT] {
    let mut out = [0 as c_char; LMOE_TEXT];
    let mut n = s.len().min(LMOE_TEXT - 1);
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    for (o, b) in out.iter_mut().zip(&s.as_bytes()[..n]) {
        *o = *b as c_char;
    }
    out
}

pub(crate) fn duration_ns(ns: u64) -> Duration {
    Duration::from_nanos(ns)
}
