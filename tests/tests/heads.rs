//! Several head sets on one frozen backbone (`lmoe serve --checkpoint NAME=FILE`), and
//! deadline-aware, round-robin scheduling of act requests.

use std::time::{Duration, Instant};

use lmoe_client::{monotonic_ns, ActQuery, ControlClient, Peer, PolicyClient};
use lmoe_schema::{ActRequest, Status};
use lmoe_tests::{camera_on, fixture, infer_tiny, tiny_server, two_tiny_checkpoints, unique_namespace, TempDir};

fn flat(c: &lmoe_schema::ActionChunk) -> Vec<u32> {
    c.action_rows().unwrap().iter().flat_map(|r| r.iter().map(|v| v.to_bits())).collect()
}

fn infer_bits(checkpoint: &std::path::Path, png: &std::path::Path, instruction: &str, seed: u64) -> Vec<u32> {
    let want = infer_tiny(Some(checkpoint), png, instruction, "0.1,0,0,0,0,0,-0.1", seed);
    want["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|v| (v.as_f64().unwrap() as f32).to_bits()))
        .collect()
}

const PROPRIO: [f32; 7] = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, -0.1];

/// Two head sets batched together: each request gets its own head set's chunk, equal to
/// `lmoe infer` with that checkpoint bit for bit (an empty name is the first, default one),
/// the chunk names its head set, `status` lists both, and a name the server does not serve
/// is a `bad_request` naming those it does.
#[test]
fn two_head_sets_serve_side_by_side_and_an_unknown_name_is_refused() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let tmp = TempDir::new("heads-two");
    two_tiny_checkpoints(tmp.path(), (5, 6));
    let (a, b) = (tmp.path().join("a.safetensors"), tmp.path().join("b.safetensors"));
    let ns = unique_namespace("heads");
    let (fa, fb) = (format!("arm-a={}", a.display()), format!("arm-b={}", b.display()));
    let flags = ["--checkpoint", &fa, "--checkpoint", &fb, "--max-batch", "4", "--batch-window", "300ms"];
    let _srv = tiny_server(&ns, &[&flags[..], &["--max-frame-age", "60000ms"]].concat(), tmp.path());
    let png = fixture("tiny").join("frame.png");
    let _cam = camera_on(&ns, &png, "30", tmp.path());

    let peer = Peer::new(&ns, "heads-status").unwrap();
    let status = ControlClient::new(&peer).unwrap().status(Duration::from_secs(10)).unwrap();
    let sets: Vec<(String, u64)> = status.head_sets().iter().map(|h| (h.name_text().to_string(), h.version)).collect();
    assert_eq!(sets, vec![("arm-a".to_string(), 1), ("arm-b".to_string(), 2)]);
    assert_eq!(status.live_version, 1, "the live_* fields are the default head set's");

    let asks = [("", 11u64, &a), ("arm-a", 12, &a), ("arm-b", 13, &b), ("arm-b", 14, &b)];
    let barrier = std::sync::Barrier::new(asks.len());
    let served: Vec<_> = std::thread::scope(|s| {
        let robots: Vec<_> = asks
            .iter()
            .enumerate()
            .map(|(i, (heads, seed, _))| {
                let (ns, barrier) = (&ns, &barrier);
                s.spawn(move || {
                    let peer = Peer::new(ns, &format!("robot{i}")).unwrap();
                    let mut c = PolicyClient::new(&peer).unwrap();
                    let mut q = ActQuery::new("open the drawer", &PROPRIO);
                    (q.heads, q.noise_seed) = (heads, Some(*seed));
                    barrier.wait();
                    c.request(&q, Duration::from_secs(60)).unwrap()
                })
            })
            .collect();
        robots.into_iter().map(|r| r.join().expect("robot thread")).collect()
    });
    for ((heads, seed, ck), r) in asks.iter().zip(&served) {
        assert_eq!(r.status, Status::Ok, "{heads}: {}", r.chunk.error_text());
        let name = if heads.is_empty() { "arm-a" } else { heads };
        assert_eq!(r.chunk.heads_text(), name);
        assert_eq!(r.chunk.checkpoint_version, if name == "arm-a" { 1 } else { 2 });
        assert_eq!(flat(&r.chunk), infer_bits(ck, &png, "open the drawer", *seed), "{heads}: not infer's chunk");
    }

    let mut c = PolicyClient::new(&peer).unwrap();
    let mut q = ActQuery::new("open the drawer", &PROPRIO);
    q.heads = "arm-c";
    let r = c.request(&q, Duration::from_secs(30)).unwrap();
    assert_eq!(r.status, Status::BadRequest);
    assert!(
        r.chunk.error_text().contains("'arm-c'") && r.chunk.error_text().contains("arm-a, arm-b"),
        "{}",
        r.chunk.error_text()
    );
    // A name no client library would send (bytes past the wire's rule) is refused the same way.
    let mut raw = ActRequest::zeroed();
    raw.set_instruction("open the drawer").unwrap();
    raw.set_proprio(&PROPRIO).unwrap();
    raw.heads[..5].copy_from_slice(b"a b/c");
    raw.heads_len = 5;
    let id = c.send_raw(raw).unwrap();
    let r = c.wait_for(id, Duration::from_secs(30)).unwrap();
    assert_eq!(r.status, Status::BadRequest, "{}", r.chunk.error_text());
    assert!(r.chunk.error_text().contains("heads"), "{}", r.chunk.error_text());
}

/// One head set is swapped while robots ask both, continuously: no request fails, the other
/// head set keeps its version throughout, and the swapped one serves the new checkpoint's
/// chunks once it is live.
#[test]
fn one_head_set_swaps_live_while_the_other_keeps_serving() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let tmp = TempDir::new("heads-swap");
    two_tiny_checkpoints(tmp.path(), (5, 6));
    let (a, b) = (tmp.path().join("a.safetensors"), tmp.path().join("b.safetensors"));
    let ns = unique_namespace("heads-swap");
    let (fa, fb) = (format!("arm-a={}", a.display()), format!("arm-b={}", a.display()));
    let flags = ["--checkpoint", &fa, "--checkpoint", &fb, "--max-batch", "2", "--max-frame-age", "60000ms"];
    let _srv = tiny_server(&ns, &flags, tmp.path());
    let png = fixture("tiny").join("frame.png");
    let _cam = camera_on(&ns, &png, "30", tmp.path());
    let stop = std::sync::atomic::AtomicBool::new(false);
    let swapped = std::thread::scope(|s| {
        let robots: Vec<_> = ["arm-a", "arm-b"]
            .into_iter()
            .map(|heads| {
                let (ns, stop) = (&ns, &stop);
                s.spawn(move || {
                    let peer = Peer::new(ns, &format!("robot-{heads}")).unwrap();
                    let mut c = PolicyClient::new(&peer).unwrap();
                    let mut seen = Vec::new();
                    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                        let mut q = ActQuery::new("push the red block left", &PROPRIO);
                        (q.heads, q.noise_seed) = (heads, Some(3));
                        let r = c.request(&q, Duration::from_secs(60)).unwrap();
                        assert_eq!(r.status, Status::Ok, "{heads}: {}", r.chunk.error_text());
                        seen.push((r.chunk.checkpoint_version, flat(&r.chunk)));
                    }
                    seen
                })
            })
            .collect();
        std::thread::sleep(Duration::from_millis(800));
        let peer = Peer::new(&ns, "swapper").unwrap();
        let ctl = ControlClient::new(&peer).unwrap();
        let out = ctl.swap_heads("arm-b", b.to_str().unwrap(), true, Duration::from_secs(60)).unwrap();
        let last = out.last.expect("a final answer");
        assert_eq!(last.status(), Some(Status::Ok), "{}", last.message_text());
        assert!(last.message_text().contains("arm-b"), "{}", last.message_text());
        std::thread::sleep(Duration::from_millis(800));
        stop.store(true, std::sync::atomic::Ordering::SeqCst);
        let seen: Vec<_> = robots.into_iter().map(|r| r.join().expect("robot thread")).collect();
        let status = ctl.status(Duration::from_secs(10)).unwrap();
        (seen, status)
    });
    let (seen, status) = swapped;
    let (on_a, on_b) = (&seen[0], &seen[1]);
    assert!(on_a.len() >= 3 && on_b.len() >= 3, "too few requests: {} and {}", on_a.len(), on_b.len());
    assert!(
        on_a.iter().all(|(v, _)| *v == 1),
        "arm-a changed version: {:?}",
        on_a.iter().map(|s| s.0).collect::<Vec<_>>()
    );
    let want_a = infer_bits(&a, &png, "push the red block left", 3);
    let want_b = infer_bits(&b, &png, "push the red block left", 3);
    assert!(on_a.iter().all(|(_, c)| *c == want_a), "arm-a's chunks changed during the other's swap");
    let versions: Vec<u64> = on_b.iter().map(|s| s.0).collect();
    assert_eq!(versions.first(), Some(&2));
    assert_eq!(versions.last(), Some(&3), "arm-b never served its new checkpoint: {versions:?}");
    assert!(versions.windows(2).all(|w| w[0] <= w[1]), "versions went back: {versions:?}");
    for (v, c) in on_b {
        assert_eq!(
            *c,
            if *v == 2 { want_a.clone() } else { want_b.clone() },
            "arm-b version {v}: not its checkpoint's chunk"
        );
    }
    let sets: Vec<(String, u64)> = status.head_sets().iter().map(|h| (h.name_text().to_string(), h.version)).collect();
    assert_eq!(sets, vec![("arm-a".to_string(), 1), ("arm-b".to_string(), 3)]);
    let swap = status.history().iter().find(|h| h.version == 3).expect("the swap's load record");
    assert_eq!(swap.heads_text(), "arm-b");
    assert_eq!(status.counters.responses_error, 0);
}

/// A client that keeps its four requests outstanding, each claiming the earliest possible
/// deadline, cannot hold another client back: the server gives every waiting client one step
/// per round, so the other's requests wait for at most one of the flooder's steps (here
/// 100 ms each), where earliest-deadline-first alone would serve the flooder until it stopped.
#[test]
fn a_flooding_client_cannot_hold_another_back_whatever_deadlines_it_claims() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let tmp = TempDir::new("heads-flood");
    let ns = unique_namespace("flood");
    let _srv = tiny_server(&ns, &["--test-step-delay", "100ms", "--max-frame-age", "60000ms"], tmp.path());
    let png = fixture("tiny").join("frame.png");
    let _cam = camera_on(&ns, &png, "30", tmp.path());
    let stop = std::sync::atomic::AtomicBool::new(false);
    let (flooded, waits) = std::thread::scope(|s| {
        let flooder = s.spawn(|| {
            let peer = Peer::new(&ns, "flooder").unwrap();
            let mut c = PolicyClient::new(&peer).unwrap();
            let mut q = ActQuery::new("wipe", &PROPRIO);
            q.deadline_ns = Some(1);
            let (mut answered, end) = (0, Instant::now() + Duration::from_secs(20));
            while !stop.load(std::sync::atomic::Ordering::SeqCst) && Instant::now() < end {
                while c.outstanding() < lmoe_schema::services::ACT_MAX_ACTIVE_PER_CLIENT {
                    c.send(&q).unwrap();
                }
                if let Some(r) = c.wait(Duration::from_millis(50), Duration::from_secs(60)).unwrap() {
                    assert_eq!(r.status, Status::Ok, "{}", r.chunk.error_text());
                    assert_eq!(r.chunk.deadline_missed, 1, "a deadline of 1 ns is always missed");
                    answered += 1;
                }
            }
            answered
        });
        std::thread::sleep(Duration::from_millis(500));
        let peer = Peer::new(&ns, "patient").unwrap();
        let mut c = PolicyClient::new(&peer).unwrap();
        let waits: Vec<Duration> = (0..5)
            .map(|_| {
                let mut q = ActQuery::new("open the drawer", &PROPRIO);
                q.deadline_ns = Some(monotonic_ns() + 60_000_000_000);
                let r = c.request(&q, Duration::from_secs(60)).unwrap();
                assert_eq!(r.status, Status::Ok, "{}", r.chunk.error_text());
                assert_eq!(r.chunk.deadline_missed, 0);
                r.round_trip()
            })
            .collect();
        stop.store(true, std::sync::atomic::Ordering::SeqCst);
        (flooder.join().expect("flooder"), waits)
    });
    assert!(flooded >= 5, "the flooder was served {flooded} times");
    // Its own step and at most one of the flooder's: 200 ms; 1.5 s leaves room for a busy
    // host, and is far below the 20 s earliest-deadline-first alone would give.
    let worst = waits.iter().max().copied().unwrap_or_default();
    assert!(worst < Duration::from_millis(1500), "a request waited {worst:?} behind the flooder: {waits:?}");
}

/// Within a round, requests are computed earliest deadline first, and a chunk sent after
/// its deadline says so and is counted, server-wide and for its head set.
#[test]
fn the_earliest_deadline_goes_first_and_misses_are_counted() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let tmp = TempDir::new("heads-edf");
    let ns = unique_namespace("edf");
    let _srv = tiny_server(&ns, &["--test-step-delay", "300ms", "--max-frame-age", "60000ms"], tmp.path());
    let png = fixture("tiny").join("frame.png");
    let _cam = camera_on(&ns, &png, "30", tmp.path());
    // One request occupies the inference thread; three more arrive while it computes.
    let busy_peer = Peer::new(&ns, "busy").unwrap();
    let mut busy = PolicyClient::new(&busy_peer).unwrap();
    let first = busy.send(&ActQuery::new("wipe", &PROPRIO)).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let now = monotonic_ns();
    let deadlines = [("late", now + 10_000_000_000), ("soon", now + 5_000_000_000), ("past", now + 1_000_000)];
    let peers: Vec<Peer> = deadlines.iter().map(|(n, _)| Peer::new(&ns, n).unwrap()).collect();
    let mut clients: Vec<PolicyClient<'_>> = peers.iter().map(|p| PolicyClient::new(p).unwrap()).collect();
    let ids: Vec<u64> = clients
        .iter_mut()
        .zip(&deadlines)
        .map(|(c, (_, d))| {
            let mut q = ActQuery::new("wipe", &PROPRIO);
            q.deadline_ns = Some(*d);
            c.send(&q).unwrap()
        })
        .collect();
    let r = busy.wait_for(first, Duration::from_secs(30)).unwrap();
    assert_eq!(r.status, Status::Ok);
    let replies: Vec<_> =
        clients.iter_mut().zip(&ids).map(|(c, id)| c.wait_for(*id, Duration::from_secs(30)).unwrap()).collect();
    let started: Vec<u64> = replies.iter().map(|r| r.chunk.stamps.server_received_ns).collect();
    // Computed in the order past, soon, late: the reverse of their arrival.
    assert!(started[2] < started[1] && started[1] < started[0], "not earliest deadline first: {started:?}");
    let missed: Vec<u32> = replies.iter().map(|r| r.chunk.deadline_missed).collect();
    assert_eq!(missed, vec![0, 0, 1], "only the 1 ms deadline is missed");
    let status = ControlClient::new(&busy_peer).unwrap().status(Duration::from_secs(10)).unwrap();
    assert_eq!((status.counters.deadline_requests, status.counters.deadline_misses), (3, 1));
    let set = status.head_sets()[0];
    assert_eq!((set.name_text(), set.requests, set.deadline_misses), ("default", 4, 1));
}

/// A reduced-precision backbone or heads are labelled on every chunk and in `status` (f32,
/// the default, too), and a live swap serves the new heads on the same backbone, converted
/// to the server's heads precision.
#[test]
fn the_backbones_and_heads_precisions_are_on_every_chunk_and_in_status() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let tmp = TempDir::new("heads-precision");
    let png = fixture("tiny").join("frame.png");
    two_tiny_checkpoints(tmp.path(), (5, 6));
    let ck = tmp.path().join("a.safetensors");
    use lmoe_schema::{PRECISION_F32, PRECISION_INT8};
    for (flags, code, heads) in [
        (&[][..], PRECISION_F32, PRECISION_F32),
        (&["--backbone-precision", "int8"][..], PRECISION_INT8, PRECISION_F32),
        (&["--heads-precision", "int8"][..], PRECISION_F32, PRECISION_INT8),
    ] {
        let ns = unique_namespace("precision");
        let _srv = tiny_server(&ns, &[flags, &["--max-frame-age", "60000ms"]].concat(), tmp.path());
        let _cam = camera_on(&ns, &png, "30", tmp.path());
        let peer = Peer::new(&ns, "labelled").unwrap();
        let r = PolicyClient::new(&peer)
            .unwrap()
            .request(&ActQuery::new("wipe", &PROPRIO), Duration::from_secs(30))
            .unwrap();
        assert_eq!(r.status, Status::Ok, "{}", r.chunk.error_text());
        assert_eq!((r.chunk.backbone_precision, r.chunk.heads_precision), (code, heads), "{flags:?}");
        let ctl = ControlClient::new(&peer).unwrap();
        let s = ctl.status(Duration::from_secs(10)).unwrap();
        assert_eq!((s.backbone_precision, s.head_sets()[0].precision), (code, heads), "{flags:?}");
        // A live swap with the mode on: the new heads serve on the same reduced backbone.
        let swapped = ctl.swap(ck.to_str().unwrap(), true, Duration::from_secs(60)).unwrap();
        assert_eq!(swapped.last.map(|l| l.status()), Some(Some(Status::Ok)), "{flags:?}");
        let mut q = ActQuery::new("wipe", &PROPRIO);
        q.noise_seed = Some(4);
        let r = PolicyClient::new(&peer).unwrap().request(&q, Duration::from_secs(30)).unwrap();
        let labels = (r.chunk.backbone_precision, r.chunk.heads_precision);
        assert_eq!((r.status, r.chunk.checkpoint_version, labels), (Status::Ok, 2, (code, heads)), "{flags:?}");
        let s = ctl.status(Duration::from_secs(10)).unwrap();
        assert_eq!(s.head_sets()[0].precision, heads, "the swapped heads, {flags:?}");
        if (code, heads) == (PRECISION_F32, PRECISION_F32) {
            assert_eq!(flat(&r.chunk), infer_bits(&ck, &png, "wipe", 4), "f32: the swapped heads' chunk is infer's");
        }
    }
}
