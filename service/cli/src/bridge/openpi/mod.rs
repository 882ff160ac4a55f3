//! `lmoe bridge --side openpi`: openpi's WebSocket policy protocol in front of the local
//! server, so robot code written for `openpi-client` (`WebsocketClientPolicy(host,
//! port).infer(obs)`, its `ActionChunkBroker` and `runtime` loop) runs on lmoe unchanged.
//!
//! The protocol, as openpi-client speaks it: on connect the server sends its metadata (a
//! msgpack map); then each binary message is an observation (msgpack, numpy arrays as maps
//! of `__ndarray__`, `data`, `dtype`, `shape`) answered by one binary message holding
//! `actions` and `server_timing`; an error is a text frame, then the connection closes.
//! `GET /healthz` answers `OK`.
//!
//! A gateway process beside the server, like the Zenoh bridge: no network code enters the
//! server loop. Each connection is a thread (a robot); observations become a frame on one
//! of the gateway's camera streams and an act request on exactly that frame (see
//! [`lanes`]); the chunk goes back in robot units with lmoe's stamps, experts and checkpoint
//! version under the key `lmoe`.

pub mod codec;
mod http;
mod lanes;

use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_client::{ControlClient, Peer};
use lmoe_schema::{ActionChunk, ControlResponse, StageStamps, MAX_INSTRUCTION, MAX_PROPRIO, PROTOCOL_VERSION};
use rmpv::Value;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::{Message, WebSocket};

use codec::{encode, map, Keys, Limits};
use lanes::{Computed, Job, LaneConfig};

/// The openpi side's own flags.
/// `--heads`: empty, or a head-set name.
fn heads_name(s: &str) -> Result<String, String> {
    match s.is_empty() {
        true => Ok(String::new()),
        false => lmoe_schema::validate_heads(s).map(|()| s.to_string()).map_err(|e| e.to_string()),
    }
}

#[derive(Args, Debug, Clone)]
#[command(next_help_heading = "openpi side")]
pub struct OpenpiArgs {
    /// The observation key of the image (uint8, HWC or CHW); a `/` may also step into a nested
    /// map (`images/cam_high` for ALOHA's).
    #[arg(long, default_value = "observation/image")]
    pub image_key: String,
    /// The observation key of the robot state (the proprio: a 1-D float array or list).
    #[arg(long, default_value = "observation/state")]
    pub state_key: String,
    /// The observation key of the instruction.
    #[arg(long, default_value = "prompt")]
    pub prompt_key: String,
    /// The observation key of an optional noise seed (an integer); without it the server
    /// draws one. With it a chunk equals `lmoe infer --noise-seed`.
    #[arg(long, default_value = "noise_seed")]
    pub seed_key: String,
    /// The instruction of observations that carry none (as openpi's `default_prompt`).
    #[arg(long)]
    pub default_prompt: Option<String>,
    /// The server's head set every observation asks (`lmoe serve --checkpoint NAME=FILE`);
    /// default: the server's default one. Run one gateway per head set to serve several.
    #[arg(long, value_name = "NAME", default_value = "", value_parser = heads_name)]
    pub heads: String,
    /// TLS certificate chain (PEM) for `wss://`; with `--tls-key`.
    #[arg(long, value_name = "PEM", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM) of `--tls-cert`.
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Require this key from clients (`WebsocketClientPolicy(..., api_key=KEY)` sends
    /// `Authorization: Api-Key KEY`); from the environment, so it stays out of `ps`.
    #[arg(long, env = "LMOE_OPENPI_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// The largest message a client may send.
    #[arg(long, default_value_t = 16 << 20)]
    pub max_message_bytes: usize,
    /// Connections served at once; more are answered HTTP 503.
    #[arg(long, default_value_t = 64)]
    pub max_connections: usize,
    /// Observations per second one connection may send (a burst of one second's worth is
    /// allowed); faster is an error and the connection closes.
    #[arg(long, default_value_t = 100.0)]
    pub max_rate: f64,
    /// Close a connection that sends nothing for this long (a half-open peer).
    #[arg(long, default_value = "60s", value_parser = crate::args::duration)]
    pub idle_timeout: Duration,
    /// The opening request (HTTP head and TLS handshake) must arrive within this.
    #[arg(long, default_value = "5s", value_parser = crate::args::duration)]
    pub handshake_timeout: Duration,
    /// How a request waits for its chunk: `sleep` (woken by the server's event, then by the
    /// lane's hand-off: no CPU while the server computes, two OS wake-ups per request),
    /// `spin` (polls both: two threads busy while a request is out), or `hybrid[:BUDGETus]`
    /// (sleeps until the chunk is due by the recent round trips and spins BUDGET either side
    /// of that moment; 500us by default).
    #[arg(long, default_value = "sleep")]
    pub wait: lmoe_client::WaitMode,
}

/// Everything a connection thread shares.
struct Gateway {
    keys: Keys,
    /// `--heads`: the head set every request asks (`""`: the server's default).
    heads: String,
    default_prompt: Option<String>,
    limits: Limits,
    api_key: Option<String>,
    ws_config: WebSocketConfig,
    max_connections: usize,
    max_rate: f64,
    idle_timeout: Duration,
    handshake_timeout: Duration,
    /// A request's wait for its lane, beyond the server's own timeout.
    answer_timeout: Duration,
    /// `--wait`: how a connection waits for its lane's answer (the lanes wait alike).
    wait: lmoe_client::WaitMode,
    namespace: String,
    jobs: mpsc::SyncSender<Job>,
    status: Mutex<Option<(Instant, Box<ControlResponse>)>>,
    connections: AtomicUsize,
    /// Each live connection's socket, to shut them all down on stop.
    sockets: Mutex<HashMap<u64, TcpStream>>,
    next_id: AtomicU64,
    tls: Option<Arc<rustls::ServerConfig>>,
}

/// The `--listen` address: exactly one `HOST:PORT`, loopback unless TLS or
/// `--allow-insecure-remote`.
fn listen_addr(listen: &[String], tls: bool, allow_insecure_remote: bool) -> Result<SocketAddr> {
    let [one] = listen else { bail!("--side openpi listens on exactly one --listen HOST:PORT (e.g. 127.0.0.1:8000)") };
    let addr = one
        .to_socket_addrs()
        .with_context(|| format!("--listen '{one}': want HOST:PORT"))?
        .next()
        .with_context(|| format!("--listen '{one}': no address"))?;
    if !addr.ip().is_loopback() && !tls && !allow_insecure_remote {
        bail!(
            "--listen {one} is not loopback: give --tls-cert and --tls-key, or --allow-insecure-remote (anyone who reaches the port can then send observations and read chunks)"
        );
    }
    Ok(addr)
}

fn tls_config(cert: &std::path::Path, key: &std::path::Path) -> Result<Arc<rustls::ServerConfig>> {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let certs = CertificateDer::pem_file_iter(cert)
        .and_then(|it| it.collect::<Result<Vec<_>, _>>())
        .map_err(|e| anyhow::anyhow!("--tls-cert {}: {e}", cert.display()))?;
    if certs.is_empty() {
        bail!("--tls-cert {}: no certificate in it", cert.display());
    }
    let key = PrivateKeyDer::from_pem_file(key).map_err(|e| anyhow::anyhow!("--tls-key {}: {e}", key.display()))?;
    // ring: the provider zenoh already builds here (aws-lc-rs would add a C library to the
    // build). rustls marks it deprecated because it has no post-quantum key exchange.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut c = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .context("TLS protocol versions")?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .context("--tls-cert and --tls-key do not make a certificate and its key")?;
    c.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(c))
}

pub fn run(a: &super::Bridge, stop: &Arc<AtomicBool>) -> Result<()> {
    let o = &a.openpi;
    let tls = match (&o.tls_cert, &o.tls_key) {
        (Some(c), Some(k)) => Some(tls_config(c, k)?),
        _ => None,
    };
    let addr = listen_addr(&a.listen, tls.is_some(), a.allow_insecure_remote)?;
    if !a.connect.is_empty() || a.zenoh_config.is_some() {
        bail!("--connect and --zenoh-config are for the Zenoh sides; --side openpi only listens");
    }
    if o.max_rate.is_nan() || o.max_rate <= 0.0 {
        bail!("--max-rate must be above 0");
    }
    if let Some(k) = &o.api_key {
        if k.is_empty() || k.chars().any(|c| c.is_control() || c == ' ') {
            bail!("--api-key (LMOE_OPENPI_API_KEY): printable characters without spaces");
        }
    }
    // The default stream and every named one: up to MAX_CAMERAS requests in flight.
    let lanes: Vec<String> = std::iter::once(String::new()).chain(a.cameras.iter().cloned()).collect();
    let listener = TcpListener::bind(addr).with_context(|| format!("--listen {addr}"))?;
    listener.set_nonblocking(true).context("the listening socket")?;
    // The address bound, so that `--listen 127.0.0.1:0` announces the port the kernel chose.
    let bound = listener.local_addr().context("the listening socket's address")?;
    let (jobs, queue) = mpsc::sync_channel::<Job>(o.max_connections.max(1));
    let queue = Arc::new(Mutex::new(queue));
    let gw = Arc::new(Gateway {
        heads: o.heads.clone(),
        keys: Keys {
            image: o.image_key.clone(),
            state: o.state_key.clone(),
            prompt: o.prompt_key.clone(),
            seed: o.seed_key.clone(),
        },
        default_prompt: o.default_prompt.clone(),
        limits: Limits { max_image_bytes: a.max_frame_bytes, max_state: MAX_PROPRIO, max_prompt: MAX_INSTRUCTION },
        api_key: o.api_key.clone(),
        ws_config: WebSocketConfig::default()
            .max_message_size(Some(o.max_message_bytes))
            .max_frame_size(Some(o.max_message_bytes)),
        max_connections: o.max_connections,
        max_rate: o.max_rate,
        idle_timeout: o.idle_timeout,
        handshake_timeout: o.handshake_timeout,
        answer_timeout: a.timeout + Duration::from_secs(5),
        wait: o.wait,
        namespace: a.ns.namespace.clone(),
        jobs,
        status: Mutex::new(None),
        connections: AtomicUsize::new(0),
        sockets: Mutex::new(HashMap::new()),
        next_id: AtomicU64::new(1),
        tls,
    });
    let mut threads = Vec::new();
    for camera in &lanes {
        let cfg = LaneConfig {
            namespace: a.ns.namespace.clone(),
            camera: camera.clone(),
            heads: a.openpi.heads.clone(),
            max_frame_bytes: a.max_frame_bytes,
            timeout: a.timeout,
            wait: o.wait,
        };
        let (q, s) = (queue.clone(), stop.clone());
        threads.push(std::thread::Builder::new().name("openpi-lane".into()).spawn(move || lanes::run_lane(cfg, q, s))?);
    }
    let (g, s) = (gw.clone(), stop.clone());
    threads.push(std::thread::Builder::new().name("openpi-status".into()).spawn(move || watch_status(&g, &s))?);
    let scheme = if gw.tls.is_some() { "wss" } else { "ws" };
    let named = lanes.iter().map(|c| if c.is_empty() { "(default)" } else { c.as_str() }).collect::<Vec<_>>();
    println!(
        "lmoe bridge: openpi protocol on {scheme}://{bound} for namespace {} (streams: {}; keys: image '{}', state '{}', prompt '{}')",
        a.ns.namespace,
        named.join(", "),
        o.image_key,
        o.state_key,
        o.prompt_key
    );
    println!("lmoe bridge: ready");
    while !stop.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((tcp, peer)) => {
                let g = gw.clone();
                let spawned = std::thread::Builder::new().name("openpi-conn".into()).spawn(move || {
                    if let Err(e) = connection(&g, tcp) {
                        tracing::info!(%peer, reason = %e, "openpi connection ended");
                    }
                });
                if let Err(e) = spawned {
                    tracing::warn!(%peer, error = %e, "no thread for a connection");
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(10)),
            Err(e) => {
                tracing::warn!(error = %e, "accept");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
    for (_, s) in gw.sockets.lock().unwrap_or_else(|p| p.into_inner()).drain() {
        let _ = s.shutdown(std::net::Shutdown::Both);
    }
    for t in threads {
        let _ = t.join();
    }
    Ok(())
}

/// Keep the server's status fresh for metadata and `/healthz` (500 ms period).
fn watch_status(gw: &Gateway, stop: &AtomicBool) {
    while !stop.load(Ordering::SeqCst) {
        let peer = match Peer::new(&gw.namespace, "openpi-status") {
            Ok(p) => p,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(500));
                continue;
            }
        };
        let Ok(ctl) = ControlClient::new(&peer) else {
            std::thread::sleep(Duration::from_millis(500));
            continue;
        };
        while !stop.load(Ordering::SeqCst) {
            match ctl.status(Duration::from_secs(2)) {
                Ok(s) => *gw.status.lock().unwrap_or_else(|p| p.into_inner()) = Some((Instant::now(), s)),
                Err(_) => break, // new ports: the server may have been restarted
            }
            std::thread::sleep(Duration::from_millis(500));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

impl Gateway {
    /// The server's status if it answered in the last 3 s.
    fn live_status(&self) -> Option<Box<ControlResponse>> {
        let g = self.status.lock().unwrap_or_else(|p| p.into_inner());
        g.as_ref().filter(|(t, _)| t.elapsed() < Duration::from_secs(3)).map(|(_, s)| s.clone())
    }

    fn metadata(&self) -> Value {
        let keys = map(vec![
            ("image", Value::from(self.keys.image.as_str())),
            ("state", Value::from(self.keys.state.as_str())),
            ("prompt", Value::from(self.keys.prompt.as_str())),
            ("noise_seed", Value::from(self.keys.seed.as_str())),
        ]);
        let mut m = vec![
            ("server", Value::from("lmoe")),
            ("protocol", Value::from(PROTOCOL_VERSION)),
            ("namespace", Value::from(self.namespace.as_str())),
            ("keys", keys),
        ];
        let status = self.live_status();
        // The head set this gateway asks: the named one, or the server's default (the first).
        let set = status.as_ref().and_then(|s| {
            s.head_sets()
                .iter()
                .find(|h| if self.heads.is_empty() { true } else { h.name_text() == self.heads })
                .copied()
        });
        match (&status, set) {
            (Some(_), Some(h)) => m.extend([
                ("reachable", Value::Boolean(true)),
                ("heads", Value::from(h.name_text())),
                ("checkpoint", Value::from(h.source_text())),
                ("checkpoint_version", Value::from(h.version)),
                ("checkpoint_hash", Value::from(h.hash)),
                ("action_dim", Value::from(h.action_dim)),
                ("action_horizon", Value::from(h.horizon)),
                ("n_action_steps", Value::from(h.action_steps)),
                ("state_dim", Value::from(h.proprio_dim)),
            ]),
            (Some(_), None) => m.extend([
                ("reachable", Value::Boolean(true)),
                ("heads", Value::from(self.heads.as_str())),
                ("error", Value::from(format!("the server serves no head set '{}'", self.heads))),
            ]),
            (None, _) => m.push(("reachable", Value::Boolean(false))),
        }
        map(m)
    }
}

/// The socket, plain or TLS, as one stream.
trait Duplex: Read + Write + Send {}
impl<T: Read + Write + Send> Duplex for T {}

/// Removes a connection from the count and the socket list when it ends.
struct Registered<'g> {
    gw: &'g Gateway,
    id: u64,
}

impl Drop for Registered<'_> {
    fn drop(&mut self) {
        self.gw.connections.fetch_sub(1, Ordering::SeqCst);
        self.gw.sockets.lock().unwrap_or_else(|p| p.into_inner()).remove(&self.id);
    }
}

fn connection(gw: &Gateway, tcp: TcpStream) -> Result<()> {
    tcp.set_nonblocking(false)?;
    tcp.set_nodelay(true)?;
    tcp.set_read_timeout(Some(gw.handshake_timeout))?;
    tcp.set_write_timeout(Some(Duration::from_secs(10)))?;
    let ctl = tcp.try_clone()?;
    let id = gw.next_id.fetch_add(1, Ordering::SeqCst);
    let n = gw.connections.fetch_add(1, Ordering::SeqCst) + 1;
    gw.sockets.lock().unwrap_or_else(|p| p.into_inner()).insert(id, ctl.try_clone()?);
    let _registered = Registered { gw, id };
    let mut stream: Box<dyn Duplex> = match &gw.tls {
        Some(cfg) => {
            let conn = rustls::ServerConnection::new(cfg.clone()).context("TLS")?;
            Box::new(rustls::StreamOwned::new(conn, tcp))
        }
        None => Box::new(tcp),
    };
    let deadline = Instant::now() + gw.handshake_timeout;
    let head = http::read_head(&mut stream, 16 << 10, deadline).context("the opening request")?;
    let opening = match http::parse(&head) {
        Ok(o) => o,
        Err(e) => {
            let _ = http::respond(&mut stream, 400, "Bad Request", &format!("{e}\n"));
            bail!("{e}");
        }
    };
    if opening.path == "/healthz" {
        return match gw.live_status() {
            Some(_) => Ok(http::respond(&mut stream, 200, "OK", "OK\n")?),
            None => Ok(http::respond(&mut stream, 503, "Service Unavailable", "the lmoe server does not answer\n")?),
        };
    }
    if !opening.upgrade {
        http::respond(&mut stream, 400, "Bad Request", "an openpi WebSocket endpoint: connect with openpi-client\n")?;
        bail!("not a WebSocket request ({})", opening.path);
    }
    if let Some(key) = &gw.api_key {
        if !http::authorized(opening.authorization.as_deref(), key) {
            http::respond(&mut stream, 401, "Unauthorized", "missing or wrong API key (Authorization: Api-Key ...)\n")?;
            bail!("refused: missing or wrong API key");
        }
    }
    if n > gw.max_connections {
        http::respond(&mut stream, 503, "Service Unavailable", "too many connections (--max-connections)\n")?;
        bail!("refused: {n} connections, at most {}", gw.max_connections);
    }
    let mut ws = tungstenite::accept_with_config(http::Replay::new(head, stream), Some(gw.ws_config))
        .map_err(|e| anyhow::anyhow!("WebSocket handshake: {e}"))?;
    ctl.set_read_timeout(Some(gw.idle_timeout))?;
    tracing::info!(id, connections = n, "openpi client connected");
    ws.send(Message::binary(encode(&gw.metadata())))?;
    serve(gw, &mut ws)
}

/// An error for the client: openpi's text frame, then a close with `code`.
fn fail<S: Read + Write>(ws: &mut WebSocket<S>, code: CloseCode, msg: &str) -> Result<()> {
    let _ = ws.send(Message::text(msg));
    let _ = ws.close(Some(CloseFrame { code, reason: "see the previous text frame".into() }));
    // Let the close handshake finish (bounded by the idle timeout).
    while ws.read().is_ok() {}
    bail!("{msg}")
}

fn serve<S: Read + Write>(gw: &Gateway, ws: &mut WebSocket<S>) -> Result<()> {
    let mut prev_total: Option<Duration> = None;
    // How long this connection's recent requests took from hand-off to answer, for `--wait hybrid`.
    let mut answered = lmoe_client::wait::Recent::default();
    // Token bucket of the rate limit: one second's worth of burst.
    let (mut tokens, mut refilled) = (gw.max_rate, Instant::now());
    loop {
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Capacity(e)) => {
                return fail(
                    ws,
                    CloseCode::Size,
                    &format!("lmoe gateway: message too large ({e}; --max-message-bytes)"),
                )
            }
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => return Ok(()),
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
            {
                bail!("nothing received for {:?} (--idle-timeout): closed", gw.idle_timeout)
            }
            Err(e) => bail!("{e}"),
        };
        let started = Instant::now();
        let received_ns = lmoe_client::monotonic_ns();
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => {
                return fail(ws, CloseCode::Unsupported, "lmoe gateway: observations are msgpack in binary frames")
            }
            Message::Close(_) => return Ok(()),
            _ => continue, // ping and pong: tungstenite answers pings itself
        };
        tokens = (tokens + refilled.elapsed().as_secs_f64() * gw.max_rate).min(gw.max_rate);
        refilled = Instant::now();
        if tokens < 1.0 {
            return fail(
                ws,
                CloseCode::Policy,
                &format!("lmoe gateway: over {} observations per second (--max-rate)", gw.max_rate),
            );
        }
        tokens -= 1.0;
        let obs = match codec::decode_observation(&bytes, &gw.keys, gw.default_prompt.as_deref(), &gw.limits) {
            Ok(o) => o,
            Err(e) => return fail(ws, CloseCode::Policy, &format!("lmoe gateway: bad observation: {e}")),
        };
        drop(bytes);
        let (tx, rx) = mpsc::sync_channel(1);
        if gw.jobs.send(Job { obs, answer: tx }).is_err() {
            return fail(ws, CloseCode::Away, "lmoe gateway: stopping");
        }
        let handed = Instant::now();
        let computed = match await_answer(&rx, gw.wait, answered.low().map(|d| handed + d), gw.answer_timeout) {
            Some(Ok(c)) => c,
            Some(Err(msg)) => return fail(ws, CloseCode::Error, &msg),
            None => return fail(ws, CloseCode::Error, "lmoe gateway: no answer from the policy server in time"),
        };
        answered.record(handed.elapsed());
        let reply = response(&computed, prev_total, (received_ns, lmoe_client::monotonic_ns()));
        ws.send(Message::binary(encode(&reply)))?;
        prev_total = Some(started.elapsed());
    }
}

/// The lane's answer, waited for as `mode` says (`due`: when it is expected), at most
/// `timeout`; `None` if none came (or the lane went away).
fn await_answer<T>(
    rx: &mpsc::Receiver<T>,
    mode: lmoe_client::WaitMode,
    due: Option<Instant>,
    timeout: Duration,
) -> Option<T> {
    use lmoe_client::wait::Step;
    let end = Instant::now() + timeout;
    loop {
        let now = Instant::now();
        if now >= end {
            return None;
        }
        let nap = match mode.step(now, due) {
            Step::Spin => match rx.try_recv() {
                Ok(v) => return Some(v),
                Err(mpsc::TryRecvError::Empty) => {
                    lmoe_client::wait::spin_pause();
                    continue;
                }
                Err(mpsc::TryRecvError::Disconnected) => return None,
            },
            Step::Sleep(Some(until_window)) => until_window.min(end - now),
            Step::Sleep(None) => end - now,
        };
        match rx.recv_timeout(nap) {
            Ok(v) => return Some(v),
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => return None,
        }
    }
}

/// openpi's response: `actions` (horizon x action_dim, robot units), `server_timing`, and
/// lmoe's own record of the chunk under `lmoe`.
/// `gateway_ns`: when the observation had arrived whole and when the chunk was about to be
/// encoded (CLOCK_MONOTONIC, the server's stamps' clock).
fn response(c: &Computed, prev_total: Option<Duration>, gateway_ns: (u64, u64)) -> Value {
    let ch: &ActionChunk = &c.chunk;
    let (h, d) = (ch.horizon as usize, ch.action_dim as usize);
    let actions = &ch.actions[..(h * d).min(ch.actions.len())];
    let mut timing = vec![("infer_ms", Value::from(c.infer.as_secs_f64() * 1e3))];
    if let Some(p) = prev_total {
        timing.push(("prev_total_ms", Value::from(p.as_secs_f64() * 1e3)));
    }
    let steps = (ch.n_steps as usize).min(ch.experts.len());
    let stamps = map(StageStamps::NAMES.iter().zip(ch.stamps.as_array()).map(|(n, v)| (*n, Value::from(v))).collect());
    let experts: Vec<Value> = ch.experts[..steps].iter().map(|&e| Value::from(e)).collect();
    let lmoe = map(vec![
        ("request_id", Value::from(ch.request_id)),
        ("checkpoint_version", Value::from(ch.checkpoint_version)),
        ("checkpoint_hash", Value::from(ch.checkpoint_hash)),
        ("frame_sequence", Value::from(ch.frame_sequence)),
        ("n_action_steps", Value::from(ch.n_action_steps)),
        ("expert", ch.experts[..steps].last().map_or(Value::Nil, |&e| Value::from(e))),
        ("experts", Value::Array(experts)),
        ("stamps_ns", stamps),
        ("gateway_received_ns", Value::from(gateway_ns.0)),
        ("gateway_replying_ns", Value::from(gateway_ns.1)),
    ]);
    map(vec![("actions", codec::ndarray_f32(actions, &[h, d])), ("server_timing", map(timing)), ("lmoe", lmoe)])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each wait mode returns the answer a lane sends, none after the timeout, none when the
    /// lane is gone; the hybrid also when the answer comes before or long after its window.
    #[test]
    fn every_wait_mode_takes_the_answer_and_times_out_without_one() {
        use lmoe_client::WaitMode;
        let modes = [WaitMode::Sleep, WaitMode::Spin, WaitMode::Hybrid { budget: Duration::from_micros(300) }];
        for mode in modes {
            for (delay_ms, due_ms) in [(0, None), (5, Some(5)), (1, Some(20)), (30, Some(2))] {
                let (tx, rx) = mpsc::sync_channel(1);
                let t = std::thread::spawn(move || {
                    std::thread::sleep(Duration::from_millis(delay_ms));
                    tx.send(7u32).unwrap();
                });
                let due = due_ms.map(|ms| Instant::now() + Duration::from_millis(ms));
                assert_eq!(
                    await_answer(&rx, mode, due, Duration::from_secs(5)),
                    Some(7),
                    "{mode} {delay_ms} {due_ms:?}"
                );
                t.join().unwrap();
            }
            let (tx, rx) = mpsc::sync_channel::<u32>(1);
            let started = Instant::now();
            assert_eq!(await_answer(&rx, mode, Some(started), Duration::from_millis(50)), None, "{mode}");
            assert!(started.elapsed() >= Duration::from_millis(50), "{mode}: returned before the timeout");
            drop(tx);
            assert_eq!(await_answer(&rx, mode, None, Duration::from_secs(5)), None, "{mode}: the lane is gone");
        }
    }

    #[test]
    fn only_loopback_listens_without_tls_unless_allowed() {
        assert!(listen_addr(&["127.0.0.1:8000".into()], false, false).is_ok());
        assert!(listen_addr(&["localhost:8000".into()], false, false).is_ok());
        let e = listen_addr(&["0.0.0.0:8000".into()], false, false).unwrap_err().to_string();
        assert!(e.contains("not loopback") && e.contains("--tls-cert"), "{e}");
        assert!(listen_addr(&["0.0.0.0:8000".into()], true, false).is_ok());
        assert!(listen_addr(&["0.0.0.0:8000".into()], false, true).is_ok());
        let e = listen_addr(&[], false, false).unwrap_err().to_string();
        assert!(e.contains("exactly one"), "{e}");
        assert!(listen_addr(&["8000".into()], false, false).is_err());
    }
}
