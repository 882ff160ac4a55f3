//! `lmoe_policy`: requests and their action chunks.

use std::ffi::c_char;
use std::mem::MaybeUninit;

use lmoe_client::{ActQuery, PolicyClient, Reply};
use lmoe_schema::{FrameSelector, RtcInfo, StageStamps};

use crate::error::{c_str, duration_ns, guard, handle, null, out, slice, text_field, Fail};
use crate::handle::{free_box, open_into, WithPeer};
use crate::{
    lmoe_code, LMOE_CAMERA_TEXT, LMOE_ERR_INVALID_ARGUMENT, LMOE_ERR_NOT_UTF8, LMOE_HEADS_TEXT, LMOE_MAX_ACTIONS,
    LMOE_MAX_CAMERAS, LMOE_MAX_INSTRUCTION, LMOE_MAX_PROPRIO, LMOE_NOT_YET, LMOE_OK, LMOE_TEXT,
};

/// A robot's client of the policy server (opaque).
pub struct lmoe_policy {
    pub(crate) inner: WithPeer<PolicyClient<'static>>,
    /// What the server inpainted for the chunk last delivered (`None`: a plain request's).
    pub(crate) last_rtc: Option<RtcInfo>,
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
    /// NULL or "": the server's default head set; else the NUL-terminated name of a head set
    /// it serves (`lmoe serve --checkpoint NAME=FILE`).
    pub heads: *const c_char,
    /// CLOCK_MONOTONIC ns by which the robot needs the chunk (when its queued actions run
    /// out): the server orders each round of requests by it and counts misses. 0: not said.
    pub deadline_ns: u64,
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
    /// Each stage's CLOCK_MONOTONIC stamp (the wire's `StageStamps`).
    pub stamps: StageStamps,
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
    /// The head set that computed the chunk, NUL-terminated.
    pub heads: [c_char; LMOE_HEADS_TEXT],
    /// 1 when the server sent the chunk after the request's `deadline_ns`, else 0.
    pub deadline_missed: u32,
    /// The backbone's arithmetic: `LMOE_PRECISION_F32` (exact), `_BF16` or `_INT8` (opt-in).
    pub backbone_precision: u32,
    /// The policy heads' arithmetic, the same codes.
    pub heads_precision: u32,
}

pub(crate) fn chunk_of(r: &Reply) -> lmoe_chunk {
    let c = &r.chunk;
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
        stamps: c.stamps,
        actions: c.actions,
        error: text_field(c.error_text()),
        action_period_ns: c.action_period_ns,
        n_cameras: 0,
        camera_sequences: [0; LMOE_MAX_CAMERAS],
        camera_names: [[0; LMOE_CAMERA_TEXT]; LMOE_MAX_CAMERAS],
        heads: [0; LMOE_HEADS_TEXT],
        deadline_missed: c.deadline_missed,
        backbone_precision: c.backbone_precision,
        heads_precision: c.heads_precision,
    };
    for (d, b) in out.heads.iter_mut().zip(c.heads_text().bytes().take(LMOE_HEADS_TEXT - 1)) {
        *d = b as c_char;
    }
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
pub(crate) unsafe fn query<'a>(req: *const lmoe_request) -> Result<(ActQuery<'a>, &'a lmoe_request), Fail> {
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
    // SAFETY: the caller's contract.
    let proprio = unsafe { slice(r.proprio, r.proprio_len, "request.proprio") }?;
    if let Some(i) = proprio.iter().position(|v| !v.is_finite()) {
        return Err(Fail::new(LMOE_ERR_INVALID_ARGUMENT, format!("proprio[{i}] is {}", proprio[i])));
    }
    // SAFETY: the caller's contract.
    let bytes = unsafe { slice(r.instruction.cast::<u8>(), r.instruction_len, "request.instruction") }?;
    let instruction = std::str::from_utf8(bytes)
        .map_err(|e| Fail::new(LMOE_ERR_NOT_UTF8, format!("request.instruction is not UTF-8: {e}")))?;
    let mut q = ActQuery::new(instruction, proprio);
    q.frame =
        if r.min_frame_sequence == 0 { FrameSelector::Latest } else { FrameSelector::AtLeast(r.min_frame_sequence) };
    q.max_frame_age = (r.max_frame_age_ns != 0).then(|| duration_ns(r.max_frame_age_ns));
    q.noise_seed = (r.has_noise_seed != 0).then_some(r.noise_seed);
    q.action_period = (r.action_period_ns != 0).then(|| duration_ns(r.action_period_ns));
    // SAFETY: the caller's contract (each NULL or a NUL-terminated string).
    q.camera = unsafe { name_field(r.camera, "request.camera", lmoe_schema::validate_camera) }?;
    // SAFETY: as above.
    q.heads = unsafe { name_field(r.heads, "request.heads", lmoe_schema::validate_heads) }?;
    q.deadline_ns = (r.deadline_ns != 0).then_some(r.deadline_ns);
    Ok((q, r))
}

/// A camera or head-set name field: NULL or "" is the default (""), else a name `check`
/// accepts.
///
/// # Safety
/// `p` is NULL or a NUL-terminated string that outlives the result.
unsafe fn name_field<'a>(
    p: *const c_char,
    what: &'static str,
    check: fn(&str) -> Result<(), lmoe_schema::WireError>,
) -> Result<&'a str, Fail> {
    if p.is_null() {
        return Ok("");
    }
    // SAFETY: the caller's contract.
    let name = unsafe { c_str(p, what) }?;
    if !name.is_empty() {
        check(name).map_err(|e| Fail::new(LMOE_ERR_INVALID_ARGUMENT, format!("request.{e}")))?;
    }
    Ok(name)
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
        // SAFETY: the caller's contract.
        let (q, _) = unsafe { query(req) }?;
        let id = p.inner.client.send(&q)?;
        // SAFETY: the caller's contract; NULL means "not wanted".
        if let Some(o) = unsafe { request_id.as_mut() } {
            *o = id;
        }
        Ok(LMOE_OK)
    })
}

pub(crate) fn deliver(p: &mut lmoe_policy, reply: Option<Reply>, out_chunk: &mut MaybeUninit<lmoe_chunk>) -> lmoe_code {
    match reply {
        Some(r) => {
            out_chunk.write(chunk_of(&r));
            p.last_rtc = r.rtc;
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
        // SAFETY: the caller's contract.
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
        // SAFETY: the caller's contract.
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
        // SAFETY: the caller's contract.
        let chunk = unsafe { out(chunk, "chunk") }?;
        // SAFETY: the caller's contract.
        let (q, _) = unsafe { query(req) }?;
        let r = p.inner.client.request(&q, duration_ns(timeout_ns))?;
        Ok(deliver(p, Some(r), chunk))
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
