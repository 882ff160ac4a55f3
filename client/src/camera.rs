//! Publishing camera frames: the driver writes pixels straight into shared memory.

use std::mem::MaybeUninit;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use lmoe_schema::services::WAKE_FRAME;
use lmoe_schema::{FrameHeader, PixelFormat, Pod, PROTOCOL_VERSION};

use crate::clock::monotonic_ns;
use crate::error::{ClientError, IpcContext, Result};
use crate::ports::{create_port, notify, FrameService, IpcNotifier, Peer};

/// Geometry of the frames a camera publishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameGeometry {
    pub width: u32,
    pub height: u32,
    /// Bytes per row, at least `3 * width`.
    pub stride: u32,
    pub format: PixelFormat,
}

impl FrameGeometry {
    /// Tightly packed rows.
    pub fn packed(width: u32, height: u32, format: PixelFormat) -> Self {
        Self { width, height, stride: width * 3, format }
    }

    /// Payload bytes of one frame.
    pub fn bytes(&self) -> usize {
        self.stride as usize * self.height as usize
    }
}

/// What a published frame was stamped with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Published {
    pub sequence: u64,
    pub capture_ns: u64,
    pub publish_ns: u64,
}

/// A frame loaned from shared memory by [`CameraPublisher::loan`], not yet sent.
pub struct FrameLoan {
    sample: SampleMutUninit<ipc::Service, [MaybeUninit<u8>], FrameHeader>,
    geom: FrameGeometry,
}

impl FrameLoan {
    /// The frame's bytes, to be written in place.
    pub fn payload_mut(&mut self) -> &mut [MaybeUninit<u8>] {
        self.sample.payload_mut()
    }

    pub fn geometry(&self) -> FrameGeometry {
        self.geom
    }
}

/// A camera's publisher. Frames are loaned from shared memory, filled in place by the
/// caller's closure and sent without a copy; the server is woken by an event.
///
/// ```no_run
/// use lmoe_client::{CameraPublisher, FrameGeometry, Peer};
/// use lmoe_schema::PixelFormat;
/// let peer = Peer::new("lmoe", "camera")?;
/// let geom = FrameGeometry::packed(640, 480, PixelFormat::Rgb8);
/// let mut cam = CameraPublisher::new(&peer, geom.bytes())?;
/// cam.publish(geom, None, |buf| buf.fill(std::mem::MaybeUninit::new(128)))?;
/// # Ok::<(), lmoe_client::ClientError>(())
/// ```
pub struct CameraPublisher {
    _service: FrameService,
    publisher: Publisher<ipc::Service, [u8], FrameHeader>,
    wake: IpcNotifier,
    max_bytes: usize,
    sequence: u64,
}

impl CameraPublisher {
    /// A publisher on the default camera stream for frames of at most `max_bytes` (shared
    /// memory is reserved for that).
    pub fn new(peer: &Peer, max_bytes: usize) -> Result<Self> {
        Self::for_camera(peer, "", max_bytes)
    }

    /// A publisher on `camera`'s stream (`NS/frames/<camera>`; `""`: the default one). The
    /// server creates the streams it follows (`lmoe serve --cameras`): until then, `NoServer`.
    pub fn for_camera(peer: &Peer, camera: &str, max_bytes: usize) -> Result<Self> {
        let service = peer.camera_frames(camera)?;
        let publisher = create_port(peer, "creating the frame publisher", || {
            service
                .publisher_builder()
                .initial_max_slice_len(max_bytes)
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(1)
                .create()
        })?;
        let sw = peer.server_wake()?;
        let wake = create_port(peer, "creating the frame notifier", || sw.notifier_builder().create())?;
        Ok(Self { _service: service, publisher, wake, max_bytes, sequence: 0 })
    }

    /// Sequence number the next frame will get.
    pub fn next_sequence(&self) -> u64 {
        self.sequence + 1
    }

    /// Loan a frame of `geom`, let `fill` write its `stride * height` bytes in place, stamp
    /// and send it. `capture_ns` defaults to now (CLOCK_MONOTONIC).
    pub fn publish<F>(&mut self, geom: FrameGeometry, capture_ns: Option<u64>, fill: F) -> Result<Published>
    where
        F: FnOnce(&mut [MaybeUninit<u8>]),
    {
        let len = geom.bytes();
        self.publish_raw(geom, len, capture_ns, fill)
    }

    /// Like [`publish`](Self::publish) with an explicit payload length, which may disagree
    /// with the geometry (for drivers with padding, and for testing the server's checks).
    pub fn publish_raw<F>(
        &mut self,
        geom: FrameGeometry,
        len: usize,
        capture_ns: Option<u64>,
        fill: F,
    ) -> Result<Published>
    where
        F: FnOnce(&mut [MaybeUninit<u8>]),
    {
        let mut loan = self.loan(geom, len)?;
        fill(loan.payload_mut());
        self.send(loan, capture_ns)
    }

    /// Loan a frame of `len` bytes for `geom` from shared memory, to be filled in place and
    /// sent with [`send`](Self::send): for drivers that fill buffers outside a closure (a
    /// vendor's callback, the C ABI). One loan at a time; dropping it returns the memory.
    pub fn loan(&mut self, geom: FrameGeometry, len: usize) -> Result<FrameLoan> {
        if len > self.max_bytes {
            return Err(ClientError::FrameTooLarge { got: len, max: self.max_bytes });
        }
        let sample = self.publisher.loan_slice_uninit(len).ipc("loaning a frame")?;
        Ok(FrameLoan { sample, geom })
    }

    /// Stamp and send a loaned frame. `capture_ns` defaults to now (CLOCK_MONOTONIC).
    pub fn send(&mut self, loan: FrameLoan, capture_ns: Option<u64>) -> Result<Published> {
        let FrameLoan { mut sample, geom } = loan;
        let capture_ns = capture_ns.unwrap_or_else(monotonic_ns);
        self.sequence += 1;
        let mut h = FrameHeader::zeroed();
        h.protocol = PROTOCOL_VERSION;
        h.format = geom.format as u32;
        h.sequence = self.sequence;
        h.capture_ns = capture_ns;
        h.width = geom.width;
        h.height = geom.height;
        h.stride = geom.stride;
        h.publish_ns = monotonic_ns();
        *sample.user_header_mut() = h;
        // SAFETY: the loan's payload was handed to the driver to write. It lives in a
        // shared-memory mapping, whose bytes are always initialised (zero or an earlier
        // frame), so bytes a driver leaves unwritten are stale pixels, never undefined.
        let sample = unsafe { sample.assume_init() };
        sample.send().ipc("sending a frame")?;
        notify(&self.wake, WAKE_FRAME)?;
        Ok(Published { sequence: self.sequence, capture_ns, publish_ns: h.publish_ns })
    }

    /// Send a frame with a hand-made header (tests of the server's checks use it).
    pub fn publish_with_header(&mut self, header: FrameHeader, payload: &[u8]) -> Result<()> {
        if payload.len() > self.max_bytes {
            return Err(ClientError::FrameTooLarge { got: payload.len(), max: self.max_bytes });
        }
        let mut sample = self.publisher.loan_slice_uninit(payload.len()).ipc("loaning a frame")?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(payload);
        sample.send().ipc("sending a frame")?;
        notify(&self.wake, WAKE_FRAME)
    }
}
