//! The policy server's ports: the newest frame, act and control requests, responses.
//!
//! This is transport only: frames are handed out as borrowed shared-memory samples and
//! responses are filled in place; what is computed from them is the caller's business.

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::ReceiveError;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use lmoe_schema::services::WAKE_ACT;
use lmoe_schema::{
    validate_camera, ActRequest, ActRequestRtc, ActionChunk, ActionChunkRtc, ControlRequest, ControlResponse,
    FrameHeader, RtcInfo, WireError, MAX_CAMERAS, PROTOCOL_VERSION,
};

use crate::clock::monotonic_ns;
use crate::error::{ClientError, IpcContext, Result};
use crate::ports::{
    create_port, notify, ActRtcService, ActService, ControlService, EventService, FrameService, IpcListener,
    IpcNotifier, Peer,
};

pub type FrameSample = Sample<ipc::Service, [u8], FrameHeader>;
pub type ActivePlain = ActiveRequest<ipc::Service, ActRequest, (), ActionChunk, ()>;
pub type ActiveRtc = ActiveRequest<ipc::Service, ActRequestRtc, (), ActionChunkRtc, ()>;

/// A received act request, from `NS/act` or from `NS/act_rtc`.
pub enum ActiveAct {
    Plain(ActivePlain),
    Rtc(ActiveRtc),
}

impl ActiveAct {
    /// The plain request (an RTC request's first field).
    pub fn payload(&self) -> &ActRequest {
        match self {
            Self::Plain(r) => r.payload(),
            Self::Rtc(r) => &r.payload().request,
        }
    }

    /// The whole RTC request, when it came from `NS/act_rtc`.
    pub fn rtc(&self) -> Option<&ActRequestRtc> {
        match self {
            Self::Plain(_) => None,
            Self::Rtc(r) => Some(r.payload()),
        }
    }

    /// Whether the client still waits for the response.
    pub fn is_connected(&self) -> bool {
        match self {
            Self::Plain(r) => r.is_connected(),
            Self::Rtc(r) => r.is_connected(),
        }
    }

    /// The client that sent it.
    pub fn origin(&self) -> UniqueClientId {
        match self {
            Self::Plain(r) => r.origin(),
            Self::Rtc(r) => r.origin(),
        }
    }
}
pub type ActiveControl = ActiveRequest<ipc::Service, ControlRequest, (), ControlResponse, ()>;

/// One camera's frame stream as the server follows it: the newest frame is held.
struct Stream {
    camera: String,
    _service: FrameService,
    subscriber: Subscriber<ipc::Service, [u8], FrameHeader>,
    latest: Option<FrameSample>,
}

/// Every port a policy server needs, except its wake-up listener (returned beside it so
/// that a WaitSet can borrow it while the ports are used).
pub struct ServerPorts {
    pub peer: Peer,
    _services: (ActService, ActRtcService, ControlService, EventService, EventService),
    /// The default stream first, then the named cameras.
    streams: Vec<Stream>,
    act: Server<ipc::Service, ActRequest, (), ActionChunk, ()>,
    act_rtc: Server<ipc::Service, ActRequestRtc, (), ActionChunkRtc, ()>,
    /// Which act service the next receive looks at first (they take turns).
    rtc_first: std::cell::Cell<bool>,
    control: Server<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    wake_clients: IpcNotifier,
    /// Settings of adopted services that differ from the contract (see [`Peer::create_services`]).
    pub differences: Vec<String>,
}

/// What draining the frame subscriber found.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct FrameIntake {
    /// Frames taken (the newest is kept, the others released at once).
    pub received: u64,
    /// Of those, frames whose header does not describe their payload, or whose stamps lie
    /// in the future of `now_ns`.
    pub bad: u64,
    /// Receive errors (each ends the drain; the next drain tries again).
    pub errors: u64,
}

/// One receive on a request-response server.
pub enum Intake<T> {
    Request(T),
    /// Nothing is waiting.
    Empty,
    /// Requests are waiting, but every client that sent them already has as many held by
    /// this server as the service allows: answer some first.
    AtBudget,
}

impl<T> Intake<T> {
    fn map<U>(self, f: impl FnOnce(T) -> U) -> Intake<U> {
        match self {
            Intake::Request(t) => Intake::Request(f(t)),
            Intake::Empty => Intake::Empty,
            Intake::AtBudget => Intake::AtBudget,
        }
    }
}

impl ServerPorts {
    /// Create (or adopt) every service of the peer's namespace and the server's ports,
    /// following the default camera stream and `NS/frames/<camera>` of each of `cameras`
    /// (at most [`MAX_CAMERAS`] in all, names unique).
    pub fn open(peer: Peer, cameras: &[String]) -> Result<(Self, IpcListener)> {
        check_cameras(cameras)?;
        let mut c = peer.create_services()?;
        let p = &peer;
        let subscribe = |camera: &str, service: FrameService| -> Result<Stream> {
            let what = if camera.is_empty() {
                "creating the frame subscriber".to_string()
            } else {
                format!("creating the frame subscriber of camera '{camera}'")
            };
            let subscriber = create_port(p, &what, || service.subscriber_builder().create())?;
            Ok(Stream { camera: camera.to_string(), _service: service, subscriber, latest: None })
        };
        let mut streams = vec![subscribe("", c.frames)?];
        for cam in cameras {
            let service = p.create_camera_frames(cam, &mut c.differences)?;
            streams.push(subscribe(cam, service)?);
        }
        let act =
            create_port(p, "creating the act server (is another server running?)", || c.act.server_builder().create())?;
        let act_rtc = create_port(p, "creating the act_rtc server", || c.act_rtc.server_builder().create())?;
        let control = create_port(p, "creating the control server", || c.control.server_builder().create())?;
        let listener = create_port(p, "creating the wake-up listener", || c.server_wake.listener_builder().create())?;
        let wake_clients =
            create_port(p, "creating the response notifier", || c.client_wake.notifier_builder().create())?;
        let services = (c.act, c.act_rtc, c.control, c.server_wake, c.client_wake);
        let differences = c.differences;
        let ports = Self {
            peer,
            _services: services,
            streams,
            act,
            act_rtc,
            rtc_first: std::cell::Cell::new(false),
            control,
            wake_clients,
            differences,
        };
        Ok((ports, listener))
    }

    /// Take every frame that has arrived on every followed stream and keep each stream's
    /// newest (older ones are released at once), checking each header against its payload and the clock `now_ns`.
    pub fn drain_frames(&mut self, now_ns: u64) -> FrameIntake {
        let mut n = FrameIntake::default();
        for stream in &mut self.streams {
            loop {
                match stream.subscriber.receive() {
                    Ok(Some(s)) => {
                        let h = s.user_header();
                        if h.validate(s.payload().len()).is_err() || h.check_stamps(now_ns).is_err() {
                            n.bad += 1;
                        }
                        // Drop the previous sample before holding the next: at most two are borrowed.
                        stream.latest = None;
                        stream.latest = Some(s);
                        n.received += 1;
                    }
                    Ok(None) => break,
                    Err(_) => {
                        n.errors += 1;
                        break;
                    }
                }
            }
        }
        n
    }

    /// The newest frame of `camera` (`""`: the default stream), if any: header and pixels in
    /// shared memory. `None` also for a camera this server does not follow ([`Self::follows`]).
    pub fn latest_frame(&self, camera: &str) -> Option<&FrameSample> {
        self.streams.iter().find(|s| s.camera == camera)?.latest.as_ref()
    }

    /// Whether this server follows `camera`'s stream (`""`, the default one, always).
    pub fn follows(&self, camera: &str) -> bool {
        self.streams.iter().any(|s| s.camera == camera)
    }

    /// The cameras followed, the default stream (`""`) first.
    pub fn cameras(&self) -> impl Iterator<Item = &str> {
        self.streams.iter().map(|s| s.camera.as_str())
    }

    /// Every followed camera with the sequence of its newest frame (0: none yet), `first`
    /// first (as a chunk reports them).
    pub fn camera_sequences(&self, first: &str) -> Vec<(&str, u64)> {
        let seq = |s: &Stream| s.latest.as_ref().map_or(0, |f| f.user_header().sequence);
        let mut v: Vec<(&str, u64)> =
            self.streams.iter().filter(|s| s.camera == first).map(|s| (s.camera.as_str(), seq(s))).collect();
        v.extend(self.streams.iter().filter(|s| s.camera != first).map(|s| (s.camera.as_str(), seq(s))));
        v
    }

    /// Take the next act request. Every iceoryx2 error is a condition of one client's
    /// connection, never of the server: callers count it and carry on.
    ///
    /// `NS/act` and `NS/act_rtc` take turns, so neither starves the other; `AtBudget` only
    /// when neither has a request that can be taken.
    pub fn receive_act(&self) -> Result<Intake<ActiveAct>> {
        let rtc_first = self.rtc_first.replace(!self.rtc_first.get());
        let mut budget = false;
        for rtc in [rtc_first, !rtc_first] {
            let got = if rtc {
                intake(self.act_rtc.receive(), "receiving an act_rtc request")?.map(ActiveAct::Rtc)
            } else {
                intake(self.act.receive(), "receiving an act request")?.map(ActiveAct::Plain)
            };
            match got {
                Intake::Request(r) => return Ok(Intake::Request(r)),
                Intake::AtBudget => budget = true,
                Intake::Empty => {}
            }
        }
        Ok(if budget { Intake::AtBudget } else { Intake::Empty })
    }

    pub fn receive_control(&self) -> Result<Intake<ActiveControl>> {
        intake(self.control.receive(), "receiving a control request")
    }

    /// Answer an act request: the response is loaned, zeroed in place, given the protocol
    /// and request id, filled by `fill`, stamped `response_sent_ns` and sent; clients are
    /// woken. Returns the send stamp.
    ///
    /// An RTC request's response also carries `rtc` (ignored for a plain request).
    pub fn respond_act<F: FnOnce(&mut ActionChunk)>(&self, req: &ActiveAct, rtc: RtcInfo, fill: F) -> Result<u64> {
        let start = |chunk: &mut ActionChunk| {
            chunk.protocol = PROTOCOL_VERSION;
            chunk.request_id = req.payload().request_id;
            fill(chunk);
            let sent = monotonic_ns();
            chunk.stamps.response_sent_ns = sent;
            sent
        };
        let sent = match req {
            ActiveAct::Plain(r) => send_zeroed(r, start)?,
            ActiveAct::Rtc(r) => send_zeroed(r, |out: &mut ActionChunkRtc| {
                out.rtc = rtc;
                start(&mut out.chunk)
            })?,
        };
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

    /// Dead nodes the last clean-up could not remove.
    pub fn unremovable_dead_nodes(&self) -> u64 {
        self.peer.unremovable_dead_nodes()
    }
}

/// Check a server's named cameras: valid names, none twice, at most [`MAX_CAMERAS`] with
/// the default stream.
pub fn check_cameras(cameras: &[String]) -> Result<()> {
    let bad =
        |reason: String| ClientError::Wire { what: "cameras", source: WireError::Value { field: "cameras", reason } };
    if cameras.len() + 1 > MAX_CAMERAS {
        return Err(bad(format!("{} named cameras and the default stream are over {MAX_CAMERAS}", cameras.len())));
    }
    for (i, c) in cameras.iter().enumerate() {
        validate_camera(c).map_err(|source| ClientError::Wire { what: "camera", source })?;
        if cameras[..i].contains(c) {
            return Err(bad(format!("'{c}' is named twice")));
        }
    }
    Ok(())
}

/// Loan a response, write a zeroed value into it (a Pod type: all-zero is a valid value),
/// let `fill` write it and send it; returns what `fill` returned.
fn send_zeroed<Req, Resp, R>(
    req: &ActiveRequest<ipc::Service, Req, (), Resp, ()>,
    fill: impl FnOnce(&mut Resp) -> R,
) -> Result<R>
where
    Req: std::fmt::Debug + ZeroCopySend,
    Resp: std::fmt::Debug + ZeroCopySend + lmoe_schema::Pod,
{
    let loan = req.loan_uninit().ipc("loaning a response")?;
    let mut resp = loan.write_payload(Resp::zeroed());
    let r = fill(resp.payload_mut());
    resp.send().ipc("sending a response")?;
    Ok(r)
}

fn intake<T>(r: std::result::Result<Option<T>, ReceiveError>, op: &str) -> Result<Intake<T>> {
    match r {
        Ok(Some(t)) => Ok(Intake::Request(t)),
        Ok(None) => Ok(Intake::Empty),
        Err(ReceiveError::ExceedsMaxBorrows) => Ok(Intake::AtBudget),
        Err(e) => Err(ClientError::ipc(op, e)),
    }
}

/// Consume pending wake-up events (they only say "look"); returns how many.
pub fn drain_wake(listener: &IpcListener) -> Result<u64> {
    listener.try_wait(|_| {}).ipc("draining wake-up events")
}
