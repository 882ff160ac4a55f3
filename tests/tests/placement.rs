//! Placement beside a driver: `serve --compute-cpus/--compute-priority/--control-cpus/
//! --control-rt-priority` and `robot`/`camera --rt-priority`, each read back from
//! /proc/PID/task/*/stat and status; each refusal in one line naming the permission; a
//! server at `--compute-priority idle` still answers and serves chunks equal to `lmoe infer`.

use std::process::Command;
use std::time::Duration;

use lmoe_client::{ActQuery, CameraPublisher, FrameGeometry, Peer, PolicyClient};
use lmoe_schema::{FrameSelector, PixelFormat};
use lmoe_tests::{fixture, infer_tiny, lmoe_bin, run_lmoe, tiny_server, unique_namespace, Proc, TempDir};

/// (tid, comm, policy, rt priority, nice, Cpus_allowed_list) of every thread of `pid`.
fn threads(pid: u32) -> Vec<(u32, String, i32, i32, i32, String)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(format!("/proc/{pid}/task")).expect("/proc task") {
        let e = e.expect("entry");
        let tid: u32 = e.file_name().to_str().unwrap().parse().unwrap();
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else { continue };
        let (head, rest) = stat.rsplit_once(')').unwrap();
        let name = head.split_once('(').unwrap().1.to_string();
        let f: Vec<&str> = rest.split_whitespace().collect();
        let field = |n: usize| f[n - 3].parse::<i32>().unwrap();
        let status = std::fs::read_to_string(e.path().join("status")).unwrap_or_default();
        let cpus = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap_or("").trim().to_string();
        out.push((tid, name, field(41), field(40), field(19), cpus));
    }
    out
}

fn allowed() -> Vec<usize> {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let list = s.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap().trim().to_string();
    let mut v = Vec::new();
    for part in list.split(',') {
        let (a, b) = part.split_once('-').unwrap_or((part, part));
        v.extend(a.parse::<usize>().unwrap()..=b.parse::<usize>().unwrap());
    }
    v
}

/// Whether this process may take SCHED_FIFO (root, or CAP_SYS_NICE, or RLIMIT_RTPRIO).
fn may_fifo() -> bool {
    Command::new("chrt").args(["-f", "10", "true"]).status().is_ok_and(|s| s.success())
}

#[test]
fn each_placement_is_applied_and_an_idle_compute_still_serves_chunks_equal_to_infer() {
    let tmp = TempDir::new("placement");
    let ns = unique_namespace("placement");
    let cpus = allowed();
    let (control, compute) = (cpus[0].to_string(), cpus[cpus.len() - 1].to_string());
    let fifo = may_fifo();
    let mut extra = vec!["--compute-cpus", &compute, "--compute-priority", "idle", "--control-cpus", &control];
    if fifo {
        extra.extend(["--control-rt-priority", "10"]);
    } else {
        eprintln!("no SCHED_FIFO here (not root, no CAP_SYS_NICE): the control thread's priority is not checked");
    }
    extra.extend(["--max-frame-age", "60000ms"]);
    let server = tiny_server(&ns, &extra, tmp.path());
    let pid = server.child.id();
    let ts = threads(pid);
    let main = ts.iter().find(|t| t.0 == pid).expect("the main thread");
    assert_eq!(main.5, control, "the control thread's CPUs: {main:?}");
    if fifo {
        assert_eq!((main.2, main.3), (libc::SCHED_FIFO, 10), "the control thread: {main:?}");
    }
    let inference = ts.iter().find(|t| t.1 == "inference").expect("the inference thread");
    assert_eq!((inference.2, inference.5.as_str()), (libc::SCHED_IDLE, compute.as_str()), "{inference:?}");
    let workers: Vec<_> = ts.iter().filter(|t| t.1 == "lmoe-compute").collect();
    assert!(!workers.is_empty(), "no compute workers among {ts:?}");
    for w in workers {
        assert_eq!((w.2, w.5.as_str()), (libc::SCHED_IDLE, compute.as_str()), "a compute worker: {w:?}");
    }
    // `lmoe status` says what each thread got.
    let (ok, out, err) = run_lmoe(&["status", "--namespace", &ns], &[]);
    assert!(ok, "{err}");
    let line = out.lines().find(|l| l.starts_with("threads: ")).unwrap_or_else(|| panic!("no threads line: {out}"));
    assert!(line.contains(&format!("inference: idle cpus {compute}")), "{line}");

    // Chunks from the idle compute equal `lmoe infer`.
    let png = fixture("tiny").join("frame.png");
    let img = image::open(&png).unwrap().to_rgb8();
    let geom = FrameGeometry::packed(img.width(), img.height(), PixelFormat::Rgb8);
    let peer = Peer::new(&ns, "test").unwrap();
    let mut cam = CameraPublisher::new(&peer, geom.bytes()).unwrap();
    let mut client = PolicyClient::new(&peer).unwrap();
    let proprio = [0.1f32, -0.2, 0.3, 0.0, 0.0, 0.5, -1.0];
    for seed in [3u64, 4] {
        let p = cam
            .publish(geom, None, |buf| {
                for (d, s) in buf.iter_mut().zip(img.as_raw()) {
                    d.write(*s);
                }
            })
            .unwrap();
        let mut q = ActQuery::new("stack the green cube on the blue one", &proprio);
        q.frame = FrameSelector::AtLeast(p.sequence);
        q.noise_seed = Some(seed);
        let chunk = client.request(&q, Duration::from_secs(60)).unwrap().ok().unwrap();
        let rows: Vec<Vec<f32>> = chunk.action_rows().unwrap().iter().map(|r| r.to_vec()).collect();
        let want = infer_tiny(None, &png, "stack the green cube on the blue one", "0.1,-0.2,0.3,0,0,0.5,-1", seed);
        let diff = lmoe_tests::actions_diff(&serde_json::json!(rows), &want["actions"]);
        assert!(diff < 1e-5, "seed {seed}: chunk differs from infer by {diff}");
    }
}

#[test]
fn robot_and_camera_take_sched_fifo_with_locked_memory() {
    if !may_fifo() {
        eprintln!("SKIPPED: this process may not take SCHED_FIFO (not root, no CAP_SYS_NICE)");
        return;
    }
    let tmp = TempDir::new("placement-rt");
    let ns = unique_namespace("placement-rt");
    let _server = tiny_server(&ns, &[], tmp.path());
    let mut camera = Proc::lmoe("camera", &["camera", "--namespace", &ns, "--rt-priority", "20"], tmp.path());
    let mut robot = Proc::lmoe("robot", &["robot", "--namespace", &ns, "--rt-priority", "30"], tmp.path());
    std::thread::sleep(Duration::from_secs(3));
    for (p, prio) in [(&camera, 20), (&robot, 30)] {
        let pid = p.child.id();
        let ts = threads(pid);
        let main = ts.iter().find(|t| t.0 == pid).unwrap_or_else(|| panic!("{} exited early", p.name));
        assert_eq!((main.2, main.3), (libc::SCHED_FIFO, prio), "{}: {main:?}", p.name);
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
        let locked: u64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmLck:"))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap();
        assert!(locked > 0, "{}: no memory locked ({status})", p.name);
    }
    assert!(robot.stop(Duration::from_secs(10)), "the robot stops cleanly");
    assert!(camera.stop(Duration::from_secs(10)), "the camera stops cleanly");
}

#[test]
fn each_placement_refusal_is_one_line_naming_the_permission() {
    let (ok, _, err) = run_lmoe(
        &["serve", "--namespace", &unique_namespace("plr"), "--backbone", "tiny", "--compute-cpus", "1023"],
        &[],
    );
    assert!(!ok && err.contains("--compute-cpus 1023: CPU 1023 is not in this process's cpuset"), "{err}");
    let (ok, _, err) = run_lmoe(&["serve", "--backbone", "tiny", "--compute-priority", "nice:40"], &[]);
    assert!(!ok && err.contains("nice:N (N from -20 to 19)"), "{err}");
    // Without privileges (as nobody, where setpriv can drop them): the capability is named.
    let unprivileged = |args: &[&str]| -> Option<String> {
        let out = Command::new("setpriv")
            .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
            .arg(lmoe_bin())
            .args(args)
            .output()
            .ok()?;
        if out.status.success() {
            return None;
        }
        Some(String::from_utf8_lossy(&out.stderr).to_string())
    };
    if !may_fifo() || Command::new("setpriv").arg("--version").output().is_err() {
        eprintln!("SKIPPED the unprivileged refusals: no setpriv, or not root");
        return;
    }
    let ns = unique_namespace("plu");
    for (args, want) in [
        (
            vec!["serve", "--namespace", &ns, "--backbone", "tiny", "--control-rt-priority", "10"],
            "SCHED_FIFO needs CAP_SYS_NICE or RLIMIT_RTPRIO >= 10",
        ),
        (
            vec!["serve", "--namespace", &ns, "--backbone", "tiny", "--compute-priority", "nice:-5"],
            "needs CAP_SYS_NICE or RLIMIT_NICE",
        ),
        (vec!["robot", "--namespace", &ns, "--rt-priority", "10"], "LimitRTPRIO=10"),
        (vec!["camera", "--namespace", &ns, "--rt-priority", "10"], "LimitRTPRIO=10"),
    ] {
        let err = unprivileged(&args).unwrap_or_else(|| panic!("{args:?} ran without privileges"));
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("lmoe: error:")).collect();
        assert_eq!(lines.len(), 1, "{args:?}: {err}");
        assert!(lines[0].contains(want), "{args:?}: '{}' does not say '{want}'", lines[0]);
    }
}
