//! Service names and their quality-of-service settings: part of the contract, because a
//! peer that creates a service with other settings decides them for everyone.
//!
//! # Who creates what
//!
//! The policy server creates all six services of its namespace, with exactly the settings
//! below. Every other peer (camera, robot, control tool, a third party's client) only
//! *opens* them, requesting no settings (iceoryx2 then checks the types alone), and retries
//! while they do not exist yet. A server that finds a service already created by someone
//! else adopts it, logs every setting that differs from these, and serves.

use crate::WireError;

/// Namespace used when none is given.
pub const DEFAULT_NAMESPACE: &str = "lmoe";

/// Event ids on `NS/server_wake` (what the notifier wants looked at). A client that sends a
/// request must notify `server_wake` with the matching id, or the request waits for the
/// server's housekeeping tick (250 ms by default).
pub const WAKE_FRAME: usize = 1;
pub const WAKE_ACT: usize = 2;
pub const WAKE_CONTROL: usize = 3;
/// Used inside the server (a background load finished).
pub const WAKE_INTERNAL: usize = 4;
/// Largest event id on both wake-up services (`event_id_max_value`).
pub const WAKE_MAX_EVENT_ID: usize = 8;
// On `NS/client_wake` the server notifies WAKE_ACT after each act response and WAKE_CONTROL
// after each control response; every client wakes and looks at its own pending responses.

/// `NS/frames`: frames queued per subscriber. The server only wants the newest; older ones
/// are overwritten (safe overflow), so a slow server never blocks the camera.
pub const FRAME_SUBSCRIBER_BUFFER: usize = 2;
/// `NS/frames`: frames a subscriber may hold at once (the newest in use plus one arriving).
pub const FRAME_SUBSCRIBER_BORROWED: usize = 2;
/// `NS/frames`: subscribers (the server, a monitor, a benchmark).
pub const FRAME_MAX_SUBSCRIBERS: usize = 4;
/// `NS/frames`: camera publishers of one namespace.
pub const FRAME_MAX_PUBLISHERS: usize = 2;
/// `NS/frames`: samples replayed to a late subscriber (none: only live frames count).
pub const FRAME_HISTORY: usize = 0;
/// `NS/act` (and `NS/act_rtc`, each): robots (act clients) per namespace.
pub const ACT_MAX_CLIENTS: usize = 16;
/// `NS/act` and `NS/control`: servers (one policy server per namespace).
pub const MAX_SERVERS: usize = 1;
/// `NS/act`: requests one client may have outstanding; also how many of one client's
/// requests the server holds at once (its per-client budget).
pub const ACT_MAX_ACTIVE_PER_CLIENT: usize = 4;
/// `NS/control`: control clients (`lmoe swap`, `lmoe status`) at once.
pub const CONTROL_MAX_CLIENTS: usize = 8;
/// `NS/control`: requests one control client may have outstanding.
pub const CONTROL_MAX_ACTIVE_PER_CLIENT: usize = 2;
/// `NS/control`: responses buffered per request (a swap gets two: accepted, then final).
pub const CONTROL_RESPONSE_BUFFER: usize = 4;
/// Nodes per service (server, camera, robots, tools); also listeners and notifiers per
/// event service.
pub const MAX_NODES: usize = 32;

/// The service names of one namespace.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// Publish-subscribe `[u8]` with a `FrameHeader` user header: the default camera's
    /// stream; named cameras publish on `NS/frames/<camera>` ([`Self::camera_frames`]).
    pub frames: String,
    /// Event: anyone who has something for the server (see `WAKE_*` ids).
    pub server_wake: String,
    /// Request-response `ActRequest` -> `ActionChunk`.
    pub act: String,
    /// Request-response `ActRequestRtc` -> `ActionChunkRtc` (real-time chunking), with the
    /// settings of `act`.
    pub act_rtc: String,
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
            act_rtc: n("act_rtc"),
            control: n("control"),
            client_wake: n("client_wake"),
        })
    }
}

impl ServiceNames {
    /// The frame stream of `camera`: `NS/frames/<camera>`, or the default stream `NS/frames`
    /// for `""`. Every stream has the settings of the default one.
    pub fn camera_frames(&self, camera: &str) -> Result<String, WireError> {
        if camera.is_empty() {
            return Ok(self.frames.clone());
        }
        validate_camera(camera)?;
        Ok(format!("{}/{camera}", self.frames))
    }
}

/// A camera's name is 1 to [`MAX_CAMERA_NAME`](crate::MAX_CAMERA_NAME) characters of
/// `[A-Za-z0-9_-]` (one part of a service name; `""` names the default stream, where
/// that is allowed).
pub fn validate_camera(camera: &str) -> Result<(), WireError> {
    validate_name("camera", camera, crate::MAX_CAMERA_NAME)
}

/// A head set's name (`lmoe serve --checkpoint NAME=FILE`) is 1 to [`MAX_HEADS_NAME`](crate::MAX_HEADS_NAME)
/// characters of `[A-Za-z0-9_-]`.
pub fn validate_heads(name: &str) -> Result<(), WireError> {
    validate_name("heads", name, crate::MAX_HEADS_NAME)
}

/// A camera's or head set's name: 1 to `max` characters of `[A-Za-z0-9_-]`.
fn validate_name(field: &'static str, name: &str, max: usize) -> Result<(), WireError> {
    let bad = |reason: &str| Err(WireError::Value { field, reason: format!("'{name}' {reason}") });
    if name.is_empty() || name.len() > max {
        return bad(&format!("must have 1 to {max} characters"));
    }
    if !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        return bad("may only use letters, digits, '_' and '-'");
    }
    Ok(())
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
