//! The `lmoe` command line: generators, one-shot inference against the golden, the
//! Hugging Face cache lookup, parameter counts and one-line errors.

use std::collections::HashMap;
use std::path::Path;

use lmoe_tests::{assert_close, backbone_dir, fixture, run_lmoe, write_f32, Golden, TempDir};

const INSTR: &str = "pick up the red cup and put it on the plate";
const PROPRIO: &str = "--proprio=0.1,-0.2,0.3,-0.4,0.0,-1.0,0.05";

fn json_of(stdout: &str) -> serde_json::Value {
    let lines: Vec<&str> = stdout.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "--json prints exactly one JSON object, got:\n{stdout}");
    serde_json::from_str(lines[0]).expect("valid JSON")
}

fn actions(v: &serde_json::Value) -> Vec<f32> {
    v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32))
        .collect()
}

fn golden_noise(tmp: &TempDir, g: &Golden) -> String {
    let p = tmp.path().join("noise.safetensors");
    write_f32(&p, &[("noise", g.shape("noise").to_vec(), g.get("noise").to_vec())], HashMap::new());
    p.to_str().unwrap().to_string()
}

/// `lmoe infer --json` on the tiny fixture's checkpoint and frame, with `backbone`, a noise
/// seed and `extra` arguments.
fn infer_tiny_fixture(backbone: &str, seed: &str, extra: &[&str], env: &[(&str, &str)]) -> (bool, String, String) {
    let ckpt = fixture("tiny").join("policy.safetensors");
    let img = fixture("tiny").join("frame.png");
    let mut args = vec![
        "infer",
        "--backbone",
        backbone,
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--instruction",
        INSTR,
        PROPRIO,
        "--noise-seed",
        seed,
        "--json",
    ];
    args.extend_from_slice(extra);
    run_lmoe(&args, env)
}

#[test]
fn infer_json_matches_the_golden_from_image_and_from_pixels() {
    let tmp = TempDir::new("cli-infer");
    let g = Golden::load(&fixture("tiny").join("golden.safetensors"));
    let bb = backbone_dir("tiny", tmp.path());
    let noise = golden_noise(&tmp, &g);
    let ckpt = fixture("tiny").join("policy.safetensors");
    let img = fixture("tiny").join("frame.png");
    let base = [
        "infer",
        "--backbone",
        bb.to_str().unwrap(),
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--instruction",
        INSTR,
        PROPRIO,
    ];
    let mut args: Vec<&str> = base.to_vec();
    args.extend(["--image", img.to_str().unwrap(), "--noise", &noise, "--json"]);
    let (ok, out, err) = run_lmoe(&args, &[]);
    assert!(ok, "{err}");
    let v = json_of(&out);
    let a = v["actions"].as_array().unwrap();
    assert_eq!((a.len(), a[0].as_array().unwrap().len()), (8, 7), "L rows of Da values");
    assert_close("infer --image actions", &actions(&v), g.get("actions"), 1e-4);
    let steps = v["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 10);
    for (j, s) in steps.iter().enumerate() {
        assert_eq!(s["timestep"].as_u64().unwrap() as f32, g.scalar(&format!("step.{j}.timestep")));
        assert_eq!(s["expert"].as_u64().unwrap() as f32, g.scalar(&format!("step.{j}.expert")));
        assert_eq!(s["gate"].as_array().unwrap().len(), 3);
    }
    for k in ["preprocess", "vision", "text", "lcvr", "denoise", "total"] {
        assert!(v["timings_ms"][k].as_f64().is_some(), "timings_ms.{k}");
    }

    let px = tmp.path().join("pixels.safetensors");
    write_f32(
        &px,
        &[("pixel_values", g.shape("pixel_values").to_vec(), g.get("pixel_values").to_vec())],
        HashMap::new(),
    );
    let mut args: Vec<&str> = base.to_vec();
    args.extend(["--pixels", px.to_str().unwrap(), "--noise", &noise, "--json"]);
    let (ok, out, err) = run_lmoe(&args, &[]);
    assert!(ok, "{err}");
    assert_close("infer --pixels actions", &actions(&json_of(&out)), g.get("actions"), 1e-4);
}

#[test]
fn noise_seed_is_deterministic_and_matters() {
    let run = |seed: &str| {
        let (ok, out, err) = run_lmoe(
            &[
                "infer",
                "--backbone",
                "tiny",
                "--image",
                fixture("tiny").join("frame.png").to_str().unwrap(),
                "--instruction",
                INSTR,
                PROPRIO,
                "--noise-seed",
                seed,
                "--json",
            ],
            &[],
        );
        assert!(ok, "{err}");
        let v = json_of(&out);
        assert!(v["backbone"].as_str().unwrap().contains("SYNTHETIC"), "the embedded model says it is synthetic");
        actions(&v)
    };
    let (a, b, c) = (run("5"), run("5"), run("6"));
    assert_eq!(a, b);
    assert_ne!(a, c);
}

fn write_hf_cache(root: &Path, src: &Path) {
    let repo = root.join("models--openai--clip-vit-base-patch16");
    let snap = repo.join("snapshots").join("0123abcd");
    std::fs::create_dir_all(&snap).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs").join("main"), "0123abcd\n").unwrap();
    for f in ["model.safetensors", "config.json", "tokenizer.json"] {
        std::fs::copy(src.join(f), snap.join(f)).unwrap();
    }
}

#[test]
fn backbone_found_offline_in_the_hugging_face_cache_by_repo_id() {
    let tmp = TempDir::new("cli-hfcache");
    let bb = backbone_dir("tiny", tmp.path());
    let cache = tmp.path().join("hub");
    write_hf_cache(&cache, &bb);
    let repo = "openai/clip-vit-base-patch16";
    let (ok, out_cache, err) = infer_tiny_fixture(repo, "2", &[], &[("HF_HUB_CACHE", cache.to_str().unwrap())]);
    assert!(ok, "{err}");
    let (ok, out_dir, err) = infer_tiny_fixture(bb.to_str().unwrap(), "2", &[], &[]);
    assert!(ok, "{err}");
    assert_eq!(actions(&json_of(&out_cache)), actions(&json_of(&out_dir)));
    // HF_HOME/hub is the fallback; an uncached repo id is a clear error.
    let home = tmp.path().join("hfhome");
    write_hf_cache(&home.join("hub"), &bb);
    let (ok, _, err) = infer_tiny_fixture(repo, "2", &[], &[("HF_HOME", home.to_str().unwrap())]);
    assert!(ok, "{err}");
    let (ok, _, err) =
        infer_tiny_fixture(repo, "2", &[], &[("HF_HUB_CACHE", tmp.path().join("empty").to_str().unwrap())]);
    assert!(!ok && err.contains("not in the Hugging Face cache"), "{err}");
}

#[test]
fn generators_are_seeded_and_their_output_loads() {
    let tmp = TempDir::new("cli-gen");
    let d = |n: &str| tmp.path().join(n).to_str().unwrap().to_string();
    for (out, seed) in [("bb1", "3"), ("bb2", "3"), ("bb3", "4")] {
        let (ok, stdout, err) = run_lmoe(&["make-backbone", "--size", "tiny", "--seed", seed, "--out", &d(out)], &[]);
        assert!(ok && stdout.contains("SYNTHETIC"), "{err}");
    }
    let t = |dir: &str| Golden::load(&Path::new(&d(dir)).join("model.safetensors"));
    let (b1, b2, b3) = (t("bb1"), t("bb2"), t("bb3"));
    assert_eq!(
        b1.tensors.len(),
        2 + lmoe_model::clip::ClipConfig::tiny().spec().expect("the tiny spec").len(),
        "HF layout with position_ids"
    );
    assert_eq!(b1.tensors, b2.tensors, "same seed, same tensors");
    assert_ne!(b1.get("vision_model.embeddings.class_embedding"), b3.get("vision_model.embeddings.class_embedding"));
    let cfg = tmp.path().join("cfg.json");
    std::fs::write(&cfg, lmoe_model::PolicyConfig::tiny().to_json()).unwrap();
    for (out, config, seed) in [
        ("c1.safetensors", "tiny", "9"),
        ("c2.safetensors", cfg.to_str().unwrap(), "9"),
        ("c3.safetensors", "tiny", "8"),
    ] {
        let (ok, _, err) = run_lmoe(&["make-checkpoint", "--config", config, "--seed", seed, "--out", &d(out)], &[]);
        assert!(ok, "{err}");
    }
    let hash = |ckpt: &str| {
        let (ok, out, err) = run_lmoe(
            &[
                "infer",
                "--backbone",
                &d("bb1"),
                "--checkpoint",
                &d(ckpt),
                "--image",
                fixture("tiny").join("frame.png").to_str().unwrap(),
                "--instruction",
                "open the drawer",
                PROPRIO,
                "--json",
            ],
            &[],
        );
        assert!(ok, "{err}");
        json_of(&out)["content_hash"].as_str().unwrap().to_string()
    };
    assert_eq!(hash("c1.safetensors"), hash("c2.safetensors"), "same config and seed, same tensors");
    assert_ne!(hash("c1.safetensors"), hash("c3.safetensors"));
}

#[test]
fn info_prints_model_md_counts() {
    let (ok, out, err) = run_lmoe(&["info"], &[]);
    assert!(ok, "{err}");
    assert!(out.contains("trainable parameters: 58,471,980"), "{out}");
    assert!(out.contains("frozen parameters:    149,620,737"), "{out}");
    assert!(out.contains("total parameters:     208,092,717"), "{out}");
    let (ok, out, _) =
        run_lmoe(&["info", "--checkpoint", fixture("alt").join("policy.safetensors").to_str().unwrap()], &[]);
    assert!(ok && out.contains("trainable parameters:"), "{out}");
}

#[test]
fn bad_inputs_fail_in_one_line() {
    let tmp = TempDir::new("cli-bad");
    let garbage = tmp.path().join("bad.safetensors");
    std::fs::write(&garbage, b"garbage").unwrap();
    let img = fixture("tiny").join("frame.png");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![
                "infer",
                "--backbone",
                "tiny",
                "--checkpoint",
                garbage.to_str().unwrap(),
                "--image",
                img.to_str().unwrap(),
                "--instruction",
                INSTR,
                PROPRIO,
            ],
            "not a valid safetensors file",
        ),
        (
            vec!["infer", "--backbone", "tiny", "--image", img.to_str().unwrap(), "--instruction", "  ", PROPRIO],
            "empty",
        ),
        (
            vec![
                "infer",
                "--backbone",
                "tiny",
                "--image",
                img.to_str().unwrap(),
                "--instruction",
                INSTR,
                "--proprio=1,2",
            ],
            "2 values, the policy needs 7",
        ),
        (
            vec![
                "infer",
                "--backbone",
                "tiny",
                "--image",
                img.to_str().unwrap(),
                "--instruction",
                INSTR,
                "--proprio=1,2,3,4,5,6,NaN",
            ],
            "is NaN",
        ),
        (
            vec![
                "infer",
                "--backbone",
                "tiny",
                "--image",
                img.to_str().unwrap(),
                "--instruction",
                INSTR,
                PROPRIO,
                "--device",
                "cuda",
            ],
            "cuda",
        ),
        (
            vec![
                "infer",
                "--backbone",
                "/nonexistent/dir",
                "--image",
                img.to_str().unwrap(),
                "--instruction",
                INSTR,
                PROPRIO,
            ],
            "no such backbone directory",
        ),
        (
            vec!["infer", "--backbone", "tiny", "--image", "/nonexistent.png", "--instruction", INSTR, PROPRIO],
            "reading image",
        ),
    ];
    let long = vec!["cup"; 100].join(" ");
    let mut cases = cases;
    cases.push((
        vec!["infer", "--backbone", "tiny", "--image", img.to_str().unwrap(), "--instruction", &long, PROPRIO],
        "the limit is 77",
    ));
    for (args, want) in cases {
        let (ok, _, err) = run_lmoe(&args, &[]);
        assert!(!ok, "{args:?} succeeded");
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "one line for {args:?}: {err}");
        assert!(lines[0].starts_with("lmoe: error:") && lines[0].contains(want), "{args:?}: {err}");
    }
}

#[test]
fn backbone_precision_bf16_is_opt_in_and_close_to_f32() {
    let tmp = TempDir::new("cli-bf16");
    let bb = backbone_dir("tiny", tmp.path());
    let bb = bb.to_str().unwrap();
    let (ok, out, err) = infer_tiny_fixture(bb, "5", &[], &[]);
    assert!(ok, "{err}");
    let f32_actions = actions(&json_of(&out));
    let (ok, out, err) = infer_tiny_fixture(bb, "5", &["--backbone-precision", "bf16"], &[]);
    // Every CPU runs it (on AMX, AVX512-BF16 or the widened fallback).
    assert!(ok, "{err}");
    let best = actions(&json_of(&out));
    let d = lmoe_tests::max_abs_diff(&f32_actions, &best);
    assert!(d > 0.0 && d < 0.05, "bf16 backbone actions differ from f32 by {d}");
    // The widened fallback, forced on whatever CPU this is: the same products in another
    // order, so close to the best kernel's actions and as close to f32's.
    let bf16 = ["--backbone-precision", "bf16"];
    let (ok, out, err) = infer_tiny_fixture(bb, "5", &bf16, &[("LMOE_BF16_KERNEL", "widened")]);
    assert!(ok, "{err}");
    let widened = actions(&json_of(&out));
    let d = lmoe_tests::max_abs_diff(&f32_actions, &widened);
    assert!(d > 0.0 && d < 0.05, "widened bf16 actions differ from f32 by {d}");
    assert!(lmoe_tests::max_abs_diff(&best, &widened) < 1e-3, "the kernels disagree beyond rounding");
    let (ok, _, err) = infer_tiny_fixture(bb, "5", &bf16, &[("LMOE_BF16_KERNEL", "fp8")]);
    assert!(!ok && err.lines().count() == 1 && err.contains("LMOE_BF16_KERNEL=fp8: not a bf16 kernel"), "{err}");
    let (ok, _, err) = infer_tiny_fixture(bb, "5", &["--backbone-precision", "fp8"], &[]);
    assert!(!ok && err.contains("expected f32, bf16 or int8"), "{err}");
}

#[test]
fn backbone_precision_int8_is_opt_in_close_to_f32_and_the_same_on_every_kernel() {
    let tmp = TempDir::new("cli-int8");
    let bb = backbone_dir("tiny", tmp.path());
    let bb = bb.to_str().unwrap();
    let (ok, out, err) = infer_tiny_fixture(bb, "5", &[], &[]);
    assert!(ok, "{err}");
    let f32_actions = actions(&json_of(&out));
    let int8 = ["--backbone-precision", "int8"];
    let (ok, out, err) = infer_tiny_fixture(bb, "5", &int8, &[]);
    assert!(ok, "{err}");
    let best = actions(&json_of(&out));
    let d = lmoe_tests::max_abs_diff(&f32_actions, &best);
    assert!(d < 0.05, "int8 backbone actions differ from f32 by {d}");
    // Each fallback, forced: integer sums are exact, so the actions are the best kernel's.
    for kernel in ["avx2", "scalar"] {
        if kernel == "avx2" && !lmoe_model::kernels::int8::Int8Kernel::Avx2.available() {
            continue;
        }
        let (ok, out, err) = infer_tiny_fixture(bb, "5", &int8, &[("LMOE_INT8_KERNEL", kernel)]);
        assert!(ok, "{kernel}: {err}");
        assert_eq!(actions(&json_of(&out)), best, "the {kernel} kernel's actions are not the best kernel's");
    }
    let (ok, _, err) = infer_tiny_fixture(bb, "5", &int8, &[("LMOE_INT8_KERNEL", "int4")]);
    assert!(!ok && err.lines().count() == 1 && err.contains("LMOE_INT8_KERNEL=int4: not an int8 kernel"), "{err}");
}

/// `--heads-precision`: opt-in, labelled in infer's output, close to f32 heads on the tiny
/// fixture (the trained sim policy's closed loop is `lmoe sim eval --heads-precision`), int8
/// the same on every kernel, bf16's widened fallback close to the best kernel, and refused
/// with `--rtc-guidance` in one line.
#[test]
fn heads_precision_is_opt_in_labelled_close_to_f32_and_refused_with_guidance() {
    let tmp = TempDir::new("cli-heads-precision");
    let bb = backbone_dir("tiny", tmp.path());
    let bb = bb.to_str().unwrap();
    let (ok, out, err) = infer_tiny_fixture(bb, "5", &[], &[]);
    assert!(ok, "{err}");
    let f32_out = json_of(&out);
    assert_eq!(
        (f32_out["backbone_precision"].as_str(), f32_out["heads_precision"].as_str()),
        (Some("f32"), Some("f32"))
    );
    let f32_actions = actions(&f32_out);
    let mut best = std::collections::HashMap::new();
    for (p, bound) in [("bf16", 0.01), ("int8", 0.05)] {
        let (ok, out, err) = infer_tiny_fixture(bb, "5", &["--heads-precision", p], &[]);
        assert!(ok, "{p}: {err}");
        let v = json_of(&out);
        assert_eq!((v["backbone_precision"].as_str(), v["heads_precision"].as_str()), (Some("f32"), Some(p)));
        let a = actions(&v);
        let d = lmoe_tests::max_abs_diff(&f32_actions, &a);
        assert!(d > 0.0 && d < bound, "{p} heads' actions differ from f32 heads' by {d}");
        best.insert(p, a);
    }
    for kernel in ["avx2", "scalar"] {
        if kernel == "avx2" && !lmoe_model::kernels::int8::Int8Kernel::Avx2.available() {
            continue;
        }
        let (ok, out, err) =
            infer_tiny_fixture(bb, "5", &["--heads-precision", "int8"], &[("LMOE_INT8_KERNEL", kernel)]);
        assert!(ok, "{kernel}: {err}");
        assert_eq!(actions(&json_of(&out)), best["int8"], "int8 heads on the {kernel} kernel");
    }
    let (ok, out, err) =
        infer_tiny_fixture(bb, "5", &["--heads-precision", "bf16"], &[("LMOE_BF16_KERNEL", "widened")]);
    assert!(ok, "{err}");
    assert!(lmoe_tests::max_abs_diff(&best["bf16"], &actions(&json_of(&out))) < 1e-3, "bf16 kernels disagree");
    let (ok, _, err) = infer_tiny_fixture(bb, "5", &["--heads-precision", "fp4"], &[]);
    assert!(!ok && err.contains("expected f32, bf16 or int8"), "{err}");
    let ns = lmoe_tests::unique_namespace("heads-guided");
    let args = ["serve", "--namespace", &ns, "--backbone", "tiny", "--rtc-guidance", "1", "--heads-precision", "int8"];
    let (ok, _, err) = run_lmoe(&args, &[]);
    assert!(!ok, "{err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert!(lines.len() == 1 && lines[0].contains("--heads-precision int8 with --rtc-guidance"), "{err}");
}

#[test]
fn a_bad_wait_mode_or_cpu_is_refused_in_one_line() {
    let (ok, _, err) = run_lmoe(&["serve", "--backbone", "tiny", "--wait", "busy"], &[]);
    assert!(!ok && err.contains("wait mode 'busy'"), "{err}");
    let (ok, _, err) = run_lmoe(&["robot", "--wait", "hybrid:0us"], &[]);
    assert!(!ok && err.contains("wait mode 'hybrid:0us'"), "{err}");
    let ns = lmoe_tests::unique_namespace("pin");
    let (ok, _, err) = run_lmoe(&["robot", "--namespace", &ns, "--pin-cpu", "100000", "--requests", "1"], &[]);
    assert!(!ok && err.contains("--pin-cpu 100000"), "{err}");
    assert_eq!(err.trim().lines().filter(|l| l.contains("error")).count(), 1, "one line: {err}");
}

#[test]
fn bad_camera_names_are_refused_in_one_line_before_anything_starts() {
    for (args, want) in [
        (&["serve", "--backbone", "tiny", "--cameras", "wrist,a/b"][..], "'a/b' may only use"),
        (&["serve", "--backbone", "tiny", "--cameras", "wrist,wrist"][..], "'wrist' is named twice"),
        (&["serve", "--backbone", "tiny", "--cameras", "a,b,c,d"][..], "over 4"),
        (&["camera", "--camera", "x y", "--frames", "1"][..], "'x y' may only use"),
        (&["robot", "--camera", "../act", "--requests", "1"][..], "'../act' may only use"),
    ] {
        let ns = lmoe_tests::unique_namespace("cam-names");
        let args: Vec<&str> = [args, &["--namespace", &ns]].concat();
        let (ok, _, err) = run_lmoe(&args, &[]);
        assert!(!ok && err.contains(want), "{args:?}: {err}");
        assert_eq!(err.trim().lines().filter(|l| l.contains("error")).count(), 1, "one line: {err}");
    }
}

#[test]
fn a_printing_command_whose_reader_has_gone_ends_quietly() {
    use std::os::unix::process::ExitStatusExt;
    use std::process::{Command, Stdio};
    // `lmoe info | head -0`: the pipe's reader is closed before lmoe starts, so its first
    // line meets a pipe nobody reads.
    let mut fds = [0; 2];
    // SAFETY: a two-element array for pipe(2) to fill.
    assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
    // SAFETY: both descriptors were just created and are owned here alone.
    let (reader, writer) = unsafe {
        use std::os::fd::FromRawFd;
        (std::os::fd::OwnedFd::from_raw_fd(fds[0]), std::os::fd::OwnedFd::from_raw_fd(fds[1]))
    };
    drop(reader);
    let exe = lmoe_tests::lmoe_bin();
    let child = Command::new(exe).arg("info").stdout(Stdio::from(writer)).stderr(Stdio::piped()).spawn().expect("runs");
    let out = child.wait_with_output().expect("waits");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "a closed pipe made lmoe panic: {err}");
    assert_eq!(out.status.signal(), Some(libc::SIGPIPE), "ended by SIGPIPE, as Unix tools are: {err}");
}
