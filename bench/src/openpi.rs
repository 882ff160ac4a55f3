//! `lmoe-bench openpi`: what openpi's WebSocket protocol costs a robot, through `lmoe bridge
//! --side openpi`, next to lmoe's own shared-memory path and to a Python `websockets` server
//! with openpi-client's msgpack codec serving a constant policy (the shape of openpi's own
//! server), in one run.
//!
//! Overhead = end to end minus the server's own time, per request:
//! - shared memory: a Rust client here publishes the frame and asks for its chunk (end to
//!   end from before the publish to the chunk's receipt); the server's time is its
//!   `server_received` to `response_sent` stamps;
//! - the gateway: openpi-client's `WebsocketClientPolicy.infer` in Python (end to end around
//!   `infer`, so packing and unpacking are in it), the same stamps from the response;
//! - the Python server: the same client; its own time is its `server_timing.infer_ms` (a
//!   constant policy: microseconds);
//! - the Python server again, its constant policy sleeping as long as lmoe's server took (the
//!   median of the gateway path's server time, same run): on these hosts a process that
//!   waits 10 ms between requests runs its next few hundred microseconds slower (cold
//!   caches, a descheduled vCPU), which the client pays on any server that computes.
//!
//! The gateway runs twice, with `--wait sleep` (its default) and `--wait hybrid` (it spins
//! around the chunk's predicted arrival instead of paying two OS wake-ups), same run.
//!
//! The policy server is the tiny model, so the figures are transport, not compute. The
//! gateway paths also report their legs (p50 of each, from the response's stamps).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lmoe_client::Peer;
use serde::Serialize;

use crate::results::PctUs;
use crate::transport::parse_sizes;
use crate::util::{free_port, host_label, pct_us, spawn_lmoe, start_server, FrameAsker, Kid};

#[derive(clap::Args, Clone)]
pub struct OpenpiArgs {
    /// Requests per size and path (after 10 of warm-up).
    #[arg(long, default_value_t = 300)]
    pub requests: usize,
    #[arg(long, default_value = "224x224,640x480")]
    pub sizes: String,
    /// Python with openpi-client and websockets.
    #[arg(long, env = "LMOE_PYTHON", default_value = "python3")]
    pub python: String,
    /// Also write the result as JSON here.
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct PathRow {
    pub path: String,
    pub overhead: PctUs,
    pub end_to_end: PctUs,
    pub server: PctUs,
}

#[derive(Debug, Clone, Serialize)]
pub struct SizeRow {
    pub width: u32,
    pub height: u32,
    pub paths: Vec<PathRow>,
    /// The gateway's overhead over the Python server's (constant policy), p50 and p99.
    pub gateway_over_python_p50: f64,
    pub gateway_over_python_p99: f64,
    /// The same against the Python server whose policy sleeps `matched_delay_ms`.
    pub gateway_over_python_matched_p50: f64,
    pub gateway_over_python_matched_p99: f64,
    pub matched_delay_ms: f64,
    /// The `--wait hybrid` gateway's overhead over the Python server's with the matched sleep.
    pub hybrid_over_python_matched_p50: f64,
    pub hybrid_over_python_matched_p99: f64,
    /// p50 of the `--wait hybrid` gateway's legs (µs), as below.
    pub hybrid_legs_p50_us: Vec<(String, f64)>,
    /// p50 of the gateway path's legs (µs): client to gateway (packing included), gateway to
    /// frame published, published to server received, server sent to gateway replying,
    /// gateway replying to client done (unpacking included).
    pub gateway_legs_p50_us: Vec<(String, f64)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct OpenpiResult {
    pub requests: usize,
    pub cpu_flags: String,
    pub sizes: Vec<SizeRow>,
}

const INSTRUCTION: &str = "stack the green cube on the blue one";
const PROPRIO: [f32; 7] = [0.1, -0.2, 0.3, 0.0, 0.0, 0.5, -1.0];

fn script() -> String {
    concat!(env!("CARGO_MANIFEST_DIR"), "/openpi/openpi_bench.py").to_string()
}

/// (end to end, server's own) ns per request through shared memory.
fn shared_memory(ns: &str, size: (u32, u32), n: usize) -> Result<(Vec<u64>, Vec<u64>), String> {
    let peer = Peer::new(ns, "bench-openpi").map_err(|e| e.to_string())?;
    let mut asker = FrameAsker::new(&peer, size)?;
    let (mut e2e, mut own) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..n + 10 {
        let (o, e) = asker.ask(INSTRUCTION, &PROPRIO, i as u64).map_err(|e| format!("shared memory: {e}"))?;
        if i >= 10 {
            e2e.push(e);
            own.push(o);
        }
    }
    Ok((e2e, own))
}

/// What openpi-client measured against one server.
struct Measured {
    end_to_end: Vec<u64>,
    server: Vec<u64>,
    /// Per request, the gateway's legs (empty from the Python server).
    legs: Vec<Vec<u64>>,
}

const LEGS: [&str; 5] = [
    "client to gateway",
    "gateway to frame published",
    "published to server",
    "server to gateway reply",
    "reply to client",
];

/// openpi-client's requests against `port`, the policy asked to sleep `delay_ms`.
fn python_client(a: &OpenpiArgs, port: u16, (w, h): (u32, u32), delay_ms: f64) -> Result<Measured, String> {
    let (n, w, h, port) = (a.requests.to_string(), w.to_string(), h.to_string(), port.to_string());
    let out = Command::new(&a.python)
        .args([script().as_str(), "client", "127.0.0.1", &port, &n, &w, &h, &format!("{delay_ms:.3}")])
        .output()
        .map_err(|e| format!("{}: {e}", a.python))?;
    if !out.status.success() {
        return Err(format!("openpi client: {}", String::from_utf8_lossy(&out.stderr)));
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).map_err(|e| format!("openpi client's output: {e}"))?;
    let list = |k: &str| -> Result<Vec<u64>, String> {
        v[k].as_array()
            .ok_or_else(|| format!("no {k}"))?
            .iter()
            .map(|x| x.as_u64().ok_or_else(|| format!("{k}: not a count")))
            .collect()
    };
    let legs = v["legs_ns"]
        .as_array()
        .map(|rows| {
            rows.iter()
                .map(|r| {
                    r.as_array().map_or(vec![], |l| l.iter().map(|x| x.as_i64().unwrap_or(0).max(0) as u64).collect())
                })
                .collect()
        })
        .unwrap_or_default();
    Ok(Measured { end_to_end: list("end_to_end_ns")?, server: list("server_ns")?, legs })
}

/// The gateway for `ns` on a free port, waiting as `wait` says, once its `/healthz` says OK.
/// One runs at a time: both would publish on the server's default stream.
fn start_gateway(ns: &str, wait: &str) -> Result<(Kid, u16), String> {
    use std::io::{Read, Write};
    let port = free_port()?;
    let listen = format!("127.0.0.1:{port}");
    let kid = spawn_lmoe(&["bridge", "--side", "openpi", "--namespace", ns, "--listen", &listen, "--wait", wait])?;
    let end = Instant::now() + Duration::from_secs(60);
    while Instant::now() < end {
        if let Ok(mut s) = std::net::TcpStream::connect(("127.0.0.1", port)) {
            let mut r = String::new();
            let asked = s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").is_ok();
            if asked && s.read_to_string(&mut r).is_ok() && r.starts_with("HTTP/1.1 200") {
                return Ok((kid, port));
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Err("the openpi gateway did not become healthy in 60 s".into())
}

/// The baseline Python server on a free port, once it says ready.
fn start_python_server(a: &OpenpiArgs) -> Result<(Kid, u16), String> {
    let port = free_port()?;
    let mut child = Command::new(&a.python)
        .args([script().as_str(), "server", &port.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .map_err(|e| format!("{}: {e}", a.python))?;
    let out = child.stdout.take().ok_or("python server stdout")?;
    let kid = Kid::new("python-server", child);
    let mut line = String::new();
    BufReader::new(out).read_line(&mut line).map_err(|e| e.to_string())?;
    if line.trim() != "ready" {
        return Err(format!("the Python server said '{}'", line.trim()));
    }
    Ok((kid, port))
}

fn row(path: &str, e2e: Vec<u64>, own: Vec<u64>) -> PathRow {
    let over: Vec<u64> = e2e.iter().zip(&own).map(|(e, s)| e.saturating_sub(*s)).collect();
    PathRow {
        path: path.into(),
        overhead: pct_us(&over).into(),
        end_to_end: pct_us(&e2e).into(),
        server: pct_us(&own).into(),
    }
}

pub fn openpi(a: &OpenpiArgs) -> Result<OpenpiResult, String> {
    let pid = std::process::id();
    let ns = format!("benchopenpi-{pid}");
    let flags = host_label();
    println!("openpi protocol, tiny model, {} requests per size and path; host: {flags}", a.requests);
    println!("overhead = end to end - the server's own time");
    let mut server = start_server(&ns, "tiny", &[])?;
    let (mut py, py_port) = start_python_server(a)?;
    let mut sizes = Vec::new();
    println!(
        "{:<10} {:<36} {:>13} {:>13} {:>13} {:>13}",
        "image", "path", "overhead p50", "overhead p99", "e2e p50", "e2e p99"
    );
    let r = (|| -> Result<(), String> {
        for (w, h) in parse_sizes(&a.sizes)? {
            let (e, o) = shared_memory(&ns, (w, h), a.requests)?;
            let through_gateway = |wait: &str| -> Result<Measured, String> {
                let (mut kid, port) = start_gateway(&ns, wait)?;
                let m = python_client(a, port, (w, h), 0.0);
                kid.stop(Duration::from_secs(5));
                m
            };
            let gw = through_gateway("sleep")?;
            let hy = through_gateway("hybrid")?;
            let mut own = gw.server.clone();
            own.sort_unstable();
            let matched_ms = own.get(own.len() / 2).copied().unwrap_or(0) as f64 / 1e6;
            let py = python_client(a, py_port, (w, h), 0.0)?;
            let slept = python_client(a, py_port, (w, h), matched_ms)?;
            let legs_of = |m: &Measured| -> Vec<(String, f64)> {
                LEGS.iter()
                    .enumerate()
                    .map(|(i, name)| {
                        let leg: Vec<u64> = m.legs.iter().filter_map(|l| l.get(i).copied()).collect();
                        (name.to_string(), pct_us(&leg).p50)
                    })
                    .collect()
            };
            let (legs, hybrid_legs) = (legs_of(&gw), legs_of(&hy));
            let paths = vec![
                row("lmoe shared memory (Rust client)", e, o),
                row("lmoe openpi gateway (openpi-client)", gw.end_to_end, gw.server),
                row("Python websockets, constant policy", py.end_to_end, py.server),
                row(&format!("Python, constant policy + {matched_ms:.1} ms sleep"), slept.end_to_end, slept.server),
                row("lmoe openpi gateway, --wait hybrid", hy.end_to_end, hy.server),
            ];
            for p in &paths {
                println!(
                    "{:<10} {:<36} {:>10.0} µs {:>10.0} µs {:>10.0} µs {:>10.0} µs",
                    format!("{w}x{h}"),
                    p.path,
                    p.overhead.p50_us,
                    p.overhead.p99_us,
                    p.end_to_end.p50_us,
                    p.end_to_end.p99_us
                );
            }
            let ratio = |g: &PctUs, b: &PctUs| (g.p50_us / b.p50_us.max(1e-3), g.p99_us / b.p99_us.max(1e-3));
            let (r50, r99) = ratio(&paths[1].overhead, &paths[2].overhead);
            let (m50, m99) = ratio(&paths[1].overhead, &paths[3].overhead);
            let (h50, h99) = ratio(&paths[4].overhead, &paths[3].overhead);
            println!("{:<10} gateway / Python server overhead: p50 {r50:.2}x, p99 {r99:.2}x", "");
            println!("{:<10} gateway / Python server with the matched sleep: p50 {m50:.2}x, p99 {m99:.2}x", "");
            println!("{:<10} gateway --wait hybrid / the same: p50 {h50:.2}x, p99 {h99:.2}x", "");
            for (what, l) in [("gateway", &legs), ("gateway --wait hybrid", &hybrid_legs)] {
                let shown: Vec<String> = l.iter().map(|(n, v)| format!("{n} {v:.0}")).collect();
                println!("{:<10} {what} legs, p50 µs: {}", "", shown.join(", "));
            }
            sizes.push(SizeRow {
                width: w,
                height: h,
                paths,
                gateway_over_python_p50: r50,
                gateway_over_python_p99: r99,
                gateway_over_python_matched_p50: m50,
                gateway_over_python_matched_p99: m99,
                matched_delay_ms: matched_ms,
                hybrid_over_python_matched_p50: h50,
                hybrid_over_python_matched_p99: h99,
                hybrid_legs_p50_us: hybrid_legs,
                gateway_legs_p50_us: legs,
            });
        }
        Ok(())
    })();
    py.stop(Duration::from_secs(2));
    server.stop(Duration::from_secs(5));
    r?;
    let res = OpenpiResult { requests: a.requests, cpu_flags: flags, sizes };
    if let Some(p) = &a.json {
        let j = serde_json::to_string_pretty(&res).map_err(|e| e.to_string())?;
        std::fs::write(p, j + "\n").map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(res)
}
