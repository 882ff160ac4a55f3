//! The Python package (`client/python`): installed by pip (from a copy of its source, so
//! the tree stays clean) into a scratch directory, then its own tests
//! (`client/python/tests/test_lmoe.py`) run against the Rust server of this build: act,
//! camera publish, status, swap, bad input, real-time chunking, the LeRobot-style adapter, a
//! killed server, the README example.
//!
//! Needs Python with `iceoryx2`, `numpy` and `setuptools` (the build backend, used without
//! build isolation so no network is needed); skips without them unless LMOE_REQUIRE_PYTHON
//! is set (as `.ci/run` does), where it fails instead.

use std::path::Path;
use std::process::Command;

use lmoe_tests::{fixture, lmoe_bin, python_with, repo_root, PythonNeed, TempDir};

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let name = e.file_name();
        if name == "__pycache__" || name.to_string_lossy().ends_with(".egg-info") || name == "build" {
            continue;
        }
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(&name));
        } else {
            std::fs::copy(e.path(), to.join(&name)).unwrap();
        }
    }
}

#[test]
fn the_pip_installed_package_passes_its_tests_against_the_rust_server() {
    let Some(py) = python_with(&PythonNeed::of(&["iceoryx2", "numpy", "setuptools"])) else { return };
    let tmp = TempDir::new("python-package");
    let src = tmp.path().join("src");
    copy_dir(&repo_root().join("client/python"), &src);
    let site = tmp.path().join("site");
    let out = Command::new(&py)
        .args(["-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--target"])
        .arg(&site)
        .arg(&src)
        .output()
        .expect("run pip");
    assert!(out.status.success(), "pip install ./client/python failed:\n{}", String::from_utf8_lossy(&out.stderr));

    let png = fixture("tiny").join("frame.png");
    let raw = tmp.path().join("frame.rgb");
    std::fs::write(&raw, image::open(&png).unwrap().to_rgb8().as_raw()).unwrap();
    let out = Command::new(&py)
        .args(["-m", "unittest", "-v", "test_lmoe"])
        .current_dir(repo_root().join("client/python/tests"))
        .env("PYTHONPATH", &site)
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .env("LMOE_BIN", lmoe_bin())
        .env("LMOE_FRAME_PNG", &png)
        .env("LMOE_FRAME_RAW", &raw)
        .env("LMOE_PACKAGE_DIR", site.join("lmoe"))
        .output()
        .expect("run the Python tests");
    let report = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the Python package's tests failed:\n{report}");
    // Nothing may skip: every test named here ran and passed (`unittest -v` prints one
    // "NAME (module.Class.NAME) ... ok" line per test).
    assert!(!report.contains("skipped"), "a Python test skipped:\n{report}");
    for name in [
        "test_is_the_one_imported",
        "test_camera_publish_then_act_equals_infer",
        "test_status_reports_the_live_checkpoint_and_counters",
        "test_bad_input_is_refused_clearly",
        "test_a_request_names_its_camera_and_the_chunk_every_streams_sequence",
        "test_an_rtc_request_holds_its_delayed_rows",
        "test_bad_rtc_input_is_refused_clearly",
        "test_swap_waits_for_the_load_and_the_next_chunk_uses_it",
        "test_a_bad_swap_raises_and_keeps_the_live_checkpoint",
        "test_requests_and_swaps_name_their_head_set_and_deadlines_are_reported",
        "test_a_server_of_another_protocol_version_is_named_as_such",
        "test_starts_at_the_row_of_the_ticks_consumed",
        "test_an_early_chunk_replaces_the_queue_at_row_d",
        "test_a_chunk_after_its_last_row_is_dropped",
        "test_needs_an_instruction",
        "test_rows_skip_the_ticks_that_passed",
        "test_rtc_holds_the_rows_that_ran_while_the_chunk_was_computed",
        "test_timeout_or_gone_then_the_same_client_reconnects",
        "test_the_readme_example_runs_verbatim",
    ] {
        let line = report.lines().find(|l| l.starts_with(name)).unwrap_or_else(|| panic!("{name} missing:\n{report}"));
        assert!(line.ends_with("... ok"), "{line}");
    }
}
