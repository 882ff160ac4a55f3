//! `lmoe-bench fleet`: many robots on one server, computed one request at a time
//! (`--max-batch 1`) and in batches (`--max-batch N`), in the same run: per-robot end-to-end
//! p50/p99, chunks per second in all, dry ticks (a robot's queue ran out before its next
//! chunk came), the chunks the server sent after the deadline each robot said (when its
//! queued rows would run out), and the server's stage times per request.
//!
//! Each robot is its own `lmoe robot` process at 50 Hz (tiny, sim) or at the rate
//! `--rate-hz auto` finds sustainable (default size), each with its own instruction.

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use serde::Serialize;

use crate::util::{host_label, median, run_robots, spawn_lmoe, start_server};

#[derive(Args)]
pub struct FleetArgs {
    /// Robot counts to run, each serial and batched.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    robots: Vec<usize>,
    /// `tiny` (tiny backbone, default heads), `sim` (the sim backbone and the trained sim
    /// policy) or `default`.
    #[arg(long, default_value = "tiny")]
    size: String,
    /// Seconds each robot runs, per count and mode.
    #[arg(long, default_value_t = 8.0)]
    seconds: f64,
    /// The batched server's --max-batch (default: the largest robot count).
    #[arg(long)]
    max_batch: Option<usize>,
    /// The batched server's --batch-window.
    #[arg(long, default_value = "0s")]
    batch_window: String,
    /// Only the in-process part: B requests' steps one by one against one batch of B.
    #[arg(long)]
    in_process_only: bool,
    /// Timed repetitions of each in-process measurement (the median is kept).
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Also write the rows as JSON here.
    #[arg(long)]
    json_out: Option<PathBuf>,
}

/// One robot count under one serving mode.
#[derive(Serialize)]
struct FleetRow {
    mode: String,
    robots: usize,
    /// Median over robots of each robot's p50.
    e2e_p50_ms: f64,
    /// The worst robot's p99.
    e2e_p99_ms: f64,
    chunks_per_s: f64,
    dry_ticks: u64,
    /// OK chunks whose request said a deadline, and those the server sent after it.
    deadline_requests: u64,
    deadline_misses: u64,
    errors: u64,
    /// Medians over robots of each stage's p50 (ms).
    vision_ms: f64,
    lcvr_ms: f64,
    denoise_ms: f64,
}

const INSTRUCTIONS: [&str; 4] = [
    "pick up the red block and place it in the bowl",
    "open the drawer",
    "push the green cube to the left",
    "press the button",
];

pub fn fleet(a: &FleetArgs) -> Result<(), String> {
    let (backbone, checkpoint, dof, rate) = match a.size.as_str() {
        "tiny" => ("tiny", "default", "7", "50"),
        "sim" => ("sim", "sim", "3", "50"),
        "default" => ("default", "default", "7", "auto"),
        s => return Err(format!("--size {s}: tiny, sim or default")),
    };
    println!("fleet: {} backbone, {rate} Hz robots, {} s each; host {}", a.size, a.seconds, host_label());
    let engine_rows = in_process(a)?;
    if a.in_process_only {
        return write_json(a, serde_json::json!({"host": host_label(), "size": a.size, "in_process": engine_rows}));
    }
    let max = a.max_batch.unwrap_or_else(|| a.robots.iter().copied().max().unwrap_or(1)).to_string();
    let mut rows = Vec::new();
    for (mode, flags) in [
        ("serial", vec!["--max-batch", "1"]),
        ("batched", vec!["--max-batch", &max, "--batch-window", &a.batch_window]),
    ] {
        let ns = format!("benchfleet{}{mode}", std::process::id());
        let mut extra = vec!["--checkpoint", checkpoint, "--max-frame-age", "5s"];
        extra.extend(flags.iter().copied());
        let mut server = start_server(&ns, backbone, &extra)?;
        let mut camera = spawn_lmoe(&["camera", "--namespace", &ns, "--fps", "30"])?;
        std::thread::sleep(Duration::from_millis(500));
        for &n in &a.robots {
            let row = run_count(&ns, mode, n, a.seconds, (dof, rate))?;
            println!(
                "  {mode:7} {n:2} robots: e2e p50 {:.2} ms, p99 {:.2} ms, {:.1} chunks/s, {} dry ticks, {} of {} deadlines missed, {} errors; vision {:.2} ms, LCVR {:.2} ms, denoise {:.2} ms",
                row.e2e_p50_ms, row.e2e_p99_ms, row.chunks_per_s, row.dry_ticks, row.deadline_misses, row.deadline_requests,
                row.errors, row.vision_ms, row.lcvr_ms, row.denoise_ms
            );
            rows.push(row);
        }
        camera.stop(Duration::from_secs(5));
        server.stop(Duration::from_secs(5));
    }
    println!("\n| robots | serial p50 / p99 (ms) | batched p50 / p99 (ms) | serial chunks/s | batched chunks/s | throughput batched/serial | dry ticks serial / batched | deadline misses serial / batched |");
    println!("|---|---|---|---|---|---|---|---|");
    for &n in &a.robots {
        let get = |m: &str| rows.iter().find(|r| r.mode == m && r.robots == n);
        if let (Some(s), Some(b)) = (get("serial"), get("batched")) {
            println!(
                "| {n} | {:.2} / {:.2} | {:.2} / {:.2} | {:.1} | {:.1} | {:.2}x | {} / {} | {} of {} / {} of {} |",
                s.e2e_p50_ms,
                s.e2e_p99_ms,
                b.e2e_p50_ms,
                b.e2e_p99_ms,
                s.chunks_per_s,
                b.chunks_per_s,
                b.chunks_per_s / s.chunks_per_s.max(1e-9),
                s.dry_ticks,
                b.dry_ticks,
                s.deadline_misses,
                s.deadline_requests,
                b.deadline_misses,
                b.deadline_requests
            );
        }
    }
    write_json(
        a,
        serde_json::json!({"host": host_label(), "size": a.size, "seconds": a.seconds, "max_batch": max,
            "batch_window": a.batch_window, "in_process": engine_rows, "rows": rows}),
    )
}

fn write_json(a: &FleetArgs, v: serde_json::Value) -> Result<(), String> {
    if let Some(p) = &a.json_out {
        let mut f = std::fs::File::create(p).map_err(|e| format!("{}: {e}", p.display()))?;
        writeln!(f, "{}", serde_json::to_string_pretty(&v).map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// One batch size in process: per request, the stages of B steps one by one and of one
/// batch of B (ms).
#[derive(Serialize)]
struct EngineRow {
    batch: usize,
    serial_ms: [f64; 4],
    batched_ms: [f64; 4],
}

/// B requests (different instructions, proprio and seeds) through `Engine::step` one by
/// one and through one `Engine::step_batch`: whole time and vision, LCVR, denoise per
/// request, medians of `--runs`.
fn in_process(a: &FleetArgs) -> Result<Vec<EngineRow>, String> {
    use lmoe_model::engine::{ImageInput, Noise, StepRequest};
    use lmoe_model::{Backbone, Engine, FrameRef, ModelSize, Policy};
    let size = match a.size.as_str() {
        "tiny" => ModelSize::Tiny,
        "sim" => ModelSize::Sim,
        _ => ModelSize::Default,
    };
    let dev = candle_core::Device::Cpu;
    let bb = std::sync::Arc::new(Backbone::synthetic(size, 0, &dev).map_err(|e| e.to_string())?);
    let policy =
        Policy::synthetic(size.policy(), size.name(), 1, bb.tokenizer.max_tokens(), &dev).map_err(|e| e.to_string())?;
    let engine = Engine::new(bb, 64);
    let (w, h) = (640usize, 480usize);
    let frame: Vec<u8> = (0..w * h * 3).map(|i| (i * 31 % 251) as u8).collect();
    let proprio: Vec<Vec<f32>> =
        (0..64).map(|i| (0..policy.config.proprio_dim).map(|j| 0.01 * (i + j) as f32).collect()).collect();
    let reqs = |n: usize| -> Vec<StepRequest<'_>> {
        (0..n)
            .map(|i| StepRequest {
                image: ImageInput::Frame(FrameRef::rgb(&frame, w, h)),
                instruction: INSTRUCTIONS[i % INSTRUCTIONS.len()],
                proprio: &proprio[i],
                noise: Noise::Seed(i as u64),
                prefix: None,
            })
            .collect()
    };
    let stages = |o: &lmoe_model::StepOutput| {
        let t = &o.timings;
        [t.total, t.vision, t.lcvr, t.denoise].map(|d| d.as_secs_f64() * 1e3)
    };
    let mut rows = Vec::new();
    println!("in process ({} size, a 640x480 frame): per request, ms (whole, vision, LCVR, denoise)", a.size);
    let max = a.max_batch.unwrap_or_else(|| a.robots.iter().copied().max().unwrap_or(1)).min(64);
    let mut b = 1;
    while b <= max {
        let r = reqs(b);
        let (mut serial, mut batched) = (Vec::new(), Vec::new());
        for _ in 0..a.runs.max(1) + 1 {
            // One by one: each request's stages, summed over the B requests, per request.
            let mut sum = [0.0; 4];
            for q in &r {
                let o = engine.step(&policy, q).map_err(|e| e.to_string())?;
                sum.iter_mut().zip(stages(&o)).for_each(|(s, v)| *s += v);
            }
            serial.push(sum.map(|v| v / b as f64));
            let items: Vec<_> = r.iter().map(|q| (&policy, q.clone())).collect();
            let t = std::time::Instant::now();
            let out = engine.step_batch(&items);
            let whole = t.elapsed().as_secs_f64() * 1e3;
            let o = out.into_iter().next().ok_or("no output")?.map_err(|e| e.to_string())?;
            let s = stages(&o);
            // Vision and denoise are the batch's passes over all B; LCVR is the pass of the
            // requests with request 0's instruction (every INSTRUCTIONS.len()-th request).
            let group = b.div_ceil(INSTRUCTIONS.len()) as f64;
            batched.push([whole / b as f64, s[1] / b as f64, s[2] / group, s[3] / b as f64]);
        }
        let med =
            |v: &[[f64; 4]]| -> [f64; 4] { std::array::from_fn(|k| median(v[1..].iter().map(|x| x[k]).collect())) };
        let (s, bt) = (med(&serial), med(&batched));
        println!(
            "  B {b:2}: one by one {:.2} ({:.2}, {:.2}, {:.2}); batched {:.2} ({:.2}, {:.2}, {:.2}); whole step {:.2}x",
            s[0],
            s[1],
            s[2],
            s[3],
            bt[0],
            bt[1],
            bt[2],
            bt[3],
            s[0] / bt[0].max(1e-9)
        );
        rows.push(EngineRow { batch: b, serial_ms: s, batched_ms: bt });
        b *= 2;
    }
    Ok(rows)
}

/// `n` robot processes for `seconds` on `ns`; their reports summed up.
fn run_count(ns: &str, mode: &str, n: usize, seconds: f64, (dof, rate): (&str, &str)) -> Result<FleetRow, String> {
    let extra = |i: usize| {
        let instruction = INSTRUCTIONS[i % INSTRUCTIONS.len()];
        ["--instruction", instruction, "--dof", dof, "--rate-hz", rate].map(String::from).to_vec()
    };
    let (mut p50, mut p99, mut vision, mut lcvr, mut denoise) = (vec![], vec![], vec![], vec![], vec![]);
    let (mut ok, mut dry, mut errors) = (0, 0, 0);
    let before = deadline_counts(ns)?;
    let robots = run_robots(ns, n, seconds, extra)?;
    let after = deadline_counts(ns)?;
    for r in robots {
        ok += r.ok;
        dry += r.starved_ticks;
        errors += r.error_count() + r.timeouts;
        let e2e = r.stage("end to end")?;
        p50.push(e2e.p50);
        p99.push(e2e.p99);
        vision.push(r.stage("vision")?.p50);
        lcvr.push(r.stage("LCVR")?.p50);
        denoise.push(r.stage("denoise")?.p50);
    }
    Ok(FleetRow {
        mode: mode.into(),
        robots: n,
        e2e_p50_ms: median(p50),
        e2e_p99_ms: p99.iter().copied().fold(0.0, f64::max),
        chunks_per_s: ok as f64 / seconds,
        dry_ticks: dry,
        deadline_requests: after.0 - before.0,
        deadline_misses: after.1 - before.1,
        errors,
        vision_ms: median(vision),
        lcvr_ms: median(lcvr),
        denoise_ms: median(denoise),
    })
}

/// The server's (deadline requests, deadline misses) counters.
fn deadline_counts(ns: &str) -> Result<(u64, u64), String> {
    let peer = lmoe_client::Peer::new(ns, "bench-fleet-status").map_err(|e| e.to_string())?;
    let ctl = lmoe_client::ControlClient::new(&peer).map_err(|e| e.to_string())?;
    let c = ctl.status(Duration::from_secs(10)).map_err(|e| e.to_string())?.counters;
    Ok((c.deadline_requests, c.deadline_misses))
}
