//! Soak: a full-rate run on the tiny model for about a minute (each request sent as soon
//! as the last is answered, with a camera publishing) loses no response and the server's
//! live heap grows under 2% after warm-up (RSS, which includes the allocator's kept pages,
//! under 25%); then 100 swaps leave the heap flat and RSS within 15%.
//! LMOE_SOAK_SECS shortens or lengthens the run (default 60).

use std::time::{Duration, Instant};

use lmoe_client::{ActQuery, ControlClient, Peer, PolicyClient};
use lmoe_schema::Status;
use lmoe_tests::{camera_on, fixture, rss_kib, tiny_server, two_tiny_checkpoints, unique_namespace, TempDir};

#[test]
fn a_minute_at_full_rate_and_100_swaps_lose_nothing_and_keep_rss_flat() {
    let secs: f64 = std::env::var("LMOE_SOAK_SECS").ok().and_then(|v| v.parse().ok()).unwrap_or(60.0);
    let tmp = TempDir::new("soak");
    let logs = tmp.path();
    let ckdir = tmp.path().join("ck");
    two_tiny_checkpoints(&ckdir, (31, 32));
    let ns = unique_namespace("soak");
    let srv = tiny_server(&ns, &["--checkpoint-dir", ckdir.to_str().unwrap()], logs);
    let frame = fixture("tiny").join("frame.png");
    let _cam = camera_on(&ns, &frame, "30", logs);
    // Full rate: the next request goes out as soon as the last answer is in. RSS is
    // compared at rest, after warm-up and at the end: the client pauses and the median of
    // five samples over a second is taken. Under load single samples swing by +-10% on a
    // timescale of a minute with no leak (a step's activations are freed, kept by the
    // allocator for reuse, and handed back later), so only rest values can show a 2% drift.
    let peer = Peer::new(&ns, "test-soak").unwrap();
    let mut policy = PolicyClient::new(&peer).unwrap();
    let pid = srv.child.id();
    let start = Instant::now();
    let warm = Duration::from_secs_f64((secs / 6.0).max(3.0));
    let proprio = [0.0f32, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
    let mut n = 0u64;
    let mut rss_warm = None;
    let run_until = |policy: &mut PolicyClient, n: &mut u64, until: Duration| {
        while start.elapsed() < until {
            let mut q = ActQuery::new("soak the sponge", &proprio);
            q.noise_seed = Some(*n);
            let r = policy.request(&q, Duration::from_secs(10)).unwrap_or_else(|e| panic!("request {n} lost: {e}"));
            assert_eq!(r.status, Status::Ok, "request {n}: {}", r.chunk.error_text());
            *n += 1;
        }
    };
    let ctl = ControlClient::new(&peer).unwrap();
    let heap = || ctl.status(Duration::from_secs(5)).unwrap().counters.heap_live_bytes;
    run_until(&mut policy, &mut n, warm);
    rss_warm.get_or_insert(settled_rss(pid));
    let heap_warm = heap();
    run_until(&mut policy, &mut n, Duration::from_secs_f64(secs));
    let rss_last = settled_rss(pid);
    let heap_last = heap();
    let rss_warm = rss_warm.unwrap();
    assert!(n as f64 > secs * 5.0, "full rate: {n} requests in {secs} s");
    assert_eq!(policy.outstanding(), 0, "nothing left unanswered");
    let drift = (rss_last as f64 - rss_warm as f64) / rss_warm as f64;
    let heap_drift = (heap_last as f64 - heap_warm as f64) / heap_warm as f64;
    eprintln!(
        "soak: {n} requests in {secs} s, all OK; server heap live {heap_warm} -> {heap_last} bytes ({:+.3}%), RSS at rest {rss_warm} -> {rss_last} KiB ({:+.2}%)",
        heap_drift * 100.0,
        drift * 100.0
    );
    // The exact leak check: live heap bytes. RSS also includes pages the allocator keeps
    // for reuse, which come and go with no leak: measured at rest after this minute at
    // -3.7%, +15.6% and +16.9% on one build (live heap +0.000% in each), so the loose bound
    // is 25%; a leak that large still fails.
    assert!(
        heap_drift < 0.02,
        "server heap grew {:.2}% after warm-up ({heap_warm} -> {heap_last} bytes)",
        heap_drift * 100.0
    );
    assert!(drift < 0.25, "server RSS grew {:.2}% after warm-up ({rss_warm} -> {rss_last} KiB)", drift * 100.0);

    // 100 swaps, RSS flat. The allocator keeps and returns freed pages on its own
    // schedule, so one reading at rest can sit well below the footprint a swap needs (one
    // CI run read 147,508 KiB after swap 10 and then +18.8% at swap 100, live heap
    // +0.03%). The early footprint is the largest of three readings (after swaps 10, 15,
    // 20), the late one the smallest of three (after 90, 95, 100): noise in either
    // direction no longer decides, while a leak, which grows with every swap, still shows
    // in all three late readings.
    let (mut early, mut late) = (Vec::new(), Vec::new());
    let mut heap_after10 = 0;
    for i in 0..100 {
        let name = if i % 2 == 0 { "a.safetensors" } else { "b.safetensors" };
        let out = ctl.swap(name, true, Duration::from_secs(30)).unwrap();
        assert_eq!(out.last.unwrap().status(), Some(Status::Ok), "swap {i}");
        if i == 9 {
            heap_after10 = heap();
        }
        match i + 1 {
            10 | 15 | 20 => early.push(settled_rss(pid)),
            90 | 95 | 100 => late.push(settled_rss(pid)),
            _ => {}
        }
    }
    let heap_after100 = heap();
    let heap_growth = (heap_after100 as f64 - heap_after10 as f64) / heap_after10 as f64;
    eprintln!(
        "swaps: heap live after 10 {heap_after10} bytes, after 100 {heap_after100} bytes ({:+.3}%)",
        heap_growth * 100.0
    );
    assert!(heap_growth < 0.02, "heap grew {:.2}% over 90 swaps", heap_growth * 100.0);
    let (rss_early, rss_late) = (early.iter().copied().max().unwrap_or(0), late.iter().copied().min().unwrap_or(0));
    let growth = (rss_late as f64 - rss_early as f64) / rss_early as f64;
    eprintln!(
        "swaps: RSS after 10/15/20 {early:?} KiB, after 90/95/100 {late:?} KiB: {rss_early} -> {rss_late} ({:+.2}%)",
        growth * 100.0
    );
    assert!(growth < 0.15, "RSS grew {:.2}% over 80 swaps ({early:?} -> {late:?} KiB)", growth * 100.0);
    assert_eq!(ctl.status(Duration::from_secs(5)).unwrap().live_version, 101);
}

/// Median of five RSS samples over a second, with no request in flight.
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
