//! `lmoe-bench wait`: the transport under each `--wait` mode, in one run.
//!
//! - Frames: a 640x480 camera publishing at `--fps` to a receiver holding the server's own
//!   ports and waiting as the mode says (hybrid: the next frame is due one gap after the
//!   last); publish to visible, and the receiver's CPU.
//! - Requests: a tiny server and a robot at 50 Hz, both with `--wait MODE`, and a camera;
//!   the request-response overhead from the robot's ledger (request transport, fill and send,
//!   response transport: everything but the model), and the CPU of the server and the robot
//!   over the robot's run.
//!
//! CPU is in percent of one core over wall time. Sleep is the baseline of the same run.

use std::time::{Duration, Instant};

use lmoe_client::WaitMode;
use serde::Serialize;

use crate::results::PctUs;
use crate::transport::{iox_frames, robot_run_with, Overhead, TransportArgs};
use crate::util::{cpu_seconds, pct_us, start_server};

#[derive(clap::Args, Clone)]
pub struct WaitArgs {
    /// The modes, in order (the first is the baseline of the CPU differences).
    #[arg(long, default_value = "sleep,spin,hybrid", value_delimiter = ',')]
    pub modes: Vec<WaitMode>,
    /// Frames per mode.
    #[arg(long, default_value_t = 500)]
    pub frames: usize,
    /// Camera rate for the frame rows.
    #[arg(long, default_value_t = 50.0)]
    pub fps: f64,
    /// Requests per mode.
    #[arg(long, default_value_t = 200)]
    pub requests: u64,
    /// Pin the server's loop and the robot to these two CPUs (e.g. `0,1`).
    #[arg(long, value_delimiter = ',')]
    pub pin: Vec<usize>,
    /// Write the rows as JSON here.
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct WaitRow {
    pub mode: String,
    pub frame: PctUs,
    pub frame_receiver_cpu_pct: f64,
    pub request_transport: PctUs,
    pub fill_send: PctUs,
    pub response_transport: PctUs,
    pub overhead: PctUs,
    pub server_cpu_pct: f64,
    pub robot_cpu_pct: f64,
    pub requests_not_ok: u64,
}

fn one(mode: WaitMode, a: &WaitArgs) -> Result<WaitRow, String> {
    let t = TransportArgs { frames: a.frames, rate: a.fps, sizes: "640x480".into() };
    let t0 = Instant::now();
    let (lat, sink_cpu) = iox_frames(640, 480, &t, mode)?;
    // The sink lives for the frames' publishing plus a start-up of about 0.2 s.
    let frame_wall = t0.elapsed().as_secs_f64();
    let ns = format!("benchwait{}{}", mode.name(), std::process::id());
    let m = mode.to_string();
    let (server_pin, robot_pin) = (a.pin.first().map(|c| c.to_string()), a.pin.get(1).map(|c| c.to_string()));
    let mut server_args = vec!["--wait", &m];
    if let Some(c) = &server_pin {
        server_args.extend(["--pin-cpu", c]);
    }
    let mut server = start_server(&ns, "tiny", &server_args)?;
    let pid = server.child.id();
    let mut robot_args = vec!["--wait", &m, "--rate-hz", "50"];
    if let Some(c) = &robot_pin {
        robot_args.extend(["--pin-cpu", c]);
    }
    let c0 = cpu_seconds(pid)?;
    let run = robot_run_with(&ns, a.requests, 50.0, &robot_args);
    let c1 = cpu_seconds(pid);
    server.stop(Duration::from_secs(5));
    let run = run?;
    // The server's CPU over the robot's run (which includes the camera's 0.5 s head start).
    let server_wall = run.wall_s + 0.5;
    let Overhead { req, fill, resp, total } = Overhead::of(&run.ok);
    Ok(WaitRow {
        mode: m.clone(),
        frame: pct_us(&lat).into(),
        frame_receiver_cpu_pct: 100.0 * sink_cpu / frame_wall,
        request_transport: pct_us(&req).into(),
        fill_send: pct_us(&fill).into(),
        response_transport: pct_us(&resp).into(),
        overhead: pct_us(&total).into(),
        server_cpu_pct: 100.0 * (c1? - c0) / server_wall,
        robot_cpu_pct: 100.0 * run.cpu_s / run.wall_s,
        requests_not_ok: run.not_ok,
    })
}

pub fn wait(a: &WaitArgs) -> Result<Vec<WaitRow>, String> {
    if a.modes.is_empty() {
        return Err("--modes: give at least one".into());
    }
    let pin = if a.pin.is_empty() { "not pinned".to_string() } else { format!("pinned to CPUs {:?}", a.pin) };
    println!(
        "transport per wait mode: {} frames 640x480 at {} fps; {} requests of a tiny server and a 50 Hz robot ({pin})",
        a.frames, a.fps, a.requests
    );
    let mut rows = Vec::new();
    for &m in &a.modes {
        rows.push(one(m, a)?);
    }
    println!(
        "{:<14} {:>9} {:>9} {:>7} | {:>9} {:>9} {:>9} {:>9} | {:>7} {:>7}",
        "mode", "frame p50", "p99 µs", "recv %", "req p99", "fill p99", "resp p99", "ovh p50", "ovh p99", "server%"
    );
    for r in &rows {
        println!(
            "{:<14} {:>9.1} {:>9.1} {:>7.1} | {:>9.1} {:>9.1} {:>9.1} {:>9.1} | {:>7.1} {:>7.1}   robot {:.1}%{}",
            r.mode,
            r.frame.p50_us,
            r.frame.p99_us,
            r.frame_receiver_cpu_pct,
            r.request_transport.p99_us,
            r.fill_send.p99_us,
            r.response_transport.p99_us,
            r.overhead.p50_us,
            r.overhead.p99_us,
            r.server_cpu_pct,
            r.robot_cpu_pct,
            if r.requests_not_ok > 0 { format!(", {} not ok", r.requests_not_ok) } else { String::new() }
        );
    }
    let base = &rows[0];
    for r in &rows[1..] {
        println!(
            "{:<14} overhead p99 {:.1}x of {}; CPU added: server {:+.1}, robot {:+.1}, frame receiver {:+.1} (% of a core)",
            r.mode,
            r.overhead.p99_us / base.overhead.p99_us.max(1e-3),
            base.mode,
            r.server_cpu_pct - base.server_cpu_pct,
            r.robot_cpu_pct - base.robot_cpu_pct,
            r.frame_receiver_cpu_pct - base.frame_receiver_cpu_pct
        );
    }
    if let Some(p) = &a.json {
        let text = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
        std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(rows)
}
