//! A C ABI over [`lmoe_client`]: what a vendor's camera driver or arm controller written in
//! C or C++ links (`liblmoe_c.so` or `liblmoe_c.a`, header `include/lmoe.h`).
//!
//! # Conventions
//! - Every fallible call returns an [`lmoe_code`]: `LMOE_OK` (0), `LMOE_NOT_YET` (1, a poll
//!   or wait that found no response: not an error), or an error code. After an error,
//!   [`lmoe_last_error`] gives the message; it stays valid until the next call on the same
//!   thread.
//! - Handles are opaque (`lmoe_camera`, `lmoe_policy`, `lmoe_control`), created by
//!   `*_open` and released by `*_free` (which accepts NULL).
//! - **Threads**: a handle belongs to the thread that opened it; use and free it there
//!   (iceoryx2's single-threaded ports). Handles on different threads are independent, and
//!   [`lmoe_last_error`] is per thread. [`lmoe_monotonic_ns`], [`lmoe_code_name`] and
//!   [`lmoe_status_name`] may be called from any thread.
//! - Nothing unwinds into C: a panic inside the library is caught and returned as
//!   `LMOE_ERR_PANIC` with its message.
//! - Times are CLOCK_MONOTONIC nanoseconds, comparable across processes of one machine.

#![allow(non_camel_case_types)]

mod camera;
mod control;
mod error;
mod handle;
mod policy;
mod rtc;

pub use camera::*;
pub use control::*;
use error::*;
pub use policy::*;
pub use rtc::*;

use std::ffi::{c_char, CStr, CString};

use lmoe_schema::Status;

/// The version of this C ABI; it changes when a declaration in `lmoe.h` does.
pub const LMOE_ABI_VERSION: u32 = 6;

/// Largest `horizon * action_dim` of a chunk.
pub const LMOE_MAX_ACTIONS: usize = 1024;
/// Most rows of a chunk, and of a real-time chunking prefix.
pub const LMOE_MAX_HORIZON: usize = 64;
/// Most values per action row.
pub const LMOE_MAX_ACTION_DIM: usize = 16;
/// Largest proprioception vector a request carries.
pub const LMOE_MAX_PROPRIO: usize = 32;
/// Largest instruction in bytes (UTF-8).
pub const LMOE_MAX_INSTRUCTION: usize = 512;
/// Size of the NUL-terminated text fields (server messages, checkpoint source).
pub const LMOE_TEXT: usize = 257;
/// Most camera streams a chunk names (the default one included).
pub const LMOE_MAX_CAMERAS: usize = 4;
/// Bytes of a camera name field of [`lmoe_chunk`], its NUL included.
pub const LMOE_CAMERA_TEXT: usize = 33;
/// Bytes of the head-set name field of [`lmoe_chunk`], its NUL included.
pub const LMOE_HEADS_TEXT: usize = 33;

const _: () = {
    assert!(LMOE_MAX_ACTIONS == lmoe_schema::MAX_ACTIONS);
    assert!(LMOE_MAX_HORIZON == lmoe_schema::MAX_HORIZON);
    assert!(LMOE_MAX_ACTION_DIM == lmoe_schema::MAX_ACTION_DIM);
    assert!(LMOE_MAX_PROPRIO == lmoe_schema::MAX_PROPRIO);
    assert!(LMOE_MAX_INSTRUCTION == lmoe_schema::MAX_INSTRUCTION);
    assert!(LMOE_TEXT > lmoe_schema::MAX_ERROR && LMOE_TEXT > lmoe_schema::MAX_RECORD_TEXT);
    assert!(LMOE_MAX_CAMERAS == lmoe_schema::MAX_CAMERAS);
    assert!(LMOE_CAMERA_TEXT == lmoe_schema::MAX_CAMERA_NAME + 1);
    assert!(LMOE_HEADS_TEXT == lmoe_schema::MAX_HEADS_NAME + 1);
};

/// Result of every fallible call.
pub type lmoe_code = i32;
/// Success.
pub const LMOE_OK: lmoe_code = 0;
/// `lmoe_policy_poll` / `lmoe_policy_wait`: no response yet (not an error; poll again).
pub const LMOE_NOT_YET: lmoe_code = 1;
/// A required pointer was NULL.
pub const LMOE_ERR_NULL_POINTER: lmoe_code = 10;
/// An argument is out of range: a length, a size, a stride, a pixel format, a NaN.
pub const LMOE_ERR_INVALID_ARGUMENT: lmoe_code = 11;
/// Text (namespace, instruction, path) is not UTF-8.
pub const LMOE_ERR_NOT_UTF8: lmoe_code = 12;
/// A frame is larger than the camera's buffer (`max_frame_bytes` at open).
pub const LMOE_ERR_TOO_LARGE: lmoe_code = 13;
/// The call does not fit the handle's state (publish without a loan, a second loan).
pub const LMOE_ERR_STATE: lmoe_code = 14;
/// No policy server runs in the namespace (start `lmoe serve`; calls retry on their own).
pub const LMOE_ERR_NO_SERVER: lmoe_code = 20;
/// The server went away (stopped or killed) before answering; the next request finds a
/// restarted server.
pub const LMOE_ERR_SERVER_GONE: lmoe_code = 21;
/// No answer within the deadline.
pub const LMOE_ERR_TIMEOUT: lmoe_code = 22;
/// A message broke the wire contract (another protocol version, corrupt bytes).
pub const LMOE_ERR_WIRE: lmoe_code = 23;
/// The shared-memory layer (iceoryx2) failed.
pub const LMOE_ERR_IPC: lmoe_code = 24;
/// A bug inside the library (a caught panic).
pub const LMOE_ERR_PANIC: lmoe_code = 99;

/// Wire status codes of `lmoe_chunk.status` and the control results (`lmoe_wire.h`'s
/// `Status`): 0 is OK; the rest say why the server refused.
pub const LMOE_STATUS_OK: u32 = 0;
pub const LMOE_STATUS_ACCEPTED: u32 = 1;
pub const LMOE_STATUS_NO_FRAME: u32 = 10;
pub const LMOE_STATUS_STALE_FRAME: u32 = 11;
pub const LMOE_STATUS_BAD_FRAME: u32 = 12;
pub const LMOE_STATUS_BAD_PROPRIO: u32 = 20;
pub const LMOE_STATUS_BAD_INSTRUCTION: u32 = 21;
pub const LMOE_STATUS_BAD_REQUEST: u32 = 22;
pub const LMOE_STATUS_PROTOCOL_MISMATCH: u32 = 23;
pub const LMOE_STATUS_MODEL_FAILURE: u32 = 30;
pub const LMOE_STATUS_BAD_CHECKPOINT: u32 = 41;
pub const LMOE_STATUS_PATH_NOT_ALLOWED: u32 = 42;
pub const LMOE_STATUS_SWAP_BUSY: u32 = 43;
pub const LMOE_STATUS_SHUTTING_DOWN: u32 = 50;
pub const LMOE_STATUS_UNREACHABLE: u32 = 52;
/// `lmoe_swap_result.final_status` when the final answer was not waited for.
pub const LMOE_STATUS_NONE: u32 = 0xFFFF_FFFF;

/// Pixel formats of `lmoe_camera_loan` / `lmoe_camera_publish_copy`.
pub const LMOE_FORMAT_RGB8: u32 = 1;
pub const LMOE_FORMAT_BGR8: u32 = 2;

/// This library's ABI version ([`LMOE_ABI_VERSION`]); compare with the header's to catch a
/// stale library at run time.
#[no_mangle]
pub extern "C" fn lmoe_abi_version() -> u32 {
    LMOE_ABI_VERSION
}

/// The message of the last failed call on this thread ("" after a success). Valid until
/// the next call on this thread; never NULL.
#[no_mangle]
pub extern "C" fn lmoe_last_error() -> *const c_char {
    LAST_ERROR.with(|l| l.borrow().as_ptr())
}

/// A code's name ("LMOE_OK", "LMOE_ERR_TIMEOUT", ...); static, never NULL.
#[no_mangle]
pub extern "C" fn lmoe_code_name(code: lmoe_code) -> *const c_char {
    let s: &'static CStr = match code {
        LMOE_OK => c"LMOE_OK",
        LMOE_NOT_YET => c"LMOE_NOT_YET",
        LMOE_ERR_NULL_POINTER => c"LMOE_ERR_NULL_POINTER",
        LMOE_ERR_INVALID_ARGUMENT => c"LMOE_ERR_INVALID_ARGUMENT",
        LMOE_ERR_NOT_UTF8 => c"LMOE_ERR_NOT_UTF8",
        LMOE_ERR_TOO_LARGE => c"LMOE_ERR_TOO_LARGE",
        LMOE_ERR_STATE => c"LMOE_ERR_STATE",
        LMOE_ERR_NO_SERVER => c"LMOE_ERR_NO_SERVER",
        LMOE_ERR_SERVER_GONE => c"LMOE_ERR_SERVER_GONE",
        LMOE_ERR_TIMEOUT => c"LMOE_ERR_TIMEOUT",
        LMOE_ERR_WIRE => c"LMOE_ERR_WIRE",
        LMOE_ERR_IPC => c"LMOE_ERR_IPC",
        LMOE_ERR_PANIC => c"LMOE_ERR_PANIC",
        _ => c"unknown code",
    };
    s.as_ptr()
}

/// A wire status's name ("ok", "stale_frame", ...); static, never NULL.
#[no_mangle]
pub extern "C" fn lmoe_status_name(status: u32) -> *const c_char {
    static NAMES: std::sync::OnceLock<Vec<(u32, CString)>> = std::sync::OnceLock::new();
    let names = NAMES.get_or_init(|| {
        (0..=255u32)
            .filter_map(|c| Status::from_code(c).map(|s| (c, CString::new(s.name()).unwrap_or_default())))
            .collect()
    });
    match names.iter().find(|(c, _)| *c == status) {
        Some((_, n)) => n.as_ptr(),
        None => c"unknown status".as_ptr(),
    }
}

/// CLOCK_MONOTONIC now, in ns: the clock of every stamp.
#[no_mangle]
pub extern "C" fn lmoe_monotonic_ns() -> u64 {
    lmoe_client::monotonic_ns()
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmoe_schema::PixelFormat;

    fn last_error() -> String {
        // SAFETY: lmoe_last_error never returns NULL and the string lives until the next call.
        unsafe { CStr::from_ptr(lmoe_last_error()) }.to_string_lossy().into_owned()
    }

    #[test]
    fn a_panic_inside_becomes_an_error_code_with_its_message() {
        let code = guard(|| panic!("boom at the boundary"));
        assert_eq!(code, LMOE_ERR_PANIC);
        assert!(last_error().contains("boom at the boundary"), "{}", last_error());
        assert_eq!(guard(|| Ok(LMOE_OK)), LMOE_OK);
        assert_eq!(last_error(), "");
    }

    #[test]
    fn status_constants_are_the_wire_codes() {
        for (c, s) in [
            (LMOE_STATUS_OK, Status::Ok),
            (LMOE_STATUS_ACCEPTED, Status::Accepted),
            (LMOE_STATUS_NO_FRAME, Status::NoFrame),
            (LMOE_STATUS_STALE_FRAME, Status::StaleFrame),
            (LMOE_STATUS_BAD_FRAME, Status::BadFrame),
            (LMOE_STATUS_BAD_PROPRIO, Status::BadProprio),
            (LMOE_STATUS_BAD_INSTRUCTION, Status::BadInstruction),
            (LMOE_STATUS_BAD_REQUEST, Status::BadRequest),
            (LMOE_STATUS_PROTOCOL_MISMATCH, Status::ProtocolMismatch),
            (LMOE_STATUS_MODEL_FAILURE, Status::ModelFailure),
            (LMOE_STATUS_BAD_CHECKPOINT, Status::BadCheckpoint),
            (LMOE_STATUS_PATH_NOT_ALLOWED, Status::PathNotAllowed),
            (LMOE_STATUS_SWAP_BUSY, Status::SwapBusy),
            (LMOE_STATUS_SHUTTING_DOWN, Status::ShuttingDown),
            (LMOE_STATUS_UNREACHABLE, Status::Unreachable),
        ] {
            assert_eq!(c, s.code(), "{}", s.name());
        }
        assert!(Status::from_code(LMOE_STATUS_NONE).is_none());
        assert_eq!(PixelFormat::from_code(LMOE_FORMAT_RGB8), Some(PixelFormat::Rgb8));
        assert_eq!(PixelFormat::from_code(LMOE_FORMAT_BGR8), Some(PixelFormat::Bgr8));
    }

    #[test]
    fn text_fields_truncate_at_a_character_boundary_and_stay_terminated() {
        let long = "é".repeat(200);
        let f = text_field(&long);
        assert_eq!(f[LMOE_TEXT - 1], 0);
        // SAFETY: the field is NUL-terminated.
        let s = unsafe { CStr::from_ptr(f.as_ptr()) }.to_str().expect("UTF-8 after truncation");
        assert_eq!(s.len(), 256);
    }
}
