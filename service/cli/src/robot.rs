//! `lmoe robot`: a simulated arm with a fixed-rate control loop. It sends proprioception
//! and the instruction, executes each chunk step by step on the ticks its rows were meant
//! for (row `d` first, `d` the ticks consumed since the chunk's frame was captured), asks
//! for the next chunk early enough that it lands as the current one runs out, passes every
//! action through its limits, and reports latency per stage, the age of the observation
//! behind each executed action, `d`, the action timing error, dropped chunks, clamped
//! rows, errors and timeouts.

use std::collections::HashSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_client::exec::Limits;
use lmoe_client::{monotonic_ns, ActQuery, ClientError, Peer, PolicyClient, RtcQuery};

use lmoe_tools::pct::{Samples, TickPcts};
use lmoe_tools::robot::{Execution, RobotReport};

use crate::args::Rate;
use crate::report::{self};

mod book;
mod rate;
mod schedule;

use book::{Arm, Book, Tally};
use rate::{auto_rate, median};
use schedule::wants_chunk;

/// `--rate-hz auto`: the fastest rate it picks, the headroom a chunk's executed rows keep over
/// the warm-up step, and how many warm-up steps it times (the first pays one-off costs).
const AUTO_MAX_HZ: f64 = 50.0;
const AUTO_MARGIN: f64 = 1.25;
const AUTO_WARMUP_STEPS: usize = 2;

/// Warnings that would repeat once per chunk: each kind is logged the first time, then only
/// counted (the report prints the counts).
#[derive(Default)]
struct Once(HashSet<String>);

impl Once {
    fn first(&mut self, kind: &str) -> bool {
        self.0.insert(kind.to_string())
    }
}

#[derive(Args, Debug, Clone)]
pub struct Robot {
    #[command(flatten)]
    pub file: crate::settings::ConfigFile,
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    #[arg(long, default_value = "pick up the red block and place it in the bowl")]
    pub instruction: String,
    /// Control loop rate in Hz, or `auto`: time warm-up steps through the server and run at
    /// the highest rate (at most 50 Hz) whose chunks' executed rows last 1.25x the step.
    #[arg(long, default_value = "50")]
    pub rate_hz: crate::args::Rate,
    /// Run for this long (0s: until stopped or --requests is reached).
    #[arg(long, default_value = "0s", value_parser = crate::args::duration)]
    pub duration: Duration,
    /// Stop after this many answered requests (0: no limit).
    #[arg(long, default_value_t = 0)]
    pub requests: u64,
    /// Deadline of one request.
    #[arg(long, default_value = "10s", value_parser = crate::args::duration)]
    pub timeout: Duration,
    /// Degrees of freedom of the simulated arm (the policy's proprio_dim).
    #[arg(long, default_value_t = 7)]
    pub dof: usize,
    /// Seed request i's noise with SEED + i (reproducible chunks); else the server draws.
    #[arg(long)]
    pub noise_seed: Option<u64>,
    /// Refuse frames older than this; default: the server's bound.
    #[arg(long, value_parser = crate::args::duration)]
    pub max_frame_age: Option<Duration>,
    /// The camera whose frames the model sees (`NS/frames/<camera>`, one the server
    /// follows); default: the default stream.
    #[arg(long, value_name = "NAME", default_value = "")]
    pub camera: String,
    /// The head set to ask (`lmoe serve --checkpoint NAME=FILE`); default: the server's
    /// default one.
    #[arg(long, value_name = "NAME", default_value = "")]
    pub heads: String,
    #[command(flatten)]
    pub exec: crate::args::ExecArgs,
    /// Ask for the next chunk when the queued actions are at most this fraction of a chunk's
    /// horizon (LeRobot's `chunk_size_threshold`), instead of when the measured delay says the
    /// answer will land as the current chunk's executed part runs out.
    #[arg(long, value_name = "FRACTION")]
    pub request_threshold: Option<f64>,
    /// Per-dimension action bounds: a JSON file `{"lo": [..], "hi": [..]}` (an optional
    /// `"max_step": [..]`), or a checkpoint, whose action normaliser's range widened by
    /// --limits-margin on each side is the bound.
    #[arg(long)]
    pub limits: Option<std::path::PathBuf>,
    /// With a checkpoint as --limits: widen its action range by this fraction on each side.
    #[arg(long, default_value_t = 0.05)]
    pub limits_margin: f32,
    /// Largest change of any action value from one tick to the next (robot units; as
    /// LeRobot's `max_relative_target`).
    #[arg(long)]
    pub max_step: Option<f32>,
    /// Real-time chunking (Black et al. 2025): send each request on `NS/act_rtc` with the
    /// queued rows not yet executed, the delay expected from the recent round trips and the
    /// tick the rows start at; the server holds the rows that will run before the answer
    /// lands. Needs alignment and `--aggregate latest`.
    #[arg(long)]
    pub rtc: bool,
    /// With --rtc: the execution horizon s; the overlap becomes the chunk's first
    /// `horizon - s` rows, the delay's held and the rest blended by RTC's soft mask. Default:
    /// the delay's rows alone (on the sim benchmark blending the queue's tail slows the arm).
    #[arg(long, value_name = "S", requires = "rtc")]
    pub rtc_execution_horizon: Option<usize>,
    /// Ask for each chunk from the arm as the chunk will find it: run the arm's own model
    /// through the rows queued for the expected delay (the slowest recent round trip, in
    /// ticks) and send that state as the proprio; the chunk's row 0 is meant for the tick the
    /// forecast is for, and runs then (an early chunk waits for it; `d` is how late it came).
    /// Needs alignment; not with --rtc.
    #[arg(long, conflicts_with_all = ["rtc", "no_align"])]
    pub forecast: bool,
    #[command(flatten)]
    pub wait: crate::args::WaitArgs,
    #[command(flatten)]
    pub report: report::ReportArgs,
    #[command(flatten)]
    pub rt: crate::args::RtArgs,
}

/// The robot's action limits from its flags.
fn limits(a: &Robot) -> Result<Option<Limits>> {
    let mut lim = match &a.limits {
        None => None,
        Some(p) if p.extension().is_some_and(|e| e == "safetensors") || p.as_os_str() == "sim" => {
            let arg = match p.as_os_str() == "sim" {
                true => crate::models::CheckpointArg::Sim,
                false => crate::models::CheckpointArg::File(p.clone()),
            };
            let (lo, hi) = crate::models::action_range(&arg)?;
            Some(Limits::around(&lo, &hi, a.limits_margin))
        }
        Some(p) => {
            #[derive(serde::Deserialize)]
            #[serde(deny_unknown_fields)]
            struct File {
                lo: Vec<f32>,
                hi: Vec<f32>,
                max_step: Option<Vec<f32>>,
            }
            let text = std::fs::read_to_string(p).with_context(|| format!("--limits {}", p.display()))?;
            let f: File = serde_json::from_str(&text).with_context(|| format!("--limits {}", p.display()))?;
            if !Limits::is_range(&f.lo, &f.hi) {
                bail!("--limits {}: lo and hi must have the same length with lo <= hi", p.display());
            }
            let max_step = f.max_step.unwrap_or_else(|| vec![f32::INFINITY; f.lo.len()]);
            Some(Limits { lo: f.lo, hi: f.hi, max_step })
        }
    };
    if let Some(m) = a.max_step {
        if !(m > 0.0 && m.is_finite()) {
            bail!("--max-step {m}: expected a positive number");
        }
        let l = lim.get_or_insert_with(|| Limits { lo: vec![], hi: vec![], max_step: vec![] });
        l.max_step = vec![m; a.dof.max(l.lo.len())];
    }
    Ok(lim)
}

/// Chunks older than this many ticks are forgotten (no chunk has more rows).
const MAX_HORIZON_TICKS: u64 = lmoe_schema::MAX_HORIZON as u64;

pub fn run(a: Robot, stop: Arc<AtomicBool>) -> Result<()> {
    a.file.log();
    if let Some(r) = a.request_threshold {
        if !(0.0..=1.0).contains(&r) {
            bail!("--request-threshold {r}: expected a fraction in [0, 1]");
        }
    }
    if a.rtc && (a.exec.no_align || a.exec.aggregate != lmoe_client::exec::Aggregate::Latest) {
        bail!("--rtc blends chunks in the model: it needs alignment (no --no-align) and --aggregate latest");
    }
    if let Some(s) = a.rtc_execution_horizon.filter(|&s| s == 0 || s > lmoe_schema::MAX_HORIZON) {
        bail!("--rtc-execution-horizon {s}: give 1..={} rows (leave it out for the default)", lmoe_schema::MAX_HORIZON);
    }
    if !a.camera.is_empty() {
        lmoe_schema::validate_camera(&a.camera).context("--camera")?;
    }
    a.rt.apply("robot")?;
    let peer = Peer::new(&a.ns.namespace, "robot")?;
    peer.cleanup_dead_nodes();
    let mut client = PolicyClient::new(&peer)?;
    a.wait.apply("robot")?;
    client.set_wait_mode(a.wait.wait);
    let (rate_hz, warm_up) = match a.rate_hz {
        Rate::Hz(hz) => (hz, Vec::new()),
        Rate::Auto => {
            let (hz, why, rows) = auto_rate(&mut client, &a, &stop)?;
            if !a.report.json {
                println!("robot: --rate-hz auto: {hz} Hz, {why}");
            }
            (hz, rows)
        }
    };
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let deadline = a.timeout;
    let mut arm = Arm { q: vec![0.0; a.dof] };
    let mut book = Book::new(a.exec.executor().with_limits(limits(&a)?));
    // The warm-up chunks are in the ledger (the server served them), never executed.
    book.rows = warm_up;
    let mut ages = Samples::default();
    // The last executed action and its chunk (observation tick), while ticks keep executing.
    let mut last: Option<(Vec<f32>, u64)> = None;
    let mut sent = 0u64;
    let mut retry_at = Instant::now();
    let start = Instant::now();
    let start_ns = monotonic_ns();
    let run_for = (!a.duration.is_zero()).then_some(a.duration);
    tracing::info!(rate_hz, instruction = %a.instruction, "robot running");
    let mut next_progress = start + PROGRESS_EVERY;
    let answered = |t: &Tally| t.ok + t.errors.values().sum::<u64>() + t.timeouts + t.server_gone;
    loop {
        book.tally.ticks += 1;
        let tick_deadline = start + period.mul_f64(book.tally.ticks as f64);
        // Until the next tick, wait for answers (woken by the server's event, so the
        // measured latency is not rounded up to the control period).
        loop {
            let now = Instant::now();
            let Some(left) = tick_deadline.checked_duration_since(now) else { break };
            if client.outstanding() == 0 {
                std::thread::sleep(left);
                break;
            }
            match client.wait(left, deadline) {
                Ok(Some(reply)) => book.take(reply, book.tally.ticks),
                Ok(None) => {}
                Err(ClientError::Timeout { .. }) => {
                    book.tally.timeouts += 1;
                    if book.warned.first("timeout") {
                        tracing::warn!(
                            after_ms = a.timeout.as_millis() as u64,
                            "request timed out (server busy, stopped or dead?); later ones are counted"
                        );
                    }
                }
                Err(ClientError::ServerGone { .. }) => {
                    book.tally.server_gone += 1;
                    if book.warned.first("server_gone") {
                        tracing::warn!(
                            "the policy server went away before answering; retrying (later ones are counted)"
                        );
                    }
                }
                Err(e) => return Err(e.into()),
            }
        }
        let finished = stop.load(Ordering::SeqCst)
            || run_for.is_some_and(|d| start.elapsed() >= d)
            || (a.requests > 0 && answered(&book.tally) >= a.requests);
        if finished {
            break;
        }
        // Execute this tick's action.
        let tick = book.tally.ticks;
        let now_ns = monotonic_ns();
        if let Some(due) = book.exec.next(tick) {
            arm.apply(&due.action);
            book.tally.executed += 1;
            let obs_tick = due.meant_tick - due.row as u64;
            if let Some((prev, prev_chunk)) = &last {
                let step = prev.iter().zip(&due.action).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt();
                let t = &mut book.tally;
                if *prev_chunk == obs_tick { &mut t.within_steps } else { &mut t.boundary_jumps }.push(step);
            }
            last = Some((due.action.clone(), obs_tick));
            if let Some(&capture) = book.captures.get(&obs_tick) {
                ages.record(now_ns.saturating_sub(capture));
                // Row r is meant for the r-th tick after the capture; a forecast's row 0 for
                // its tick, whose observation instant is taken mid-way through the tick before.
                let reference = match book.forecast_chunks.contains(&obs_tick) {
                    true => {
                        obs_tick.checked_sub(1).and_then(|t| book.ran_at(t)).map(|at| at + period.as_nanos() as u64 / 2)
                    }
                    false => Some(capture),
                };
                if let Some(r) = reference {
                    let ticks_since = (now_ns.saturating_sub(r) as f64 / period.as_nanos() as f64).floor() as i64;
                    book.timing_errors.push(ticks_since - due.row as i64);
                }
            }
        } else {
            book.tally.starved_ticks += 1;
            last = None;
        }
        book.ran(tick, now_ns);
        if !a.report.json && Instant::now() >= next_progress {
            next_progress += PROGRESS_EVERY;
            let q: Vec<String> = arm.q.iter().map(|v| format!("{v:+.3}")).collect();
            println!(
                "robot: {:>4.0} s: {} actions executed from {} chunks, arm at [{}]",
                start.elapsed().as_secs_f64(),
                book.tally.executed,
                book.tally.ok,
                q.join(", ")
            );
        }
        let next = tick + 1;
        let limit_reached = a.requests > 0 && sent >= a.requests;
        if client.outstanding() == 0
            && !limit_reached
            && wants_chunk(&a, &book, period, next)
            && Instant::now() >= retry_at
        {
            // --forecast: the arm after the rows queued until the answer is expected.
            let lead = book.lead_ticks(period);
            let proprio = match a.forecast {
                true => arm.after(&book.exec.leftover(next).into_iter().take(lead).collect::<Vec<_>>()),
                false => arm.q.clone(),
            };
            let mut q = ActQuery::new(&a.instruction, &proprio);
            q.noise_seed = a.noise_seed.map(|s| s.wrapping_add(sent));
            q.max_frame_age = a.max_frame_age;
            q.camera = &a.camera;
            q.heads = &a.heads;
            q.action_period = Some(period);
            // The tick at which the queued rows run out: the chunk is needed by then.
            let dry = next + book.exec.leftover(next).len() as u64;
            q.deadline_ns = Some(start_ns + (period.as_nanos() as u64) * dry);
            let prefix: Vec<f32>;
            if a.rtc {
                let leftover = book.exec.leftover(next);
                prefix = leftover.concat();
                // The ticks the answer takes, from the slowest recent round trip.
                let delay = book.lead_ticks(period).min(leftover.len());
                q.rtc = Some(RtcQuery {
                    prefix: &prefix,
                    prefix_dim: leftover.first().map_or(0, |r| r.len()),
                    delay,
                    execution_horizon: a.rtc_execution_horizon,
                    action_period: Some(period),
                    prefix_start_ns: Some(start_ns + (period.as_nanos() as u64) * next),
                });
            }
            match client.send(&q) {
                Ok(id) => {
                    sent += 1;
                    // Requests never answered (timed out, server gone) leave entries: keep
                    // those of the last 64 requests (one is outstanding at a time).
                    book.sent_proprio.retain(|k, _| k + 64 > id);
                    book.forecast_for.retain(|k, _| k + 64 > id);
                    book.sent_proprio.insert(id, proprio);
                    if a.forecast {
                        book.forecast_for.insert(id, next + lead as u64);
                    }
                }
                Err(ClientError::NoServer { .. }) => {
                    book.tally.no_server += 1;
                    retry_at = Instant::now() + Duration::from_millis(100);
                    if book.tally.no_server == 1 || book.tally.no_server.is_multiple_of(50) {
                        tracing::warn!("no policy server in namespace '{}'; retrying", a.ns.namespace);
                    }
                }
                Err(e) => return Err(e.into()),
            }
        }
    }
    // Do not lose an answer that is on its way.
    if client.outstanding() > 0 {
        match client.wait(deadline, deadline) {
            Ok(Some(reply)) => book.take(reply, book.tally.ticks + 1),
            Ok(None) | Err(ClientError::Timeout { .. }) => book.tally.timeouts += client.outstanding().max(1) as u64,
            Err(ClientError::ServerGone { .. }) => book.tally.server_gone += 1,
            Err(e) => return Err(e.into()),
        }
    }
    let elapsed = start.elapsed();
    if let Some(p) = &a.report.ledger {
        report::write_ledger(p, &book.rows)?;
    }
    if let Some(p) = &a.report.plot {
        report::write_svg(p, &format!("lmoe robot, namespace {}, {rate_hz} Hz", a.ns.namespace), &book.rows)?;
    }
    let table = report::stage_table(&book.rows);
    let age = ages.ms();
    let st = book.exec.stats().clone();
    let execution = Execution {
        mode: match (a.rtc, a.forecast) {
            (true, _) => "real-time chunking (aligned, latest)".into(),
            (false, true) => format!("{}, forecast proprio", a.exec.label()),
            (false, false) => a.exec.label(),
        },
        delay_ticks: TickPcts::of(&book.delays),
        timing_error_ticks: TickPcts::of(&book.timing_errors),
        chunks_late: st.late,
        chunks_non_finite: st.non_finite,
        clamped_rows: st.clamped,
        rtc_inpainted_chunks: book.tally.inpainted,
        rtc_held_rows: book.tally.held_rows,
        boundary_jump_p50: median(&book.tally.boundary_jumps),
        within_step_p50: median(&book.tally.within_steps),
    };
    if a.report.json {
        let r = RobotReport {
            elapsed_s: elapsed.as_secs_f64(),
            rate_hz,
            requests_sent: sent,
            ok: book.tally.ok,
            errors: book.tally.errors.clone(),
            timeouts: book.tally.timeouts,
            server_gone: book.tally.server_gone,
            no_server: book.tally.no_server,
            ticks: book.tally.ticks,
            executed_actions: book.tally.executed,
            starved_ticks: book.tally.starved_ticks,
            versions_backwards: book.versions_backwards,
            stages_ms: table.iter().cloned().collect(),
            observation_age_at_execution_ms: age,
            execution,
        };
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "robot: {:.1} s at {} Hz: {} requests, {} ok, {} errors {:?}, {} timeouts, {} server gone, {} ticks without a server",
            elapsed.as_secs_f64(),
            rate_hz,
            sent,
            book.tally.ok,
            book.tally.errors.values().sum::<u64>(),
            book.tally.errors,
            book.tally.timeouts,
            book.tally.server_gone,
            book.tally.no_server
        );
        println!(
            "robot: executed {} actions in {} ticks; {} ticks ran dry (no action queued: before the first chunk, or while the policy was slower than a chunk lasts)",
            book.tally.executed, book.tally.ticks, book.tally.starved_ticks
        );
        print!("{}", report::format_table(&table));
        println!(
            "{:<24} {:>6} {:>10.3} {:>10.3} {:>10.3} {:>10.3}",
            "obs age at execution", age.n, age.p50, age.p95, age.p99, age.max
        );
        let (d, e) = (&execution.delay_ticks, &execution.timing_error_ticks);
        println!(
            "robot: {}: d (ticks consumed before a chunk arrived) p50 {} p99 {} max {}; action timing error p50 {} p99 {} ticks; {} chunks dropped late, {} non-finite, {} rows clamped",
            execution.mode, d.p50, d.p99, d.max, e.p50, e.p99, execution.chunks_late, execution.chunks_non_finite, execution.clamped_rows
        );
        println!(
            "robot: chunk boundaries: jump p50 {:.4} against a within-chunk step p50 {:.4} ({} switches)",
            execution.boundary_jump_p50,
            execution.within_step_p50,
            book.tally.boundary_jumps.len()
        );
        if a.rtc {
            println!(
                "robot: real-time chunking: {} chunks inpainted with the queued rows, {} rows held",
                execution.rtc_inpainted_chunks, execution.rtc_held_rows
            );
        }
        if execution.chunks_late > 0 {
            println!(
                "robot: {} chunks arrived after their last row ({} rows at {} Hz): the policy is slower than a chunk lasts; a lower --rate-hz, a faster model, or --no-align (run them late, as before)",
                execution.chunks_late, book.horizon, rate_hz
            );
        }
    }
    Ok(())
}

/// How often the robot prints its progress (without `--json`).
const PROGRESS_EVERY: Duration = Duration::from_secs(5);
