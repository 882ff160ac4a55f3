//! `lmoe serve --record` and `lmoe replay`: 30 s of the tiny demo recorded, every recorded
//! chunk equal to what the robot received, the replay bit-identical on the recorded
//! checkpoint and a deviation table against another; the layout read by pyarrow (and by
//! LeRobot where it is installed); bounds, a reused directory and a changed checkpoint.

use std::collections::HashMap;
use std::process::Command;
use std::time::Duration;

use lmoe_tests::{
    camera_on, fixture, python_with, read_jsonl, repo_root, run_lmoe, tiny_server, two_tiny_checkpoints,
    unique_namespace, Proc, PythonNeed, TempDir,
};

fn replay(args: &[&str]) -> (bool, serde_json::Value, String) {
    let mut all = vec!["replay", "--json"];
    all.extend_from_slice(args);
    let (ok, out, err) = run_lmoe(&all, &[]);
    let v = serde_json::from_str(out.trim()).unwrap_or(serde_json::Value::Null);
    (ok, v, err)
}

#[test]
fn thirty_seconds_of_the_tiny_demo_replay_bit_for_bit() {
    let tmp = TempDir::new("record-demo");
    let rec = tmp.path().join("rec");
    let ledger = tmp.path().join("ledger.jsonl");
    let (ok, out, err) = run_lmoe(
        &[
            "demo",
            "--size",
            "tiny",
            "--duration",
            "30s",
            "--record",
            rec.to_str().unwrap(),
            "--ledger",
            ledger.to_str().unwrap(),
        ],
        &[],
    );
    assert!(ok, "demo failed:\n{out}\n{err}");
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec.join("meta/lmoe_recording.json")).unwrap()).unwrap();
    let robot: Vec<_> = read_jsonl(&ledger).into_iter().filter(|r| r["status"] == "ok").collect();
    let rows = sidecar["rows"].as_u64().unwrap();
    let dropped = sidecar["dropped"].as_u64().unwrap();
    // Every OK chunk the robot got is recorded, or counted as dropped (encoder behind).
    assert!(rows > 100, "30 s at the tiny model's rate: {rows} rows");
    assert_eq!(rows + dropped, robot.len() as u64, "{sidecar}");
    assert!(sidecar["stopped"].is_null());

    // The recording holds exactly what the robot received (read back with pyarrow).
    if let Some(py) = python_with(&PythonNeed::of(&["pyarrow"])) {
        let o = Command::new(py).arg(repo_root().join("tests/python/recording_check.py")).arg(&rec).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["rows"], rows);
        let by_id: HashMap<u64, &serde_json::Value> =
            robot.iter().map(|r| (r["request_id"].as_u64().unwrap(), r)).collect();
        for id in v["request_ids"].as_array().unwrap() {
            assert!(by_id.contains_key(&id.as_u64().unwrap()), "recorded request {id} is not in the robot's ledger");
        }
        let first = by_id[&v["first_request_id"].as_u64().unwrap()];
        let got: Vec<f32> = v["first_chunk"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
        let want: Vec<f32> = first["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32))
            .collect();
        assert_eq!(got, want, "the recorded chunk is the one the robot received, bit for bit");
    }

    // Same checkpoint: every chunk bit for bit.
    let (ok, r, err) = replay(&[rec.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert_eq!((r["rows"].as_u64(), r["identical"].as_u64()), (Some(rows), Some(rows)), "{r}");
    assert_eq!(r["max_abs_diff"], 0.0);
    assert_eq!(r["expert_agreement"], 1.0);
    // Another checkpoint: an offline A/B, a deviation per action dimension.
    let other = tmp.path().join("other.safetensors");
    let (ok, _, e) =
        run_lmoe(&["make-checkpoint", "--config", "tiny", "--seed", "5", "--out", other.to_str().unwrap()], &[]);
    assert!(ok, "{e}");
    let (ok, r, err) = replay(&[rec.to_str().unwrap(), "--checkpoint", other.to_str().unwrap()]);
    assert!(ok, "an A/B is not a failure: {err}");
    assert_eq!((r["rows"].as_u64(), r["identical"].as_u64()), (Some(rows), Some(0)), "{r}");
    let dims = r["per_dim"].as_array().unwrap();
    assert_eq!(dims.len(), 7);
    assert!(dims.iter().all(|d| d["max"].as_f64().unwrap() > 0.0 && d["range"].as_f64().unwrap() > 0.0), "{r}");
    assert!(r["expert_agreement"].as_f64().unwrap() < 1.0);
    let (ok, out, _) = run_lmoe(&["replay", rec.to_str().unwrap(), "--checkpoint", other.to_str().unwrap()], &[]);
    assert!(ok && out.contains("0 bit-identical") && out.contains("mean |diff|"), "the table:\n{out}");

    // The LeRobot library, where it is installed (it needs torch, so CI has none;
    // LMOE_LEROBOT_PYTHON names an interpreter that has it, LMOE_REQUIRE_LEROBOT=1 requires it).
    if let Some(py) = python_with(&PythonNeed {
        var: "LMOE_LEROBOT_PYTHON",
        require_var: "LMOE_REQUIRE_LEROBOT",
        modules: &["lerobot"],
    }) {
        let o = Command::new(py).arg(repo_root().join("tests/python/lerobot_open.py")).arg(&rec).output().unwrap();
        assert!(o.status.success(), "LeRobot cannot open the recording: {}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["len"], rows);
        assert_eq!(v["image_shape"], serde_json::json!([3, 480, 640]));
        assert_eq!(v["task"], "pick up the red block and place it in the bowl");
        let feats = v["features"].as_array().unwrap();
        assert!(feats.iter().any(|f| f == "lmoe.chunk") && feats.iter().any(|f| f == "observation.state"), "{v}");
    }
}

#[test]
fn a_bound_stops_the_recording_not_the_server_and_bad_recordings_are_refused() {
    let tmp = TempDir::new("record-bounds");
    let logs = tmp.path();
    let ck = tmp.path().join("ck");
    two_tiny_checkpoints(&ck, (31, 32));
    let ns = unique_namespace("record");
    let rec = tmp.path().join("rec");
    let a = ck.join("a.safetensors");
    // A bound of 0 MiB: the first row reaches it.
    let _server = tiny_server(
        &ns,
        &["--checkpoint", a.to_str().unwrap(), "--record", rec.to_str().unwrap(), "--record-max-mib", "0"],
        logs,
    );
    let _camera = camera_on(&ns, &fixture("tiny").join("frame.png"), "30", logs);
    let ledger = tmp.path().join("ledger.jsonl");
    let args = ["robot", "--namespace", &ns, "--requests", "6", "--noise-seed", "1", "--ledger"];
    let mut robot = Proc::lmoe("robot", &[&args[..], &[ledger.to_str().unwrap()]].concat(), logs);
    assert!(robot.wait_timeout(Duration::from_secs(120)).expect("robot finished").success());
    assert_eq!(read_jsonl(&ledger).iter().filter(|r| r["status"] == "ok").count(), 6, "the server kept serving");
    // The sidecar is rewritten at each flush; wait for the one that says it stopped.
    let side = rec.join("meta/lmoe_recording.json");
    let end = std::time::Instant::now() + Duration::from_secs(30);
    let sidecar = loop {
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&side).unwrap()).unwrap();
        if !v["stopped"].is_null() || std::time::Instant::now() > end {
            break v;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(sidecar["rows"], 1, "{sidecar}");
    assert!(sidecar["stopped"].as_str().unwrap().contains("--record-max-mib 0 reached"), "{sidecar}");
    assert_eq!(sidecar["checkpoints"][0]["checkpoint"], a.to_str().unwrap());
    let (ok, r, err) = replay(&[rec.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert_eq!(r["identical"], 1);

    // The checkpoint file changed since: refused, naming the version and both hashes.
    std::fs::copy(ck.join("b.safetensors"), &a).unwrap();
    let (ok, _, err) = replay(&[rec.to_str().unwrap()]);
    assert!(!ok && err.contains("checkpoint version 1") && err.contains("changed since"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    // A directory that is not a recording, and a recording directory reused.
    let (ok, _, err) = replay(&[tmp.path().to_str().unwrap()]);
    assert!(!ok && err.contains("not an lmoe recording"), "{err}");
    let (ok, _, err) =
        run_lmoe(&["serve", "--backbone", "tiny", "--namespace", &ns, "--record", rec.to_str().unwrap()], &[]);
    assert!(!ok && err.contains("is not empty"), "{err}");
}

/// `--record` on a server that follows named cameras: the frame the model saw stays the
/// `camera` column (what replay reads), and every followed stream that sent a frame gets a
/// column of its own (`observation.images.frames[.<camera>]`, each at its own size) with its
/// newest frame when the request was taken, and its sequence in `lmoe.stream_sequences`; a
/// followed stream that never sent one is left out and named in the sidecar.
#[test]
fn a_recording_keeps_every_followed_camera_stream() {
    use lmoe_client::{ActQuery, Peer, PolicyClient};
    use lmoe_schema::Status;
    let tmp = TempDir::new("record-streams");
    let logs = tmp.path();
    let ns = unique_namespace("record-streams");
    let rec = tmp.path().join("rec");
    let front = fixture("tiny").join("frame.png");
    let wrist = tmp.path().join("wrist.png");
    image::imageops::flip_horizontal(&image::open(&front).unwrap().to_rgb8()).save(&wrist).unwrap();
    // The cameras first, so every publishing stream has frames by the first request.
    let camera = |name: &str, source: &[&str]| {
        let mut args = vec!["camera", "--namespace", &ns, "--fps", "30", "--camera", name];
        args.extend_from_slice(source);
        Proc::lmoe(&format!("camera-{name}"), &args, logs)
    };
    let _front = camera("", &["--source", front.to_str().unwrap()]);
    let _wrist = camera("wrist", &["--source", wrist.to_str().unwrap()]);
    let _top = camera("top", &["--width", "96", "--height", "64"]);
    let mut server = tiny_server(&ns, &["--cameras", "wrist,top,side", "--record", rec.to_str().unwrap()], logs);

    let peer = Peer::new(&ns, "record-streams-test").unwrap();
    let mut client = PolicyClient::new(&peer).unwrap();
    let ask = |client: &mut PolicyClient, camera: &str, seed: u64| {
        let mut q = ActQuery::new("pick up the red block and place it in the bowl", &[0.0f32; 7]);
        q.noise_seed = Some(seed);
        q.camera = camera;
        client.request(&q, Duration::from_secs(30)).expect("a reply")
    };
    // Until every publishing stream has frames, as the chunks report them (the rows of this
    // wait may hold a null image for a stream that had none yet).
    let end = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let r = ask(&mut client, "", 0);
        let cams = r.chunk.cameras().unwrap();
        if r.status == Status::Ok && cams.iter().filter(|(n, _)| *n != "side").all(|(_, s)| *s > 0) {
            break;
        }
        assert!(std::time::Instant::now() < end, "not every stream published in 60 s: {cams:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut asked = HashMap::new();
    for (i, cam) in ["", "wrist", "", "wrist", ""].into_iter().enumerate() {
        let r = ask(&mut client, cam, 10 + i as u64);
        assert_eq!(r.status, Status::Ok, "{}", r.chunk.error_text());
        let cams: Vec<(String, u64)> = r.chunk.cameras().unwrap().iter().map(|(n, s)| (n.to_string(), *s)).collect();
        asked.insert(r.chunk.request_id, (cam, cams));
    }
    // A request on the smaller top camera: the model's view would change size, so the
    // recording stops (saying why) and the server goes on serving.
    let r = ask(&mut client, "top", 20);
    assert_eq!(r.status, Status::Ok, "{}", r.chunk.error_text());
    assert_eq!(ask(&mut client, "", 21).status, Status::Ok);
    assert!(server.stop(Duration::from_secs(30)), "the server stops cleanly and closes the recording");

    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec.join("meta/lmoe_recording.json")).unwrap()).unwrap();
    let streams: Vec<&str> =
        sidecar["streams"].as_array().unwrap().iter().map(|s| s["feature"].as_str().unwrap()).collect();
    let want = ["observation.images.frames", "observation.images.frames.wrist", "observation.images.frames.top"];
    assert_eq!(streams, want, "{sidecar}");
    assert_eq!(
        (sidecar["streams"][2]["height"].as_u64(), sidecar["streams"][2]["width"].as_u64()),
        (Some(64), Some(96))
    );
    let stopped = sidecar["stopped"].as_str().unwrap_or_default();
    assert!(stopped.contains("the model's frames are now 64 x 96, the recording's 480 x 640"), "{sidecar}");
    let left = sidecar["streams_left_out"].as_array().unwrap();
    assert!(left.len() == 1 && left[0].as_str().unwrap().contains("'side'"), "{sidecar}");

    let ds =
        lmoe_data::read_cameras(&rec, Some("camera"), &["lmoe.request_id", "lmoe.stream_sequences"], &streams).unwrap();
    assert_eq!(ds.other_cameras.iter().map(|c| c.image_hw).collect::<Vec<_>>(), [(480, 640), (480, 640), (64, 96)]);
    let rgb = |png: &[u8]| image::load_from_memory(png).unwrap().to_rgb8();
    let (front_px, wrist_px) = (image::open(&front).unwrap().to_rgb8(), image::open(&wrist).unwrap().to_rgb8());
    let mut seen = 0;
    for f in ds.episodes.iter().flat_map(|e| &e.frames) {
        let lmoe_data::ExtraValue::I64(id) = &f.extra[0] else { panic!("request id") };
        let lmoe_data::ExtraValue::I64(seq) = &f.extra[1] else { panic!("sequences") };
        let Some((cam, reported)) = asked.get(&(id[0] as u64)) else { continue };
        seen += 1;
        let imgs: Vec<&[u8]> = f.other_images.iter().map(|i| i.as_deref().expect("every stream had frames")).collect();
        assert_eq!(rgb(imgs[0]), front_px, "the default stream's column holds its frame");
        assert_eq!(rgb(imgs[1]), wrist_px, "the wrist's column holds the wrist's frame");
        let lmoe_data::FrameImage::Png(model) = &f.image else { panic!("PNG") };
        let own = ["", "wrist"].iter().position(|c| c == cam).unwrap();
        assert_eq!(model.as_slice(), imgs[own], "the model's view is its camera's frame");
        // The sequences are the ones the chunk reported, in the columns' order.
        for (k, name) in ["", "wrist", "top"].iter().enumerate() {
            let want = reported.iter().find(|(n, _)| n == name).unwrap().1;
            assert_eq!(seq[k] as u64, want, "stream {name:?} of request {}", id[0]);
        }
    }
    assert_eq!(seen, asked.len(), "every answered request is recorded");
    // pyarrow reads the columns, nulls and all (a column's first cells may be null: the rows of the
    // wait above can come before a stream's first frame, so its bytes are the first non-null cell's).
    if let Some(py) = python_with(&PythonNeed::of(&["pyarrow"])) {
        let code = "import glob, json, sys, pyarrow.parquet as pq\n\
            t = [pq.read_table(f) for f in sorted(glob.glob(sys.argv[1] + '/data/*/*.parquet'))]\n\
            cols = sys.argv[2:]\n\
            print(json.dumps({'rows': sum(x.num_rows for x in t), 'have': [all(c in x.column_names for x in t) for c in cols], \
            'nulls': [sum(x.column(c).null_count for x in t) for c in cols], \
            'bytes': [len(next(v for x in t for v in x.column(c).to_pylist() if v is not None)['bytes']) for c in cols]}))";
        let mut cmd = Command::new(py);
        cmd.args(["-c", code, rec.to_str().unwrap()]).args(&streams);
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["rows"].as_u64(), Some(ds.frames() as u64), "{v}");
        assert_eq!(v["have"], serde_json::json!([true, true, true]), "{v}");
        let nulls: usize = ds.episodes.iter().flat_map(|e| &e.frames).filter(|f| f.other_images[2].is_none()).count();
        assert_eq!(v["nulls"][2].as_u64(), Some(nulls as u64), "{v}");
        assert!(v["bytes"].as_array().unwrap().iter().all(|b| b.as_u64().unwrap() > 0), "{v}");
    }
    // Replay reads the model's view as before.
    let (ok, r, err) = replay(&[rec.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert_eq!(r["identical"], r["rows"], "{r}");
}
