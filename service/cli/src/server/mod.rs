//! `lmoe serve`: the policy server. One thread waits on an iceoryx2 WaitSet, takes the
//! newest frame straight out of shared memory, validates each request and answers every
//! one with a status. Checkpoints are swapped by a background loader (see [`live`]).

pub mod admission;
mod args;
mod control;
mod due;
mod inference;
pub mod live;
mod logged;
pub mod metrics;
pub mod record;
mod refusal;
mod respond;
mod rtc;

pub use args::Serve;
use inference::{spawn_inference, DoneBatch, InFlight, Job, Prepared};
use logged::Logged;
pub use refusal::Refusal;
use respond::Filled;

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use anyhow::{Context, Result};
use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::prelude::*;
use lmoe_client::server::{drain_wake, ActiveAct, ActiveControl, Intake, ServerPorts};
use lmoe_client::wait::Step;
use lmoe_client::{monotonic_ns, Peer};
use lmoe_model::Engine;
use lmoe_schema::services::WAKE_INTERNAL;
use lmoe_schema::{Counters, RtcInfo, Status};

use live::Models;

struct Server {
    ports: ServerPorts,
    models: Models,
    counters: Counters,
    started_ns: u64,
    max_frame_age_ns: u64,
    /// Swap requests waiting for their load to end, by ticket.
    pending_swaps: Vec<(u64, ActiveControl)>,
    watch: Option<PathBuf>,
    watch_seen: Option<(PathBuf, SystemTime)>,
    noise_counter: u64,
    /// Received act requests not yet answered, in arrival order. iceoryx2 bounds how many
    /// of one client's requests the server may hold (ACT_MAX_ACTIVE_PER_CLIENT).
    waiting: VecDeque<ActiveAct>,
    /// Peer-caused warnings, rate-limited.
    logged: Logged,
    /// The inference thread: steps go in, finished steps come back (it wakes the loop).
    jobs: mpsc::Sender<Vec<Job>>,
    results: mpsc::Receiver<DoneBatch>,
    /// The batch the inference thread is computing (empty: it is idle), in its order.
    busy: Vec<InFlight>,
    /// `--max-batch` and `--batch-window`.
    batching: (usize, Duration),
    /// When the oldest waiting request arrived (the batch window counts from it).
    oldest_waiting: Option<Instant>,
    /// When each client was last given a step, for round robin.
    turns: HashMap<UniqueClientId, u64>,
    turn: u64,
    /// The clients given a step in this round: a client waits for the others' turns before
    /// its next step, whatever deadlines they say.
    round: std::collections::HashSet<UniqueClientId>,
    /// Per head set: answered requests and, of those with a deadline, the misses.
    head_stats: HashMap<String, (u64, u64)>,
    /// `--metrics`: the Prometheus series this loop keeps up to date.
    metrics: Option<metrics::Metrics>,
    /// `--record`: the recording thread's handle.
    recorder: Option<record::Recorder>,
    /// `--wait hybrid`: when the next request or finished step is due.
    due: due::Due<UniqueClientId>,
}

pub fn run(a: Serve, stop: Arc<AtomicBool>) -> Result<()> {
    let (mut s, listener) = start(&a)?;
    s.serve(&a, &listener, &stop)?;
    s.close();
    Ok(())
}

/// Everything before the first request: the flags checked, the models loaded and warmed
/// up, the services created, the inference thread, metrics and recorder started.
fn start(a: &Serve) -> Result<(Server, lmoe_client::ports::IpcListener)> {
    a.file.log();
    // Bad camera names and placements are refused before anything is loaded or created.
    lmoe_client::server::check_cameras(&a.cameras).context("--cameras")?;
    let allowed = crate::placement::allowed_cpus();
    a.placement.check(&allowed)?;
    // A recording directory in use is refused before anything is loaded or created.
    let recorder = match &a.record.record {
        Some(dir) => {
            let base = record::Sidecar::new(
                &a.ns.namespace,
                &a.model.backbone.to_string(),
                (a.model.backbone_precision.name(), a.model.heads_precision.name()),
                &a.model.device,
            );
            // With named cameras, every followed stream is recorded beside the model's view.
            let streams = match a.cameras.is_empty() {
                true => Vec::new(),
                false => std::iter::once(String::new()).chain(a.cameras.iter().cloned()).collect(),
            };
            let r = record::Recorder::start(&a.record, dir, base, streams)?;
            tracing::info!(dir = %dir.display(), "recording every OK chunk and its observation");
            Some(r)
        }
        None => None,
    };
    if let Some(b) = a.rtc_guidance.filter(|b| !(b.is_finite() && *b >= 0.0)) {
        anyhow::bail!("--rtc-guidance {b}: a finite value >= 0");
    }
    crate::models::check_head_sets(&a.model.checkpoints)?;
    let heads_precision = a.model.heads_precision;
    if a.rtc_guidance.is_some() && heads_precision != lmoe_model::Precision::F32 {
        anyhow::bail!(
            "--heads-precision {} with --rtc-guidance: the guidance form differentiates f32 heads; use f32 heads with it",
            heads_precision.name()
        );
    }
    let backbone = a.model.load_backbone()?;
    tracing::info!(backbone = %backbone.source, precision = %backbone.precision(), "backbone resident");
    let mut sets = Vec::new();
    for (i, c) in a.model.checkpoints.iter().enumerate() {
        let mut policy =
            crate::models::load_policy(&c.checkpoint, &backbone).with_context(|| format!("head set '{}'", c.name))?;
        crate::models::set_heads_precision(&mut policy, heads_precision)?;
        let guide = match a.rtc_guidance {
            Some(_) => Some(crate::models::load_policy_in(&c.checkpoint, &backbone, lmoe_model::Mode::Differentiable)?),
            None => None,
        };
        let hash = format!("{:016x}", policy.content_hash);
        let precision = policy.heads_precision();
        tracing::info!(heads = %c.name, checkpoint = %policy.source, hash, version = i + 1, %precision, "head set");
        sets.push(live::HeadSet { name: c.name.clone(), policy, guide });
    }
    let engine = Arc::new(Engine::new(backbone, a.text_cache));

    let peer = Peer::new(&a.ns.namespace, "server")?;
    // The ports of a dead server must be gone before this one creates its own.
    let cleaned = peer.cleanup_dead_nodes_now(Duration::from_secs(5)).unwrap_or_else(|| {
        tracing::warn!("the dead-node clean-up did not finish in 5 s; starting without it");
        0
    });
    if cleaned > 0 {
        tracing::info!(cleaned, "removed resources of dead nodes");
    }
    // The loader wakes the loop through the server's own wake-up event.
    let ns = a.ns.namespace.clone();
    let on_done: Arc<dyn Fn() + Send + Sync> = Arc::new(move || {
        if let Ok(p) = Peer::new(&ns, "loader") {
            if let Ok(n) = p.server_wake().and_then(|s| {
                s.notifier_builder().create().map_err(|e| lmoe_client::ClientError::Ipc {
                    op: "loader notifier".into(),
                    detail: format!("{e:?}"),
                })
            }) {
                let _ = n.notify_with_custom_event_id(EventId::new(WAKE_INTERNAL));
            }
        }
    });
    let mut models = Models::new(engine, sets, a.rtc_guidance, a.checkpoint_dir.clone(), on_done)
        .context("warm-up of the start-up checkpoints")?;
    models.load_pause = a.test_load_pause;
    models.heads_precision = heads_precision;
    models.loader_cpus = a.placement.compute_cpus.clone().map(|c| (c, allowed.clone()));
    // The warm-up has started the compute workers (the pools the matrix products run on):
    // each takes the compute placement; a pool made later inherits it from the inference
    // thread.
    let workers = crate::placement::place_unnamed_threads(|t| a.placement.place_compute(t, &allowed))?;
    tracing::debug!(workers, "compute workers placed");
    let (ports, listener) = ServerPorts::open(peer, &a.cameras)?;
    let inference = (a.placement.clone(), allowed.clone());
    let (jobs, results) = spawn_inference(models.engine.clone(), &a.ns.namespace, a.test_step_delay, inference)?;
    let metrics = match a.metrics {
        Some(addr) => {
            let (m, bound) = metrics::Metrics::serve(addr)?;
            if !bound.ip().is_loopback() {
                tracing::warn!(%bound, "metrics listen beyond this machine (no authentication)");
            }
            println!("lmoe serve: metrics on http://{bound}/metrics");
            Some(m)
        }
        None => None,
    };
    for d in &ports.differences {
        tracing::warn!("adopted a service another process created: {d}");
    }
    let mut s = Server {
        ports,
        models,
        counters: Counters { dead_nodes_cleaned: cleaned, ..Default::default() },
        started_ns: monotonic_ns(),
        max_frame_age_ns: u64::try_from(a.max_frame_age.as_nanos()).unwrap_or(u64::MAX),
        pending_swaps: Vec::new(),
        watch: a.watch.clone(),
        watch_seen: None,
        noise_counter: 0,
        waiting: VecDeque::new(),
        logged: Logged::default(),
        jobs,
        results,
        busy: Vec::new(),
        batching: (usize::from(a.max_batch), a.batch_window),
        oldest_waiting: None,
        turns: HashMap::new(),
        turn: 0,
        round: Default::default(),
        head_stats: HashMap::new(),
        metrics,
        recorder: None,
        due: due::Due::default(),
    };
    if let Some(r) = recorder {
        for (live, c) in s.models.all_live().iter().zip(&a.model.checkpoints) {
            r.checkpoint(
                live.version,
                live.hash,
                crate::models::checkpoint_arg(&live.policy, &c.checkpoint.to_string()),
            );
        }
        s.recorder = Some(r);
    }
    Ok((s, listener))
}

impl Server {
    /// The loop: wait as `--wait` says, then one round, until `stop`.
    fn serve(&mut self, a: &Serve, listener: &lmoe_client::ports::IpcListener, stop: &AtomicBool) -> Result<()> {
        let ws = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| anyhow::anyhow!("creating the WaitSet: {e:?}"))?;
        let _wake = ws.attach_notification(listener).map_err(|e| anyhow::anyhow!("attaching to the WaitSet: {e:?}"))?;
        let tick = ws
            .attach_interval(a.tick.max(Duration::from_millis(10)))
            .map_err(|e| anyhow::anyhow!("attaching the tick: {e:?}"))?;
        let allowed = crate::placement::allowed_cpus();
        a.wait.apply("server")?;
        a.placement.enter_control(&allowed)?;
        tracing::info!(threads = %crate::placement::summary(std::process::id()), "placement");
        let mode = a.wait.wait;
        let budget = match mode {
            lmoe_client::WaitMode::Hybrid { budget } => budget,
            _ => Duration::ZERO,
        };
        tracing::info!(namespace = %a.ns.namespace, "serving; SYNTHETIC models are random weights, not a trained policy");
        println!("lmoe serve: ready (namespace {})", a.ns.namespace);

        while !stop.load(Ordering::SeqCst) {
            let mut ticked = false;
            // Requests waiting and the inference thread idle: only look for ticks; else wait as
            // `--wait` says: asleep until woken (a frame, a request, control, a finished step or
            // load, the tick), spinning, or asleep until the next message is due.
            let now = Instant::now();
            let (ready, window) = match self.batch_due(now) {
                Some(d) if d.is_zero() => (true, None),
                d => (false, d),
            };
            let step = mode.step(now, self.due.next(now, budget));
            let spin = !ready && step == Step::Spin;
            let timeout = match step {
                _ if ready => Duration::ZERO,
                Step::Spin => Duration::ZERO,
                Step::Sleep(until) => match (until, window) {
                    (Some(u), Some(w)) => u.min(w),
                    (u, w) => u.or(w).unwrap_or(Duration::from_secs(3600)),
                },
            };
            let r = ws.wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&tick) {
                        ticked = true;
                    }
                    CallbackProgression::Continue
                },
                timeout,
            );
            if let Err(e) = r {
                // A signal during the wait can surface as an error on some kernels.
                tracing::debug!(error = ?e, "wait interrupted");
            }
            if stop.load(Ordering::SeqCst) {
                break;
            }
            if let Err(e) = drain_wake(listener) {
                self.counters.ipc_errors += 1;
                self.logged.warn("draining wake-up events", &e);
            }
            self.round(ticked);
            if spin {
                lmoe_client::wait::spin_pause();
            }
            // The counters series follow the housekeeping tick (reading them walks the heap and
            // janitor state); responses and stages are recorded as they are sent.
            if let (true, Some(m)) = (ticked, &self.metrics) {
                m.counters(&self.counters_now(), self.models.live().version);
                m.versions(self.models.all_live().iter().map(|l| (l.heads.as_str(), l.version)));
            }
        }
        Ok(())
    }

    /// Stop: answer what waits, close the recording, log the totals.
    fn close(mut self) {
        self.shutdown();
        if let Some(r) = self.recorder.take() {
            match r.finish() {
                Ok(sc) => {
                    tracing::info!(rows = sc.rows, dropped = sc.dropped, stopped = ?sc.stopped, "recording closed")
                }
                Err(e) => tracing::warn!("the recording could not be closed: {e:#}"),
            }
        }
        tracing::info!(
            requests = self.counters.requests,
            ok = self.counters.responses_ok,
            errors = self.counters.responses_error,
            "stopped"
        );
    }
}

impl Server {
    fn drain_frames(&mut self) {
        let n = self.ports.drain_frames(monotonic_ns());
        self.counters.frames_received += n.received;
        self.counters.bad_frames += n.bad;
        if n.errors > 0 {
            self.counters.ipc_errors += n.errors;
            self.logged.warn("receiving frames", &"iceoryx2 receive error");
        }
    }

    /// Handle everything that is ready: frames, finished loads, control, new requests, a
    /// finished step; then give the inference thread the next request.
    fn round(&mut self, ticked: bool) {
        self.drain_frames();
        for d in self.models.finished() {
            self.finish_swap(d);
        }
        self.take_control();
        self.take_acts();
        while let Ok(batch) = self.results.try_recv() {
            self.due.step_done(Instant::now());
            for (f, done) in std::mem::take(&mut self.busy).into_iter().zip(batch) {
                let outcome = done.and_then(|(out, start, end)| Filled::new(&f.header, out, start, end));
                let observation = match (&outcome, f.observed) {
                    (Ok(filled), Some(o)) => Some(filled.observation(o, &f.live)),
                    _ => None,
                };
                let delivered = self.respond(&f.req, &f.live, f.received, f.rtc, &f.cameras, outcome);
                if let (Some(r), Some(mut obs), Some(stamps)) = (&self.recorder, observation, delivered) {
                    obs.request_id = f.req.payload().request_id;
                    obs.stamps = stamps.as_array();
                    r.record(obs);
                }
            }
        }
        self.dispatch();
        self.counters.requests_waiting = (self.waiting.len() + self.busy.len()) as u64;
        if ticked {
            let n = self.ports.cleanup_dead_nodes();
            if n > 0 {
                tracing::info!(cleaned = n, "removed resources of dead nodes");
                self.counters.dead_nodes_cleaned += n;
            }
            self.poll_watch();
        }
    }

    /// How long until the next batch should go to the inference thread: `Some(0)` now,
    /// `None` when nothing waits or it is busy. With `--max-batch` N above 1 and a batch
    /// window, fewer than N waiting requests wait for more until the window since the oldest
    /// has passed.
    fn batch_due(&self, now: Instant) -> Option<Duration> {
        if !self.busy.is_empty() || self.waiting.is_empty() {
            return None;
        }
        let (max, window) = self.batching;
        if max <= 1 || window.is_zero() || self.waiting.len() >= max {
            return Some(Duration::ZERO);
        }
        let since = self.oldest_waiting.map_or(window, |t| now.saturating_duration_since(t));
        Some(window.saturating_sub(since))
    }

    /// The next request to compute: in rounds, each client with waiting requests is given one
    /// step per round (its oldest request), so no client, however many requests it sends or
    /// however early its deadlines, can delay another by more than one step of its own per
    /// round; within a round the earliest deadline goes first (requests without one last),
    /// then the client served least recently.
    fn next_waiting(&mut self) -> Option<usize> {
        let pick = |s: &Self| {
            let mut seen = std::collections::HashSet::new();
            (0..s.waiting.len())
                .filter(|&i| seen.insert(s.waiting[i].origin()))
                .filter(|&i| !s.round.contains(&s.waiting[i].origin()))
                .min_by_key(|&i| {
                    let r = &s.waiting[i];
                    (deadline_of(r).unwrap_or(u64::MAX), s.turns.get(&r.origin()).copied().unwrap_or(0), i)
                })
        };
        if let Some(i) = pick(self) {
            return Some(i);
        }
        // Every waiting client has had its step in this round: the next round begins.
        self.round.clear();
        pick(self)
    }

    /// While the inference thread is idle (and the batch is due), take up to `--max-batch`
    /// waiting requests in the order [`next_waiting`](Self::next_waiting) gives, admit them
    /// and hand them over as one batch; refused requests are answered at once.
    fn dispatch(&mut self) {
        if self.batch_due(Instant::now()).is_none_or(|d| !d.is_zero()) {
            return;
        }
        let mut batch = Vec::new();
        while batch.len() < self.batching.0 {
            let Some(i) = self.next_waiting() else {
                break;
            };
            let req = self.waiting.remove(i).expect("index in range");
            self.turn += 1;
            self.turns.insert(req.origin(), self.turn);
            self.round.insert(req.origin());
            if self.turns.len() > 4 * lmoe_schema::services::ACT_MAX_CLIENTS {
                let waiting: std::collections::HashSet<_> = self.waiting.iter().map(|r| r.origin()).collect();
                self.turns.retain(|o, _| waiting.contains(o));
                self.round.retain(|o| waiting.contains(o));
            }
            if !req.is_connected() {
                self.counters.requests_abandoned += 1;
                continue;
            }
            // Frames that arrived since: admission looks at the newest.
            self.drain_frames();
            let received = monotonic_ns();
            // The head set the request names (a name that breaks the wire's rule is refused by
            // `prepare`'s checks, computing nothing).
            let p = req.payload();
            let heads = lmoe_schema::read_text(&p.heads, p.heads_len, "heads").unwrap_or("");
            let heads = if lmoe_schema::validate_heads(heads).is_ok() { heads } else { "" };
            let (live, named) = match self.models.live_named(heads) {
                Ok(l) => (l, Ok(())),
                Err(e) => (self.models.live(), Err(e)),
            };
            match named.and_then(|()| self.prepare(&req, received, &live)) {
                Ok(Prepared { job, header, observed, rtc, cameras }) => {
                    batch.push((job, InFlight { req, live, received, header, observed, rtc, cameras }));
                }
                Err(e) => {
                    let rtc = RtcInfo::default();
                    let cameras = self.cameras_for(&req);
                    self.respond(&req, &live, received, rtc, &cameras, Err(e));
                }
            }
        }
        // Requests left over (more than a batch waited) have waited a step already: due at once.
        let now = Instant::now();
        self.oldest_waiting = (!self.waiting.is_empty()).then(|| now.checked_sub(self.batching.1).unwrap_or(now));
        if batch.is_empty() {
            return;
        }
        let (jobs, flights): (Vec<Job>, Vec<InFlight>) = batch.into_iter().unzip();
        if self.jobs.send(jobs).is_err() {
            for f in flights {
                let e = Err(Refusal::new(Status::Internal, "the inference thread has stopped"));
                self.respond(&f.req, &f.live, f.received, f.rtc, &f.cameras, e);
            }
            return;
        }
        self.due.step_started(Instant::now());
        if let Some(m) = &self.metrics {
            m.batch(flights.len());
        }
        self.busy = flights;
    }

    fn take_control(&mut self) {
        loop {
            match self.ports.receive_control() {
                Ok(Intake::Request(req)) => self.control(req),
                Ok(Intake::Empty) => return,
                // A control client at its budget: it gets answers before more is taken.
                Ok(Intake::AtBudget) => return,
                Err(e) => {
                    self.counters.ipc_errors += 1;
                    self.logged.warn("receiving a control request", &e);
                    return;
                }
            }
        }
    }

    /// Move every act request that can be taken into `waiting`; requests whose client has
    /// already let go of its pending response are dropped at once, uncomputed.
    fn take_acts(&mut self) {
        loop {
            match self.ports.receive_act() {
                Ok(Intake::Request(req)) => {
                    self.counters.requests += 1;
                    self.due.request(&req.origin(), Instant::now());
                    if req.is_connected() {
                        if self.waiting.is_empty() {
                            self.oldest_waiting = Some(Instant::now());
                        }
                        self.waiting.push_back(req);
                    } else {
                        self.counters.requests_abandoned += 1;
                    }
                }
                Ok(Intake::Empty) => break,
                Ok(Intake::AtBudget) => {
                    self.counters.budget_waits += 1;
                    break;
                }
                Err(e) => {
                    self.counters.ipc_errors += 1;
                    self.logged.warn("receiving an act request", &e);
                    break;
                }
            }
        }
        // Clients that went away while their requests waited.
        let before = self.waiting.len();
        self.waiting.retain(|r| r.is_connected());
        self.counters.requests_abandoned += (before - self.waiting.len()) as u64;
        self.counters.requests_waiting = self.waiting.len() as u64;
    }

    /// Swap to the newest `*.safetensors` in the watched directory when it changed.
    fn poll_watch(&mut self) {
        let Some(dir) = self.watch.clone() else { return };
        if self.models.is_loading() {
            return;
        }
        let Ok(entries) = std::fs::read_dir(&dir) else { return };
        let newest = entries
            .filter_map(|e| e.ok())
            .filter(|e| {
                let name = e.file_name();
                let name = name.to_string_lossy();
                name.ends_with(".safetensors") && !name.starts_with('.')
            })
            .filter_map(|e| Some((e.path(), e.metadata().ok()?.modified().ok()?)))
            .max_by_key(|(p, t)| (*t, p.clone()));
        let Some((path, mtime)) = newest else { return };
        if self.watch_seen.as_ref() == Some(&(path.clone(), mtime)) {
            return;
        }
        self.watch_seen = Some((path.clone(), mtime));
        let p = path.to_string_lossy().to_string();
        match self.models.start_swap("", &p) {
            Ok(ticket) => tracing::info!(ticket, path = %p, "watch: loading"),
            Err(r) => tracing::warn!(path = %p, status = r.status.name(), reason = %r.message, "watch: not loaded"),
        }
    }

    fn shutdown(&mut self) {
        for (ticket, req) in std::mem::take(&mut self.pending_swaps) {
            let mut r = self.status_response();
            r.ticket = ticket;
            r.final_response = 1;
            r.set_message(Status::ShuttingDown, "the server is stopping");
            let _ = self.ports.respond_control(&req, r);
        }
        self.take_acts();
        let busy = std::mem::take(&mut self.busy).into_iter().map(|f| f.req);
        for req in std::mem::take(&mut self.waiting).into_iter().chain(busy) {
            let rtc = RtcInfo::default();
            let _ = self.ports.respond_act(&req, rtc, |c| c.set_error(Status::ShuttingDown, "the server is stopping"));
        }
    }
}

/// When the robot needs the chunk (CLOCK_MONOTONIC ns): the request's deadline, or for a
/// real-time chunking request that says none, when its queued rows run out (the prefix's
/// first row's tick plus its rows at the robot's period).
fn deadline_of(req: &lmoe_client::server::ActiveAct) -> Option<u64> {
    let p = req.payload();
    if p.deadline_ns != 0 {
        return Some(p.deadline_ns);
    }
    let r = req.rtc()?;
    let rows = u64::from(r.prefix_rows);
    (r.prefix_start_ns != 0 && p.action_period_ns != 0 && rows > 0)
        .then(|| r.prefix_start_ns.saturating_add(rows.saturating_mul(p.action_period_ns)))
}

/// The wire's code for an arithmetic (`ActionChunk::backbone_precision`, `heads_precision`).
fn precision_code(p: lmoe_model::Precision) -> u32 {
    match p {
        lmoe_model::Precision::F32 => lmoe_schema::PRECISION_F32,
        lmoe_model::Precision::Bf16 => lmoe_schema::PRECISION_BF16,
        lmoe_model::Precision::Int8 => lmoe_schema::PRECISION_INT8,
    }
}
