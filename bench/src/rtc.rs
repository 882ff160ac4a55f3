//! `lmoe-bench rtc`: the simulated benchmark with an injected inference delay of D control
//! ticks, for each way the robot can run chunks: unaligned execution (row 0 on arrival),
//! aligned execution with each aggregation, and real-time chunking in its two forms
//! (gradient-free inpainting, and guidance at two clips). Per (mode, delay):
//! success with its Wilson interval, and the jump at chunk boundaries against the median
//! step within a chunk. Every cell runs the same scenes and noise seeds (`lmoe sim eval`,
//! in process; the delay is counted in ticks, so the numbers do not depend on this CPU).
//! With `--served`, every cell runs through a real `lmoe serve` instead (`lmoe sim run`;
//! RTC's prefixes go over `NS/act_rtc`), written to `rtc-served.*`.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use lmoe_tools::svg;
use serde::Serialize;
use serde_json::Value;

use crate::util::lmoe_exe;

#[derive(clap::Args, Clone)]
pub struct RtcArgs {
    /// The sim checkpoint (`sim`: the one shipped with lmoe).
    #[arg(long, default_value = "sim")]
    pub checkpoint: String,
    /// Injected delays, in control ticks.
    #[arg(long, default_value = "0,2,4,6", value_delimiter = ',')]
    pub delays: Vec<u64>,
    /// Episodes per task for every cell.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Seed of the evaluation scenes and noise.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Write rtc.txt, rtc.json and rtc.svg here.
    #[arg(long, default_value = "bench/results")]
    pub out: PathBuf,
    /// Run every cell through `lmoe serve` and `lmoe sim run` (the chunks and RTC prefixes
    /// on the wire) instead of in process; writes rtc-served.{txt,json,svg}.
    #[arg(long)]
    pub served: bool,
}

/// The modes compared, with their `lmoe sim eval` flags. The guidance rows run in process
/// only (the server answers `NS/act_rtc` with the gradient-free form).
/// "forecast proprio" conditions each request on the arm's state when the chunk lands and
/// runs the chunk from row 0 then. RTC's default overlap is the delay's rows (held); "blend
/// s = 8" adds the soft-masked overlap of the paper's execution horizon (s = n_action_steps).
const MODES: [(&str, &[&str]); 10] = [
    ("unaligned (before)", &["--no-align"]),
    ("aligned, latest", &[]),
    ("aligned, average", &["--aggregate", "average"]),
    ("aligned, weighted:0.7", &["--aggregate", "weighted:0.7"]),
    ("aligned, conservative", &["--aggregate", "conservative"]),
    ("aligned, forecast proprio", &["--forecast"]),
    ("RTC", &["--rtc"]),
    ("RTC, blend s = 8", &["--rtc", "--rtc-execution-horizon", "8"]),
    ("RTC guidance, beta 5", &["--rtc", "--rtc-guidance", "5"]),
    ("RTC guidance, beta 100", &["--rtc", "--rtc-guidance", "100"]),
];

fn in_process_only(flags: &[&str]) -> bool {
    flags.contains(&"--rtc-guidance")
}

#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub mode: String,
    pub delay_ticks: u64,
    pub successes: u64,
    pub episodes: u64,
    pub success_rate: f64,
    pub wilson95: (f64, f64),
    /// `lmoe sim eval`'s execution summary.
    pub execution: Value,
}

#[derive(Debug, Serialize)]
struct Report {
    checkpoint: String,
    episodes_per_task: usize,
    seed: u64,
    wall_s: f64,
    cells: Vec<Cell>,
    /// Issue 15's goal, as measured: RTC's (and the forecast's) success within the interval
    /// of its zero-delay rate up to 4 ticks, and its boundary jump within 2x the within-chunk
    /// step.
    rtc_goal: Vec<String>,
}

/// One cell: in process (`sim eval`), or through the server in `served` (`sim run`).
fn eval(
    a: &RtcArgs,
    served: Option<&str>,
    flags: &[&str],
    delay: u64,
    file: &std::path::Path,
) -> Result<Value, String> {
    let (n, seed, d) = (a.episodes.to_string(), a.seed.to_string(), delay.to_string());
    let mut args = match served {
        Some(ns) => vec!["sim", "run", "--namespace", ns],
        None => vec!["sim", "eval", "--checkpoint", &a.checkpoint],
    };
    args.extend_from_slice(&["--episodes", &n, "--seed", &seed, "--delay", &d]);
    args.extend_from_slice(flags);
    let file_s = file.to_str().ok_or("a UTF-8 path")?;
    args.extend_from_slice(&["--json-out", file_s]);
    let out = Command::new(lmoe_exe()?)
        .args(&args)
        .env("RUST_LOG", "warn")
        .output()
        .map_err(|e| format!("running lmoe {}: {e}", args.join(" ")))?;
    if !out.status.success() {
        return Err(format!("lmoe {} failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()));
    }
    let text = std::fs::read_to_string(file).map_err(|e| format!("{}: {e}", file.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: {e}", file.display()))
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or(f64::NAN)
}

pub fn rtc(a: &RtcArgs) -> Result<(), String> {
    let t0 = Instant::now();
    let work = std::env::temp_dir().join(format!("lmoe-bench-rtc-{}", std::process::id()));
    std::fs::create_dir_all(&work).map_err(|e| format!("{}: {e}", work.display()))?;
    let ns = format!("lmoebenchrtc{}", std::process::id());
    let server = match a.served {
        true => Some(crate::util::start_server(&ns, "sim", &["--checkpoint", &a.checkpoint])?),
        false => None,
    };
    let served = server.as_ref().map(|_| ns.as_str());
    let mut cells = Vec::new();
    let modes: Vec<(&str, &[&str])> = MODES.into_iter().filter(|(_, f)| !(a.served && in_process_only(f))).collect();
    for &(mode, flags) in &modes {
        for &d in &a.delays {
            let file = work.join(format!("{}-{d}.json", cells.len()));
            let v = eval(a, served, flags, d, &file)?;
            let o = &v["overall"];
            let w = &o["wilson95"];
            let cell = Cell {
                mode: mode.to_string(),
                delay_ticks: d,
                successes: o["successes"].as_u64().unwrap_or(0),
                episodes: o["episodes"].as_u64().unwrap_or(0),
                success_rate: f(o, "rate"),
                wilson95: (w[0].as_f64().unwrap_or(f64::NAN), w[1].as_f64().unwrap_or(f64::NAN)),
                execution: v["execution"].clone(),
            };
            eprintln!(
                "rtc: {mode:<26} delay {d}: {}/{} success, jump {:.2}x",
                cell.successes,
                cell.episodes,
                f(&cell.execution, "jump_ratio_p50")
            );
            cells.push(cell);
        }
    }
    drop(server);
    let _ = std::fs::remove_dir_all(&work);
    let mut txt = format!(
        "lmoe-bench rtc{}: checkpoint {}, {} episodes per task (6 tasks), seed {}, delays in control ticks\n\
         success: episodes succeeded [Wilson 95%]; jump: median |a_first_new - a_last_old| in (x, y) over chunk\n\
         switches, as a multiple of the median step within a chunk (p95 in brackets); timing: the tick an\n\
         action ran minus the tick it was meant for, p50/p99; late: chunks dropped for arriving after their last row;\n\
         step: the median within-chunk step of the rows that ran (the arm's speed)\n\n",
        if a.served { " --served (every chunk from lmoe serve; RTC prefixes on NS/act_rtc)" } else { "" },
        a.checkpoint,
        a.episodes,
        a.seed
    );
    txt.push_str(&format!(
        "{:<26} {:>5} {:>20} {:>14} {:>8} {:>6} {:>7} {:>7}\n",
        "mode", "delay", "success", "jump", "timing", "late", "chunks", "step"
    ));
    for c in &cells {
        let x = &c.execution;
        let within = f(x, "within_step_p50");
        txt.push_str(&format!(
            "{:<26} {:>5} {:>5.1}% [{:>4.1}-{:>4.1}%] {:>5.2}x [{:>5.2}x] {:>3}/{:<4} {:>6} {:>7} {:>7.4}\n",
            c.mode,
            c.delay_ticks,
            100.0 * c.success_rate,
            100.0 * c.wilson95.0,
            100.0 * c.wilson95.1,
            f(x, "jump_ratio_p50"),
            f(x, "boundary_jump_p95") / within,
            x["timing_error_p50"].as_i64().unwrap_or(0),
            x["timing_error_p99"].as_i64().unwrap_or(0),
            x["chunks_late"].as_u64().unwrap_or(0),
            x["chunks_taken"].as_u64().unwrap_or(0),
            within,
        ));
    }
    // The goal, checked as stated, for each form of RTC and for the forecast.
    let mut goal = Vec::new();
    for &(mode, _) in modes.iter().filter(|(m, _)| m.starts_with("RTC") || m.contains("forecast")) {
        let rtc: Vec<&Cell> = cells.iter().filter(|c| c.mode == mode).collect();
        let Some(zero) = rtc.iter().find(|c| c.delay_ticks == 0) else { continue };
        for c in rtc.iter().filter(|c| c.delay_ticks > 0 && c.delay_ticks <= 4) {
            let inside = c.success_rate >= zero.wilson95.0 && c.success_rate <= zero.wilson95.1;
            let ratio = f(&c.execution, "jump_ratio_p50");
            goal.push(format!(
                "{mode} at {} ticks: success {:.1}% {} the zero-delay interval [{:.1}-{:.1}%]; jump {:.2}x the within-chunk step ({})",
                c.delay_ticks,
                100.0 * c.success_rate,
                if inside { "inside" } else { "OUTSIDE" },
                100.0 * zero.wilson95.0,
                100.0 * zero.wilson95.1,
                ratio,
                if ratio <= 2.0 { "within 2x" } else { "OVER 2x" }
            ));
        }
    }
    txt.push('\n');
    for g in &goal {
        txt.push_str(g);
        txt.push('\n');
    }
    txt.push_str(&format!("wall time {:.0} s\n", t0.elapsed().as_secs_f64()));
    print!("{txt}");
    let xs: Vec<f64> = a.delays.iter().map(|&d| d as f64).collect();
    let series = |key: fn(&Cell) -> f64| -> Vec<(&str, Vec<f64>)> {
        modes.iter().map(|(m, _)| (*m, cells.iter().filter(|c| c.mode == *m).map(key).collect())).collect()
    };
    let success = series(|c| 100.0 * c.success_rate);
    let jumps = series(|c| f(&c.execution, "jump_ratio_p50"));
    let svg = svg::stack(&[
        svg::lines("Success under an injected inference delay", "delay (control ticks)", "success %", &xs, &success),
        svg::lines(
            "Boundary jump / within-chunk step (median)",
            "delay (control ticks)",
            "x within-chunk step",
            &xs,
            &jumps,
        ),
    ]);
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let rep = Report {
        checkpoint: a.checkpoint.clone(),
        episodes_per_task: a.episodes,
        seed: a.seed,
        wall_s: t0.elapsed().as_secs_f64(),
        cells,
        rtc_goal: goal,
    };
    let write = |name: &str, body: &str| {
        let p = a.out.join(name);
        std::fs::write(&p, body).map_err(|e| format!("{}: {e}", p.display()))
    };
    let stem = if a.served { "rtc-served" } else { "rtc" };
    write(&format!("{stem}.txt"), &txt)?;
    write(&format!("{stem}.svg"), &svg)?;
    write(&format!("{stem}.json"), &serde_json::to_string_pretty(&rep).map_err(|e| e.to_string())?)?;
    Ok(())
}
