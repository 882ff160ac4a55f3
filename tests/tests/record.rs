//! `lmoe serve --record` and `lmoe replay`: 30 s of the tiny demo recorded, every recorded
//! chunk equal to what the robot received, the replay bit-identical on the recorded
//! checkpoint and a deviation table against another; the layout read by pyarrow (and by
//! LeRobot where it is installed); bounds, a reused directory and a changed checkpoint.

use std::collections::HashMap;
use std::process::Command;
use std::time::Duration;

use lmoe_tests::{
    camera_on, fixture, python_with, read_jsonl, repo_root, run_lmoe, tiny_server, two_tiny_checkpoints,
    unique_namespace, Proc, PythonNeed, TempDir,
};

fn replay(args: &[&str]) -> (bool, serde_json::Value, String) {
    let mut all = vec!["replay", "--json"];
    all.extend_from_slice(args);
    let (ok, out, err) = run_lmoe(&all, &[]);
    let v = serde_json::from_str(out.trim()).unwrap_or(serde_json::Value::Null);
    (ok, v, err)
}

#[test]
fn thirty_seconds_of_the_tiny_demo_replay_bit_for_bit() {
    let tmp = TempDir::new("record-demo");
    let rec = tmp.path().join("rec");
    let ledger = tmp.path().join("ledger.jsonl");
    let (ok, out, err) = run_lmoe(
        &[
            "demo",
            "--size",
            "tiny",
            "--duration",
            "30s",
            "--record",
            rec.to_str().unwrap(),
            "--ledger",
            ledger.to_str().unwrap(),
        ],
        &[],
    );
    assert!(ok, "demo failed:\n{out}\n{err}");
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec.join("meta/lmoe_recording.json")).unwrap()).unwrap();
    let robot: Vec<_> = read_jsonl(&ledger).into_iter().filter(|r| r["status"] == "ok").collect();
    let rows = sidecar["rows"].as_u64().unwrap();
    let dropped = sidecar["dropped"].as_u64().unwrap();
    // Every OK chunk the robot got is recorded, or counted as dropped (encoder behind).
    assert!(rows > 100, "30 s at the tiny model's rate: {rows} rows");
    assert_eq!(rows + dropped, robot.len() as u64, "{sidecar}");
    assert!(sidecar["stopped"].is_null());

    // The recording holds exactly what the robot received (read back with pyarrow).
    if let Some(py) = python_with(&PythonNeed::of(&["pyarrow"])) {
        let o = Command::new(py).arg(repo_root().join("tests/python/recording_check.py")).arg(&rec).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["rows"], rows);
        let by_id: HashMap<u64, &serde_json::Value> =
            robot.iter().map(|r| (r["request_id"].as_u64().unwrap(), r)).collect();
        for id in v["request_ids"].as_array().unwrap() {
            assert!(by_id.contains_key(&id.as_u64().unwrap()), "recorded request {id} is not in the robot's ledger");
        }
        let first = by_id[&v["first_request_id"].as_u64().unwrap()];
        let got: Vec<f32> = v["first_chunk"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
        let want: Vec<f32> = first["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32))
            .collect();
        assert_eq!(got, want, "the recorded chunk is the one the robot received, bit for bit");
    }

    // Same checkpoint: every chunk bit for bit.
    let (ok, r, err) = replay(&[rec.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert_eq!((r["rows"].as_u64(), r["identical"].as_u64()), (Some(rows), Some(rows)), "{r}");
    assert_eq!(r["max_abs_diff"], 0.0);
    assert_eq!(r["expert_agreement"], 1.0);
    // Another checkpoint: an offline A/B, a deviation per action dimension.
    let other = tmp.path().join("other.safetensors");
    let (ok, _, e) =
        run_lmoe(&["make-checkpoint", "--config", "tiny", "--seed", "5", "--out", other.to_str().unwrap()], &[]);
    assert!(ok, "{e}");
    let (ok, r, err) = replay(&[rec.to_str().unwrap(), "--checkpoint", other.to_str().unwrap()]);
    assert!(ok, "an A/B is not a failure: {err}");
    assert_eq!((r["rows"].as_u64(), r["identical"].as_u64()), (Some(rows), Some(0)), "{r}");
    let dims = r["per_dim"].as_array().unwrap();
    assert_eq!(dims.len(), 7);
    assert!(dims.iter().all(|d| d["max"].as_f64().unwrap() > 0.0 && d["range"].as_f64().unwrap() > 0.0), "{r}");
    assert!(r["expert_agreement"].as_f64().unwrap() < 1.0);
    let (ok, out, _) = run_lmoe(&["replay", rec.to_str().unwrap(), "--checkpoint", other.to_str().unwrap()], &[]);
    assert!(ok && out.contains("0 bit-identical") && out.contains("mean |diff|"), "the table:\n{out}");

    // The LeRobot library, where it is installed (it needs torch, so CI has none;
    // LMOE_LEROBOT_PYTHON names an interpreter that has it, LMOE_REQUIRE_LEROBOT=1 requires it).
    if let Some(py) = python_with(&PythonNeed {
        var: "LMOE_LEROBOT_PYTHON",
        require_var: "LMOE_REQUIRE_LEROBOT",
        modules: &["lerobot"],
    }) {
        let o = Command::new(py).arg(repo_root().join("tests/python/lerobot_open.py")).arg(&rec).output().unwrap();
        assert!(o.status.success(), "LeRobot cannot open the recording: {}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["len"], rows);
        assert_eq!(v["image_shape"], serde_json::json!([3, 480, 640]));
        assert_eq!(v["task"], "pick up the red block and place it in the bowl");
        let feats = v["features"].as_array().unwrap();
        assert!(feats.iter().any(|f| f == "lmoe.chunk") && feats.iter().any(|f| f == "observation.state"), "{v}");
    }
}

#[test]
fn a_bound_stops_the_recording_not_the_server_and_bad_recordings_are_refused() {
    let tmp = TempDir::new("record-bounds");
    let logs = tmp.path();
    let ck = tmp.path().join("ck");
    two_tiny_checkpoints(&ck, (31, 32));
    let ns = unique_namespace("record");
    let rec = tmp.path().join("rec");
    let a = ck.join("a.safetensors");
    // A bound of 0 MiB: the first row reaches it.
    let _server = tiny_server(
        &ns,
        &["--checkpoint", a.to_str().unwrap(), "--record", rec.to_str().unwrap(), "--record-max-mib", "0"],
        logs,
    );
    let _camera = camera_on(&ns, &fixture("tiny").join("frame.png"), "30", logs);
    let ledger = tmp.path().join("ledger.jsonl");
    let args = ["robot", "--namespace", &ns, "--requests", "6", "--noise-seed", "1", "--ledger"];
    let mut robot = Proc::lmoe("robot", &[&args[..], &[ledger.to_str().unwrap()]].concat(), logs);
    assert!(robot.wait_timeout(Duration::from_secs(120)).expect("robot finished").success());
    assert_eq!(read_jsonl(&ledger).iter().filter(|r| r["status"] == "ok").count(), 6, "the server kept serving");
    // The sidecar is rewritten at each flush; wait for the one that says it stopped.
    let side = rec.join("meta/lmoe_recording.json");
    let end = std::time::Instant::now() + Duration::from_secs(30);
    let sidecar = loop {
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&side).unwrap()).unwrap();
        if !v["stopped"].is_null() || std::time::Instant::now() > end {
            break v;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(sidecar["rows"], 1, "{sidecar}");
    assert!(sidecar["stopped"].as_str().unwrap().contains("--record-max-mib 0 reached"), "{sidecar}");
    assert_eq!(sidecar["checkpoints"][0]["checkpoint"], a.to_str().unwrap());
    let (ok, r, err) = replay(&[rec.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert_eq!(r["identical"], 1);

    // The checkpoint file changed since: refused, naming the version and both hashes.
    std::fs::copy(ck.join("b.safetensors"), &a).unwrap();
    let (ok, _, err) = replay(&[rec.to_str().unwrap()]);
    assert!(!ok && err.contains("checkpoint version 1") && err.contains("changed since"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    // A directory that is not a recording, and a recording directory reused.
    let (ok, _, err) = replay(&[tmp.path().to_str().unwrap()]);
    assert!(!ok && err.contains("not an lmoe recording"), "{err}");
    let (ok, _, err) =
        run_lmoe(&["serve", "--backbone", "tiny", "--namespace", &ns, "--record", rec.to_str().unwrap()], &[]);
    assert!(!ok && err.contains("is not empty"), "{err}");
}
