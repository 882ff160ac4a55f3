//! The C ABI (`client/ffi`, `liblmoe_c`) through its own examples, compiled with the system
//! C and C++ compilers: a C camera (frames copied from a strided "vendor" buffer) and a C++
//! camera (RAII wrappers) feed a real `lmoe serve`, a C robot loop gets chunks equal to
//! `lmoe infer` on the same frame and seeds; bad input gets its documented codes; a C robot
//! killed mid-request and a server killed under a C robot are both survived.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lmoe_tests::{actions_diff, fixture, infer_tiny, tiny_server, unique_namespace, wait_for_server, Proc, TempDir};

fn examples() -> PathBuf {
    lmoe_tools::child::c_examples().unwrap_or_else(|e| panic!("{e}"))
}

/// Start a C example with its output in `logs/NAME.{out,err}`.
fn c_program(name: &str, program: &str, args: &[&str], logs: &Path) -> Proc {
    let file = |ext: &str| std::fs::File::create(logs.join(format!("{name}.{ext}"))).expect("log file");
    let child = Command::new(examples().join(program))
        .args(args)
        .stdin(Stdio::null())
        .stdout(file("out"))
        .stderr(file("err"))
        .spawn()
        .unwrap_or_else(|e| panic!("starting {program}: {e}"));
    Proc::new(name, child)
}

fn lines(logs: &Path, name: &str) -> Vec<serde_json::Value> {
    let out = std::fs::read_to_string(logs.join(format!("{name}.out"))).unwrap_or_default();
    out.lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

fn wait_exit(p: &mut Proc, timeout: Duration, logs: &Path) {
    let st = p.wait_timeout(timeout).unwrap_or_else(|| panic!("{} did not finish within {timeout:?}", p.name));
    let err = std::fs::read_to_string(logs.join(format!("{}.err", p.name))).unwrap_or_default();
    assert!(st.success(), "{} failed ({st}): {err}", p.name);
}

/// The tiny fixture frame as raw RGB bytes in `dir`, and its size.
fn raw_frame(dir: &Path) -> (PathBuf, u32, u32) {
    let img = image::open(fixture("tiny").join("frame.png")).expect("fixture frame").to_rgb8();
    let raw = dir.join("frame.rgb");
    std::fs::write(&raw, img.as_raw()).expect("write raw frame");
    (raw, img.width(), img.height())
}

const INSTRUCTION: &str = "stack the green cube on the blue one";
const PROPRIO: &str = "0.1,-0.2,0.3,0,0,0.5,-1";

/// Run the C robot for `chunks` OK chunks from seed 40 and check each against `lmoe infer`.
fn robot_chunks_equal_infer(ns: &str, chunks: usize, logs: &Path) {
    robot_chunks_equal_infer_with(ns, chunks, &[], logs);
}

fn robot_chunks_equal_infer_with(ns: &str, chunks: usize, extra: &[&str], logs: &Path) -> Vec<serde_json::Value> {
    let n = chunks.to_string();
    let args = ["--namespace", ns, "--instruction", INSTRUCTION, "--proprio", PROPRIO, "--seed", "40", "--chunks", &n];
    let mut robot = c_program("robot", "robot", &[&args[..], extra].concat(), logs);
    wait_exit(&mut robot, Duration::from_secs(120), logs);
    let rows = lines(logs, "robot");
    let ok: Vec<_> = rows.iter().filter(|r| r["status"] == "ok").collect();
    assert_eq!(ok.len(), chunks, "{rows:?}");
    let png = fixture("tiny").join("frame.png");
    for r in ok {
        assert!(r["frame_sequence"].as_u64().unwrap() >= 1, "{r}");
        assert!(r["d"].as_i64().unwrap() >= 0, "{r}");
        let seed = r["seed"].as_u64().unwrap();
        let j = infer_tiny(None, &png, INSTRUCTION, PROPRIO, seed);
        let diff = actions_diff(&r["actions"], &j["actions"]);
        assert!(diff < 1e-5, "seed {seed}: the C robot's chunk differs from infer by {diff}");
    }
    let summary = rows.last().expect("a summary line");
    assert_eq!(summary["summary"], true, "{summary}");
    assert_eq!(summary["errors"], 0, "{summary}");
    rows
}

/// A C robot naming a camera gets chunks of that camera's frames (only it publishes: the
/// default stream has none), each naming its camera and echoing the robot's period.
#[test]
fn c_robot_naming_a_camera_gets_chunks_of_its_frames() {
    let tmp = TempDir::new("c-camera-named");
    let logs = tmp.path();
    let ns = unique_namespace("cnamed");
    let _server = tiny_server(&ns, &["--max-frame-age", "60000ms", "--cameras", "wrist"], logs);
    let png = fixture("tiny").join("frame.png");
    let args = ["camera", "--namespace", &ns, "--source", png.to_str().unwrap(), "--fps", "20", "--camera", "wrist"];
    let _camera = Proc::lmoe("camera", &args, logs);
    let rows = robot_chunks_equal_infer_with(&ns, 2, &["--camera", "wrist", "--deadline-ms", "30000"], logs);
    for r in rows.iter().filter(|r| r["status"] == "ok") {
        assert_eq!(r["camera"], "wrist", "{r}");
        assert_eq!(r["action_period_ns"], 20_000_000, "{r}");
    }
}

/// A C robot naming a head set (`req.heads`) gets that head set's chunks: here the second of
/// two, the embedded default heads, whose chunks `lmoe infer` computes alone.
#[test]
fn c_robot_naming_a_head_set_gets_its_chunks() {
    let tmp = TempDir::new("c-heads");
    let logs = tmp.path();
    lmoe_tests::two_tiny_checkpoints(logs, (5, 6));
    let other = format!("other={}", logs.join("a.safetensors").display());
    let ns = unique_namespace("cheads");
    let flags = ["--max-frame-age", "60000ms", "--checkpoint", &other, "--checkpoint", "arm=default"];
    let _server = tiny_server(&ns, &flags, logs);
    let png = fixture("tiny").join("frame.png");
    let args = ["camera", "--namespace", &ns, "--source", png.to_str().unwrap(), "--fps", "20"];
    let _camera = Proc::lmoe("camera", &args, logs);
    let rows = robot_chunks_equal_infer_with(&ns, 2, &["--heads", "arm", "--deadline-ms", "30000"], logs);
    for r in rows.iter().filter(|r| r["status"] == "ok") {
        assert_eq!(r["heads"], "arm", "{r}");
        assert_eq!(r["checkpoint_version"], 2, "{r}");
    }
}

#[test]
fn c_camera_and_c_robot_get_the_chunks_infer_computes() {
    let tmp = TempDir::new("c-abi");
    let logs = tmp.path();
    let ns = unique_namespace("cabi");
    let _server = tiny_server(&ns, &["--max-frame-age", "60000ms"], logs);
    let (raw, w, h) = raw_frame(logs);
    let (w, h) = (w.to_string(), h.to_string());
    // Rows 2048 bytes apart in the driver's buffer: the copy must drop the padding.
    let cam_args =
        ["--namespace", &ns, "--raw", raw.to_str().unwrap(), "--width", &w, "--height", &h, "--src-stride", "2048"];
    let _camera = c_program("camera", "camera", &[&cam_args[..], &["--fps", "20"]].concat(), logs);
    robot_chunks_equal_infer(&ns, 3, logs);
}

#[test]
fn cpp_camera_feeds_the_server_through_raii_handles() {
    let tmp = TempDir::new("cpp-abi");
    let logs = tmp.path();
    let ns = unique_namespace("cppabi");
    let _server = tiny_server(&ns, &["--max-frame-age", "60000ms"], logs);
    let (raw, w, h) = raw_frame(logs);
    let args = [ns.as_str(), &w.to_string(), &h.to_string(), "20", "0", raw.to_str().unwrap()];
    let _camera = c_program("camera_cpp", "camera_cpp", &args, logs);
    robot_chunks_equal_infer(&ns, 2, logs);
}

#[test]
fn c_bad_input_gets_error_codes_never_a_crash() {
    let tmp = TempDir::new("c-bad");
    let logs = tmp.path();
    let ns = unique_namespace("cbad");
    let _server = tiny_server(&ns, &[], logs);
    // Linked against liblmoe_c.so, and against liblmoe_c.a alone.
    for program in ["bad_input", "bad_input_static"] {
        let out = Command::new(examples().join(program)).arg(&ns).output().expect("run bad_input");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{program} failed:\n{text}\n{}", String::from_utf8_lossy(&out.stderr));
        assert!(text.contains("\n0 failures"), "{program}: {text}");
        // Every class the issue names was exercised.
        for case in [
            "camera_open ns NULL: LMOE_ERR_NULL_POINTER",
            "send proprio too long: LMOE_ERR_INVALID_ARGUMENT",
            "loan larger than the buffer: LMOE_ERR_TOO_LARGE",
            "send instruction not UTF-8: LMOE_ERR_NOT_UTF8",
            "server's answer: status bad_proprio",
            "send_rtc delay over the prefix: LMOE_ERR_INVALID_ARGUMENT",
            "ok rtc held 2 rows from row 0 of 2",
        ] {
            assert!(text.contains(case), "{program}: missing case '{case}':\n{text}");
        }
    }
}

/// The C robot's lines with `extra` arguments at 30 ms ticks, against a tiny server slowed
/// to 30 ms a step and fed by the C camera. Ticks of 30 ms against 40 ms and more a chunk: d
/// is 2 or more, and a chunk is dropped only past 8 ticks (240 ms), which a loaded CI
/// machine (70 ms seen) stays well under.
fn slowed_c_robot(tmp: &TempDir, tag: &str, extra: &[&str]) -> Vec<serde_json::Value> {
    let logs = tmp.path();
    let ns = unique_namespace(tag);
    let _server = tiny_server(&ns, &["--max-frame-age", "60000ms", "--test-step-delay", "30ms"], logs);
    let (raw, w, h) = raw_frame(logs);
    let (w, h) = (w.to_string(), h.to_string());
    let cam_args = ["--namespace", &ns, "--raw", raw.to_str().unwrap(), "--width", &w, "--height", &h, "--fps", "20"];
    let _camera = c_program("camera", "camera", &cam_args, logs);
    let args = ["--namespace", &ns, "--instruction", INSTRUCTION, "--proprio", PROPRIO, "--period-ms", "30"];
    let mut robot = c_program("robot", "robot", &[&args[..], extra].concat(), logs);
    wait_exit(&mut robot, Duration::from_secs(120), logs);
    lines(logs, "robot")
}

/// The C robot with `--rtc` against a server slowed to several ticks a chunk: every chunk
/// after the first holds `d` rows (the last chunk's), equal to the rows it sent.
#[test]
fn c_robot_with_rtc_gets_its_sent_rows_held() {
    let tmp = TempDir::new("c-rtc");
    // --request-at 7: ask again as soon as a chunk lands, so the prefix is never used up
    // before the answer.
    let rows = slowed_c_robot(&tmp, "crtc", &["--chunks", "8", "--rtc", "--request-at", "7"]);
    let ok: Vec<_> = rows.iter().filter(|r| r["status"] == "ok").collect();
    assert_eq!(ok.len(), 8, "{rows:?}");
    let held: Vec<_> = ok.iter().filter(|r| r["rtc_delay"].as_u64().is_some_and(|d| d > 0)).collect();
    assert!(held.len() >= 5, "chunks after the first carry their delay's rows: {ok:?}");
    for r in &held {
        assert!(r["held_max_diff"].as_f64().unwrap() < 1e-4, "held rows differ from those sent: {r}");
        assert_eq!(r["rtc_offset"], 0, "{r}");
    }
    assert_eq!(rows.last().unwrap()["inpainted"].as_u64(), Some(held.len() as u64));
}

/// The C robot with `--forecast` against a server slowed to several ticks a chunk: each
/// request after the first carries, as its proprio, the queued row its arm reaches just
/// before the answer lands (the lead: the last round trip); the chunk is the one `lmoe infer`
/// computes from that proprio, and it starts at row d - lead (or waits, when early).
#[test]
fn c_robot_with_forecast_asks_from_where_the_arm_will_be() {
    let tmp = TempDir::new("c-forecast");
    let rows = slowed_c_robot(&tmp, "cforecast", &["--chunks", "6", "--forecast", "--seed", "70", "--request-at", "4"]);
    let ok: Vec<_> = rows.iter().filter(|r| r["status"] == "ok").collect();
    assert_eq!(ok.len(), 6, "{rows:?}");
    let png = fixture("tiny").join("frame.png");
    let row_of = |r: &serde_json::Value| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect::<Vec<_>>();
    for (k, r) in ok.iter().enumerate() {
        let (d, lead) = (r["d"].as_i64().unwrap(), r["lead"].as_i64().unwrap());
        assert_eq!(r["start_row"].as_i64().unwrap(), (d - lead).max(0), "{r}");
        assert_eq!(r["waits"].as_i64().unwrap(), (lead - d).max(0), "{r}");
        let proprio = row_of(&r["proprio"]);
        let text = proprio.iter().map(|v| format!("{v}")).collect::<Vec<_>>().join(",");
        let j = infer_tiny(None, &png, INSTRUCTION, &text, r["seed"].as_u64().unwrap());
        let diff = actions_diff(&r["actions"], &j["actions"]);
        assert!(diff < 1e-5, "chunk {k}: not the chunk of the proprio sent ({diff})");
        if k == 0 {
            assert_eq!(lead, 0, "nothing is queued before the first chunk: {r}");
            continue;
        }
        // The lead is the previous round trip, and the proprio a row of the previous chunk.
        assert_eq!(lead, ok[k - 1]["d"].as_i64().unwrap(), "{r}");
        if lead > 0 {
            let prev: Vec<Vec<f64>> = ok[k - 1]["actions"].as_array().unwrap().iter().map(row_of).collect();
            let close = |a: &[f64]| a.iter().zip(&proprio).all(|(x, y)| (x - y).abs() < 1e-6);
            assert!(prev.iter().any(|p| close(p)), "chunk {k}: the proprio sent is no queued row: {r}");
        }
    }
    assert!(ok.iter().skip(1).any(|r| r["lead"].as_i64().unwrap() >= 2), "the server is slow enough: {ok:?}");
    assert_eq!(rows.last().unwrap()["errors"], 0);
}

/// The last lines a C program printed (its statuses without the actions) and its stderr,
/// for a failure message.
fn tail(logs: &Path, name: &str) -> String {
    let rows: Vec<String> = lines(logs, name)
        .iter()
        .rev()
        .take(8)
        .map(|r| {
            let mut r = r.clone();
            if let Some(o) = r.as_object_mut() {
                o.remove("actions");
            }
            r.to_string()
        })
        .collect();
    let err = std::fs::read_to_string(logs.join(format!("{name}.err"))).unwrap_or_default();
    let server = std::fs::read_to_string(logs.join("server.err")).unwrap_or_default();
    let server: Vec<&str> = server.lines().rev().take(5).collect();
    format!("last rows (newest first) {rows:?}; stderr {err:?}; server stderr (newest first) {server:?}")
}

fn alive(p: &mut Proc) -> bool {
    matches!(p.child.try_wait(), Ok(None))
}

#[test]
fn c_robot_killed_mid_request_and_server_killed_under_a_c_robot() {
    let tmp = TempDir::new("c-faults");
    let logs = tmp.path();
    let ns = unique_namespace("cfault");
    let mut server = tiny_server(&ns, &["--max-frame-age", "300ms"], logs);
    let cam_args = ["--namespace", &ns, "--width", "320", "--height", "240", "--fps", "30"];
    let mut camera = c_program("camera", "camera", &cam_args, logs);
    // --request-at 100: a request is always outstanding, so a kill lands mid-request. A chunk
    // counts as answered whether the robot ran it ("ok") or found it later than its horizon
    // ("dropped"): both are the server's answers, and how late one lands depends on the host
    // (a loaded 2-core host answered the tiny model in 60-90 ms, more than 5 ms ticks cover).
    let robot_args = ["--namespace", &ns, "--period-ms", "20", "--request-at", "100", "--deadline-ms", "1500"];
    let answered = |logs: &Path, name: &str| {
        lines(logs, name).iter().filter(|r| r["status"] == "ok" || r["status"] == "dropped").count()
    };

    // A C robot killed mid-request: the server keeps serving the next one.
    let mut doomed = c_program("doomed", "robot", &robot_args, logs);
    let end = Instant::now() + Duration::from_secs(60);
    while answered(logs, "doomed") < 3 {
        assert!(
            Instant::now() < end && alive(&mut doomed),
            "the first C robot got no answers: {}",
            tail(logs, "doomed")
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    doomed.signal(libc::SIGKILL);
    doomed.wait_timeout(Duration::from_secs(5)).expect("killed");
    assert!(alive(&mut server) && alive(&mut camera), "server and C camera survive a killed C robot");
    let ok_before = wait_for_server(&ns, Duration::from_secs(10)).counters.responses_ok;

    let mut robot = c_program("robot", "robot", &robot_args, logs);
    while answered(logs, "robot") < 3 {
        assert!(
            Instant::now() < end && alive(&mut robot),
            "a new C robot got no answers after the kill: {}",
            tail(logs, "robot")
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(wait_for_server(&ns, Duration::from_secs(10)).counters.responses_ok > ok_before);

    // The server killed under the C robot: it reports the documented codes, keeps its loop
    // running, and gets chunks from a restarted server.
    server.signal(libc::SIGKILL);
    server.wait_timeout(Duration::from_secs(5)).expect("killed");
    std::thread::sleep(Duration::from_millis(2500));
    assert!(alive(&mut robot) && alive(&mut camera), "the C robot and camera survive a killed server");
    let answered_at_kill = answered(logs, "robot");
    let _server = tiny_server(&ns, &["--max-frame-age", "300ms"], logs);
    let end = Instant::now() + Duration::from_secs(60);
    while answered(logs, "robot") < answered_at_kill + 3 {
        assert!(
            Instant::now() < end && alive(&mut robot),
            "the C robot got no answers from the new server: {}",
            tail(logs, "robot")
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    robot.signal(libc::SIGTERM);
    wait_exit(&mut robot, Duration::from_secs(10), logs);
    let rows = lines(logs, "robot");
    let errors: Vec<&str> = rows.iter().filter_map(|r| r["error"].as_str()).collect();
    assert!(!errors.is_empty(), "the killed server was reported: {rows:?}");
    let documented = ["LMOE_ERR_SERVER_GONE", "LMOE_ERR_TIMEOUT", "LMOE_ERR_NO_SERVER"];
    assert!(errors.iter().all(|e| documented.contains(e)), "undocumented codes: {errors:?}");
    assert!(
        errors.iter().any(|e| *e == "LMOE_ERR_SERVER_GONE" || *e == "LMOE_ERR_TIMEOUT"),
        "the in-flight request ended as server gone or timeout: {errors:?}"
    );
    let summary = rows.last().expect("summary");
    assert_eq!(summary["summary"], true, "{summary}");
}
