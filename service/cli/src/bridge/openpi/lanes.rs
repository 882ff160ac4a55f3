//! Lanes: the threads that talk to the policy server. Each owns one camera stream and one
//! policy client (iceoryx2 ports stay on the thread that made them) and computes one
//! request at a time: publish the observation's image on its stream, ask for a chunk on
//! exactly that frame, wait. Several lanes on several streams (`--cameras`) let several
//! robots' requests reach the server at once; with one, they queue.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use lmoe_client::{ActQuery, CameraPublisher, ClientError, FrameGeometry, Peer, PolicyClient};
use lmoe_schema::{ActionChunk, FrameSelector, PixelFormat, Status};

use super::codec::Observation;

/// One request for a lane, and where its answer goes.
pub struct Job {
    pub obs: Observation,
    pub answer: SyncSender<Result<Computed, String>>,
}

/// A chunk and what the lane measured of it.
pub struct Computed {
    pub chunk: Box<ActionChunk>,
    /// From handing the frame to shared memory to the chunk's arrival.
    pub infer: Duration,
}

/// Shared by the lanes: the queue they take jobs from.
pub type Queue = Arc<Mutex<Receiver<Job>>>;

/// What a lane needs to know.
#[derive(Clone)]
pub struct LaneConfig {
    pub namespace: String,
    pub camera: String,
    /// The head set every request asks (`""`: the server's default).
    pub heads: String,
    pub max_frame_bytes: usize,
    pub timeout: Duration,
    /// `--wait`: how the lane waits for the server's chunk.
    pub wait: lmoe_client::WaitMode,
}

/// Take jobs until `stop`. Ports are made on the first job and again after a transport
/// failure (the server was restarted, say): that job is answered with the failure.
pub fn run_lane(cfg: LaneConfig, queue: Queue, stop: Arc<AtomicBool>) {
    let mut pending: Option<Job> = None;
    while !stop.load(Ordering::SeqCst) {
        let job = match pending.take() {
            Some(j) => j,
            None => match next_job(&queue) {
                Some(j) => j,
                None => continue,
            },
        };
        let peer = match Peer::new(&cfg.namespace, "openpi-gateway") {
            Ok(p) => p,
            Err(e) => {
                let _ = job.answer.send(Err(format!("lmoe gateway: {e}")));
                std::thread::sleep(Duration::from_millis(200));
                continue;
            }
        };
        pending = serve_with(&cfg, &peer, job, &queue, &stop);
    }
}

fn next_job(queue: &Queue) -> Option<Job> {
    let rx = queue.lock().unwrap_or_else(|p| p.into_inner());
    rx.recv_timeout(Duration::from_millis(200)).ok()
}

/// Serve jobs on one set of ports until a transport failure; returns the job that arrived
/// when ports could not be made (to be retried with new ones), if any.
fn serve_with(cfg: &LaneConfig, peer: &Peer, first: Job, queue: &Queue, stop: &AtomicBool) -> Option<Job> {
    let ports = CameraPublisher::for_camera(peer, &cfg.camera, cfg.max_frame_bytes)
        .and_then(|camera| Ok((camera, PolicyClient::new(peer)?)));
    let (mut camera, mut client) = match ports {
        Ok((camera, mut client)) => {
            client.set_wait_mode(cfg.wait);
            (camera, client)
        }
        Err(e) => {
            let _ = first.answer.send(Err(unreachable(cfg, &e)));
            return None;
        }
    };
    let mut job = Some(first);
    while !stop.load(Ordering::SeqCst) {
        let Some(j) = job.take().or_else(|| next_job(queue)) else { continue };
        match compute(cfg, &mut camera, &mut client, &j.obs) {
            Ok(c) => {
                let _ = j.answer.send(Ok(c));
            }
            Err(Failure::Refused(msg)) => {
                let _ = j.answer.send(Err(msg));
            }
            Err(Failure::Transport(e)) => {
                let _ = j.answer.send(Err(unreachable(cfg, &e)));
                return None;
            }
        }
    }
    None
}

fn unreachable(cfg: &LaneConfig, e: &ClientError) -> String {
    format!("lmoe gateway: the policy server (namespace '{}') is not reachable: {e}", cfg.namespace)
}

enum Failure {
    /// The request was answered with a refusal, or its observation does not fit: the ports
    /// are fine.
    Refused(String),
    /// The ports failed: make new ones.
    Transport(ClientError),
}

fn compute(
    cfg: &LaneConfig,
    camera: &mut CameraPublisher,
    client: &mut PolicyClient<'_>,
    obs: &Observation,
) -> Result<Computed, Failure> {
    let geom = FrameGeometry::packed(obs.width, obs.height, PixelFormat::Rgb8);
    if geom.bytes() != obs.rgb.len() {
        return Err(Failure::Refused(format!(
            "lmoe gateway: image of {} bytes for {}x{}",
            obs.rgb.len(),
            obs.width,
            obs.height
        )));
    }
    let started = Instant::now();
    let published = camera
        .publish(geom, None, |buf| {
            for (d, s) in buf.iter_mut().zip(&obs.rgb) {
                d.write(*s);
            }
        })
        .map_err(|e| match e {
            ClientError::FrameTooLarge { .. } => Failure::Refused(format!("lmoe gateway: {e} (--max-frame-bytes)")),
            e => Failure::Transport(e),
        })?;
    let mut q = ActQuery::new(&obs.prompt, &obs.state);
    // This frame and no other: the stream is this lane's alone.
    q.frame = FrameSelector::AtLeast(published.sequence);
    q.noise_seed = obs.noise_seed;
    q.camera = &cfg.camera;
    q.heads = &cfg.heads;
    let reply = client.request(&q, cfg.timeout).map_err(|e| match e {
        ClientError::Wire { .. } | ClientError::Rejected { .. } => Failure::Refused(format!("lmoe gateway: {e}")),
        e => Failure::Transport(e),
    })?;
    let infer = started.elapsed();
    if reply.status != Status::Ok {
        return Err(Failure::Refused(format!(
            "lmoe server refused the request ({}): {}",
            reply.status.name(),
            reply.chunk.error_text()
        )));
    }
    if reply.chunk.frame_sequence != published.sequence {
        // Another publisher on this stream (a second gateway, a camera process): the chunk
        // saw someone else's image.
        return Err(Failure::Refused(format!(
            "lmoe gateway: the server computed on frame {} of stream '{}', not this request's {} (does another process publish on it?)",
            reply.chunk.frame_sequence, cfg.camera, published.sequence
        )));
    }
    Ok(Computed { chunk: reply.chunk, infer })
}
