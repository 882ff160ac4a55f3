//! The robot's books: the simulated arm, the executor and its queue, the tallies a report
//! is made of.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::time::Duration;

use lmoe_client::exec::{Executor, Offer};
use lmoe_client::Reply;
use lmoe_schema::Status;

use crate::report::LedgerRow;

use super::{Once, MAX_HORIZON_TICKS};

/// The simulated arm: each joint tracks its commanded position with a first-order lag.
pub(super) struct Arm {
    pub(super) q: Vec<f32>,
}

impl Arm {
    /// Where `rows` take the arm from here.
    pub(super) fn after(&self, rows: &[&[f32]]) -> Vec<f32> {
        let mut a = Arm { q: self.q.clone() };
        rows.iter().for_each(|r| a.apply(r));
        a.q
    }

    pub(super) fn apply(&mut self, action: &[f32]) {
        for (q, a) in self.q.iter_mut().zip(action) {
            if a.is_finite() {
                *q += 0.2 * (a.clamp(-10.0, 10.0) - *q);
            }
        }
    }
}

#[derive(Default)]
pub(super) struct Tally {
    pub(super) ok: u64,
    pub(super) errors: BTreeMap<String, u64>,
    pub(super) timeouts: u64,
    /// Requests whose server went away (killed, stopped) before answering.
    pub(super) server_gone: u64,
    pub(super) no_server: u64,
    pub(super) starved_ticks: u64,
    pub(super) executed: u64,
    pub(super) ticks: u64,
    /// OK chunks inpainted with a prefix (`--rtc`), and their held rows.
    pub(super) inpainted: u64,
    pub(super) held_rows: u64,
    /// Steps between consecutive executed actions: at a switch of chunk, and within one.
    pub(super) boundary_jumps: Vec<f32>,
    pub(super) within_steps: Vec<f32>,
}

/// Everything the robot learns from answers: the ledger, the tally, the actions to execute
/// and the recent latencies that decide when to ask again.
pub(super) struct Book {
    pub(super) tally: Tally,
    pub(super) rows: Vec<LedgerRow>,
    /// The proprioception sent with each outstanding request, for the ledger.
    pub(super) sent_proprio: HashMap<u64, Vec<f32>>,
    pub(super) recent: VecDeque<Duration>,
    /// `d` of the recent chunks taken, the delay the next request should expect.
    pub(super) recent_delays: VecDeque<u64>,
    /// `d` of every OK chunk, taken or late.
    pub(super) delays: Vec<i64>,
    pub(super) timing_errors: Vec<i64>,
    /// The queue of planned actions.
    pub(super) exec: Executor,
    /// The capture time of each queued chunk, by its observation tick.
    pub(super) captures: HashMap<u64, u64>,
    /// `--forecast`: the tick each outstanding request's forecast is for, by request id.
    pub(super) forecast_for: HashMap<u64, u64>,
    /// The observation ticks of queued chunks asked from a forecast.
    pub(super) forecast_chunks: HashSet<u64>,
    /// The recent ticks and when each ran (CLOCK_MONOTONIC ns), oldest first.
    pub(super) tick_log: VecDeque<(u64, u64)>,
    /// Rows of the last chunk (its horizon), for --request-threshold.
    pub(super) horizon: usize,
    /// Rows of a chunk the robot means to execute (the chunk's n_action_steps).
    pub(super) steps: usize,
    pub(super) last_version: u64,
    pub(super) versions_backwards: u64,
    pub(super) warned: Once,
}

impl Book {
    pub(super) fn new(exec: Executor) -> Self {
        Self {
            tally: Tally::default(),
            rows: Vec::new(),
            sent_proprio: HashMap::new(),
            recent: VecDeque::new(),
            recent_delays: VecDeque::new(),
            delays: Vec::new(),
            timing_errors: Vec::new(),
            exec,
            captures: HashMap::new(),
            forecast_for: HashMap::new(),
            forecast_chunks: HashSet::new(),
            tick_log: VecDeque::new(),
            horizon: 0,
            steps: 0,
            last_version: 0,
            versions_backwards: 0,
            warned: Once::default(),
        }
    }

    /// The ticks the next answer is expected to take: the slowest recent round trip.
    pub(super) fn lead_ticks(&self, period: Duration) -> usize {
        let rt = self.recent.iter().max().copied().unwrap_or(Duration::ZERO);
        rt.as_nanos().div_ceil(period.as_nanos().max(1)) as usize
    }

    /// When tick `t` ran, if it is still in the log.
    pub(super) fn ran_at(&self, t: u64) -> Option<u64> {
        self.tick_log.iter().rev().find(|(k, _)| *k == t).map(|(_, at)| *at)
    }

    /// The first tick that ran after `ns` (the tick a chunk's row 0 is meant for), from the
    /// ticks that actually ran; `next` when none has since.
    pub(super) fn tick_after(&self, ns: u64, next: u64) -> u64 {
        match self.tick_log.iter().rev().find(|(_, at)| *at <= ns) {
            Some((t, _)) => t + 1,
            // Older than the log: as old as its oldest tick (the chunk is late anyway).
            None => self.tick_log.front().map_or(next, |(t, _)| *t),
        }
    }

    /// Record that tick `t` ran now.
    pub(super) fn ran(&mut self, t: u64, now_ns: u64) {
        self.tick_log.push_back((t, now_ns));
        if self.tick_log.len() > 512 {
            self.tick_log.pop_front();
        }
    }

    /// Record an answer; an OK chunk joins the queue from row `d` (aligned) or replaces it
    /// (unaligned). `next_tick` is the tick that runs next.
    pub(super) fn take(&mut self, reply: Reply, next_tick: u64) {
        let c = &reply.chunk;
        let mut row = LedgerRow::from_chunk(c, reply.status.name(), reply.received_ns);
        row.proprio = self.sent_proprio.remove(&c.request_id).unwrap_or_default();
        if reply.status == Status::Ok {
            self.tally.ok += 1;
            if let Some(info) = reply.rtc.filter(|i| i.prefix_rows > 0) {
                self.tally.inpainted += 1;
                self.tally.held_rows += info.delay as u64;
            }
            if c.checkpoint_version < self.last_version {
                self.versions_backwards += 1;
            }
            self.last_version = c.checkpoint_version;
            self.recent.push_back(reply.round_trip());
            if self.recent.len() > 16 {
                self.recent.pop_front();
            }
            let rows = c.action_rows().unwrap_or_default();
            let capture = c.stamps.capture_ns;
            let forecast = self.forecast_for.remove(&c.request_id);
            let obs_tick = forecast.unwrap_or_else(|| self.tick_after(capture, next_tick));
            self.horizon = rows.len();
            self.steps = c.n_action_steps as usize;
            match self.exec.offer(&rows, self.steps, obs_tick, next_tick) {
                Offer::Taken { delay } => {
                    row.delay_ticks = Some(delay);
                    self.delays.push(delay as i64);
                    self.recent_delays.push_back(delay);
                    if self.recent_delays.len() > 8 {
                        self.recent_delays.pop_front();
                    }
                    self.captures.retain(|t, _| *t + MAX_HORIZON_TICKS >= obs_tick);
                    self.captures.insert(obs_tick, capture);
                    self.forecast_chunks.retain(|t| *t + MAX_HORIZON_TICKS >= obs_tick);
                    if forecast.is_some() {
                        self.forecast_chunks.insert(obs_tick);
                    }
                }
                Offer::Late { delay } => {
                    row.delay_ticks = Some(delay);
                    self.delays.push(delay as i64);
                    row.dropped = "late".into();
                    if self.warned.first("late") {
                        tracing::warn!(
                            delay,
                            horizon = rows.len(),
                            "a chunk arrived after its last row: dropped (later ones are counted in the report)"
                        );
                    }
                }
                Offer::NonFinite => {
                    row.dropped = "non_finite".into();
                    if self.warned.first("non_finite") {
                        tracing::warn!("a chunk with a non-finite value: never executed (later ones are counted)");
                    }
                }
            }
        } else {
            *self.tally.errors.entry(reply.status.name().to_string()).or_default() += 1;
            if self.warned.first(reply.status.name()) {
                tracing::warn!(
                    status = reply.status.name(),
                    error = c.error_text(),
                    "request refused (later refusals are counted in the report)"
                );
            }
        }
        self.rows.push(row);
    }
}
