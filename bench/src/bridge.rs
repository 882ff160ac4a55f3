//! `lmoe-bench bridge`: what two `lmoe bridge`s over loopback TCP cost, next to the local
//! iceoryx2 path and a plain TCP copy of the same bytes, in one run.
//!
//! - Frames: publish on the robot's host (a camera in namespace R) to visible in the
//!   server's namespace S (the `sink` child holds S's server ports), through the two
//!   bridges; against the same publish to visible within one namespace, and against the
//!   same bytes sent over one loopback TCP connection.
//! - Requests: a tiny server, a camera and a robot (`--requests N`), locally and through the
//!   bridges; the overhead is the robot's end-to-end latency minus the server's own time
//!   (received to sent), from the robot's ledger.
//!
//! - Frames cross raw and with each `--compress` codec (png, jpeg:90, jpeg:75, lz4); the content is
//!   the test fixture's 640x480 camera-like picture (gradients, blocks, sensor noise) scaled
//!   to each size, so the codecs see what a camera gives, not zeros. Bytes on the wire come
//!   from the robot-side bridge's own report.
//!
//! On one host the true clock offset is 0, so the bridged frame latencies include the
//! offset estimate's error (the bridges print it; microseconds here).

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use lmoe_client::{monotonic_ns, CameraPublisher, FrameGeometry, Peer};
use lmoe_schema::PixelFormat;
use serde::Serialize;

use crate::results::PctUs;
use crate::transport::{collect, parse_sizes, robot_run, spawn_sink, SinkMode};
use crate::util::{free_port, pct_us, spawn_lmoe, start_server, Kid};

#[derive(clap::Args, Clone)]
pub struct BridgeArgs {
    /// Frames per size and path.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Camera rate (frames per second).
    #[arg(long, default_value_t = 30.0)]
    pub rate: f64,
    #[arg(long, default_value = "640x480,1920x1080")]
    pub sizes: String,
    /// Codecs for the bridged frames (`lmoe bridge --compress`), besides raw.
    #[arg(long, default_value = "png,jpeg:90,jpeg:75,lz4")]
    pub codecs: String,
    /// Requests per path.
    #[arg(long, default_value_t = 300)]
    pub requests: u64,
    /// Also write the result as JSON here.
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BridgeFrameRow {
    pub width: u32,
    pub height: u32,
    pub iceoryx2: PctUs,
    pub tcp_copy: PctUs,
    /// Raw, then each codec.
    pub bridged: Vec<BridgedFrames>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BridgedFrames {
    pub codec: String,
    pub latency: PctUs,
    /// Bytes on the wire per frame over raw bytes (header included), from the bridge's report.
    pub wire_ratio: f64,
    pub frames_sent: u64,
    /// Mean time the robot-side bridge took to code one frame (µs), from its report.
    pub encode_us: u64,
    /// Frames the robot-side bridge replaced before it could send them (codec or link slower
    /// than the camera).
    pub replaced: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BridgeRrRow {
    pub path: String,
    pub overhead: PctUs,
    pub end_to_end: PctUs,
    pub not_ok: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BridgeResult {
    pub frames: Vec<BridgeFrameRow>,
    pub requests: Vec<BridgeRrRow>,
}

/// The two bridges of one link: (server side in `server_ns`, robot side in `robot_ns`,
/// coding frames with `codec`, its report going to `report`).
fn bridges(server_ns: &str, robot_ns: &str, codec: &str, report: &std::path::Path) -> Result<(Kid, Kid), String> {
    let port = free_port()?;
    let ep = format!("tcp/127.0.0.1:{port}");
    let key = format!("lmoe/bench/{port}");
    let s = spawn_lmoe(&["bridge", "--side", "server", "--namespace", server_ns, "--listen", &ep, "--key", &key])?;
    let out = std::fs::File::create(report).map_err(|e| format!("{}: {e}", report.display()))?;
    let args =
        ["bridge", "--side", "robot", "--namespace", robot_ns, "--connect", &ep, "--key", &key, "--compress", codec];
    let child = std::process::Command::new(lmoe_tools::child::lmoe_exe()?)
        .args(args)
        .env("RUST_LOG", "warn,zenoh=error")
        .stdout(out)
        .spawn()
        .map_err(|e| format!("starting lmoe bridge: {e}"))?;
    Ok((s, Kid::new("bridge", child)))
}

/// (frames sent, wire bytes, raw bytes, replaced) from the robot-side bridge's stop report:
/// `frames: N sent as CODEC, B bytes on the wire of R raw (P%), U us to code one (mean), M
/// replaced before sending, ...`.
fn frame_report(report: &std::path::Path) -> Result<(u64, u64, u64, u64, u64), String> {
    let text = std::fs::read_to_string(report).map_err(|e| format!("{}: {e}", report.display()))?;
    let line = text.lines().find(|l| l.contains("frames: ")).ok_or_else(|| format!("no frame report in: {text}"))?;
    let before = |pat: &str| -> Option<u64> { line.split(pat).next()?.split_whitespace().last()?.parse().ok() };
    let after = |pat: &str| -> Option<u64> { line.split_once(pat)?.1.split_whitespace().next()?.parse().ok() };
    let parts = (after("frames: "), before(" bytes on the wire"), after("on the wire of "), before(" us to code"));
    match (parts, before(" replaced")) {
        ((Some(sent), Some(bytes), Some(raw), Some(us)), Some(replaced)) => Ok((sent, bytes, raw, us, replaced)),
        _ => Err(format!("frame report not understood: {line}")),
    }
}

/// The fixture's camera-like picture, scaled to `w` x `h`, packed RGB.
fn content(w: u32, h: u32) -> Result<Vec<u8>, String> {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/fixtures/tiny/frame.png");
    let img = image::open(p).map_err(|e| format!("{p}: {e}"))?.into_rgb8();
    Ok(image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle).into_raw())
}

fn pace(start: Instant, i: usize, rate: f64) {
    let next = start + Duration::from_secs_f64(i as f64 / rate);
    if let Some(d) = next.checked_duration_since(Instant::now()) {
        std::thread::sleep(d);
    }
}

/// Publish `pixels` into `ns` at `rate` until `done`; after `max` frames, kill the sink
/// (`sink_pid`) so that a path that delivers too few frames fails rather than hangs.
fn publish_until(
    ns: &str,
    (w, h): (u32, u32),
    pixels: &[u8],
    rate: f64,
    (max, sink_pid): (usize, u32),
    done: &AtomicBool,
) -> Result<(), String> {
    let geom = FrameGeometry::packed(w, h, PixelFormat::Rgb8);
    let peer = Peer::new(ns, "bench-camera").map_err(|e| e.to_string())?;
    let end = Instant::now() + Duration::from_secs(30);
    let mut cam = loop {
        match CameraPublisher::new(&peer, geom.bytes()) {
            Ok(c) => break c,
            Err(_) if Instant::now() < end => std::thread::sleep(Duration::from_millis(100)),
            Err(e) => return Err(format!("camera in {ns}: {e}")),
        }
    };
    let start = Instant::now();
    for i in 0..max {
        if done.load(Ordering::SeqCst) {
            break;
        }
        pace(start, i, rate);
        cam.publish(geom, None, |buf| {
            for (d, s) in buf.iter_mut().zip(pixels) {
                d.write(*s);
            }
            buf[0].write(i as u8);
        })
        .map_err(|e| e.to_string())?;
    }
    if !done.load(Ordering::SeqCst) {
        // SAFETY: kill has no memory preconditions; the pid is our own child's.
        unsafe { libc::kill(sink_pid as i32, libc::SIGKILL) };
        return Err(format!("{max} frames published in {ns}, and the sink still waits"));
    }
    Ok(())
}

/// Frames from a camera in one namespace to the sink in another (or the same).
fn frames_via(
    sink_ns: &str,
    camera_ns: &str,
    (w, h): (u32, u32),
    pixels: &Arc<Vec<u8>>,
    a: &BridgeArgs,
) -> Result<Vec<u64>, String> {
    let bytes = (w * h * 3) as usize;
    let (kid, r) = spawn_sink(SinkMode::Iox, sink_ns, a.frames, bytes, lmoe_client::WaitMode::Sleep)?;
    let done = Arc::new(AtomicBool::new(false));
    let (d, ns, rate, px) = (done.clone(), camera_ns.to_string(), a.rate, pixels.clone());
    let limit = (a.frames * 10 + 60, kid.child.id());
    let publisher = std::thread::spawn(move || publish_until(&ns, (w, h), &px, rate, limit, &d));
    let out = collect(kid, r);
    done.store(true, Ordering::SeqCst);
    let published = publisher.join().map_err(|_| "publisher panicked")?;
    let out = out?;
    published?;
    Ok(out)
}

/// The same bytes over one loopback TCP connection (sender here, receiver a thread).
fn tcp_frames(bytes: usize, a: &BridgeArgs) -> Result<Vec<u64>, String> {
    let listener = TcpListener::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    let addr = listener.local_addr().map_err(|e| e.to_string())?;
    let n = a.frames;
    let rx = std::thread::spawn(move || -> Result<Vec<u64>, String> {
        let (mut c, _) = listener.accept().map_err(|e| e.to_string())?;
        c.set_nodelay(true).map_err(|e| e.to_string())?;
        let mut buf = vec![0u8; bytes + 8];
        let mut lat = Vec::with_capacity(n);
        for _ in 0..n {
            c.read_exact(&mut buf).map_err(|e| e.to_string())?;
            let sent = u64::from_le_bytes(buf[..8].try_into().expect("8 bytes"));
            lat.push(monotonic_ns().saturating_sub(sent));
        }
        Ok(lat)
    });
    let mut c = TcpStream::connect(addr).map_err(|e| e.to_string())?;
    c.set_nodelay(true).map_err(|e| e.to_string())?;
    let mut frame = vec![7u8; bytes + 8];
    let start = Instant::now();
    for i in 0..n {
        pace(start, i, a.rate);
        frame[8] = i as u8;
        frame[..8].copy_from_slice(&monotonic_ns().to_le_bytes());
        c.write_all(&frame).map_err(|e| e.to_string())?;
    }
    rx.join().map_err(|_| "tcp receiver panicked")?
}

/// A tiny-model robot run in `robot_ns` (a camera there too): its ledger's overhead and
/// end-to-end latency.
fn requests_via(robot_ns: &str, a: &BridgeArgs, path: &str) -> Result<BridgeRrRow, String> {
    let (stamps, not_ok) = robot_run(robot_ns, a.requests)?;
    let (mut over, mut e2e) = (vec![], vec![]);
    for s in stamps {
        let total = s[9].saturating_sub(s[2]);
        over.push(total.saturating_sub(s[8].saturating_sub(s[3])));
        e2e.push(total);
    }
    Ok(BridgeRrRow { path: path.into(), overhead: pct_us(&over).into(), end_to_end: pct_us(&e2e).into(), not_ok })
}

pub fn bridge(a: &BridgeArgs) -> Result<BridgeResult, String> {
    let pid = std::process::id();
    let mut frames = Vec::new();
    println!("frames, publish -> visible to the server, {} per path at {} Hz", a.frames, a.rate);
    let report = std::env::temp_dir().join(format!("lmoe-bench-bridge-{pid}.txt"));
    let codecs: Vec<String> = std::iter::once("raw".to_string())
        .chain(a.codecs.split(',').filter(|c| !c.is_empty()).map(String::from))
        .collect();
    println!(
        "{:<12} {:<40} {:>10} {:>10} {:>10} {:>8} {:>10} {:>9}",
        "frame", "path", "p50 µs", "p99 µs", "max µs", "wire", "code µs", "replaced"
    );
    for (w, h) in parse_sizes(&a.sizes)? {
        let pixels = Arc::new(content(w, h)?);
        let local_ns = format!("benchbrl{w}-{pid}");
        let iox = pct_us(&frames_via(&local_ns, &local_ns, (w, h), &pixels, a)?);
        let tcp = pct_us(&tcp_frames((w * h * 3) as usize, a)?);
        let size = format!("{w}x{h}x3");
        for (name, p) in [("iceoryx2, one namespace", iox), ("TCP copy, loopback", tcp)] {
            println!("{size:<12} {name:<40} {:>10.1} {:>10.1} {:>10.1}", p.p50, p.p99, p.max);
        }
        let mut bridged = Vec::new();
        for (i, codec) in codecs.iter().enumerate() {
            let (s_ns, r_ns) = (format!("benchbrs{w}-{i}-{pid}"), format!("benchbrr{w}-{i}-{pid}"));
            let (mut sb, mut rb) = bridges(&s_ns, &r_ns, codec, &report)?;
            let lat = frames_via(&s_ns, &r_ns, (w, h), &pixels, a);
            rb.stop(Duration::from_secs(5));
            sb.stop(Duration::from_secs(5));
            let p = pct_us(&lat?);
            let (sent, bytes, raw, encode_us, replaced) = frame_report(&report)?;
            let ratio = bytes as f64 / raw.max(1) as f64;
            let name = format!("two bridges (Zenoh, loopback TCP), {codec}");
            println!(
                "{size:<12} {name:<40} {:>10.1} {:>10.1} {:>10.1} {:>7.1}% {:>10} {:>9}",
                p.p50,
                p.p99,
                p.max,
                100.0 * ratio,
                encode_us,
                replaced
            );
            bridged.push(BridgedFrames {
                codec: codec.clone(),
                latency: p.into(),
                wire_ratio: ratio,
                frames_sent: sent,
                encode_us,
                replaced,
            });
        }
        let raw = &bridged[0].latency;
        println!(
            "{:<12} bridged raw / TCP copy: p50 {:.1}x, p99 {:.1}x; bridged raw / iceoryx2: p50 {:.1}x",
            "",
            raw.p50_us / tcp.p50.max(1e-3),
            raw.p99_us / tcp.p99.max(1e-3),
            raw.p50_us / iox.p50.max(1e-3)
        );
        frames.push(BridgeFrameRow { width: w, height: h, iceoryx2: iox.into(), tcp_copy: tcp.into(), bridged });
    }
    let _ = std::fs::remove_file(&report);

    let mut requests = Vec::new();
    let local = format!("benchbrq-{pid}");
    let mut server = start_server(&local, "tiny", &[])?;
    requests.push(requests_via(&local, a, "local iceoryx2")?);
    server.stop(Duration::from_secs(5));
    let (s_ns, r_ns) = (format!("benchbrqs-{pid}"), format!("benchbrqr-{pid}"));
    let mut server = start_server(&s_ns, "tiny", &[])?;
    let (mut sb, mut rb) =
        bridges(&s_ns, &r_ns, "raw", &std::env::temp_dir().join(format!("lmoe-bench-rr-{pid}.txt")))?;
    // The link is up once a status request crosses it.
    let peer = Peer::new(&r_ns, "bench-bridge").map_err(|e| e.to_string())?;
    let ctl = lmoe_client::ControlClient::new(&peer).map_err(|e| e.to_string())?;
    let end = Instant::now() + Duration::from_secs(60);
    while ctl.status(Duration::from_secs(2)).is_err() {
        if Instant::now() > end {
            return Err("the bridged link did not come up in 60 s".into());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let bridged = requests_via(&r_ns, a, "two bridges");
    rb.stop(Duration::from_secs(5));
    sb.stop(Duration::from_secs(5));
    server.stop(Duration::from_secs(5));
    requests.push(bridged?);
    println!("\nrequest-response, tiny model, {} requests per path: overhead = end to end - server time", a.requests);
    println!(
        "{:<18} {:>14} {:>14} {:>14} {:>14} {:>7}",
        "path", "overhead p50", "overhead p99", "e2e p50", "e2e p99", "not ok"
    );
    for r in &requests {
        println!(
            "{:<18} {:>11.1} µs {:>11.1} µs {:>11.1} µs {:>11.1} µs {:>7}",
            r.path, r.overhead.p50_us, r.overhead.p99_us, r.end_to_end.p50_us, r.end_to_end.p99_us, r.not_ok
        );
    }
    let res = BridgeResult { frames, requests };
    if let Some(p) = &a.json {
        let j = serde_json::to_string_pretty(&res).map_err(|e| e.to_string())?;
        std::fs::write(p, j + "\n").map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(res)
}
