//! Transport benchmarks: frame delivery over iceoryx2 against a Unix-socket copy and a
//! memcpy of the same bytes; request-response overhead from the robot's ledger; the
//! server's CPU use while idle. Each figure is measured against its baseline in one run.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lmoe_client::server::ServerPorts;
use lmoe_client::wait::Step;
use lmoe_client::{monotonic_ns, CameraPublisher, FrameGeometry, Peer, WaitMode};
use lmoe_schema::PixelFormat;

use crate::results::{FrameRow, Idle, LedgerLine, RrRow, WakePath};
use crate::util::{cpu_seconds, pct_us, spawn_lmoe, start_server, Kid};

#[derive(clap::Args, Clone)]
pub struct TransportArgs {
    /// Frames per size and transport.
    #[arg(long, default_value_t = 1000)]
    pub frames: usize,
    /// Publish rate (frames per second).
    #[arg(long, default_value_t = 250.0)]
    pub rate: f64,
    /// Frame sizes WIDTHxHEIGHT (3 bytes per pixel).
    #[arg(long, default_value = "640x480,1920x1080")]
    pub sizes: String,
}

/// What the sink receives on.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum SinkMode {
    /// The server's own iceoryx2 frame port.
    Iox,
    /// A Unix-domain socket (the copy baseline).
    Uds,
}

impl SinkMode {
    fn name(self) -> &'static str {
        match self {
            Self::Iox => "iox",
            Self::Uds => "uds",
        }
    }
}

/// The receiving side, run as a child process of the benchmark (`lmoe-bench sink`).
#[derive(clap::Args)]
pub struct SinkArgs {
    /// iox (target: a namespace) or uds (target: a socket path).
    #[arg(long, value_enum)]
    pub mode: SinkMode,
    #[arg(long)]
    pub target: String,
    #[arg(long)]
    pub count: usize,
    #[arg(long)]
    pub bytes: usize,
    /// How to wait for the next frame: sleep until woken, spin on the port, or hybrid
    /// (sleep until a frame is due by the last gap, spin the budget around it).
    #[arg(long, default_value = "sleep")]
    pub wait: WaitMode,
}

pub(crate) fn parse_sizes(s: &str) -> Result<Vec<(u32, u32)>, String> {
    s.split(',')
        .map(|p| {
            let (w, h) = p.split_once('x').ok_or(format!("size '{p}': expected WxH"))?;
            Ok((w.parse().map_err(|_| format!("width '{w}'"))?, h.parse().map_err(|_| format!("height '{h}'"))?))
        })
        .collect()
}

/// Child: receive `count` frames and print their latencies (ns) as one JSON array.
pub fn sink(a: SinkArgs) -> Result<(), String> {
    let mut lat = Vec::with_capacity(a.count);
    let mut sum = 0u64;
    match a.mode {
        SinkMode::Iox => {
            // The server's own ports: what "server-visible" means.
            let peer = Peer::new(&a.target, "bench-sink").map_err(|e| e.to_string())?;
            let (mut ports, listener) = ServerPorts::open(peer, &[]).map_err(|e| e.to_string())?;
            println!("ready");
            std::io::stdout().flush().map_err(|e| e.to_string())?;
            // The last frame's arrival and the gap before it: when the next is due.
            let (mut last, mut gap): (Option<Instant>, Option<Duration>) = (None, None);
            while lat.len() < a.count {
                let now = Instant::now();
                match a.wait.step(now, last.zip(gap).map(|(t, g)| t + g)) {
                    Step::Spin => lmoe_client::wait::spin_pause(),
                    Step::Sleep(d) => {
                        // As the robot's client waits: on the listener's descriptor, to the
                        // microsecond, then drain its events.
                        let d = d.unwrap_or(Duration::from_secs(5)).min(Duration::from_secs(5));
                        lmoe_client::wait::wait_listener(&listener, d).map_err(|e| format!("waiting: {e}"))?;
                        listener.try_wait(|_| {}).map_err(|e| format!("{e:?}"))?;
                    }
                }
                let n = ports.drain_frames(monotonic_ns()).received;
                if n == 0 {
                    continue;
                }
                let now = Instant::now();
                gap = last.map(|t| now - t);
                last = Some(now);
                if let Some(s) = ports.latest_frame("") {
                    let p = s.payload();
                    // Visible: the header and pixels are readable in place.
                    sum = sum.wrapping_add(p[0] as u64 + p[p.len() - 1] as u64);
                    lat.push(monotonic_ns().saturating_sub(s.user_header().publish_ns));
                }
            }
        }
        SinkMode::Uds => {
            let listener = UnixListener::bind(&a.target).map_err(|e| format!("bind {}: {e}", a.target))?;
            println!("ready");
            std::io::stdout().flush().map_err(|e| e.to_string())?;
            let (mut conn, _) = listener.accept().map_err(|e| e.to_string())?;
            conn.set_nonblocking(a.wait == WaitMode::Spin).map_err(|e| e.to_string())?;
            let mut buf = vec![0u8; a.bytes + 8];
            while lat.len() < a.count {
                let mut got = 0;
                while got < buf.len() {
                    match conn.read(&mut buf[got..]) {
                        Ok(0) => return Err("socket closed".into()),
                        Ok(n) => got += n,
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
                        Err(e) => return Err(format!("read: {e}")),
                    }
                }
                let t = monotonic_ns();
                let sent = u64::from_le_bytes(buf[..8].try_into().expect("8 bytes"));
                sum = sum.wrapping_add(buf[8] as u64 + buf[buf.len() - 1] as u64);
                lat.push(t.saturating_sub(sent));
            }
        }
    }
    std::hint::black_box(sum);
    println!("{}", serde_json::to_string(&lat).map_err(|e| e.to_string())?);
    Ok(())
}

pub(crate) fn spawn_sink(
    mode: SinkMode,
    target: &str,
    count: usize,
    bytes: usize,
    wait: WaitMode,
) -> Result<(Kid, BufReader<std::process::ChildStdout>), String> {
    let me = std::env::current_exe().map_err(|e| e.to_string())?;
    let mut cmd = Command::new(me);
    cmd.args([
        "sink",
        "--mode",
        mode.name(),
        "--target",
        target,
        "--count",
        &count.to_string(),
        "--bytes",
        &bytes.to_string(),
        "--wait",
        &wait.to_string(),
    ]);
    let mut child = cmd.stdout(Stdio::piped()).spawn().map_err(|e| format!("spawning the sink: {e}"))?;
    let out = child.stdout.take().ok_or("sink stdout")?;
    let mut r = BufReader::new(out);
    let mut line = String::new();
    r.read_line(&mut line).map_err(|e| e.to_string())?;
    if !line.contains("ready") {
        return Err(format!("sink did not start: {line}"));
    }
    Ok((Kid::new("sink", child), r))
}

pub(crate) fn collect(kid: Kid, r: BufReader<std::process::ChildStdout>) -> Result<Vec<u64>, String> {
    collect_with_cpu(kid, r).map(|(lat, _)| lat)
}

/// The sink's latencies and the CPU seconds it used, all its life.
pub(crate) fn collect_with_cpu(
    mut kid: Kid,
    mut r: BufReader<std::process::ChildStdout>,
) -> Result<(Vec<u64>, f64), String> {
    let mut line = String::new();
    r.read_line(&mut line).map_err(|e| e.to_string())?;
    let cpu = crate::util::reap_cpu_seconds(&mut kid.child)?;
    let lat = serde_json::from_str(&line).map_err(|e| format!("sink output: {e}: {line}"))?;
    Ok((lat, cpu))
}

fn pace(start: Instant, i: usize, rate: f64) {
    let next = start + Duration::from_secs_f64(i as f64 / rate);
    if let Some(d) = next.checked_duration_since(Instant::now()) {
        std::thread::sleep(d);
    }
}

/// Publish -> server-visible over iceoryx2, for one frame size; the sink's CPU seconds.
pub(crate) fn iox_frames(w: u32, h: u32, a: &TransportArgs, wait: WaitMode) -> Result<(Vec<u64>, f64), String> {
    let ns = format!("bench{}x{}-{}-{}", w, h, wait.name(), std::process::id());
    let geom = FrameGeometry::packed(w, h, PixelFormat::Rgb8);
    let (kid, r) = spawn_sink(SinkMode::Iox, &ns, a.frames, geom.bytes(), wait)?;
    let peer = Peer::new(&ns, "bench-camera").map_err(|e| e.to_string())?;
    let mut cam = CameraPublisher::new(&peer, geom.bytes()).map_err(|e| e.to_string())?;
    std::thread::sleep(Duration::from_millis(200));
    let start = Instant::now();
    // A few extra frames: the sink may start counting after the first.
    for i in 0..a.frames + 20 {
        pace(start, i, a.rate);
        cam.publish(geom, None, |buf| {
            buf[0].write(i as u8);
        })
        .map_err(|e| e.to_string())?;
    }
    collect_with_cpu(kid, r)
}

/// The same bytes copied through a Unix-domain stream socket.
fn uds_frames(bytes: usize, a: &TransportArgs, wait: WaitMode) -> Result<Vec<u64>, String> {
    let path = std::env::temp_dir().join(format!("lmoe-bench-{}-{bytes}-{}.sock", std::process::id(), wait.name()));
    let _ = std::fs::remove_file(&path);
    let p = path.to_string_lossy().to_string();
    let (kid, r) = spawn_sink(SinkMode::Uds, &p, a.frames, bytes, wait)?;
    let mut conn = UnixStream::connect(&path).map_err(|e| format!("connect: {e}"))?;
    let mut frame = vec![7u8; bytes + 8];
    let start = Instant::now();
    for i in 0..a.frames {
        pace(start, i, a.rate);
        frame[8] = i as u8;
        frame[..8].copy_from_slice(&monotonic_ns().to_le_bytes());
        conn.write_all(&frame).map_err(|e| format!("write: {e}"))?;
    }
    let out = collect(kid, r);
    let _ = std::fs::remove_file(&path);
    out
}

/// A plain memcpy of the same bytes, in process, between two warm buffers.
fn memcpy_frames(bytes: usize, n: usize) -> Vec<u64> {
    let src = vec![3u8; bytes];
    let mut dst = vec![0u8; bytes];
    (0..n)
        .map(|i| {
            let t = Instant::now();
            dst.copy_from_slice(std::hint::black_box(&src));
            std::hint::black_box(&mut dst)[i % bytes] ^= 1;
            t.elapsed().as_nanos() as u64
        })
        .collect()
}

pub fn frames(a: &TransportArgs) -> Result<Vec<FrameRow>, String> {
    let mut out = Vec::new();
    println!("frame transport, publish -> visible to the server ({} frames at {} Hz each)", a.frames, a.rate);
    println!("receiver woken by an event (as the server is), or spinning on the port (transport alone)");
    println!("{:<12} {:<22} {:>10} {:>10} {:>10}", "frame", "path", "p50 µs", "p99 µs", "max µs");
    for (w, h) in parse_sizes(&a.sizes)? {
        let bytes = (w * h * 3) as usize;
        let mut paths = Vec::with_capacity(2);
        for spin in [false, true] {
            let wake = if spin { "spin" } else { "event" };
            let wait = if spin { WaitMode::Spin } else { WaitMode::Sleep };
            let iox = pct_us(&iox_frames(w, h, a, wait)?.0);
            let uds = pct_us(&uds_frames(bytes, a, wait)?);
            for (name, p) in [("iceoryx2", iox), ("unix socket copy", uds)] {
                println!(
                    "{:<12} {:<22} {:>10.1} {:>10.1} {:>10.1}",
                    format!("{w}x{h}x3"),
                    format!("{name}, {wake}"),
                    p.p50,
                    p.p99,
                    p.max
                );
            }
            println!(
                "{:<12} socket / iceoryx2 ({wake}): p50 {:.1}x, p99 {:.1}x",
                "",
                uds.p50 / iox.p50.max(1e-3),
                uds.p99 / iox.p99.max(1e-3)
            );
            paths.push(WakePath {
                iceoryx2: iox.into(),
                unix_socket: uds.into(),
                socket_over_iceoryx2_p50: uds.p50 / iox.p50.max(1e-3),
                socket_over_iceoryx2_p99: uds.p99 / iox.p99.max(1e-3),
            });
        }
        let mem = pct_us(&memcpy_frames(bytes, a.frames));
        println!(
            "{:<12} {:<22} {:>10.1} {:>10.1} {:>10.1}",
            format!("{w}x{h}x3"),
            "memcpy (in process)",
            mem.p50,
            mem.p99,
            mem.max
        );
        let (spin, event) = (paths.pop().ok_or("spin path")?, paths.pop().ok_or("event path")?);
        out.push(FrameRow { width: w, height: h, bytes, event, spin, memcpy: mem.into() });
    }
    Ok(out)
}

#[derive(clap::Args, Clone)]
pub struct RrArgs {
    /// Requests in the run.
    #[arg(long, default_value_t = 300)]
    pub requests: u64,
}

/// A camera and a robot (`--requests N`) in `ns`, whose server is already up: the stamps of
/// the robot's OK chunks (`LedgerLine::stamps_ns`) and how many were not OK.
pub(crate) fn robot_run(ns: &str, requests: u64) -> Result<(Vec<[u64; 10]>, u64), String> {
    robot_run_with(ns, requests, 30.0, &[]).map(|r| (r.ok, r.not_ok))
}

/// What one robot run gave.
pub(crate) struct RobotRun {
    pub ok: Vec<[u64; 10]>,
    pub not_ok: u64,
    /// The robot's CPU seconds and its wall time.
    pub cpu_s: f64,
    pub wall_s: f64,
}

/// As [`robot_run`], with the camera at `fps` and more robot flags (`--wait`, `--pin-cpu`).
pub(crate) fn robot_run_with(ns: &str, requests: u64, fps: f64, robot_args: &[&str]) -> Result<RobotRun, String> {
    let mut camera = spawn_lmoe(&["camera", "--namespace", ns, "--fps", &fps.to_string()])?;
    std::thread::sleep(Duration::from_millis(500));
    let ledger = std::env::temp_dir().join(format!("lmoe-bench-{ns}.jsonl").replace('/', "_"));
    let t0 = Instant::now();
    let mut robot = Command::new(crate::util::lmoe_exe()?)
        .args(["robot", "--namespace", ns, "--requests", &requests.to_string(), "--ledger"])
        .arg(&ledger)
        .args(robot_args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .map_err(|e| format!("robot: {e}"))?;
    let cpu_s = crate::util::reap_cpu_seconds(&mut robot);
    let wall_s = t0.elapsed().as_secs_f64();
    let st = robot.wait().map_err(|e| format!("robot: {e}"));
    camera.stop(Duration::from_secs(5));
    let (cpu_s, st) = (cpu_s?, st?);
    if !st.success() {
        return Err(format!("the robot in {ns} failed"));
    }
    let text = std::fs::read_to_string(&ledger).map_err(|e| format!("ledger: {e}"))?;
    let _ = std::fs::remove_file(&ledger);
    let (mut ok, mut not_ok) = (Vec::new(), 0);
    for l in text.lines() {
        let v = LedgerLine::parse(l)?;
        if v.is_ok() {
            ok.push(v.stamps_ns);
        } else {
            not_ok += 1;
        }
    }
    Ok(RobotRun { ok, not_ok, cpu_s, wall_s })
}

/// The transport parts of OK chunks' ledger stamps (ns): request transport (sent to
/// received), fill and send (denoised to sent), response transport (sent to the robot's
/// receive), and their sum, the overhead without model compute.
pub(crate) struct Overhead {
    pub req: Vec<u64>,
    pub fill: Vec<u64>,
    pub resp: Vec<u64>,
    pub total: Vec<u64>,
}

impl Overhead {
    pub(crate) fn of(stamps: &[[u64; 10]]) -> Self {
        let mut o = Overhead { req: vec![], fill: vec![], resp: vec![], total: vec![] };
        for s in stamps {
            let (a1, a2, a3) = (s[3] - s[2], s[8] - s[7], s[9] - s[8]);
            o.req.push(a1);
            o.fill.push(a2);
            o.resp.push(a3);
            o.total.push(a1 + a2 + a3);
        }
        o
    }
}

/// Request-response overhead without model compute, from a tiny-model robot run's ledger.
pub fn rr(a: &RrArgs) -> Result<Vec<RrRow>, String> {
    let ns = format!("benchrr{}", std::process::id());
    let mut server = start_server(&ns, "tiny", &[])?;
    let run = robot_run(&ns, a.requests);
    server.stop(Duration::from_secs(5));
    let (stamps, not_ok) = run?;
    let Overhead { req, fill, resp, total } = Overhead::of(&stamps);
    let e2e: Vec<u64> = stamps.iter().map(|s| s[9] - s[2]).collect();
    let rows = [
        ("request transport", pct_us(&req)),
        ("fill + send response", pct_us(&fill)),
        ("response transport", pct_us(&resp)),
        ("overhead (sum)", pct_us(&total)),
        ("end to end (tiny model)", pct_us(&e2e)),
    ];
    println!("request-response overhead without model compute, {} requests ({not_ok} not ok)", a.requests);
    println!("{:<26} {:>10} {:>10} {:>10}", "stage", "p50 µs", "p99 µs", "max µs");
    for (n, p) in &rows {
        println!("{:<26} {:>10.1} {:>10.1} {:>10.1}", n, p.p50, p.p99, p.max);
    }
    Ok(rows.iter().map(|(n, p)| RrRow { stage: n.to_string(), pct: (*p).into() }).collect())
}

#[derive(clap::Args, Clone)]
pub struct IdleArgs {
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
}

/// CPU used by an idle server (no camera, no robot) over a window.
pub fn idle(a: &IdleArgs) -> Result<Idle, String> {
    let ns = format!("benchidle{}", std::process::id());
    let mut server = start_server(&ns, "tiny", &[])?;
    std::thread::sleep(Duration::from_millis(500));
    let pid = server.child.id();
    let c0 = cpu_seconds(pid)?;
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(a.seconds));
    let c1 = cpu_seconds(pid)?;
    let wall = t0.elapsed().as_secs_f64();
    server.stop(Duration::from_secs(5));
    let pct = 100.0 * (c1 - c0) / wall;
    println!("idle server: {:.3} s of CPU in {wall:.1} s = {pct:.2}% of one core", c1 - c0);
    Ok(Idle { seconds: wall, cpu_seconds: c1 - c0, percent_of_core: pct })
}
