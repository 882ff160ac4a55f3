//! Shared pieces of the benchmarks: percentiles, child processes, the lmoe binary.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use serde_json::json;

/// Percentiles of nanosecond samples, reported in µs.
#[derive(Debug, Clone, Copy)]
pub struct Pct {
    pub n: u64,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Pct {
    pub fn of(ns: &[u64]) -> Self {
        let mut h = Histogram::<u64>::new_with_bounds(1, 3_600_000_000_000, 3).expect("static bounds");
        for &v in ns {
            let _ = h.record(v.max(1));
        }
        let us = |v: u64| v as f64 / 1e3;
        Self { n: h.len(), p50: us(h.value_at_quantile(0.5)), p99: us(h.value_at_quantile(0.99)), max: us(h.max()) }
    }
    pub fn json(&self) -> serde_json::Value {
        json!({"n": self.n, "p50_us": self.p50, "p99_us": self.p99, "max_us": self.max})
    }
}

/// The `lmoe` binary next to this benchmark (building it when missing).
pub fn lmoe_exe() -> Result<PathBuf, String> {
    let me = std::env::current_exe().map_err(|e| format!("current exe: {e}"))?;
    let dir = me.parent().ok_or("exe has no directory")?;
    let exe = dir.join("lmoe");
    if !exe.exists() {
        let release = dir.file_name().is_some_and(|n| n == "release");
        let mut c = Command::new(env!("CARGO"));
        c.args(["build", "-q", "-p", "lmoe", "--bin", "lmoe"]);
        if release {
            c.arg("--release");
        }
        let st = c.status().map_err(|e| format!("cargo build -p lmoe: {e}"))?;
        if !st.success() {
            return Err("building lmoe failed".into());
        }
    }
    Ok(exe)
}

/// A child killed on drop.
pub struct Kid(pub Child);

impl Drop for Kid {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Kid {
    pub fn terminate(&mut self, grace: Duration) {
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let end = Instant::now() + grace;
        while Instant::now() < end {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Start `lmoe serve --backbone tiny` (or `size`) in `ns` and wait until it answers.
pub fn start_server(ns: &str, backbone: &str, extra: &[&str]) -> Result<Kid, String> {
    let exe = lmoe_exe()?;
    let child = Command::new(exe)
        .args(["serve", "--namespace", ns, "--backbone", backbone])
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .map_err(|e| format!("starting lmoe serve: {e}"))?;
    let mut kid = Kid(child);
    let out = kid.0.stdout.take().ok_or("server stdout")?;
    let mut lines = BufReader::new(out).lines();
    loop {
        match lines.next() {
            Some(Ok(l)) if l.contains("ready") => break,
            Some(Ok(_)) => continue,
            _ => return Err("the server exited before it was ready".into()),
        }
    }
    std::thread::spawn(move || for _ in lines {});
    Ok(kid)
}

/// Spawn another lmoe binary subcommand with arguments.
pub fn spawn_lmoe(args: &[&str]) -> Result<Kid, String> {
    let child = Command::new(lmoe_exe()?)
        .args(args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .map_err(|e| format!("starting lmoe {}: {e}", args.first().unwrap_or(&"")))?;
    Ok(Kid(child))
}

/// utime + stime of a process in seconds (from /proc).
pub fn cpu_seconds(pid: u32) -> Result<f64, String> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).map_err(|e| format!("/proc/{pid}/stat: {e}"))?;
    let rest = s.rsplit_once(')').ok_or("bad stat")?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 =
        f[11].parse::<f64>().map_err(|e| e.to_string())? + f[12].parse::<f64>().map_err(|e| e.to_string())?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Ok(ticks / hz)
}

/// Resident set size of a process in MiB (from /proc).
pub fn rss_mib(pid: u32) -> Result<f64, String> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).map_err(|e| format!("/proc/{pid}/status: {e}"))?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:")).ok_or("no VmRSS")?;
    let kb: f64 = line
        .split_whitespace()
        .nth(1)
        .ok_or("bad VmRSS")?
        .parse()
        .map_err(|e: std::num::ParseFloatError| e.to_string())?;
    Ok(kb / 1024.0)
}
