//! The wire contract between lmoe's camera, robot and policy server: the only types that
//! cross a process boundary, and the names of the services that carry them.
//!
//! Every type is `#[repr(C)]`, plain old data (all-zero bytes are a valid value), and has
//! an explicit iceoryx2 type name, so Rust, C (`include/lmoe_wire.h`) and Python
//! (`client/python/src/lmoe/wire.py`) peers see the same service types. Both mirrors are
//! generated from these definitions (the C structs by cbindgen, the Python classes from
//! [`layout::all`]); layout tests pin every size, alignment and field offset, and check the
//! mirrors against them.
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

pub mod act;
pub mod control;
pub mod frame;
pub mod layout;
pub mod services;
pub mod status;
mod text;

pub use act::*;
pub use control::*;
pub use frame::*;
pub use status::*;

pub use services::{validate_camera, validate_heads, validate_namespace, ServiceNames, DEFAULT_NAMESPACE};
pub use text::{read_text, write_text};

/// Version of every layout and code in this crate. A peer that sends another version gets
/// [`Status::ProtocolMismatch`].
pub const PROTOCOL_VERSION: u32 = 5;
/// Most proprioception values in a request.
pub const MAX_PROPRIO: usize = 32;
/// The largest magnitude of a proprio value the server accepts (robot units); a value beyond
/// it, like a non-finite one, is answered [`Status::BadProprio`].
pub const PROPRIO_ABS_MAX: f32 = 1e6;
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
/// Most camera streams a chunk reports the frame sequence of (the default one included).
pub const MAX_CAMERAS: usize = 4;
/// Most bytes of a camera's name (`NS/frames/<camera>`).
pub const MAX_CAMERA_NAME: usize = 32;
/// Most bytes of a head set's name ([`validate_heads`]).
pub const MAX_HEADS_NAME: usize = 32;
/// Most head sets (policies on the one frozen backbone) a server serves and reports.
pub const MAX_HEAD_SETS: usize = 8;

/// Arithmetic codes of `ActionChunk::backbone_precision`, `ActionChunk::heads_precision`,
/// `ControlResponse::backbone_precision` and `HeadSetInfo::precision`: f32 (the default,
/// exact), or the opt-in bf16 and int8 modes.
pub const PRECISION_F32: u32 = 0;
pub const PRECISION_BF16: u32 = 1;
pub const PRECISION_INT8: u32 = 2;

/// Types for which all-zero bytes (indeed any bytes) are a valid value, so a loaned,
/// uninitialised sample can be zeroed in place instead of built on the stack and copied,
/// and a message can cross a byte link (`lmoe bridge`) as its bytes.
///
/// # Safety
/// Implement only for `#[repr(C)]` types made of integers, floats and arrays of them, with
/// no padding (the layout tests check every field's offset).
pub unsafe trait Pod: Sized + Copy {
    /// The all-zero value.
    fn zeroed() -> Self {
        // SAFETY: the trait's contract says all-zero bytes are a valid value.
        unsafe { core::mem::zeroed() }
    }

    /// The value's bytes, as they lie in shared memory.
    fn as_bytes(&self) -> &[u8] {
        // SAFETY: a Pod type has no padding, so all its size_of bytes are initialised.
        unsafe { core::slice::from_raw_parts((self as *const Self).cast::<u8>(), core::mem::size_of::<Self>()) }
    }

    /// A value from exactly `size_of::<Self>()` bytes; `None` for any other length. The
    /// value still has to be validated like any message.
    fn from_bytes(b: &[u8]) -> Option<Self> {
        // SAFETY: the length is checked, any bytes are a valid value (the contract), and
        // the read tolerates any alignment.
        (b.len() == core::mem::size_of::<Self>())
            .then(|| unsafe { core::ptr::read_unaligned(b.as_ptr().cast::<Self>()) })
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
    /// An error the check that found it answers with its own status (a bad instruction or
    /// proprio, an unknown operation), not `bad_request`.
    Refused { status: Status, error: Box<WireError> },
}

impl WireError {
    /// The same error, answered with `status`.
    pub fn answered_with(self, status: Status) -> Self {
        Self::Refused { status, error: Box::new(self) }
    }

    /// The status a server answers this error with: the one its check chose, a protocol
    /// mismatch, or `bad_request`.
    pub fn status(&self) -> Status {
        match self {
            Self::Refused { status, .. } => *status,
            Self::Protocol { .. } => Status::ProtocolMismatch,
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
            Self::Refused { error, .. } => error.fmt(f),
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
    /// Proprioception has the wrong length, a non-finite value, or a magnitude over
    /// [`PROPRIO_ABS_MAX`].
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
    /// A bridge (`lmoe bridge`) could not reach the policy server's host in time: the link is
    /// down, or the other bridge or its server is not running.
    Unreachable = 52,
}

impl Status {
    pub const ALL: [Status; 17] = [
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
        Status::Unreachable,
    ];

    pub fn code(self) -> u32 {
        self as u32
    }

    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.code() == code)
    }

    /// Whether a policy server answers act requests with this status (the others answer
    /// control requests, or come from a bridge standing in for an unreachable server).
    pub fn is_server_act(self) -> bool {
        match self {
            Status::Ok
            | Status::NoFrame
            | Status::StaleFrame
            | Status::BadFrame
            | Status::BadProprio
            | Status::BadInstruction
            | Status::BadRequest
            | Status::ProtocolMismatch
            | Status::ModelFailure
            | Status::ShuttingDown
            | Status::Internal => true,
            Status::Accepted
            | Status::UnknownOperation
            | Status::BadCheckpoint
            | Status::PathNotAllowed
            | Status::SwapBusy
            | Status::Unreachable => false,
        }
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
            Status::Unreachable => "unreachable",
        }
    }
}

pub(crate) use text::{read_name, write_name, write_text_truncated};
