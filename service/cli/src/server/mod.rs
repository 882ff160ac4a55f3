//! `lmoe serve`: the policy server. One thread waits on an iceoryx2 WaitSet, takes the
//! newest frame straight out of shared memory, validates each request and answers every
//! one with a status. Checkpoints are swapped by a background loader (see [`live`]).

pub mod admission;
mod due;
pub mod live;
pub mod metrics;
pub mod record;

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use anyhow::{Context, Result};
use clap::Args;
use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::prelude::*;
use lmoe_client::server::{drain_wake, ActiveAct, ActiveControl, Intake, ServerPorts};
use lmoe_client::wait::Step;
use lmoe_client::{monotonic_ns, Peer};
use lmoe_model::engine::{ImageInput, Noise, Prefix, StepRequest};
use lmoe_model::{Engine, FrameRef, ModelError};
use lmoe_schema::services::WAKE_INTERNAL;
use lmoe_schema::{
    ActionChunk, CheckedControl, ControlResponse, Counters, PixelFormat, RtcInfo, Status, MAX_ACTIONS, MAX_DDIM_STEPS,
    MAX_EXPERTS, MAX_HISTORY,
};

use admission::{admit_checked, FrameView};
use live::{LoadDone, Models};

#[derive(Args, Debug, Clone)]
pub struct Serve {
    #[command(flatten)]
    pub file: crate::settings::ConfigFile,
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    #[command(flatten)]
    pub model: crate::args::ModelArgs,
    /// Refuse frames captured longer ago than this (a request may ask for less).
    #[arg(long, default_value = "500ms", value_parser = crate::args::duration)]
    pub max_frame_age: Duration,
    /// Named cameras to follow besides the default stream `NS/frames`: each publishes on
    /// `NS/frames/<camera>` (`lmoe camera --camera NAME`), a request may name the one the
    /// model sees, and every chunk reports each stream's frame sequence (at most 3 here).
    #[arg(long, value_delimiter = ',', value_name = "NAME,...")]
    pub cameras: Vec<String>,
    /// Only swap to checkpoints inside this directory (relative paths resolve in it).
    #[arg(long)]
    pub checkpoint_dir: Option<PathBuf>,
    /// Swap to the newest valid `*.safetensors` that appears in this directory. Write
    /// files elsewhere (or under a name not ending in .safetensors) and rename them in.
    #[arg(long)]
    pub watch: Option<PathBuf>,
    /// Distinct instructions whose text features are cached.
    #[arg(long, default_value_t = 64)]
    pub text_cache: usize,
    /// Housekeeping period (dead-node clean-up, watched directory, shutdown check).
    #[arg(long, default_value = "250ms", value_parser = crate::args::duration)]
    pub tick: Duration,
    /// Serve Prometheus metrics (per-stage latency histograms, responses by status, frames,
    /// swaps, checkpoint version, heap bytes) on http://ADDR/metrics. A bare PORT listens on
    /// 127.0.0.1; off by default.
    #[arg(long, value_name = "ADDR", value_parser = metrics::address)]
    pub metrics: Option<std::net::SocketAddr>,
    #[command(flatten)]
    pub wait: crate::args::WaitArgs,
    #[command(flatten)]
    pub record: record::RecordArgs,
    /// Answer `NS/act_rtc` with real-time chunking's guidance form, its weight clipped at
    /// BETA (the paper's 5), instead of the gradient-free inpainting: every checkpoint's
    /// heads are loaded a second time in differentiable mode (twice their memory) and each
    /// RTC step runs a backward pass through the denoiser and the top-1 expert per DDIM step.
    #[arg(long, value_name = "BETA")]
    pub rtc_guidance: Option<f32>,
    /// Tests only: a checkpoint load waits this long between opening the file and reading
    /// it, so a test can change the file during the load.
    #[arg(long, default_value = "0s", value_parser = crate::args::duration, hide = true)]
    pub test_load_pause: Duration,
    /// Tests only: the inference thread sleeps this long before each step (a slow model).
    #[arg(long, default_value = "0s", value_parser = crate::args::duration, hide = true)]
    pub test_step_delay: Duration,
}

/// A model error as the refusal a client sees: its status and its text.
pub(crate) fn refusal(e: ModelError) -> (Status, String) {
    (status_of(&e), e.to_string())
}

/// Map a model error to the status a client sees.
fn status_of(e: &ModelError) -> Status {
    match e {
        ModelError::Instruction(_) => Status::BadInstruction,
        ModelError::Proprio(_) => Status::BadProprio,
        ModelError::Frame(_) => Status::BadFrame,
        ModelError::Noise(_) | ModelError::Prefix(_) => Status::BadRequest,
        ModelError::NonFinite(_) => Status::ModelFailure,
        _ => Status::Internal,
    }
}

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
    jobs: mpsc::Sender<Job>,
    results: mpsc::Receiver<Done>,
    /// The request the inference thread is computing.
    busy: Option<InFlight>,
    /// When each client was last given a step, for round robin.
    turns: HashMap<UniqueClientId, u64>,
    turn: u64,
    /// `--metrics`: the Prometheus series this loop keeps up to date.
    metrics: Option<metrics::Metrics>,
    /// `--record`: the recording thread's handle.
    recorder: Option<record::Recorder>,
    /// `--wait hybrid`: when the next request or finished step is due.
    due: due::Due<UniqueClientId>,
}

/// One step for the inference thread: everything it needs, owned.
struct Job {
    live: Arc<live::Live>,
    pixels: Vec<f32>,
    instruction: String,
    proprio: Vec<f32>,
    seed: u64,
    /// Real-time chunking's known prefix (an `NS/act_rtc` request with rows).
    prefix: Option<Prefix>,
}

/// An admitted request's job and what answering it will need.
struct Prepared {
    job: Job,
    header: lmoe_schema::FrameHeader,
    observed: Option<Observed>,
    rtc: RtcInfo,
    cameras: Cameras,
}

/// Every followed camera and its newest frame's sequence, the request's camera first.
type Cameras = Vec<(String, u64)>;

/// A finished step: (output, start and end stamps), or why it failed.
type Done = Result<(lmoe_model::StepOutput, u64, u64), (Status, String)>;

/// What answering the request under computation needs.
struct InFlight {
    req: ActiveAct,
    live: Arc<live::Live>,
    received: u64,
    header: lmoe_schema::FrameHeader,
    /// With `--record`: the observation, copied before the frame could be replaced.
    observed: Option<Observed>,
    /// What an `NS/act_rtc` response says was inpainted.
    rtc: RtcInfo,
    /// The camera streams' sequences when the frame was taken.
    cameras: Cameras,
}

/// A request's inputs as the recorder keeps them.
struct Observed {
    rgb: Vec<u8>,
    width: usize,
    height: usize,
    proprio: Vec<f32>,
    instruction: String,
    noise_seed: u64,
    /// The newest frame of each followed camera stream, in the recording's stream order
    /// (empty when the server follows only the default stream).
    streams: Vec<Option<record::StreamFrame>>,
}

/// The inference thread: runs each job's step on the engine and wakes the server loop
/// (through its own node, so nothing of the loop's is shared across threads).
fn spawn_inference(
    engine: Arc<Engine>,
    namespace: &str,
    delay: Duration,
) -> Result<(mpsc::Sender<Job>, mpsc::Receiver<Done>)> {
    let (job_tx, job_rx) = mpsc::channel::<Job>();
    let (done_tx, done_rx) = mpsc::channel::<Done>();
    let ns = namespace.to_string();
    std::thread::Builder::new().name("inference".into()).spawn(move || {
        let wake = Peer::new(&ns, "inference").and_then(|p| {
            let sw = p.server_wake()?;
            let n = sw.notifier_builder().create().map_err(|e| lmoe_client::ClientError::Ipc {
                op: "inference notifier".into(),
                detail: format!("{e:?}"),
            })?;
            Ok((p, sw, n))
        });
        if let Err(e) = &wake {
            tracing::warn!(error = %e, "the inference thread cannot wake the server; answers wait for its tick");
        }
        for job in job_rx {
            std::thread::sleep(delay);
            let start = monotonic_ns();
            let step = StepRequest {
                image: ImageInput::Pixels(&job.pixels),
                instruction: &job.instruction,
                proprio: &job.proprio,
                noise: Noise::Seed(job.seed),
                prefix: job.prefix,
            };
            let out = job.live.policy_step(&engine, &step);
            let done = monotonic_ns();
            if done_tx.send(out.map(|o| (o, start, done))).is_err() {
                return;
            }
            if let Ok((_, _, n)) = &wake {
                let _ = n.notify_with_custom_event_id(EventId::new(WAKE_INTERNAL));
            }
        }
    })?;
    Ok((job_tx, done_rx))
}

/// Rate-limited warnings, so that a peer that causes errors cannot flood the log: at most
/// five lines per kind in any ten seconds, then a count of those left out.
#[derive(Default)]
struct Logged(std::collections::HashMap<&'static str, (std::time::Instant, u32, u64)>);

impl Logged {
    fn warn(&mut self, what: &'static str, detail: &dyn std::fmt::Display) {
        let now = std::time::Instant::now();
        let (since, shown, hidden) = self.0.entry(what).or_insert((now, 0, 0));
        if now.duration_since(*since) >= Duration::from_secs(10) {
            (*since, *shown) = (now, 0);
        }
        if *shown < 5 {
            *shown += 1;
            if *hidden > 0 {
                tracing::warn!("{what}: {detail} ({hidden} more like this not logged)");
                *hidden = 0;
            } else {
                tracing::warn!("{what}: {detail}");
            }
        } else {
            *hidden += 1;
        }
    }
}

pub fn run(a: Serve, stop: Arc<AtomicBool>) -> Result<()> {
    a.file.log();
    // Bad camera names are refused before anything is loaded or created.
    lmoe_client::server::check_cameras(&a.cameras).context("--cameras")?;
    // A recording directory in use is refused before anything is loaded or created.
    let recorder = match &a.record.record {
        Some(dir) => {
            let base = record::Sidecar::new(
                &a.ns.namespace,
                &a.model.backbone.to_string(),
                a.model.backbone_precision.name(),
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
    let (backbone, policy) = a.model.load()?;
    let guide = match a.rtc_guidance {
        Some(beta) => {
            let mode = lmoe_model::Mode::Differentiable;
            Some((crate::models::load_policy_in(&a.model.checkpoint, &backbone, mode)?, beta))
        }
        None => None,
    };
    tracing::info!(backbone = %backbone.source, precision = %backbone.precision(), "backbone resident");
    tracing::info!(checkpoint = %policy.source, hash = format!("{:016x}", policy.content_hash), "checkpoint v1");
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
    let mut models = Models::new(engine, policy, guide, a.checkpoint_dir.clone(), on_done)
        .context("warm-up of the start-up checkpoint")?;
    models.load_pause = a.test_load_pause;
    let (ports, listener) = ServerPorts::open(peer, &a.cameras)?;
    let (jobs, results) = spawn_inference(models.engine.clone(), &a.ns.namespace, a.test_step_delay)?;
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
        busy: None,
        turns: HashMap::new(),
        turn: 0,
        metrics,
        recorder: None,
        due: due::Due::default(),
    };
    if let Some(r) = recorder {
        let live = s.models.live();
        r.checkpoint(
            live.version,
            live.hash,
            crate::models::checkpoint_arg(&live.policy, &a.model.checkpoint.to_string()),
        );
        s.recorder = Some(r);
    }

    let ws = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("creating the WaitSet: {e:?}"))?;
    let _wake = ws.attach_notification(&listener).map_err(|e| anyhow::anyhow!("attaching to the WaitSet: {e:?}"))?;
    let tick = ws
        .attach_interval(a.tick.max(Duration::from_millis(10)))
        .map_err(|e| anyhow::anyhow!("attaching the tick: {e:?}"))?;
    a.wait.apply("server")?;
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
        let ready = s.busy.is_none() && !s.waiting.is_empty();
        let now = Instant::now();
        let step = mode.step(now, s.due.next(now, budget));
        let spin = !ready && step == Step::Spin;
        let timeout = match step {
            _ if ready => Duration::ZERO,
            Step::Spin => Duration::ZERO,
            Step::Sleep(until_window) => until_window.unwrap_or(Duration::from_secs(3600)),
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
        if let Err(e) = drain_wake(&listener) {
            s.counters.ipc_errors += 1;
            s.logged.warn("draining wake-up events", &e);
        }
        s.round(ticked);
        if spin {
            lmoe_client::wait::spin_pause();
        }
        // The counters series follow the housekeeping tick (reading them walks the heap and
        // janitor state); responses and stages are recorded as they are sent.
        if let (true, Some(m)) = (ticked, &s.metrics) {
            m.counters(&s.counters_now(), s.models.live().version);
        }
    }
    s.shutdown();
    if let Some(r) = s.recorder.take() {
        match r.finish() {
            Ok(sc) => tracing::info!(rows = sc.rows, dropped = sc.dropped, stopped = ?sc.stopped, "recording closed"),
            Err(e) => tracing::warn!("the recording could not be closed: {e:#}"),
        }
    }
    tracing::info!(
        requests = s.counters.requests,
        ok = s.counters.responses_ok,
        errors = s.counters.responses_error,
        "stopped"
    );
    Ok(())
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
        while let Ok(done) = self.results.try_recv() {
            self.due.step_done(Instant::now());
            if let Some(f) = self.busy.take() {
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
        self.counters.requests_waiting = self.waiting.len() as u64 + self.busy.is_some() as u64;
        if ticked {
            let n = self.ports.cleanup_dead_nodes();
            if n > 0 {
                tracing::info!(cleaned = n, "removed resources of dead nodes");
                self.counters.dead_nodes_cleaned += n;
            }
            self.poll_watch();
        }
    }

    /// While the inference thread is idle, take the waiting request of the client served
    /// least recently (round robin, so no client can starve another), admit it and hand it
    /// over; refused requests are answered at once.
    fn dispatch(&mut self) {
        while self.busy.is_none() {
            let Some(i) = (0..self.waiting.len())
                .min_by_key(|&i| (self.turns.get(&self.waiting[i].origin()).copied().unwrap_or(0), i))
            else {
                return;
            };
            let req = self.waiting.remove(i).expect("index in range");
            self.turn += 1;
            self.turns.insert(req.origin(), self.turn);
            if self.turns.len() > 4 * lmoe_schema::services::ACT_MAX_CLIENTS {
                let waiting: std::collections::HashSet<_> = self.waiting.iter().map(|r| r.origin()).collect();
                self.turns.retain(|o, _| waiting.contains(o));
            }
            if !req.is_connected() {
                self.counters.requests_abandoned += 1;
                continue;
            }
            // Frames that arrived since: admission looks at the newest.
            self.drain_frames();
            let received = monotonic_ns();
            let live = self.models.live();
            match self.prepare(&req, received, &live) {
                Ok(Prepared { job, header, observed, rtc, cameras }) => {
                    if self.jobs.send(job).is_err() {
                        let e = Err((Status::Internal, "the inference thread has stopped".into()));
                        self.respond(&req, &live, received, rtc, &cameras, e);
                        continue;
                    }
                    self.due.step_started(Instant::now());
                    self.busy = Some(InFlight { req, live, received, header, observed, rtc, cameras });
                }
                Err(e) => {
                    let rtc = RtcInfo::default();
                    let cameras = self.cameras_for(&req);
                    self.respond(&req, &live, received, rtc, &cameras, Err(e));
                }
            }
        }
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

    /// Answer a request with a computed chunk or a refusal, and count it; an OK chunk's
    /// stamps as sent when it was delivered.
    fn respond(
        &mut self,
        req: &ActiveAct,
        live: &live::Live,
        received: u64,
        rtc: RtcInfo,
        cameras: &[(String, u64)],
        outcome: Result<Filled, (Status, String)>,
    ) -> Option<lmoe_schema::StageStamps> {
        let status = match &outcome {
            Ok(_) => Status::Ok,
            Err((s, _)) => *s,
        };
        let mut stamps = lmoe_schema::StageStamps::default();
        // Whether anyone waits, read before sending: a client that takes the response at
        // once and lets go of the request has had it delivered.
        let connected = req.is_connected();
        let sent = self.ports.respond_act(req, rtc, |c| {
            c.checkpoint_version = live.version;
            c.checkpoint_hash = live.hash;
            c.stamps.request_sent_ns = req.payload().sent_ns;
            c.stamps.server_received_ns = received;
            c.action_period_ns = req.payload().action_period_ns;
            // The server's own stream names: valid, and at most MAX_CAMERAS (checked at start).
            let _ = c.set_cameras(cameras.iter().map(|(n, s)| (n.as_str(), *s)));
            match outcome {
                Ok(filled) => filled.write(c),
                Err((s, msg)) => {
                    c.frame_sequence = cameras.first().map_or(0, |c| c.1);
                    c.set_error(s, &msg)
                }
            }
            stamps = c.stamps;
        });
        match sent {
            // A response to a client that let go meanwhile is delivered to nobody.
            Ok(_) if !connected => {
                self.counters.requests_abandoned += 1;
                None
            }
            Ok(at) => {
                stamps.response_sent_ns = at;
                if let Some(m) = &self.metrics {
                    m.response(status, &stamps);
                }
                if status == Status::Ok {
                    self.counters.responses_ok += 1;
                    Some(stamps)
                } else {
                    self.counters.responses_error += 1;
                    tracing::debug!(status = status.name(), "request refused");
                    None
                }
            }
            Err(e) => {
                self.counters.requests_abandoned += 1;
                self.counters.ipc_errors += 1;
                self.logged.warn("answering a request (client gone?)", &e);
                None
            }
        }
    }

    /// Admit a request (see [`admission`]) and preprocess the newest frame for it, reading
    /// the pixels in place from shared memory; returns the inference thread's job.
    fn prepare(
        &mut self,
        req: &ActiveAct,
        received: u64,
        live: &Arc<live::Live>,
    ) -> Result<Prepared, (Status, String)> {
        // The prefix's wire checks come before the frame is looked at, like the request's.
        let rtc = req.rtc().map(|r| r.validate()).transpose().map_err(|e| (e.status(), e.to_string()))?;
        let checked = req.payload().validate().map_err(|e| (e.status(), e.to_string()))?;
        let camera = checked.camera;
        if !self.ports.follows(camera) {
            return Err((Status::BadRequest, format!("{}: start it with --cameras", self.unknown_camera(camera))));
        }
        let cameras = self.cameras_of(camera);
        let frame = self.ports.latest_frame(camera);
        let view = frame.map(|f| FrameView { header: *f.user_header(), payload_len: f.payload().len() });
        self.noise_counter += 1;
        let drawn = received ^ self.noise_counter.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let admitted = admit_checked(checked, view.as_ref(), received, self.max_frame_age_ns, drawn)
            .map_err(|r| (r.status, r.message))?;
        let (Some(frame), Some(view)) = (frame, view) else {
            return Err((Status::Internal, "admitted without a frame".into()));
        };
        let (info, act) = (admitted.frame, admitted.act);
        let engine = &self.models.engine;
        let noise = Noise::Seed(admitted.noise_seed);
        // Cheap checks first: a bad proprio costs no preprocessing.
        engine.check_inputs(&live.policy, act.proprio, &noise).map_err(refusal)?;
        let (prefix, inpainted) = match &rtc {
            Some(r) => rtc_prefix(r, &live.policy.config, view.header.capture_ns, self.models.rtc_form())?,
            None => (None, RtcInfo::default()),
        };
        let format = match info.format {
            PixelFormat::Rgb8 => lmoe_model::PixelFormat::Rgb8,
            PixelFormat::Bgr8 => lmoe_model::PixelFormat::Bgr8,
        };
        let image =
            FrameRef { data: frame.payload(), width: info.width, height: info.height, stride: info.stride, format };
        let pixels = engine.preprocess(&image).map_err(refusal)?;
        let observed = self.recorder.as_ref().filter(|r| r.wants()).map(|r| Observed {
            rgb: image.packed_rgb(),
            width: info.width,
            height: info.height,
            proprio: act.proprio.to_vec(),
            instruction: act.instruction.to_string(),
            noise_seed: admitted.noise_seed,
            streams: r.streams().iter().map(|c| self.stream_frame(c)).collect(),
        });
        let job = Job {
            live: live.clone(),
            pixels,
            instruction: act.instruction.to_string(),
            proprio: act.proprio.to_vec(),
            seed: admitted.noise_seed,
            prefix,
        };
        Ok(Prepared { job, header: view.header, observed, rtc: inpainted, cameras })
    }

    /// A copy of `camera`'s newest frame as packed RGB, for the recording.
    fn stream_frame(&self, camera: &str) -> Option<record::StreamFrame> {
        let f = self.ports.latest_frame(camera)?;
        let h = f.user_header();
        let info = h.validate(f.payload().len()).ok()?;
        let format = match info.format {
            PixelFormat::Rgb8 => lmoe_model::PixelFormat::Rgb8,
            PixelFormat::Bgr8 => lmoe_model::PixelFormat::Bgr8,
        };
        let image = FrameRef { data: f.payload(), width: info.width, height: info.height, stride: info.stride, format };
        Some(record::StreamFrame {
            rgb: image.packed_rgb(),
            width: info.width,
            height: info.height,
            sequence: h.sequence,
        })
    }

    /// The followed cameras' sequences, `first` first.
    fn cameras_of(&self, first: &str) -> Cameras {
        self.ports.camera_sequences(first).into_iter().map(|(n, s)| (n.to_string(), s)).collect()
    }

    /// The sequences a refusal reports: the request's camera first when it names one this
    /// server follows, else the default stream.
    fn cameras_for(&self, req: &ActiveAct) -> Cameras {
        let camera = req.payload().validate().map_or("", |a| a.camera);
        self.cameras_of(if self.ports.follows(camera) { camera } else { "" })
    }

    /// Why a request's camera cannot be served, naming the ones that can.
    fn unknown_camera(&self, camera: &str) -> String {
        let names: Vec<String> = self
            .ports
            .cameras()
            .map(|c| if c.is_empty() { "the default stream".into() } else { format!("'{c}'") })
            .collect();
        format!("camera '{camera}' is not followed by this server (it follows {})", names.join(", "))
    }

    fn status_response(&self) -> ControlResponse {
        let mut r = ControlResponse::zeroed();
        let live = self.models.live();
        r.live_version = live.version;
        r.live_hash = live.hash;
        r.set_live_source(&live.source);
        let c = &live.policy.config;
        (r.live_proprio_dim, r.live_action_dim, r.live_horizon, r.live_action_steps) =
            (c.proprio_dim as u32, c.action_dim as u32, c.horizon as u32, c.n_action_steps as u32);
        r.counters = self.counters_now();
        let h = self.models.history();
        let skip = h.len().saturating_sub(MAX_HISTORY);
        for (i, rec) in h.iter().skip(skip).enumerate() {
            r.history[i] = *rec;
        }
        r.n_history = (h.len() - skip) as u32;
        r
    }

    /// The counters with the live values filled in (uptime, heap, dead-node scans).
    fn counters_now(&self) -> Counters {
        let mut c = self.counters;
        c.uptime_ns = monotonic_ns() - self.started_ns;
        c.heap_live_bytes = lmoe_tools::heap::live_bytes();
        c.dead_nodes_unremovable = self.ports.unremovable_dead_nodes();
        c.dead_node_scan_running_ms = lmoe_client::janitor::running_for().as_millis() as u64;
        c
    }

    fn control(&mut self, req: ActiveControl) {
        self.counters.control_requests += 1;
        let mut r = self.status_response();
        match req.payload().validate() {
            Err(e) => {
                r.final_response = 1;
                r.set_message(e.status(), &e.to_string());
            }
            Ok(CheckedControl::Status) => {
                r.final_response = 1;
                r.set_message(Status::Ok, "status");
            }
            Ok(CheckedControl::Swap { path }) => {
                let path = path.to_string();
                match self.models.start_swap(&path) {
                    Ok(ticket) => {
                        tracing::info!(ticket, path = %path, "swap: loading");
                        r.ticket = ticket;
                        r.set_message(Status::Accepted, &format!("loading {path} as ticket {ticket}"));
                        if let Err(e) = self.ports.respond_control(&req, r) {
                            tracing::warn!(error = %e, "could not answer a swap request");
                        }
                        self.pending_swaps.push((ticket, req));
                        return;
                    }
                    Err((s, why)) => {
                        self.logged.warn("swap refused", &format!("{path}: {why}"));
                        self.counters.swaps_failed += 1;
                        r = self.status_response();
                        r.final_response = 1;
                        r.set_message(s, &why);
                    }
                }
            }
        }
        if let Err(e) = self.ports.respond_control(&req, r) {
            tracing::warn!(error = %e, "could not answer a control request");
        }
    }

    fn finish_swap(&mut self, d: LoadDone) {
        match &d.outcome {
            Ok(v) => {
                self.counters.swaps_ok += 1;
                tracing::info!(ticket = d.ticket, version = v, "swap: live");
                if let Some(r) = &self.recorder {
                    let live = self.models.live();
                    let arg = crate::models::checkpoint_arg(&live.policy, &live.source);
                    r.checkpoint(live.version, live.hash, arg);
                }
            }
            Err((s, why)) => {
                self.counters.swaps_failed += 1;
                let detail = format!("ticket {} ({}): {why}", d.ticket, s.name());
                self.logged.warn("swap failed; the old checkpoint keeps serving", &detail);
            }
        }
        let Some(pos) = self.pending_swaps.iter().position(|(t, _)| *t == d.ticket) else { return };
        let (_, req) = self.pending_swaps.swap_remove(pos);
        let mut r = self.status_response();
        r.ticket = d.ticket;
        r.final_response = 1;
        match d.outcome {
            Ok(v) => r.set_message(Status::Ok, &format!("ticket {} is live as version {v}", d.ticket)),
            Err((s, why)) => r.set_message(s, &why),
        }
        if let Err(e) = self.ports.respond_control(&req, r) {
            tracing::debug!(error = %e, "swap client gone before the load ended");
        }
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
        match self.models.start_swap(&p) {
            Ok(ticket) => tracing::info!(ticket, path = %p, "watch: loading"),
            Err((s, why)) => tracing::warn!(path = %p, status = s.name(), reason = %why, "watch: not loaded"),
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
        let busy = self.busy.take().map(|f| f.req);
        for req in std::mem::take(&mut self.waiting).into_iter().chain(busy) {
            let rtc = RtcInfo::default();
            let _ = self.ports.respond_act(&req, rtc, |c| c.set_error(Status::ShuttingDown, "the server is stopping"));
        }
    }
}

/// The known prefix of an `NS/act_rtc` request for the live checkpoint and the frame
/// captured at `capture_ns`: placed at the chunk's rows by the ticks between the capture and
/// the prefix's first tick, cut to the overlap, and checked against the checkpoint's shapes
/// (robot units; the engine normalises them with the same checkpoint that computes the
/// chunk). The overlap is `horizon - s` rows with an execution horizon `s`; without one it is
/// the rows the delay runs, all held and none blended (the default: on the sim benchmark a
/// soft-masked tail holds each chunk's head to the previous chunk's slowest rows; docs/execution.md,
/// "Delay benchmark").
fn rtc_prefix(
    r: &lmoe_schema::CheckedRtc<'_>,
    c: &lmoe_model::PolicyConfig,
    capture_ns: u64,
    form: lmoe_model::RtcForm,
) -> Result<(Option<Prefix>, RtcInfo), (Status, String)> {
    let bad = |m: String| Err((Status::BadRequest, m));
    let mut info = RtcInfo::default();
    if r.prefix_rows() == 0 {
        return Ok((None, info));
    }
    if r.prefix_dim != c.action_dim {
        return bad(format!(
            "prefix rows have {} values; the checkpoint's actions have {}",
            r.prefix_dim, c.action_dim
        ));
    }
    let explicit = match r.execution_horizon {
        Some(s) if s > c.horizon => return bad(format!("execution_horizon {s} is over the horizon {}", c.horizon)),
        Some(s) if r.delay > c.horizon - s => {
            return bad(format!("delay {} is over the overlap horizon - s = {}", r.delay, c.horizon - s));
        }
        Some(s) => Some(c.horizon - s),
        None => None,
    };
    // The chunk's row 0 is meant for the first tick after the capture: tick j0 of the
    // prefix's grid (j0 <= 0: the prefix starts -j0 rows into the chunk; j0 > 0: its first
    // j0 rows are for ticks before the chunk's row 0, and are dropped).
    let j0 = match (r.act.action_period_ns, r.prefix_start_ns) {
        (Some(p), Some(start)) => (capture_ns as i128 - start as i128).div_euclid(p as i128) + 1,
        _ => 0,
    };
    let (offset, skip) = if j0 <= 0 { ((-j0) as usize, 0) } else { (0, j0 as usize) };
    let delay = r.delay.saturating_sub(skip);
    // In chunk rows: the delay's rows end at offset + delay.
    let overlap = explicit.unwrap_or(offset.saturating_add(delay)).min(c.horizon);
    if offset >= overlap {
        // The frame is older than the whole overlap: nothing of the prefix lands on the chunk.
        info.offset = overlap as u32;
        return Ok((None, info));
    }
    let rows = r.prefix_rows().saturating_sub(skip).min(overlap - offset);
    let delay = delay.min(rows);
    if rows == 0 {
        return Ok((None, info));
    }
    let d = c.action_dim;
    let prefix = Prefix { actions: r.prefix[skip * d..(skip + rows) * d].to_vec(), delay, offset, form };
    prefix.check(c.horizon, d).map_err(refusal)?;
    (info.offset, info.delay, info.prefix_rows) = (offset as u32, delay as u32, rows as u32);
    Ok((Some(prefix), info))
}

/// A computed chunk, ready to be written into a response.
struct Filled {
    frame_sequence: u64,
    capture_ns: u64,
    publish_ns: u64,
    /// preprocess, vision, LCVR and denoise done.
    stamps: [u64; 4],
    out: lmoe_model::StepOutput,
}

impl Filled {
    /// A finished step on the frame `h`, started and ended at `start` and `done`.
    fn new(
        h: &lmoe_schema::FrameHeader,
        out: lmoe_model::StepOutput,
        start: u64,
        done: u64,
    ) -> Result<Self, (Status, String)> {
        if out.actions.len() > MAX_ACTIONS || out.steps.len() > MAX_DDIM_STEPS {
            return Err((Status::Internal, "the chunk does not fit the wire bounds".into()));
        }
        let t = out.timings;
        let ns = |d: Duration| d.as_nanos() as u64;
        let pre_done = start + ns(t.text) + ns(t.preprocess);
        let vis_done = pre_done + ns(t.vision);
        let lcvr_done = vis_done + ns(t.lcvr);
        Ok(Filled {
            frame_sequence: h.sequence,
            capture_ns: h.capture_ns,
            publish_ns: h.publish_ns,
            stamps: [pre_done.min(done), vis_done.min(done), lcvr_done.min(done), done],
            out,
        })
    }

    /// The recorder's record of this chunk and its inputs (request id and stamps are
    /// filled in once it is sent).
    fn observation(&self, o: Observed, live: &live::Live) -> record::Observation {
        let out = &self.out;
        record::Observation {
            rgb: o.rgb,
            width: o.width,
            height: o.height,
            proprio: o.proprio,
            instruction: o.instruction,
            noise_seed: o.noise_seed,
            streams: o.streams,
            actions: out.actions.clone(),
            horizon: out.horizon,
            action_dim: out.action_dim,
            experts: out.steps.iter().map(|s| s.expert as u32).collect(),
            version: live.version,
            hash: live.hash,
            request_id: 0,
            frame_sequence: self.frame_sequence,
            stamps: [0; 9],
        }
    }

    fn write(self, c: &mut ActionChunk) {
        let o = &self.out;
        c.status = Status::Ok.code();
        c.frame_sequence = self.frame_sequence;
        c.stamps.capture_ns = self.capture_ns;
        c.stamps.publish_ns = self.publish_ns;
        c.stamps.preprocess_done_ns = self.stamps[0];
        c.stamps.vision_done_ns = self.stamps[1];
        c.stamps.lcvr_done_ns = self.stamps[2];
        c.stamps.denoise_done_ns = self.stamps[3];
        c.horizon = o.horizon as u32;
        c.action_dim = o.action_dim as u32;
        c.n_action_steps = o.n_action_steps as u32;
        c.actions[..o.actions.len()].copy_from_slice(&o.actions);
        c.n_steps = o.steps.len() as u32;
        let n_exp = o.steps.first().map_or(0, |s| s.gate.len()).min(MAX_EXPERTS);
        c.n_experts = n_exp as u32;
        for (i, s) in o.steps.iter().enumerate() {
            c.experts[i] = s.expert as u32;
            c.timesteps[i] = s.timestep as u32;
            c.gate[i][..n_exp].copy_from_slice(&s.gate[..n_exp]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmoe_schema::ActRequestRtc;

    /// A request with `rows` prefix rows (row i all i) whose row 0 is meant for the tick at
    /// `start` ns, at 10 ms a tick.
    fn request(rows: usize, dim: usize, delay: u32, start: u64) -> ActRequestRtc {
        let mut r = ActRequestRtc::zeroed();
        r.request.set_instruction("sort").unwrap();
        let v: Vec<f32> = (0..rows).flat_map(|i| vec![i as f32; dim]).collect();
        r.set_prefix(&v, dim).unwrap();
        (r.delay, r.request.action_period_ns, r.prefix_start_ns) = (delay, 10_000_000, start);
        r
    }

    #[test]
    fn the_prefix_lands_on_the_chunk_rows_of_its_ticks() {
        let c = lmoe_model::PolicyConfig::tiny();
        let (h, d) = (c.horizon, c.action_dim);
        let ms = 1_000_000u64;
        let start = 1_000 * ms;
        let place =
            |r: &ActRequestRtc, capture: u64| rtc_prefix(&r.validate().unwrap(), &c, capture, Default::default());
        // Without an execution horizon the overlap is the delay's rows, all held.
        // Captured 5 ms before the prefix's first tick: that tick is the chunk's row 0.
        let (p, info) = place(&request(4, d, 2, start), start - 5 * ms).unwrap();
        let p = p.unwrap();
        assert_eq!((p.offset, p.delay, info.offset, info.delay, info.prefix_rows), (0, 2, 0, 2, 2));
        assert_eq!(p.actions, [vec![0.0; d], vec![1.0; d]].concat());
        // Captured 25 ms before: two ticks ran between, so the prefix starts at row 2.
        let (p, info) = place(&request(4, d, 2, start), start - 25 * ms).unwrap();
        assert_eq!((p.unwrap().offset, info.offset, info.delay, info.prefix_rows), (2, 2, 2, 2));
        // Captured 15 ms after: the chunk's row 0 is the prefix's row 2; rows 0 and 1 are
        // dropped, and one row of the delay is left.
        let (p, info) = place(&request(4, d, 3, start), start + 15 * ms).unwrap();
        let p = p.unwrap();
        assert_eq!((p.offset, p.delay, info.prefix_rows), (0, 1, 1));
        assert_eq!(p.actions, vec![2.0; d]);
        // No delay and no execution horizon: nothing is held.
        let (p, info) = place(&request(4, d, 0, start), start - 5 * ms).unwrap();
        assert!(p.is_none() && info.prefix_rows == 0);
        // No period: no shift.
        let mut r = request(4, d, 2, start);
        r.request.action_period_ns = 0;
        assert_eq!(place(&r, start + 99 * ms).unwrap().0.unwrap().offset, 0);
        // An execution horizon s makes the overlap horizon - s rows: the delay's rows held,
        // the rest of the overlap blended.
        let mut r = request(h, d, 1, start);
        r.execution_horizon = (h - 3) as u32;
        let (p, info) = place(&r, start - ms).unwrap();
        assert_eq!((p.unwrap().delay, info.delay, info.prefix_rows), (1, 1, 3));
        let mut r = request(4, d, 3, start);
        r.execution_horizon = 1;
        let (p, info) = place(&r, start + 15 * ms).unwrap();
        assert_eq!((p.unwrap().offset, info.delay, info.prefix_rows), (0, 1, 2));
    }

    #[test]
    fn a_prefix_that_does_not_fit_the_checkpoint_is_a_bad_request() {
        let c = lmoe_model::PolicyConfig::tiny();
        let (h, d) = (c.horizon, c.action_dim);
        let refused = |r: ActRequestRtc| {
            let (s, m) = rtc_prefix(&r.validate().unwrap(), &c, 0, Default::default()).unwrap_err();
            assert_eq!(s, Status::BadRequest);
            m
        };
        assert!(refused(request(2, d + 1, 0, 0)).contains("the checkpoint's actions have"));
        let mut r = request(2, d, 0, 0);
        r.execution_horizon = h as u32 + 1;
        assert!(refused(r).contains("execution_horizon"));
        let mut r = request(4, d, 3, 0);
        r.execution_horizon = (h - 2) as u32;
        assert!(refused(r).contains("overlap"));
    }
}
