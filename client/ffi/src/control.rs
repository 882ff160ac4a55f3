//! `lmoe_control`: the server's status and live checkpoint swaps.

use std::ffi::c_char;

use lmoe_client::ControlClient;

use crate::error::{c_str, duration_ns, guard, handle, out, text_field};
use crate::handle::{free_box, open_into, WithPeer};
use crate::{lmoe_code, LMOE_OK, LMOE_STATUS_NONE, LMOE_TEXT};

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
        // SAFETY: the caller's contract.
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
/// allowed directory) and switch its default head set to it without stopping. With `wait`
/// non-zero, also wait for the load's final answer; `timeout_ns` bounds the whole call.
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
    // SAFETY: the caller's contract; a NULL name is the default head set.
    unsafe { lmoe_control_swap_heads(control, std::ptr::null(), path, wait, timeout_ns, result) }
}

/// [`lmoe_control_swap`] for the head set `heads` (NULL or "": the default one; else the
/// NUL-terminated name of a head set the server serves); the others keep serving.
///
/// # Safety
/// As [`lmoe_control_swap`]; `heads` is NULL or a NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn lmoe_control_swap_heads(
    control: *mut lmoe_control,
    heads: *const c_char,
    path: *const c_char,
    wait: u32,
    timeout_ns: u64,
    result: *mut lmoe_swap_result,
) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let c = unsafe { handle(control, "control") }?;
        // SAFETY: the caller's contract.
        let result = unsafe { out(result, "result") }?;
        // SAFETY: the caller's contract.
        let path = unsafe { c_str(path, "path") }?;
        let heads = match heads.is_null() {
            true => "",
            // SAFETY: the caller's contract.
            false => unsafe { c_str(heads, "heads") }?,
        };
        let o = c.inner.client.swap_heads(heads, path, wait != 0, duration_ns(timeout_ns))?;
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
