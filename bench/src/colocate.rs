//! `lmoe-bench colocate`: does a policy server computing next to a robot driver wreck the
//! driver's real-time loop, and what do lmoe's placement options buy back?
//!
//! The driver stand-in is Debian's `cyclictest` (rt-tests): one thread waking every
//! `--interval-us` (1 kHz), its wake-up latency histogram. It runs alone, then beside `lmoe
//! serve` computing steps back to back (a client here publishes a 640x480 frame and asks for
//! its chunk, again and again), under each setting:
//!
//! - `defaults`: the server as it starts, the driver at normal priority;
//! - `compute-idle`: `serve --compute-priority idle` (its compute only takes CPU time the
//!   driver does not want), the driver at normal priority;
//! - `compute-pinned`: `serve --compute-cpus LAST --control-cpus LAST`, the driver pinned to
//!   the first CPU;
//! - `driver-fifo`: the server as it starts, the driver at SCHED_FIFO 80;
//! - `cgroup-1cpu`: the server in a cgroup of its own limited to one CPU's time (cgroup v1
//!   `cpu.cfs_quota_us` or v2 `cpu.max`), the driver at normal priority;
//! - `idle+fifo`: `serve --compute-priority idle` and the driver at SCHED_FIFO 80.
//!
//! For each: the driver's latency p50/p99/p99.9/max and the cycles that ran of those due,
//! and what the setting costs lmoe: its step time (the server's received-to-sent stamps) and
//! end to end, same run. Without cyclictest the driver is a periodic loop of this program's
//! own (`clock_nanosleep` to absolute deadlines), named as such in the results.

use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use lmoe_client::{monotonic_ns, Peer};
use serde::Serialize;

use crate::results::PctUs;
use crate::util::{host_label, pct_us, start_server, FrameAsker};

#[derive(clap::Args, Clone)]
pub struct ColocateArgs {
    /// Seconds of driver loop per setting.
    #[arg(long, default_value_t = 20)]
    pub seconds: u64,
    /// The driver's period in µs (1000: 1 kHz).
    #[arg(long, default_value_t = 1000)]
    pub interval_us: u64,
    /// The server's backbone (`default`: the full-size synthetic CLIP, whose steps keep the
    /// cores busy).
    #[arg(long, default_value = "default")]
    pub backbone: String,
    /// Only these settings (comma-separated names), after `alone`.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Write the result as JSON here, and its plot beside it (`.svg`).
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Driver {
    /// `cyclictest` or `own loop (no cyclictest)`.
    pub tool: String,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    pub cycles: u64,
    pub cycles_due: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub setting: String,
    pub server_flags: Vec<String>,
    pub driver_flags: Vec<String>,
    pub driver: Driver,
    /// The server's own time per step, and the client's end to end (none when alone).
    pub step: Option<PctUs>,
    pub end_to_end: Option<PctUs>,
    pub steps: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ColocateResult {
    pub host: String,
    pub seconds: u64,
    pub interval_us: u64,
    pub backbone: String,
    pub rows: Vec<Row>,
}

/// Latency percentiles from a histogram of 1 µs buckets (the last bucket collects overflows).
fn from_histogram(h: &[u64]) -> (f64, f64, f64, u64) {
    let total: u64 = h.iter().sum();
    let at = |q: f64| -> f64 {
        let want = (q * total as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (us, n) in h.iter().enumerate() {
            seen += n;
            if seen >= want {
                return us as f64;
            }
        }
        h.len() as f64
    };
    (at(0.5), at(0.99), at(0.999), total)
}

const HIST_US: usize = 100_000;

/// Run cyclictest for `seconds` with `flags`; `None` when it is not installed.
fn cyclictest(a: &ColocateArgs, flags: &[String]) -> Result<Option<Driver>, String> {
    let dur = format!("-D{}", a.seconds);
    let (interval, hist) = (format!("-i{}", a.interval_us), format!("-h{HIST_US}"));
    let out = match Command::new("cyclictest").args(["-t1", "-m", "-q", &interval, &dur, &hist]).args(flags).output() {
        Ok(o) => o,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("cyclictest: {e}")),
    };
    if !out.status.success() {
        return Err(format!("cyclictest {flags:?}: {}", String::from_utf8_lossy(&out.stderr).trim()));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut h = vec![0u64; HIST_US + 1];
    let mut max = 0.0;
    for line in text.lines() {
        if let Some(v) = line.strip_prefix("# Max Latencies:") {
            max = v.trim().parse::<f64>().unwrap_or(0.0);
        } else if let Some(v) = line.strip_prefix("# Histogram Overflows:") {
            h[HIST_US] += v.trim().parse::<u64>().unwrap_or(0);
        } else if !line.starts_with('#') {
            let mut it = line.split_whitespace();
            if let (Some(us), Some(n)) = (it.next(), it.next()) {
                if let (Ok(us), Ok(n)) = (us.parse::<usize>(), n.parse::<u64>()) {
                    if us < HIST_US {
                        h[us] += n;
                    }
                }
            }
        }
    }
    let (p50, p99, p999, cycles) = from_histogram(&h);
    let due = a.seconds * 1_000_000 / a.interval_us;
    Ok(Some(Driver {
        tool: "cyclictest".into(),
        p50_us: p50,
        p99_us: p99,
        p999_us: p999,
        max_us: max,
        cycles,
        cycles_due: due,
    }))
}

/// The fallback driver: this thread sleeps to absolute deadlines and records how late each
/// wake-up is (SCHED_FIFO `fifo` when given, pinned to `cpu` when given).
fn own_loop(a: &ColocateArgs, fifo: Option<i32>, cpu: Option<usize>) -> Result<Driver, String> {
    let (seconds, interval) = (a.seconds, a.interval_us);
    std::thread::spawn(move || -> Result<Driver, String> {
        if let Some(c) = cpu {
            lmoe_client::wait::pin_current_thread(c).map_err(|e| e.to_string())?;
        }
        if let Some(p) = fifo {
            let param = libc::sched_param { sched_priority: p };
            // SAFETY: this thread, a valid sched_param.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
                return Err(format!("SCHED_FIFO {p}: {}", std::io::Error::last_os_error()));
            }
        }
        let mut h = vec![0u64; HIST_US + 1];
        let (mut max, mut next) = (0u64, monotonic_ns() + interval * 1000);
        let end = monotonic_ns() + seconds * 1_000_000_000;
        let mut cycles = 0;
        while next < end {
            let ts = libc::timespec { tv_sec: (next / 1_000_000_000) as i64, tv_nsec: (next % 1_000_000_000) as i64 };
            // SAFETY: clock_nanosleep reads `ts`; no remainder is asked for (absolute time).
            unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
            let late = monotonic_ns().saturating_sub(next) / 1000;
            h[(late as usize).min(HIST_US)] += 1;
            max = max.max(late);
            cycles += 1;
            // As cyclictest does: the next deadline one period on, skipping those already past.
            next += interval * 1000;
            while next < monotonic_ns() {
                next += interval * 1000;
            }
        }
        let (p50, p99, p999, _) = from_histogram(&h);
        Ok(Driver {
            tool: "own loop (no cyclictest)".into(),
            p50_us: p50,
            p99_us: p99,
            p999_us: p999,
            max_us: max as f64,
            cycles,
            cycles_due: seconds * 1_000_000 / interval,
        })
    })
    .join()
    .map_err(|_| "the driver loop panicked".to_string())?
}

/// The driver under `fifo` priority on `cpu`: cyclictest, else the own loop.
fn driver(a: &ColocateArgs, fifo: Option<i32>, cpu: Option<usize>) -> Result<(Driver, Vec<String>), String> {
    let mut flags = Vec::new();
    if let Some(p) = fifo {
        flags.push(format!("-p{p}"));
    }
    if let Some(c) = cpu {
        flags.push(format!("-a{c}"));
    }
    match cyclictest(a, &flags)? {
        Some(d) => Ok((d, flags)),
        None => Ok((own_loop(a, fifo, cpu)?, flags)),
    }
}

/// Requests back to back until `stop`: (server time, end to end) ns of each.
fn load(ns: String, stop: Arc<AtomicBool>) -> Result<(Vec<u64>, Vec<u64>), String> {
    let peer = Peer::new(&ns, "bench-colocate").map_err(|e| e.to_string())?;
    let mut asker = FrameAsker::new(&peer, (640, 480))?;
    let (mut own, mut e2e) = (Vec::new(), Vec::new());
    let mut seed = 0u64;
    while !stop.load(Ordering::SeqCst) {
        let (o, e) = asker
            .ask("pick up the red block and place it in the bowl", &[0.0; 7], seed)
            .map_err(|e| format!("load: {e}"))?;
        own.push(o);
        e2e.push(e);
        seed += 1;
    }
    Ok((own, e2e))
}

/// A cgroup for the server limited to one CPU's time; `None` where cgroups cannot be made.
struct Cgroup(PathBuf);

impl Cgroup {
    fn one_cpu(pid: u32) -> Result<Self, String> {
        let name = format!("lmoe-bench-{}", std::process::id());
        let v2 = PathBuf::from("/sys/fs/cgroup/cgroup.controllers");
        let (dir, limit) = if v2.exists() && std::fs::read_to_string(&v2).unwrap_or_default().contains("cpu") {
            (PathBuf::from("/sys/fs/cgroup").join(&name), ("cpu.max", "100000 100000"))
        } else {
            (PathBuf::from("/sys/fs/cgroup/cpu").join(&name), ("cpu.cfs_quota_us", "100000"))
        };
        std::fs::create_dir_all(&dir)
            .map_err(|e| format!("cgroup {}: {e} (root or a delegated cgroup needed)", dir.display()))?;
        let g = Cgroup(dir);
        let w = |f: &str, v: &str| std::fs::write(g.0.join(f), v).map_err(|e| format!("cgroup {f}: {e}"));
        if limit.0 == "cpu.cfs_quota_us" {
            w("cpu.cfs_period_us", "100000")?;
        }
        w(limit.0, limit.1)?;
        w("cgroup.procs", &pid.to_string())?;
        Ok(g)
    }
}

impl Drop for Cgroup {
    fn drop(&mut self) {
        // Its processes have exited (or move back to the root) before the directory goes.
        let _ = std::fs::remove_dir(&self.0);
    }
}

/// The CPUs this process may run on (`Cpus_allowed_list` of /proc/self/status).
fn allowed_cpus() -> Vec<usize> {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let list = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap_or("").trim().to_string();
    let mut out = Vec::new();
    for part in list.split(',').filter(|p| !p.is_empty()) {
        let (a, b) = part.split_once('-').unwrap_or((part, part));
        if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
            out.extend(a..=b);
        }
    }
    out
}

struct Setting {
    name: &'static str,
    server: Vec<String>,
    fifo: Option<i32>,
    driver_cpu: Option<usize>,
    cgroup: bool,
}

pub fn colocate(a: &ColocateArgs) -> Result<ColocateResult, String> {
    let host = host_label();
    let cpus = allowed_cpus();
    let (first, last) = (*cpus.first().ok_or("no CPUs")?, *cpus.last().ok_or("no CPUs")?);
    println!(
        "colocate: a {} µs driver loop for {} s per setting, beside lmoe serve --backbone {} computing back to back; host: {host}",
        a.interval_us, a.seconds, a.backbone
    );
    let settings = [
        Setting { name: "defaults", server: vec![], fifo: None, driver_cpu: None, cgroup: false },
        Setting {
            name: "compute-idle",
            server: vec!["--compute-priority".into(), "idle".into()],
            fifo: None,
            driver_cpu: None,
            cgroup: false,
        },
        Setting {
            name: "compute-pinned",
            server: vec!["--compute-cpus".into(), last.to_string(), "--control-cpus".into(), last.to_string()],
            fifo: None,
            driver_cpu: Some(first),
            cgroup: false,
        },
        Setting { name: "driver-fifo", server: vec![], fifo: Some(80), driver_cpu: None, cgroup: false },
        Setting { name: "cgroup-1cpu", server: vec![], fifo: None, driver_cpu: None, cgroup: true },
        Setting {
            name: "idle+fifo",
            server: vec!["--compute-priority".into(), "idle".into()],
            fifo: Some(80),
            driver_cpu: None,
            cgroup: false,
        },
    ];
    let mut rows = Vec::new();
    let (alone, flags) = driver(a, None, None)?;
    print_row("alone", &alone, None, None);
    rows.push(Row {
        setting: "alone".into(),
        server_flags: vec![],
        driver_flags: flags,
        driver: alone,
        step: None,
        end_to_end: None,
        steps: 0,
    });
    for s in settings.iter().filter(|s| a.only.is_empty() || a.only.iter().any(|o| o == s.name)) {
        let ns = format!("benchcoloc{}-{}", std::process::id(), rows.len());
        let extra: Vec<&str> = s.server.iter().map(String::as_str).collect();
        let mut server = start_server(&ns, &a.backbone, &extra)?;
        let _cgroup = match s.cgroup {
            true => match Cgroup::one_cpu(server.child.id()) {
                Ok(g) => Some(g),
                Err(e) => {
                    println!("{:<16} skipped: {e}", s.name);
                    server.stop(Duration::from_secs(10));
                    continue;
                }
            },
            false => None,
        };
        let stop = Arc::new(AtomicBool::new(false));
        let (n2, s2) = (ns.clone(), stop.clone());
        let loader = std::thread::spawn(move || load(n2, s2));
        // Let the load reach its steady state (the first steps warm caches) before measuring.
        std::thread::sleep(Duration::from_secs(3));
        let measured = driver(a, s.fifo, s.driver_cpu);
        stop.store(true, Ordering::SeqCst);
        let loaded = loader.join().map_err(|_| "the load thread panicked".to_string())?;
        server.stop(Duration::from_secs(10));
        let (d, flags) = measured?;
        let (own, e2e) = loaded?;
        let (step, end) = (pct_us(&own), pct_us(&e2e));
        print_row(s.name, &d, Some(&step), Some(&end));
        rows.push(Row {
            setting: s.name.into(),
            server_flags: s.server.clone(),
            driver_flags: flags,
            driver: d,
            step: Some(step.into()),
            end_to_end: Some(end.into()),
            steps: own.len() as u64,
        });
    }
    let res =
        ColocateResult { host, seconds: a.seconds, interval_us: a.interval_us, backbone: a.backbone.clone(), rows };
    if let Some(p) = &a.json {
        let j = serde_json::to_string_pretty(&res).map_err(|e| e.to_string())?;
        std::fs::write(p, j + "\n").map_err(|e| format!("{}: {e}", p.display()))?;
        let labels: Vec<String> = res.rows.iter().map(|r| r.setting.clone()).collect();
        let col = |f: fn(&Driver) -> f64| res.rows.iter().map(|r| f(&r.driver).max(1.0)).collect::<Vec<f64>>();
        let chart = lmoe_tools::svg::bars(
            &format!("driver wake-up latency at {} µs, {}", a.interval_us, res.host),
            "µs (log)",
            &labels,
            &[
                ("p50", col(|d| d.p50_us)),
                ("p99", col(|d| d.p99_us)),
                ("p99.9", col(|d| d.p999_us)),
                ("max", col(|d| d.max_us)),
            ],
            true,
        );
        let svg = p.with_extension("svg");
        std::fs::write(&svg, chart.svg()).map_err(|e| format!("{}: {e}", svg.display()))?;
    }
    Ok(res)
}

fn print_row(name: &str, d: &Driver, step: Option<&lmoe_tools::pct::Pcts>, e2e: Option<&lmoe_tools::pct::Pcts>) {
    let lmoe = match (step, e2e) {
        (Some(s), Some(e)) => {
            format!("lmoe step p50 {:.0} ms, e2e p50 {:.0} ms p99 {:.0} ms", s.p50 / 1e3, e.p50 / 1e3, e.p99 / 1e3)
        }
        _ => "no server".into(),
    };
    println!(
        "{name:<16} driver p50 {:>6.0} µs  p99 {:>6.0} µs  p99.9 {:>6.0} µs  max {:>6.0} µs  cycles {}/{}  | {lmoe}",
        d.p50_us, d.p99_us, d.p999_us, d.max_us, d.cycles, d.cycles_due
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_percentiles_count_every_cycle() {
        let mut h = vec![0u64; 1001];
        h[10] = 900;
        h[50] = 99;
        h[900] = 1;
        let (p50, p99, p999, n) = from_histogram(&h);
        assert_eq!((p50, p99, p999, n), (10.0, 50.0, 50.0, 1000));
        h[1000] = 9; // overflows land in the last bucket
        let (_, _, p999, n) = from_histogram(&h);
        assert_eq!((p999, n), (1000.0, 1009));
    }
}
