//! The simulated benchmark end to end: record, train, serve, closed-loop episodes through
//! the real processes; the two evaluators agree; the shipped sim policy runs.

use std::time::{Duration, Instant};

use lmoe_tests::{run_lmoe, server_on, unique_namespace, Proc, TempDir};

fn path(p: &std::path::Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

fn sim_server(ns: &str, checkpoint: &str, logs: &std::path::Path) -> Proc {
    server_on(ns, "sim", &["--checkpoint", checkpoint], logs)
}

fn episodes(report: &std::path::Path) -> Vec<(u64, u64, String, u64, u64)> {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(report).expect("report")).expect("JSON");
    v["episodes"]
        .as_array()
        .expect("episodes")
        .iter()
        .map(|e| {
            let n = |k: &str| e[k].as_u64().expect("a number");
            (n("task"), n("scene"), e["outcome"].as_str().expect("outcome").to_string(), n("ticks"), n("chunks"))
        })
        .collect()
}

/// `--first-frames N` keeps each demonstration's first N frames (the reach alone), and the
/// dataset reads back with exactly those frames.
/// The execution summaries of two reports: `exact` keys equal, the jumps within 1e-3;
/// returns the first.
fn same_execution(a: &std::path::Path, b: &std::path::Path, exact: &[&str]) -> serde_json::Value {
    let exec = |p: &std::path::Path| {
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
        v["execution"].clone()
    };
    let (xa, xb) = (exec(a), exec(b));
    for &k in exact {
        assert_eq!(xa[k], xb[k], "{k}: {xa} against {xb}");
    }
    for k in ["boundary_jump_p50", "within_step_p50"] {
        let (va, vb) = (xa[k].as_f64().unwrap(), xb[k].as_f64().unwrap());
        assert!((va - vb).abs() <= 1e-4 + 1e-3 * va.abs(), "{k}: {va} against {vb}");
    }
    xa
}

#[test]
fn record_can_keep_only_the_first_frames() {
    let tmp = TempDir::new("sim-first");
    let data = tmp.path().join("demos");
    let args = ["sim", "record", "--tasks", "0", "--episodes", "2", "--first-frames", "3", "--out", path(&data)];
    let (ok, out, e) = run_lmoe(&args, &[]);
    assert!(ok, "record: {e}");
    assert!(out.contains("recorded 2 episodes (1 tasks x 2), 6 frames"), "{out}");
    let ds = lmoe_data::read(&data, None).expect("read back");
    assert_eq!(ds.episodes.iter().map(|e| e.frames.len()).collect::<Vec<_>>(), [3, 3]);
    let first = lmoe_sim::record(&[lmoe_sim::Task::all()[0]], 2, 0, None, None).expect("record in process");
    for (got, want) in ds.episodes.iter().zip(&first.episodes) {
        for (g, w) in got.frames.iter().zip(&want.frames) {
            assert_eq!((&g.state, &g.action), (&w.state, &w.action));
        }
    }
}

/// CI's smoke test: two recorded episodes, a few training steps, one episode through
/// `lmoe serve` and `lmoe sim run`.
#[test]
fn record_train_serve_and_run_one_episode() {
    let t0 = Instant::now();
    let tmp = TempDir::new("sim-smoke");
    let data = tmp.path().join("demos");
    let (ok, out, e) =
        run_lmoe(&["sim", "record", "--tasks", "0,3", "--episodes", "1", "--seed", "5", "--out", path(&data)], &[]);
    assert!(ok, "record: {e}");
    assert!(out.contains("recorded 2 episodes"), "{out}");
    let run = tmp.path().join("run");
    let (ok, _, e) = run_lmoe(
        &[
            "train",
            "--data",
            path(&data),
            "--config",
            "sim",
            "--backbone",
            "sim",
            "--out",
            path(&run),
            "--steps",
            "3",
            "--batch",
            "4",
            "--val-fraction",
            "0.5",
        ],
        &[],
    );
    assert!(ok, "train: {e}");
    // A run from before split.json recorded its backbone resumes on the one its config fits.
    let split = run.join("split.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&split).unwrap()).unwrap();
    assert_eq!(v["backbone"], "sim");
    v.as_object_mut().unwrap().remove("backbone");
    std::fs::write(&split, serde_json::to_vec(&v).unwrap()).unwrap();
    let resume = ["train", "--data", path(&data), "--out", path(&run), "--resume", path(&run), "--steps", "4"];
    let (ok, _, e) = run_lmoe(&resume, &[]);
    assert!(ok && e.contains("resuming on --backbone sim"), "resume of an old run: {e}");
    let ckpt = run.join("policy.safetensors");
    let ns = unique_namespace("simsmoke");
    let mut server = sim_server(&ns, path(&ckpt), tmp.path());
    let report = tmp.path().join("run.json");
    let (ok, out, e) = run_lmoe(
        &["sim", "run", "--namespace", &ns, "--tasks", "0", "--episodes", "1", "--json-out", path(&report)],
        &[],
    );
    assert!(ok, "sim run: {e}");
    assert!(out.contains("end to end") && out.contains("Wilson 95%"), "{out}");
    let eps = episodes(&report);
    assert_eq!(eps.len(), 1);
    assert!(eps[0].4 >= 1, "at least one chunk was served");
    assert!(server.stop(Duration::from_secs(10)), "the server stops cleanly");
    println!("smoke test: {:.1} s", t0.elapsed().as_secs_f64());
}

/// `lmoe sim eval` (policy in process) and `lmoe sim run` (through the server) give the
/// same episodes on the same seeds: outcome, length and chunk count.
#[test]
fn the_in_process_and_served_evaluators_agree() {
    let tmp = TempDir::new("sim-agree");
    let ns = unique_namespace("simagree");
    let mut server = sim_server(&ns, "sim", tmp.path());
    let (a, b) = (tmp.path().join("eval.json"), tmp.path().join("run.json"));
    let common = ["--tasks", "all", "--episodes", "2", "--seed", "3"];
    let (ok, _, e) =
        run_lmoe(&[&["sim", "eval", "--checkpoint", "sim", "--json-out", path(&a)][..], &common].concat(), &[]);
    assert!(ok, "sim eval: {e}");
    let (ok, _, e) =
        run_lmoe(&[&["sim", "run", "--namespace", &ns, "--json-out", path(&b)][..], &common].concat(), &[]);
    assert!(ok, "sim run: {e}");
    let (ea, eb) = (episodes(&a), episodes(&b));
    assert_eq!(ea.len(), 12);
    assert_eq!(ea, eb, "the two evaluators disagree");
    assert!(
        ea.iter().map(|e| e.3).collect::<std::collections::HashSet<_>>().len() > 1,
        "episodes differ from one another"
    );
    // With a delay of 2 ticks and real-time chunking, the served run sends every prefix on
    // NS/act_rtc; the server's inpainting is the evaluator's: the same episodes again, the
    // same chunks taken and the same boundary jumps.
    let rtc = ["--tasks", "all", "--episodes", "1", "--seed", "4", "--delay", "2", "--rtc"];
    let (ok, _, e) =
        run_lmoe(&[&["sim", "eval", "--checkpoint", "sim", "--json-out", path(&a)][..], &rtc].concat(), &[]);
    assert!(ok, "sim eval --rtc: {e}");
    let (ok, _, e) = run_lmoe(&[&["sim", "run", "--namespace", &ns, "--json-out", path(&b)][..], &rtc].concat(), &[]);
    assert!(ok, "sim run --rtc: {e}");
    let (ea, eb) = (episodes(&a), episodes(&b));
    assert_eq!(ea.len(), 6);
    assert_eq!(ea, eb, "the two evaluators disagree with real-time chunking");
    let exact = ["mode", "delay_ticks", "chunks_taken", "chunks_late", "starved_ticks", "timing_error_p99"];
    let xa = same_execution(&a, &b, &exact);
    assert!(xa["mode"].as_str().unwrap().contains("real-time chunking"), "{xa}");
    // With the paper's execution horizon s: the evaluator cuts the prefix to horizon - s
    // rows, the served run sends s and the server cuts the same.
    let with_s = [&rtc[..], &["--rtc-execution-horizon", "10"]].concat();
    let (ok, _, e) =
        run_lmoe(&[&["sim", "eval", "--checkpoint", "sim", "--json-out", path(&a)][..], &with_s].concat(), &[]);
    assert!(ok, "sim eval --rtc-execution-horizon: {e}");
    let (ok, _, e) =
        run_lmoe(&[&["sim", "run", "--namespace", &ns, "--json-out", path(&b)][..], &with_s].concat(), &[]);
    assert!(ok, "sim run --rtc-execution-horizon: {e}");
    assert_eq!(episodes(&a), episodes(&b), "with an execution horizon");
    let xs = same_execution(&a, &b, &exact);
    assert!(xs["mode"].as_str().unwrap().contains("execution horizon 10"), "{xs}");
    // With the proprio forecast the served requests carry the arm's state at the chunk's
    // landing, as in process.
    let fc = ["--tasks", "all", "--episodes", "1", "--seed", "4", "--delay", "2", "--forecast"];
    let (ok, _, e) =
        run_lmoe(&[&["sim", "eval", "--checkpoint", "sim", "--json-out", path(&a)][..], &fc].concat(), &[]);
    assert!(ok, "sim eval --forecast: {e}");
    let (ok, _, e) = run_lmoe(&[&["sim", "run", "--namespace", &ns, "--json-out", path(&b)][..], &fc].concat(), &[]);
    assert!(ok, "sim run --forecast: {e}");
    assert_eq!(episodes(&a), episodes(&b), "with the proprio forecast");
    let xf = same_execution(&a, &b, &exact);
    assert!(xf["mode"].as_str().unwrap().contains("forecast proprio"), "{xf}");
    assert!(server.stop(Duration::from_secs(10)));
}

/// RTC's guidance form through the server: `lmoe serve --rtc-guidance 5` answers every
/// `NS/act_rtc` request with it (a differentiable copy of the heads loaded beside them), and
/// `lmoe sim run --rtc` against it gives the in-process `sim eval --rtc --rtc-guidance 5`
/// episodes, chunks and jumps. The client cannot ask for the form: the server decides.
#[test]
fn the_served_guidance_form_is_the_evaluators() {
    let tmp = TempDir::new("sim-guidance");
    let ns = unique_namespace("simguide");
    let mut server = server_on(&ns, "sim", &["--checkpoint", "sim", "--rtc-guidance", "5"], tmp.path());
    let (a, b) = (tmp.path().join("eval.json"), tmp.path().join("run.json"));
    let rtc = ["--tasks", "all", "--episodes", "1", "--seed", "4", "--delay", "2", "--rtc"];
    let eval = [&["sim", "eval", "--checkpoint", "sim", "--json-out", path(&a)][..], &rtc, &["--rtc-guidance", "5"]];
    let (ok, _, e) = run_lmoe(&eval.concat(), &[]);
    assert!(ok, "sim eval --rtc-guidance: {e}");
    let (ok, _, e) = run_lmoe(&[&["sim", "run", "--namespace", &ns, "--json-out", path(&b)][..], &rtc].concat(), &[]);
    assert!(ok, "sim run --rtc: {e}");
    let (ea, eb) = (episodes(&a), episodes(&b));
    assert_eq!(ea.len(), 6);
    assert_eq!(ea, eb, "the served guidance form is not the evaluator's");
    // The mode's label differs: only this process knows the server's form.
    let xa = same_execution(&a, &b, &["delay_ticks", "chunks_taken", "chunks_late", "starved_ticks"]);
    assert!(xa["mode"].as_str().unwrap().contains("guidance beta 5"), "{xa}");
    let (ok, _, e) = run_lmoe(&[&["sim", "run", "--namespace", &ns, "--rtc-guidance", "5"][..], &rtc].concat(), &[]);
    assert!(!ok && e.contains("server's choice"), "{e}");
    // A swap loads the differentiable copy too, and the same episodes follow.
    let file = lmoe_tests::repo_root().join("assets/sim/policy.safetensors");
    let swap = ["swap", "--namespace", &ns, "--checkpoint", path(&file), "--wait", "--timeout", "120s"];
    let (ok, out, e) = run_lmoe(&swap, &[]);
    assert!(ok, "swap under --rtc-guidance: {out} {e}");
    let (ok, _, e) = run_lmoe(&[&["sim", "run", "--namespace", &ns, "--json-out", path(&b)][..], &rtc].concat(), &[]);
    assert!(ok, "sim run --rtc after the swap: {e}");
    assert_eq!(episodes(&b), ea, "after the swap");
    assert!(server.stop(Duration::from_secs(10)));
}

/// The shipped checkpoint is a trained sim policy that the evaluator and the demo run;
/// the demo prints its success with an interval next to the latency table (its success
/// rate is in docs/training.md).
#[test]
fn the_shipped_sim_policy_runs_in_the_evaluator_and_the_demo() {
    let tmp = TempDir::new("sim-shipped");
    let report = tmp.path().join("eval.json");
    let (ok, _, e) = run_lmoe(
        &["sim", "eval", "--checkpoint", "sim", "--episodes", "2", "--seed", "11", "--json-out", path(&report)],
        &[],
    );
    assert!(ok, "sim eval: {e}");
    assert!(!e.contains("another backbone"), "the shipped policy was trained on the sim backbone: {e}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).expect("report")).expect("JSON");
    assert_eq!(v["overall"]["episodes"].as_u64(), Some(12));
    let (ok, out, e) = run_lmoe(
        &["info", "--checkpoint", &lmoe_tests::repo_root().join("assets/sim/policy.safetensors").to_string_lossy()],
        &[],
    );
    assert!(ok, "info: {e}");
    assert!(out.contains("lmoe train step"), "the shipped checkpoint comes from lmoe train: {out}");

    let (ok, out, e) = run_lmoe(&["demo", "--policy", "sim", "--episodes", "1"], &[]);
    assert!(ok, "demo: {e}\n{out}");
    assert!(out.contains("TRAINED") && out.contains("end to end"), "{out}");
    assert!(out.contains("all tasks") && out.contains("Wilson 95%"), "{out}");
}

#[test]
fn bad_simulator_arguments_are_refused_in_one_line() {
    let tmp = TempDir::new("sim-bad");
    let out = tmp.path().join("x");
    for (args, want) in [
        (vec!["sim", "record", "--episodes", "0", "--out", path(&out)], "--episodes must be at least 1"),
        (vec!["sim", "record", "--tasks", "0,9", "--out", path(&out)], "task '9'"),
        (vec!["sim", "record", "--first-frames", "0", "--out", path(&out)], "--first-frames must be at least 1"),
        (vec!["sim", "eval", "--backbone", "tiny", "--checkpoint", "default"], "the simulator's are 3/3"),
        (vec!["sim", "eval", "--checkpoint", "sim", "--backbone", "tiny"], "needs --backbone sim"),
    ] {
        let (ok, _, e) = run_lmoe(&args, &[]);
        assert!(!ok, "{args:?} was accepted");
        assert!(e.contains(want), "{args:?}: {e}");
        assert_eq!(e.trim().lines().count(), 1, "{args:?}: {e}");
    }
}

/// A server killed in the middle of an evaluation ends `lmoe sim run` with one line that
/// says so, within its timeout; nothing hangs.
#[test]
fn a_server_killed_mid_run_ends_the_run_with_a_clear_error() {
    let tmp = TempDir::new("sim-kill");
    let ns = unique_namespace("simkill");
    let server = sim_server(&ns, "sim", tmp.path());
    let mut run =
        Proc::lmoe("simrun", &["sim", "run", "--namespace", &ns, "--episodes", "200", "--timeout", "5s"], tmp.path());
    // Let it get going, then kill the server under it.
    std::thread::sleep(Duration::from_millis(1500));
    assert!(run.child.try_wait().expect("wait").is_none(), "the run ended before the kill");
    server.signal(libc::SIGKILL);
    let status = run.wait_timeout(Duration::from_secs(30)).expect("sim run returns after the server dies");
    assert!(!status.success());
    let err = std::fs::read_to_string(tmp.path().join("simrun.err")).expect("stderr");
    let last = err.trim().lines().last().unwrap_or_default();
    assert!(last.starts_with("lmoe: error:"), "{err}");
    assert!(last.contains("server") || last.contains("timed out"), "{last}");
}

/// `lmoe sim sensitivity` measures whether a policy's first chunk follows the task's block,
/// beside the expert's, whose reach follows it (the shipped policy's does not: docs/training.md).
#[test]
fn sensitivity_reports_the_policy_beside_the_expert() {
    let (ok, out, e) = run_lmoe(&["sim", "sensitivity", "--checkpoint", "sim", "--scenes", "6", "--json"], &[]);
    assert!(ok, "sensitivity: {e}");
    let rows: Vec<serde_json::Value> = serde_json::from_str(out.trim()).expect("JSON");
    assert_eq!(rows.len(), 6);
    for r in &rows {
        assert!(r["expert_r"].as_f64().expect("expert r") > 0.8, "{r}");
        assert!(r["expert_std"].as_f64().expect("expert sd") > 0.05, "{r}");
        assert!(r["policy_std"].as_f64().is_some_and(|v| v.is_finite() && v >= 0.0), "{r}");
        assert!(r["policy_r"].is_null() || r["policy_r"].as_f64().is_some_and(|v| v.abs() <= 1.0), "{r}");
    }
}
