//! `lmoe robot`: a simulated arm with a fixed-rate control loop. It sends proprioception
//! and the instruction, executes each chunk step by step, asks for the next chunk early
//! enough not to run dry given the measured latency, and reports latency per stage, the
//! age of the observation behind each executed action, errors and timeouts.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use clap::Args;
use lmoe_client::{monotonic_ns, ActQuery, ClientError, Peer, PolicyClient, Reply};
use lmoe_schema::Status;

use lmoe_tools::pct::Samples;
use lmoe_tools::robot::RobotReport;

use crate::report::{self, LedgerRow};

#[derive(Args, Debug, Clone)]
pub struct Robot {
    #[command(flatten)]
    pub file: crate::settings::ConfigFile,
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    #[arg(long, default_value = "pick up the red block and place it in the bowl")]
    pub instruction: String,
    /// Control loop rate.
    #[arg(long, default_value_t = 50.0)]
    pub rate_hz: f64,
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
    #[command(flatten)]
    pub wait: crate::args::WaitArgs,
    #[command(flatten)]
    pub report: report::ReportArgs,
}

/// The simulated arm: each joint tracks its commanded position with a first-order lag.
struct Arm {
    q: Vec<f32>,
}

impl Arm {
    fn apply(&mut self, action: &[f32]) {
        for (q, a) in self.q.iter_mut().zip(action) {
            if a.is_finite() {
                *q += 0.2 * (a.clamp(-10.0, 10.0) - *q);
            }
        }
    }
}

#[derive(Default)]
struct Tally {
    ok: u64,
    errors: BTreeMap<String, u64>,
    timeouts: u64,
    /// Requests whose server went away (killed, stopped) before answering.
    server_gone: u64,
    no_server: u64,
    starved_ticks: u64,
    executed: u64,
    ticks: u64,
}

/// Everything the robot learns from answers: the ledger, the tally, the actions to execute
/// and the recent latencies that decide when to ask again.
#[derive(Default)]
struct Book {
    tally: Tally,
    rows: Vec<LedgerRow>,
    /// The proprioception sent with each outstanding request, for the ledger.
    sent_proprio: HashMap<u64, Vec<f32>>,
    recent: VecDeque<Duration>,
    /// Actions left to execute, with the capture time of the frame they came from.
    queue: VecDeque<(Vec<f32>, u64)>,
    last_version: u64,
    versions_backwards: u64,
}

impl Book {
    /// Record an answer; an OK chunk replaces what is left of the old one.
    fn take(&mut self, reply: Reply) {
        let c = &reply.chunk;
        let mut row = LedgerRow::from_chunk(c, reply.status.name(), reply.received_ns);
        row.proprio = self.sent_proprio.remove(&c.request_id).unwrap_or_default();
        if reply.status == Status::Ok {
            self.tally.ok += 1;
            if c.checkpoint_version < self.last_version {
                self.versions_backwards += 1;
            }
            self.last_version = c.checkpoint_version;
            let e2e = Duration::from_nanos(reply.received_ns.saturating_sub(c.stamps.request_sent_ns));
            self.recent.push_back(e2e);
            if self.recent.len() > 16 {
                self.recent.pop_front();
            }
            // A fresh observation supersedes what is left of the old chunk.
            self.queue.clear();
            for r in c.action_rows().unwrap_or_default().iter().take(c.n_action_steps as usize) {
                self.queue.push_back((r.to_vec(), c.stamps.capture_ns));
            }
        } else {
            *self.tally.errors.entry(reply.status.name().to_string()).or_default() += 1;
            tracing::warn!(status = reply.status.name(), error = c.error_text(), "request refused");
        }
        self.rows.push(row);
    }
}

pub fn run(a: Robot, stop: Arc<AtomicBool>) -> Result<()> {
    a.file.log();
    if !(a.rate_hz > 0.0 && a.rate_hz <= 2000.0) {
        bail!("--rate-hz {}: expected 0 < rate <= 2000", a.rate_hz);
    }
    let peer = Peer::new(&a.ns.namespace, "robot")?;
    peer.cleanup_dead_nodes();
    let mut client = PolicyClient::new(&peer)?;
    a.wait.apply("robot")?;
    client.set_wait_mode(a.wait.wait);
    let period = Duration::from_secs_f64(1.0 / a.rate_hz);
    let deadline = a.timeout;
    let mut arm = Arm { q: vec![0.0; a.dof] };
    let mut book = Book::default();
    let mut ages = Samples::default();
    let mut sent = 0u64;
    let mut retry_at = Instant::now();
    let start = Instant::now();
    let run_for = (!a.duration.is_zero()).then_some(a.duration);
    tracing::info!(rate_hz = a.rate_hz, instruction = %a.instruction, "robot running");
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
                Ok(Some(reply)) => book.take(reply),
                Ok(None) => {}
                Err(ClientError::Timeout { .. }) => {
                    book.tally.timeouts += 1;
                    tracing::warn!(
                        after_ms = a.timeout.as_millis() as u64,
                        "request timed out (server busy, stopped or dead?)"
                    );
                }
                Err(ClientError::ServerGone { .. }) => {
                    book.tally.server_gone += 1;
                    tracing::warn!("the policy server went away before answering; retrying");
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
        // Execute one action per tick.
        if let Some((act, capture_ns)) = book.queue.pop_front() {
            arm.apply(&act);
            book.tally.executed += 1;
            ages.record(monotonic_ns().saturating_sub(capture_ns));
        } else {
            book.tally.starved_ticks += 1;
        }
        // Ask early enough that the next chunk lands before the queue runs dry.
        let lat = book.recent.iter().max().copied().unwrap_or(Duration::ZERO);
        let left = period.mul_f64(book.queue.len() as f64);
        let limit_reached = a.requests > 0 && sent >= a.requests;
        if client.outstanding() == 0
            && !limit_reached
            && left <= lat.mul_f64(1.2) + period
            && Instant::now() >= retry_at
        {
            let mut q = ActQuery::new(&a.instruction, &arm.q);
            q.noise_seed = a.noise_seed.map(|s| s.wrapping_add(sent));
            q.max_frame_age = a.max_frame_age;
            match client.send(&q) {
                Ok(id) => {
                    sent += 1;
                    book.sent_proprio.insert(id, arm.q.clone());
                }
                Err(ClientError::NoServer { .. }) => {
                    book.tally.no_server += 1;
                    retry_at = Instant::now() + Duration::from_millis(100);
                    if book.tally.no_server == 1 || book.tally.no_server % 50 == 0 {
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
            Ok(Some(reply)) => book.take(reply),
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
        report::write_svg(p, &format!("lmoe robot, namespace {}, {:.0} Hz", a.ns.namespace, a.rate_hz), &book.rows)?;
    }
    let table = report::stage_table(&book.rows);
    let age = ages.ms();
    if a.report.json {
        let r = RobotReport {
            elapsed_s: elapsed.as_secs_f64(),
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
        };
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "robot: {:.1} s at {:.0} Hz: {} requests, {} ok, {} errors {:?}, {} timeouts, {} server gone, {} ticks without a server",
            elapsed.as_secs_f64(),
            a.rate_hz,
            sent,
            book.tally.ok,
            book.tally.errors.values().sum::<u64>(),
            book.tally.errors,
            book.tally.timeouts,
            book.tally.server_gone,
            book.tally.no_server
        );
        println!(
            "robot: executed {} actions in {} ticks; {} ticks ran dry (no action left: the policy is slower than the chunk lasts)",
            book.tally.executed, book.tally.ticks, book.tally.starved_ticks
        );
        print!("{}", report::format_table(&table));
        println!(
            "{:<24} {:>6} {:>10.3} {:>10.3} {:>10.3} {:>10.3}",
            "obs age at execution", age.n, age.p50, age.p95, age.p99, age.max
        );
    }
    Ok(())
}
