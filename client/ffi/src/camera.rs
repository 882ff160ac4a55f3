//! `lmoe_camera`: publishing frames, loaned in shared memory or copied.

use std::ffi::c_char;

use lmoe_client::{CameraPublisher, FrameGeometry, FrameLoan, Peer};
use lmoe_schema::PixelFormat;

use crate::error::{c_str, guard, handle, null, out, Fail};
use crate::handle::{free_box, open_into};
use crate::{lmoe_code, LMOE_ERR_INVALID_ARGUMENT, LMOE_ERR_STATE, LMOE_OK};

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

pub(crate) fn geometry(width: u32, height: u32, stride: u32, format: u32) -> Result<FrameGeometry, Fail> {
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
        // SAFETY: the caller's contract.
        let pixels = unsafe { out(pixels, "pixels") }?;
        // SAFETY: the caller's contract.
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
