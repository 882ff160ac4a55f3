//! Killed peers: camera, robot and server are each killed with SIGKILL mid-run, twice;
//! the survivors keep running, the server answers "stale frame" while the camera is dead,
//! the robot reports timeouts while the server is dead and reconnects by itself, and a
//! restarted server needs no manual clean-up of the dead one's resources.

use std::time::{Duration, Instant};

use lmoe_tests::{read_jsonl, unique_namespace, wait_for_frames, wait_for_server, Proc, TempDir};

fn ok_count(ledger: &std::path::Path) -> (usize, usize) {
    let rows = if ledger.exists() { read_jsonl(ledger) } else { vec![] };
    let ok = rows.iter().filter(|r| r["status"] == "ok").count();
    let stale = rows.iter().filter(|r| r["status"] == "stale_frame" || r["status"] == "no_frame").count();
    (ok, stale)
}

fn server(ns: &str, logs: &std::path::Path, tag: &str) -> Proc {
    Proc::lmoe(tag, &["serve", "--namespace", ns, "--backbone", "tiny", "--max-frame-age", "300ms"], logs)
}

fn camera(ns: &str, logs: &std::path::Path, tag: &str) -> Proc {
    Proc::lmoe(tag, &["camera", "--namespace", ns, "--fps", "30", "--width", "320", "--height", "240"], logs)
}

fn robot(ns: &str, logs: &std::path::Path, tag: &str) -> Proc {
    let ledger = logs.join(format!("{tag}.jsonl"));
    Proc::lmoe(
        tag,
        &["robot", "--namespace", ns, "--timeout", "1500ms", "--json", "--ledger", ledger.to_str().unwrap()],
        logs,
    )
}

fn alive(p: &mut Proc) -> bool {
    matches!(p.child.try_wait(), Ok(None))
}

fn robot_report(p: &mut Proc, logs: &std::path::Path) -> serde_json::Value {
    p.signal(libc::SIGTERM);
    let st = p.wait_timeout(Duration::from_secs(20)).expect("robot stops on SIGTERM");
    let err = std::fs::read_to_string(logs.join(format!("{}.err", p.name))).unwrap_or_default();
    assert!(st.success(), "robot {} failed: {err}", p.name);
    let out = std::fs::read_to_string(logs.join(format!("{}.out", p.name))).unwrap();
    serde_json::from_str(out.lines().last().expect("a report")).expect("JSON report")
}

#[test]
fn killed_peers_leave_survivors_running_and_recover() {
    let tmp = TempDir::new("faults");
    let logs = tmp.path();
    let ns = unique_namespace("faults");
    let mut srv = server(&ns, logs, "server0");
    wait_for_server(&ns, Duration::from_secs(60));
    let mut cam = camera(&ns, logs, "camera0");
    wait_for_frames(&ns, Duration::from_secs(30));

    // The robot is killed and replaced twice; the server and camera keep running.
    for k in 0..2 {
        let mut r = robot(&ns, logs, &format!("robot-k{k}"));
        std::thread::sleep(Duration::from_millis(1500));
        r.signal(libc::SIGKILL);
        r.wait_timeout(Duration::from_secs(5)).expect("killed");
        std::thread::sleep(Duration::from_millis(300));
        assert!(alive(&mut srv) && alive(&mut cam), "server and camera survive a killed robot");
    }

    let mut rob = robot(&ns, logs, "robot");
    std::thread::sleep(Duration::from_millis(1500));
    // The camera is killed twice: the server answers "stale frame", then recovers.
    for k in 0..2 {
        cam.signal(libc::SIGKILL);
        cam.wait_timeout(Duration::from_secs(5)).expect("killed");
        std::thread::sleep(Duration::from_millis(1200));
        assert!(alive(&mut srv) && alive(&mut rob), "server and robot survive a killed camera");
        let s = wait_for_server(&ns, Duration::from_secs(5));
        let before = s.counters.responses_error;
        std::thread::sleep(Duration::from_millis(500));
        let s = wait_for_server(&ns, Duration::from_secs(5));
        assert!(s.counters.responses_error > before, "the server refuses stale frames while the camera is dead");
        cam = camera(&ns, logs, &format!("camera{}", k + 1));
        wait_for_frames(&ns, Duration::from_secs(30));
        let ok0 = wait_for_server(&ns, Duration::from_secs(5)).counters.responses_ok;
        std::thread::sleep(Duration::from_millis(800));
        let ok1 = wait_for_server(&ns, Duration::from_secs(5)).counters.responses_ok;
        assert!(ok1 > ok0, "OK responses again once a camera is back");
    }

    // The server is killed twice: the robot times out, keeps running, and reconnects to
    // a new server, which starts without manual clean-up.
    for k in 0..2 {
        srv.signal(libc::SIGKILL);
        srv.wait_timeout(Duration::from_secs(5)).expect("killed");
        std::thread::sleep(Duration::from_millis(2500));
        assert!(alive(&mut rob) && alive(&mut cam), "robot and camera survive a killed server");
        let t = Instant::now();
        srv = server(&ns, logs, &format!("server{}", k + 1));
        wait_for_server(&ns, Duration::from_secs(60));
        assert!(t.elapsed() < Duration::from_secs(60));
        assert!(alive(&mut srv), "the restarted server runs");
        let ok0 = wait_for_server(&ns, Duration::from_secs(5)).counters.responses_ok;
        let end = Instant::now() + Duration::from_secs(20);
        loop {
            let ok1 = wait_for_server(&ns, Duration::from_secs(5)).counters.responses_ok;
            if ok1 > ok0 + 3 {
                break;
            }
            assert!(Instant::now() < end, "the robot did not reconnect to the restarted server");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    let report = robot_report(&mut rob, logs);
    // A killed server's request ends as a timeout, or as "server gone" once the robot's
    // dead-node check has removed it (usually within 200 ms).
    let lost = report["timeouts"].as_u64().unwrap() + report["server_gone"].as_u64().unwrap();
    assert!(lost >= 2, "a lost request per killed server: {report}");
    assert!(
        report["server_gone"].as_u64().unwrap() >= 1,
        "the robot notices a dead server before its deadline: {report}"
    );
    assert!(report["ok"].as_u64().unwrap() > 20, "{report}");
    let errors = &report["errors"];
    assert!(errors["stale_frame"].as_u64().unwrap_or(0) >= 1, "stale frames reported: {report}");
    let (ok, stale) = ok_count(&logs.join("robot.jsonl"));
    assert!(ok > 20 && stale >= 1, "the ledger has them too: ok {ok}, stale {stale}");
}
