//! The robot side: ask the policy server for action chunks, with a deadline.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::prelude::*;
use lmoe_schema::services::WAKE_ACT;
use lmoe_schema::{ActRequest, ActRequestRtc, ActionChunk, ActionChunkRtc, FrameSelector, RtcInfo, Status};

use crate::clock::monotonic_ns;
use crate::error::{ClientError, IpcContext, Result};
use crate::ports::{create_port, ActRtcService, ActService, ClientWakeups, Peer};
use crate::wait::{Recent, Step, WaitMode};

/// What a robot asks for.
#[derive(Debug, Clone, PartialEq)]
pub struct ActQuery<'a> {
    pub instruction: &'a str,
    pub proprio: &'a [f32],
    pub frame: FrameSelector,
    /// Refuse frames older than this; `None`: the server's bound.
    pub max_frame_age: Option<Duration>,
    pub noise_seed: Option<u64>,
    /// The camera whose frames the model sees (`NS/frames/<camera>`); `""`: the default
    /// stream. The server must follow it (`lmoe serve --cameras`).
    pub camera: &'a str,
    /// The robot's control period, echoed in the chunk's `action_period_ns` (an
    /// [`RtcQuery::action_period`], when given, is the one sent).
    pub action_period: Option<Duration>,
    /// Real-time chunking's inputs: the request goes to `NS/act_rtc` instead of `NS/act`.
    pub rtc: Option<RtcQuery<'a>>,
    /// The head set to compute with (`lmoe serve --checkpoint NAME=FILE`); `""`: the
    /// server's default.
    pub heads: &'a str,
    /// CLOCK_MONOTONIC ns by which the robot needs the chunk (when its queued actions run
    /// out): the server orders each round of requests by it and counts misses. `None`: not
    /// said (an RTC request's deadline is then its prefix's end, when it says its timing).
    pub deadline_ns: Option<u64>,
}

impl<'a> ActQuery<'a> {
    pub fn new(instruction: &'a str, proprio: &'a [f32]) -> Self {
        Self {
            instruction,
            proprio,
            frame: FrameSelector::Latest,
            max_frame_age: None,
            noise_seed: None,
            camera: "",
            action_period: None,
            rtc: None,
            heads: "",
            deadline_ns: None,
        }
    }
}

/// What real-time chunking needs from the robot (see [`ActRequestRtc`]).
#[derive(Debug, Clone, PartialEq)]
pub struct RtcQuery<'a> {
    /// The previous chunk's rows not yet executed, robot units, row-major: row `i` is meant
    /// for the tick `i` ticks after this request's observation.
    pub prefix: &'a [f32],
    /// Values per row.
    pub prefix_dim: usize,
    /// `d`: ticks expected to pass before the chunk arrives (at most the prefix's rows).
    pub delay: usize,
    /// `s`: rows executed before the robot asks again; the overlap is `horizon - s` rows (the
    /// delay's held, the rest blended). `None`: the delay's rows alone, held, none blended.
    pub execution_horizon: Option<usize>,
    /// The robot's control period, by which the server places the prefix (sent as the
    /// request's `action_period_ns`, in place of [`ActQuery::action_period`]).
    pub action_period: Option<Duration>,
    /// CLOCK_MONOTONIC ns of the tick the prefix's row 0 is meant for; with the period, the
    /// server places the prefix on the chunk's rows (see [`ActRequestRtc::prefix_start_ns`]).
    pub prefix_start_ns: Option<u64>,
}

/// A received chunk (copied out of shared memory: 7.0 KB) and when it arrived.
#[derive(Debug, Clone)]
pub struct Reply {
    pub chunk: Box<ActionChunk>,
    pub status: Status,
    /// CLOCK_MONOTONIC ns when the client took it.
    pub received_ns: u64,
    /// What the server inpainted, for a request sent with [`ActQuery::rtc`].
    pub rtc: Option<RtcInfo>,
}

impl Reply {
    /// The round trip as the client saw it: the request's send stamp to this reply's receipt.
    pub fn round_trip(&self) -> Duration {
        Duration::from_nanos(self.received_ns.saturating_sub(self.chunk.stamps.request_sent_ns))
    }

    /// The chunk when its status is `Ok`, else the server's reason.
    pub fn ok(self) -> Result<Box<ActionChunk>> {
        if self.status == Status::Ok {
            Ok(self.chunk)
        } else {
            Err(ClientError::Rejected { status: self.status, message: self.chunk.error_text().to_string() })
        }
    }
}

struct Outstanding {
    request_id: u64,
    sent: Instant,
    pending: Pending,
}

enum Pending {
    Plain(PendingResponse<ipc::Service, ActRequest, (), ActionChunk, ()>),
    Rtc(PendingResponse<ipc::Service, ActRequestRtc, (), ActionChunkRtc, ()>),
}

impl Pending {
    fn is_connected(&self) -> bool {
        match self {
            Self::Plain(p) => p.is_connected(),
            Self::Rtc(p) => p.is_connected(),
        }
    }

    fn server_connections(&self) -> usize {
        match self {
            Self::Plain(p) => p.number_of_server_connections(),
            Self::Rtc(p) => p.number_of_server_connections(),
        }
    }

    /// A response copied out of shared memory, if one has arrived.
    fn receive(&self) -> Result<Option<(Box<ActionChunk>, Option<RtcInfo>)>> {
        Ok(match self {
            Self::Plain(p) => p.receive().ipc("receiving a response")?.map(|r| (Box::new(*r.payload()), None)),
            Self::Rtc(p) => p.receive().ipc("receiving a response")?.map(|r| {
                let out = r.payload();
                (Box::new(out.chunk), Some(out.rtc))
            }),
        })
    }
}

/// Request-response with the policy server for one robot.
///
/// Requests are sent without blocking ([`send`](Self::send)) and collected with
/// [`poll`](Self::poll) or [`wait`](Self::wait), so a control loop never stalls; or in one
/// call with [`request`](Self::request). A request that gets no answer within its deadline
/// is dropped with [`ClientError::Timeout`]; dead peers are cleaned up then, so a
/// restarted server is found again without restarting the robot.
///
/// ```no_run
/// use std::time::Duration;
/// use lmoe_client::{ActQuery, Peer, PolicyClient};
/// let peer = Peer::new("lmoe", "robot")?;
/// let mut policy = PolicyClient::new(&peer)?;
/// let proprio = [0.0f32; 7];
/// let reply = policy.request(&ActQuery::new("pick up the red block", &proprio), Duration::from_secs(5))?;
/// println!("{} actions from checkpoint v{}", reply.chunk.horizon, reply.chunk.checkpoint_version);
/// # Ok::<(), lmoe_client::ClientError>(())
/// ```
pub struct PolicyClient<'p> {
    peer: &'p Peer,
    /// Opened on first use: the server creates the services, a client only opens them.
    conn: Option<Conn>,
    outstanding: VecDeque<Outstanding>,
    next_id: u64,
    last_cleanup: Instant,
    wait_mode: WaitMode,
    /// Recent round trips (send to receive), for the hybrid's predicted arrival.
    round_trips: Recent,
}

type RtcClient = Client<ipc::Service, ActRequestRtc, (), ActionChunkRtc, ()>;

struct Conn {
    _service: ActService,
    client: Client<ipc::Service, ActRequest, (), ActionChunk, ()>,
    /// `NS/act_rtc`, opened on the first real-time chunking request.
    rtc: Option<(ActRtcService, RtcClient)>,
    wakeups: ClientWakeups,
}

/// How often a client waiting on a request removes dead nodes, so that a killed server is
/// noticed (iceoryx2 reports a dead peer's connection as alive until someone cleans up).
pub(crate) const DEAD_SERVER_CHECK: Duration = Duration::from_millis(200);

impl<'p> PolicyClient<'p> {
    /// A client of the namespace's act service. It connects when the server has created
    /// the services (now, or on a later [`send`](Self::send)).
    pub fn new(peer: &'p Peer) -> Result<Self> {
        // Request ids start from the clock so that a restarted robot never reuses an id.
        let next_id = monotonic_ns();
        let mut c = Self {
            peer,
            conn: None,
            outstanding: VecDeque::new(),
            next_id,
            last_cleanup: Instant::now(),
            wait_mode: WaitMode::Sleep,
            round_trips: Recent::default(),
        };
        match c.connect() {
            Ok(_) | Err(ClientError::NoServer { .. }) => Ok(c),
            Err(e) => Err(e),
        }
    }

    fn connect(&mut self) -> Result<&Conn> {
        if self.conn.is_none() {
            let service = self.peer.act()?;
            let client = create_port(self.peer, "creating the act client", || service.client_builder().create())?;
            let wakeups = ClientWakeups::open(self.peer, "act", WAKE_ACT)?;
            self.conn = Some(Conn { _service: service, client, rtc: None, wakeups });
        }
        Ok(self.conn.as_ref().expect("connected above"))
    }

    fn connect_rtc(&mut self) -> Result<&Conn> {
        self.connect()?;
        let peer = self.peer;
        let conn = self.conn.as_mut().expect("connected above");
        if conn.rtc.is_none() {
            let service = peer.act_rtc()?;
            let client = create_port(peer, "creating the act_rtc client", || service.client_builder().create())?;
            conn.rtc = Some((service, client));
        }
        Ok(conn)
    }

    /// How [`wait`](Self::wait) waits: asleep until the server's wake-up event (the default),
    /// spinning, or (hybrid) asleep until the answer is due by the recent round trips, then
    /// spinning the budget either side of that moment.
    pub fn set_wait_mode(&mut self, mode: WaitMode) {
        self.wait_mode = mode;
    }

    pub fn wait_mode(&self) -> WaitMode {
        self.wait_mode
    }

    /// Whether the act service has been opened (a server created it at some point).
    pub fn is_connected(&self) -> bool {
        self.conn.is_some()
    }

    /// Requests sent and not yet answered or timed out.
    pub fn outstanding(&self) -> usize {
        self.outstanding.len()
    }

    /// Send a request (to `NS/act_rtc` when it has [`ActQuery::rtc`]); returns its id. Fails
    /// at once when no server is connected.
    pub fn send(&mut self, q: &ActQuery<'_>) -> Result<u64> {
        let mut req = ActRequest::zeroed();
        self.next_id += 1;
        req.request_id = self.next_id;
        req.set_instruction(q.instruction).map_err(|source| ClientError::Wire { what: "instruction", source })?;
        req.set_proprio(q.proprio).map_err(|source| ClientError::Wire { what: "proprio", source })?;
        req.set_frame(q.frame);
        req.set_noise_seed(q.noise_seed);
        req.set_camera(q.camera).map_err(|source| ClientError::Wire { what: "camera", source })?;
        req.set_heads(q.heads).map_err(|source| ClientError::Wire { what: "heads", source })?;
        req.deadline_ns = q.deadline_ns.unwrap_or(0);
        req.max_frame_age_ns = q.max_frame_age.map_or(0, saturating_ns);
        req.action_period_ns =
            q.rtc.as_ref().and_then(|r| r.action_period).or(q.action_period).map_or(0, saturating_ns);
        let Some(rtc) = &q.rtc else { return self.send_raw(req) };
        let mut full = ActRequestRtc::zeroed();
        full.request = req;
        let wire = |source| ClientError::Wire { what: "rtc prefix", source };
        full.set_prefix(rtc.prefix, rtc.prefix_dim).map_err(wire)?;
        full.delay = u32::try_from(rtc.delay).unwrap_or(u32::MAX);
        full.execution_horizon = rtc.execution_horizon.map_or(0, |s| u32::try_from(s).unwrap_or(u32::MAX));
        full.prefix_start_ns = rtc.prefix_start_ns.unwrap_or(0);
        full.validate().map_err(wire)?;
        self.send_raw_rtc(full)
    }

    /// Send a real-time chunking request as given (ids and stamps as [`send_raw`](Self::send_raw)).
    pub fn send_raw_rtc(&mut self, mut req: ActRequestRtc) -> Result<u64> {
        if req.request.request_id == 0 {
            self.next_id += 1;
            req.request.request_id = self.next_id;
        }
        let conn = self.connect_rtc()?;
        let (_, client) = conn.rtc.as_ref().expect("connected above");
        let loan = client.loan_uninit().ipc("loaning a request")?;
        req.request.sent_ns = monotonic_ns();
        let pending = loan.write_payload(req).send().ipc("sending a request")?;
        self.sent(req.request.request_id, Pending::Rtc(pending))
    }

    /// Send a request as given (only `request_id` of 0 is replaced, and `sent_ns` stamped):
    /// for peers that build requests themselves, and for tests of the server's checks.
    pub fn send_raw(&mut self, mut req: ActRequest) -> Result<u64> {
        if req.request_id == 0 {
            self.next_id += 1;
            req.request_id = self.next_id;
        }
        let conn = self.connect()?;
        let loan = conn.client.loan_uninit().ipc("loaning a request")?;
        req.sent_ns = monotonic_ns();
        let pending = loan.write_payload(req).send().ipc("sending a request")?;
        self.sent(req.request_id, Pending::Plain(pending))
    }

    fn sent(&mut self, request_id: u64, pending: Pending) -> Result<u64> {
        if pending.server_connections() == 0 {
            self.peer.cleanup_dead_nodes();
            return Err(ClientError::NoServer { what: "act request", namespace: self.peer.namespace.clone() });
        }
        self.conn.as_ref().expect("sent on a connection").wakeups.wake_server()?;
        self.outstanding.push_back(Outstanding { request_id, sent: Instant::now(), pending });
        Ok(request_id)
    }

    /// Remove dead nodes at most every [`DEAD_SERVER_CHECK`] while a request has waited
    /// that long, so a killed server's requests end as [`ClientError::ServerGone`].
    fn check_for_dead_server(&mut self) {
        let waited = self.outstanding.front().is_some_and(|o| o.sent.elapsed() >= DEAD_SERVER_CHECK);
        if waited && self.last_cleanup.elapsed() >= DEAD_SERVER_CHECK {
            self.last_cleanup = Instant::now();
            self.peer.cleanup_dead_nodes();
        }
    }

    /// Take any response that has arrived, without blocking. Requests older than `deadline`
    /// are dropped and reported as a timeout (one per call).
    pub fn poll(&mut self, deadline: Duration) -> Result<Option<Reply>> {
        if let Some(c) = &self.conn {
            let _ = c.wakeups.listener.try_wait(|_| {});
        }
        self.check_for_dead_server();
        for i in 0..self.outstanding.len() {
            let o = &self.outstanding[i];
            // Read the connection state first: a server answers, then lets go of the
            // request, so a response sent before it let go is already here.
            let connected = o.pending.is_connected();
            if let Some((chunk, rtc)) = o.pending.receive()? {
                let received_ns = monotonic_ns();
                let sent = self.outstanding.remove(i).map(|o| o.sent);
                let wire = |source| ClientError::Wire { what: "action chunk", source };
                let status = chunk.validate().map_err(wire)?;
                if let Some(info) = &rtc {
                    info.validate(&chunk, status).map_err(wire)?;
                }
                // Only computed chunks predict the next: a refusal comes back at once.
                if let (Some(t), Status::Ok) = (sent, status) {
                    self.round_trips.record(t.elapsed());
                }
                return Ok(Some(Reply { chunk, status, received_ns, rtc }));
            }
            if !connected {
                self.outstanding.remove(i);
                return Err(ClientError::ServerGone { what: "act request", namespace: self.peer.namespace.clone() });
            }
        }
        if let Some(pos) = self.outstanding.iter().position(|o| o.sent.elapsed() > deadline) {
            self.outstanding.remove(pos);
            // A server that died leaves its connection looking alive until someone
            // removes the dead node; do it here so the next request finds a new server.
            self.peer.cleanup_dead_nodes();
            return Err(ClientError::Timeout { what: "act request", after: deadline });
        }
        Ok(None)
    }

    /// Wait up to `timeout` for a response to any outstanding request (deadline per
    /// request: `deadline`).
    pub fn wait(&mut self, timeout: Duration, deadline: Duration) -> Result<Option<Reply>> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(r) = self.poll(deadline)? {
                return Ok(Some(r));
            }
            let now = Instant::now();
            if now >= end || self.outstanding.is_empty() {
                return Ok(None);
            }
            let oldest = self.outstanding.iter().map(|o| o.sent).min().expect("not empty");
            let until_deadline = (oldest + deadline).saturating_duration_since(now);
            let mut nap = (end - now).min(until_deadline).min(DEAD_SERVER_CHECK).max(Duration::from_micros(50));
            let due = self.round_trips.low().map(|rt| oldest + rt);
            match self.wait_mode.step(now, due) {
                Step::Spin => {
                    crate::wait::spin_pause();
                    continue;
                }
                Step::Sleep(Some(until_window)) => nap = nap.min(until_window),
                Step::Sleep(None) => {}
            }
            let Some(conn) = &self.conn else { return Ok(None) };
            // Woken by the server's event (drained by the next poll), to the microsecond:
            // the listener's own timed wait rounds its timeout up to a kernel tick.
            match crate::wait::wait_listener(&conn.wakeups.listener, nap) {
                Ok(_) => {}
                // A signal (Ctrl-C, SIGTERM) ends the wait early; the caller decides.
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => return Ok(None),
                Err(e) => return Err(ClientError::ipc("waiting for a response", e)),
            }
        }
    }

    /// Send and wait for this request's response, at most `timeout`.
    pub fn request(&mut self, q: &ActQuery<'_>, timeout: Duration) -> Result<Reply> {
        let id = self.send(q)?;
        self.wait_for(id, timeout)
    }

    /// Wait for the response to request `id`; responses to other requests that arrive
    /// meanwhile are discarded.
    pub fn wait_for(&mut self, id: u64, timeout: Duration) -> Result<Reply> {
        let end = Instant::now() + timeout;
        loop {
            let left = end.saturating_duration_since(Instant::now());
            match self.wait(left, timeout)? {
                Some(r) if r.chunk.request_id == id => return Ok(r),
                Some(_) => continue,
                None => {
                    if !self.outstanding.iter().any(|o| o.request_id == id) || Instant::now() >= end {
                        self.outstanding.retain(|o| o.request_id != id);
                        self.peer.cleanup_dead_nodes();
                        return Err(ClientError::Timeout { what: "act request", after: timeout });
                    }
                }
            }
        }
    }
}

fn saturating_ns(d: Duration) -> u64 {
    d.as_nanos().min(u64::MAX as u128) as u64
}
