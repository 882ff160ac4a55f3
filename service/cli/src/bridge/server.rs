//! `--side server`: the cameras and robot, stood in for on the server's host.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use lmoe_client::{monotonic_ns, CameraPublisher, ClientError, ControlClient, Peer, PolicyClient};
use lmoe_schema::{
    ActRequest, ActRequestRtc, ActionChunk, ActionChunkRtc, ControlOp, ControlRequest, ControlResponse, Pod, RtcInfo,
    Status, PROTOCOL_VERSION,
};
use zenoh::Wait;

use super::codec;
use super::{camera_of_key, keys, zerr, Bridge};

pub(super) fn server_side(a: &Bridge, session: &zenoh::Session, stop: &Arc<AtomicBool>) -> Result<()> {
    let [k_frames, k_act, k_act_rtc, k_control, k_clock] = keys(&a.key);
    // The clock: answered on Zenoh's own threads, no iceoryx2 involved.
    let _clock = session
        .declare_queryable(&k_clock)
        .callback(|q| {
            let t1 = monotonic_ns();
            let key = q.key_expr().clone();
            let mut b = t1.to_le_bytes().to_vec();
            b.extend_from_slice(&monotonic_ns().to_le_bytes());
            let _ = q.reply(key, b).wait();
        })
        .wait()
        .map_err(zerr("declaring the clock queryable"))?;
    // Frames: only each stream's newest one waits.
    let latest: Arc<(Mutex<HashMap<String, zenoh::sample::Sample>>, Condvar)> = Arc::default();
    let mut frame_subscribers = Vec::new();
    for key in [k_frames.clone(), format!("{k_frames}/*")] {
        let (l, prefix) = (latest.clone(), k_frames.clone());
        let subscriber = session
            .declare_subscriber(&key)
            .callback(move |sample| {
                let Some(camera) = camera_of_key(&prefix, sample.key_expr().as_str()) else { return };
                let (m, cv) = &*l;
                m.lock().unwrap_or_else(|p| p.into_inner()).insert(camera.to_string(), sample);
                cv.notify_one();
            })
            .wait()
            .map_err(zerr("declaring a frame subscriber"))?;
        frame_subscribers.push(subscriber);
    }
    let _frame_subscribers = frame_subscribers;
    let acts = session.declare_queryable(&k_act).wait().map_err(zerr("declaring the act queryable"))?;
    let rtc_acts = session.declare_queryable(&k_act_rtc).wait().map_err(zerr("declaring the act_rtc queryable"))?;
    let controls = session.declare_queryable(&k_control).wait().map_err(zerr("declaring the control queryable"))?;
    let ns = a.ns.namespace.clone();
    let (max_bytes, timeout) = (a.max_frame_bytes, a.timeout);

    let s1 = stop.clone();
    let ns1 = ns.clone();
    let frame_thread = std::thread::Builder::new().name("bridge-frames".into()).spawn(move || -> Result<()> {
        let peer = Peer::new(&ns1, "bridge-camera")?;
        // Each stream's publisher, made once the local server follows that camera (until
        // then its frames are dropped), retried every 500 ms.
        let mut cameras: HashMap<String, (Option<CameraPublisher>, Instant)> = HashMap::new();
        let (m, cv) = &*latest;
        while !s1.load(Ordering::SeqCst) {
            let ready: Vec<(String, zenoh::sample::Sample)> = {
                let g = m.lock().unwrap_or_else(|p| p.into_inner());
                let mut g = cv
                    .wait_timeout_while(g, Duration::from_millis(200), |g| g.is_empty())
                    .unwrap_or_else(|p| p.into_inner())
                    .0;
                g.drain().collect()
            };
            for (name, sample) in ready {
                let b = sample.payload().to_bytes();
                let (mut h, payload) = match codec::decode(sample.encoding(), &b, max_bytes) {
                    Ok(f) => f,
                    Err(e) => {
                        tracing::warn!(camera = %name, error = %e, "frame from the link dropped");
                        continue;
                    }
                };
                // The offset's error must not put a frame in this clock's future.
                let now = monotonic_ns();
                h.capture_ns = h.capture_ns.min(now);
                h.publish_ns = h.publish_ns.min(now);
                if !cameras.contains_key(&name) && cameras.len() >= lmoe_schema::MAX_CAMERAS {
                    continue; // no server follows more streams than that
                }
                let (camera, retry) = cameras.entry(name.clone()).or_insert((None, Instant::now()));
                if camera.is_none() && Instant::now() >= *retry {
                    match CameraPublisher::for_camera(&peer, &name, max_bytes) {
                        Ok(c) => *camera = Some(c),
                        Err(_) => *retry = Instant::now() + Duration::from_millis(500),
                    }
                }
                if let Some(c) = camera {
                    if let Err(ClientError::FrameTooLarge { got, max }) = c.publish_with_header(h, &payload) {
                        tracing::warn!(camera = %name, got, max, "frame larger than --max-frame-bytes: dropped");
                    }
                }
            }
        }
        Ok(())
    })?;

    let act_thread = spawn_act_thread("bridge-act", &ns, "bridge-robot", acts, stop.clone(), move |policy, ns, b| {
        let chunk = match ActRequest::from_bytes(b) {
            None => error_chunk(0, Status::BadRequest, "bridge: not an ActRequest"),
            Some(req) => forward_act(policy, req, timeout, ns),
        };
        chunk.as_bytes().to_vec()
    })?;
    let rtc_thread =
        spawn_act_thread("bridge-act-rtc", &ns, "bridge-robot-rtc", rtc_acts, stop.clone(), move |policy, ns, b| {
            let out = match ActRequestRtc::from_bytes(b) {
                None => ActionChunkRtc {
                    chunk: error_chunk(0, Status::BadRequest, "bridge: not an ActRequestRtc"),
                    rtc: RtcInfo::default(),
                },
                Some(req) => forward_act_rtc(policy, req, timeout, ns),
            };
            out.as_bytes().to_vec()
        })?;

    let s3 = stop.clone();
    let control_thread = std::thread::Builder::new().name("bridge-control".into()).spawn(move || -> Result<()> {
        let peer = Peer::new(&ns, "bridge-control")?;
        let ctl = ControlClient::new(&peer)?;
        while !s3.load(Ordering::SeqCst) {
            let Ok(Some(q)) = controls.recv_timeout(Duration::from_millis(200)) else { continue };
            let key = q.key_expr().clone();
            let bytes = q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
            let Some(req) = ControlRequest::from_bytes(&bytes) else { continue };
            let swap = req.op == ControlOp::Swap as u32;
            let wait = if swap { timeout + Duration::from_secs(60) } else { timeout };
            match ctl.call_raw(req, if swap { 2 } else { 1 }, wait) {
                Ok(rs) => {
                    for r in rs {
                        let _ = q.reply(key.clone(), r.as_bytes().to_vec()).wait();
                    }
                }
                Err(e) => {
                    let mut r = ControlResponse::zeroed();
                    r.protocol = PROTOCOL_VERSION;
                    r.request_id = req.request_id;
                    r.final_response = 1;
                    r.set_message(Status::Unreachable, &format!("bridge (server host): {e}"));
                    let _ = q.reply(key, r.as_bytes().to_vec()).wait();
                }
            }
        }
        Ok(())
    })?;
    println!("lmoe bridge: ready (namespace {})", a.ns.namespace);
    let threads = [("frames", frame_thread), ("act", act_thread), ("act_rtc", rtc_thread), ("control", control_thread)];
    for (name, t) in threads {
        match t.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => bail!("bridge {name} thread: {e:#}"),
            Err(_) => bail!("bridge {name} thread panicked"),
        }
    }
    Ok(())
}

pub(super) type Queries = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

/// A thread that answers every query on `queries` with `answer(policy, ns, request bytes)`,
/// from a [`PolicyClient`] of its own (iceoryx2 ports stay on the thread that made them).
pub(super) fn spawn_act_thread(
    name: &str,
    ns: &str,
    role: &'static str,
    queries: Queries,
    stop: Arc<AtomicBool>,
    answer: impl Fn(&mut PolicyClient<'_>, &str, &[u8]) -> Vec<u8> + Send + 'static,
) -> std::io::Result<std::thread::JoinHandle<Result<()>>> {
    let ns = ns.to_string();
    std::thread::Builder::new().name(name.into()).spawn(move || -> Result<()> {
        let peer = Peer::new(&ns, role)?;
        let mut policy = PolicyClient::new(&peer)?;
        while !stop.load(Ordering::SeqCst) {
            let Ok(Some(q)) = queries.recv_timeout(Duration::from_millis(200)) else { continue };
            let key = q.key_expr().clone();
            let bytes = q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
            let _ = q.reply(key, answer(&mut policy, &ns, &bytes)).wait();
        }
        Ok(())
    })
}

pub(super) fn error_chunk(request_id: u64, status: Status, msg: &str) -> ActionChunk {
    let mut c = ActionChunk::zeroed();
    c.protocol = PROTOCOL_VERSION;
    c.request_id = request_id;
    c.set_error(status, msg);
    c
}

/// Send one request to the local server and wait for its chunk; a transport failure is an
/// `unreachable` chunk saying what happened here.
pub(super) fn forward_act(policy: &mut PolicyClient<'_>, req: ActRequest, timeout: Duration, ns: &str) -> ActionChunk {
    let id = req.request_id;
    let r = policy.send_raw(req).and_then(|id| policy.wait_for(id, timeout));
    match r {
        Ok(reply) => *reply.chunk,
        Err(e) => error_chunk(id, Status::Unreachable, &format!("bridge (server host, namespace {ns}): {e}")),
    }
}

/// [`forward_act`] for a real-time chunking request: the server's `RtcInfo` comes back with
/// the chunk.
pub(super) fn forward_act_rtc(
    policy: &mut PolicyClient<'_>,
    req: ActRequestRtc,
    timeout: Duration,
    ns: &str,
) -> ActionChunkRtc {
    let id = req.request.request_id;
    let r = policy.send_raw_rtc(req).and_then(|id| policy.wait_for(id, timeout));
    match r {
        Ok(reply) => ActionChunkRtc { chunk: *reply.chunk, rtc: reply.rtc.unwrap_or_default() },
        Err(e) => ActionChunkRtc {
            chunk: error_chunk(id, Status::Unreachable, &format!("bridge (server host, namespace {ns}): {e}")),
            rtc: RtcInfo::default(),
        },
    }
}
