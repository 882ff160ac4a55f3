//! `--side robot`: the services of the namespace, stood in for the server.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Sender};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use iceoryx2::prelude::*;
use lmoe_client::server::{drain_wake, ActiveAct, ActiveControl, Intake, ServerPorts};
use lmoe_client::{monotonic_ns, Peer};
use lmoe_schema::services::WAKE_INTERNAL;
use lmoe_schema::{
    ActionChunk, ActionChunkRtc, ControlOp, ControlResponse, FrameHeader, Pod, RtcInfo, Status, PROTOCOL_VERSION,
};
use zenoh::Wait;

use super::clock::{start_clock, Offset};
use super::codec;
use super::{frame_key, keys, zerr, Bridge};

pub(super) enum Back {
    Act { id: u64, bytes: Vec<u8> },
    ActDone { id: u64 },
    Control { id: u64, bytes: Vec<u8> },
    ControlDone { id: u64 },
}

/// Sends `done` when dropped: the end of a query, after all its replies.
pub(super) struct OnDrop {
    pub(super) tx: Sender<Back>,
    pub(super) done: Option<Back>,
    pub(super) wake: Sender<()>,
}

impl Drop for OnDrop {
    fn drop(&mut self) {
        if let Some(d) = self.done.take() {
            let _ = self.tx.send(d);
            let _ = self.wake.send(());
        }
    }
}

/// Where a forwarded query's replies go: each one as `reply(bytes)`, then `done` once the
/// query ends (all replies in, or its deadline), both with a wake-up of the loop.
pub(super) struct Forward<'a, F> {
    pub(super) tx: &'a Sender<Back>,
    pub(super) wake: &'a Sender<()>,
    pub(super) reply: F,
    pub(super) done: Back,
}

impl<F: Fn(Vec<u8>) -> Back + Send + Sync + 'static> Forward<'_, F> {
    /// Send `payload` as a query on `key`. Every reply is kept (no consolidation: a swap
    /// answers twice on one key), and the query is never dropped for congestion.
    fn query(self, session: &zenoh::Session, key: &str, payload: &[u8], timeout: Duration) -> zenoh::Result<()> {
        let (t, w, reply) = (self.tx.clone(), self.wake.clone(), self.reply);
        let guard = OnDrop { tx: self.tx.clone(), done: Some(self.done), wake: self.wake.clone() };
        session
            .get(key)
            .payload(payload.to_vec())
            .timeout(timeout)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .callback(move |r| {
                let _keep = &guard;
                if let Ok(s) = r.result() {
                    let _ = t.send(reply(s.payload().to_bytes().to_vec()));
                    let _ = w.send(());
                }
            })
            .wait()
    }
}

/// A thread that wakes the loop through the namespace's server wake-up event (iceoryx2
/// ports stay on the thread that made them).
pub(super) fn spawn_waker(ns: &str) -> Sender<()> {
    let (tx, rx) = mpsc::channel::<()>();
    let ns = ns.to_string();
    std::thread::Builder::new()
        .name("bridge-wake".into())
        .spawn(move || {
            let Ok(peer) = Peer::new(&ns, "bridge-wake") else { return };
            let Ok(sw) = peer.server_wake() else { return };
            let Ok(n) = sw.notifier_builder().create() else { return };
            while rx.recv().is_ok() {
                while rx.try_recv().is_ok() {}
                let _ = n.notify_with_custom_event_id(EventId::new(WAKE_INTERNAL));
            }
        })
        .expect("spawning the wake thread");
    tx
}

/// What the frame sender did, for the report at the end.
#[derive(Debug, Default, Clone, Copy)]
pub(super) struct FrameStats {
    pub(super) sent: u64,
    pub(super) failed: u64,
    pub(super) replaced: u64,
    pub(super) bytes: u64,
    pub(super) raw_bytes: u64,
    pub(super) encode_ns: u64,
}

#[derive(Default)]
pub(super) struct Slot {
    pub(super) next: Option<(FrameHeader, Vec<u8>)>,
    pub(super) stats: FrameStats,
    pub(super) closed: bool,
}

/// Codes and publishes frames on its own thread, so a slow codec or link never delays a
/// request; a slot of one holds the newest frame not yet taken.
pub(super) struct FrameSender {
    pub(super) slot: Arc<(Mutex<Slot>, Condvar)>,
    pub(super) thread: Option<std::thread::JoinHandle<()>>,
}

impl FrameSender {
    pub(super) fn start(
        publisher: zenoh::pubsub::Publisher<'static>,
        c: codec::Compress,
        stop: Arc<AtomicBool>,
    ) -> Self {
        let slot = Arc::new((Mutex::new(Slot::default()), Condvar::new()));
        let s = slot.clone();
        let thread = std::thread::Builder::new()
            .name("bridge-frames".into())
            .spawn(move || {
                let (m, cv) = &*s;
                loop {
                    let (h, payload) = {
                        let mut g = m.lock().unwrap_or_else(|p| p.into_inner());
                        loop {
                            if g.closed || stop.load(Ordering::SeqCst) {
                                return;
                            }
                            if let Some(f) = g.next.take() {
                                break f;
                            }
                            g = cv.wait_timeout(g, Duration::from_millis(200)).unwrap_or_else(|p| p.into_inner()).0;
                        }
                    };
                    let t = monotonic_ns();
                    let coded = codec::encode(c, h, &payload).map_err(|e| e.to_string());
                    let took = monotonic_ns() - t;
                    let r = coded.and_then(|b| {
                        let n = b.len() as u64;
                        publisher.put(b).wait().map(|()| n).map_err(|e| e.to_string())
                    });
                    let mut g = m.lock().unwrap_or_else(|p| p.into_inner());
                    match r {
                        Ok(n) => {
                            g.stats.sent += 1;
                            g.stats.bytes += n;
                            g.stats.encode_ns += took;
                            g.stats.raw_bytes += (std::mem::size_of::<FrameHeader>() + payload.len()) as u64;
                        }
                        Err(e) => {
                            g.stats.failed += 1;
                            tracing::warn!(error = %e, "frame not sent");
                        }
                    }
                }
            })
            .expect("spawning the frame sender");
        Self { slot, thread: Some(thread) }
    }

    /// Hand over a frame (copied: the sample goes back to the camera now).
    pub(super) fn offer(&self, h: FrameHeader, payload: &[u8]) {
        let (m, cv) = &*self.slot;
        let mut g = m.lock().unwrap_or_else(|p| p.into_inner());
        if g.next.is_some() {
            g.stats.replaced += 1;
        }
        // Reuse the replaced frame's buffer when there is one.
        let mut buf = g.next.take().map(|(_, b)| b).unwrap_or_default();
        buf.clear();
        buf.extend_from_slice(payload);
        g.next = Some((h, buf));
        cv.notify_one();
    }

    pub(super) fn finish(mut self) -> FrameStats {
        let (m, cv) = &*self.slot;
        m.lock().unwrap_or_else(|p| p.into_inner()).closed = true;
        cv.notify_one();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        m.lock().unwrap_or_else(|p| p.into_inner()).stats
    }
}

pub(super) struct PendingAct {
    pub(super) req: ActiveAct,
    pub(super) sent_ns: u64,
    pub(super) bridge_in_ns: u64,
    pub(super) answered: bool,
}

/// The network legs of one forwarded request (robot host's clock).
#[derive(Debug, Clone, serde::Serialize)]
pub struct LegRow {
    pub request_id: u64,
    pub status: String,
    /// Robot to this bridge (local shared memory).
    pub robot_to_bridge_ns: u64,
    /// This bridge to the server's receipt: network and the other bridge.
    pub bridge_to_server_ns: u64,
    /// The server's response to this bridge's receipt of it.
    pub server_to_bridge_ns: u64,
    pub offset_ns: i64,
    pub offset_uncertainty_ns: u64,
}

/// The robot side's state between rounds of its loop.
struct RobotSide<'s> {
    a: &'s Bridge,
    session: &'s zenoh::Session,
    ports: ServerPorts,
    /// The Zenoh keys of the act, act_rtc and control queries.
    k_act: String,
    k_act_rtc: String,
    k_control: String,
    /// One sender per followed stream (the default one first), each on its own key, so a
    /// busy camera never replaces another's frame: (camera, sender, last sequence sent).
    streams: Vec<(String, FrameSender, u64)>,
    tx: Sender<Back>,
    rx: mpsc::Receiver<Back>,
    wake: Sender<()>,
    acts: HashMap<u64, PendingAct>,
    controls: HashMap<u64, (ActiveControl, bool)>,
    next_id: u64,
    /// Original stamps (stream index, sequence, capture, publish) of recently forwarded
    /// frames, to put back on chunks exactly.
    frame_stamps: VecDeque<(usize, u64, u64, u64)>,
    legs: Vec<LegRow>,
}

pub(super) fn robot_side(a: &Bridge, session: &zenoh::Session, stop: &Arc<AtomicBool>) -> Result<()> {
    let [k_frames, k_act, k_act_rtc, k_control, k_clock] = keys(&a.key);
    let peer = Peer::new(&a.ns.namespace, "bridge")?;
    let _ = peer.cleanup_dead_nodes_now(Duration::from_secs(5));
    let (ports, listener) = ServerPorts::open(peer, &a.cameras)?;
    let wake = spawn_waker(&a.ns.namespace);
    let clock = start_clock(session.clone(), k_clock, stop.clone());
    let mut streams = Vec::new();
    for camera in ports.cameras() {
        let frames = session
            .declare_publisher(frame_key(&k_frames, camera))
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .encoding(a.compress.encoding())
            .wait()
            .map_err(zerr("declaring a frame publisher"))?;
        streams.push((camera.to_string(), FrameSender::start(frames, a.compress, stop.clone()), 0));
    }
    let (tx, rx) = mpsc::channel::<Back>();
    let mut side = RobotSide {
        a,
        session,
        ports,
        k_act,
        k_act_rtc,
        k_control,
        streams,
        tx,
        rx,
        wake,
        acts: HashMap::new(),
        controls: HashMap::new(),
        next_id: 0,
        frame_stamps: VecDeque::new(),
        legs: Vec::new(),
    };
    let mut last_cleanup = Instant::now();
    println!("lmoe bridge: ready (namespace {})", a.ns.namespace);
    while !stop.load(Ordering::SeqCst) {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        let _ = drain_wake(&listener);
        let off = *clock.lock().unwrap_or_else(|p| p.into_inner());
        side.forward_frames(off);
        side.forward_acts(off);
        side.forward_controls();
        side.answer(off);
        // Dead robots' and cameras' nodes, once a second (as the server does on its tick),
        // not on every frame.
        if last_cleanup.elapsed() >= Duration::from_secs(1) {
            side.ports.cleanup_dead_nodes();
            last_cleanup = Instant::now();
        }
    }
    let off = *clock.lock().unwrap_or_else(|p| p.into_inner());
    side.finish(off)
}

impl RobotSide<'_> {
    /// Each stream's newest frame, once, its stamps in the server's clock.
    fn forward_frames(&mut self, off: Offset) {
        self.ports.drain_frames(monotonic_ns());
        for (i, (camera, sender, last)) in self.streams.iter_mut().enumerate() {
            let Some(f) = self.ports.latest_frame(camera) else { continue };
            let mut h = *f.user_header();
            if h.sequence != *last && h.validate(f.payload().len()).is_ok() {
                *last = h.sequence;
                self.frame_stamps.push_back((i, h.sequence, h.capture_ns, h.publish_ns));
                if self.frame_stamps.len() > 64 * lmoe_schema::MAX_CAMERAS {
                    self.frame_stamps.pop_front();
                }
                h.capture_ns = off.to_server(h.capture_ns);
                h.publish_ns = off.to_server(h.publish_ns);
                sender.offer(h, f.payload());
            }
        }
    }

    /// New act requests: each forwarded as a query, in the server's clock.
    fn forward_acts(&mut self, off: Offset) {
        while let Ok(Intake::Request(req)) = self.ports.receive_act() {
            self.next_id += 1;
            let id = self.next_id;
            let sent_ns = req.payload().sent_ns;
            let back = Forward {
                tx: &self.tx,
                wake: &self.wake,
                reply: move |bytes| Back::Act { id, bytes },
                done: Back::ActDone { id },
            };
            // Both request types cross in the server's clock; an RTC request's prefix start
            // too, so the server counts the ticks from its frame's (converted) capture.
            let sent = match req.rtc() {
                Some(full) => {
                    let mut r = *full;
                    r.request.sent_ns = off.to_server(r.request.sent_ns);
                    r.prefix_start_ns = off.to_server(r.prefix_start_ns);
                    back.query(self.session, &self.k_act_rtc, r.as_bytes(), self.a.timeout)
                }
                None => {
                    let mut r = *req.payload();
                    r.sent_ns = off.to_server(r.sent_ns);
                    back.query(self.session, &self.k_act, r.as_bytes(), self.a.timeout)
                }
            };
            let pending = PendingAct { req, sent_ns, bridge_in_ns: monotonic_ns(), answered: false };
            if let Err(e) = sent {
                answer_unreachable(&self.ports, &pending.req, &format!("bridge: the query could not be sent: {e}"));
                continue;
            }
            self.acts.insert(id, pending);
        }
    }

    /// New control requests (status, swap): each forwarded as a query; a swap waits 60 s more.
    fn forward_controls(&mut self) {
        while let Ok(Intake::Request(req)) = self.ports.receive_control() {
            self.next_id += 1;
            let id = self.next_id;
            let r = *req.payload();
            let swap = r.op == ControlOp::Swap as u32;
            let timeout = if swap { self.a.timeout + Duration::from_secs(60) } else { self.a.timeout };
            let back = Forward {
                tx: &self.tx,
                wake: &self.wake,
                reply: move |bytes| Back::Control { id, bytes },
                done: Back::ControlDone { id },
            };
            if back.query(self.session, &self.k_control, r.as_bytes(), timeout).is_err() {
                answer_control_unreachable(&self.ports, &req, "bridge: the query could not be sent");
                continue;
            }
            self.controls.insert(id, (req, false));
        }
    }

    /// Every answer that came back: to its robot or `swap`/`status`; a query that ended
    /// without one is answered `unreachable`.
    fn answer(&mut self, off: Offset) {
        while let Ok(b) = self.rx.try_recv() {
            match b {
                Back::Act { id, bytes } => self.answer_act(id, &bytes, off),
                Back::ActDone { id } => {
                    if let Some(p) = self.acts.remove(&id) {
                        if !p.answered {
                            let msg = format!(
                                "bridge: no answer from the server's host within {:?} (link down, or the other bridge or the server not running)",
                                self.a.timeout
                            );
                            answer_unreachable(&self.ports, &p.req, &msg);
                        }
                    }
                }
                Back::Control { id, bytes } => {
                    let Some((req, answered)) = self.controls.get_mut(&id) else { continue };
                    match ControlResponse::from_bytes(&bytes).filter(|r| r.validate().is_ok()) {
                        Some(r) => {
                            *answered |= r.final_response == 1;
                            let _ = self.ports.respond_control(req, r);
                        }
                        None => {
                            *answered = true;
                            let msg = "bridge: the server side sent a malformed response";
                            answer_control_unreachable(&self.ports, req, msg);
                        }
                    }
                }
                Back::ControlDone { id } => {
                    if let Some((req, answered)) = self.controls.remove(&id) {
                        if !answered {
                            answer_control_unreachable(
                                &self.ports,
                                &req,
                                "bridge: no final answer from the server's host",
                            );
                        }
                    }
                }
            }
        }
    }

    /// A chunk for request `id`: its stamps back in this host's clock (the frame's own,
    /// exactly, when it is still known), and its legs recorded.
    fn answer_act(&mut self, id: u64, bytes: &[u8], off: Offset) {
        let Some(p) = self.acts.get_mut(&id) else { return };
        let got = if p.req.rtc().is_some() {
            ActionChunkRtc::from_bytes(bytes).filter(|c| c.validate().is_ok()).map(|c| (c.chunk, c.rtc))
        } else {
            ActionChunk::from_bytes(bytes).filter(|c| c.validate().is_ok()).map(|c| (c, RtcInfo::default()))
        };
        let Some((chunk, rtc)) = got else {
            p.answered = true;
            answer_unreachable(&self.ports, &p.req, "bridge: the server side sent a malformed chunk");
            return;
        };
        // The chunk's own camera is the first it lists.
        let stream =
            chunk.cameras().ok().and_then(|c| c.first().and_then(|c| self.streams.iter().position(|s| s.0 == c.0)));
        let original =
            self.frame_stamps.iter().find(|s| Some(s.0) == stream && s.1 == chunk.frame_sequence).map(|s| (s.2, s.3));
        let (sent_ns, bridge_in) = (p.sent_ns, p.bridge_in_ns);
        let mut local = chunk.stamps;
        let sent = self.ports.respond_act(&p.req, rtc, |c| {
            let id = c.request_id;
            *c = chunk;
            c.request_id = id;
            c.protocol = PROTOCOL_VERSION;
            let s = &mut c.stamps;
            (s.capture_ns, s.publish_ns) = original.unwrap_or((off.to_local(s.capture_ns), off.to_local(s.publish_ns)));
            s.request_sent_ns = sent_ns;
            for t in [
                &mut s.server_received_ns,
                &mut s.preprocess_done_ns,
                &mut s.vision_done_ns,
                &mut s.lcvr_done_ns,
                &mut s.denoise_done_ns,
                &mut s.response_sent_ns,
            ] {
                *t = off.to_local(*t);
            }
            local = *s;
        });
        p.answered = true;
        let now = sent.unwrap_or_else(|_| monotonic_ns());
        self.legs.push(LegRow {
            request_id: p.req.payload().request_id,
            status: Status::from_code(chunk.status).map_or("unknown", |s| s.name()).into(),
            robot_to_bridge_ns: bridge_in.saturating_sub(sent_ns),
            bridge_to_server_ns: local.server_received_ns.saturating_sub(bridge_in),
            server_to_bridge_ns: now.saturating_sub(local.response_sent_ns),
            offset_ns: off.offset_ns,
            offset_uncertainty_ns: off.uncertainty_ns,
        });
    }

    /// The stop report: each stream's frames, the requests' legs, and `--ledger`.
    fn finish(self, off: Offset) -> Result<()> {
        let a = self.a;
        for (camera, sender, _) in self.streams {
            let f = sender.finish();
            let which = if camera.is_empty() { String::new() } else { format!(" of camera '{camera}'") };
            println!(
                "lmoe bridge: frames{which}: {} sent as {}, {} bytes on the wire of {} raw ({:.1}%), {} us to code one (mean), {} replaced before sending, {} failed",
                f.sent,
                a.compress,
                f.bytes,
                f.raw_bytes,
                100.0 * f.bytes as f64 / f.raw_bytes.max(1) as f64,
                f.encode_ns / f.sent.max(1) / 1000,
                f.replaced,
                f.failed
            );
        }
        println!(
            "lmoe bridge: stopped; {} requests forwarded; clock offset {} ns +- {} ns ({} pings)",
            self.legs.len(),
            off.offset_ns,
            off.uncertainty_ns,
            off.samples
        );
        if !self.legs.is_empty() {
            print!("{}", legs_table(&self.legs, off));
        }
        if let Some(p) = &a.ledger {
            let mut text = String::new();
            for l in &self.legs {
                text.push_str(&serde_json::to_string(l)?);
                text.push('\n');
            }
            std::fs::write(p, text).with_context(|| format!("--ledger {}", p.display()))?;
        }
        Ok(())
    }
}

/// The network legs of the OK requests (robot host's clock) as the robot's report prints its
/// stages; the two legs that cross hosts hold the offset's error, named in their rows.
pub(super) fn legs_table(legs: &[LegRow], off: Offset) -> String {
    use lmoe_tools::pct::Samples;
    let ok: Vec<&LegRow> = legs.iter().filter(|l| l.status == "ok").collect();
    let pm = format!("+-{:.3}", off.uncertainty_ns as f64 / 1e6);
    let rows = vec![
        ("robot -> bridge".to_string(), Samples::of(ok.iter().map(|l| l.robot_to_bridge_ns)).ms()),
        (format!("bridge -> server {pm}"), Samples::of(ok.iter().map(|l| l.bridge_to_server_ns)).ms()),
        (format!("server -> bridge {pm}"), Samples::of(ok.iter().map(|l| l.server_to_bridge_ns)).ms()),
    ];
    format!(
        "network legs of {} OK requests; the cross-host legs carry the clock offset's uncertainty ({pm} ms):\n{}",
        ok.len(),
        crate::report::format_table(&rows)
    )
}

pub(super) fn answer_unreachable(ports: &ServerPorts, req: &ActiveAct, msg: &str) {
    let _ = ports.respond_act(req, RtcInfo::default(), |c| c.set_error(Status::Unreachable, msg));
}

pub(super) fn answer_control_unreachable(ports: &ServerPorts, req: &ActiveControl, msg: &str) {
    let mut r = ControlResponse::zeroed();
    r.final_response = 1;
    r.set_message(Status::Unreachable, msg);
    let _ = ports.respond_control(req, r);
}
