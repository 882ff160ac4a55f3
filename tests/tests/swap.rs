//! Live checkpoint swap while the robot runs at full rate: 20 valid swaps (two checkpoints
//! alternating) and broken ones in between. Nothing fails or goes missing, every response
//! carries a version that was live when it was served, versions never go back, and after
//! each swap the chunk equals `lmoe infer` with the new checkpoint and the same noise.

use std::collections::HashMap;
use std::time::Duration;

use lmoe_client::{ControlClient, Peer};
use lmoe_schema::Status;
use lmoe_tests::{
    actions_diff, broken_checkpoints, camera_on, fixture, infer_tiny, proprio_text, read_jsonl, robot_with_ledger,
    tiny_server, two_tiny_checkpoints, unique_namespace, wait_for_server, TempDir,
};

const INSTR: &str = "open the drawer";

#[test]
fn twenty_swaps_under_load_lose_nothing_and_serve_the_live_version() {
    let tmp = TempDir::new("swap");
    let ckdir = tmp.path().join("checkpoints");
    two_tiny_checkpoints(&ckdir, (11, 12));
    let broken = broken_checkpoints(&ckdir, &tmp.path().join("outside.safetensors"));

    let ns = unique_namespace("swap");
    let logs = tmp.path();
    let _server = tiny_server(&ns, &["--checkpoint-dir", ckdir.to_str().unwrap()], logs);
    let frame = fixture("tiny").join("frame.png");
    let _camera = camera_on(&ns, &frame, "60", logs);
    let ledger = tmp.path().join("ledger.jsonl");
    let mut robot = robot_with_ledger(&ns, INSTR, 500, &ledger, logs);
    std::thread::sleep(Duration::from_millis(500));

    let peer = Peer::new(&ns, "test-swap").unwrap();
    let ctl = ControlClient::new(&peer).unwrap();
    let mut bad = broken.iter().cycle();
    let mut refused = 0;
    for i in 0..20 {
        let name = if i % 2 == 0 { "a.safetensors" } else { "b.safetensors" };
        let out = ctl.swap(name, true, Duration::from_secs(60)).unwrap();
        let last = out.last.expect("final answer");
        assert_eq!(last.status(), Some(Status::Ok), "swap {i}: {}", last.message_text());
        assert_eq!(last.live_version, i as u64 + 2, "versions count up by one per good swap");
        std::thread::sleep(Duration::from_millis(150));
        if i % 4 == 1 {
            // A broken one: refused with its reason, the old version keeps serving.
            let (what, path) = bad.next().unwrap();
            let out = ctl.swap(path.to_str().unwrap(), true, Duration::from_secs(60)).unwrap();
            let r = out.last.as_ref().unwrap_or(&out.first);
            let want =
                if *what == "outside the allowed directory" { Status::PathNotAllowed } else { Status::BadCheckpoint };
            assert_eq!(r.status(), Some(want), "{what}: {}", r.message_text());
            assert_eq!(r.live_version, i as u64 + 2, "{what}: the old checkpoint keeps serving");
            refused += 1;
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    assert_eq!(refused, 5);
    let status = ctl.status(Duration::from_secs(5)).unwrap();
    robot.signal(libc::SIGTERM);
    let st = robot.wait_timeout(Duration::from_secs(30)).expect("robot stopped");
    assert!(st.success(), "{}", std::fs::read_to_string(logs.join("robot.err")).unwrap_or_default());

    // Went-live windows from the server's history: version -> (requested, finished, file).
    let mut live: HashMap<u64, (u64, u64, String)> = HashMap::new();
    for h in status.history() {
        if h.status == Status::Ok.code() && h.version > 1 {
            live.insert(h.version, (h.requested_ns, h.finished_ns, h.source_text().to_string()));
        }
    }
    assert_eq!(status.live_version, 21);
    let rows = read_jsonl(&ledger);
    assert!(rows.len() > 40, "the robot kept running: {} responses", rows.len());
    let mut last_v = 0;
    let mut first_of: HashMap<u64, &serde_json::Value> = HashMap::new();
    for r in &rows {
        assert_eq!(r["status"], "ok", "no failed response during swaps: {r}");
        let v = r["checkpoint_version"].as_u64().unwrap();
        assert!(v >= last_v, "versions never go backwards for one client ({last_v} then {v})");
        last_v = v;
        let s: Vec<u64> = r["stamps_ns"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
        let (received, sent) = (s[3], s[8]);
        if let Some((requested, _, _)) = live.get(&v) {
            assert!(*requested <= sent, "version {v} served before its swap was requested");
        }
        if let Some((_, next_finished, _)) = live.get(&(v + 1)) {
            assert!(received <= *next_finished, "version {v} served after version {} was live", v + 1);
        }
        first_of.entry(v).or_insert(r);
    }
    // The ledger holds only the history window's versions; check those we know the file of.
    let mut checked = 0;
    for (v, r) in &first_of {
        let Some((_, _, file)) = live.get(v) else { continue };
        let i = rows.iter().position(|x| std::ptr::eq(x, *r)).unwrap();
        // Request i (0-based, every request answered) was seeded 500 + i.
        let j = infer_tiny(Some(&ckdir.join(file)), &frame, INSTR, &proprio_text(&r["proprio"]), 500 + i as u64);
        let diff = actions_diff(&r["actions"], &j["actions"]);
        assert!(diff < 1e-5, "version {v} ({file}): chunk differs from infer by {diff}");
        checked += 1;
    }
    assert!(checked >= 8, "checked {checked} versions against infer");
}

#[test]
fn watch_swaps_to_new_valid_checkpoints_renamed_into_the_directory() {
    let tmp = TempDir::new("watch");
    let src = tmp.path().join("made");
    two_tiny_checkpoints(&src, (41, 42));
    let watch = tmp.path().join("incoming");
    std::fs::create_dir_all(&watch).unwrap();
    let ns = unique_namespace("watch");
    let _server = tiny_server(&ns, &["--watch", watch.to_str().unwrap(), "--tick", "50ms"], tmp.path());
    let live_after = |want: u64| {
        let end = std::time::Instant::now() + Duration::from_secs(20);
        loop {
            let s = wait_for_server(&ns, Duration::from_secs(5));
            if s.live_version >= want || std::time::Instant::now() > end {
                return s;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    // Written elsewhere, renamed in: picked up.
    std::fs::copy(src.join("a.safetensors"), watch.join("a.part")).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(
        wait_for_server(&ns, Duration::from_secs(5)).live_version,
        1,
        "a file not named *.safetensors is ignored"
    );
    std::fs::rename(watch.join("a.part"), watch.join("a.safetensors")).unwrap();
    let s = live_after(2);
    assert_eq!(s.live_version, 2, "the renamed-in checkpoint went live");
    assert!(s.live_source_text().ends_with("a.safetensors"), "{}", s.live_source_text());
    // A broken newest file is refused and the live one keeps serving.
    std::thread::sleep(Duration::from_millis(20));
    // Renamed in like the others: written in place, the watcher could see the empty file and
    // then the written one, two different files and two failed loads.
    std::fs::write(watch.join("z.part"), b"not a checkpoint").unwrap();
    std::fs::rename(watch.join("z.part"), watch.join("z.safetensors")).unwrap();
    std::thread::sleep(Duration::from_millis(600));
    let s = wait_for_server(&ns, Duration::from_secs(5));
    assert_eq!(s.live_version, 2, "a broken file does not go live");
    assert_eq!(s.counters.swaps_failed, 1, "and its load is recorded as failed");
    // A newer valid one goes live.
    std::thread::sleep(Duration::from_millis(20));
    std::fs::copy(src.join("b.safetensors"), watch.join("b.part")).unwrap();
    std::fs::rename(watch.join("b.part"), watch.join("c.safetensors")).unwrap();
    let s = live_after(3);
    assert_eq!(s.live_version, 3);
    assert!(s.live_source_text().ends_with("c.safetensors"), "{}", s.live_source_text());
}
