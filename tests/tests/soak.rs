//! Soak: a full-rate run on the tiny model for about a minute (each request sent as soon
//! as the last is answered, with a camera publishing) loses no response and the server's
//! RSS drifts under 2% after warm-up; then 100 swaps leave RSS flat.
//! LMOE_SOAK_SECS shortens or lengthens the run (default 60).

use std::time::{Duration, Instant};

use lmoe_client::{ActQuery, ControlClient, Peer, PolicyClient};
use lmoe_schema::Status;
use lmoe_tests::{fixture, rss_kib, run_lmoe, unique_namespace, wait_for_frames, wait_for_server, Proc, TempDir};

#[test]
fn a_minute_at_full_rate_and_100_swaps_lose_nothing_and_keep_rss_flat() {
    let secs: f64 = std::env::var("LMOE_SOAK_SECS").ok().and_then(|v| v.parse().ok()).unwrap_or(60.0);
    let tmp = TempDir::new("soak");
    let logs = tmp.path();
    let ckdir = tmp.path().join("ck");
    std::fs::create_dir_all(&ckdir).unwrap();
    for (n, seed) in [("a", "31"), ("b", "32")] {
        let out = ckdir.join(format!("{n}.safetensors"));
        let (ok, _, e) =
            run_lmoe(&["make-checkpoint", "--config", "tiny", "--seed", seed, "--out", out.to_str().unwrap()], &[]);
        assert!(ok, "{e}");
    }
    let ns = unique_namespace("soak");
    let srv = Proc::lmoe(
        "server",
        &["serve", "--namespace", &ns, "--backbone", "tiny", "--checkpoint-dir", ckdir.to_str().unwrap()],
        logs,
    );
    wait_for_server(&ns, Duration::from_secs(60));
    let frame = fixture("tiny").join("frame.png");
    let _cam =
        Proc::lmoe("camera", &["camera", "--namespace", &ns, "--source", frame.to_str().unwrap(), "--fps", "30"], logs);
    wait_for_frames(&ns, Duration::from_secs(30));
    // Full rate: the next request goes out as soon as the last answer is in. RSS is read
    // right after an answer, when the server is between steps (mid-step it holds ~30 MB
    // of transient activations, which would make single samples meaningless).
    let peer = Peer::new(&ns, "test-soak").unwrap();
    let mut policy = PolicyClient::new(&peer).unwrap();
    let pid = srv.child.id();
    let start = Instant::now();
    let warm = Duration::from_secs_f64((secs / 6.0).max(3.0));
    let proprio = [0.0f32, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
    let mut samples: Vec<(Duration, u64)> = Vec::new();
    let mut n = 0u64;
    while start.elapsed() < Duration::from_secs_f64(secs) {
        let mut q = ActQuery::new("soak the sponge", &proprio);
        q.noise_seed = Some(n);
        let r = policy.request(&q, Duration::from_secs(10)).unwrap_or_else(|e| panic!("request {n} lost: {e}"));
        assert_eq!(r.status, Status::Ok, "request {n}: {}", r.chunk.error_text());
        n += 1;
        if n.is_multiple_of(10) && start.elapsed() > warm {
            samples.push((start.elapsed(), rss_kib(pid)));
        }
    }
    assert!(n as f64 > secs * 5.0, "full rate: {n} requests in {secs} s");
    assert_eq!(policy.outstanding(), 0, "nothing left unanswered");
    let third = samples.len() / 3;
    let median = |mut v: Vec<u64>| {
        v.sort();
        v[v.len() / 2]
    };
    let first = median(samples[..third].iter().map(|x| x.1).collect());
    let last = median(samples[samples.len() - third..].iter().map(|x| x.1).collect());
    let drift = (last as f64 - first as f64) / first as f64;
    eprintln!(
        "soak: {n} requests in {secs} s, all OK; server RSS between steps: median {first} KiB in the first third after warm-up, {last} KiB in the last ({} samples): drift {:+.2}%",
        samples.len(),
        drift * 100.0
    );
    assert!(drift < 0.02, "server RSS drifted {:.2}% after warm-up ({first} -> {last} KiB)", drift * 100.0);

    // 100 swaps, RSS flat: compare after the first 10 with after all 100.
    let ctl = ControlClient::new(&peer).unwrap();
    let mut rss_after10 = 0;
    for i in 0..100 {
        let name = if i % 2 == 0 { "a.safetensors" } else { "b.safetensors" };
        let out = ctl.swap(name, true, Duration::from_secs(30)).unwrap();
        assert_eq!(out.last.unwrap().status(), Some(Status::Ok), "swap {i}");
        if i == 9 {
            rss_after10 = settled_rss(pid);
        }
    }
    let rss_after100 = settled_rss(pid);
    let growth = (rss_after100 as f64 - rss_after10 as f64) / rss_after10 as f64;
    eprintln!("swaps: RSS after 10 {rss_after10} KiB, after 100 {rss_after100} KiB ({:.2}%)", growth * 100.0);
    assert!(growth < 0.02, "RSS grew {:.2}% over 90 swaps", growth * 100.0);
    assert_eq!(ctl.status(Duration::from_secs(5)).unwrap().live_version, 101);
}

/// Median of five RSS samples over a second (the robot is stopped: nothing else runs).
fn settled_rss(pid: u32) -> u64 {
    let mut v: Vec<u64> = (0..5)
        .map(|_| {
            std::thread::sleep(Duration::from_millis(200));
            rss_kib(pid)
        })
        .collect();
    v.sort();
    v[2]
}
