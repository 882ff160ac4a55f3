//! `lmoe train` end to end on a dataset written by the project's own LeRobotDataset v3
//! writer: checkpoints, log and curves come out, `lmoe infer` serves the result, `--resume`
//! after `--stop-after` equals an uninterrupted run bit for bit, bad data is refused in one
//! line, and a freshly trained checkpoint swaps into a server under load with no failed
//! request.

use std::path::Path;
use std::time::Duration;

use lmoe_client::{ControlClient, Peer};
use lmoe_data::{Dataset, Episode, Frame, FrameImage};
use lmoe_model::rng::SeededRng;
use lmoe_schema::Status;
use lmoe_tests::{
    actions_diff, camera_on, infer_tiny, proprio_text, read_jsonl, robot_with_ledger, run_lmoe, tiny_server,
    unique_namespace, TempDir,
};

fn png(w: u32, h: u32, seed: u64) -> Vec<u8> {
    let mut rng = SeededRng::new(seed);
    let (cx, cy) = ((rng.uniform() * w as f64) as u32, (rng.uniform() * h as f64) as u32);
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        let near = x.abs_diff(cx) < 12 && y.abs_diff(cy) < 12;
        if near {
            image::Rgb([220, 40, 40])
        } else {
            image::Rgb([(x / 2) as u8, (y / 2) as u8, 90])
        }
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// Three episodes of six frames on two tasks, tiny config dimensions (7 and 7).
fn dataset(state_dim: usize) -> Dataset {
    let tasks = ["push the red block to the left", "push the red block to the right"];
    let episodes = (0..3)
        .map(|e| Episode {
            index: e,
            task: tasks[e % 2].to_string(),
            frames: (0..6)
                .map(|t| {
                    let dir = if e % 2 == 0 { -1.0 } else { 1.0 };
                    Frame {
                        state: (0..state_dim).map(|d| 0.1 * d as f32 + dir * 0.05 * t as f32).collect(),
                        action: (0..7).map(|d| dir * (0.2 + 0.01 * d as f32) + 0.02 * t as f32).collect(),
                        image: FrameImage::Png(png(128, 96, (e * 10 + t) as u64)),
                        extra: Vec::new(),
                        other_images: Vec::new(),
                    }
                })
                .collect(),
        })
        .collect();
    Dataset {
        fps: 10.0,
        camera: "observation.images.top".into(),
        image_hw: (96, 128),
        state_dim,
        action_dim: 7,
        extras: Vec::new(),
        other_cameras: Vec::new(),
        episodes,
    }
}

fn train(data: &Path, out: &Path, extra: &[&str]) -> (bool, String, String) {
    let mut args = vec![
        "train",
        "--data",
        data.to_str().unwrap(),
        "--config",
        "tiny",
        "--backbone",
        "tiny",
        "--out",
        out.to_str().unwrap(),
        "--batch",
        "4",
        "--lr",
        "1e-3",
        "--save-every",
        "3",
        "--val-every",
        "2",
        "--val-fraction",
        "0.34",
        "--seed",
        "4",
    ];
    args.extend_from_slice(extra);
    let cache = xdg_cache(out);
    run_lmoe(&args, &[("XDG_CACHE_HOME", cache.to_str().unwrap())])
}

/// The user cache directory a test's runs use: beside their output, inside the test's own
/// temporary directory.
fn xdg_cache(out: &Path) -> std::path::PathBuf {
    out.parent().unwrap().join("xdg-cache")
}

/// Every path under `dir` with its size, sorted.
fn listing(dir: &Path) -> Vec<(std::path::PathBuf, u64)> {
    let mut v = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let e = e.unwrap();
            let m = e.metadata().unwrap();
            if m.is_dir() {
                todo.push(e.path());
            }
            v.push((e.path(), m.len()));
        }
    }
    v.sort();
    v
}

fn tensors(p: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut v: Vec<(String, Vec<u8>)> = st.tensors().into_iter().map(|(n, t)| (n, t.data().to_vec())).collect();
    v.sort();
    v
}

#[test]
fn train_writes_servable_checkpoints_and_resume_equals_an_uninterrupted_run() {
    let tmp = TempDir::new("train-cli");
    let data = tmp.path().join("demos");
    lmoe_data::write(&data, &dataset(7)).unwrap();
    let data_before = listing(&data);
    let a = tmp.path().join("run-a");
    let (ok, _, err) = train(&data, &a, &["--steps", "6"]);
    assert!(ok, "lmoe train: {err}");
    for f in [
        "checkpoint-000003.safetensors",
        "checkpoint-000006.safetensors",
        "policy.safetensors",
        "state.safetensors",
        "curves.svg",
    ] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    let log = read_jsonl(&a.join("log.jsonl"));
    assert_eq!(log.len(), 6, "one log line per step");
    for (i, l) in log.iter().enumerate() {
        assert_eq!(l["step"], i as u64 + 1);
        for k in [
            "loss_mix",
            "loss_load",
            "loss_importance",
            "loss_total",
            "grad_cos",
            "load_var",
            "top1_mean",
            "lr",
            "grad_norm",
        ] {
            assert!(l[k].as_f64().is_some_and(f64::is_finite), "step {}: {k} = {}", i + 1, l[k]);
        }
        assert_eq!(l["val_nll"].is_f64(), (i + 1) % 2 == 0, "Val-NLL every 2 steps");
    }
    // The export serves: lmoe infer and lmoe info read it, and it names its backbone.
    let frame = tmp.path().join("frame.png");
    std::fs::write(&frame, png(128, 96, 99)).unwrap();
    let policy = a.join("policy.safetensors");
    let j = infer_tiny(Some(&policy), &frame, "push the red block to the left", "0,0.1,0.2,0.3,0.4,0.5,0.6", 3);
    assert_eq!(j["actions"].as_array().unwrap().len(), 8);
    let bytes = std::fs::read(&policy).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let m = meta.metadata().clone().unwrap();
    assert!(m["lmoe.backbone"].contains("SYNTHETIC tiny backbone") && m["lmoe.backbone"].contains("xxh3"), "{m:?}");
    assert!(m["lmoe.name"].contains("lmoe train step 6"), "{m:?}");

    // Three steps of the same six-step plan, then --resume: the same export, bit for bit.
    let b = tmp.path().join("run-b");
    let (ok, _, err) = train(&data, &b, &["--steps", "6", "--stop-after", "3"]);
    assert!(ok, "{err}");
    assert!(!b.join("checkpoint-000006.safetensors").exists());
    // Without --steps, a resumed run keeps its own plan (six steps).
    let (ok, _, err) = train(&data, &b, &["--resume", b.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(err.contains("resuming at step 3 of 6"), "{err}");
    assert_eq!(tensors(&a.join("policy.safetensors")), tensors(&b.join("policy.safetensors")), "resumed export");
    let (la, lb) = (read_jsonl(&a.join("log.jsonl")), read_jsonl(&b.join("log.jsonl")));
    assert_eq!(lb.len(), 6);
    for (x, y) in la.iter().zip(&lb) {
        assert_eq!(x["loss_total"], y["loss_total"], "step {}", x["step"]);
    }
    let (ok, _, err) = train(&data, &b, &["--resume", b.to_str().unwrap(), "--steps", "4"]);
    assert!(!ok && err.contains("--steps 4 is fewer than the 6 steps"), "{err}");
    // A resumed run keeps its episode split: another --val-fraction is refused, and without
    // the flag it holds out what it held out (2 of 3 episodes at 0.34; the default would be 1).
    let cache = xdg_cache(&b);
    let env = [("XDG_CACHE_HOME", cache.to_str().unwrap())];
    let own = ["train", "--data", data.to_str().unwrap(), "--out", b.to_str().unwrap(), "--backbone", "tiny"];
    let (ok, _, err) =
        run_lmoe(&[&own[..], &["--resume", b.to_str().unwrap(), "--val-fraction", "0.5"]].concat(), &env);
    assert!(!ok && err.contains("the resumed run holds out 0.34"), "{err}");
    let (ok, _, err) = run_lmoe(&[&own[..], &["--resume", b.to_str().unwrap(), "--steps", "7"]].concat(), &env);
    assert!(ok && err.contains("3 episodes (2 held out)"), "{err}");
    // ... and its backbone: none need be given, another is refused.
    let bare =
        ["train", "--data", data.to_str().unwrap(), "--out", b.to_str().unwrap(), "--resume", b.to_str().unwrap()];
    let (ok, _, err) = run_lmoe(&[&bare[..], &["--steps", "8"]].concat(), &env);
    assert!(ok, "resumed without --backbone: {err}");
    let (ok, _, err) = run_lmoe(&[&bare[..], &["--steps", "9", "--backbone", "sim"]].concat(), &env);
    assert!(!ok && err.contains("trains on --backbone tiny and keeps it"), "{err}");
    // FAMO through the CLI: its task weights are logged with every step.
    let f = tmp.path().join("run-famo");
    let (ok, _, err) = train(&data, &f, &["--steps", "2", "--modulation", "famo"]);
    assert!(ok, "{err}");
    for l in read_jsonl(&f.join("log.jsonl")) {
        let w = l["famo_weights"].as_array().expect("famo_weights");
        let s: f64 = w.iter().map(|x| x.as_f64().unwrap()).sum();
        assert!(!w.is_empty() && (s - 1.0).abs() < 1e-9, "{l}");
        assert!(l["min_norm_sq"].is_null());
    }
    // The later runs read every frame's features from the user's cache, and nothing is
    // written into the dataset (it may be read-only or shared).
    let cached = std::fs::read_dir(tmp.path().join("xdg-cache/lmoe/features")).unwrap().count();
    assert_eq!(cached, 1, "one backbone's cache directory");
    assert_eq!(listing(&data), data_before, "the dataset directory changed");
}

#[test]
fn train_refuses_data_that_does_not_fit_the_config_in_one_line() {
    let tmp = TempDir::new("train-bad");
    let data = tmp.path().join("demos");
    lmoe_data::write(&data, &dataset(5)).unwrap();
    let (ok, _, err) = train(&data, &tmp.path().join("out"), &["--steps", "2"]);
    assert!(!ok);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("observation.state has 5 values") && err.contains("proprio_dim 7"), "{err}");
    // Training on a GPU needs a CUDA build: said in one line, before any work.
    let (ok, _, err) = train(&data, &tmp.path().join("out-cuda"), &["--steps", "2", "--device", "cuda"]);
    assert!(!ok && err.trim().lines().count() == 1, "{err}");
    assert!(err.contains("built without the `cuda` feature"), "{err}");
    // A defect inside the data is named by file, row and column.
    let mut ds = dataset(7);
    ds.episodes[1].frames[2].state[0] = f32::NAN;
    let data2 = tmp.path().join("demos-nan");
    lmoe_data::write(&data2, &ds).unwrap();
    let (ok, _, err) = train(&data2, &tmp.path().join("out2"), &["--steps", "2"]);
    assert!(
        !ok && err.contains("data/chunk-000/file-000.parquet row 8 column 'observation.state': non-finite"),
        "{err}"
    );
}

/// A camera recorded as video trains exactly as the same frames stored as PNG (the
/// writer's encoding is lossless, so the features and every step are the same), and
/// without ffmpeg `lmoe train` says in one line which feature needs it and how to get it.
/// Skips without ffmpeg (`LMOE_FFMPEG` or `ffmpeg` on the PATH) unless
/// `LMOE_REQUIRE_FFMPEG` is set, as CI sets it.
#[test]
fn a_video_camera_trains_as_its_images_and_without_ffmpeg_says_how_to_get_it() {
    if !lmoe_data::video::ffmpeg_available() {
        assert!(
            std::env::var_os("LMOE_REQUIRE_FFMPEG").is_none(),
            "LMOE_REQUIRE_FFMPEG is set, but ffmpeg does not run"
        );
        eprintln!("skipped: no ffmpeg (set LMOE_FFMPEG)");
        return;
    }
    let tmp = TempDir::new("train-video");
    let ds = dataset(7);
    let (img, vid) = (tmp.path().join("img"), tmp.path().join("vid"));
    lmoe_data::write(&img, &ds).unwrap();
    lmoe_data::write_video(&vid, &ds).unwrap();
    let args = |data: &Path, out: &Path| {
        let v = ["train", "--data", data.to_str().unwrap(), "--config", "tiny", "--backbone", "tiny", "--out"];
        let mut v: Vec<String> = v.iter().map(|s| s.to_string()).collect();
        v.push(out.to_str().unwrap().to_string());
        v.extend(["--batch", "4", "--steps", "2", "--seed", "4", "--val-fraction", "0"].map(String::from));
        v
    };
    let run = |data: &Path, out: &Path, env: &[(&str, &str)]| {
        let a = args(data, out);
        run_lmoe(&a.iter().map(String::as_str).collect::<Vec<_>>(), env)
    };
    let (ok, _, err) = run(&img, &tmp.path().join("out-img"), &[]);
    assert!(ok, "images: {err}");
    let (ok, _, err) = run(&vid, &tmp.path().join("out-vid"), &[]);
    assert!(ok, "video: {err}");
    let policy = |d: &str| tensors(&tmp.path().join(d).join("policy.safetensors"));
    assert_eq!(policy("out-img"), policy("out-vid"), "video and PNG frames train to different weights");
    let (ok, _, err) = run(&vid, &tmp.path().join("out-none"), &[("LMOE_FFMPEG", "/nonexistent/ffmpeg")]);
    assert!(!ok && err.trim().lines().count() == 1, "{err}");
    assert!(
        err.contains("camera 'observation.images.top' is stored as video")
            && err.contains("pip install imageio-ffmpeg")
            && err.contains("LMOE_FFMPEG"),
        "{err}"
    );
}

/// A checkpoint `lmoe train` just wrote goes live in a server a robot is using at full
/// rate: every response is OK, and after the swap the chunk is the trained policy's.
#[test]
fn a_freshly_trained_checkpoint_swaps_in_under_load() {
    let tmp = TempDir::new("train-swap");
    let data = tmp.path().join("demos");
    lmoe_data::write(&data, &dataset(7)).unwrap();
    let out = tmp.path().join("run");
    let (ok, _, err) = train(&data, &out, &["--steps", "3"]);
    assert!(ok, "{err}");
    let ns = unique_namespace("trainswap");
    let logs = tmp.path();
    let _server = tiny_server(&ns, &["--checkpoint-dir", out.to_str().unwrap()], logs);
    let frame = tmp.path().join("frame.png");
    std::fs::write(&frame, png(128, 96, 7)).unwrap();
    let _camera = camera_on(&ns, &frame, "60", logs);
    let ledger = tmp.path().join("ledger.jsonl");
    let instr = "push the red block to the right";
    let mut robot = robot_with_ledger(&ns, instr, 900, &ledger, logs);
    std::thread::sleep(Duration::from_millis(700));
    let peer = Peer::new(&ns, "test-train-swap").unwrap();
    let ctl = ControlClient::new(&peer).unwrap();
    let r = ctl.swap("policy.safetensors", true, Duration::from_secs(60)).unwrap();
    let last = r.last.expect("final answer");
    assert_eq!(last.status(), Some(Status::Ok), "{}", last.message_text());
    assert_eq!(last.live_version, 2);
    std::thread::sleep(Duration::from_millis(700));
    robot.signal(libc::SIGTERM);
    assert!(robot.wait_timeout(Duration::from_secs(30)).expect("robot stopped").success());
    let rows = read_jsonl(&ledger);
    assert!(rows.iter().all(|r| r["status"] == "ok"), "a failed response during the swap");
    let (i, r) = rows
        .iter()
        .enumerate()
        .find(|(_, r)| r["checkpoint_version"] == 2)
        .expect("responses from the trained checkpoint");
    assert!(rows.iter().filter(|r| r["checkpoint_version"] == 1).count() > 0, "responses before the swap");
    let j =
        infer_tiny(Some(&out.join("policy.safetensors")), &frame, instr, &proprio_text(&r["proprio"]), 900 + i as u64);
    let diff = actions_diff(&r["actions"], &j["actions"]);
    assert!(diff < 1e-5, "the served chunk is the trained checkpoint's: differs by {diff}");
}

/// `--init` starts from a checkpoint's heads: at a vanishing learning rate the run's export
/// is that checkpoint again. A checkpoint of another config is refused in one line.
#[test]
fn init_starts_from_a_checkpoint_of_the_same_config() {
    let tmp = TempDir::new("train-init");
    let data = tmp.path().join("demos");
    lmoe_data::write(&data, &dataset(7)).unwrap();
    let a = tmp.path().join("run-a");
    let (ok, _, err) = train(&data, &a, &["--steps", "3"]);
    assert!(ok, "lmoe train: {err}");
    let start = a.join("policy.safetensors");
    let b = tmp.path().join("run-b");
    let init = |config: &str, out: &Path| {
        run_lmoe(
            &[
                "train",
                "--data",
                data.to_str().unwrap(),
                "--config",
                config,
                "--backbone",
                "tiny",
                "--out",
                out.to_str().unwrap(),
                "--steps",
                "1",
                "--lr",
                "1e-30",
                "--val-fraction",
                "0.34",
                "--init",
                start.to_str().unwrap(),
            ],
            &[],
        )
    };
    let (ok, _, err) = init("tiny", &b);
    assert!(ok, "lmoe train --init: {err}");
    let (want, got) = (tensors(&start), tensors(&b.join("policy.safetensors")));
    assert_eq!(want.len(), got.len());
    for ((n, w), (m, g)) in want.iter().zip(&got) {
        assert_eq!(n, m);
        let f = |b: &[u8]| b.chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect::<Vec<_>>();
        let worst = f(w).iter().zip(f(g)).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-6, "{n} moved by {worst}: the run did not start from the checkpoint");
    }
    let mut other = lmoe_model::PolicyConfig::tiny();
    other.moe.sigma_min = 0.5;
    let cfg = tmp.path().join("other.json");
    std::fs::write(&cfg, serde_json::to_string(&other).unwrap()).unwrap();
    let (ok, _, err) = init(cfg.to_str().unwrap(), &tmp.path().join("run-c"));
    assert!(!ok && err.trim().lines().count() == 1, "{err}");
    assert!(err.contains("--init") && err.contains("its config is not this run's"), "{err}");
}

/// `--instruction` trains every episode on one text: the same checkpoint, byte for byte, as
/// the same data recorded with that text as every episode's task (the language-blind
/// ablation needs no second dataset). A resumed run keeps it; an instruction longer than the
/// text tower's context is refused in one line.
#[test]
fn one_instruction_for_every_episode_trains_as_data_recorded_with_it() {
    let tmp = TempDir::new("train-instruction");
    let blind = "do the task";
    let data = tmp.path().join("demos");
    lmoe_data::write(&data, &dataset(7)).unwrap();
    let mut same = dataset(7);
    same.episodes.iter_mut().for_each(|e| e.task = blind.to_string());
    let data_same = tmp.path().join("demos-same");
    lmoe_data::write(&data_same, &same).unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let (ok, _, err) = train(&data, &a, &["--steps", "4", "--instruction", blind]);
    assert!(ok, "{err}");
    let (ok, _, err) = train(&data_same, &b, &["--steps", "4"]);
    assert!(ok, "{err}");
    assert_eq!(tensors(&a.join("policy.safetensors")), tensors(&b.join("policy.safetensors")));
    // Without it, the two datasets train differently: the instruction reaches the heads.
    let c = tmp.path().join("c");
    let (ok, _, err) = train(&data, &c, &["--steps", "4"]);
    assert!(ok, "{err}");
    assert_ne!(tensors(&a.join("policy.safetensors")), tensors(&c.join("policy.safetensors")));
    // The resumed run keeps its instruction.
    let (ok, _, err) = train(&data, &a, &["--steps", "6", "--resume", a.to_str().unwrap(), "--instruction", "other"]);
    assert!(!ok && err.trim().lines().count() == 1, "{err}");
    assert!(err.contains("the resumed run trains on \"do the task\" and keeps it"), "{err}");
    let long = "push ".repeat(100);
    let (ok, _, err) = train(&data, &tmp.path().join("d"), &["--steps", "2", "--instruction", &long]);
    assert!(!ok && err.trim().lines().count() == 1, "{err}");
}
