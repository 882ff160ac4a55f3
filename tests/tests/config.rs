//! `--config FILE` for serve, camera and robot: the same run from a TOML file and from flags
//! gives the same chunks, a flag on the command line wins over the file, and a bad file is
//! refused by name before anything starts. And `status --check`, the services' health check.

use std::path::Path;
use std::time::Duration;

use lmoe_tests::{
    actions_diff, camera_on, fixture, infer_tiny, proprio_text, read_jsonl, run_lmoe, unique_namespace,
    wait_for_server, Proc, TempDir,
};

const INSTR: &str = "pick up the red block and place it in the bowl";

fn robot(name: &str, args: &[&str], ledger: &Path, logs: &Path) -> Vec<serde_json::Value> {
    let mut all = vec!["robot"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--ledger", ledger.to_str().unwrap()]);
    let mut p = Proc::lmoe(name, &all, logs);
    let st = p.wait_timeout(Duration::from_secs(120)).expect("robot finished");
    let err = std::fs::read_to_string(logs.join(format!("{name}.err"))).unwrap_or_default();
    assert!(st.success(), "{name} failed: {err}");
    assert!(args[0] != "--config" || err.contains("settings from the config file"), "{err}");
    read_jsonl(ledger)
}

#[test]
fn a_run_from_a_toml_file_equals_the_run_from_flags() {
    let tmp = TempDir::new("config");
    let logs = tmp.path();
    let ns = unique_namespace("config");
    // The file names another namespace; the command line's wins.
    let serve = tmp.path().join("serve.toml");
    std::fs::write(&serve, format!("namespace = \"{ns}-not-this\"\nbackbone = \"tiny\"\ncheckpoint = \"default\"\n"))
        .unwrap();
    let _server = Proc::lmoe("server", &["serve", "--config", serve.to_str().unwrap(), "--namespace", &ns], logs);
    wait_for_server(&ns, Duration::from_secs(60));
    // `status --check`: one line and status 0 where it serves, 1 in the file's namespace.
    let (ok, out, e) = run_lmoe(&["status", "--check", "--namespace", &ns], &[]);
    assert!(ok && out.starts_with(&format!("serving in namespace '{ns}': checkpoint version 1")), "{out}{e}");
    let other = format!("{ns}-not-this");
    let (ok, _, e) = run_lmoe(&["status", "--check", "--namespace", &other, "--timeout", "300ms"], &[]);
    assert!(!ok && e.contains(&format!("not serving in namespace '{other}'")) && e.trim().lines().count() == 1, "{e}");
    let frame = fixture("tiny").join("frame.png");
    let _camera = camera_on(&ns, &frame, "60", logs);

    let flags = ["--namespace", &ns, "--requests", "4", "--noise-seed", "100", "--instruction", INSTR];
    let a = robot("robot-flags", &flags, &tmp.path().join("a.jsonl"), logs);
    let file = tmp.path().join("robot.toml");
    std::fs::write(
        &file,
        format!("namespace = \"{ns}\"\nrequests = 4\nnoise_seed = 100\ninstruction = \"{INSTR}\"\njson = false\n"),
    )
    .unwrap();
    let b = robot("robot-file", &["--config", file.to_str().unwrap()], &tmp.path().join("b.jsonl"), logs);
    // The arm's proprio moves with the clock, so each run's chunks are checked against
    // `lmoe infer` on the camera's image, the row's proprio and the instruction and noise
    // seed (100 + i) that both runs were given.
    assert_eq!((a.len(), b.len()), (4, 4));
    for rows in [&a, &b] {
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(r["status"], "ok", "{r}");
            let j = infer_tiny(None, &frame, INSTR, &proprio_text(&r["proprio"]), 100 + i as u64);
            assert!(actions_diff(&r["actions"], &j["actions"]) < 1e-5, "request {i}: {r}");
        }
    }
}

#[test]
fn a_bad_config_file_is_refused_by_name_before_anything_starts() {
    let tmp = TempDir::new("config-bad");
    for (i, (text, want)) in [
        ("nmespace = \"x\"\n", "unknown key 'nmespace' for `lmoe camera` (its keys: namespace, source, fps"),
        ("fps = [1, [2]]\n", "'fps': expected a string, number or boolean, not array"),
        ("fps = 30\nfps = 31\n", "not TOML"),
        ("tick = \"1ms\"\n", "unknown key 'tick' for `lmoe camera`"),
    ]
    .into_iter()
    .enumerate()
    {
        let f = tmp.path().join(format!("{i}.toml"));
        std::fs::write(&f, text).unwrap();
        let (ok, _, e) = run_lmoe(&["camera", "--config", f.to_str().unwrap(), "--frames", "1"], &[]);
        assert!(!ok, "{text} was accepted");
        assert!(e.contains(want), "{text}: {e}");
        assert_eq!(e.trim().lines().count(), 1, "{text}: {e}");
    }
    let (ok, _, e) = run_lmoe(&["serve", "--config", "/nonexistent/lmoe.toml"], &[]);
    assert!(!ok && e.contains("--config /nonexistent/lmoe.toml") && e.trim().lines().count() == 1, "{e}");
    // A value of the wrong kind for the flag is clap's error, naming the flag.
    let f = tmp.path().join("kind.toml");
    std::fs::write(&f, "fps = \"fast\"\n").unwrap();
    let (ok, _, e) = run_lmoe(&["camera", "--config", f.to_str().unwrap(), "--frames", "1"], &[]);
    assert!(!ok && e.contains("'fast'") && e.contains("--fps"), "{e}");
}
