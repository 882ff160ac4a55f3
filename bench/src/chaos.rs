//! `lmoe-bench chaos`: a tiny server under `lmoe chaos` (random hostile peer actions) for a
//! long run, in rounds of one chaos process each (a fresh seed per round). After every
//! round the server must still run and serve an ordinary request on an honest frame; the
//! server's live heap, RSS and counters are recorded per round.

use std::time::{Duration, Instant};

use clap::Args;
use lmoe_client::{ActQuery, CameraPublisher, ControlClient, FrameGeometry, Peer, PolicyClient};
use lmoe_schema::{PixelFormat, Status};
use serde::Serialize;

use crate::util::{lmoe_exe, rss_mib, start_server};

#[derive(Args, Debug, Clone)]
pub struct ChaosArgs {
    /// Total time under chaos.
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    /// Length of one chaos process's round.
    #[arg(long, default_value_t = 60.0)]
    pub round_s: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Where the JSON result goes.
    #[arg(long, default_value = "bench/results/chaos.json")]
    pub out: std::path::PathBuf,
}

#[derive(Debug, Serialize)]
struct Round {
    seed: u64,
    seconds: f64,
    /// What the chaos peer did, by kind, and how often.
    actions: std::collections::BTreeMap<String, u64>,
    server_alive: bool,
    probe_ok: bool,
    probe_status: String,
    probe_ms: f64,
    dead_nodes_unremovable: u64,
    rss_mib: f64,
    heap_live_mib: f64,
    requests: u64,
    responses_ok: u64,
    responses_error: u64,
    requests_abandoned: u64,
    requests_waiting: u64,
    bad_frames: u64,
    ipc_errors: u64,
    budget_waits: u64,
    control_requests: u64,
}

#[derive(Debug, Serialize)]
struct Summary {
    minutes: f64,
    rounds: usize,
    server_exits: usize,
    failed_probes: usize,
    accounted: bool,
    rss_mib_first_last: (f64, f64),
    heap_live_mib_first_last: (f64, f64),
    rounds_detail: Vec<Round>,
}

/// One ordinary request on a frame published just before: what a robot would see.
fn probe(ns: &str) -> Result<(Status, f64), String> {
    let peer = Peer::new(ns, "bench-probe").map_err(|e| e.to_string())?;
    let g = FrameGeometry::packed(64, 48, PixelFormat::Rgb8);
    let mut cam = CameraPublisher::new(&peer, g.bytes()).map_err(|e| e.to_string())?;
    cam.publish(g, None, |b| b.fill(std::mem::MaybeUninit::new(100))).map_err(|e| e.to_string())?;
    std::thread::sleep(Duration::from_millis(20));
    let mut c = PolicyClient::new(&peer).map_err(|e| e.to_string())?;
    let t = Instant::now();
    let r = c
        .request(&ActQuery::new("pick up the red block", &[0.0; 7]), Duration::from_secs(30))
        .map_err(|e| e.to_string())?;
    Ok((r.status, t.elapsed().as_secs_f64() * 1e3))
}

pub fn chaos(a: &ChaosArgs) -> Result<(), String> {
    let ns = format!("bench-chaos-{}", std::process::id());
    let mut server = start_server(&ns, "tiny", &[])?;
    let pid = server.child.id();
    let exe = lmoe_exe()?;
    let start = Instant::now();
    let total = Duration::from_secs_f64(a.minutes * 60.0);
    let mut rounds = Vec::new();
    let mut i = 0u64;
    while start.elapsed() < total {
        let left = (total - start.elapsed()).as_secs_f64();
        let secs = a.round_s.min(left).max(1.0);
        let seed = a.seed.wrapping_mul(1000).wrapping_add(i);
        let t = Instant::now();
        let out = std::process::Command::new(&exe)
            .args(["chaos", "--namespace", &ns, "--duration", &format!("{secs}s"), "--seed", &seed.to_string()])
            .env("RUST_LOG", "error")
            .output()
            .map_err(|e| format!("lmoe chaos: {e}"))?;
        if !out.status.success() {
            return Err(format!("lmoe chaos failed: {}", String::from_utf8_lossy(&out.stderr)));
        }
        let actions: std::collections::BTreeMap<String, u64> =
            serde_json::from_slice(&out.stdout).map_err(|e| format!("chaos summary: {e}"))?;
        let server_alive = matches!(server.child.try_wait(), Ok(None));
        let (probe_status, probe_ms) = if server_alive { probe(&ns)? } else { (Status::Internal, f64::NAN) };
        let peer = Peer::new(&ns, "bench-status").map_err(|e| e.to_string())?;
        let s = ControlClient::new(&peer).and_then(|c| c.status(Duration::from_secs(10))).map_err(|e| e.to_string())?;
        let c = s.counters;
        let r = Round {
            seed,
            seconds: t.elapsed().as_secs_f64(),
            actions,
            server_alive,
            probe_ok: probe_status == Status::Ok,
            probe_status: probe_status.name().to_string(),
            probe_ms,
            dead_nodes_unremovable: c.dead_nodes_unremovable,
            rss_mib: rss_mib(pid).unwrap_or(f64::NAN),
            heap_live_mib: c.heap_live_bytes as f64 / (1 << 20) as f64,
            requests: c.requests,
            responses_ok: c.responses_ok,
            responses_error: c.responses_error,
            requests_abandoned: c.requests_abandoned,
            requests_waiting: c.requests_waiting,
            bad_frames: c.bad_frames,
            ipc_errors: c.ipc_errors,
            budget_waits: c.budget_waits,
            control_requests: c.control_requests,
        };
        println!(
            "round {i}: {:.0} s, alive {}, probe {} ({:.1} ms), requests {} ({} ok, {} errors, {} abandoned), RSS {:.1} MiB, heap {:.2} MiB, unremovable dead nodes {}",
            r.seconds, r.server_alive, r.probe_status, r.probe_ms, r.requests, r.responses_ok, r.responses_error,
            r.requests_abandoned, r.rss_mib, r.heap_live_mib, r.dead_nodes_unremovable
        );
        rounds.push(r);
        if !server_alive {
            break;
        }
        i += 1;
    }
    let last = rounds.last().ok_or("no round ran")?;
    let first = &rounds[0];
    let summary = Summary {
        minutes: start.elapsed().as_secs_f64() / 60.0,
        rounds: rounds.len(),
        server_exits: rounds.iter().filter(|r| !r.server_alive).count(),
        failed_probes: rounds.iter().filter(|r| !r.probe_ok).count(),
        accounted: rounds
            .iter()
            .all(|r| r.requests == r.responses_ok + r.responses_error + r.requests_abandoned + r.requests_waiting),
        rss_mib_first_last: (first.rss_mib, last.rss_mib),
        heap_live_mib_first_last: (first.heap_live_mib, last.heap_live_mib),
        rounds_detail: rounds,
    };
    println!(
        "chaos: {:.1} min in {} rounds: {} server exits, {} failed probes, counters accounted: {}, RSS {:.1} -> {:.1} MiB, heap {:.2} -> {:.2} MiB",
        summary.minutes,
        summary.rounds,
        summary.server_exits,
        summary.failed_probes,
        summary.accounted,
        summary.rss_mib_first_last.0,
        summary.rss_mib_first_last.1,
        summary.heap_live_mib_first_last.0,
        summary.heap_live_mib_first_last.1
    );
    if let Some(dir) = a.out.parent() {
        std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
    }
    let text = serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?;
    std::fs::write(&a.out, text).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let exits = summary.server_exits;
    server.stop(Duration::from_secs(10));
    if exits > 0 || summary.failed_probes > 0 {
        return Err(format!("the server did not survive: {exits} exits, {} failed probes", summary.failed_probes));
    }
    Ok(())
}
