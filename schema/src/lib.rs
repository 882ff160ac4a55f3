//! The wire contract between lmoe's camera, robot and policy server: the only types that
//! cross a process boundary, and the names of the services that carry them.
//!
//! Every type is `#[repr(C)]`, plain old data (all-zero bytes are a valid value), and has
//! an explicit iceoryx2 type name, so Rust, C (`include/lmoe_wire.h`) and Python
//! (`python/lmoe_wire.py`) peers see the same service types. Layout tests pin every size,
//! alignment and field offset, and check the C and Python mirrors against them.
//!
//! Bump [`PROTOCOL_VERSION`] on any change to a layout or to the meaning of a field.
//!
//! ```
//! use lmoe_schema::{ActRequest, FrameSelector, Status};
//! let mut req = ActRequest::zeroed();
//! req.request_id = 7;
//! req.set_instruction("pick up the red block").unwrap();
//! req.set_proprio(&[0.0; 7]).unwrap();
//! let checked = req.validate().unwrap();
//! assert_eq!(checked.instruction, "pick up the red block");
//! assert_eq!(checked.frame, FrameSelector::Latest);
//! assert_eq!(Status::from_code(Status::StaleFrame.code()), Some(Status::StaleFrame));
//! ```

use iceoryx2::prelude::*;

pub mod layout;
pub mod services;
mod text;

pub use services::{validate_namespace, ServiceNames, DEFAULT_NAMESPACE};
pub use text::{read_text, write_text};

/// Version of every layout and code in this crate. A peer that sends another version gets
/// [`Status::ProtocolMismatch`].
pub const PROTOCOL_VERSION: u32 = 2;
/// Most proprioception values in a request.
pub const MAX_PROPRIO: usize = 32;
/// Most bytes of UTF-8 instruction in a request (CLIP's 77 tokens fit easily).
pub const MAX_INSTRUCTION: usize = 512;
/// Most rows (future actions) in a chunk.
pub const MAX_HORIZON: usize = 64;
/// Most values per action.
pub const MAX_ACTION_DIM: usize = 16;
/// Most action values in a chunk (`horizon * action_dim`).
pub const MAX_ACTIONS: usize = MAX_HORIZON * MAX_ACTION_DIM;
/// Most DDIM steps reported in a chunk.
pub const MAX_DDIM_STEPS: usize = 32;
/// Most experts whose gate probabilities are reported per step.
pub const MAX_EXPERTS: usize = 16;
/// Most bytes of error text in a response.
pub const MAX_ERROR: usize = 256;
/// Most bytes of a checkpoint path in a control request.
pub const MAX_PATH: usize = 1024;
/// Most bytes of a path or reason in a load record.
pub const MAX_RECORD_TEXT: usize = 192;
/// Load records returned by a status request (newest last).
pub const MAX_HISTORY: usize = 16;

/// Types for which all-zero bytes are a valid value, so a loaned, uninitialised sample can
/// be zeroed in place instead of built on the stack and copied.
///
/// # Safety
/// Implement only for `#[repr(C)]` types made of integers, floats and arrays of them.
pub unsafe trait Pod: Sized + Copy {
    /// The all-zero value.
    fn zeroed() -> Self {
        // SAFETY: the trait's contract says all-zero bytes are a valid value.
        unsafe { core::mem::zeroed() }
    }
}

/// Why a wire message is not acceptable.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WireError {
    /// The peer speaks another protocol version.
    Protocol { got: u32 },
    /// A length field is larger than its bound.
    Length { field: &'static str, got: u64, max: u64 },
    /// A text field is not UTF-8.
    Utf8 { field: &'static str },
    /// An enumerated field has an unknown code.
    Code { field: &'static str, got: u32 },
    /// A value cannot be used as given.
    Value { field: &'static str, reason: String },
}

impl WireError {
    /// The status a server answers this error with.
    pub fn status(&self) -> Status {
        match self {
            Self::Protocol { .. } => Status::ProtocolMismatch,
            Self::Length { field: "instruction_len", .. } | Self::Utf8 { field: "instruction" } => {
                Status::BadInstruction
            }
            Self::Length { field: "proprio_len", .. } => Status::BadProprio,
            Self::Code { field: "op", .. } => Status::UnknownOperation,
            _ => Status::BadRequest,
        }
    }
}

impl core::fmt::Display for WireError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Protocol { got } => write!(f, "protocol version {got}, this peer speaks {PROTOCOL_VERSION}"),
            Self::Length { field, got, max } => write!(f, "{field} {got} is over the bound {max}"),
            Self::Utf8 { field } => write!(f, "{field} is not valid UTF-8"),
            Self::Code { field, got } => write!(f, "{field}: unknown code {got}"),
            Self::Value { field, reason } => write!(f, "{field}: {reason}"),
        }
    }
}

impl std::error::Error for WireError {}

/// Outcome of a request, on every response.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Status {
    Ok = 0,
    /// A swap was accepted and is loading; a final response follows.
    Accepted = 1,
    /// No frame has arrived since the server started.
    NoFrame = 10,
    /// The newest frame is older than the staleness bound or the requested sequence.
    StaleFrame = 11,
    /// The frame's size, stride, format or payload length is unusable.
    BadFrame = 12,
    /// Proprioception has the wrong length or a non-finite value.
    BadProprio = 20,
    /// The instruction is empty, too long for CLIP, or not UTF-8.
    BadInstruction = 21,
    /// Another field is malformed.
    BadRequest = 22,
    /// The peer speaks another protocol version.
    ProtocolMismatch = 23,
    /// The model failed on valid inputs (for example a non-finite output).
    ModelFailure = 30,
    /// The control operation is unknown.
    UnknownOperation = 40,
    /// The checkpoint could not be loaded or validated; the old one keeps serving.
    BadCheckpoint = 41,
    /// The checkpoint path is outside the server's allowed directory.
    PathNotAllowed = 42,
    /// Another swap is loading; try again when it has finished.
    SwapBusy = 43,
    /// The server is stopping.
    ShuttingDown = 50,
    /// A bug or resource failure inside the server.
    Internal = 51,
}

impl Status {
    pub const ALL: [Status; 16] = [
        Status::Ok,
        Status::Accepted,
        Status::NoFrame,
        Status::StaleFrame,
        Status::BadFrame,
        Status::BadProprio,
        Status::BadInstruction,
        Status::BadRequest,
        Status::ProtocolMismatch,
        Status::ModelFailure,
        Status::UnknownOperation,
        Status::BadCheckpoint,
        Status::PathNotAllowed,
        Status::SwapBusy,
        Status::ShuttingDown,
        Status::Internal,
    ];

    pub fn code(self) -> u32 {
        self as u32
    }

    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.code() == code)
    }

    /// A short name for logs and reports.
    pub fn name(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::Accepted => "accepted",
            Status::NoFrame => "no_frame",
            Status::StaleFrame => "stale_frame",
            Status::BadFrame => "bad_frame",
            Status::BadProprio => "bad_proprio",
            Status::BadInstruction => "bad_instruction",
            Status::BadRequest => "bad_request",
            Status::ProtocolMismatch => "protocol_mismatch",
            Status::ModelFailure => "model_failure",
            Status::UnknownOperation => "unknown_operation",
            Status::BadCheckpoint => "bad_checkpoint",
            Status::PathNotAllowed => "path_not_allowed",
            Status::SwapBusy => "swap_busy",
            Status::ShuttingDown => "shutting_down",
            Status::Internal => "internal",
        }
    }
}

/// Pixel layout of a frame: 3 bytes per pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PixelFormat {
    Rgb8 = 1,
    Bgr8 = 2,
}

impl PixelFormat {
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::Rgb8),
            2 => Some(Self::Bgr8),
            _ => None,
        }
    }
}

/// User header of a frame sample; the payload is `[u8]` of `stride * height` bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("lmoe::FrameHeader")]
pub struct FrameHeader {
    pub protocol: u32,
    /// A [`PixelFormat`] code.
    pub format: u32,
    /// Increases by one per published frame of a camera.
    pub sequence: u64,
    /// CLOCK_MONOTONIC ns at exposure (or when the driver got the frame).
    pub capture_ns: u64,
    /// CLOCK_MONOTONIC ns just before the sample was sent.
    pub publish_ns: u64,
    pub width: u32,
    pub height: u32,
    /// Bytes from one row to the next, at least `3 * width`.
    pub stride: u32,
    pub _reserved: u32,
}

// SAFETY: repr(C), integers only.
unsafe impl Pod for FrameHeader {}

/// A checked frame header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameInfo {
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub format: PixelFormat,
}

/// Largest frame side accepted (8K video is 7680).
pub const MAX_FRAME_SIDE: u32 = 16384;

impl FrameHeader {
    /// Check the header against the payload length it came with.
    pub fn validate(&self, payload_len: usize) -> Result<FrameInfo, WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol });
        }
        let format =
            PixelFormat::from_code(self.format).ok_or(WireError::Code { field: "format", got: self.format })?;
        for (field, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 {
                return Err(WireError::Value { field, reason: "is zero (empty frame)".into() });
            }
            if v > MAX_FRAME_SIDE {
                return Err(WireError::Length { field, got: v as u64, max: MAX_FRAME_SIDE as u64 });
            }
        }
        let row = self.width as u64 * 3;
        if (self.stride as u64) < row {
            return Err(WireError::Value {
                field: "stride",
                reason: format!("{} is shorter than a row of {} pixels ({row} bytes)", self.stride, self.width),
            });
        }
        let need = self.stride as u64 * (self.height as u64 - 1) + row;
        if (payload_len as u64) < need {
            return Err(WireError::Value {
                field: "payload",
                reason: format!(
                    "{payload_len} bytes for {} x {} with stride {}: needs {need}",
                    self.width, self.height, self.stride
                ),
            });
        }
        Ok(FrameInfo { width: self.width as usize, height: self.height as usize, stride: self.stride as usize, format })
    }
}

impl FrameHeader {
    /// Check the stamps against the receiver's clock (CLOCK_MONOTONIC `now_ns`, the same
    /// clock on every process of a host): a frame captured or published later than
    /// `now_ns + FUTURE_TOLERANCE_NS` is a lie (a broken driver or clock), and its age would
    /// otherwise read as zero for as long as the lie lasts.
    pub fn check_stamps(&self, now_ns: u64) -> Result<(), WireError> {
        let limit = now_ns.saturating_add(FUTURE_TOLERANCE_NS);
        for (field, t) in [("capture_ns", self.capture_ns), ("publish_ns", self.publish_ns)] {
            if t > limit {
                return Err(WireError::Value {
                    field,
                    reason: format!("is {:.3} ms in the future of the server's clock", (t - now_ns) as f64 / 1e6),
                });
            }
        }
        Ok(())
    }
}

/// How far in the future of the receiver's clock a frame's stamps may be (clock reads on
/// one host are ordered; this only absorbs the receiver's own stamp being taken first).
pub const FUTURE_TOLERANCE_NS: u64 = 1_000_000;

/// Which frame a request wants.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSelector {
    /// The newest frame, whatever its sequence number.
    Latest,
    /// The newest frame, which must have at least this sequence number.
    AtLeast(u64),
}

/// `ActRequest::frame_selector` codes.
pub const FRAME_LATEST: u32 = 0;
pub const FRAME_AT_LEAST: u32 = 1;

/// A robot's request for the next action chunk.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lmoe::ActRequest")]
pub struct ActRequest {
    pub protocol: u32,
    /// `FRAME_LATEST` or `FRAME_AT_LEAST` (then `min_frame_sequence` applies).
    pub frame_selector: u32,
    /// Chosen by the client; echoed in the response.
    pub request_id: u64,
    /// CLOCK_MONOTONIC ns when the client sent the request.
    pub sent_ns: u64,
    pub min_frame_sequence: u64,
    /// Refuse a frame older than this (ns since capture); 0: the server's bound.
    pub max_frame_age_ns: u64,
    /// Seed of the initial DDIM noise when `has_noise_seed` is 1; else the server draws one.
    pub noise_seed: u64,
    pub has_noise_seed: u32,
    pub proprio_len: u32,
    pub instruction_len: u32,
    pub _reserved: u32,
    pub proprio: [f32; MAX_PROPRIO],
    /// UTF-8, `instruction_len` bytes.
    pub instruction: [u8; MAX_INSTRUCTION],
}

// SAFETY: repr(C), integers, floats and arrays of them.
unsafe impl Pod for ActRequest {}

/// A request whose fields passed the wire checks (the model checks the values).
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedAct<'a> {
    pub request_id: u64,
    pub instruction: &'a str,
    pub proprio: &'a [f32],
    pub frame: FrameSelector,
    pub max_frame_age_ns: Option<u64>,
    pub noise_seed: Option<u64>,
}

impl ActRequest {
    /// A request of this protocol version with every other field zero.
    pub fn zeroed() -> Self {
        let mut r = <Self as Pod>::zeroed();
        r.protocol = PROTOCOL_VERSION;
        r
    }

    pub fn set_instruction(&mut self, text: &str) -> Result<(), WireError> {
        self.instruction_len = write_text(&mut self.instruction, text, "instruction")? as u32;
        Ok(())
    }

    pub fn set_proprio(&mut self, values: &[f32]) -> Result<(), WireError> {
        if values.len() > MAX_PROPRIO {
            return Err(WireError::Length { field: "proprio_len", got: values.len() as u64, max: MAX_PROPRIO as u64 });
        }
        self.proprio[..values.len()].copy_from_slice(values);
        self.proprio_len = values.len() as u32;
        Ok(())
    }

    pub fn set_frame(&mut self, frame: FrameSelector) {
        match frame {
            FrameSelector::Latest => {
                self.frame_selector = FRAME_LATEST;
                self.min_frame_sequence = 0;
            }
            FrameSelector::AtLeast(s) => {
                self.frame_selector = FRAME_AT_LEAST;
                self.min_frame_sequence = s;
            }
        }
    }

    pub fn set_noise_seed(&mut self, seed: Option<u64>) {
        self.has_noise_seed = seed.is_some() as u32;
        self.noise_seed = seed.unwrap_or(0);
    }

    /// Check protocol, bounds, codes and UTF-8. Never panics, whatever the bytes.
    pub fn validate(&self) -> Result<CheckedAct<'_>, WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol });
        }
        let frame = match self.frame_selector {
            FRAME_LATEST => FrameSelector::Latest,
            FRAME_AT_LEAST => FrameSelector::AtLeast(self.min_frame_sequence),
            got => return Err(WireError::Code { field: "frame_selector", got }),
        };
        let noise_seed = match self.has_noise_seed {
            0 => None,
            1 => Some(self.noise_seed),
            got => return Err(WireError::Code { field: "has_noise_seed", got }),
        };
        if self.proprio_len as usize > MAX_PROPRIO {
            return Err(WireError::Length {
                field: "proprio_len",
                got: self.proprio_len as u64,
                max: MAX_PROPRIO as u64,
            });
        }
        let instruction = read_text(&self.instruction, self.instruction_len, "instruction")?;
        Ok(CheckedAct {
            request_id: self.request_id,
            instruction,
            proprio: &self.proprio[..self.proprio_len as usize],
            frame,
            max_frame_age_ns: (self.max_frame_age_ns != 0).then_some(self.max_frame_age_ns),
            noise_seed,
        })
    }
}

/// CLOCK_MONOTONIC ns of each stage of one request, 0 where a stage did not run.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("lmoe::StageStamps")]
pub struct StageStamps {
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

impl StageStamps {
    /// Stage names in time order, as in reports and ledgers.
    pub const NAMES: [&'static str; 9] = [
        "capture",
        "publish",
        "request_sent",
        "server_received",
        "preprocess_done",
        "vision_done",
        "lcvr_done",
        "denoise_done",
        "response_sent",
    ];

    pub fn as_array(&self) -> [u64; 9] {
        [
            self.capture_ns,
            self.publish_ns,
            self.request_sent_ns,
            self.server_received_ns,
            self.preprocess_done_ns,
            self.vision_done_ns,
            self.lcvr_done_ns,
            self.denoise_done_ns,
            self.response_sent_ns,
        ]
    }
}

/// The server's answer to an [`ActRequest`].
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lmoe::ActionChunk")]
pub struct ActionChunk {
    pub protocol: u32,
    /// A [`Status`] code; on anything but `Ok` only `error`, ids and stamps are meaningful.
    pub status: u32,
    pub request_id: u64,
    /// Sequence number of the frame the chunk was computed from.
    pub frame_sequence: u64,
    /// Monotonic per server; 1 is the checkpoint it started with.
    pub checkpoint_version: u64,
    /// xxh3-64 over the checkpoint's tensors.
    pub checkpoint_hash: u64,
    pub stamps: StageStamps,
    pub horizon: u32,
    pub action_dim: u32,
    /// How many of the `horizon` actions the client should execute.
    pub n_action_steps: u32,
    /// DDIM steps run (`experts`, `timesteps` and `gate` rows are filled up to it).
    pub n_steps: u32,
    pub n_experts: u32,
    pub error_len: u32,
    pub experts: [u32; MAX_DDIM_STEPS],
    pub timesteps: [u32; MAX_DDIM_STEPS],
    /// Row `s` holds step `s`'s gate probabilities in its first `n_experts` values.
    pub gate: [[f32; MAX_EXPERTS]; MAX_DDIM_STEPS],
    /// `horizon` rows of `action_dim` values, row-major, in robot units.
    pub actions: [f32; MAX_ACTIONS],
    pub error: [u8; MAX_ERROR],
}

// SAFETY: repr(C), integers, floats and arrays of them.
unsafe impl Pod for ActionChunk {}

impl ActionChunk {
    pub fn status(&self) -> Option<Status> {
        Status::from_code(self.status)
    }

    /// Set status and error text (truncated at a character boundary to fit).
    pub fn set_error(&mut self, status: Status, message: &str) {
        self.status = status.code();
        self.error_len = write_text_truncated(&mut self.error, message) as u32;
    }

    /// The error text ("" when none or not UTF-8).
    pub fn error_text(&self) -> &str {
        read_text(&self.error, self.error_len, "error").unwrap_or("")
    }

    /// The actions as `horizon` rows, after checking the bounds.
    pub fn action_rows(&self) -> Result<Vec<&[f32]>, WireError> {
        let (h, d) = (self.horizon as usize, self.action_dim as usize);
        if h > MAX_HORIZON {
            return Err(WireError::Length { field: "horizon", got: h as u64, max: MAX_HORIZON as u64 });
        }
        if d > MAX_ACTION_DIM {
            return Err(WireError::Length { field: "action_dim", got: d as u64, max: MAX_ACTION_DIM as u64 });
        }
        if d == 0 {
            return Ok(vec![&[][..]; h]);
        }
        Ok(self.actions[..h * d].chunks(d).collect())
    }

    /// Check protocol and bounds of a received chunk. Never panics, whatever the bytes.
    pub fn validate(&self) -> Result<Status, WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol });
        }
        let status = Status::from_code(self.status).ok_or(WireError::Code { field: "status", got: self.status })?;
        self.action_rows()?;
        if self.n_action_steps > self.horizon {
            return Err(WireError::Value {
                field: "n_action_steps",
                reason: format!("{} is over the horizon {}", self.n_action_steps, self.horizon),
            });
        }
        for (field, v, max) in [
            ("n_steps", self.n_steps, MAX_DDIM_STEPS),
            ("n_experts", self.n_experts, MAX_EXPERTS),
            ("error_len", self.error_len, MAX_ERROR),
        ] {
            if v as usize > max {
                return Err(WireError::Length { field, got: v as u64, max: max as u64 });
            }
        }
        read_text(&self.error, self.error_len, "error")?;
        Ok(status)
    }
}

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
    pub _reserved: u32,
    /// UTF-8 checkpoint path for `Swap`.
    pub path: [u8; MAX_PATH],
}

// SAFETY: repr(C), integers and arrays of them.
unsafe impl Pod for ControlRequest {}

/// A checked control request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CheckedControl<'a> {
    Status,
    Swap { path: &'a str },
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

    /// Check protocol, operation, bounds and UTF-8. Never panics, whatever the bytes.
    pub fn validate(&self) -> Result<CheckedControl<'_>, WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol });
        }
        let op = ControlOp::from_code(self.op).ok_or(WireError::Code { field: "op", got: self.op })?;
        let path = read_text(&self.path, self.path_len, "path")?;
        Ok(match op {
            ControlOp::Status => CheckedControl::Status,
            ControlOp::Swap => {
                if path.is_empty() {
                    return Err(WireError::Value { field: "path", reason: "is empty".into() });
                }
                CheckedControl::Swap { path }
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
    pub _reserved: u32,
    pub source: [u8; MAX_RECORD_TEXT],
    pub reason: [u8; MAX_RECORD_TEXT],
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
}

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

    /// Check protocol, status and bounds of a received response. Never panics.
    pub fn validate(&self) -> Result<Status, WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol });
        }
        let status = Status::from_code(self.status).ok_or(WireError::Code { field: "status", got: self.status })?;
        if self.n_history as usize > MAX_HISTORY {
            return Err(WireError::Length { field: "n_history", got: self.n_history as u64, max: MAX_HISTORY as u64 });
        }
        read_text(&self.message, self.message_len, "message")?;
        read_text(&self.live_source, self.live_source_len, "live_source")?;
        Ok(status)
    }
}

pub(crate) use text::write_text_truncated;
