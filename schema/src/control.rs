//! `NS/control`: swap and status requests, and the load history they report.

use iceoryx2::prelude::*;

use super::*;

/// Control operations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ControlOp {
    /// Report the live checkpoint, load history and counters.
    Status = 1,
    /// Load, validate and switch to the checkpoint at `path`.
    Swap = 2,
}

impl ControlOp {
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::Status),
            2 => Some(Self::Swap),
            _ => None,
        }
    }
}

/// A request on the control service.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lmoe::ControlRequest")]
pub struct ControlRequest {
    pub protocol: u32,
    /// A [`ControlOp`] code.
    pub op: u32,
    pub request_id: u64,
    pub path_len: u32,
    /// Bytes of `heads`.
    pub heads_len: u32,
    /// UTF-8 checkpoint path for `Swap`.
    pub path: [u8; MAX_PATH],
    /// For `Swap`: the head set to replace ([`validate_heads`]); empty: the default one.
    pub heads: [u8; MAX_HEADS_NAME],
}

// SAFETY: repr(C), integers and arrays of them.
unsafe impl Pod for ControlRequest {}

/// A checked control request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CheckedControl<'a> {
    Status,
    /// `heads`: `""` for the server's default head set.
    Swap {
        path: &'a str,
        heads: &'a str,
    },
}

impl ControlRequest {
    pub fn new(op: ControlOp, request_id: u64, path: &str) -> Result<Self, WireError> {
        let mut r = <Self as Pod>::zeroed();
        r.protocol = PROTOCOL_VERSION;
        r.op = op as u32;
        r.request_id = request_id;
        r.path_len = write_text(&mut r.path, path, "path")? as u32;
        Ok(r)
    }

    /// For `Swap`: name the head set to replace (`""`: the default one).
    pub fn set_heads(&mut self, heads: &str) -> Result<(), WireError> {
        self.heads_len = write_name(&mut self.heads, heads, "heads", validate_heads)?;
        Ok(())
    }

    /// Check protocol, operation, bounds and UTF-8. Never panics, whatever the bytes.
    pub fn validate(&self) -> Result<CheckedControl<'_>, WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol });
        }
        let op = ControlOp::from_code(self.op)
            .ok_or(WireError::Code { field: "op", got: self.op }.answered_with(Status::UnknownOperation))?;
        let path = read_text(&self.path, self.path_len, "path")?;
        Ok(match op {
            ControlOp::Status => CheckedControl::Status,
            ControlOp::Swap => {
                if path.is_empty() {
                    return Err(WireError::Value { field: "path", reason: "is empty".into() });
                }
                let heads = read_name(&self.heads, self.heads_len, "heads", validate_heads)?;
                CheckedControl::Swap { path, heads }
            }
        })
    }
}

/// One checkpoint load attempt (the start-up load is the first).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lmoe::LoadRecord")]
pub struct LoadRecord {
    /// Swap ticket: the load's number in this server, from 1.
    pub ticket: u64,
    /// Version given to the checkpoint when it went live; 0 when the load failed.
    pub version: u64,
    pub hash: u64,
    pub requested_ns: u64,
    /// 0 while loading.
    pub finished_ns: u64,
    /// A [`Status`] code: `Accepted` while loading, then `Ok` or why it failed.
    pub status: u32,
    pub source_len: u32,
    pub reason_len: u32,
    /// Bytes of `heads`.
    pub heads_len: u32,
    pub source: [u8; MAX_RECORD_TEXT],
    pub reason: [u8; MAX_RECORD_TEXT],
    /// The head set the load was for.
    pub heads: [u8; MAX_HEADS_NAME],
}

// SAFETY: repr(C), integers and arrays of them.
unsafe impl Pod for LoadRecord {}

impl LoadRecord {
    pub fn source_text(&self) -> &str {
        read_text(&self.source, self.source_len, "source").unwrap_or("")
    }
    pub fn reason_text(&self) -> &str {
        read_text(&self.reason, self.reason_len, "reason").unwrap_or("")
    }
    pub fn set_source(&mut self, s: &str) {
        self.source_len = write_text_truncated(&mut self.source, s) as u32;
    }
    pub fn set_reason(&mut self, s: &str) {
        self.reason_len = write_text_truncated(&mut self.reason, s) as u32;
    }
    pub fn heads_text(&self) -> &str {
        read_text(&self.heads, self.heads_len, "heads").unwrap_or("")
    }
    pub fn set_heads(&mut self, s: &str) {
        self.heads_len = write_text_truncated(&mut self.heads, s) as u32;
    }
}
