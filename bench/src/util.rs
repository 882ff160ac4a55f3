//! Shared pieces of the benchmarks: starting lmoe processes, /proc readings, and the
//! percentile and child-process types of `lmoe_tools`.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

pub use lmoe_tools::child::{lmoe_exe, Kid};
pub use lmoe_tools::pct::Pcts;

/// A command's trimmed standard output, empty when it cannot run (for labels such as the
/// commit, never for results).
pub fn sh(cmd: &str, args: &[&str]) -> String {
    Command::new(cmd)
        .args(args)
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

/// A path as a command-line argument (the benchmarks' paths are UTF-8).
pub fn p(path: &std::path::Path) -> &str {
    path.to_str().expect("UTF-8 paths")
}

/// Percentiles in µs of nanosecond samples.
pub fn pct_us(ns: &[u64]) -> Pcts {
    lmoe_tools::pct::Samples::of(ns.iter().copied()).us()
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
    let mut kid = Kid::new("server", child);
    let out = kid.child.stdout.take().ok_or("server stdout")?;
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
        // Zenoh warns about the bridges' chosen configuration (no gossip, no scouting).
        .env("RUST_LOG", "warn,zenoh=error")
        .stdout(Stdio::null())
        .spawn()
        .map_err(|e| format!("starting lmoe {}: {e}", args.first().unwrap_or(&"")))?;
    Ok(Kid::new(args.first().copied().unwrap_or("lmoe"), child))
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

/// Wait for a child to exit and return the CPU seconds (user + system) it used: the growth
/// of this process's reaped-children accounting across the wait (a process's /proc entry is
/// gone once it exits). The benchmark reaps one child at a time.
pub fn reap_cpu_seconds(child: &mut std::process::Child) -> Result<f64, String> {
    fn children() -> f64 {
        // SAFETY: all-zero bytes are a valid rusage (integers and timevals).
        let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: getrusage only writes the rusage it is given, which lives on this stack.
        unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut ru) };
        let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        secs(ru.ru_utime) + secs(ru.ru_stime)
    }
    let before = children();
    child.wait().map_err(|e| format!("waiting for child {}: {e}", child.id()))?;
    Ok(children() - before)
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

pub use lmoe_model::ModelSize;

/// The sizes a `--size` flag of the serving benchmarks takes: `default` (the ViT-B/16 shapes)
/// and `tiny`.
pub const SERVED_SIZES: &[ModelSize] = &[ModelSize::Default, ModelSize::Tiny];

/// The value parser of those flags.
pub fn served_size() -> impl clap::builder::TypedValueParser<Value = ModelSize> {
    lmoe_tools::flags::one_of(SERVED_SIZES, ModelSize::name)
}

/// `--reference` and `--python`: the PyTorch reference a benchmark runs in the same
/// invocation, so its figures and lmoe's share the machine's state.
#[derive(clap::Args, Debug, Clone)]
pub struct ReferenceArgs {
    /// A PyTorch implementation of docs/model.md to time beside lmoe (default:
    /// `$LMOE_REFERENCE`; none given, or `none`: no PyTorch comparison in this run).
    #[arg(long, env = "LMOE_REFERENCE")]
    pub reference: Option<String>,
    /// Python interpreter with torch for the reference.
    #[arg(long, default_value = "python3")]
    pub python: String,
}

impl ReferenceArgs {
    /// The script to run, or `None` after printing why there is no comparison this run.
    pub fn script(&self) -> Option<std::path::PathBuf> {
        let Some(reference) = self.reference.clone() else {
            println!("reference: none given (--reference or $LMOE_REFERENCE); no PyTorch comparison in this run");
            return None;
        };
        if reference == "none" {
            println!("reference: skipped (--reference none)");
            return None;
        }
        let path = std::path::PathBuf::from(&reference);
        if !path.exists() {
            println!("reference: {} not found; no PyTorch comparison in this run", path.display());
            return None;
        }
        let has_torch = std::process::Command::new(&self.python)
            .args(["-c", "import torch"])
            .output()
            .is_ok_and(|o| o.status.success());
        if !has_torch {
            println!("reference: '{}' has no torch; no PyTorch comparison in this run", self.python);
            return None;
        }
        Some(path)
    }
}

/// Peak resident set size of this process (VmHWM), in MiB.
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

pub use lmoe_tools::host::label as host_label;

/// `n` `lmoe robot` processes on `ns` for `seconds`, robot `i` with `extra(i)` flags
/// besides `--json --duration`; their reports, in order.
pub fn run_robots(
    ns: &str,
    n: usize,
    seconds: f64,
    extra: impl Fn(usize) -> Vec<String>,
) -> Result<Vec<lmoe_tools::robot::RobotReport>, String> {
    let exe = lmoe_exe()?;
    let kids: Vec<_> = (0..n)
        .map(|i| {
            Command::new(&exe)
                .args(["robot", "--namespace", ns, "--json", "--duration", &format!("{seconds}s")])
                .args(extra(i))
                .env("RUST_LOG", "error")
                .stdout(Stdio::piped())
                .spawn()
        })
        .collect::<Result<_, _>>()
        .map_err(|e| e.to_string())?;
    kids.into_iter()
        .map(|k| {
            let o = k.wait_with_output().map_err(|e| e.to_string())?;
            lmoe_tools::robot::RobotReport::from_output(&String::from_utf8_lossy(&o.stdout))
        })
        .collect()
}

/// The median of `v` (the upper one of an even count); 0 for none.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

/// A camera and a robot in one process: publish a frame, ask for a chunk on exactly that
/// frame (the shared-memory path the openpi and colocate benches measure against).
pub struct FrameAsker<'p> {
    cam: lmoe_client::CameraPublisher,
    client: lmoe_client::PolicyClient<'p>,
    geom: lmoe_client::FrameGeometry,
    pixels: Vec<u8>,
}

impl<'p> FrameAsker<'p> {
    /// Ports in `peer`'s namespace for `w` x `h` RGB frames of a fixed pattern.
    pub fn new(peer: &'p lmoe_client::Peer, (w, h): (u32, u32)) -> Result<Self, String> {
        let geom = lmoe_client::FrameGeometry::packed(w, h, lmoe_schema::PixelFormat::Rgb8);
        let cam = lmoe_client::CameraPublisher::new(peer, geom.bytes()).map_err(|e| e.to_string())?;
        let client = lmoe_client::PolicyClient::new(peer).map_err(|e| e.to_string())?;
        let pixels = (0..geom.bytes()).map(|i| (i * 31 % 251) as u8).collect();
        Ok(Self { cam, client, geom, pixels })
    }

    /// One request: (the server's own time, end to end from before the publish), ns.
    pub fn ask(&mut self, instruction: &str, proprio: &[f32], seed: u64) -> Result<(u64, u64), String> {
        let t0 = lmoe_client::monotonic_ns();
        let pixels = &self.pixels;
        let p = self
            .cam
            .publish(self.geom, None, |buf| {
                for (d, s) in buf.iter_mut().zip(pixels) {
                    d.write(*s);
                }
            })
            .map_err(|e| e.to_string())?;
        let mut q = lmoe_client::ActQuery::new(instruction, proprio);
        q.frame = lmoe_schema::FrameSelector::AtLeast(p.sequence);
        q.noise_seed = Some(seed);
        let r = self.client.request(&q, std::time::Duration::from_secs(60)).map_err(|e| e.to_string())?;
        if r.status != lmoe_schema::Status::Ok {
            return Err(format!("{}: {}", r.status.name(), r.chunk.error_text()));
        }
        let s = &r.chunk.stamps;
        Ok((s.response_sent_ns.saturating_sub(s.server_received_ns), r.received_ns.saturating_sub(t0)))
    }
}

/// A TCP port on loopback that was free a moment ago.
pub fn free_port() -> Result<u16, String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    Ok(l.local_addr().map_err(|e| e.to_string())?.port())
}

/// `f` once to warm up, then `runs` timed calls: their median and minimum.
pub fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> (std::time::Duration, std::time::Duration) {
    f();
    let mut v: Vec<std::time::Duration> = (0..runs.max(1))
        .map(|_| {
            let t = std::time::Instant::now();
            std::hint::black_box(f());
            t.elapsed()
        })
        .collect();
    v.sort();
    (v[v.len() / 2], v[0])
}
