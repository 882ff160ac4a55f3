//! `NS/control` answers: the server's counters and its control response.

use iceoryx2::prelude::*;

use super::*;

/// Server counters since start.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("lmoe::Counters")]
pub struct Counters {
    pub uptime_ns: u64,
    pub frames_received: u64,
    pub bad_frames: u64,
    pub requests: u64,
    pub responses_ok: u64,
    pub responses_error: u64,
    pub swaps_ok: u64,
    pub swaps_failed: u64,
    pub control_requests: u64,
    pub dead_nodes_cleaned: u64,
    /// Bytes the server's heap allocator has handed out and not taken back (0 when the
    /// server does not count).
    pub heap_live_bytes: u64,
    /// Requests whose client had dropped its pending response (or vanished) by the time the
    /// server got to them: not computed, or computed and not deliverable. Every received
    /// request ends as exactly one of `responses_ok`, `responses_error`, this, or is still
    /// waiting (`requests_waiting`).
    pub requests_abandoned: u64,
    /// Received requests not yet answered (a gauge, not a count).
    pub requests_waiting: u64,
    /// iceoryx2 errors on receiving frames, requests or events, and on sending responses
    /// or wake-ups; each is counted and the server carries on.
    pub ipc_errors: u64,
    /// Times every client with queued requests was at its budget of requests held by the
    /// server (`ACT_MAX_ACTIVE_PER_CLIENT`): the server answered before taking more.
    pub budget_waits: u64,
    /// Dead nodes the last clean-up could not remove (a gauge): iceoryx2 0.10 cannot remove
    /// a node whose process was killed while creating it, and every scan pays for each.
    pub dead_nodes_unremovable: u64,
    /// How long the server's dead-node scan under way has been running (0: none). A scan
    /// that never ends is an iceoryx2 hang confined to the server's janitor thread.
    pub dead_node_scan_running_ms: u64,
    /// Answered requests that said a deadline (`ActRequest::deadline_ns`).
    pub deadline_requests: u64,
    /// Of those, the ones answered after their deadline.
    pub deadline_misses: u64,
}

/// One head set a server serves: a policy's heads on the server's one frozen backbone.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lmoe::HeadSetInfo")]
pub struct HeadSetInfo {
    /// Its live checkpoint's version (monotonic per server, shared by every head set) and
    /// content hash.
    pub version: u64,
    pub hash: u64,
    /// Requests answered by this head set, and of those that said a deadline, the ones
    /// answered after it.
    pub requests: u64,
    pub deadline_misses: u64,
    pub proprio_dim: u32,
    pub action_dim: u32,
    pub horizon: u32,
    pub action_steps: u32,
    pub name_len: u32,
    pub source_len: u32,
    /// The arithmetic of its heads' linear layers ([`PRECISION_F32`], [`PRECISION_BF16`],
    /// [`PRECISION_INT8`]).
    pub precision: u32,
    pub _reserved: u32,
    pub name: [u8; MAX_HEADS_NAME],
    pub source: [u8; MAX_RECORD_TEXT],
}

// SAFETY: repr(C), integers and arrays of them.
unsafe impl Pod for HeadSetInfo {}

impl HeadSetInfo {
    pub fn name_text(&self) -> &str {
        read_text(&self.name, self.name_len, "name").unwrap_or("")
    }
    pub fn source_text(&self) -> &str {
        read_text(&self.source, self.source_len, "source").unwrap_or("")
    }
    pub fn set_name(&mut self, s: &str) {
        self.name_len = write_text_truncated(&mut self.name, s) as u32;
    }
    pub fn set_source(&mut self, s: &str) {
        self.source_len = write_text_truncated(&mut self.source, s) as u32;
    }
}

/// The server's answer to a [`ControlRequest`]. A swap gets an `Accepted` response with
/// its ticket at once and a final one (`final_response` = 1) when the load has ended.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lmoe::ControlResponse")]
pub struct ControlResponse {
    pub protocol: u32,
    pub status: u32,
    pub request_id: u64,
    /// The swap's ticket (0 for status).
    pub ticket: u64,
    /// The default head set's live checkpoint (`head_sets[0]`); every head set is in
    /// `head_sets`.
    pub live_version: u64,
    pub live_hash: u64,
    pub counters: Counters,
    /// 1 on the last response to this request.
    pub final_response: u32,
    pub message_len: u32,
    pub live_source_len: u32,
    pub n_history: u32,
    /// The live checkpoint's shapes: what a request's `proprio_len` must be, and what a
    /// chunk holds (`live_horizon` rows of `live_action_dim`). 0 in a response to a request
    /// that failed to decode.
    pub live_proprio_dim: u32,
    pub live_action_dim: u32,
    pub live_horizon: u32,
    /// Actions per chunk meant to be executed (`n_action_steps`).
    pub live_action_steps: u32,
    pub message: [u8; MAX_ERROR],
    pub live_source: [u8; MAX_RECORD_TEXT],
    /// Newest last; `n_history` are filled.
    pub history: [LoadRecord; MAX_HISTORY],
    /// The head sets served, `n_head_sets` of them, the default first.
    pub n_head_sets: u32,
    /// The backbone's arithmetic ([`PRECISION_F32`], [`PRECISION_BF16`], [`PRECISION_INT8`]).
    pub backbone_precision: u32,
    pub head_sets: [HeadSetInfo; MAX_HEAD_SETS],
}

// SAFETY: repr(C), integers, arrays of them and Pod records.
unsafe impl Pod for ControlResponse {}

impl ControlResponse {
    pub fn zeroed() -> Self {
        let mut r = <Self as Pod>::zeroed();
        r.protocol = PROTOCOL_VERSION;
        r
    }
    pub fn status(&self) -> Option<Status> {
        Status::from_code(self.status)
    }
    pub fn set_message(&mut self, status: Status, message: &str) {
        self.status = status.code();
        self.message_len = write_text_truncated(&mut self.message, message) as u32;
    }
    pub fn message_text(&self) -> &str {
        read_text(&self.message, self.message_len, "message").unwrap_or("")
    }
    pub fn live_source_text(&self) -> &str {
        read_text(&self.live_source, self.live_source_len, "live_source").unwrap_or("")
    }
    pub fn set_live_source(&mut self, s: &str) {
        self.live_source_len = write_text_truncated(&mut self.live_source, s) as u32;
    }
    /// The filled load records, newest last (bounded, whatever `n_history` says).
    pub fn history(&self) -> &[LoadRecord] {
        &self.history[..(self.n_history as usize).min(MAX_HISTORY)]
    }
    /// The head sets served, the default first.
    pub fn head_sets(&self) -> &[HeadSetInfo] {
        &self.head_sets[..(self.n_head_sets as usize).min(MAX_HEAD_SETS)]
    }

    /// Check protocol, status and bounds of a received response. Never panics.
    pub fn validate(&self) -> Result<Status, WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol });
        }
        let status = Status::from_code(self.status).ok_or(WireError::Code { field: "status", got: self.status })?;
        if self.n_history as usize > MAX_HISTORY {
            return Err(WireError::Length { field: "n_history", got: self.n_history as u64, max: MAX_HISTORY as u64 });
        }
        if self.n_head_sets as usize > MAX_HEAD_SETS {
            let n = self.n_head_sets as u64;
            return Err(WireError::Length { field: "n_head_sets", got: n, max: MAX_HEAD_SETS as u64 });
        }
        for h in self.head_sets() {
            read_text(&h.name, h.name_len, "head_sets.name")?;
            read_text(&h.source, h.source_len, "head_sets.source")?;
            if h.precision > PRECISION_INT8 {
                return Err(WireError::Code { field: "head_sets.precision", got: h.precision });
            }
        }
        read_text(&self.message, self.message_len, "message")?;
        read_text(&self.live_source, self.live_source_len, "live_source")?;
        Ok(status)
    }
}
