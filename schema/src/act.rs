//! `NS/act`: a robot's request and the server's action chunk.

use iceoryx2::prelude::*;

use super::*;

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
    /// Bytes of `camera`.
    pub camera_len: u32,
    pub proprio: [f32; MAX_PROPRIO],
    /// UTF-8, `instruction_len` bytes.
    pub instruction: [u8; MAX_INSTRUCTION],
    /// The camera whose frames the model sees ([`validate_camera`]), `camera_len` bytes;
    /// empty: the default stream `NS/frames`.
    pub camera: [u8; MAX_CAMERA_NAME],
    /// The robot's control period (ns per chunk row), echoed in the chunk; real-time
    /// chunking places its prefix by it. 0: not said.
    pub action_period_ns: u64,
    /// Bytes of `heads`.
    pub heads_len: u32,
    pub _reserved: u32,
    /// The head set (policy) to compute with ([`validate_heads`]), `heads_len` bytes; empty:
    /// the server's default.
    pub heads: [u8; MAX_HEADS_NAME],
    /// CLOCK_MONOTONIC ns by which the robot needs this chunk (when its queued actions run
    /// out); the server orders each round of requests by it and counts the chunks that miss
    /// it. 0: not said.
    pub deadline_ns: u64,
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
    /// `""`: the default stream.
    pub camera: &'a str,
    pub action_period_ns: Option<u64>,
    /// `""`: the server's default head set.
    pub heads: &'a str,
    pub deadline_ns: Option<u64>,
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

    /// The camera whose frames the model should see; `""`: the default stream.
    pub fn set_camera(&mut self, camera: &str) -> Result<(), WireError> {
        self.camera_len = write_name(&mut self.camera, camera, "camera", validate_camera)?;
        Ok(())
    }

    /// The head set to compute with; `""`: the server's default.
    pub fn set_heads(&mut self, heads: &str) -> Result<(), WireError> {
        self.heads_len = write_name(&mut self.heads, heads, "heads", validate_heads)?;
        Ok(())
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
            let e = WireError::Length { field: "proprio_len", got: self.proprio_len as u64, max: MAX_PROPRIO as u64 };
            return Err(e.answered_with(Status::BadProprio));
        }
        let instruction = read_text(&self.instruction, self.instruction_len, "instruction")
            .map_err(|e| e.answered_with(Status::BadInstruction))?;
        let camera = read_name(&self.camera, self.camera_len, "camera", validate_camera)?;
        let heads = read_name(&self.heads, self.heads_len, "heads", validate_heads)?;
        Ok(CheckedAct {
            request_id: self.request_id,
            instruction,
            proprio: &self.proprio[..self.proprio_len as usize],
            frame,
            max_frame_age_ns: (self.max_frame_age_ns != 0).then_some(self.max_frame_age_ns),
            noise_seed,
            camera,
            action_period_ns: (self.action_period_ns != 0).then_some(self.action_period_ns),
            heads,
            deadline_ns: (self.deadline_ns != 0).then_some(self.deadline_ns),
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
    /// The camera streams the server follows, `n_cameras` of them: entry 0 is the one the
    /// chunk's frame came from (its sequence is `frame_sequence`), the others follow with
    /// the newest sequence each had delivered when that frame was taken (0: none yet), so
    /// a recorder can pair the chunk with every view. Names as in
    /// [`ActRequest::camera`] (`""`: the default stream).
    pub n_cameras: u32,
    /// The arithmetic of the backbone that computed the chunk: [`PRECISION_F32`] (exact),
    /// [`PRECISION_BF16`] or [`PRECISION_INT8`] (opt-in reduced modes).
    pub backbone_precision: u32,
    pub camera_sequences: [u64; MAX_CAMERAS],
    pub camera_name_lens: [u32; MAX_CAMERAS],
    pub camera_names: [[u8; MAX_CAMERA_NAME]; MAX_CAMERAS],
    /// The action period the rows are meant for (ns per row; the request's
    /// `action_period_ns`, echoed), 0: not said. Row `i` is meant for the `i`-th tick after
    /// the frame's capture.
    pub action_period_ns: u64,
    /// Bytes of `heads`.
    pub heads_len: u32,
    /// 1 when the chunk was sent after the request's `deadline_ns`, else 0.
    pub deadline_missed: u32,
    /// The arithmetic of the policy heads that computed the chunk (LCVR, denoiser, gate,
    /// expert): [`PRECISION_F32`] (exact), [`PRECISION_BF16`] or [`PRECISION_INT8`].
    pub heads_precision: u32,
    pub _reserved: u32,
    /// The head set that computed the chunk (the request's, or the default's name).
    pub heads: [u8; MAX_HEADS_NAME],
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

    /// The head set that computed the chunk ("" when not said or not UTF-8).
    pub fn heads_text(&self) -> &str {
        read_text(&self.heads, self.heads_len, "heads").unwrap_or("")
    }

    /// Name the head set that computed the chunk (a served name: valid and short).
    pub fn set_heads(&mut self, heads: &str) {
        self.heads_len = write_text_truncated(&mut self.heads, heads) as u32;
    }

    /// Set the camera streams and their sequences (the chunk's own camera first); names
    /// that are not valid camera names, or more than [`MAX_CAMERAS`], are refused.
    pub fn set_cameras<'a>(&mut self, cameras: impl IntoIterator<Item = (&'a str, u64)>) -> Result<(), WireError> {
        let mut n = 0;
        for (name, sequence) in cameras {
            if n == MAX_CAMERAS {
                return Err(WireError::Length { field: "n_cameras", got: n as u64 + 1, max: MAX_CAMERAS as u64 });
            }
            self.camera_name_lens[n] = write_name(&mut self.camera_names[n], name, "camera_names", validate_camera)?;
            self.camera_sequences[n] = sequence;
            n += 1;
        }
        self.n_cameras = n as u32;
        Ok(())
    }

    /// The camera streams and their frame sequences, after checking the bounds and names.
    pub fn cameras(&self) -> Result<Vec<(&str, u64)>, WireError> {
        let n = self.n_cameras as usize;
        if n > MAX_CAMERAS {
            return Err(WireError::Length { field: "n_cameras", got: n as u64, max: MAX_CAMERAS as u64 });
        }
        (0..n)
            .map(|i| {
                let name = read_name(&self.camera_names[i], self.camera_name_lens[i], "camera_names", validate_camera)?;
                Ok((name, self.camera_sequences[i]))
            })
            .collect()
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
        read_text(&self.heads, self.heads_len, "heads")?;
        if self.backbone_precision > PRECISION_INT8 {
            return Err(WireError::Code { field: "backbone_precision", got: self.backbone_precision });
        }
        if self.heads_precision > PRECISION_INT8 {
            return Err(WireError::Code { field: "heads_precision", got: self.heads_precision });
        }
        if self.deadline_missed > 1 {
            return Err(WireError::Code { field: "deadline_missed", got: self.deadline_missed });
        }
        self.cameras()?;
        Ok(status)
    }
}

/// `NS/act_rtc`: an [`ActRequest`] with real-time chunking's inputs (Black et al. 2025):
/// the rows of the previous chunk the robot has not executed yet (robot units, row `i` meant
/// for the tick `i` ticks after `prefix_start_ns`), the delay `d` and the execution horizon
/// `s`. The server holds the new chunk's first `delay` rows to the prefix, blends the
/// rest of the overlap by a decaying soft mask and leaves the remaining rows free.
///
/// A service of its own beside `NS/act` (not a new version of it), so that clients of
/// `NS/act` keep working unchanged and a client picks real-time chunking by the service it
/// opens.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lmoe::ActRequestRtc")]
pub struct ActRequestRtc {
    /// Everything a plain request says (its `action_period_ns` is the robot's control
    /// period); its `protocol` is [`PROTOCOL_VERSION`].
    pub request: ActRequest,
    /// CLOCK_MONOTONIC ns of the tick the prefix's row 0 is meant for. The chunk's row 0 is
    /// meant for the first tick after its frame's capture; with the request's period, the
    /// server shifts the prefix by the ticks between the two. 0 (or no period): no shift.
    pub prefix_start_ns: u64,
    /// `d`: rows of the prefix that run before the new chunk can arrive (held exactly).
    pub delay: u32,
    /// `s`: rows of a chunk the robot executes before it asks again; the overlap is at most
    /// `horizon - s` rows of the prefix, the delay's held and the rest blended (rows past it
    /// are ignored). 0: the overlap is the `delay` rows alone, held, none blended.
    pub execution_horizon: u32,
    pub prefix_rows: u32,
    /// Values per prefix row (the checkpoint's action dimension).
    pub prefix_dim: u32,
    /// `prefix_rows` rows of `prefix_dim` values, row-major, in robot units; all finite.
    pub prefix: [f32; MAX_ACTIONS],
}

// SAFETY: repr(C), integers, floats, arrays of them and a Pod struct, without padding.
unsafe impl Pod for ActRequestRtc {}

/// An [`ActRequestRtc`] whose fields passed the wire checks (the model checks the values
/// against the live checkpoint).
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedRtc<'a> {
    pub act: CheckedAct<'a>,
    pub prefix_start_ns: Option<u64>,
    pub delay: usize,
    /// `None`: only the `delay` rows overlap (held, none blended).
    pub execution_horizon: Option<usize>,
    pub prefix_dim: usize,
    /// `rows * prefix_dim` values.
    pub prefix: &'a [f32],
}

impl CheckedRtc<'_> {
    pub fn prefix_rows(&self) -> usize {
        self.prefix.len().checked_div(self.prefix_dim).unwrap_or(0)
    }
}

impl ActRequestRtc {
    /// A request of this protocol version with every other field zero (no prefix).
    pub fn zeroed() -> Self {
        let mut r = <Self as Pod>::zeroed();
        r.request.protocol = PROTOCOL_VERSION;
        r
    }

    /// Set the prefix from whole rows of `dim` values, row-major.
    pub fn set_prefix(&mut self, values: &[f32], dim: usize) -> Result<(), WireError> {
        if dim > MAX_ACTION_DIM {
            return Err(WireError::Length { field: "prefix_dim", got: dim as u64, max: MAX_ACTION_DIM as u64 });
        }
        if (dim == 0 && !values.is_empty()) || (dim > 0 && !values.len().is_multiple_of(dim)) {
            let reason = format!("{} values are not whole rows of {dim}", values.len());
            return Err(WireError::Value { field: "prefix", reason });
        }
        let rows = values.len().checked_div(dim).unwrap_or(0);
        if rows > MAX_HORIZON {
            return Err(WireError::Length { field: "prefix_rows", got: rows as u64, max: MAX_HORIZON as u64 });
        }
        self.prefix[..values.len()].copy_from_slice(values);
        self.prefix_rows = rows as u32;
        self.prefix_dim = dim as u32;
        Ok(())
    }

    /// Check the plain request, then the prefix's bounds, its values (all finite) and the
    /// delay. Never panics, whatever the bytes.
    pub fn validate(&self) -> Result<CheckedRtc<'_>, WireError> {
        let act = self.request.validate()?;
        let (rows, dim) = (self.prefix_rows as usize, self.prefix_dim as usize);
        if dim > MAX_ACTION_DIM {
            return Err(WireError::Length { field: "prefix_dim", got: dim as u64, max: MAX_ACTION_DIM as u64 });
        }
        if rows > MAX_HORIZON {
            return Err(WireError::Length { field: "prefix_rows", got: rows as u64, max: MAX_HORIZON as u64 });
        }
        if rows > 0 && dim == 0 {
            return Err(WireError::Value { field: "prefix_dim", reason: format!("0 with {rows} prefix rows") });
        }
        if self.delay as usize > rows {
            return Err(WireError::Value {
                field: "delay",
                reason: format!("{} is over the prefix's {rows} rows", self.delay),
            });
        }
        if self.execution_horizon as usize > MAX_HORIZON {
            return Err(WireError::Length {
                field: "execution_horizon",
                got: self.execution_horizon as u64,
                max: MAX_HORIZON as u64,
            });
        }
        let prefix = &self.prefix[..rows * dim];
        // Every row, used by the server or not: a robot that queued a non-finite action has a
        // fault to hear of before any of it is inpainted.
        if let Some(i) = prefix.iter().position(|v| !v.is_finite()) {
            return Err(WireError::Value {
                field: "prefix",
                reason: format!("row {} holds a non-finite value", i / dim),
            });
        }
        Ok(CheckedRtc {
            act,
            prefix_start_ns: (self.prefix_start_ns != 0).then_some(self.prefix_start_ns),
            delay: self.delay as usize,
            execution_horizon: (self.execution_horizon != 0).then_some(self.execution_horizon as usize),
            prefix_dim: dim,
            prefix,
        })
    }
}

/// What the server did with a real-time chunking request.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("lmoe::RtcInfo")]
pub struct RtcInfo {
    /// The chunk's row of the prefix's row 0 (ticks between the frame's capture and
    /// `prefix_start_ns`); the rows before it are free.
    pub offset: u32,
    /// Rows held to the prefix (from `offset`).
    pub delay: u32,
    /// Rows of the prefix used (held or blended, from `offset`); rows past them are free.
    pub prefix_rows: u32,
    pub _reserved: u32,
}

/// The server's answer to an [`ActRequestRtc`]: a plain chunk and what was inpainted.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("lmoe::ActionChunkRtc")]
pub struct ActionChunkRtc {
    pub chunk: ActionChunk,
    pub rtc: RtcInfo,
}

// SAFETY: repr(C), Pod structs without padding.
unsafe impl Pod for ActionChunkRtc {}
// SAFETY: repr(C), integers.
unsafe impl Pod for RtcInfo {}

impl RtcInfo {
    /// Check that the inpainted rows fit in `chunk` (whose status is `status`).
    pub fn validate(&self, chunk: &ActionChunk, status: Status) -> Result<(), WireError> {
        let end = self.offset as u64 + self.prefix_rows as u64;
        if end > chunk.horizon as u64 && status == Status::Ok {
            return Err(WireError::Value {
                field: "prefix_rows",
                reason: format!("{} from row {} is over the horizon {}", self.prefix_rows, self.offset, chunk.horizon),
            });
        }
        if self.delay > self.prefix_rows {
            return Err(WireError::Value {
                field: "delay",
                reason: format!("{} is over the {} prefix rows", self.delay, self.prefix_rows),
            });
        }
        Ok(())
    }
}

impl ActionChunkRtc {
    /// Check the chunk and that the inpainted rows fit in it.
    pub fn validate(&self) -> Result<Status, WireError> {
        let status = self.chunk.validate()?;
        self.rtc.validate(&self.chunk, status)?;
        Ok(status)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_names_its_camera_and_bad_names_are_refused() {
        let mut r = ActRequest::zeroed();
        assert_eq!(r.validate().unwrap().camera, "", "no camera: the default stream");
        r.set_camera("wrist_left-2").unwrap();
        assert_eq!(r.validate().unwrap().camera, "wrist_left-2");
        for bad in ["a/b", "x y", &"c".repeat(MAX_CAMERA_NAME + 1)] {
            assert!(r.set_camera(bad).is_err(), "{bad:?} accepted");
        }
        // Bytes written past the setter are checked on receipt.
        r.camera[..3].copy_from_slice(b"a/b");
        r.camera_len = 3;
        assert!(matches!(r.validate(), Err(WireError::Value { field: "camera", .. })));
        r.camera_len = MAX_CAMERA_NAME as u32 + 1;
        assert!(matches!(r.validate(), Err(WireError::Length { field: "camera_len", .. })));
    }

    #[test]
    fn a_request_names_its_head_set_and_bad_names_are_refused() {
        let mut r = ActRequest::zeroed();
        assert_eq!(r.validate().unwrap().heads, "", "no name: the default head set");
        r.set_heads("arm-b_2").unwrap();
        assert_eq!(r.validate().unwrap().heads, "arm-b_2");
        for bad in ["a/b", "x y", &"h".repeat(MAX_HEADS_NAME + 1)] {
            assert!(r.set_heads(bad).is_err(), "{bad:?} accepted");
        }
        r.heads[..3].copy_from_slice(b"a/b");
        r.heads_len = 3;
        assert!(matches!(r.validate(), Err(WireError::Value { field: "heads", .. })));
        r.heads_len = MAX_HEADS_NAME as u32 + 1;
        assert!(matches!(r.validate(), Err(WireError::Length { field: "heads_len", .. })));
    }

    #[test]
    fn each_check_answers_with_its_own_status() {
        let mut r = ActRequest::zeroed();
        r.instruction_len = MAX_INSTRUCTION as u32 + 1;
        assert_eq!(r.validate().unwrap_err().status(), Status::BadInstruction);
        r.instruction_len = 2;
        r.instruction[..2].copy_from_slice(&[0xff, 0xfe]);
        let e = r.validate().unwrap_err();
        assert_eq!((e.status(), e.to_string()), (Status::BadInstruction, "instruction is not valid UTF-8".into()));
        r.instruction_len = 0;
        r.proprio_len = MAX_PROPRIO as u32 + 1;
        assert_eq!(r.validate().unwrap_err().status(), Status::BadProprio);
        r.proprio_len = 0;
        r.camera_len = MAX_CAMERA_NAME as u32 + 1;
        assert_eq!(r.validate().unwrap_err().status(), Status::BadRequest);
        r.camera_len = 0;
        r.protocol = PROTOCOL_VERSION + 1;
        assert_eq!(r.validate().unwrap_err().status(), Status::ProtocolMismatch);
        let mut c = crate::ControlRequest::zeroed();
        c.protocol = PROTOCOL_VERSION;
        c.op = 99;
        assert_eq!(c.validate().unwrap_err().status(), Status::UnknownOperation);
    }

    #[test]
    fn a_prefix_with_a_non_finite_value_is_refused_in_any_row() {
        let mut r = ActRequestRtc::zeroed();
        r.set_prefix(&[0.5; 12], 3).unwrap();
        r.delay = 1;
        assert!(r.validate().is_ok());
        // Row 3 is past the delay: a server would only blend or ignore it, but still hears of it.
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            r.prefix[10] = bad;
            match r.validate() {
                Err(e @ WireError::Value { field: "prefix", .. }) => {
                    assert!(e.to_string().contains("row 3"), "{e}");
                    assert_eq!(e.status(), Status::BadRequest);
                }
                other => panic!("{bad} accepted: {other:?}"),
            }
        }
        // Values past prefix_rows are not part of the prefix.
        r.prefix[10] = 0.5;
        r.prefix[12] = f32::NAN;
        assert!(r.validate().is_ok());
    }

    #[test]
    fn a_chunk_names_the_frame_sequence_of_each_camera() {
        let mut c = <ActionChunk as Pod>::zeroed();
        c.protocol = PROTOCOL_VERSION;
        assert_eq!(c.cameras().unwrap(), vec![]);
        c.set_cameras([("wrist", 7), ("", 12), ("top", 0)]).unwrap();
        assert_eq!(c.cameras().unwrap(), vec![("wrist", 7), ("", 12), ("top", 0)]);
        assert!(c.validate().is_ok());
        let five = [("a", 1), ("b", 2), ("c", 3), ("d", 4), ("e", 5)];
        assert!(matches!(c.set_cameras(five), Err(WireError::Length { field: "n_cameras", .. })));
        assert!(c.set_cameras([("no/slash", 1)]).is_err());
        c.n_cameras = MAX_CAMERAS as u32 + 1;
        assert!(matches!(c.validate(), Err(WireError::Length { field: "n_cameras", .. })));
    }

    #[test]
    fn named_streams_live_under_the_default_one() {
        let n = ServiceNames::new("lab/cell1").unwrap();
        assert_eq!(n.camera_frames("").unwrap(), "lab/cell1/frames");
        assert_eq!(n.camera_frames("wrist").unwrap(), "lab/cell1/frames/wrist");
        assert!(n.camera_frames("../act").is_err());
    }
}
