//! The server computes on its own inference thread: status and swaps are answered at once
//! while steps run back to back, and the chunks are still those `lmoe infer` computes.

use std::time::{Duration, Instant};

use lmoe_client::{ActQuery, ControlClient, Peer, PolicyClient};
use lmoe_schema::Status;
use lmoe_tests::{
    actions_diff, camera_on, fixture, infer_tiny, tiny_server, unique_namespace, wait_for_server, Proc, TempDir,
};

#[test]
fn status_answers_within_50_ms_while_slow_steps_run_back_to_back() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let tmp = TempDir::new("inference-thread");
    let ns = unique_namespace("infthread");
    // Every step takes at least 300 ms: an artificially slow model.
    let _srv = tiny_server(&ns, &["--test-step-delay", "300ms"], tmp.path());
    let _cam = camera_on(&ns, &fixture("tiny").join("frame.png"), "30", tmp.path());
    // Two robots keep the inference thread busy without pause.
    let _robots: Vec<Proc> = (0..2)
        .map(|i| Proc::lmoe(&format!("robot{i}"), &["robot", "--namespace", &ns, "--timeout", "10000ms"], tmp.path()))
        .collect();
    let peer = Peer::new(&ns, "status-probe").unwrap();
    let ctl = ControlClient::new(&peer).unwrap();
    // Both robots are running once each has had a chunk.
    let end = Instant::now() + Duration::from_secs(30);
    while ctl.status(Duration::from_secs(5)).unwrap().counters.responses_ok < 4 {
        assert!(Instant::now() < end, "the robots got no chunks");
        std::thread::sleep(Duration::from_millis(50));
    }
    let ok0 = ctl.status(Duration::from_secs(5)).unwrap().counters.responses_ok;
    let t0 = Instant::now();
    let mut lat = Vec::new();
    let mut computing = 0;
    for _ in 0..50 {
        let t = Instant::now();
        let s = ctl.status(Duration::from_secs(5)).expect("status answers");
        lat.push(t.elapsed());
        assert_eq!(s.status(), Some(Status::Ok));
        // requests_waiting counts the request under computation.
        computing += (s.counters.requests_waiting >= 1) as usize;
        std::thread::sleep(Duration::from_millis(40));
    }
    let window = t0.elapsed();
    let ok1 = ctl.status(Duration::from_secs(5)).unwrap().counters.responses_ok;
    lat.sort();
    let p99 = lat[(lat.len() * 99).div_ceil(100) - 1];
    assert!(p99 <= Duration::from_millis(50), "status p99 {p99:?} while steps run (all: {lat:?})");
    // The calls were answered while a step was in progress, and steps ran one at a time.
    assert!(computing >= 40, "only {computing} of 50 status answers saw a step in progress");
    let steps = ok1 - ok0;
    let most = (window.as_secs_f64() / 0.3).ceil() as u64 + 1;
    assert!(steps >= 1 && steps <= most, "{steps} steps in {window:?} (at most {most})");
}

#[test]
fn chunks_from_the_inference_thread_equal_infer() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let tmp = TempDir::new("inference-thread-eq");
    let ns = unique_namespace("infeq");
    let _srv = tiny_server(&ns, &["--max-frame-age", "60000ms"], tmp.path());
    let png = fixture("tiny").join("frame.png");
    let _cam = camera_on(&ns, &png, "30", tmp.path());
    wait_for_server(&ns, Duration::from_secs(10));
    let peer = Peer::new(&ns, "robot").unwrap();
    let mut c = PolicyClient::new(&peer).unwrap();
    let proprio = [0.1f32, -0.2, 0.3, 0.0, 0.0, 0.5, -1.0];
    for seed in [3u64, 4] {
        let mut q = ActQuery::new("stack the green cube on the blue one", &proprio);
        q.noise_seed = Some(seed);
        let r = c.request(&q, Duration::from_secs(30)).unwrap();
        assert_eq!(r.status, Status::Ok, "{}", r.chunk.error_text());
        let rows: Vec<Vec<f32>> = r.chunk.action_rows().unwrap().iter().map(|r| r.to_vec()).collect();
        let served = serde_json::json!(rows);
        let j = infer_tiny(None, &png, "stack the green cube on the blue one", "0.1,-0.2,0.3,0,0,0.5,-1", seed);
        let d = actions_diff(&served, &j["actions"]);
        assert!(d < 1e-5, "seed {seed}: the served chunk differs from infer by {d}");
    }
}
