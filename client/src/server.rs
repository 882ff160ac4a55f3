//! The policy server's ports: the newest frame, act and control requests, responses.
//!
//! This is transport only: frames are handed out as borrowed shared-memory samples and
//! responses are filled in place; what is computed from them is the caller's business.

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use lmoe_schema::services::WAKE_ACT;
use lmoe_schema::{ActRequest, ActionChunk, ControlRequest, ControlResponse, FrameHeader, PROTOCOL_VERSION};

use crate::clock::monotonic_ns;
use crate::error::{IpcContext, Result};
use crate::ports::{notify, ActService, ControlService, EventService, FrameService, IpcListener, IpcNotifier, Peer};

pub type FrameSample = Sample<ipc::Service, [u8], FrameHeader>;
pub type ActiveAct = ActiveRequest<ipc::Service, ActRequest, (), ActionChunk, ()>;
pub type ActiveControl = ActiveRequest<ipc::Service, ControlRequest, (), ControlResponse, ()>;

/// Every port a policy server needs, except its wake-up listener (returned beside it so
/// that a WaitSet can borrow it while the ports are used).
pub struct ServerPorts {
    pub peer: Peer,
    _services: (FrameService, ActService, ControlService, EventService, EventService),
    frames: Subscriber<ipc::Service, [u8], FrameHeader>,
    act: Server<ipc::Service, ActRequest, (), ActionChunk, ()>,
    control: Server<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    wake_clients: IpcNotifier,
    latest: Option<FrameSample>,
}

impl ServerPorts {
    /// Open every service of the peer's namespace and create the server's ports.
    pub fn open(peer: Peer) -> Result<(Self, IpcListener)> {
        let fs = peer.frames()?;
        let acts = peer.act()?;
        let cs = peer.control()?;
        let sw = peer.server_wake()?;
        let cw = peer.client_wake()?;
        let frames = fs.subscriber_builder().create().ipc("creating the frame subscriber")?;
        let act = acts.server_builder().create().ipc("creating the act server (is another server running?)")?;
        let control = cs.server_builder().create().ipc("creating the control server")?;
        let listener = sw.listener_builder().create().ipc("creating the wake-up listener")?;
        let wake_clients = cw.notifier_builder().create().ipc("creating the response notifier")?;
        Ok((
            Self { peer, _services: (fs, acts, cs, sw, cw), frames, act, control, wake_clients, latest: None },
            listener,
        ))
    }

    /// Take every frame that has arrived and keep the newest (older ones are released at
    /// once). Returns how many arrived.
    pub fn drain_frames(&mut self) -> Result<u64> {
        let mut n = 0;
        while let Some(s) = self.frames.receive().ipc("receiving a frame")? {
            // Drop the previous sample before holding the next: at most two are borrowed.
            self.latest = None;
            self.latest = Some(s);
            n += 1;
        }
        Ok(n)
    }

    /// The newest frame received, if any: header and pixels in shared memory.
    pub fn latest_frame(&self) -> Option<&FrameSample> {
        self.latest.as_ref()
    }

    /// Forget the newest frame (for example when it is known to be unusable).
    pub fn release_frame(&mut self) {
        self.latest = None;
    }

    pub fn receive_act(&self) -> Result<Option<ActiveAct>> {
        self.act.receive().ipc("receiving an act request")
    }

    pub fn receive_control(&self) -> Result<Option<ActiveControl>> {
        self.control.receive().ipc("receiving a control request")
    }

    /// Answer an act request: the response is loaned, zeroed in place, given the protocol
    /// and request id, filled by `fill`, stamped `response_sent_ns` and sent; clients are
    /// woken. Returns the send stamp.
    pub fn respond_act<F: FnOnce(&mut ActionChunk)>(&self, req: &ActiveAct, fill: F) -> Result<u64> {
        let mut loan = req.loan_uninit().ipc("loaning a response")?;
        let chunk = loan.payload_mut();
        // SAFETY: ActionChunk is Pod (all-zero is valid), so zeroing initialises it.
        let chunk = unsafe {
            chunk.as_mut_ptr().write_bytes(0, 1);
            chunk.assume_init_mut()
        };
        chunk.protocol = PROTOCOL_VERSION;
        chunk.request_id = req.payload().request_id;
        fill(chunk);
        let sent = monotonic_ns();
        chunk.stamps.response_sent_ns = sent;
        // SAFETY: initialised above.
        unsafe { loan.assume_init() }.send().ipc("sending a response")?;
        notify(&self.wake_clients, WAKE_ACT)?;
        Ok(sent)
    }

    /// Answer a control request with `resp` (`final_response` as given).
    pub fn respond_control(&self, req: &ActiveControl, mut resp: ControlResponse) -> Result<()> {
        resp.protocol = PROTOCOL_VERSION;
        resp.request_id = req.payload().request_id;
        req.send_copy(resp).ipc("sending a control response")?;
        notify(&self.wake_clients, lmoe_schema::services::WAKE_CONTROL)
    }

    /// Remove resources of dead nodes; returns how many.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.peer.cleanup_dead_nodes()
    }
}

/// Consume pending wake-up events (they only say "look"); returns how many.
pub fn drain_wake(listener: &IpcListener) -> Result<u64> {
    listener.try_wait(|_| {}).ipc("draining wake-up events")
}
