//! `lmoe bridge`: camera and robot on one host, the policy server on another, joined over
//! Zenoh. One bridge runs on each host; camera, robot, `swap` and `status` are unchanged.
//!
//! - `--side robot` stands in for the server on the robot's host: it creates the namespace's
//!   services (the named camera streams of `--cameras` too), forwards each stream's new
//!   frames as Zenoh publications (dropped, never queued, when the link is congested: only
//!   the newest frame matters) and each act (`NS/act` and `NS/act_rtc`) and control request
//!   as a Zenoh query, and answers with what comes back, or `unreachable` at the deadline.
//! - `--side server` stands in for the cameras and robot on the server's host: it publishes
//!   each stream's frames into its namespace (a named camera once the local server follows
//!   it) and sends the requests to the local server.
//!
//! Clocks: CLOCK_MONOTONIC differs between hosts. The robot side pings the server side
//! (NTP-style: the offset of the exchange with the smallest round trip of the last 16, its
//! uncertainty half that round trip), writes frame and request stamps (and an RTC request's
//! prefix start) in the server's clock and the chunk's stamps back in its own; the network
//! legs of each request go into its own report (`--ledger`). Messages cross as their wire
//! bytes (`lmoe_schema::Pod`), checked for length and validated like any message; nothing
//! received is run or loaded.

pub mod codec;

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Sender};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use iceoryx2::prelude::*;
use lmoe_client::server::{drain_wake, ActiveAct, ActiveControl, Intake, ServerPorts};
use lmoe_client::{monotonic_ns, CameraPublisher, ClientError, ControlClient, Peer, PolicyClient};
use lmoe_schema::services::WAKE_INTERNAL;
use lmoe_schema::{
    ActRequest, ActRequestRtc, ActionChunk, ActionChunkRtc, ControlOp, ControlRequest, ControlResponse, FrameHeader,
    Pod, RtcInfo, Status, PROTOCOL_VERSION,
};
use zenoh::Wait;

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// On the robot's host: stands in for the policy server.
    Robot,
    /// On the server's host: stands in for the camera and robot.
    Server,
}

#[derive(Args, Debug, Clone)]
pub struct Bridge {
    /// Which host this bridge runs on.
    #[arg(long, value_enum)]
    pub side: Side,
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    /// Zenoh endpoints to listen on, e.g. `tcp/127.0.0.1:7447` (repeatable).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh endpoints of the other bridge, e.g. `tcp/127.0.0.1:7447` (repeatable); the link
    /// is retried until it comes up, and again whenever it drops.
    #[arg(long)]
    pub connect: Vec<String>,
    /// A Zenoh JSON5 configuration (TLS certificates, for one); `--listen` and `--connect`
    /// are added to it.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Key prefix the two bridges share (several links can share one Zenoh network).
    #[arg(long, default_value = "lmoe/bridge")]
    pub key: String,
    /// Allow plain `tcp/` endpoints beyond loopback. Without TLS anyone who reaches the port
    /// can read frames and send requests.
    #[arg(long)]
    pub allow_insecure_remote: bool,
    /// Robot side: deadline of a forwarded act request (a swap gets 60 s more).
    #[arg(long, default_value = "10s", value_parser = crate::args::duration)]
    pub timeout: Duration,
    /// Server side: the largest frame it republishes (shared memory is reserved for it).
    #[arg(long, default_value_t = 1920 * 1080 * 3)]
    pub max_frame_bytes: usize,
    /// Robot side: named cameras to carry besides the default stream, as `lmoe serve
    /// --cameras` (the robot host's cameras publish on `NS/frames/<camera>`). The server side
    /// carries whichever arrive into the streams its server follows.
    #[arg(long, value_delimiter = ',', value_name = "NAME,...")]
    pub cameras: Vec<String>,
    /// Robot side: write each request's legs (JSON lines) here when stopping.
    #[arg(long)]
    pub ledger: Option<PathBuf>,
    /// Robot side: how frames cross, `raw`, `png`, `jpeg:Q` (Q 1-100, lossy) or `lz4`. The
    /// server side reads whichever comes. Coding runs on its own thread; a frame that arrives
    /// while the last is still being coded or sent replaces it.
    #[arg(long, default_value = "raw", value_parser = str::parse::<codec::Compress>)]
    pub compress: codec::Compress,
}

/// The endpoints' hosts must be loopback unless TLS is used or insecure remote links are
/// allowed; only tcp and tls are built in.
pub fn check_endpoints(endpoints: &[String], allow_insecure_remote: bool) -> Result<()> {
    for e in endpoints {
        let (proto, rest) = e.split_once('/').with_context(|| format!("endpoint '{e}': want PROTO/HOST:PORT"))?;
        let addr = rest.split('#').next().unwrap_or(rest);
        let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h).trim_start_matches('[').trim_end_matches(']');
        let loopback = host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback());
        match proto {
            "tls" => {}
            "tcp" if loopback || allow_insecure_remote => {}
            "tcp" => bail!(
                "endpoint '{e}' is not loopback: use tls/ with certificates (--zenoh-config), or --allow-insecure-remote"
            ),
            p => bail!("endpoint '{e}': protocol '{p}' is not built in (tcp or tls)"),
        }
    }
    Ok(())
}

fn zerr(what: &str) -> impl Fn(zenoh::Error) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{what}: {e}")
}

fn open_session(a: &Bridge) -> Result<zenoh::Session> {
    check_endpoints(&a.listen, a.allow_insecure_remote)?;
    check_endpoints(&a.connect, a.allow_insecure_remote)?;
    if a.listen.is_empty() && a.connect.is_empty() {
        bail!("give --listen or --connect (the other bridge's endpoint)");
    }
    let mut c = match &a.zenoh_config {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("--zenoh-config {}: {e}", p.display()))?,
        None => zenoh::Config::default(),
    };
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("zenoh config {k}: {e}"))
    };
    set(&mut c, "mode", "\"peer\"".into())?;
    // Only the endpoints given: no discovery on the local network.
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    if !a.listen.is_empty() {
        set(&mut c, "listen/endpoints", serde_json::to_string(&a.listen)?)?;
    }
    if !a.connect.is_empty() {
        set(&mut c, "connect/endpoints", serde_json::to_string(&a.connect)?)?;
    }
    zenoh::open(c).wait().map_err(zerr("opening the Zenoh session"))
}

fn keys(prefix: &str) -> [String; 5] {
    ["frames", "act", "act_rtc", "control", "clock"].map(|k| format!("{prefix}/{k}"))
}

/// The Zenoh key of a camera's frames: `PREFIX/frames` for the default stream,
/// `PREFIX/frames/<camera>` for a named one.
fn frame_key(frames: &str, camera: &str) -> String {
    if camera.is_empty() {
        frames.to_string()
    } else {
        format!("{frames}/{camera}")
    }
}

/// The camera a frame key names (`""`: the default stream), if it is one of `frames`' keys
/// and a valid camera name.
fn camera_of_key<'k>(frames: &str, key: &'k str) -> Option<&'k str> {
    let rest = key.strip_prefix(frames)?;
    if rest.is_empty() {
        return Some("");
    }
    let camera = rest.strip_prefix('/')?;
    lmoe_schema::services::validate_camera(camera).ok().map(|()| camera)
}

pub fn run(a: Bridge, stop: Arc<AtomicBool>) -> Result<()> {
    lmoe_schema::services::validate_namespace(&a.key.replace('/', "_"))
        .map_err(|_| anyhow::anyhow!("--key '{}': letters, digits, '_', '-' and '/' only", a.key))?;
    lmoe_client::server::check_cameras(&a.cameras).context("--cameras")?;
    let session = open_session(&a)?;
    println!("lmoe bridge: {:?} side of namespace {} on Zenoh key {}", a.side, a.ns.namespace, a.key);
    let r = match a.side {
        Side::Robot => robot_side(&a, &session, &stop),
        Side::Server => server_side(&a, &session, &stop),
    };
    let _ = session.close().wait();
    r
}

// ---------------------------------------------------------------- clock offset

/// The server's clock minus this host's, as the best recent ping measured it.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Offset {
    pub offset_ns: i64,
    /// Half the round trip of the ping it came from.
    pub uncertainty_ns: u64,
    pub samples: u64,
}

impl Offset {
    fn to_server(self, t: u64) -> u64 {
        if t == 0 {
            return 0;
        }
        (t as i128 + self.offset_ns as i128).clamp(0, u64::MAX as i128) as u64
    }
    fn to_local(self, t: u64) -> u64 {
        if t == 0 {
            return 0;
        }
        (t as i128 - self.offset_ns as i128).clamp(0, u64::MAX as i128) as u64
    }
}

/// One NTP-style exchange: sent `t0`, the server received at `t1` and answered at `t2`, the
/// answer came at `t3` (t0, t3 here; t1, t2 there). Returns (offset, round trip).
pub fn exchange(t0: u64, t1: u64, t2: u64, t3: u64) -> (i64, u64) {
    let offset = ((t1 as i128 - t0 as i128) + (t2 as i128 - t3 as i128)) / 2;
    let rtt = (t3 as i128 - t0 as i128) - (t2 as i128 - t1 as i128);
    (offset as i64, rtt.max(0) as u64)
}

fn start_clock(session: zenoh::Session, key: String, stop: Arc<AtomicBool>) -> Arc<Mutex<Offset>> {
    let shared = Arc::new(Mutex::new(Offset::default()));
    let out = shared.clone();
    std::thread::Builder::new()
        .name("bridge-clock".into())
        .spawn(move || {
            let mut recent: VecDeque<(i64, u64)> = VecDeque::new();
            let mut n = 0u64;
            while !stop.load(Ordering::SeqCst) {
                let t0 = monotonic_ns();
                let replies =
                    session.get(&key).payload(t0.to_le_bytes().to_vec()).timeout(Duration::from_secs(1)).wait();
                if let Ok(rx) = replies {
                    if let Ok(reply) = rx.recv() {
                        let t3 = monotonic_ns();
                        if let Ok(s) = reply.result() {
                            let b = s.payload().to_bytes();
                            if b.len() == 16 {
                                let t1 = u64::from_le_bytes(b[..8].try_into().expect("8 bytes"));
                                let t2 = u64::from_le_bytes(b[8..].try_into().expect("8 bytes"));
                                recent.push_back(exchange(t0, t1, t2, t3));
                                if recent.len() > 16 {
                                    recent.pop_front();
                                }
                                n += 1;
                                let best = recent.iter().min_by_key(|s| s.1).copied().expect("one sample");
                                let mut o = shared.lock().unwrap_or_else(|p| p.into_inner());
                                *o = Offset { offset_ns: best.0, uncertainty_ns: best.1 / 2, samples: n };
                            }
                        }
                    }
                }
                // Eight quick pings at start, then one a second.
                std::thread::sleep(if n < 8 { Duration::from_millis(50) } else { Duration::from_secs(1) });
            }
        })
        .expect("spawning the clock thread");
    out
}

// ---------------------------------------------------------------- robot side

enum Back {
    Act { id: u64, bytes: Vec<u8> },
    ActDone { id: u64 },
    Control { id: u64, bytes: Vec<u8> },
    ControlDone { id: u64 },
}

/// Sends `done` when dropped: the end of a query, after all its replies.
struct OnDrop {
    tx: Sender<Back>,
    done: Option<Back>,
    wake: Sender<()>,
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
struct Forward<'a, F> {
    tx: &'a Sender<Back>,
    wake: &'a Sender<()>,
    reply: F,
    done: Back,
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
fn spawn_waker(ns: &str) -> Sender<()> {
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
struct FrameStats {
    sent: u64,
    failed: u64,
    replaced: u64,
    bytes: u64,
    raw_bytes: u64,
    encode_ns: u64,
}

#[derive(Default)]
struct Slot {
    next: Option<(FrameHeader, Vec<u8>)>,
    stats: FrameStats,
    closed: bool,
}

/// Codes and publishes frames on its own thread, so a slow codec or link never delays a
/// request; a slot of one holds the newest frame not yet taken.
struct FrameSender {
    slot: Arc<(Mutex<Slot>, Condvar)>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FrameSender {
    fn start(publisher: zenoh::pubsub::Publisher<'static>, c: codec::Compress, stop: Arc<AtomicBool>) -> Self {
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
    fn offer(&self, h: FrameHeader, payload: &[u8]) {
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

    fn finish(mut self) -> FrameStats {
        let (m, cv) = &*self.slot;
        m.lock().unwrap_or_else(|p| p.into_inner()).closed = true;
        cv.notify_one();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        m.lock().unwrap_or_else(|p| p.into_inner()).stats
    }
}

struct PendingAct {
    req: ActiveAct,
    sent_ns: u64,
    bridge_in_ns: u64,
    answered: bool,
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

fn robot_side(a: &Bridge, session: &zenoh::Session, stop: &Arc<AtomicBool>) -> Result<()> {
    let [k_frames, k_act, k_act_rtc, k_control, k_clock] = keys(&a.key);
    let peer = Peer::new(&a.ns.namespace, "bridge")?;
    let _ = peer.cleanup_dead_nodes_now(Duration::from_secs(5));
    let (mut ports, listener) = ServerPorts::open(peer, &a.cameras)?;
    let wake = spawn_waker(&a.ns.namespace);
    let clock = start_clock(session.clone(), k_clock, stop.clone());
    // One sender per followed stream (the default one first), each on its own key, so a busy
    // camera never replaces another's frame.
    let mut streams: Vec<(String, FrameSender, u64)> = Vec::new();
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
    let mut acts: HashMap<u64, PendingAct> = HashMap::new();
    let mut controls: HashMap<u64, (ActiveControl, bool)> = HashMap::new();
    let mut next_id = 0u64;
    // Original stamps (stream index, sequence, capture, publish) of recently forwarded
    // frames, to put back on chunks exactly.
    let mut frame_stamps: VecDeque<(usize, u64, u64, u64)> = VecDeque::new();
    let mut legs: Vec<LegRow> = Vec::new();
    let mut last_cleanup = Instant::now();
    println!("lmoe bridge: ready (namespace {})", a.ns.namespace);
    while !stop.load(Ordering::SeqCst) {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        let _ = drain_wake(&listener);
        let off = *clock.lock().unwrap_or_else(|p| p.into_inner());
        // Each stream's newest frame, once.
        ports.drain_frames(monotonic_ns());
        for (i, (camera, sender, last)) in streams.iter_mut().enumerate() {
            let Some(f) = ports.latest_frame(camera) else { continue };
            let mut h = *f.user_header();
            if h.sequence != *last && h.validate(f.payload().len()).is_ok() {
                *last = h.sequence;
                frame_stamps.push_back((i, h.sequence, h.capture_ns, h.publish_ns));
                if frame_stamps.len() > 64 * lmoe_schema::MAX_CAMERAS {
                    frame_stamps.pop_front();
                }
                h.capture_ns = off.to_server(h.capture_ns);
                h.publish_ns = off.to_server(h.publish_ns);
                sender.offer(h, f.payload());
            }
        }
        // New act requests: forward each as a query.
        while let Ok(Intake::Request(req)) = ports.receive_act() {
            next_id += 1;
            let id = next_id;
            let sent_ns = req.payload().sent_ns;
            let back = Forward {
                tx: &tx,
                wake: &wake,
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
                    back.query(session, &k_act_rtc, r.as_bytes(), a.timeout)
                }
                None => {
                    let mut r = *req.payload();
                    r.sent_ns = off.to_server(r.sent_ns);
                    back.query(session, &k_act, r.as_bytes(), a.timeout)
                }
            };
            let pending = PendingAct { req, sent_ns, bridge_in_ns: monotonic_ns(), answered: false };
            if let Err(e) = sent {
                answer_unreachable(&ports, &pending.req, &format!("bridge: the query could not be sent: {e}"));
                continue;
            }
            acts.insert(id, pending);
        }
        while let Ok(Intake::Request(req)) = ports.receive_control() {
            next_id += 1;
            let id = next_id;
            let r = *req.payload();
            let swap = r.op == ControlOp::Swap as u32;
            let timeout = if swap { a.timeout + Duration::from_secs(60) } else { a.timeout };
            let back = Forward {
                tx: &tx,
                wake: &wake,
                reply: move |bytes| Back::Control { id, bytes },
                done: Back::ControlDone { id },
            };
            let sent = back.query(session, &k_control, r.as_bytes(), timeout);
            if sent.is_err() {
                answer_control_unreachable(&ports, &req, "bridge: the query could not be sent");
                continue;
            }
            controls.insert(id, (req, false));
        }
        // Answers.
        while let Ok(b) = rx.try_recv() {
            match b {
                Back::Act { id, bytes } => {
                    let Some(p) = acts.get_mut(&id) else { continue };
                    let got = if p.req.rtc().is_some() {
                        ActionChunkRtc::from_bytes(&bytes).filter(|c| c.validate().is_ok()).map(|c| (c.chunk, c.rtc))
                    } else {
                        ActionChunk::from_bytes(&bytes)
                            .filter(|c| c.validate().is_ok())
                            .map(|c| (c, RtcInfo::default()))
                    };
                    let Some((chunk, rtc)) = got else {
                        p.answered = true;
                        answer_unreachable(&ports, &p.req, "bridge: the server side sent a malformed chunk");
                        continue;
                    };
                    // The chunk's own camera is the first it lists.
                    let stream = chunk
                        .cameras()
                        .ok()
                        .and_then(|c| c.first().and_then(|c| streams.iter().position(|s| s.0 == c.0)));
                    let original = frame_stamps
                        .iter()
                        .find(|s| Some(s.0) == stream && s.1 == chunk.frame_sequence)
                        .map(|s| (s.2, s.3));
                    let (sent_ns, bridge_in) = (p.sent_ns, p.bridge_in_ns);
                    let mut local = chunk.stamps;
                    let sent = ports.respond_act(&p.req, rtc, |c| {
                        let id = c.request_id;
                        *c = chunk;
                        c.request_id = id;
                        c.protocol = PROTOCOL_VERSION;
                        let s = &mut c.stamps;
                        (s.capture_ns, s.publish_ns) =
                            original.unwrap_or((off.to_local(s.capture_ns), off.to_local(s.publish_ns)));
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
                    legs.push(LegRow {
                        request_id: p.req.payload().request_id,
                        status: Status::from_code(chunk.status).map_or("unknown", |s| s.name()).into(),
                        robot_to_bridge_ns: bridge_in.saturating_sub(sent_ns),
                        bridge_to_server_ns: local.server_received_ns.saturating_sub(bridge_in),
                        server_to_bridge_ns: now.saturating_sub(local.response_sent_ns),
                        offset_ns: off.offset_ns,
                        offset_uncertainty_ns: off.uncertainty_ns,
                    });
                }
                Back::ActDone { id } => {
                    if let Some(p) = acts.remove(&id) {
                        if !p.answered {
                            let msg = format!(
                                "bridge: no answer from the server's host within {:?} (link down, or the other bridge or the server not running)",
                                a.timeout
                            );
                            answer_unreachable(&ports, &p.req, &msg);
                        }
                    }
                }
                Back::Control { id, bytes } => {
                    let Some((req, answered)) = controls.get_mut(&id) else { continue };
                    match ControlResponse::from_bytes(&bytes).filter(|r| r.validate().is_ok()) {
                        Some(r) => {
                            *answered |= r.final_response == 1;
                            let _ = ports.respond_control(req, r);
                        }
                        None => {
                            *answered = true;
                            answer_control_unreachable(
                                &ports,
                                req,
                                "bridge: the server side sent a malformed response",
                            );
                        }
                    }
                }
                Back::ControlDone { id } => {
                    if let Some((req, answered)) = controls.remove(&id) {
                        if !answered {
                            answer_control_unreachable(&ports, &req, "bridge: no final answer from the server's host");
                        }
                    }
                }
            }
        }
        // Dead robots' and cameras' nodes, once a second (as the server does on its tick),
        // not on every frame.
        if last_cleanup.elapsed() >= Duration::from_secs(1) {
            ports.cleanup_dead_nodes();
            last_cleanup = Instant::now();
        }
    }
    let off = *clock.lock().unwrap_or_else(|p| p.into_inner());
    for (camera, sender, _) in streams {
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
        legs.len(),
        off.offset_ns,
        off.uncertainty_ns,
        off.samples
    );
    if !legs.is_empty() {
        print!("{}", legs_table(&legs, off));
    }
    if let Some(p) = &a.ledger {
        let mut text = String::new();
        for l in &legs {
            text.push_str(&serde_json::to_string(l)?);
            text.push('\n');
        }
        std::fs::write(p, text).with_context(|| format!("--ledger {}", p.display()))?;
    }
    Ok(())
}

/// The network legs of the OK requests (robot host's clock) as the robot's report prints its
/// stages; the two legs that cross hosts hold the offset's error, named in their rows.
fn legs_table(legs: &[LegRow], off: Offset) -> String {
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

fn answer_unreachable(ports: &ServerPorts, req: &ActiveAct, msg: &str) {
    let _ = ports.respond_act(req, RtcInfo::default(), |c| c.set_error(Status::Unreachable, msg));
}

fn answer_control_unreachable(ports: &ServerPorts, req: &ActiveControl, msg: &str) {
    let mut r = ControlResponse::zeroed();
    r.final_response = 1;
    r.set_message(Status::Unreachable, msg);
    let _ = ports.respond_control(req, r);
}

// ---------------------------------------------------------------- server side

fn server_side(a: &Bridge, session: &zenoh::Session, stop: &Arc<AtomicBool>) -> Result<()> {
    let [k_frames, k_act, k_act_rtc, k_control, k_clock] = keys(&a.key);
    // The clock: answered on Zenoh's own threads, no iceoryx2 involved.
    let _clock = session
        .declare_queryable(&k_clock)
        .callback(|q| {
            let t1 = monotonic_ns();
            let key = q.key_expr().clone();
            let mut b = t1.to_le_bytes().to_vec();
            b.extend_from_slice(&monotonic_ns().to_le_bytes());
            let _ = q.reply(key, b).wait();
        })
        .wait()
        .map_err(zerr("declaring the clock queryable"))?;
    // Frames: only each stream's newest one waits.
    let latest: Arc<(Mutex<HashMap<String, zenoh::sample::Sample>>, Condvar)> = Arc::default();
    let mut frame_subscribers = Vec::new();
    for key in [k_frames.clone(), format!("{k_frames}/*")] {
        let (l, prefix) = (latest.clone(), k_frames.clone());
        let subscriber = session
            .declare_subscriber(&key)
            .callback(move |sample| {
                let Some(camera) = camera_of_key(&prefix, sample.key_expr().as_str()) else { return };
                let (m, cv) = &*l;
                m.lock().unwrap_or_else(|p| p.into_inner()).insert(camera.to_string(), sample);
                cv.notify_one();
            })
            .wait()
            .map_err(zerr("declaring a frame subscriber"))?;
        frame_subscribers.push(subscriber);
    }
    let _frame_subscribers = frame_subscribers;
    let acts = session.declare_queryable(&k_act).wait().map_err(zerr("declaring the act queryable"))?;
    let rtc_acts = session.declare_queryable(&k_act_rtc).wait().map_err(zerr("declaring the act_rtc queryable"))?;
    let controls = session.declare_queryable(&k_control).wait().map_err(zerr("declaring the control queryable"))?;
    let ns = a.ns.namespace.clone();
    let (max_bytes, timeout) = (a.max_frame_bytes, a.timeout);

    let s1 = stop.clone();
    let ns1 = ns.clone();
    let frame_thread = std::thread::Builder::new().name("bridge-frames".into()).spawn(move || -> Result<()> {
        let peer = Peer::new(&ns1, "bridge-camera")?;
        // Each stream's publisher, made once the local server follows that camera (until
        // then its frames are dropped), retried every 500 ms.
        let mut cameras: HashMap<String, (Option<CameraPublisher>, Instant)> = HashMap::new();
        let (m, cv) = &*latest;
        while !s1.load(Ordering::SeqCst) {
            let ready: Vec<(String, zenoh::sample::Sample)> = {
                let g = m.lock().unwrap_or_else(|p| p.into_inner());
                let mut g = cv
                    .wait_timeout_while(g, Duration::from_millis(200), |g| g.is_empty())
                    .unwrap_or_else(|p| p.into_inner())
                    .0;
                g.drain().collect()
            };
            for (name, sample) in ready {
                let b = sample.payload().to_bytes();
                let (mut h, payload) = match codec::decode(sample.encoding(), &b, max_bytes) {
                    Ok(f) => f,
                    Err(e) => {
                        tracing::warn!(camera = %name, error = %e, "frame from the link dropped");
                        continue;
                    }
                };
                // The offset's error must not put a frame in this clock's future.
                let now = monotonic_ns();
                h.capture_ns = h.capture_ns.min(now);
                h.publish_ns = h.publish_ns.min(now);
                if !cameras.contains_key(&name) && cameras.len() >= lmoe_schema::MAX_CAMERAS {
                    continue; // no server follows more streams than that
                }
                let (camera, retry) = cameras.entry(name.clone()).or_insert((None, Instant::now()));
                if camera.is_none() && Instant::now() >= *retry {
                    match CameraPublisher::for_camera(&peer, &name, max_bytes) {
                        Ok(c) => *camera = Some(c),
                        Err(_) => *retry = Instant::now() + Duration::from_millis(500),
                    }
                }
                if let Some(c) = camera {
                    if let Err(ClientError::FrameTooLarge { got, max }) = c.publish_with_header(h, &payload) {
                        tracing::warn!(camera = %name, got, max, "frame larger than --max-frame-bytes: dropped");
                    }
                }
            }
        }
        Ok(())
    })?;

    let act_thread = spawn_act_thread("bridge-act", &ns, "bridge-robot", acts, stop.clone(), move |policy, ns, b| {
        let chunk = match ActRequest::from_bytes(b) {
            None => error_chunk(0, Status::BadRequest, "bridge: not an ActRequest"),
            Some(req) => forward_act(policy, req, timeout, ns),
        };
        chunk.as_bytes().to_vec()
    })?;
    let rtc_thread =
        spawn_act_thread("bridge-act-rtc", &ns, "bridge-robot-rtc", rtc_acts, stop.clone(), move |policy, ns, b| {
            let out = match ActRequestRtc::from_bytes(b) {
                None => ActionChunkRtc {
                    chunk: error_chunk(0, Status::BadRequest, "bridge: not an ActRequestRtc"),
                    rtc: RtcInfo::default(),
                },
                Some(req) => forward_act_rtc(policy, req, timeout, ns),
            };
            out.as_bytes().to_vec()
        })?;

    let s3 = stop.clone();
    let control_thread = std::thread::Builder::new().name("bridge-control".into()).spawn(move || -> Result<()> {
        let peer = Peer::new(&ns, "bridge-control")?;
        let ctl = ControlClient::new(&peer)?;
        while !s3.load(Ordering::SeqCst) {
            let Ok(Some(q)) = controls.recv_timeout(Duration::from_millis(200)) else { continue };
            let key = q.key_expr().clone();
            let bytes = q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
            let Some(req) = ControlRequest::from_bytes(&bytes) else { continue };
            let swap = req.op == ControlOp::Swap as u32;
            let wait = if swap { timeout + Duration::from_secs(60) } else { timeout };
            match ctl.call_raw(req, if swap { 2 } else { 1 }, wait) {
                Ok(rs) => {
                    for r in rs {
                        let _ = q.reply(key.clone(), r.as_bytes().to_vec()).wait();
                    }
                }
                Err(e) => {
                    let mut r = ControlResponse::zeroed();
                    r.protocol = PROTOCOL_VERSION;
                    r.request_id = req.request_id;
                    r.final_response = 1;
                    r.set_message(Status::Unreachable, &format!("bridge (server host): {e}"));
                    let _ = q.reply(key, r.as_bytes().to_vec()).wait();
                }
            }
        }
        Ok(())
    })?;
    println!("lmoe bridge: ready (namespace {})", a.ns.namespace);
    let threads = [("frames", frame_thread), ("act", act_thread), ("act_rtc", rtc_thread), ("control", control_thread)];
    for (name, t) in threads {
        match t.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => bail!("bridge {name} thread: {e:#}"),
            Err(_) => bail!("bridge {name} thread panicked"),
        }
    }
    Ok(())
}

type Queries = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

/// A thread that answers every query on `queries` with `answer(policy, ns, request bytes)`,
/// from a [`PolicyClient`] of its own (iceoryx2 ports stay on the thread that made them).
fn spawn_act_thread(
    name: &str,
    ns: &str,
    role: &'static str,
    queries: Queries,
    stop: Arc<AtomicBool>,
    answer: impl Fn(&mut PolicyClient<'_>, &str, &[u8]) -> Vec<u8> + Send + 'static,
) -> std::io::Result<std::thread::JoinHandle<Result<()>>> {
    let ns = ns.to_string();
    std::thread::Builder::new().name(name.into()).spawn(move || -> Result<()> {
        let peer = Peer::new(&ns, role)?;
        let mut policy = PolicyClient::new(&peer)?;
        while !stop.load(Ordering::SeqCst) {
            let Ok(Some(q)) = queries.recv_timeout(Duration::from_millis(200)) else { continue };
            let key = q.key_expr().clone();
            let bytes = q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
            let _ = q.reply(key, answer(&mut policy, &ns, &bytes)).wait();
        }
        Ok(())
    })
}

fn error_chunk(request_id: u64, status: Status, msg: &str) -> ActionChunk {
    let mut c = ActionChunk::zeroed();
    c.protocol = PROTOCOL_VERSION;
    c.request_id = request_id;
    c.set_error(status, msg);
    c
}

/// Send one request to the local server and wait for its chunk; a transport failure is an
/// `unreachable` chunk saying what happened here.
fn forward_act(policy: &mut PolicyClient<'_>, req: ActRequest, timeout: Duration, ns: &str) -> ActionChunk {
    let id = req.request_id;
    let r = policy.send_raw(req).and_then(|id| policy.wait_for(id, timeout));
    match r {
        Ok(reply) => *reply.chunk,
        Err(e) => error_chunk(id, Status::Unreachable, &format!("bridge (server host, namespace {ns}): {e}")),
    }
}

/// [`forward_act`] for a real-time chunking request: the server's `RtcInfo` comes back with
/// the chunk.
fn forward_act_rtc(policy: &mut PolicyClient<'_>, req: ActRequestRtc, timeout: Duration, ns: &str) -> ActionChunkRtc {
    let id = req.request.request_id;
    let r = policy.send_raw_rtc(req).and_then(|id| policy.wait_for(id, timeout));
    match r {
        Ok(reply) => ActionChunkRtc { chunk: *reply.chunk, rtc: reply.rtc.unwrap_or_default() },
        Err(e) => ActionChunkRtc {
            chunk: error_chunk(id, Status::Unreachable, &format!("bridge (server host, namespace {ns}): {e}")),
            rtc: RtcInfo::default(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_or_tls_endpoints_unless_allowed() {
        for ok in ["tcp/127.0.0.1:7447", "tcp/localhost:1", "tcp/[::1]:7447", "tls/10.0.0.2:7447", "tls/robot.lan:1"] {
            check_endpoints(&[ok.into()], false).unwrap_or_else(|e| panic!("{ok}: {e}"));
        }
        let e = check_endpoints(&["tcp/10.0.0.2:7447".into()], false).unwrap_err().to_string();
        assert!(e.contains("not loopback") && e.contains("tls/"), "{e}");
        check_endpoints(&["tcp/10.0.0.2:7447".into()], true).unwrap();
        let e = check_endpoints(&["udp/127.0.0.1:1".into()], true).unwrap_err().to_string();
        assert!(e.contains("not built in"), "{e}");
        assert!(check_endpoints(&["127.0.0.1:7447".into()], false).is_err());
    }

    #[test]
    fn each_camera_has_its_own_frame_key_and_only_valid_names_are_taken() {
        let f = "lmoe/bridge/frames";
        assert_eq!(frame_key(f, ""), f);
        assert_eq!(frame_key(f, "wrist"), "lmoe/bridge/frames/wrist");
        for camera in ["", "wrist", "top-2"] {
            assert_eq!(camera_of_key(f, &frame_key(f, camera)), Some(camera));
        }
        for other in ["lmoe/bridge/framesx", "lmoe/bridge/act", "lmoe/bridge/frames/", "lmoe/bridge/frames/a.b"] {
            assert_eq!(camera_of_key(f, other), None, "{other}");
        }
        assert_eq!(camera_of_key(f, &format!("{f}/{}", "x".repeat(33))), None, "over 32 characters");
    }

    #[test]
    fn the_exchange_recovers_a_known_offset_and_round_trip() {
        // The server's clock is 5 s ahead; 300 us out, 100 us inside, 500 us back.
        let (t0, off) = (1_000_000_000u64, 5_000_000_000i64);
        let t1 = (t0 as i64 + 300_000 + off) as u64;
        let t2 = t1 + 100_000;
        let t3 = t0 + 300_000 + 100_000 + 500_000;
        let (o, rtt) = exchange(t0, t1, t2, t3);
        assert_eq!(rtt, 800_000);
        // Asymmetric legs bias the estimate by half their difference, within rtt / 2.
        assert_eq!(o, off - 100_000);
        assert!((o - off).unsigned_abs() <= rtt / 2);
        let x = Offset { offset_ns: o, uncertainty_ns: rtt / 2, samples: 1 };
        assert_eq!(x.to_local(x.to_server(t0)), t0);
        assert_eq!(x.to_server(0), 0, "an unset stamp stays unset");
    }
}
