//! `lmoe chaos`: a hostile peer for fuzzing a running server. It takes random actions from
//! the whole repertoire of a same-user peer (connect, send valid and garbage requests,
//! flood and drop, keep responses unread, disconnect, die mid-request in a killed child,
//! publish lying frames, send garbage control requests, wake the server with any event id)
//! for a bounded time, using only the wire contract. The server must survive all of it;
//! `tests/tests/peers.rs` and `lmoe-bench chaos` check that it does and still serves.

use std::collections::BTreeMap;
use std::mem::MaybeUninit;
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::Args;
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::prelude::*;
use lmoe_client::{monotonic_ns, CameraPublisher, FrameGeometry, Peer};
use lmoe_schema::services::WAKE_MAX_EVENT_ID;
use lmoe_schema::{ActRequest, ActionChunk, ControlOp, ControlRequest, ControlResponse, FrameHeader, PixelFormat, Pod};

#[derive(Args, Debug, Clone)]
pub struct Chaos {
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    /// Stop after this long.
    #[arg(long, default_value = "20s", value_parser = crate::args::duration)]
    pub duration: Duration,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Run as a child that a parent kills at a random moment (no children of its own).
    #[arg(long, hide = true)]
    pub child: bool,
    /// Proprioception length of valid requests (the live checkpoint's proprio_dim).
    #[arg(long, default_value_t = 7)]
    pub dof: usize,
}

/// splitmix64: small, seeded, good enough to pick actions.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
    fn chance(&mut self, num: u64, den: u64) -> bool {
        self.below(den) < num
    }
    fn fill(&mut self, bytes: &mut [u8]) {
        for b in bytes {
            *b = self.next() as u8;
        }
    }
}

type ActClient = Client<ipc::Service, ActRequest, (), ActionChunk, ()>;
type ActPending = PendingResponse<ipc::Service, ActRequest, (), ActionChunk, ()>;
type CtlClient = Client<ipc::Service, ControlRequest, (), ControlResponse, ()>;

const FRAME_W: u32 = 320;
const FRAME_H: u32 = 240;

struct Peers<'p> {
    peer: &'p Peer,
    rng: Rng,
    dof: usize,
    clients: Vec<(ActClient, Vec<ActPending>)>,
    control: Option<CtlClient>,
    camera: Option<CameraPublisher>,
    children: Vec<(Child, Instant)>,
    counts: BTreeMap<&'static str, u64>,
}

impl Peers<'_> {
    fn count(&mut self, what: &'static str) {
        *self.counts.entry(what).or_default() += 1;
    }

    fn valid_request(&mut self) -> ActRequest {
        let mut r = ActRequest::zeroed();
        r.request_id = self.rng.next();
        let proprio: Vec<f32> = (0..self.dof).map(|i| (i as f32 * 0.1).sin()).collect();
        let _ = r.set_instruction("pick up the red block");
        let _ = r.set_proprio(&proprio);
        r.set_noise_seed(Some(self.rng.next()));
        r.sent_ns = monotonic_ns();
        r
    }

    fn garbage_request(&mut self) -> ActRequest {
        let mut r = ActRequest::zeroed();
        // SAFETY: ActRequest is Pod (every bit pattern is a valid value).
        let bytes = unsafe {
            std::slice::from_raw_parts_mut((&mut r as *mut ActRequest).cast::<u8>(), size_of::<ActRequest>())
        };
        self.rng.fill(bytes);
        if self.rng.chance(1, 2) {
            r.protocol = lmoe_schema::PROTOCOL_VERSION;
        }
        r
    }

    fn wake(&mut self) {
        if let Ok(s) = self.peer.server_wake() {
            if let Ok(n) = s.notifier_builder().create() {
                let id = self.rng.below(WAKE_MAX_EVENT_ID as u64 + 3) as usize;
                let _ = n.notify_with_custom_event_id(EventId::new(id));
            }
        }
    }

    fn send(&mut self, valid: bool, keep: bool) {
        if self.clients.is_empty() {
            return self.connect();
        }
        let req = if valid { self.valid_request() } else { self.garbage_request() };
        let i = self.rng.below(self.clients.len() as u64) as usize;
        match self.clients[i].0.send_copy(req) {
            Ok(p) if keep => {
                let pend = &mut self.clients[i].1;
                if pend.len() >= lmoe_schema::services::ACT_MAX_ACTIVE_PER_CLIENT {
                    pend.remove(0);
                }
                pend.push(p);
            }
            Ok(_) => {}
            Err(_) => self.count("send refused by iceoryx2"),
        }
        self.wake();
    }

    fn connect(&mut self) {
        if self.clients.len() >= 6 {
            return;
        }
        match self.peer.act().and_then(|s| {
            s.client_builder()
                .create()
                .map_err(|e| lmoe_client::ClientError::Ipc { op: "act client".into(), detail: format!("{e:?}") })
        }) {
            Ok(c) => self.clients.push((c, Vec::new())),
            Err(_) => self.count("connect failed"),
        }
    }

    fn read_responses(&mut self) {
        for (_, pend) in &mut self.clients {
            pend.retain(|p| !matches!(p.receive(), Ok(Some(_))));
        }
    }

    fn publish_frame(&mut self, honest: bool) {
        if self.camera.is_none() {
            match CameraPublisher::new(self.peer, (FRAME_W * FRAME_H * 3) as usize) {
                Ok(c) => self.camera = Some(c),
                Err(_) => return self.count("camera open failed"),
            }
        }
        let g = FrameGeometry::packed(FRAME_W, FRAME_H, PixelFormat::Rgb8);
        let max = g.bytes();
        let seed = self.rng.next();
        let Some(cam) = self.camera.as_mut() else { return };
        if honest {
            let _ = cam.publish(g, None, |buf| {
                for (i, b) in buf.iter_mut().enumerate() {
                    *b = MaybeUninit::new((i as u64 ^ seed) as u8);
                }
            });
            return;
        }
        let mut h = FrameHeader::zeroed();
        let mut rng = Rng(seed);
        h.protocol = if rng.chance(3, 4) { lmoe_schema::PROTOCOL_VERSION } else { rng.next() as u32 };
        h.format = rng.below(4) as u32;
        h.sequence = rng.next();
        let now = monotonic_ns();
        h.capture_ns = match rng.below(4) {
            0 => now + rng.below(3_600_000_000_000),
            1 => 0,
            2 => u64::MAX,
            _ => now,
        };
        h.publish_ns = if rng.chance(1, 2) { now } else { rng.next() };
        h.width = [0, 1, FRAME_W, FRAME_W * 2, u32::MAX][rng.below(5) as usize];
        h.height = [0, 1, FRAME_H, FRAME_H * 2, u32::MAX][rng.below(5) as usize];
        h.stride = [0, h.width.wrapping_mul(3), u32::MAX][rng.below(3) as usize];
        let len = rng.below(max as u64 + 1) as usize;
        let payload = vec![seed as u8; len];
        let _ = cam.publish_with_header(h, &payload);
    }

    fn control(&mut self) {
        if self.control.is_none() {
            match self.peer.control().and_then(|s| {
                s.client_builder().create().map_err(|e| lmoe_client::ClientError::Ipc {
                    op: "control client".into(),
                    detail: format!("{e:?}"),
                })
            }) {
                Ok(c) => self.control = Some(c),
                Err(_) => return self.count("control open failed"),
            }
        }
        let req = match self.rng.below(4) {
            0 => ControlRequest::new(ControlOp::Status, self.rng.next(), "").ok(),
            1 => {
                let paths = ["/dev/zero", "/", "/nonexistent/x.safetensors", "/proc/self/mem", ""];
                let p = paths[self.rng.below(paths.len() as u64) as usize];
                ControlRequest::new(ControlOp::Swap, self.rng.next(), p).ok()
            }
            _ => {
                let mut r = <ControlRequest as Pod>::zeroed();
                // SAFETY: ControlRequest is Pod (every bit pattern is a valid value).
                let bytes = unsafe {
                    std::slice::from_raw_parts_mut(
                        (&mut r as *mut ControlRequest).cast::<u8>(),
                        size_of::<ControlRequest>(),
                    )
                };
                self.rng.fill(bytes);
                Some(r)
            }
        };
        let (Some(c), Some(req)) = (&self.control, req) else { return };
        // Responses are never read: the pending response is dropped at once.
        let _ = c.send_copy(req);
        self.wake();
    }

    fn spawn_child(&mut self, ns: &str) {
        self.children.retain_mut(|(c, _)| matches!(c.try_wait(), Ok(None)));
        if self.children.len() >= 2 {
            return;
        }
        let Ok(exe) = std::env::current_exe() else { return };
        let seed = self.rng.next().to_string();
        let child = Command::new(exe)
            .args(["chaos", "--child", "--namespace", ns, "--duration", "10s", "--seed", &seed])
            .args(["--dof", &self.dof.to_string()])
            .env("RUST_LOG", "error")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn();
        if let Ok(c) = child {
            let kill_at = Instant::now() + Duration::from_millis(50 + self.rng.below(600));
            self.children.push((c, kill_at));
        }
    }

    fn kill_due_children(&mut self) {
        let now = Instant::now();
        for (c, at) in &mut self.children {
            if now >= *at {
                let _ = c.kill();
                let _ = c.wait();
                *self.counts.entry("child killed").or_default() += 1;
            }
        }
        self.children.retain(|(_, at)| now < *at);
    }
}

pub fn run(a: Chaos, stop: Arc<AtomicBool>) -> Result<()> {
    let role = if a.child { "chaos-child" } else { "chaos" };
    let peer = Peer::new(&a.ns.namespace, role)?;
    let mut p = Peers {
        peer: &peer,
        rng: Rng(a.seed),
        dof: a.dof,
        clients: Vec::new(),
        control: None,
        camera: None,
        children: Vec::new(),
        counts: BTreeMap::new(),
    };
    let end = Instant::now() + a.duration;
    while Instant::now() < end && !stop.load(Ordering::SeqCst) {
        let action = p.rng.below(if a.child { 11 } else { 12 });
        let name = match action {
            0 => {
                p.connect();
                "connect"
            }
            1 => {
                if !p.clients.is_empty() {
                    let i = p.rng.below(p.clients.len() as u64) as usize;
                    p.clients.swap_remove(i);
                }
                "disconnect"
            }
            2 => {
                let keep = p.rng.chance(1, 2);
                p.send(true, keep);
                "send valid"
            }
            3 => {
                let keep = p.rng.chance(1, 2);
                p.send(false, keep);
                "send garbage"
            }
            4 => {
                for _ in 0..50 {
                    p.send(true, false);
                }
                "flood and drop"
            }
            5 => {
                p.read_responses();
                "read responses"
            }
            6 => {
                p.publish_frame(false);
                "publish lying frame"
            }
            7 => {
                p.publish_frame(true);
                "publish honest frame"
            }
            8 => {
                p.camera = None;
                "drop camera"
            }
            9 => {
                p.control();
                "control garbage"
            }
            10 => {
                p.wake();
                "wake"
            }
            _ => {
                p.spawn_child(&a.ns.namespace);
                "spawn child to kill"
            }
        };
        p.count(name);
        p.kill_due_children();
        std::thread::sleep(Duration::from_micros(p.rng.below(3000)));
    }
    for (c, _) in &mut p.children {
        let _ = c.kill();
        let _ = c.wait();
    }
    if !a.child {
        println!("{}", serde_json::to_string(&p.counts)?);
    }
    Ok(())
}
