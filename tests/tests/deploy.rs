//! `deploy/`: the systemd units pass `systemd-analyze verify` with no warning (skipped, said
//! in the output, where systemd-analyze is not installed), run the `lmoe` of this build and
//! keep /tmp shared; and each example config file is accepted by its command.

use std::process::Command;

use lmoe_tests::{lmoe_bin, repo_root, run_lmoe, TempDir};

const UNITS: [&str; 3] = ["lmoe-server.service", "lmoe-camera.service", "lmoe-robot.service"];

#[test]
fn the_example_configs_are_accepted_by_their_commands() {
    for cmd in ["serve", "camera", "robot"] {
        let file = repo_root().join("deploy").join(format!("{cmd}.toml"));
        // Keys are checked before clap sees the line; --help then exits 0 without starting.
        let (ok, out, e) = run_lmoe(&[cmd, "--config", file.to_str().unwrap(), "--help"], &[]);
        assert!(ok && out.contains("--config <FILE>"), "{cmd}: {e}");
    }
}

#[test]
fn the_systemd_units_verify_and_share_tmp() {
    let tmp = TempDir::new("deploy");
    let mut paths = Vec::new();
    for u in UNITS {
        let text = std::fs::read_to_string(repo_root().join("deploy").join(u)).expect("unit file");
        assert!(text.contains("PrivateTmp=no"), "{u}: iceoryx2 needs the shared /tmp");
        assert!(text.contains("User=lmoe") && text.contains("KillSignal=SIGTERM"), "{u}");
        let cmd = u.trim_start_matches("lmoe-").trim_end_matches(".service").replace("server", "serve");
        assert!(text.contains(&format!("/usr/local/bin/lmoe {cmd} --config /etc/lmoe/{cmd}.toml")), "{u}");
        // verify checks that ExecStart's binary exists: point it at this build's.
        let p = tmp.path().join(u);
        std::fs::write(&p, text.replace("/usr/local/bin/lmoe", lmoe_bin().to_str().unwrap())).unwrap();
        paths.push(p);
    }
    let out = match Command::new("systemd-analyze").arg("verify").arg("--man=no").args(&paths).output() {
        Ok(o) => o,
        Err(e) => {
            eprintln!("SKIPPED: systemd-analyze is not available here ({e}); the units were not verified");
            return;
        }
    };
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    // verify exits 0 on an unknown key, so any line it prints fails the test.
    assert!(out.status.success() && said.trim().is_empty(), "systemd-analyze verify:\n{said}");
}
