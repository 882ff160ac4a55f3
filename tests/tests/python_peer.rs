//! A Python peer on the official `iceoryx2` PyPI package (same version as the Rust crate)
//! and the repo's ctypes mirror, acting as camera and robot against the Rust server: its
//! chunks equal `lmoe infer` on the same pixels and noise.
//!
//! Skips when Python with `iceoryx2` is missing, unless LMOE_REQUIRE_PYTHON is set (as
//! `.ci/run` does), where it fails instead.

use std::process::Command;

use lmoe_tests::{
    actions_diff, fixture, infer_tiny, python_with, repo_root, tiny_server, unique_namespace, PythonNeed, TempDir,
};

#[test]
fn python_camera_and_robot_get_the_chunks_infer_computes() {
    let Some(py) = python_with(&PythonNeed::of(&["iceoryx2"])) else { return };
    let tmp = TempDir::new("python-peer");
    let ns = unique_namespace("py");
    // One frame serves every request: allow it to age (debug builds are slow).
    let _server = tiny_server(&ns, &["--max-frame-age", "60000ms"], tmp.path());
    let png = fixture("tiny").join("frame.png");
    let img = image::open(&png).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    let raw = tmp.path().join("frame.rgb");
    std::fs::write(&raw, img.as_raw()).unwrap();
    let instr = "stack the green cube on the blue one";
    let proprio = "0.1,-0.2,0.3,0,0,0.5,-1";
    let out = Command::new(&py)
        .arg(repo_root().join("tests/python/peer.py"))
        .args([&ns, raw.to_str().unwrap(), &w.to_string(), &h.to_string(), instr, proprio, "40", "3"])
        .output()
        .expect("run the Python peer");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "python peer failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let mut replies: Vec<serde_json::Value> = stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(replies.len(), 5);
    // The real-time chunking request on NS/act_rtc: its first two rows are the prefix's.
    let rtc = replies.pop().unwrap();
    assert_eq!(rtc["status"], "ok", "{rtc}");
    assert_eq!(rtc["request_id"], 1003);
    let held = rtc["prefix"].as_array().unwrap().len();
    // No execution horizon: the overlap is the delay's 2 rows.
    assert_eq!(rtc["rtc"], serde_json::json!({"offset": 0, "delay": 2, "prefix_rows": 2}), "{rtc}");
    let rows = |v: &serde_json::Value| -> Vec<f64> {
        v.as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap())).collect()
    };
    let (got, want) = (rows(&rtc["actions"]), rows(&rtc["prefix"]));
    let d = want.len() / held;
    for i in 0..2 * d {
        assert!(
            (got[i] - want[i]).abs() <= 1e-4 * (1.0 + want[i].abs()),
            "held value {i}: {} against {}",
            got[i],
            want[i]
        );
    }
    // The status request docs/wire.md prescribes tells the peer what to send.
    let status = replies.remove(0);
    assert_eq!(status["status"], "ok", "{status}");
    assert_eq!(status["proprio_dim"], 7, "{status}");
    assert_eq!(status["action_dim"], 7, "{status}");
    for (i, r) in replies.iter().enumerate() {
        assert_eq!(r["status"], "ok", "{r}");
        assert_eq!(r["request_id"], 1000 + i as u64);
        assert_eq!(r["frame_sequence"], 1);
        let j = infer_tiny(None, &png, instr, proprio, 40 + i as u64);
        let diff = actions_diff(&r["actions"], &j["actions"]);
        assert!(diff < 1e-5, "request {i}: Python peer's chunk differs from infer by {diff}");
    }
}
