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

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::mem::{ManuallyDrop, MaybeUninit};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Duration;

use lmoe_client::{
    ActQuery, CameraPublisher, ClientError, ControlClient, FrameGeometry, FrameLoan, Peer, PolicyClient, Reply,
};
use lmoe_schema::{FrameSelector, PixelFormat, Status};

/// The version of this C ABI; it changes when a declaration in `lmoe.h` does.
pub const LMOE_ABI_VERSION: u32 = 3;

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

const _: () = {
    assert!(LMOE_MAX_ACTIONS == lmoe_schema::MAX_ACTIONS);
    assert!(LMOE_MAX_HORIZON == lmoe_schema::MAX_HORIZON);
    assert!(LMOE_MAX_ACTION_DIM == lmoe_schema::MAX_ACTION_DIM);
    assert!(LMOE_MAX_PROPRIO == lmoe_schema::MAX_PROPRIO);
    assert!(LMOE_MAX_INSTRUCTION == lmoe_schema::MAX_INSTRUCTION);
    assert!(LMOE_TEXT > lmoe_schema::MAX_ERROR && LMOE_TEXT > lmoe_schema::MAX_RECORD_TEXT);
    assert!(LMOE_MAX_CAMERAS == lmoe_schema::MAX_CAMERAS);
    assert!(LMOE_CAMERA_TEXT == lmoe_schema::MAX_CAMERA_NAME + 1);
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

// ------------------------------------------------------------------------------------------
// Errors

/// A failed call: its code and message.
struct Fail {
    code: lmoe_code,
    message: String,
}

impl Fail {
    fn new(code: lmoe_code, message: impl Into<String>) -> Self {
        Self { code, message: message.into() }
    }
}

impl From<ClientError> for Fail {
    fn from(e: ClientError) -> Self {
        let code = match &e {
            ClientError::Ipc { .. } => LMOE_ERR_IPC,
            ClientError::Wire { .. } | ClientError::Rejected { .. } => LMOE_ERR_WIRE,
            ClientError::Timeout { .. } => LMOE_ERR_TIMEOUT,
            ClientError::NoServer { .. } => LMOE_ERR_NO_SERVER,
            ClientError::ServerGone { .. } => LMOE_ERR_SERVER_GONE,
            ClientError::FrameTooLarge { .. } => LMOE_ERR_TOO_LARGE,
        };
        Self::new(code, e.to_string())
    }
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(message: &str) {
    let c = CString::new(message.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|l| *l.borrow_mut() = c);
}

/// Run `f`, catching panics; record the message of a failure for [`lmoe_last_error`].
fn guard(f: impl FnOnce() -> Result<lmoe_code, Fail>) -> lmoe_code {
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

fn null(what: &str) -> Fail {
    Fail::new(LMOE_ERR_NULL_POINTER, format!("{what} is NULL"))
}

/// # Safety
/// `p` is NULL or a NUL-terminated string.
unsafe fn c_str<'a>(p: *const c_char, what: &str) -> Result<&'a str, Fail> {
    if p.is_null() {
        return Err(null(what));
    }
    // SAFETY: the caller's contract: a NUL-terminated string.
    unsafe { CStr::from_ptr(p) }.to_str().map_err(|e| Fail::new(LMOE_ERR_NOT_UTF8, format!("{what} is not UTF-8: {e}")))
}

/// # Safety
/// `p` is NULL or valid for `len` reads.
unsafe fn slice<'a, T>(p: *const T, len: usize, what: &str) -> Result<&'a [T], Fail> {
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
unsafe fn out<'a, T>(p: *mut T, what: &str) -> Result<&'a mut MaybeUninit<T>, Fail> {
    // SAFETY: the caller's contract; MaybeUninit makes no claim about the old contents.
    unsafe { p.cast::<MaybeUninit<T>>().as_mut() }.ok_or_else(|| null(what))
}

/// # Safety
/// `p` is NULL or a handle from the matching `*_open`, not yet freed.
unsafe fn handle<'a, T>(p: *mut T, what: &str) -> Result<&'a mut T, Fail> {
    // SAFETY: the caller's contract.
    unsafe { p.as_mut() }.ok_or_else(|| null(what))
}

fn text_field(s: &str) -> [c_char; LMOE_TEXT] {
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

fn duration_ns(ns: u64) -> Duration {
    Duration::from_nanos(ns)
}

// ------------------------------------------------------------------------------------------
// Plain calls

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

// ------------------------------------------------------------------------------------------
// Camera

/// A camera publisher of one namespace (opaque).
pub struct lmoe_camera {
    loan: Option<FrameLoan>,
    camera: CameraPublisher,
    _peer: Peer,
}

/// What a published frame was stamped with.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct lmoe_published {
    pub sequence: u64,
    pub capture_ns: u64,
    pub publish_ns: u64,
}

fn geometry(width: u32, height: u32, stride: u32, format: u32) -> Result<FrameGeometry, Fail> {
    let format = PixelFormat::from_code(format).ok_or_else(|| {
        Fail::new(LMOE_ERR_INVALID_ARGUMENT, format!("pixel format {format} is not RGB8 (1) or BGR8 (2)"))
    })?;
    if width == 0 || height == 0 {
        return Err(Fail::new(LMOE_ERR_INVALID_ARGUMENT, format!("frame size {width}x{height} is empty")));
    }
    let row = width.checked_mul(3).ok_or_else(|| Fail::new(LMOE_ERR_INVALID_ARGUMENT, "frame width overflows"))?;
    if stride < row {
        return Err(Fail::new(
            LMOE_ERR_INVALID_ARGUMENT,
            format!("stride {stride} is shorter than a row of {width} pixels ({row} bytes)"),
        ));
    }
    Ok(FrameGeometry { width, height, stride, format })
}

/// Open a camera publisher on namespace `ns` for frames of at most `max_frame_bytes`
/// (shared memory is reserved for that; `stride * height` of the largest frame). Needs a
/// running server (`LMOE_ERR_NO_SERVER` until then: retry).
///
/// # Safety
/// `ns` is a NUL-terminated string; `out` is valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_camera_open(
    ns: *const c_char,
    max_frame_bytes: usize,
    out_camera: *mut *mut lmoe_camera,
) -> lmoe_code {
    // SAFETY: the caller's contract; "" is a NUL-terminated string (the default stream).
    unsafe { lmoe_camera_open_named(ns, c"".as_ptr(), max_frame_bytes, out_camera) }
}

/// [`lmoe_camera_open`] for a named camera: frames go to `NS/frames/<camera>`, a stream the
/// server creates when it follows the camera (`lmoe serve --cameras`; until then
/// `LMOE_ERR_NO_SERVER`). `camera` "" is the default stream.
///
/// # Safety
/// `ns` and `camera` are NUL-terminated strings; `out_camera` is valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_camera_open_named(
    ns: *const c_char,
    camera: *const c_char,
    max_frame_bytes: usize,
    out_camera: *mut *mut lmoe_camera,
) -> lmoe_code {
    // SAFETY: the caller's contract.
    unsafe {
        open_into(out_camera, "out_camera", || {
            let ns = c_str(ns, "ns")?;
            let name = c_str(camera, "camera")?;
            if max_frame_bytes == 0 {
                return Err(Fail::new(LMOE_ERR_INVALID_ARGUMENT, "max_frame_bytes is 0"));
            }
            if !name.is_empty() {
                lmoe_schema::validate_camera(name).map_err(|e| Fail::new(LMOE_ERR_INVALID_ARGUMENT, e.to_string()))?;
            }
            let peer = Peer::new(ns, "c-camera")?;
            let camera = CameraPublisher::for_camera(&peer, name, max_frame_bytes)?;
            Ok(lmoe_camera { loan: None, camera, _peer: peer })
        })
    }
}

/// Loan a frame buffer of `stride * height` bytes in shared memory, to be filled in place
/// and sent with [`lmoe_camera_publish`]; `*pixels` and `*len` say where. One loan at a
/// time (`LMOE_ERR_STATE` otherwise). The buffer's old bytes are stale pixels.
///
/// # Safety
/// `camera` is an open camera; `pixels` and `len` are valid for writes.
#[no_mangle]
pub unsafe extern "C" fn lmoe_camera_loan(
    camera: *mut lmoe_camera,
    width: u32,
    height: u32,
    stride: u32,
    format: u32,
    pixels: *mut *mut u8,
    len: *mut usize,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let cam = unsafe { handle(camera, "camera") }?;
        let pixels = unsafe { out(pixels, "pixels") }?;
        let len = unsafe { out(len, "len") }?;
        if cam.loan.is_some() {
            return Err(Fail::new(LMOE_ERR_STATE, "a frame is already loaned: publish it first"));
        }
        let geom = geometry(width, height, stride, format)?;
        let mut loan = cam.camera.loan(geom, geom.bytes())?;
        let buf = loan.payload_mut();
        pixels.write(buf.as_mut_ptr().cast::<u8>());
        len.write(buf.len());
        cam.loan = Some(loan);
        Ok(LMOE_OK)
    })
}

/// Stamp and send the loaned frame; `capture_ns` 0 means now. `out` may be NULL. The
/// buffer of the loan must not be touched afterwards.
///
/// # Safety
/// `camera` is an open camera; `out` is NULL or valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_camera_publish(
    camera: *mut lmoe_camera,
    capture_ns: u64,
    out_published: *mut lmoe_published,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let cam = unsafe { handle(camera, "camera") }?;
        let loan =
            cam.loan.take().ok_or_else(|| Fail::new(LMOE_ERR_STATE, "no frame is loaned: call lmoe_camera_loan"))?;
        let p = cam.camera.send(loan, (capture_ns != 0).then_some(capture_ns))?;
        // SAFETY: the caller's contract; NULL means "not wanted".
        if let Some(o) = unsafe { out_published.as_mut() } {
            *o = lmoe_published { sequence: p.sequence, capture_ns: p.capture_ns, publish_ns: p.publish_ns };
        }
        Ok(LMOE_OK)
    })
}

/// Copy a frame from a driver's buffer (`height` rows of `src_stride` bytes, each starting
/// with `width` pixels) into shared memory as tightly packed rows, and send it; `capture_ns`
/// 0 means now. `out` may be NULL. Fails with `LMOE_ERR_STATE` while a loan is open.
///
/// # Safety
/// `camera` is an open camera; `src` is valid for `src_stride * (height - 1) + 3 * width`
/// reads; `out` is NULL or valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_camera_publish_copy(
    camera: *mut lmoe_camera,
    width: u32,
    height: u32,
    format: u32,
    src: *const u8,
    src_stride: usize,
    capture_ns: u64,
    out_published: *mut lmoe_published,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let cam = unsafe { handle(camera, "camera") }?;
        if src.is_null() {
            return Err(null("src"));
        }
        if cam.loan.is_some() {
            return Err(Fail::new(LMOE_ERR_STATE, "a frame is loaned: publish it before copying another"));
        }
        let geom = geometry(width, height, width.saturating_mul(3), format)?;
        let row = geom.stride as usize;
        if src_stride < row {
            return Err(Fail::new(
                LMOE_ERR_INVALID_ARGUMENT,
                format!("src_stride {src_stride} is shorter than a row of {width} pixels ({row} bytes)"),
            ));
        }
        let src_len = src_stride * (height as usize - 1) + row;
        // SAFETY: the caller's contract: `src_len` readable bytes.
        let src = unsafe { std::slice::from_raw_parts(src, src_len) };
        let mut loan = cam.camera.loan(geom, geom.bytes())?;
        for (y, dst) in loan.payload_mut().chunks_exact_mut(row).enumerate() {
            let s = &src[y * src_stride..y * src_stride + row];
            for (d, v) in dst.iter_mut().zip(s) {
                d.write(*v);
            }
        }
        let p = cam.camera.send(loan, (capture_ns != 0).then_some(capture_ns))?;
        // SAFETY: the caller's contract; NULL means "not wanted".
        if let Some(o) = unsafe { out_published.as_mut() } {
            *o = lmoe_published { sequence: p.sequence, capture_ns: p.capture_ns, publish_ns: p.publish_ns };
        }
        Ok(LMOE_OK)
    })
}

/// Close a camera (an open loan is returned unsent). NULL is ignored.
///
/// # Safety
/// `camera` is NULL or an open camera, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn lmoe_camera_free(camera: *mut lmoe_camera) {
    // SAFETY: the caller's contract.
    unsafe { free_box(camera) }
}

// ------------------------------------------------------------------------------------------
// Policy

/// A client together with the node it borrows: the peer lives in a box of its own, never
/// moved or borrowed mutably, and is freed after the client.
struct WithPeer<C> {
    client: ManuallyDrop<C>,
    peer: *mut Peer,
}

impl<C> WithPeer<C> {
    /// A node `role` in `ns` and the client `make` builds on it.
    fn open(ns: &str, role: &str, make: impl FnOnce(&'static Peer) -> Result<C, ClientError>) -> Result<Self, Fail> {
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
unsafe fn open_into<T>(out_ptr: *mut *mut T, what: &str, make: impl FnOnce() -> Result<T, Fail>) -> lmoe_code {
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
unsafe fn free_box<T>(p: *mut T) {
    if !p.is_null() {
        // SAFETY: the caller's contract.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(p) })));
    }
}

/// A robot's client of the policy server (opaque).
pub struct lmoe_policy {
    inner: WithPeer<PolicyClient<'static>>,
    /// What the server inpainted for the chunk last delivered (`None`: a plain request's).
    last_rtc: Option<lmoe_rtc_info>,
}

/// A request for an action chunk.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct lmoe_request {
    /// `proprio_len` values in robot units (the server's `proprio_dim`, see
    /// `lmoe_control_status`).
    pub proprio: *const f32,
    pub proprio_len: usize,
    /// UTF-8 bytes, not necessarily NUL-terminated.
    pub instruction: *const c_char,
    pub instruction_len: usize,
    /// Seed of the initial DDIM noise when `has_noise_seed` is non-zero (same seed, frame and
    /// checkpoint: the same actions); else the server draws one.
    pub noise_seed: u64,
    pub has_noise_seed: u32,
    /// 0: the newest frame; else the newest frame with at least this sequence number.
    pub min_frame_sequence: u64,
    /// Refuse a frame older than this (ns since capture); 0: the server's bound.
    pub max_frame_age_ns: u64,
    /// NULL or "": the default camera stream; else the NUL-terminated name of a camera the
    /// server follows (`lmoe serve --cameras`), whose frame the model sees.
    pub camera: *const c_char,
    /// The robot's control period (ns per row), echoed in [`lmoe_chunk`]; 0: not said. With
    /// [`lmoe_policy_send_rtc`], a non-zero `lmoe_rtc.action_period_ns` is sent instead.
    pub action_period_ns: u64,
}

/// The stamps of one request's stages (CLOCK_MONOTONIC ns; 0 where a stage did not run).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct lmoe_stamps {
    pub capture_ns: u64,
    pub publish_ns: u64,
    pub request_sent_ns: u64,
    pub server_received_ns: u64,
    pub preprocess_done_ns: u64,
    pub vision_done_ns: u64,
    pub lcvr_done_ns: u64,
    pub denoise_done_ns: u64,
    pub response_sent_ns: u64,
}

/// The server's answer to a request, copied out of shared memory.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct lmoe_chunk {
    pub request_id: u64,
    /// `LMOE_STATUS_OK`, or why the server refused (then `error` says more and the actions
    /// are not meaningful).
    pub status: u32,
    /// `horizon` rows of `action_dim` values in `actions`, row-major, robot units.
    pub horizon: u32,
    pub action_dim: u32,
    /// How many of the rows the checkpoint means to be executed.
    pub n_action_steps: u32,
    /// The frame the chunk was computed from.
    pub frame_sequence: u64,
    /// The server's checkpoint version (1 at start, +1 per swap) and content hash.
    pub checkpoint_version: u64,
    pub checkpoint_hash: u64,
    /// When this client took the response.
    pub received_ns: u64,
    pub stamps: lmoe_stamps,
    pub actions: [f32; LMOE_MAX_ACTIONS],
    /// NUL-terminated; "" when OK.
    pub error: [c_char; LMOE_TEXT],
    /// The request's action period, echoed (ns per row; row `i` is meant for the `i`-th tick
    /// after `stamps.capture_ns`); 0: not said.
    pub action_period_ns: u64,
    /// The camera streams the server follows, `n_cameras` of them, the chunk's own first:
    /// each NUL-terminated name ("" is the default stream) and the sequence of its newest
    /// frame when the chunk's frame was taken (0: none yet).
    pub n_cameras: u32,
    pub camera_sequences: [u64; LMOE_MAX_CAMERAS],
    pub camera_names: [[c_char; LMOE_CAMERA_TEXT]; LMOE_MAX_CAMERAS],
}

fn chunk_of(r: &Reply) -> lmoe_chunk {
    let c = &r.chunk;
    let s = &c.stamps;
    let mut out = lmoe_chunk {
        request_id: c.request_id,
        status: c.status,
        horizon: c.horizon,
        action_dim: c.action_dim,
        n_action_steps: c.n_action_steps,
        frame_sequence: c.frame_sequence,
        checkpoint_version: c.checkpoint_version,
        checkpoint_hash: c.checkpoint_hash,
        received_ns: r.received_ns,
        stamps: lmoe_stamps {
            capture_ns: s.capture_ns,
            publish_ns: s.publish_ns,
            request_sent_ns: s.request_sent_ns,
            server_received_ns: s.server_received_ns,
            preprocess_done_ns: s.preprocess_done_ns,
            vision_done_ns: s.vision_done_ns,
            lcvr_done_ns: s.lcvr_done_ns,
            denoise_done_ns: s.denoise_done_ns,
            response_sent_ns: s.response_sent_ns,
        },
        actions: c.actions,
        error: text_field(c.error_text()),
        action_period_ns: c.action_period_ns,
        n_cameras: 0,
        camera_sequences: [0; LMOE_MAX_CAMERAS],
        camera_names: [[0; LMOE_CAMERA_TEXT]; LMOE_MAX_CAMERAS],
    };
    // A received chunk passed its wire checks: at most LMOE_MAX_CAMERAS valid names.
    for (i, (name, seq)) in c.cameras().unwrap_or_default().into_iter().enumerate() {
        for (d, b) in out.camera_names[i].iter_mut().zip(name.bytes()) {
            *d = b as c_char;
        }
        out.camera_sequences[i] = seq;
        out.n_cameras = i as u32 + 1;
    }
    out
}

/// Open a policy client on namespace `ns`. It connects when a server has created the
/// services (now, or at a later send).
///
/// # Safety
/// `ns` is a NUL-terminated string; `out_policy` is valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_policy_open(ns: *const c_char, out_policy: *mut *mut lmoe_policy) -> lmoe_code {
    // SAFETY: the caller's contract.
    unsafe {
        open_into(out_policy, "out_policy", || {
            let inner = WithPeer::open(c_str(ns, "ns")?, "c-robot", PolicyClient::new)?;
            Ok(lmoe_policy { inner, last_rtc: None })
        })
    }
}

/// # Safety
/// `req` is valid for a read and its pointers for their lengths.
unsafe fn query<'a>(req: *const lmoe_request) -> Result<(ActQuery<'a>, &'a lmoe_request), Fail> {
    // SAFETY: the caller's contract.
    let r = unsafe { req.as_ref() }.ok_or_else(|| null("request"))?;
    if r.proprio_len > LMOE_MAX_PROPRIO {
        return Err(Fail::new(
            LMOE_ERR_INVALID_ARGUMENT,
            format!("proprio_len {} is over {LMOE_MAX_PROPRIO}", r.proprio_len),
        ));
    }
    if r.instruction_len > LMOE_MAX_INSTRUCTION {
        return Err(Fail::new(
            LMOE_ERR_INVALID_ARGUMENT,
            format!("instruction_len {} is over {LMOE_MAX_INSTRUCTION} bytes", r.instruction_len),
        ));
    }
    let proprio = unsafe { slice(r.proprio, r.proprio_len, "request.proprio") }?;
    if let Some(i) = proprio.iter().position(|v| !v.is_finite()) {
        return Err(Fail::new(LMOE_ERR_INVALID_ARGUMENT, format!("proprio[{i}] is {}", proprio[i])));
    }
    let bytes = unsafe { slice(r.instruction.cast::<u8>(), r.instruction_len, "request.instruction") }?;
    let instruction = std::str::from_utf8(bytes)
        .map_err(|e| Fail::new(LMOE_ERR_NOT_UTF8, format!("request.instruction is not UTF-8: {e}")))?;
    let mut q = ActQuery::new(instruction, proprio);
    q.frame =
        if r.min_frame_sequence == 0 { FrameSelector::Latest } else { FrameSelector::AtLeast(r.min_frame_sequence) };
    q.max_frame_age = (r.max_frame_age_ns != 0).then(|| duration_ns(r.max_frame_age_ns));
    q.noise_seed = (r.has_noise_seed != 0).then_some(r.noise_seed);
    q.action_period = (r.action_period_ns != 0).then(|| duration_ns(r.action_period_ns));
    if !r.camera.is_null() {
        let camera = unsafe { c_str(r.camera, "request.camera") }?;
        if !camera.is_empty() {
            lmoe_schema::validate_camera(camera)
                .map_err(|e| Fail::new(LMOE_ERR_INVALID_ARGUMENT, format!("request.{e}")))?;
        }
        q.camera = camera;
    }
    Ok((q, r))
}

/// Send a request without waiting; `*request_id` (may be NULL) gets its id. Collect the
/// answer with [`lmoe_policy_poll`] or [`lmoe_policy_wait`]. At most 4 requests may be
/// outstanding per client. Fails at once with `LMOE_ERR_NO_SERVER` when no server runs.
///
/// # Safety
/// `policy` is an open client; `req` as [`lmoe_request`] says; `request_id` is NULL or
/// valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_policy_send(
    policy: *mut lmoe_policy,
    req: *const lmoe_request,
    request_id: *mut u64,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let p = unsafe { handle(policy, "policy") }?;
        let (q, _) = unsafe { query(req) }?;
        let id = p.inner.client.send(&q)?;
        // SAFETY: the caller's contract; NULL means "not wanted".
        if let Some(o) = unsafe { request_id.as_mut() } {
            *o = id;
        }
        Ok(LMOE_OK)
    })
}

fn deliver(p: &mut lmoe_policy, reply: Option<Reply>, out_chunk: &mut MaybeUninit<lmoe_chunk>) -> lmoe_code {
    match reply {
        Some(r) => {
            out_chunk.write(chunk_of(&r));
            p.last_rtc = r.rtc.map(|i| rtc_info_of(i, r.chunk.action_period_ns));
            LMOE_OK
        }
        None => LMOE_NOT_YET,
    }
}

/// Take a response that has arrived, without blocking: `LMOE_OK` and `*chunk` filled, or
/// `LMOE_NOT_YET`. A request older than `deadline_ns` is dropped and reported as
/// `LMOE_ERR_TIMEOUT` (one per call); a server that died as `LMOE_ERR_SERVER_GONE`.
///
/// # Safety
/// `policy` is an open client; `chunk` is valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_policy_poll(
    policy: *mut lmoe_policy,
    deadline_ns: u64,
    chunk: *mut lmoe_chunk,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let p = unsafe { handle(policy, "policy") }?;
        let chunk = unsafe { out(chunk, "chunk") }?;
        let reply = p.inner.client.poll(duration_ns(deadline_ns))?;
        Ok(deliver(p, reply, chunk))
    })
}

/// Like [`lmoe_policy_poll`], sleeping up to `timeout_ns` for a response (woken by the
/// server's event, not by polling). `LMOE_NOT_YET` when none came or nothing is outstanding.
///
/// # Safety
/// `policy` is an open client; `chunk` is valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_policy_wait(
    policy: *mut lmoe_policy,
    timeout_ns: u64,
    deadline_ns: u64,
    chunk: *mut lmoe_chunk,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let p = unsafe { handle(policy, "policy") }?;
        let chunk = unsafe { out(chunk, "chunk") }?;
        let reply = p.inner.client.wait(duration_ns(timeout_ns), duration_ns(deadline_ns))?;
        Ok(deliver(p, reply, chunk))
    })
}

/// Send and wait for this request's answer, at most `timeout_ns`. `LMOE_OK` means the
/// server answered: check `chunk->status`.
///
/// # Safety
/// `policy` is an open client; `req` as [`lmoe_request`] says; `chunk` is valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_policy_request(
    policy: *mut lmoe_policy,
    req: *const lmoe_request,
    timeout_ns: u64,
    chunk: *mut lmoe_chunk,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let p = unsafe { handle(policy, "policy") }?;
        let chunk = unsafe { out(chunk, "chunk") }?;
        let (q, _) = unsafe { query(req) }?;
        let r = p.inner.client.request(&q, duration_ns(timeout_ns))?;
        Ok(deliver(p, Some(r), chunk))
    })
}

/// Real-time chunking's inputs for [`lmoe_policy_send_rtc`]: the request goes to the
/// server's `NS/act_rtc` service, which holds the first `delay` rows of the new chunk to the
/// prefix, blends the overlap and leaves the rest free.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct lmoe_rtc {
    /// `prefix_rows` rows of `prefix_dim` values (the server's `action_dim`), row-major, robot
    /// units: the previous chunk's rows not yet executed, row 0 meant for the tick of this
    /// request's observation (or for `prefix_start_ns`).
    pub prefix: *const f32,
    pub prefix_rows: usize,
    pub prefix_dim: usize,
    /// `d`: rows of the prefix that run before the new chunk can arrive (held exactly); at
    /// most `prefix_rows`.
    pub delay: u32,
    /// `s`: rows a chunk runs before the next request; the overlap is at most `horizon - s`
    /// rows, the delay's held and the rest blended. 0: the delay's rows alone, none blended.
    pub execution_horizon: u32,
    /// The control period (ns per row), echoed in [`lmoe_rtc_info`]; 0: not said.
    pub action_period_ns: u64,
    /// CLOCK_MONOTONIC ns of the tick the prefix's row 0 is meant for; with the period, the
    /// server places the prefix by the ticks between the frame's capture and it. 0: row 0 of
    /// the prefix is row 0 of the chunk.
    pub prefix_start_ns: u64,
}

/// What the server inpainted for a real-time chunking request (`lmoe_wire.h`'s `RtcInfo`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct lmoe_rtc_info {
    /// The action period the rows are meant for (the request's), 0: not said.
    pub action_period_ns: u64,
    /// The chunk's row of the prefix's row 0; rows before it are free.
    pub offset: u32,
    /// Rows held to the prefix, from `offset`.
    pub delay: u32,
    /// Rows of the prefix used (held or blended), from `offset`.
    pub prefix_rows: u32,
}

/// The chunk's echoed period and what its `RtcInfo` says was inpainted.
fn rtc_info_of(r: lmoe_schema::RtcInfo, action_period_ns: u64) -> lmoe_rtc_info {
    lmoe_rtc_info { action_period_ns, offset: r.offset, delay: r.delay, prefix_rows: r.prefix_rows }
}

/// # Safety
/// `rtc` is valid for a read and its prefix for `prefix_rows * prefix_dim` values.
unsafe fn rtc_query<'a>(rtc: *const lmoe_rtc) -> Result<lmoe_client::RtcQuery<'a>, Fail> {
    // SAFETY: the caller's contract.
    let r = unsafe { rtc.as_ref() }.ok_or_else(|| null("rtc"))?;
    let invalid = |m: String| Fail::new(LMOE_ERR_INVALID_ARGUMENT, m);
    if r.prefix_dim > LMOE_MAX_ACTION_DIM || r.prefix_rows > LMOE_MAX_HORIZON {
        return Err(invalid(format!(
            "rtc prefix: {} rows of {}; at most {LMOE_MAX_HORIZON} rows of {LMOE_MAX_ACTION_DIM} fit a request",
            r.prefix_rows, r.prefix_dim
        )));
    }
    if r.prefix_rows > 0 && r.prefix_dim == 0 {
        return Err(invalid(format!("rtc prefix_dim is 0 with {} rows", r.prefix_rows)));
    }
    if r.delay as usize > r.prefix_rows {
        return Err(invalid(format!("rtc delay {} is over the prefix's {} rows", r.delay, r.prefix_rows)));
    }
    if r.execution_horizon as usize > LMOE_MAX_HORIZON {
        return Err(invalid(format!("rtc execution_horizon {} is over {LMOE_MAX_HORIZON}", r.execution_horizon)));
    }
    let prefix = unsafe { slice(r.prefix, r.prefix_rows * r.prefix_dim, "rtc.prefix") }?;
    if let Some(i) = prefix.iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!("rtc prefix[{i}] is {}", prefix[i])));
    }
    Ok(lmoe_client::RtcQuery {
        prefix,
        prefix_dim: r.prefix_dim,
        delay: r.delay as usize,
        execution_horizon: (r.execution_horizon != 0).then_some(r.execution_horizon as usize),
        action_period: (r.action_period_ns != 0).then(|| duration_ns(r.action_period_ns)),
        prefix_start_ns: (r.prefix_start_ns != 0).then_some(r.prefix_start_ns),
    })
}

/// [`lmoe_policy_send`] with real-time chunking's prefix: the answer, collected with
/// [`lmoe_policy_poll`] or [`lmoe_policy_wait`] as any other, has its held rows equal to the
/// prefix's; [`lmoe_policy_last_rtc`] then says where they are.
///
/// # Safety
/// `policy` is an open client; `req` as [`lmoe_request`] says; `rtc` as [`lmoe_rtc`] says;
/// `request_id` is NULL or valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_policy_send_rtc(
    policy: *mut lmoe_policy,
    req: *const lmoe_request,
    rtc: *const lmoe_rtc,
    request_id: *mut u64,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let p = unsafe { handle(policy, "policy") }?;
        let (mut q, _) = unsafe { query(req) }?;
        q.rtc = Some(unsafe { rtc_query(rtc) }?);
        let id = p.inner.client.send(&q)?;
        // SAFETY: the caller's contract; NULL means "not wanted".
        if let Some(o) = unsafe { request_id.as_mut() } {
            *o = id;
        }
        Ok(LMOE_OK)
    })
}

/// What the server inpainted for the chunk that the last successful poll, wait or request on
/// this client delivered: `LMOE_OK` and `*info` filled when it answered a real-time chunking
/// request, `LMOE_NOT_YET` when it answered a plain one (or none was delivered yet).
///
/// # Safety
/// `policy` is an open client; `info` is valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_policy_last_rtc(policy: *const lmoe_policy, info: *mut lmoe_rtc_info) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let p = unsafe { policy.as_ref() }.ok_or_else(|| null("policy"))?;
        let info = unsafe { out(info, "info") }?;
        Ok(match p.last_rtc {
            Some(r) => {
                info.write(r);
                LMOE_OK
            }
            None => LMOE_NOT_YET,
        })
    })
}

/// Requests sent and not yet answered or timed out (0 for NULL).
///
/// # Safety
/// `policy` is NULL or an open client.
#[no_mangle]
pub unsafe extern "C" fn lmoe_policy_outstanding(policy: *const lmoe_policy) -> usize {
    // SAFETY: the caller's contract.
    unsafe { policy.as_ref() }.map_or(0, |p| p.inner.client.outstanding())
}

/// Close a policy client; outstanding requests are abandoned. NULL is ignored.
///
/// # Safety
/// `policy` is NULL or an open client, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn lmoe_policy_free(policy: *mut lmoe_policy) {
    // SAFETY: the caller's contract.
    unsafe { free_box(policy) }
}

// ------------------------------------------------------------------------------------------
// Control

/// A client of the server's control service (opaque).
pub struct lmoe_control {
    inner: WithPeer<ControlClient<'static>>,
}

/// The server's status.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct lmoe_server_status {
    /// Status of the answer (`LMOE_STATUS_OK`).
    pub status: u32,
    /// The live checkpoint's shapes: what `lmoe_request.proprio_len` must be, and what a
    /// chunk holds.
    pub proprio_dim: u32,
    pub action_dim: u32,
    pub horizon: u32,
    pub n_action_steps: u32,
    pub live_version: u64,
    pub live_hash: u64,
    /// Where the live checkpoint came from (a path, or the embedded default).
    pub live_source: [c_char; LMOE_TEXT],
    pub message: [c_char; LMOE_TEXT],
}

/// The answers to a swap.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct lmoe_swap_result {
    /// `LMOE_STATUS_ACCEPTED` with a ticket, or why the swap was refused at once.
    pub first_status: u32,
    /// The load's final answer when waited for (`LMOE_STATUS_OK`: live now), else
    /// `LMOE_STATUS_NONE`.
    pub final_status: u32,
    pub ticket: u64,
    /// The live version after the final answer (or at the first when not waited).
    pub live_version: u64,
    pub message: [c_char; LMOE_TEXT],
}

/// Open a control client on namespace `ns`; it connects on first use.
///
/// # Safety
/// `ns` is a NUL-terminated string; `out_control` is valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_control_open(ns: *const c_char, out_control: *mut *mut lmoe_control) -> lmoe_code {
    // SAFETY: the caller's contract.
    unsafe {
        open_into(out_control, "out_control", || {
            let inner = WithPeer::open(c_str(ns, "ns")?, "c-control", ControlClient::new)?;
            Ok(lmoe_control { inner })
        })
    }
}

/// Ask the server for its status, waiting up to `timeout_ns`.
///
/// # Safety
/// `control` is an open control client; `status` is valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_control_status(
    control: *mut lmoe_control,
    timeout_ns: u64,
    status: *mut lmoe_server_status,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let c = unsafe { handle(control, "control") }?;
        let status = unsafe { out(status, "status") }?;
        let r = c.inner.client.status(duration_ns(timeout_ns))?;
        status.write(lmoe_server_status {
            status: r.status,
            proprio_dim: r.live_proprio_dim,
            action_dim: r.live_action_dim,
            horizon: r.live_horizon,
            n_action_steps: r.live_action_steps,
            live_version: r.live_version,
            live_hash: r.live_hash,
            live_source: text_field(r.live_source_text()),
            message: text_field(r.message_text()),
        });
        Ok(LMOE_OK)
    })
}

/// Ask the server to load the checkpoint at `path` (a path the server can read, inside its
/// allowed directory) and switch to it without stopping. With `wait` non-zero, also wait
/// for the load's final answer; `timeout_ns` bounds the whole call.
///
/// # Safety
/// `control` is an open control client; `path` is a NUL-terminated string; `result` is
/// valid for a write.
#[no_mangle]
pub unsafe extern "C" fn lmoe_control_swap(
    control: *mut lmoe_control,
    path: *const c_char,
    wait: u32,
    timeout_ns: u64,
    result: *mut lmoe_swap_result,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let c = unsafe { handle(control, "control") }?;
        let result = unsafe { out(result, "result") }?;
        let path = unsafe { c_str(path, "path") }?;
        let o = c.inner.client.swap(path, wait != 0, duration_ns(timeout_ns))?;
        let last = o.last.as_ref().unwrap_or(&o.first);
        result.write(lmoe_swap_result {
            first_status: o.first.status,
            final_status: o.last.as_ref().map_or(LMOE_STATUS_NONE, |l| l.status),
            ticket: o.first.ticket,
            live_version: last.live_version,
            message: text_field(last.message_text()),
        });
        Ok(LMOE_OK)
    })
}

/// Close a control client. NULL is ignored.
///
/// # Safety
/// `control` is NULL or an open control client, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn lmoe_control_free(control: *mut lmoe_control) {
    // SAFETY: the caller's contract.
    unsafe { free_box(control) }
}

#[cfg(test)]
mod tests {
    use super::*;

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
