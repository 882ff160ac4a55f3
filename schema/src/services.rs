//! Service names and their quality-of-service settings: part of the contract, because a
//! peer that opens a service with other settings fails to connect.

use crate::WireError;

/// Namespace used when none is given.
pub const DEFAULT_NAMESPACE: &str = "lmoe";

/// Event ids on the server's wake-up service: what the notifier wants looked at.
pub const WAKE_FRAME: usize = 1;
pub const WAKE_ACT: usize = 2;
pub const WAKE_CONTROL: usize = 3;
/// Used inside the server (a background load finished).
pub const WAKE_INTERNAL: usize = 4;
/// Largest event id on the wake-up services.
pub const WAKE_MAX_EVENT_ID: usize = 8;

/// Frames queued per subscriber. The server only wants the newest; older ones are
/// overwritten (safe overflow), so a slow server never blocks the camera.
pub const FRAME_SUBSCRIBER_BUFFER: usize = 2;
/// Frames a subscriber may hold at once (the newest it is using, plus one being received).
pub const FRAME_SUBSCRIBER_BORROWED: usize = 2;
/// Frame subscribers (the server, a monitor, a benchmark).
pub const FRAME_MAX_SUBSCRIBERS: usize = 4;
/// Camera publishers of one namespace.
pub const FRAME_MAX_PUBLISHERS: usize = 2;
/// Robots (act clients) per namespace.
pub const ACT_MAX_CLIENTS: usize = 16;
/// Requests one robot may have outstanding.
pub const ACT_MAX_ACTIVE_PER_CLIENT: usize = 4;
/// Control clients (`lmoe swap`, `lmoe status`) at once.
pub const CONTROL_MAX_CLIENTS: usize = 8;
/// Nodes per service (server, camera, robots, tools).
pub const MAX_NODES: usize = 32;

/// The service names of one namespace.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// Publish-subscribe `[u8]` with a `FrameHeader` user header.
    pub frames: String,
    /// Event: anyone who has something for the server (see `WAKE_*` ids).
    pub server_wake: String,
    /// Request-response `ActRequest` -> `ActionChunk`.
    pub act: String,
    /// Request-response `ControlRequest` -> `ControlResponse`.
    pub control: String,
    /// Event: the server has sent responses.
    pub client_wake: String,
}

impl ServiceNames {
    pub fn new(namespace: &str) -> Result<Self, WireError> {
        validate_namespace(namespace)?;
        let n = |s: &str| format!("{namespace}/{s}");
        Ok(Self {
            frames: n("frames"),
            server_wake: n("server_wake"),
            act: n("act"),
            control: n("control"),
            client_wake: n("client_wake"),
        })
    }
}

/// A namespace is 1 to 64 characters of `[A-Za-z0-9_-]`, with `/` between parts.
pub fn validate_namespace(ns: &str) -> Result<(), WireError> {
    let bad = |reason: &str| Err(WireError::Value { field: "namespace", reason: format!("'{ns}' {reason}") });
    if ns.is_empty() || ns.len() > 64 {
        return bad("must have 1 to 64 characters");
    }
    if ns.split('/').any(|p| p.is_empty()) {
        return bad("has an empty part");
    }
    if !ns.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '/') {
        return bad("may only use letters, digits, '_', '-' and '/'");
    }
    Ok(())
}
