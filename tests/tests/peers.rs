//! A peer cannot take the server down. One test per class of hostile or broken peer, each
//! through a real `lmoe serve` process, each ending with the server alive and serving a
//! normal client: floods of dropped requests, checkpoints changed under a load, special
//! files, frames stamped in the future, services created first by a third party, a server
//! that dies under a waiting `swap --wait`, exact frame counters, and random peer actions.

use std::ffi::CString;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use lmoe_client::{ActQuery, CameraPublisher, ControlClient, FrameGeometry, Peer, PolicyClient};
use lmoe_schema::{ActRequest, ControlResponse, FrameHeader, PixelFormat, Pod, Status, PROTOCOL_VERSION};
use lmoe_tests::{
    camera_on, fixture, rss_kib, tiny_server, two_tiny_checkpoints, unique_namespace, wait_for_server, Proc, TempDir,
};

const PROPRIO: [f32; 7] = [0.1, -0.2, 0.3, 0.0, 0.0, 0.5, -1.0];

fn quiet() {
    set_log_level(LogLevel::Error);
}

/// One ordinary request: the server still serves.
fn normal_request(ns: &str) -> Box<lmoe_schema::ActionChunk> {
    let peer = Peer::new(ns, "normal-client").expect("peer");
    let mut c = PolicyClient::new(&peer).expect("client");
    let r = c.request(&ActQuery::new("pick up the red block", &PROPRIO), Duration::from_secs(30)).expect("answer");
    assert_eq!(r.status, Status::Ok, "a normal request after the fault: {}", r.chunk.error_text());
    r.chunk
}

fn status(ns: &str) -> Box<ControlResponse> {
    wait_for_server(ns, Duration::from_secs(10))
}

fn alive(p: &mut Proc) -> bool {
    matches!(p.child.try_wait(), Ok(None))
}

/// Every request the server received is answered, abandoned or still waiting.
fn assert_accounted(s: &ControlResponse) {
    let c = s.counters;
    assert_eq!(
        c.requests,
        c.responses_ok + c.responses_error + c.requests_abandoned + c.requests_waiting,
        "counters do not account for every request: {c:?}"
    );
}

/// Wait until the server holds no waiting request.
fn settle(ns: &str) -> Box<ControlResponse> {
    let end = Instant::now() + Duration::from_secs(20);
    loop {
        let s = status(ns);
        if s.counters.requests_waiting == 0 {
            return s;
        }
        assert!(Instant::now() < end, "requests still waiting: {:?}", s.counters);
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn flooding_client_that_drops_responses_neither_stops_the_server_nor_starves_a_robot() {
    quiet();
    let tmp = TempDir::new("flood");
    let ns = unique_namespace("flood");
    let mut srv = tiny_server(&ns, &[], tmp.path());
    let _cam = camera_on(&ns, &fixture("tiny").join("frame.png"), "30", tmp.path());

    // The flooder: sends as fast as it can and drops every pending response unread; a
    // second client keeps its pending responses and never reads them.
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let flood = {
        let (ns, stop, sent) = (ns.clone(), stop.clone(), sent.clone());
        std::thread::spawn(move || {
            let peer = Peer::new(&ns, "flooder").expect("peer");
            let act = peer.act().expect("open act");
            let dropper = act.client_builder().create().expect("client");
            let hoarder = act.client_builder().create().expect("client");
            let wake = peer.server_wake().expect("wake").notifier_builder().create().expect("notifier");
            let mut hoard = Vec::new();
            let mut req = ActRequest::zeroed();
            req.set_instruction("pick up the red block").unwrap();
            req.set_proprio(&PROPRIO).unwrap();
            while !stop.load(Ordering::SeqCst) {
                req.request_id += 1;
                if dropper.send_copy(req).is_ok() {
                    sent.fetch_add(1, Ordering::SeqCst);
                }
                if hoard.len() < lmoe_schema::services::ACT_MAX_ACTIVE_PER_CLIENT {
                    if let Ok(p) = hoarder.send_copy(req) {
                        sent.fetch_add(1, Ordering::SeqCst);
                        hoard.push(p);
                    }
                }
                let _ = wake.notify_with_custom_event_id(EventId::new(lmoe_schema::services::WAKE_ACT));
                std::thread::sleep(Duration::from_micros(200));
            }
        })
    };
    std::thread::sleep(Duration::from_secs(1));
    let pid = srv.child.id();
    let (rss0, heap0) = (rss_kib(pid), status(&ns).counters.heap_live_bytes);

    // A robot at 50 Hz beside the flood gets every chunk it asks for.
    let mut robot = Proc::lmoe(
        "robot",
        &["robot", "--namespace", &ns, "--rate-hz", "50", "--requests", "40", "--timeout", "5000ms", "--json"],
        tmp.path(),
    );
    let st = robot.wait_timeout(Duration::from_secs(120)).expect("robot finishes");
    let out = std::fs::read_to_string(tmp.path().join("robot.out")).unwrap();
    assert!(st.success(), "robot failed: {}", std::fs::read_to_string(tmp.path().join("robot.err")).unwrap());
    let report: serde_json::Value = serde_json::from_str(out.lines().last().expect("report")).unwrap();
    assert_eq!(report["ok"], 40, "every chunk under the flood: {report}");
    assert_eq!(report["requests_sent"], 40, "{report}");
    assert_eq!(report["timeouts"], 0, "{report}");
    assert_eq!(report["server_gone"], 0, "{report}");
    assert!(report["errors"].as_object().unwrap().is_empty(), "{report}");

    let (rss1, heap1) = (rss_kib(pid), status(&ns).counters.heap_live_bytes);
    stop.store(true, Ordering::SeqCst);
    flood.join().unwrap();
    assert!(alive(&mut srv), "the server survives the flood");
    let s = settle(&ns);
    let c = s.counters;
    assert_accounted(&s);
    let flood_sent = sent.load(Ordering::SeqCst);
    assert!(flood_sent > 1000, "the flood sent {flood_sent}");
    assert!(c.requests >= 40 && c.requests <= flood_sent + 40, "{c:?} for {flood_sent} flooded + 40");
    assert!(c.requests_abandoned > 0, "dropped requests are skipped, not computed: {c:?}");
    assert!(c.responses_ok < c.requests / 2, "the server computed most of the dropped requests: {c:?}");
    // Nothing accumulates: the live heap is exact, RSS loose (allocator caches: measured
    // right after the flood, up to +47 MiB on a 146 MiB server with the heap flat).
    assert!(heap1 <= heap0 + 4 * 1024 * 1024, "live heap grew from {heap0} to {heap1} bytes under the flood");
    assert!(rss1 <= rss0 + rss0 / 3 + 16 * 1024, "RSS grew from {rss0} to {rss1} KiB under the flood");
    normal_request(&ns);
}

/// Start a swap of `path` in a thread (waiting for the final answer).
fn swap_in_thread(ns: &str, path: &Path) -> std::thread::JoinHandle<Box<ControlResponse>> {
    let (ns, path) = (ns.to_string(), path.to_string_lossy().to_string());
    std::thread::spawn(move || {
        let peer = Peer::new(&ns, "swapper").expect("peer");
        let ctl = ControlClient::new(&peer).expect("control");
        let out = ctl.swap(&path, true, Duration::from_secs(60)).expect("swap answers");
        assert_eq!(out.first.status(), Some(Status::Accepted), "{}", out.first.message_text());
        out.last.expect("a final answer")
    })
}

fn mkfifo(p: &Path) {
    let c = CString::new(p.to_str().unwrap()).unwrap();
    // SAFETY: mkfifo(3) with a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo {}", p.display());
}

#[test]
fn checkpoint_rewritten_truncated_or_replaced_during_a_load_is_refused_and_the_live_one_serves() {
    quiet();
    let tmp = TempDir::new("changing-ckpt");
    let ns = unique_namespace("ckpt");
    let cks = tmp.path().join("cks");
    two_tiny_checkpoints(&cks, (5, 6));
    // The loader opens the file, then waits 1 s before reading it: the test changes the
    // file in that window.
    let mut srv = tiny_server(&ns, &["--test-load-pause", "1000ms"], tmp.path());
    let _cam = camera_on(&ns, &fixture("tiny").join("frame.png"), "30", tmp.path());
    let version = status(&ns).live_version;
    let live = cks.join("live.safetensors");
    let b = std::fs::read(cks.join("b.safetensors")).unwrap();
    type Change = Box<dyn Fn(&Path)>;
    let cases: Vec<(&str, Change, &str)> = vec![
        ("rewritten in place", Box::new(move |p: &Path| std::fs::write(p, &b).unwrap()), "changed while"),
        (
            "truncated",
            Box::new(|p: &Path| {
                let f = std::fs::OpenOptions::new().write(true).open(p).unwrap();
                let n = f.metadata().unwrap().len();
                f.set_len(n / 2).unwrap();
            }),
            "",
        ),
        (
            "replaced by a FIFO",
            Box::new(|p: &Path| {
                std::fs::remove_file(p).unwrap();
                mkfifo(p);
            }),
            "replaced",
        ),
        (
            "replaced by a directory",
            Box::new(|p: &Path| {
                std::fs::remove_file(p).unwrap();
                std::fs::create_dir(p).unwrap();
            }),
            "replaced",
        ),
        (
            "replaced by a device file",
            Box::new(|p: &Path| {
                std::fs::remove_file(p).unwrap();
                std::os::unix::fs::symlink("/dev/null", p).unwrap();
            }),
            "replaced",
        ),
    ];
    for (what, change, reason) in cases {
        let _ = std::fs::remove_dir(&live);
        let _ = std::fs::remove_file(&live);
        std::fs::copy(cks.join("a.safetensors"), &live).unwrap();
        let swap = swap_in_thread(&ns, &live);
        std::thread::sleep(Duration::from_millis(400));
        change(&live);
        let last = swap.join().expect("swap thread");
        assert_eq!(last.status(), Some(Status::BadCheckpoint), "{what}: {}", last.message_text());
        assert!(last.message_text().contains(reason), "{what}: reason '{}'", last.message_text());
        assert!(alive(&mut srv), "{what}: the server survives");
        assert_eq!(status(&ns).live_version, version, "{what}: the live checkpoint keeps serving");
        assert_eq!(normal_request(&ns).checkpoint_version, version, "{what}");
    }
    let _ = std::fs::remove_file(&live);
    // And a file left alone still swaps in.
    let last = swap_in_thread(&ns, &cks.join("b.safetensors")).join().unwrap();
    assert_eq!(last.status(), Some(Status::Ok), "{}", last.message_text());
}

#[test]
fn swap_to_a_fifo_directory_or_device_is_refused_at_once_and_the_loader_stays_free() {
    quiet();
    let tmp = TempDir::new("special-files");
    let ns = unique_namespace("special");
    let cks = tmp.path().join("cks");
    two_tiny_checkpoints(&cks, (7, 8));
    let mut srv = tiny_server(&ns, &[], tmp.path());
    let _cam = camera_on(&ns, &fixture("tiny").join("frame.png"), "30", tmp.path());
    let fifo = tmp.path().join("fifo.safetensors");
    mkfifo(&fifo);
    let dir = tmp.path().join("dir.safetensors");
    std::fs::create_dir(&dir).unwrap();
    let peer = Peer::new(&ns, "swapper").unwrap();
    let ctl = ControlClient::new(&peer).unwrap();
    for (path, reason) in [
        (fifo.as_path(), "a FIFO"),
        (dir.as_path(), "a directory"),
        (Path::new("/dev/zero"), "a device"),
        (Path::new("/dev/null"), "a device"),
    ] {
        let t = Instant::now();
        let out = ctl.swap(path.to_str().unwrap(), true, Duration::from_secs(30)).expect("answers");
        let last = out.last.expect("final answer");
        assert_eq!(last.status(), Some(Status::BadCheckpoint), "{}: {}", path.display(), last.message_text());
        assert!(last.message_text().contains(reason), "{}: {}", path.display(), last.message_text());
        assert!(t.elapsed() < Duration::from_secs(5), "{} took {:?}", path.display(), t.elapsed());
    }
    // No load is stuck: the next swap goes through (not swap_busy).
    let out = ctl.swap(cks.join("a.safetensors").to_str().unwrap(), true, Duration::from_secs(30)).unwrap();
    assert_eq!(out.last.unwrap().status(), Some(Status::Ok));
    assert!(alive(&mut srv));
    normal_request(&ns);
}

#[test]
fn frame_stamped_in_the_future_is_refused_and_never_served_once_the_camera_stops() {
    quiet();
    let tmp = TempDir::new("future-frame");
    let ns = unique_namespace("future");
    let mut srv = tiny_server(&ns, &["--max-frame-age", "400ms"], tmp.path());
    let peer = Peer::new(&ns, "liar-camera").unwrap();
    let g = FrameGeometry::packed(64, 48, PixelFormat::Rgb8);
    let mut cam = CameraPublisher::new(&peer, g.bytes()).unwrap();
    let robot = Peer::new(&ns, "robot").unwrap();
    let mut client = PolicyClient::new(&robot).unwrap();
    let ask = |c: &mut PolicyClient| {
        c.request(&ActQuery::new("pick up the red block", &PROPRIO), Duration::from_secs(30)).expect("answer")
    };
    // A frame an hour ahead of the clock, then the camera stops.
    let hour = 3_600_000_000_000;
    cam.publish(g, Some(lmoe_client::monotonic_ns() + hour), |b| b.fill(std::mem::MaybeUninit::new(90))).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    for _ in 0..3 {
        let r = ask(&mut client);
        assert_eq!(r.status, Status::BadFrame, "a future frame is refused: {}", r.chunk.error_text());
        assert!(r.chunk.error_text().contains("future"), "{}", r.chunk.error_text());
        std::thread::sleep(Duration::from_millis(300));
    }
    assert!(status(&ns).counters.bad_frames >= 1);
    // An honest frame is served; once the camera stops it goes stale, never "ok".
    cam.publish(g, None, |b| b.fill(std::mem::MaybeUninit::new(90))).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(ask(&mut client).status, Status::Ok);
    std::thread::sleep(Duration::from_millis(600));
    assert_eq!(ask(&mut client).status, Status::StaleFrame);
    assert!(alive(&mut srv));
}

#[test]
fn services_created_first_by_a_third_party_are_adopted_and_served() {
    quiet();
    let tmp = TempDir::new("third-party");
    let ns = unique_namespace("third");
    // A third party that creates every service first with iceoryx2's defaults
    // (`open_or_create` and no settings), and holds them for the whole test.
    let names = lmoe_schema::ServiceNames::new(&ns).unwrap();
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let sb = |n: &str| node.service_builder(&ServiceName::new(n).unwrap());
    let _frames = sb(&names.frames).publish_subscribe::<[u8]>().user_header::<FrameHeader>().open_or_create().unwrap();
    let _act = sb(&names.act).request_response::<ActRequest, lmoe_schema::ActionChunk>().open_or_create().unwrap();
    let _ctl =
        sb(&names.control).request_response::<lmoe_schema::ControlRequest, ControlResponse>().open_or_create().unwrap();
    let _sw = sb(&names.server_wake).event().open_or_create().unwrap();
    let _cw = sb(&names.client_wake).event().open_or_create().unwrap();

    let mut srv = tiny_server(&ns, &[], tmp.path());
    let _cam = camera_on(&ns, &fixture("tiny").join("frame.png"), "30", tmp.path());
    normal_request(&ns);
    assert!(alive(&mut srv));
    let log = std::fs::read_to_string(tmp.path().join("server.err")).unwrap();
    assert!(log.contains("adopted a service another process created"), "the server says what it adopted:\n{log}");
}

#[test]
fn swap_wait_ends_soon_when_the_server_dies_mid_swap() {
    quiet();
    let tmp = TempDir::new("swap-dies");
    let ns = unique_namespace("swapdies");
    let cks = tmp.path().join("cks");
    two_tiny_checkpoints(&cks, (9, 10));
    let mut srv = tiny_server(&ns, &["--test-load-pause", "60000ms"], tmp.path());
    let a = cks.join("a.safetensors");
    let mut swap = Proc::lmoe(
        "swap",
        &["swap", "--namespace", &ns, "--checkpoint", a.to_str().unwrap(), "--wait", "--timeout", "120s"],
        tmp.path(),
    );
    std::thread::sleep(Duration::from_millis(800));
    srv.signal(libc::SIGKILL);
    srv.wait_timeout(Duration::from_secs(5)).expect("killed");
    let t = Instant::now();
    let st = swap.wait_timeout(Duration::from_secs(20)).expect("swap --wait returns");
    assert!(t.elapsed() < Duration::from_secs(5), "swap --wait took {:?} to notice", t.elapsed());
    assert!(!st.success());
    let err = std::fs::read_to_string(tmp.path().join("swap.err")).unwrap();
    assert!(err.contains("went away"), "{err}");
    assert_eq!(err.lines().filter(|l| l.starts_with("lmoe: error")).count(), 1, "{err}");
}

#[test]
fn bad_frames_counts_every_bad_frame_received() {
    quiet();
    let tmp = TempDir::new("bad-frames");
    let ns = unique_namespace("badframes");
    let _srv = tiny_server(&ns, &[], tmp.path());
    let peer = Peer::new(&ns, "camera").unwrap();
    let g = FrameGeometry::packed(64, 48, PixelFormat::Rgb8);
    let mut cam = CameraPublisher::new(&peer, g.bytes()).unwrap();
    let (mut good, mut bad) = (0, 0);
    for i in 0..24u64 {
        let mut h = FrameHeader::zeroed();
        (h.protocol, h.format, h.sequence, h.width, h.height, h.stride) =
            (PROTOCOL_VERSION, PixelFormat::Rgb8 as u32, i + 1, 64, 48, 64 * 3);
        h.capture_ns = lmoe_client::monotonic_ns();
        h.publish_ns = h.capture_ns;
        match i % 3 {
            0 => good += 1,
            1 => {
                h.stride = 10;
                bad += 1
            }
            _ => {
                h.capture_ns += 10_000_000_000;
                bad += 1
            }
        }
        cam.publish_with_header(h, &vec![7u8; g.bytes()]).unwrap();
        std::thread::sleep(Duration::from_millis(40));
    }
    std::thread::sleep(Duration::from_millis(200));
    let c = status(&ns).counters;
    assert_eq!(c.frames_received, good + bad, "{c:?}");
    assert_eq!(c.bad_frames, bad, "every bad frame is counted, not only the newest when read: {c:?}");
}

#[test]
fn random_peer_actions_never_end_the_server() {
    quiet();
    let tmp = TempDir::new("chaos");
    let ns = unique_namespace("chaos");
    let secs = std::env::var("LMOE_CHAOS_SECS").unwrap_or_else(|_| "20".into());
    let mut srv = tiny_server(&ns, &[], tmp.path());
    let mut chaos = Proc::lmoe(
        "chaos",
        &["chaos", "--namespace", &ns, "--duration", &format!("{secs}s"), "--seed", "11"],
        tmp.path(),
    );
    let limit = Duration::from_secs_f64(secs.parse::<f64>().unwrap() + 60.0);
    let st = chaos.wait_timeout(limit).expect("chaos ends by itself");
    assert!(st.success(), "{}", std::fs::read_to_string(tmp.path().join("chaos.err")).unwrap());
    let actions: serde_json::Value =
        serde_json::from_str(std::fs::read_to_string(tmp.path().join("chaos.out")).unwrap().trim()).unwrap();
    for a in ["flood and drop", "send garbage", "publish lying frame", "child killed", "control garbage"] {
        assert!(actions[a].as_u64().unwrap_or(0) > 0, "chaos never did '{a}': {actions}");
    }
    assert!(alive(&mut srv), "the server survives random peers");
    // An honest camera: wait until its frames, not the chaos's last lying one, are newest.
    let before = status(&ns).counters.frames_received;
    let png = fixture("tiny").join("frame.png");
    let _cam = Proc::lmoe("camera", &["camera", "--namespace", &ns, "--source", png.to_str().unwrap()], tmp.path());
    let end = Instant::now() + Duration::from_secs(30);
    while status(&ns).counters.frames_received < before + 3 {
        assert!(Instant::now() < end, "no frames from the honest camera");
        std::thread::sleep(Duration::from_millis(50));
    }
    normal_request(&ns);
    let s = settle(&ns);
    assert_accounted(&s);
    assert!(s.counters.requests > 100, "{:?}", s.counters);
}

/// A protocol-3 request (744 bytes, before head sets and deadlines) under its type name.
#[repr(C)]
#[derive(Debug, Clone, Copy, iceoryx2::prelude::ZeroCopySend)]
#[type_name("lmoe::ActRequest")]
struct OldActRequest {
    bytes: [u64; 93],
}

/// A client meeting services created by a server of another protocol version is told so,
/// not that no server runs.
#[test]
fn a_client_meeting_a_server_of_another_protocol_version_is_told_so() {
    quiet();
    let ns = unique_namespace("oldproto");
    let names = lmoe_schema::ServiceNames::new(&ns).unwrap();
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let sb = |n: &str| node.service_builder(&ServiceName::new(n).unwrap());
    let _act = sb(&names.act).request_response::<OldActRequest, lmoe_schema::ActionChunk>().create().unwrap();
    let _sw = sb(&names.server_wake).event().create().unwrap();
    let _cw = sb(&names.client_wake).event().create().unwrap();
    let peer = Peer::new(&ns, "new-client").unwrap();
    let e = PolicyClient::new(&peer).and_then(|mut c| c.send(&ActQuery::new("wipe", &[0.0; 7]))).expect_err("refused");
    assert!(matches!(e, lmoe_client::ClientError::OtherProtocol { .. }), "{e:?}");
    assert!(e.to_string().contains("another protocol version"), "{e}");
}
