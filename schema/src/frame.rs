//! `NS/frames`: the user header of a camera frame sample and its checks.

use iceoryx2::prelude::*;

use super::*;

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
