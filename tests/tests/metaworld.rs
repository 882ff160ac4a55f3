//! Meta-World MT10 through its harness (`bench/metaworld/lmoe_metaworld.py`): the scripted
//! experts succeed, demonstration and evaluation variants are disjoint, a recorded dataset
//! reads back exactly, and the smoke run: record, train, serve, one episode whose every
//! action came from the server; a server killed under the harness gives one line, no hang.
//!
//! Needs a Python with `metaworld`, `mujoco`, `iceoryx2`, `numpy` and Pillow and an OpenGL
//! for MuJoCo's offscreen renderer (`MUJOCO_GL`, egl by default); skipped without them unless
//! `LMOE_REQUIRE_METAWORLD` is set (`.ci/run` sets it).

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lmoe_tests::{python_with, run_lmoe, server_on, unique_namespace, PythonNeed, TempDir};
use lmoe_tools::metaworld::{harness, run_harness, summary_line, write_dataset, RecordedEpisode};

const NEED: PythonNeed<'static> = PythonNeed {
    var: "LMOE_PYTHON",
    require_var: "LMOE_REQUIRE_METAWORLD",
    modules: &["metaworld", "mujoco", "iceoryx2", "numpy", "PIL"],
};

fn config(name: &str) -> String {
    let p = lmoe_tests::repo_root().join(format!("bench/metaworld/{name}.json"));
    p.to_str().unwrap().to_string()
}

/// Run the harness to completion: its stdout's JSON lines (episodes, then the summary).
fn harness_lines(py: &str, args: &[&str]) -> Vec<serde_json::Value> {
    run_harness(py, args).unwrap_or_else(|e| panic!("{e}"))
}

fn summary(lines: &[serde_json::Value]) -> &serde_json::Value {
    summary_line(lines).unwrap_or_else(|e| panic!("{e}: {lines:?}"))
}

#[test]
fn the_scripted_expert_succeeds_on_nine_of_ten_seeds_of_every_mt10_task() {
    let Some(py) = python_with(&NEED) else { return };
    let lines = harness_lines(&py, &["reference", "--policy", "expert", "--episodes", "10", "--seed", "0"]);
    let s = summary(&lines);
    let per_task = s["per_task"].as_object().unwrap();
    assert_eq!(per_task.len(), 10, "{s}");
    for (task, t) in per_task {
        assert_eq!(t["episodes"], 10, "{task}: {t}");
        assert!(t["successes"].as_u64().unwrap() >= 9, "{task}: the expert succeeded on {} of 10", t["successes"]);
    }
    // Uniform random actions, in the same harness, are the floor.
    let lines = harness_lines(&py, &["reference", "--policy", "random", "--episodes", "1", "--tasks", "0,4"]);
    assert!(summary(&lines)["successes"].as_u64().unwrap() <= 1);
}

#[test]
fn demonstration_and_evaluation_variants_are_disjoint_and_seeded() {
    let Some(py) = python_with(&NEED) else { return };
    let v = &harness_lines(&py, &["variants", "--seed", "3"])[0];
    let again = &harness_lines(&py, &["variants", "--seed", "3"])[0];
    assert_eq!(v, again, "the same seed draws the same variants");
    let other = &harness_lines(&py, &["variants", "--seed", "4"])[0];
    let (demo, eval) = (v["demo"].as_object().unwrap(), v["eval"].as_object().unwrap());
    assert_eq!(demo.len(), 10);
    for (task, d) in demo {
        let d = d.as_array().unwrap();
        let e = eval[task].as_array().unwrap();
        assert_eq!((d.len(), e.len()), (50, 50), "{task}");
        for x in e {
            assert!(!d.contains(x), "{task}: evaluation variant {x} is also a demonstration variant");
        }
        assert_ne!(d, other["demo"][task].as_array().unwrap(), "{task}: another seed draws other variants");
    }
}

#[test]
fn a_recorded_dataset_reads_back_exactly() {
    let Some(py) = python_with(&NEED) else { return };
    let tmp = TempDir::new("mw-record");
    let o = Command::new(&py)
        .arg(harness())
        .args(["record", "--tasks", "push-v3", "--episodes", "2", "--size", "96", "--seed", "1"])
        .output()
        .expect("run the harness");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let root = tmp.path().join("demos");
    let written = write_dataset(std::io::Cursor::new(&o.stdout), &root).expect("write the dataset");
    let recorded: Vec<RecordedEpisode> = o
        .stdout
        .lines()
        .map(|l| l.unwrap())
        .filter(|l| !l.contains("\"summary\""))
        .map(|l| serde_json::from_str(&l).unwrap())
        .collect();
    assert_eq!(recorded.len(), 2);
    assert_eq!(written.summary.state_dim, 4);
    let ds = lmoe_data::read(&root, Some("camera")).expect("lmoe_data reads it");
    assert_eq!(ds.episodes.len(), 2);
    assert_eq!((ds.state_dim, ds.action_dim, ds.image_hw), (4, 4, (96, 96)));
    assert_eq!(written.frames, recorded.iter().map(|e| e.state.len()).sum::<usize>());
    for (ep, rec) in ds.episodes.iter().zip(&recorded) {
        assert_eq!(ep.task, "push the puck to the goal");
        assert_eq!(ep.frames.len(), rec.state.len());
        for (i, f) in ep.frames.iter().enumerate() {
            assert_eq!(f.state, rec.state[i], "episode {} frame {i}", ep.index);
            assert_eq!(f.action, rec.action[i], "episode {} frame {i}", ep.index);
            assert_eq!(f.image, lmoe_data::FrameImage::Png(rec.frame_png(i).unwrap()));
        }
    }
}

/// A frame depends on its environment's state alone, not on which environments rendered
/// before it: frame 12 of a probe run (task 2, whose environment rendered frame 2 and then
/// stood idle while others rendered) is the frame a fresh process renders for it alone.
/// gymnasium's own `render()` fails this with several environments in one process: it drew
/// that frame from a viewpoint under the table.
#[test]
fn a_frame_does_not_depend_on_what_was_rendered_before_it() {
    let Some(py) = python_with(&NEED) else { return };
    let frames = |start: &str, count: &str| -> Vec<serde_json::Value> {
        let args = ["probe", "--start", start, "--frames", count, "--held-out", "0", "--size", "64"];
        harness_lines(&py, &args).into_iter().skip(1).collect()
    };
    let interleaved = frames("0", "13");
    let alone = frames("12", "1");
    assert_eq!(interleaved.len(), 13);
    assert_eq!(interleaved[12]["task"], interleaved[2]["task"]);
    assert_eq!(interleaved[12]["target"], alone[0]["target"], "the same state");
    assert!(
        interleaved[12]["png"] == alone[0]["png"],
        "the same state drew another frame after other environments rendered"
    );
}

/// CI's smoke run: 2 demonstrations of one task, 3 training steps on the sim backbone, the
/// result served, and one Meta-World episode whose every action came from the server.
#[test]
fn record_train_serve_and_run_one_served_episode() {
    let Some(py) = python_with(&NEED) else { return };
    let tmp = TempDir::new("mw-smoke");
    let root = tmp.path().join("demos");
    let o = Command::new(&py)
        .arg(harness())
        .args(["record", "--tasks", "reach-v3", "--episodes", "2", "--size", "112"])
        .output()
        .expect("run the harness");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    write_dataset(std::io::Cursor::new(&o.stdout), &root).expect("write the dataset");
    let run = tmp.path().join("run");
    let cache = tmp.path().join("cache");
    let (ok, _, err) = run_lmoe(
        &[
            "train",
            "--data",
            root.to_str().unwrap(),
            "--config",
            &config("mt10-pixels"),
            "--backbone",
            "sim",
            "--steps",
            "3",
            "--batch",
            "4",
            "--out",
            run.to_str().unwrap(),
            "--cache",
            cache.to_str().unwrap(),
        ],
        &[],
    );
    assert!(ok, "lmoe train: {err}");
    let ns = unique_namespace("mw");
    let ckpt = run.join("policy.safetensors");
    let _server = server_on(&ns, "sim", &["--checkpoint", ckpt.to_str().unwrap()], tmp.path());
    let lines = harness_lines(
        &py,
        &[
            "serve",
            "--namespace",
            &ns,
            "--tasks",
            "reach-v3",
            "--episodes",
            "1",
            "--size",
            "112",
            "--timeout",
            "20",
            "--video",
            tmp.path().join("videos").to_str().unwrap(),
        ],
    );
    let s = summary(&lines);
    assert_eq!(s["episodes"], 1, "{s}");
    assert_eq!(s["policy"], "served");
    let ep = &lines[0];
    let steps = ep["steps"].as_u64().unwrap();
    // Every action came from a chunk: 8 rows a chunk, so at least steps / 8 chunks.
    assert!(s["chunks"].as_u64().unwrap() * 8 >= steps, "{s} {ep}");
    assert_eq!(ep["late_chunks"], 0, "{ep}");
    assert_eq!(ep["idle_ticks"], 0, "no tick without an action when the simulation waits: {ep}");
    // With requests in flight for 2 ticks: real-time chunking's prefix held by the server
    // (the harness checks every chunk's held rows), and the forecast proprio.
    for mode in ["--rtc", "--forecast"] {
        let args = ["serve", "--namespace", &ns, "--tasks", "reach-v3", "--episodes", "1", "--size", "112"];
        let lines = harness_lines(&py, &[&args[..], &["--delay", "2", mode]].concat());
        let s = summary(&lines);
        assert_eq!((s["episodes"].as_u64(), s[&mode[2..]].as_bool()), (Some(1), Some(true)), "{mode}: {s}");
        // The arm idles only for the first chunk's two ticks; then each chunk runs rows 2 to
        // 7 (RTC: rows 0 and 1 are the prefix the arm ran meanwhile), or rows 0 to 7 (the
        // forecast: row 0 is the tick the chunk arrives at).
        assert_eq!(lines[0]["idle_ticks"], 2, "{mode}: {}", lines[0]);
        let rows = if mode == "--rtc" { 6 } else { 8 };
        assert!(s["chunks"].as_u64().unwrap() * rows + 2 >= lines[0]["steps"].as_u64().unwrap(), "{mode}: {s}");
    }
    // The routing: every DDIM step of every chunk (10 with the MT10 configs) counted once.
    let routed: u64 = ep["expert_steps"].as_array().unwrap().iter().map(|n| n.as_u64().unwrap()).sum();
    assert_eq!(routed, s["chunks"].as_u64().unwrap() * 10, "{ep}");
    // The episode's film: an animated GIF at real time, one frame every 8 steps of 12.5 ms
    // (Pillow merges identical neighbours, adding their durations), the outcome held 1.5 s.
    let gif = tmp.path().join("videos").join(ep["video"].as_str().unwrap());
    let read = "import sys; from PIL import Image, ImageSequence as S; im = Image.open(sys.argv[1]); \
                print(im.format, im.n_frames, sum(f.info['duration'] for f in S.Iterator(im)))";
    let o = Command::new(&py).args(["-c", read, gif.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    let f: Vec<&str> = text.split_whitespace().collect();
    assert_eq!(f.first(), Some(&"GIF"), "{text} {}", String::from_utf8_lossy(&o.stderr));
    assert!(f[1].parse::<u64>().unwrap() >= 2, "{text}");
    assert_eq!(f[2].parse::<u64>().unwrap(), 100 * steps.div_ceil(8) + 1500, "{steps} steps: {text}");
}

/// A server killed while the harness waits on it: the harness ends within its timeout with
/// one line saying why, and exits non-zero.
#[test]
fn a_killed_server_under_the_harness_gives_one_line_and_no_hang() {
    let Some(py) = python_with(&NEED) else { return };
    let tmp = TempDir::new("mw-kill");
    let ns = unique_namespace("mw-kill");
    // Any sim-backbone checkpoint with Meta-World's dimensions serves here.
    let ckpt = tmp.path().join("mw.safetensors");
    let (ok, _, err) = run_lmoe(
        &["make-checkpoint", "--config", &config("mt10-pixels"), "--seed", "3", "--out", ckpt.to_str().unwrap()],
        &[],
    );
    assert!(ok, "{err}");
    let server = server_on(&ns, "sim", &["--checkpoint", ckpt.to_str().unwrap()], tmp.path());
    let mut child = Command::new(&py)
        .arg(harness())
        .args(["serve", "--namespace", &ns, "--tasks", "0", "--episodes", "50", "--size", "96", "--timeout", "5"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the harness");
    // Let it run a few chunks, then kill the server under it.
    std::thread::sleep(Duration::from_secs(8));
    assert!(child.try_wait().unwrap().is_none(), "the harness ended before the server was killed");
    server.signal(libc::SIGKILL);
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "the harness hangs after its server was killed");
        std::thread::sleep(Duration::from_millis(100));
    };
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!status.success());
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(err.starts_with("lmoe_metaworld: "), "{err}");
}
