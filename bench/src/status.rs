//! `lmoe-bench status`: how fast `lmoe status` is answered while the server computes steps
//! back to back (a robot always has a request waiting), against the same server idle.

use std::time::{Duration, Instant};

use clap::Args;
use lmoe_client::{ControlClient, Peer};

use crate::results::StatusResult;
use crate::util::{pct_us, spawn_lmoe, start_server, ModelSize, Pcts};

#[derive(Args, Debug, Clone)]
pub struct StatusArgs {
    /// Model size: `default` (the ViT-B/16 shapes) or `tiny`.
    #[arg(long, value_parser = crate::util::served_size(), default_value_t = ModelSize::Default)]
    pub size: ModelSize,
    /// Status calls per phase.
    #[arg(long, default_value_t = 50)]
    pub calls: usize,
    /// Pause between calls: 50 calls 150 ms apart span about five default-size steps.
    #[arg(long, default_value_t = 150)]
    pub gap_ms: u64,
    #[arg(long, default_value = "bench/results/status.json")]
    pub out: std::path::PathBuf,
}

fn calls(ctl: &ControlClient, n: usize, gap: Duration) -> Result<(Pcts, u64), String> {
    let mut ns = Vec::with_capacity(n);
    let mut ok = 0;
    for _ in 0..n {
        let t = Instant::now();
        let s = ctl.status(Duration::from_secs(10)).map_err(|e| e.to_string())?;
        ns.push(t.elapsed().as_nanos() as u64);
        ok = s.counters.responses_ok;
        std::thread::sleep(gap);
    }
    Ok((pct_us(&ns), ok))
}

pub fn status(a: &StatusArgs) -> Result<(), String> {
    let ns = format!("bench-status-{}", std::process::id());
    let mut server = start_server(&ns, a.size.name(), &[])?;
    let peer = Peer::new(&ns, "bench-status").map_err(|e| e.to_string())?;
    let ctl = ControlClient::new(&peer).map_err(|e| e.to_string())?;
    let gap = Duration::from_millis(a.gap_ms);
    let (idle, _) = calls(&ctl, a.calls, gap)?;
    let mut camera = spawn_lmoe(&["camera", "--namespace", &ns, "--fps", "30"])?;
    let mut robot = spawn_lmoe(&["robot", "--namespace", &ns, "--timeout", "60000ms"])?;
    // Wait for the first chunk: from then on the robot always has a request waiting.
    let end = Instant::now() + Duration::from_secs(120);
    while ctl.status(Duration::from_secs(10)).map_err(|e| e.to_string())?.counters.responses_ok == 0 {
        if Instant::now() > end {
            return Err("no chunk within 120 s".into());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let ok0 = ctl.status(Duration::from_secs(10)).map_err(|e| e.to_string())?.counters.responses_ok;
    let t = Instant::now();
    let (busy, ok1) = calls(&ctl, a.calls, gap)?;
    let steps = ok1 - ok0;
    let secs = t.elapsed().as_secs_f64();
    robot.stop(Duration::from_secs(60));
    camera.stop(Duration::from_secs(5));
    server.stop(Duration::from_secs(10));
    println!(
        "status latency, {} size: idle p50 {:.0} / p99 {:.0} us; computing p50 {:.0} / p99 {:.0} us ({} steps in {:.1} s meanwhile)",
        a.size, idle.p50, idle.p99, busy.p50, busy.p99, steps, secs
    );
    let j = StatusResult {
        size: a.size.to_string(),
        idle: idle.into(),
        computing: busy.into(),
        steps_meanwhile: steps,
        seconds: secs,
    };
    if let Some(d) = a.out.parent() {
        std::fs::create_dir_all(d).map_err(|e| e.to_string())?;
    }
    std::fs::write(&a.out, serde_json::to_string_pretty(&j).map_err(|e| e.to_string())?)
        .map_err(|e| format!("{}: {e}", a.out.display()))
}
