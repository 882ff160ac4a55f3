//! Server, camera and robot as real processes over iceoryx2: every request answered OK,
//! ids matched, frames in order, stage stamps ordered, and the chunk equal to `lmoe infer`
//! on the camera's image with the same noise (so the server used the camera's pixels).

use std::time::Duration;

use lmoe_tests::{
    actions_diff, camera_on, fixture, infer_tiny, proprio_text, read_jsonl, tiny_server, unique_namespace,
    wait_for_server, Proc, TempDir,
};

const INSTR: &str = "pick up the red block and place it in the bowl";

#[test]
fn n_requests_give_n_ok_chunks_equal_to_infer_on_the_camera_image() {
    n_ok_chunks_equal_to_infer("procs", &[], &[], 12);
}

/// The wait modes change how the server and the robot wait, not what they answer: the same
/// checks with the server spinning and the robot hybrid, then the other way round.
#[test]
fn spinning_and_hybrid_waiters_answer_every_request_with_the_same_chunks() {
    n_ok_chunks_equal_to_infer("spin-srv", &["--wait", "spin"], &["--wait", "hybrid:300us"], 6);
    n_ok_chunks_equal_to_infer("hybrid-srv", &["--wait", "hybrid"], &["--wait", "spin"], 6);
}

fn n_ok_chunks_equal_to_infer(name: &str, server_args: &[&str], robot_args: &[&str], n: usize) {
    let tmp = TempDir::new(name);
    let ns = unique_namespace(name);
    let logs = tmp.path();
    let _server = tiny_server(&ns, server_args, logs);
    let frame = fixture("tiny").join("frame.png");
    let _camera = camera_on(&ns, &frame, "60", logs);
    let ledger = tmp.path().join("ledger.jsonl");
    let n_text = n.to_string();
    let mut args = vec![
        "robot",
        "--namespace",
        &ns,
        "--requests",
        &n_text,
        "--noise-seed",
        "100",
        "--instruction",
        INSTR,
        "--ledger",
        ledger.to_str().unwrap(),
    ];
    args.extend_from_slice(robot_args);
    let mut robot = Proc::lmoe("robot", &args, logs);
    let st = robot.wait_timeout(Duration::from_secs(120)).expect("robot finished");
    let err = std::fs::read_to_string(logs.join("robot.err")).unwrap_or_default();
    assert!(st.success(), "robot failed: {err}");
    let rows = read_jsonl(&ledger);
    assert_eq!(rows.len(), n, "one ledger row per request");
    let mut last_id = 0;
    let mut last_seq = 0;
    for r in &rows {
        assert_eq!(r["status"], "ok", "{r}");
        let id = r["request_id"].as_u64().unwrap();
        assert!(id > last_id, "request ids answered in order and unique");
        last_id = id;
        let seq = r["frame_sequence"].as_u64().unwrap();
        assert!(seq >= last_seq && seq > 0, "frame sequence numbers never go back");
        last_seq = seq;
        let s: Vec<u64> = r["stamps_ns"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        // capture <= publish <= server received; request sent <= received <= ... <= client received.
        assert!(s[0] > 0 && s[0] <= s[1] && s[1] <= s[3], "frame stamps ordered: {s:?}");
        for w in s[2..].windows(2) {
            assert!(w[0] <= w[1] && w[0] > 0, "request stamps ordered: {s:?}");
        }
        assert_eq!(r["checkpoint_version"], 1);
    }
    // Chunk i was drawn from noise seed 100 + i; infer must give the same actions.
    for (i, r) in rows.iter().enumerate().step_by(5) {
        let j = infer_tiny(None, &frame, INSTR, &proprio_text(&r["proprio"]), 100 + i as u64);
        let diff = actions_diff(&r["actions"], &j["actions"]);
        assert!(diff < 1e-5, "request {i}: server chunk differs from infer by {diff}");
        let experts: Vec<u64> = r["experts"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        let want_experts: Vec<u64> =
            j["steps"].as_array().unwrap().iter().map(|s| s["expert"].as_u64().unwrap()).collect();
        assert_eq!(experts, want_experts, "request {i}: experts per DDIM step");
    }
}

#[test]
fn sigterm_stops_server_and_camera_cleanly() {
    let tmp = TempDir::new("sigterm");
    let ns = unique_namespace("sigterm");
    let mut server = tiny_server(&ns, &[], tmp.path());
    let mut camera = Proc::lmoe("camera", &["camera", "--namespace", &ns], tmp.path());
    std::thread::sleep(Duration::from_millis(300));
    for p in [&mut camera, &mut server] {
        p.signal(libc::SIGTERM);
        let st = p.wait_timeout(Duration::from_secs(10)).unwrap_or_else(|| panic!("{} ignored SIGTERM", p.name));
        assert!(st.success(), "{} exited with {st}", p.name);
    }
}

#[test]
fn camera_loops_a_directory_of_images_of_different_sizes() {
    let tmp = TempDir::new("camdir");
    let dir = tmp.path().join("images");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(fixture("tiny").join("frame.png"), dir.join("0.png")).unwrap();
    std::fs::copy(fixture("alt").join("frame.png"), dir.join("1.png")).unwrap();
    std::fs::write(dir.join("notes.txt"), "not an image").unwrap();
    let ns = unique_namespace("camdir");
    let _server = tiny_server(&ns, &[], tmp.path());
    let _camera = camera_on(&ns, &dir, "50", tmp.path());
    let peer = lmoe_client::Peer::new(&ns, "test-camdir").unwrap();
    let mut policy = lmoe_client::PolicyClient::new(&peer).unwrap();
    let proprio = [0.0f32; 7];
    // Request until both parities were seen: a fixed number of requests at a fixed pace can
    // phase-lock to the camera's period on a loaded machine and see one image only.
    let mut sizes = std::collections::BTreeSet::new();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    let mut i = 0u64;
    while (i < 12 || sizes.len() < 2) && std::time::Instant::now() < deadline {
        let r = policy.request(&lmoe_client::ActQuery::new(INSTR, &proprio), Duration::from_secs(30)).unwrap();
        assert_eq!(r.status, lmoe_schema::Status::Ok, "{}", r.chunk.error_text());
        sizes.insert(r.chunk.frame_sequence % 2);
        // 13, 30, 47, 64, 81 ms: irregular relative to the 20 ms camera period.
        std::thread::sleep(Duration::from_millis(13 + 17 * (i % 5)));
        i += 1;
    }
    let s = wait_for_server(&ns, Duration::from_secs(5));
    assert!(s.counters.frames_received >= 4, "frames keep coming: {}", s.counters.frames_received);
    assert_eq!(s.counters.bad_frames, 0, "both sizes are valid frames");
    assert_eq!(sizes.len(), 2, "chunks were computed from both images (odd and even sequence numbers)");
}

/// Run a 50 Hz robot for `n` requests against `ns` and return its JSON report and ledger.
fn robot_run(
    ns: &str,
    name: &str,
    n: u64,
    extra: &[&str],
    logs: &std::path::Path,
) -> (serde_json::Value, Vec<serde_json::Value>) {
    let ledger = logs.join(format!("{name}.jsonl"));
    let n_text = n.to_string();
    let mut args = vec![
        "robot",
        "--namespace",
        ns,
        "--requests",
        &n_text,
        "--instruction",
        INSTR,
        "--json",
        "--ledger",
        ledger.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let mut robot = Proc::lmoe(name, &args, logs);
    let st = robot.wait_timeout(Duration::from_secs(120)).expect("robot finished");
    let err = std::fs::read_to_string(logs.join(format!("{name}.err"))).unwrap_or_default();
    assert!(st.success(), "robot failed: {err}");
    let out = std::fs::read_to_string(logs.join(format!("{name}.out"))).unwrap();
    let report = serde_json::from_str(out.lines().last().expect("a report")).expect("JSON report");
    (report, read_jsonl(&ledger))
}

/// Issue 15 against an artificially slow server (100 ms per step, two ticks of a 20 Hz
/// robot): each chunk's `d` is the ticks that ran between its frame's capture and its
/// arrival (checked against the wall-clock stamps: never more than the time that passed, and
/// within a tick of it while the robot's loop keeps time), the aligned robot's actions run on
/// the ticks they were meant for (timing error p99 at most one tick) while the unaligned one
/// runs them `d` late, a robot with `--forecast` gets its chunks on their row 0, and a
/// server slower than a whole chunk (200 ms, ten ticks of a 50 Hz
/// robot, over the tiny horizon of 8) gets every chunk dropped as late, none executed,
/// until the robot picks its rate with `--rate-hz auto`.
#[test]
fn a_slow_servers_chunks_start_at_row_d_and_late_ones_are_dropped() {
    let tmp = TempDir::new("align");
    let logs = tmp.path();
    let frame = fixture("tiny").join("frame.png");
    let ns = unique_namespace("align");
    let server = tiny_server(&ns, &["--test-step-delay", "100ms"], logs);
    let _camera = camera_on(&ns, &frame, "50", logs);
    let (rep, rows) = robot_run(&ns, "aligned", 12, &["--rate-hz", "20"], logs);
    let period_ns = 50e6;
    let (mut ds, mut close) = (Vec::new(), 0);
    for r in rows.iter().filter(|r| r["status"] == "ok") {
        let d = r["delay_ticks"].as_u64().expect("an OK chunk records d") as f64;
        let s = &r["stamps_ns"];
        let waited = (s[9].as_u64().unwrap() - s[0].as_u64().unwrap()) as f64 / period_ns;
        // d counts ticks that ran after the capture: no more than the time that passed.
        assert!(d <= waited + 1.0, "d {d} against {waited:.2} ticks of wall time: {r}");
        close += ((d - waited).abs() <= 1.0) as usize;
        assert!(d >= 2.0, "a 100 ms step is at least two 50 ms ticks: d {d}");
        // The tiny horizon is 8 rows: a chunk 8 ticks late (a machine loaded beyond the
        // test's margin) has nothing left to run.
        assert_eq!(r["dropped"], if d >= 8.0 { "late" } else { "" }, "{r}");
        ds.push(d);
    }
    assert!(close * 4 >= ds.len() * 3, "d within a tick of the wall time for {close} of {} chunks", ds.len());
    let taken = ds.iter().filter(|&&d| d < 8.0).count() as u64;
    assert!(taken >= 8, "{taken} of {} OK chunks taken: {ds:?}", ds.len());
    let x = &rep["execution"];
    assert_eq!(x["delay_ticks"]["n"].as_u64(), Some(ds.len() as u64), "d of every OK chunk, taken or late");
    assert_eq!(x["chunks_late"].as_u64(), Some(ds.len() as u64 - taken));
    assert!(x["timing_error_ticks"]["p99"].as_i64().unwrap() <= 1, "aligned: {x}");
    assert!(x["timing_error_ticks"]["n"].as_u64().unwrap() > 0 && rep["executed_actions"].as_u64().unwrap() > 0);
    // --forecast: each request (after the first) asks for the arm at the expected landing
    // tick, from the slowest recent round trip, so chunks land on their row 0 (d = 0; an early
    // one waits for its tick) rather than two or more rows in.
    let (rep, rows) = robot_run(&ns, "forecast", 10, &["--forecast", "--rate-hz", "20"], logs);
    let ds: Vec<u64> = rows.iter().filter(|r| r["status"] == "ok").filter_map(|r| r["delay_ticks"].as_u64()).collect();
    assert_eq!(ds.len(), 10, "{rows:?}");
    let on_time = ds[1..].iter().filter(|&&d| d == 0).count();
    assert!(on_time * 2 >= ds.len() - 1, "forecast chunks landing on their row 0: {ds:?}");
    let x = &rep["execution"];
    assert!(x["mode"].as_str().unwrap().contains("forecast proprio"), "{x}");
    assert!(x["timing_error_ticks"]["p99"].as_i64().unwrap() <= 1, "forecast: {x}");
    assert!(x["timing_error_ticks"]["n"].as_u64().unwrap() > 0);
    let (rep, _) = robot_run(&ns, "unaligned", 8, &["--no-align", "--rate-hz", "20"], logs);
    let e = &rep["execution"]["timing_error_ticks"];
    assert!(e["p50"].as_i64().unwrap() >= 2, "unaligned actions run d late: {e}");
    drop(server);

    let ns = unique_namespace("late");
    let _server = tiny_server(&ns, &["--test-step-delay", "200ms"], logs);
    let _camera = camera_on(&ns, &frame, "50", logs);
    let (rep, rows) = robot_run(&ns, "late", 4, &[], logs);
    let ok = rows.iter().filter(|r| r["status"] == "ok").count() as u64;
    assert!(ok >= 3);
    assert!(rows.iter().filter(|r| r["status"] == "ok").all(|r| r["dropped"] == "late"), "every chunk late");
    assert_eq!(rep["execution"]["chunks_late"].as_u64(), Some(ok));
    assert_eq!(rep["executed_actions"].as_u64(), Some(0), "a late chunk is never executed");
    // Late chunks are warned about once, then counted in the report.
    let err = std::fs::read_to_string(logs.join("late.err")).unwrap();
    assert_eq!(err.matches("a chunk arrived after its last row").count(), 1, "{err}");
    // `--rate-hz auto` against the same server picks a rate its 200 ms step sustains (the tiny
    // chunk's 4 executed rows last 1.25 steps: about 16 Hz), and every chunk runs.
    let (rep, rows) = robot_run(&ns, "auto", 6, &["--rate-hz", "auto"], logs);
    let hz = rep["rate_hz"].as_f64().unwrap();
    assert!(hz > 5.0 && hz < 20.0, "{rep}");
    assert_eq!(rep["execution"]["chunks_late"].as_u64(), Some(0), "{rep}");
    // The two warm-up chunks are in the ledger, marked and not executed; every other runs.
    let (warm, run): (Vec<_>, Vec<_>) = rows.iter().partition(|r| r["dropped"] == "warm-up");
    assert_eq!(warm.len(), 2, "{rows:?}");
    assert!(run.iter().all(|r| r["status"] == "ok" && r["dropped"] == ""), "{rows:?}");
    assert!(rep["executed_actions"].as_u64().unwrap() >= 6, "{rep}");
}

/// Limits: with bounds of +-0.1 the tiny policy's actions (of order 1) are
/// clamped, every clamped row is counted, and the arm, which tracks what it executes, never
/// leaves the bounds (the proprio it sends stays inside them). Malformed limits are refused
/// in one line.
#[test]
fn limits_bound_what_the_arm_executes_and_count_the_clamped_rows() {
    let tmp = TempDir::new("limits");
    let logs = tmp.path();
    let ns = unique_namespace("limits");
    let _server = tiny_server(&ns, &[], logs);
    let _camera = camera_on(&ns, &fixture("tiny").join("frame.png"), "50", logs);
    let file = logs.join("limits.json");
    std::fs::write(
        &file,
        r#"{"lo": [-0.1, -0.1, -0.1, -0.1, -0.1, -0.1, -0.1], "hi": [0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]}"#,
    )
    .unwrap();
    let (rep, rows) = robot_run(&ns, "limited", 10, &["--limits", file.to_str().unwrap()], logs);
    let executed = rep["executed_actions"].as_u64().unwrap();
    let clamped = rep["execution"]["clamped_rows"].as_u64().unwrap();
    assert!(executed > 0 && clamped > 0 && clamped <= executed, "{clamped} of {executed} clamped");
    let q: Vec<f64> =
        rows.iter().flat_map(|r| r["proprio"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap())).collect();
    assert!(q.iter().all(|v| v.abs() <= 0.1 + 1e-6), "the arm left its bounds: {q:?}");
    assert!(q.iter().any(|v| v.abs() > 0.01), "the arm moved");

    std::fs::write(&file, r#"{"lo": [1.0], "hi": [0.0]}"#).unwrap();
    for (bad, why) in [
        (vec!["--limits", file.to_str().unwrap()], "lo <= hi"),
        (vec!["--aggregate", "weighted:2"], "weighted:W"),
        (vec!["--max-step=-1"], "--max-step"),
        (vec!["--request-threshold", "1.5"], "--request-threshold"),
    ] {
        let mut args = vec!["robot", "--namespace", &ns, "--requests", "1"];
        args.extend_from_slice(&bad);
        let mut p = Proc::lmoe("bad-limits", &args, logs);
        let st = p.wait_timeout(Duration::from_secs(30)).expect("refused quickly");
        let err = std::fs::read_to_string(logs.join("bad-limits.err")).unwrap_or_default();
        assert!(!st.success() && err.contains(why), "{bad:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// Protocol `NS/act_rtc` beside `NS/act`: one server answers a plain client and a
/// real-time chunking client alike. The RTC chunk's first `d` rows are the prefix sent (robot
/// units, through the checkpoint's normaliser and back), the rows after them are not; a
/// prefix placed two ticks into the chunk moves its held rows with it; a prefix of the wrong
/// width or an over-long delay is a BadRequest with the reason; and the plain client is still
/// served afterwards. A robot with `--rtc` runs on it, its chunks inpainted.
#[test]
fn plain_and_rtc_clients_are_both_served_and_rtc_holds_its_delayed_rows() {
    use lmoe_client::{ActQuery, Peer, PolicyClient, RtcQuery};
    use lmoe_schema::{ActRequestRtc, Status};
    let tmp = TempDir::new("rtc-wire");
    let logs = tmp.path();
    let ns = unique_namespace("rtc");
    let _server = tiny_server(&ns, &[], logs);
    let _camera = camera_on(&ns, &fixture("tiny").join("frame.png"), "50", logs);
    let peer = Peer::new(&ns, "rtc-test").unwrap();
    let mut client = PolicyClient::new(&peer).unwrap();
    let t = Duration::from_secs(30);
    let proprio = [0.0f32; 7];
    let mut q = ActQuery::new(INSTR, &proprio);
    q.noise_seed = Some(5);
    let plain = client.request(&q, t).expect("plain reply");
    assert_eq!(plain.status, Status::Ok, "{}", plain.chunk.error_text());
    assert!(plain.rtc.is_none());
    let rows: Vec<Vec<f32>> = plain.chunk.action_rows().unwrap().iter().map(|r| r.to_vec()).collect();
    let (h, d) = (rows.len(), rows[0].len());
    // The leftover of a previous chunk: rows unlike what this observation gives.
    let prefix: Vec<f32> = rows[2..].concat().iter().enumerate().map(|(i, v)| v + 0.3 + 0.01 * i as f32).collect();
    let rtc = |delay, start: Option<u64>, s: Option<usize>| RtcQuery {
        prefix: &prefix,
        prefix_dim: d,
        delay,
        execution_horizon: s,
        action_period: start.map(|_| Duration::from_millis(20)),
        prefix_start_ns: start,
    };
    // By default only the delay's rows overlap, held.
    let mut q = ActQuery::new(INSTR, &proprio);
    q.noise_seed = Some(5);
    q.rtc = Some(rtc(3, None, None));
    let r = client.request(&q, t).expect("rtc reply");
    assert_eq!(r.status, Status::Ok, "{}", r.chunk.error_text());
    let info = r.rtc.expect("an act_rtc reply says what was inpainted");
    assert_eq!((info.offset, info.delay, info.prefix_rows), (0, 3, 3));
    lmoe_tests::assert_close("held rows", &r.chunk.actions[..3 * d], &prefix[..3 * d], 1e-4);
    // With an execution horizon of 2 the overlap is h - 2 rows: 3 held, the rest blended.
    q.rtc = Some(rtc(3, None, Some(2)));
    let r = client.request(&q, t).expect("rtc reply");
    assert_eq!(r.status, Status::Ok, "{}", r.chunk.error_text());
    let info = r.rtc.expect("an act_rtc reply says what was inpainted");
    assert_eq!((info.offset, info.delay, info.prefix_rows), (0, 3, (h - 2) as u32));
    let got = r.chunk.actions[..h * d].to_vec();
    lmoe_tests::assert_close("held rows", &got[..3 * d], &prefix[..3 * d], 1e-4);
    assert!(lmoe_tests::max_abs_diff(&got[3 * d..4 * d], &prefix[3 * d..4 * d]) > 1e-4, "row d is blended, not held");
    assert!(lmoe_tests::max_abs_diff(&got, &rows.concat()) > 1e-3, "the prefix changed the chunk");

    // Row 0 of the prefix meant for the tick two periods after the first tick after the
    // capture: the server places it at row 2 (the stamps are the server's clock).
    let capture = r.chunk.stamps.capture_ns;
    let mut q = ActQuery::new(INSTR, &proprio);
    q.frame = lmoe_schema::FrameSelector::AtLeast(r.chunk.frame_sequence);
    q.rtc = Some(rtc(2, Some(capture + 45_000_000), None));
    let s = client.request(&q, t).expect("shifted reply");
    assert_eq!(s.status, Status::Ok, "{}", s.chunk.error_text());
    let info = s.rtc.unwrap();
    let lag = (s.chunk.stamps.capture_ns as i128 - capture as i128 - 45_000_000).div_euclid(20_000_000) + 1;
    assert_eq!(info.offset as i128, (-lag).max(0), "offset from the frame's capture: {info:?}");
    let o = info.offset as usize;
    if o < h && info.delay > 0 {
        let got = &s.chunk.actions[o * d..(o + info.delay as usize) * d];
        let skip = lag.max(0) as usize;
        lmoe_tests::assert_close(
            "held rows at the offset",
            got,
            &prefix[skip * d..(skip + info.delay as usize) * d],
            1e-4,
        );
    }

    let wrong = vec![0.0f32; 2 * (d + 1)];
    let mut q = ActQuery::new(INSTR, &proprio);
    q.rtc = Some(RtcQuery {
        prefix: &wrong,
        prefix_dim: d + 1,
        delay: 1,
        execution_horizon: None,
        action_period: None,
        prefix_start_ns: None,
    });
    let bad = client.request(&q, t).expect("an answer");
    assert_eq!(bad.status, Status::BadRequest);
    assert!(bad.chunk.error_text().contains("the checkpoint's actions have"), "{}", bad.chunk.error_text());
    let mut raw = ActRequestRtc::zeroed();
    raw.request.set_instruction(INSTR).unwrap();
    raw.request.set_proprio(&proprio).unwrap();
    raw.set_prefix(&prefix[..d], d).unwrap();
    raw.delay = 2;
    let id = client.send_raw_rtc(raw).unwrap();
    let bad = client.wait_for(id, t).expect("an answer");
    assert_eq!(bad.status, Status::BadRequest);
    assert!(bad.chunk.error_text().contains("delay: 2 is over the prefix's 1 rows"), "{}", bad.chunk.error_text());
    let mut q = ActQuery::new(INSTR, &proprio);
    q.noise_seed = Some(5);
    let again = client.request(&q, t).expect("plain reply");
    assert_eq!(again.status, Status::Ok);
    assert!(again.rtc.is_none());

    // At 10 Hz the queue does not run dry between chunks (a request finds rows to send) even
    // on a loaded machine.
    let (rep, ledger) = robot_run(&ns, "rtc-robot", 6, &["--rtc", "--rate-hz", "10"], logs);
    assert_eq!(rep["ok"].as_u64(), Some(6), "{rep}");
    assert!(ledger.iter().all(|r| r["status"] == "ok"));
    let x = &rep["execution"];
    assert!(x["rtc_inpainted_chunks"].as_u64().unwrap() >= 4, "chunks after the first carry a prefix: {x}");
    assert!(rep["executed_actions"].as_u64().unwrap() > 0);
    let mut p = Proc::lmoe("rtc-unaligned", &["robot", "--namespace", &ns, "--rtc", "--no-align"], logs);
    let st = p.wait_timeout(Duration::from_secs(30)).expect("refused quickly");
    let err = std::fs::read_to_string(logs.join("rtc-unaligned.err")).unwrap_or_default();
    assert!(!st.success() && err.contains("--rtc"), "{err}");
    let mut p = Proc::lmoe("rtc-s0", &["robot", "--namespace", &ns, "--rtc", "--rtc-execution-horizon", "0"], logs);
    let st = p.wait_timeout(Duration::from_secs(30)).expect("refused quickly");
    let err = std::fs::read_to_string(logs.join("rtc-s0.err")).unwrap_or_default();
    assert!(!st.success() && err.contains("--rtc-execution-horizon 0: give 1..=64 rows"), "{err}");
}

/// Named camera streams: a server following `wrist` and `top` besides the default stream
/// computes each request's chunk from the camera it names (equal to `lmoe infer` on that
/// camera's image with the same noise) and reports every stream's frame sequence, its own
/// first; a followed camera with no frames yet is NoFrame, one it does not follow a
/// BadRequest naming those it does; a robot process names its camera the same way.
#[test]
fn a_request_names_its_camera_and_the_chunk_reports_every_streams_sequence() {
    use lmoe_client::{ActQuery, CameraPublisher, ClientError, Peer, PolicyClient};
    use lmoe_schema::Status;
    let tmp = TempDir::new("cameras");
    let logs = tmp.path();
    let ns = unique_namespace("cameras");
    let _server = tiny_server(&ns, &["--cameras", "wrist,top"], logs);
    let front = fixture("tiny").join("frame.png");
    let _front = camera_on(&ns, &front, "50", logs);
    // The wrist sees another picture of the same size: the front one mirrored.
    let wrist = tmp.path().join("wrist.png");
    image::imageops::flip_horizontal(&image::open(&front).unwrap().to_rgb8()).save(&wrist).unwrap();
    let wrist_src = wrist.to_str().unwrap();
    let _wrist = Proc::lmoe(
        "camera-wrist",
        &["camera", "--namespace", &ns, "--source", wrist_src, "--fps", "50", "--camera", "wrist"],
        logs,
    );

    let peer = Peer::new(&ns, "cameras-test").unwrap();
    let mut client = PolicyClient::new(&peer).unwrap();
    let t = Duration::from_secs(30);
    let proprio = [0.0f32; 7];
    let ask = |client: &mut PolicyClient, camera: &str| {
        let mut q = ActQuery::new(INSTR, &proprio);
        q.noise_seed = Some(5);
        q.camera = camera;
        client.request(&q, t).expect("a reply")
    };
    let zeros = proprio_text(&serde_json::json!(proprio));

    let plain = ask(&mut client, "");
    assert_eq!(plain.status, Status::Ok, "{}", plain.chunk.error_text());
    let cams = plain.chunk.cameras().unwrap();
    assert_eq!(cams[0], ("", plain.chunk.frame_sequence), "the chunk's own camera first: {cams:?}");
    let names: Vec<&str> = cams.iter().map(|c| c.0).collect();
    assert_eq!(names, ["", "wrist", "top"]);
    assert_eq!(cams[2].1, 0, "nothing published on top yet");
    let j = infer_tiny(None, &front, INSTR, &zeros, 5);
    let rows = serde_json::json!(plain.chunk.action_rows().unwrap());
    assert!(actions_diff(&rows, &j["actions"]) < 1e-5, "the default request used the default stream");

    // The wrist camera may need a moment to publish its first frame.
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    let from_wrist = loop {
        let r = ask(&mut client, "wrist");
        if r.status == Status::Ok {
            break r;
        }
        assert_eq!(r.status, Status::NoFrame, "{}", r.chunk.error_text());
        assert!(std::time::Instant::now() < deadline, "no wrist frame in 60 s");
        std::thread::sleep(Duration::from_millis(50));
    };
    let cams = from_wrist.chunk.cameras().unwrap();
    assert_eq!(cams[0], ("wrist", from_wrist.chunk.frame_sequence), "{cams:?}");
    assert!(cams.iter().any(|c| c.0.is_empty() && c.1 > 0), "the default stream's sequence is reported: {cams:?}");
    let j = infer_tiny(None, &wrist, INSTR, &zeros, 5);
    let rows = serde_json::json!(from_wrist.chunk.action_rows().unwrap());
    assert!(actions_diff(&rows, &j["actions"]) < 1e-5, "the wrist request used the wrist's pixels");
    assert!(actions_diff(&rows, &serde_json::json!(plain.chunk.action_rows().unwrap())) > 1e-4);

    let top = ask(&mut client, "top");
    assert_eq!(top.status, Status::NoFrame, "{}", top.chunk.error_text());
    assert!(top.chunk.error_text().contains("from camera 'top'"), "{}", top.chunk.error_text());
    assert_eq!(top.chunk.cameras().unwrap()[0], ("top", 0), "a refusal names the streams too");
    let side = ask(&mut client, "side");
    assert_eq!(side.status, Status::BadRequest);
    let msg = side.chunk.error_text();
    assert!(msg.contains("'side' is not followed") && msg.contains("'wrist'"), "{msg}");
    // A name that cannot be a service part never leaves the client.
    let mut q = ActQuery::new(INSTR, &proprio);
    q.camera = "../act";
    assert!(matches!(client.request(&q, t), Err(ClientError::Wire { what: "camera", .. })));
    // A camera the server does not follow has no stream to publish on.
    assert!(matches!(CameraPublisher::for_camera(&peer, "side", 64), Err(ClientError::NoServer { .. })));

    // The robot process: its ledger says which camera each chunk came from.
    let ledger = tmp.path().join("ledger.jsonl");
    let args = ["robot", "--namespace", &ns, "--requests", "2", "--camera", "wrist", "--instruction", INSTR];
    let mut robot = Proc::lmoe("robot", &[&args[..], &["--ledger", ledger.to_str().unwrap()]].concat(), logs);
    let st = robot.wait_timeout(Duration::from_secs(120)).expect("robot finished");
    assert!(st.success(), "robot failed: {}", std::fs::read_to_string(logs.join("robot.err")).unwrap_or_default());
    for r in read_jsonl(&ledger) {
        assert_eq!(r["status"], "ok", "{r}");
        assert_eq!(r["cameras"][0][0], "wrist", "{r}");
        assert_eq!(r["cameras"][0][1], r["frame_sequence"], "{r}");
        // Each chunk says the period its rows are meant for: the robot's (50 Hz by default).
        assert_eq!(r["action_period_ns"], 20_000_000, "{r}");
    }
}
