//! Real-time chunking on `lmoe_policy`: a request with the executing prefix, and what the
//! server says it inpainted.

use lmoe_schema::RtcInfo;

use crate::error::{duration_ns, guard, handle, null, out, slice, Fail};
use crate::policy::{lmoe_policy, lmoe_request, query};
use crate::{lmoe_code, LMOE_ERR_INVALID_ARGUMENT, LMOE_MAX_ACTION_DIM, LMOE_MAX_HORIZON, LMOE_NOT_YET, LMOE_OK};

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
    /// The control period (ns per row), echoed in the chunk's `action_period_ns`; 0: not said.
    pub action_period_ns: u64,
    /// CLOCK_MONOTONIC ns of the tick the prefix's row 0 is meant for; with the period, the
    /// server places the prefix by the ticks between the frame's capture and it. 0: row 0 of
    /// the prefix is row 0 of the chunk.
    pub prefix_start_ns: u64,
}

/// # Safety
/// `rtc` is valid for a read and its prefix for `prefix_rows * prefix_dim` values.
pub(crate) unsafe fn rtc_query<'a>(rtc: *const lmoe_rtc) -> Result<lmoe_client::RtcQuery<'a>, Fail> {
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
    // SAFETY: the caller's contract.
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
        // SAFETY: the caller's contract.
        let (mut q, _) = unsafe { query(req) }?;
        // SAFETY: the caller's contract.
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
pub unsafe extern "C" fn lmoe_policy_last_rtc(policy: *const lmoe_policy, info: *mut RtcInfo) -> lmoe_code {
    guard(|| {
        // SAFETY: the caller's contract.
        let p = unsafe { policy.as_ref() }.ok_or_else(|| null("policy"))?;
        // SAFETY: the caller's contract.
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
