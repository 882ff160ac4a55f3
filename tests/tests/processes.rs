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
