//! Server, camera and robot as real processes over iceoryx2: every request answered OK,
//! ids matched, frames in order, stage stamps ordered, and the chunk equal to `lmoe infer`
//! on the camera's image with the same noise (so the server used the camera's pixels).

use std::time::Duration;

use lmoe_tests::{fixture, read_jsonl, run_lmoe, unique_namespace, wait_for_frames, wait_for_server, Proc, TempDir};

const INSTR: &str = "pick up the red block and place it in the bowl";

#[test]
fn n_requests_give_n_ok_chunks_equal_to_infer_on_the_camera_image() {
    let tmp = TempDir::new("procs");
    let ns = unique_namespace("procs");
    let logs = tmp.path();
    let _server = Proc::lmoe("server", &["serve", "--namespace", &ns, "--backbone", "tiny"], logs);
    wait_for_server(&ns, Duration::from_secs(60));
    let frame = fixture("tiny").join("frame.png");
    let _camera =
        Proc::lmoe("camera", &["camera", "--namespace", &ns, "--source", frame.to_str().unwrap(), "--fps", "60"], logs);
    wait_for_frames(&ns, Duration::from_secs(60));
    let ledger = tmp.path().join("ledger.jsonl");
    let n = 12;
    let mut robot = Proc::lmoe(
        "robot",
        &[
            "robot",
            "--namespace",
            &ns,
            "--requests",
            &n.to_string(),
            "--noise-seed",
            "100",
            "--instruction",
            INSTR,
            "--ledger",
            ledger.to_str().unwrap(),
        ],
        logs,
    );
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
        let proprio: Vec<String> =
            r["proprio"].as_array().unwrap().iter().map(|v| format!("{}", v.as_f64().unwrap() as f32)).collect();
        let seed = (100 + i).to_string();
        let (ok, out, err) = run_lmoe(
            &[
                "infer",
                "--backbone",
                "tiny",
                "--image",
                frame.to_str().unwrap(),
                "--instruction",
                INSTR,
                &format!("--proprio={}", proprio.join(",")),
                "--noise-seed",
                &seed,
                "--json",
            ],
            &[],
        );
        assert!(ok, "infer failed: {err}");
        let j: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
        let want: Vec<f64> = j["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|row| row.as_array().unwrap().clone())
            .map(|v| v.as_f64().unwrap())
            .collect();
        let got: Vec<f64> = r["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|row| row.as_array().unwrap().clone())
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(got.len(), want.len());
        let diff = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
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
    let mut server = Proc::lmoe("server", &["serve", "--namespace", &ns, "--backbone", "tiny"], tmp.path());
    wait_for_server(&ns, Duration::from_secs(60));
    let mut camera = Proc::lmoe("camera", &["camera", "--namespace", &ns], tmp.path());
    std::thread::sleep(Duration::from_millis(300));
    for p in [&mut camera, &mut server] {
        p.signal(libc::SIGTERM);
        let st = p.wait_timeout(Duration::from_secs(10)).unwrap_or_else(|| panic!("{} ignored SIGTERM", p.name));
        assert!(st.success(), "{} exited with {st}", p.name);
    }
}
