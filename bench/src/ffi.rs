//! `lmoe-bench c-camera`: publish -> server-visible latency of frames from the C ABI's
//! example camera (`client/ffi/examples/camera.c --raw`: a still copied from a driver's
//! buffer by `lmoe_camera_publish_copy`) next to the Rust camera (`lmoe camera --source
//! STILL.png`, the same pixels copied in by the Rust client), both separate processes doing
//! the same work per frame and feeding the same event-woken receiver on the server's own
//! ports, alternated in one run. The goal is equal within noise: the C path is the Rust
//! client behind a function call.

use std::path::PathBuf;
use std::process::{Command, Stdio};

use crate::transport::{collect, parse_sizes, spawn_sink, SinkMode};
use crate::util::{lmoe_exe, pct_us, Kid, Pcts};

#[derive(clap::Args)]
pub struct CCameraArgs {
    /// Frames measured per size, camera and round.
    #[arg(long, default_value_t = 1000)]
    pub frames: usize,
    /// Publish rate (frames per second).
    #[arg(long, default_value_t = 250.0)]
    pub rate: f64,
    /// Frame sizes WIDTHxHEIGHT (3 bytes per pixel).
    #[arg(long, default_value = "640x480,1920x1080")]
    pub sizes: String,
    /// Rounds; each runs the C camera, then the Rust camera.
    #[arg(long, default_value_t = 2)]
    pub rounds: usize,
    /// Also write the rows as JSON here.
    #[arg(long)]
    pub json_out: Option<PathBuf>,
}

/// One size, one camera, one round.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CCameraRow {
    pub width: u32,
    pub height: u32,
    pub camera: &'static str,
    pub round: usize,
    pub latency: crate::results::PctUs,
}

/// The same still as PNG (for `lmoe camera`) and raw RGB (for the C camera).
struct Still {
    png: PathBuf,
    raw: PathBuf,
}

fn still(w: u32, h: u32) -> Result<Still, String> {
    let dir = std::env::temp_dir().join(format!("lmoe-bench-ccam-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let img =
        image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x ^ y) % 256) as u8]));
    let (png, raw) = (dir.join(format!("{w}x{h}.png")), dir.join(format!("{w}x{h}.rgb")));
    img.save(&png).map_err(|e| format!("{}: {e}", png.display()))?;
    std::fs::write(&raw, img.as_raw()).map_err(|e| format!("{}: {e}", raw.display()))?;
    Ok(Still { png, raw })
}

fn camera(which: &str, ns: &str, w: u32, h: u32, rate: f64, s: &Still) -> Result<Kid, String> {
    let (w, h, fps) = (w.to_string(), h.to_string(), rate.to_string());
    let mut cmd = match which {
        "c" => {
            let dir = lmoe_tools::child::c_examples()?;
            let mut c = Command::new(dir.join("camera"));
            let raw = s.raw.to_str().ok_or("temp path not UTF-8")?;
            c.args(["--namespace", ns, "--width", &w, "--height", &h, "--fps", &fps, "--raw", raw]);
            c
        }
        _ => {
            let mut c = Command::new(lmoe_exe()?);
            let png = s.png.to_str().ok_or("temp path not UTF-8")?;
            c.args(["camera", "--namespace", ns, "--source", png, "--fps", &fps]);
            c.env("RUST_LOG", "warn");
            c
        }
    };
    let child = cmd.stdout(Stdio::null()).spawn().map_err(|e| format!("starting the {which} camera: {e}"))?;
    Ok(Kid::new(which, child))
}

fn run_one(which: &'static str, w: u32, h: u32, round: usize, a: &CCameraArgs, s: &Still) -> Result<Pcts, String> {
    let ns = format!("bench-ccam-{which}-{w}x{h}-{round}-{}", std::process::id());
    let (sink, out) = spawn_sink(SinkMode::Iox, &ns, a.frames, (w * h * 3) as usize, lmoe_client::WaitMode::Sleep)?;
    // The camera runs until the sink has all its frames, then is stopped.
    let mut cam = camera(which, &ns, w, h, a.rate, s)?;
    let lat = collect(sink, out);
    cam.stop(std::time::Duration::from_secs(2));
    Ok(pct_us(&lat?))
}

pub fn c_camera(a: &CCameraArgs) -> Result<Vec<CCameraRow>, String> {
    let mut rows = Vec::new();
    println!(
        "camera publish -> visible to the server ({} frames at {} Hz per run; receiver woken by an event)",
        a.frames, a.rate
    );
    println!("{:<12} {:<38} {:>6} {:>10} {:>10} {:>10}", "frame", "camera", "round", "p50 µs", "p99 µs", "max µs");
    for (w, h) in parse_sizes(&a.sizes)? {
        let s = still(w, h)?;
        for round in 0..a.rounds {
            for (which, label) in
                [("c", "C example (publish_copy of a still)"), ("rust", "Rust (lmoe camera, a PNG still)")]
            {
                let p = run_one(which, w, h, round, a, &s)?;
                println!(
                    "{:<12} {:<38} {:>6} {:>10.1} {:>10.1} {:>10.1}",
                    format!("{w}x{h}x3"),
                    label,
                    round,
                    p.p50,
                    p.p99,
                    p.max
                );
                rows.push(CCameraRow { width: w, height: h, camera: which, round, latency: p.into() });
            }
        }
        let med = |cam: &str, f: fn(&CCameraRow) -> f64| {
            let v: Vec<f64> = rows.iter().filter(|r| r.width == w && r.height == h && r.camera == cam).map(f).collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        let (c50, r50) = (med("c", |r| r.latency.p50_us), med("rust", |r| r.latency.p50_us));
        let (c99, r99) = (med("c", |r| r.latency.p99_us), med("rust", |r| r.latency.p99_us));
        println!(
            "{:<12} C / Rust, mean over rounds: p50 {:.2}x ({c50:.1} / {r50:.1} µs), p99 {:.2}x ({c99:.1} / {r99:.1} µs)",
            "",
            c50 / r50.max(1e-3),
            c99 / r99.max(1e-3)
        );
    }
    if let Some(p) = &a.json_out {
        let j = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
        std::fs::write(p, j).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(rows)
}
