//! `lmoe serve --metrics`: a scrape of the Prometheus endpoint agrees with the robot's
//! ledger (responses by status, per-stage histograms to the nanosecond) and with
//! `lmoe status` (frames, swaps, checkpoint version); it is off by default and refuses
//! anything but `GET /metrics`.

use std::collections::HashMap;
use std::time::Duration;

use lmoe_client::{ActQuery, ControlClient, Peer, PolicyClient};
use lmoe_schema::Status;
use lmoe_tests::metrics::{http, metrics_addr, samples};
use lmoe_tests::{camera_on, fixture, read_jsonl, tiny_server, two_tiny_checkpoints, unique_namespace, Proc, TempDir};

#[test]
fn a_scrape_agrees_with_the_robots_ledger_and_the_status_counters() {
    let tmp = TempDir::new("metrics");
    let logs = tmp.path();
    let ck = tmp.path().join("ck");
    two_tiny_checkpoints(&ck, (21, 22));
    let ns = unique_namespace("metrics");
    let _server = tiny_server(&ns, &["--metrics", "0", "--checkpoint-dir", ck.to_str().unwrap()], logs);
    let addr = metrics_addr(logs);
    assert!(addr.ip().is_loopback(), "a bare port listens on loopback: {addr}");

    // One swap, one refused request, then a robot's 12 requests.
    let peer = Peer::new(&ns, "metrics-test").unwrap();
    let ctl = ControlClient::new(&peer).unwrap();
    let swap = ctl.swap("a.safetensors", true, Duration::from_secs(60)).unwrap();
    assert_eq!(swap.last.unwrap().status(), Some(Status::Ok));
    let mut camera = camera_on(&ns, &fixture("tiny").join("frame.png"), "30", logs);
    let mut policy = PolicyClient::new(&peer).unwrap();
    let short = [0.0f32; 6];
    let r = policy.request(&ActQuery::new("pick up the red block", &short), Duration::from_secs(30)).unwrap();
    assert_eq!(r.status, Status::BadProprio);
    let ledger = tmp.path().join("ledger.jsonl");
    let args = ["robot", "--namespace", &ns, "--requests", "12", "--noise-seed", "3", "--ledger"];
    let mut robot = Proc::lmoe("robot", &[&args[..], &[ledger.to_str().unwrap()]].concat(), logs);
    assert!(robot.wait_timeout(Duration::from_secs(120)).expect("robot finished").success());
    camera.stop(Duration::from_secs(10));
    let rows = read_jsonl(&ledger);
    assert_eq!(rows.len(), 12);

    // The server copies its counters into the series on its housekeeping tick (250 ms):
    // scrape until the request and frame counts have caught up with what status says (a
    // tick between the last request and the last frame leaves the frames behind).
    let status = ctl.status(Duration::from_secs(10)).unwrap();
    let end = std::time::Instant::now() + Duration::from_secs(10);
    let (m, body) = loop {
        let (code, body) = http(addr, "GET", "/metrics");
        assert_eq!(code, 200);
        let m = samples(&body);
        if m.get("lmoe_requests_total") == Some(&(status.counters.requests as f64))
            && m.get("lmoe_frames_received_total") == Some(&(status.counters.frames_received as f64))
        {
            break (m, body);
        }
        assert!(std::time::Instant::now() < end, "the series did not catch up within 10 s:\n{body}");
        std::thread::sleep(Duration::from_millis(100));
    };
    let get = |k: &str| *m.get(k).unwrap_or_else(|| panic!("no sample {k} in:\n{body}"));

    let mut by_status: HashMap<String, f64> = HashMap::new();
    for r in &rows {
        *by_status.entry(r["status"].as_str().unwrap().to_string()).or_default() += 1.0;
    }
    *by_status.entry("bad_proprio".into()).or_default() += 1.0;
    for s in ["ok", "no_frame", "stale_frame", "bad_frame", "bad_proprio", "bad_instruction", "internal"] {
        let want = by_status.get(s).copied().unwrap_or(0.0);
        assert_eq!(get(&format!("lmoe_responses_total{{status=\"{s}\"}}")), want, "responses with status {s}");
    }
    let ok: Vec<_> = rows.iter().filter(|r| r["status"] == "ok").collect();
    assert_eq!(get("lmoe_requests_total"), 13.0);
    assert_eq!(get("lmoe_requests_total"), status.counters.requests as f64);
    // Per-stage histograms: one sample per OK chunk, and their sums equal the ledger's stamps.
    let stamp = |r: &serde_json::Value, i: usize| r["stamps_ns"][i].as_u64().unwrap();
    for (stage, a, b) in [("request_transport", 2, 3), ("vision", 4, 5), ("denoise", 6, 7), ("server", 3, 8)] {
        assert_eq!(get(&format!("lmoe_stage_seconds_count{{stage=\"{stage}\"}}")), ok.len() as f64, "{stage}");
        let want: f64 = ok.iter().map(|r| (stamp(r, b) - stamp(r, a)) as f64 * 1e-9).sum();
        let got = get(&format!("lmoe_stage_seconds_sum{{stage=\"{stage}\"}}"));
        assert!((got - want).abs() < 1e-7, "{stage}: scraped sum {got} s, ledger {want} s");
        assert_eq!(get(&format!("lmoe_stage_seconds_bucket{{stage=\"{stage}\",le=\"+Inf\"}}")), ok.len() as f64);
    }
    // The status counters, as `lmoe status` reports them.
    assert_eq!(get("lmoe_frames_received_total"), status.counters.frames_received as f64);
    assert!(status.counters.frames_received > 0);
    assert_eq!(get("lmoe_swaps_total{outcome=\"ok\"}"), 1.0);
    assert_eq!(get("lmoe_swaps_total{outcome=\"failed\"}"), 0.0);
    assert_eq!(get("lmoe_checkpoint_version"), 2.0);
    assert!(rows.iter().all(|r| r["checkpoint_version"] == 2));
    assert!(get("lmoe_heap_live_bytes") > 0.0);
    assert!(get("lmoe_uptime_seconds") > 0.0);

    // Only GET /metrics is served.
    assert_eq!(http(addr, "GET", "/").0, 404);
    assert_eq!(http(addr, "POST", "/metrics").0, 405);
}

#[test]
fn metrics_are_off_by_default_and_a_bad_address_is_refused() {
    let tmp = TempDir::new("metrics-off");
    let ns = unique_namespace("metrics-off");
    let _server = tiny_server(&ns, &[], tmp.path());
    let out = std::fs::read_to_string(tmp.path().join("server.out")).unwrap();
    assert!(!out.contains("metrics on"), "{out}");
    let (ok, _, err) = lmoe_tests::run_lmoe(&["serve", "--backbone", "tiny", "--metrics", "localhost"], &[]);
    assert!(!ok && err.contains("want PORT or HOST:PORT"), "{err}");
}
