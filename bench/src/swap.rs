//! Live-swap benchmark: step latency inside swap windows against steady state in the same
//! run, time from a swap request to the first response on the new version, and the
//! server's RSS before, during and after the swaps.

use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use lmoe_client::{monotonic_ns, ControlClient, Peer};
use lmoe_schema::Status;

use crate::results::{LedgerLine, PctMs, RssMib, SpanMs, SwapResult};
use crate::util::{lmoe_exe, pct_us, rss_mib, spawn_lmoe, start_server, Kid, ModelSize};

#[derive(clap::Args, Clone)]
pub struct SwapArgs {
    /// tiny (many requests: percentiles) or default (ViT-B/16: RSS of real-size heads).
    #[arg(long, value_parser = crate::util::served_size(), default_value_t = ModelSize::Tiny)]
    pub size: ModelSize,
    #[arg(long, default_value_t = 6)]
    pub swaps: usize,
    /// Steady-state seconds before the swaps (and after them).
    #[arg(long, default_value_t = 8.0)]
    pub steady_s: f64,
    /// Pause between swaps, seconds.
    #[arg(long, default_value_t = 1.0)]
    pub gap_s: f64,
}

pub fn swap(a: &SwapArgs) -> Result<SwapResult, String> {
    // The server's --backbone and make-checkpoint's --config both name the size.
    let (backbone, config) = (a.size.name(), a.size.name());
    let dir = std::env::temp_dir().join(format!("lmoe-bench-swap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let exe = lmoe_exe()?;
    for (name, seed) in [("a.safetensors", "21"), ("b.safetensors", "22")] {
        let st = Command::new(&exe)
            .args(["make-checkpoint", "--config", config, "--seed", seed, "--out"])
            .arg(dir.join(name))
            .stdout(Stdio::null())
            .status()
            .map_err(|e| e.to_string())?;
        if !st.success() {
            return Err("make-checkpoint failed".into());
        }
    }
    let heads_mib = std::fs::metadata(dir.join("a.safetensors")).map_err(|e| e.to_string())?.len() as f64 / 1048576.0;
    let ns = format!("benchswap{}", std::process::id());
    let mut server = start_server(&ns, backbone, &["--checkpoint-dir", dir.to_str().unwrap_or(".")])?;
    let pid = server.child.id();
    // RSS sampler.
    let samples: Arc<Mutex<Vec<(u64, f64)>>> = Arc::default();
    let done = Arc::new(AtomicBool::new(false));
    let (s2, d2) = (samples.clone(), done.clone());
    let sampler = std::thread::spawn(move || {
        while !d2.load(Ordering::SeqCst) {
            if let Ok(r) = rss_mib(pid) {
                s2.lock().unwrap_or_else(|p| p.into_inner()).push((monotonic_ns(), r));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    });
    let mut camera = spawn_lmoe(&["camera", "--namespace", &ns, "--fps", "30"])?;
    std::thread::sleep(Duration::from_millis(500));
    let ledger = dir.join("ledger.jsonl");
    let robot = Command::new(&exe)
        .args(["robot", "--namespace", &ns, "--ledger"])
        .arg(&ledger)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .map_err(|e| e.to_string())?;
    let mut robot = Kid::new("robot", robot);
    std::thread::sleep(Duration::from_secs_f64(a.steady_s));
    let before_end = monotonic_ns();
    let peer = Peer::new(&ns, "bench-swap").map_err(|e| e.to_string())?;
    let ctl = ControlClient::new(&peer).map_err(|e| e.to_string())?;
    let mut windows = Vec::new();
    for i in 0..a.swaps {
        let name = if i % 2 == 0 { "b.safetensors" } else { "a.safetensors" };
        let t0 = monotonic_ns();
        let out = ctl.swap(name, true, Duration::from_secs(300)).map_err(|e| e.to_string())?;
        let t1 = monotonic_ns();
        let last = out.last.ok_or("no final swap answer")?;
        if last.status() != Some(Status::Ok) {
            return Err(format!("swap {i} failed: {}", last.message_text()));
        }
        windows.push((t0, t1, last.live_version));
        std::thread::sleep(Duration::from_secs_f64(a.gap_s));
    }
    let after_start = monotonic_ns();
    std::thread::sleep(Duration::from_secs_f64(a.steady_s));
    robot.stop(Duration::from_secs(60));
    camera.stop(Duration::from_secs(5));
    done.store(true, Ordering::SeqCst);
    let _ = sampler.join();
    server.stop(Duration::from_secs(10));
    let text = std::fs::read_to_string(&ledger).map_err(|e| format!("ledger: {e}"))?;
    let _ = std::fs::remove_dir_all(&dir);

    let (mut steady, mut during, mut failed) = (vec![], vec![], 0);
    let mut first_on: Vec<Option<u64>> = vec![None; windows.len()];
    for l in text.lines() {
        let v = LedgerLine::parse(l)?;
        if !v.is_ok() {
            failed += 1;
            continue;
        }
        let s = v.stamps_ns;
        let (recv, sent) = (s[3], s[8]);
        let step = s[7] - s[3];
        let version = v.checkpoint_version;
        // In a swap window when the step overlapped a load.
        if windows.iter().any(|(t0, t1, _)| recv <= *t1 && sent >= *t0) {
            during.push(step);
        } else {
            steady.push(step);
        }
        for (k, (t0, _, ver)) in windows.iter().enumerate() {
            if version == *ver && first_on[k].is_none() {
                first_on[k] = Some(sent.saturating_sub(*t0));
            }
        }
    }
    let (ps, pd) = (pct_us(&steady), pct_us(&during));
    let to_first: Vec<u64> = first_on.iter().flatten().copied().collect();
    let pf = pct_us(&to_first);
    let pl = pct_us(&windows.iter().map(|(t0, t1, _)| t1 - t0).collect::<Vec<_>>());
    let rss = samples.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let max_in = |a: u64, b: u64| rss.iter().filter(|(t, _)| *t >= a && *t <= b).map(|(_, r)| *r).fold(0.0, f64::max);
    let first_swap = windows.first().map_or(before_end, |w| w.0);
    let rss_before = max_in(0, first_swap);
    let rss_during = max_in(first_swap, after_start);
    let rss_after = rss.last().map_or(0.0, |x| x.1);
    println!("live swap, {} size, {} swaps, heads {:.1} MiB per checkpoint file", a.size, a.swaps, heads_mib);
    println!(
        "{:<34} {:>6} {:>10} {:>10} {:>10}",
        "server step (received -> denoised)", "n", "p50 ms", "p99 ms", "max ms"
    );
    for (n, p) in [("steady state", ps), ("overlapping a swap", pd)] {
        println!("{:<34} {:>6} {:>10.2} {:>10.2} {:>10.2}", n, p.n, p.p50 / 1e3, p.p99 / 1e3, p.max / 1e3);
    }
    println!("swap window / steady: p50 {:.2}x, p99 {:.2}x", pd.p50 / ps.p50.max(1e-9), pd.p99 / ps.p99.max(1e-9));
    println!("swap request -> live (load, checks, warm-up): p50 {:.1} ms, max {:.1} ms", pl.p50 / 1e3, pl.max / 1e3);
    println!(
        "swap request -> first response on the new version: p50 {:.1} ms, max {:.1} ms ({} swaps)",
        pf.p50 / 1e3,
        pf.max / 1e3,
        pf.n
    );
    println!(
        "server RSS: before {rss_before:.0} MiB, peak during swaps {rss_during:.0} MiB (+{:.0}), after {rss_after:.0} MiB; {failed} failed responses",
        rss_during - rss_before
    );
    let ms = |p: &lmoe_tools::pct::Pcts| PctMs { n: p.n, p50: p.p50 / 1e3, p99: p.p99 / 1e3 };
    let span = |p: &lmoe_tools::pct::Pcts| SpanMs { n: p.n, p50: p.p50 / 1e3, max: p.max / 1e3 };
    Ok(SwapResult {
        size: a.size.to_string(),
        swaps: a.swaps,
        heads_mib,
        failed_responses: failed,
        steady_ms: ms(&ps),
        during_swap_ms: ms(&pd),
        p99_ratio: pd.p99 / ps.p99.max(1e-9),
        swap_to_live_ms: span(&pl),
        swap_to_first_response_ms: span(&pf),
        rss_mib: RssMib { before: rss_before, during_peak: rss_during, after: rss_after },
    })
}
