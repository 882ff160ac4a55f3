//! `lmoe-bench all`: every benchmark of the project in one bounded run, written to a
//! folder as a Markdown summary, JSON figures and SVG plots.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use serde::Serialize;
use serde_json::Value;

use crate::results::{ModelResult, RobotReport};
use crate::util::{lmoe_exe, sh, ModelSize};
use lmoe_tools::svg;

#[derive(clap::Args)]
pub struct AllArgs {
    /// Output folder.
    #[arg(long, default_value = "bench/results")]
    pub out: PathBuf,
    /// Skip the default-size (ViT-B/16) pieces: minutes instead of about fifteen.
    #[arg(long)]
    pub quick: bool,
    /// Python with torch for the PyTorch reference (skipped when it has none).
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// A PyTorch implementation of docs/model.md to time beside lmoe (default:
    /// `$LMOE_REFERENCE`); none given, or `none`: no PyTorch comparison.
    #[arg(long, env = "LMOE_REFERENCE")]
    pub reference: Option<String>,
}

/// The machine and build a run was made on.
#[derive(Debug, Clone, Serialize)]
struct Machine {
    cpu: String,
    cores: usize,
    kernel: String,
    rustc: String,
    commit: String,
    dirty: bool,
    date_utc: String,
    load_before: String,
}

fn machine() -> Machine {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    Machine {
        cpu,
        cores: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        kernel: sh("uname", &["-sr"]),
        rustc: sh("rustc", &["--version"]),
        commit: sh("git", &["rev-parse", "--short", "HEAD"]),
        dirty: !sh("git", &["status", "--porcelain"]).is_empty(),
        date_utc: sh("date", &["-u", "+%Y-%m-%d %H:%M"]),
        load_before: std::fs::read_to_string("/proc/loadavg").unwrap_or_default().trim().to_string(),
    }
}

fn write(out: &Path, name: &str, text: impl std::fmt::Display) -> Result<(), String> {
    std::fs::write(out.join(name), text.to_string()).map_err(|e| format!("{name}: {e}"))
}

fn to_value(v: &impl Serialize) -> Result<Value, String> {
    serde_json::to_value(v).map_err(|e| e.to_string())
}

/// Run a model bench in a child process (its own peak RSS).
fn model_child(a: &AllArgs, size: ModelSize, runs: usize, out: &Path) -> Result<ModelResult, String> {
    let me = std::env::current_exe().map_err(|e| e.to_string())?;
    let j = out.join(format!("model-{size}.json"));
    let mut c = Command::new(me);
    c.args(["model", "--size", size.name(), "--runs", &runs.to_string(), "--python", &a.python, "--json-out"]).arg(&j);
    // The summary compares with PyTorch f32 only; `lmoe-bench model` alone times the others.
    c.args(["--reference-modes", "f32"]);
    if let Some(r) = &a.reference {
        c.args(["--reference", r]);
    }
    let o = c.output().map_err(|e| e.to_string())?;
    print!("{}", String::from_utf8_lossy(&o.stdout));
    if !o.status.success() {
        return Err(format!("model bench {size} failed: {}", String::from_utf8_lossy(&o.stderr)));
    }
    let text = std::fs::read_to_string(&j).map_err(|e| format!("{}: {e}", j.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: {e}", j.display()))
}

/// The three-process demo with a ledger and the robot's JSON report.
fn demo(size: ModelSize, seconds: f64, out: &Path) -> Result<RobotReport, String> {
    let ledger = out.join(format!("demo-{size}.jsonl"));
    let svg = out.join(format!("demo-{size}.svg"));
    let o = Command::new(lmoe_exe()?)
        .args(["demo", "--size", size.name(), "--rate-hz", "50", "--duration", &format!("{seconds}s"), "--json"])
        .arg("--ledger")
        .arg(&ledger)
        .arg("--plot")
        .arg(&svg)
        .env("RUST_LOG", "warn")
        .output()
        .map_err(|e| e.to_string())?;
    let text = String::from_utf8_lossy(&o.stdout);
    if !o.status.success() {
        return Err(format!("demo {size} failed: {text}"));
    }
    let _ = std::fs::remove_file(&ledger);
    RobotReport::from_output(&text)
}

fn join(vals: &[f64], digits: usize) -> String {
    vals.iter().map(|v| format!("{v:.digits$}")).collect::<Vec<_>>().join(" / ")
}

pub fn all(a: AllArgs) -> Result<(), String> {
    let t0 = Instant::now();
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let out = a.out.as_path();
    let m = machine();
    let mut md = String::new();
    let _ = writeln!(md, "# lmoe benchmark results\n");
    let _ = writeln!(
        md,
        "Reproduce: `cargo run --release -p lmoe-bench -- all{}` (writes this folder). Every figure is a ratio \
         against a baseline measured in the same run, or a percentile with its count. Models are the SYNTHETIC \
         seeded backbone and heads (random weights: the speed is real, the actions are not a trained policy).\n",
        if a.quick { " --quick" } else { "" }
    );
    let _ = writeln!(
        md,
        "Machine: {} ({} cores), {}, {}; commit {}{}; {} UTC; load average before: {}.\n",
        m.cpu,
        m.cores,
        m.kernel,
        m.rustc,
        m.commit,
        if m.dirty { " (uncommitted changes)" } else { "" },
        m.date_utc,
        m.load_before
    );
    let mut all = serde_json::Map::new();
    all.insert("machine".into(), to_value(&m)?);

    // 1. Frame transport.
    let targs = crate::transport::TransportArgs { frames: 1000, rate: 250.0, sizes: "640x480,1920x1080".into() };
    let tr = crate::transport::frames(&targs)?;
    let _ = writeln!(md, "## Frame transport: publish to visible in the server's process\n");
    let _ = writeln!(md, "{} frames per row at {} Hz. *event*: the receiver sleeps until woken, as the server does; *spin*: it polls the port, which isolates the transport from the OS wake-up.\n", targs.frames, targs.rate);
    let _ = writeln!(md, "| frame | path | p50 µs | p99 µs | max µs |\n|---|---|---|---|---|");
    let mut labels = Vec::new();
    let (mut s_ev, mut s_sp, mut s_uds, mut s_mem) = (vec![], vec![], vec![], vec![]);
    for r in &tr {
        let name = format!("{}x{}x3", r.width, r.height);
        for (path, v) in [
            ("iceoryx2, event", &r.event.iceoryx2),
            ("Unix socket copy, event", &r.event.unix_socket),
            ("iceoryx2, spin", &r.spin.iceoryx2),
            ("Unix socket copy, spin", &r.spin.unix_socket),
            ("memcpy in process", &r.memcpy),
        ] {
            let _ = writeln!(md, "| {name} | {path} | {:.1} | {:.1} | {:.1} |", v.p50_us, v.p99_us, v.max_us);
        }
        let _ = writeln!(
            md,
            "| {name} | **socket / iceoryx2 p99** | event {:.1}x | spin {:.1}x | |",
            r.event.socket_over_iceoryx2_p99, r.spin.socket_over_iceoryx2_p99
        );
        labels.push(name);
        s_ev.push(r.event.iceoryx2.p99_us);
        s_sp.push(r.spin.iceoryx2.p99_us);
        s_uds.push(r.event.unix_socket.p99_us);
        s_mem.push(r.memcpy.p99_us);
    }
    write(
        out,
        "transport.svg",
        svg::bars(
            "frame transport p99 (µs, log scale)",
            "µs",
            &labels,
            &[("iceoryx2 event", s_ev), ("iceoryx2 spin", s_sp), ("Unix socket, event", s_uds), ("memcpy", s_mem)],
            true,
        ),
    )?;
    let _ = writeln!(md, "\n![transport](transport.svg)\n");
    all.insert("transport".into(), to_value(&tr)?);

    // 2. Request-response overhead and idle CPU.
    let rr = crate::transport::rr(&crate::transport::RrArgs { requests: 300 })?;
    let _ = writeln!(
        md,
        "## Request-response overhead without model compute (300 requests, tiny model, from the robot's ledger)\n"
    );
    let _ = writeln!(md, "| stage | p50 µs | p99 µs | max µs |\n|---|---|---|---|");
    let mut rl = Vec::new();
    let (mut r50, mut r99) = (vec![], vec![]);
    for row in &rr {
        let v = &row.pct;
        let _ = writeln!(md, "| {} | {:.1} | {:.1} | {:.1} |", row.stage, v.p50_us, v.p99_us, v.max_us);
        if !row.stage.starts_with("end to end") {
            r50.push(v.p50_us);
            r99.push(v.p99_us);
            rl.push(row.stage.clone());
        }
    }
    write(
        out,
        "request_response.svg",
        svg::bars("request-response overhead (µs)", "µs", &rl, &[("p50", r50), ("p99", r99)], true),
    )?;
    let _ = writeln!(md, "\n![request-response](request_response.svg)\n");
    all.insert("request_response".into(), to_value(&rr)?);
    let idle = crate::transport::idle(&crate::transport::IdleArgs { seconds: 10.0 })?;
    let _ = writeln!(
        md,
        "Idle server: **{:.2}% of one core** over {:.0} s (no camera, no robot).\n",
        idle.percent_of_core, idle.seconds
    );
    all.insert("idle".into(), to_value(&idle)?);

    // 3. Model stages next to PyTorch.
    let mut sizes = vec![ModelSize::Tiny];
    if !a.quick {
        sizes.push(ModelSize::Default);
    }
    let _ = writeln!(md, "## Model, per stage (median), next to the PyTorch reference run in the same invocation\n");
    for size in &sizes {
        let mv = model_child(&a, *size, 5, out)?;
        let _ = writeln!(md, "### {size} size ({} CPU threads)\n\n| stage | lmoe ms |\n|---|---|", mv.threads);
        let mut labels = Vec::new();
        let mut vals = Vec::new();
        for st in &mv.stages {
            let _ = writeln!(md, "| {} | {:.2} |", st.name, st.median_ms);
            labels.push(st.name.clone());
            vals.push(st.median_ms);
        }
        let _ = writeln!(
            md,
            "| CLIP text, cached | {:.3} |\n\nPeak RSS {:.0} MiB. The same whole step on candle's ops alone \
             (the model built in portable mode, the path other devices take): {:.1} ms, so the kernels give **{:.2}x**.",
            mv.text_cached_ms,
            mv.peak_rss_mib,
            mv.whole_step_portable_ms,
            mv.whole_step_portable_ms / mv.whole_step_ms
        );
        if let Some(b) = &mv.bf16 {
            let _ = writeln!(
                md,
                " Opt-in bf16 backbone (`--backbone-precision bf16`, Intel AMX): CLIP vision {:.1} ms, whole step \
                 {:.1} ms (**{:.2}x of f32**), vision features' lowest cosine to f32 over the 10 views {:.6}, \
                 peak RSS with both weight copies resident {:.0} MiB.",
                b.vision_ms,
                b.whole_step_ms,
                b.whole_step_ms / mv.whole_step_ms,
                b.min_view_cosine,
                b.peak_rss_mib
            );
        }
        match (&mv.reference, mv.ratio_lmoe_over_pytorch) {
            (Some(r), Some(ratio)) => {
                let _ = writeln!(
                    md,
                    " Whole step: lmoe {:.1} ms, PyTorch f32 (2 threads) {:.1} ms, **ratio lmoe / PyTorch {ratio:.2}**.\n",
                    mv.whole_step_ms, r.whole_step_ms
                );
                let _ = writeln!(
                    md,
                    "<details><summary>PyTorch reference output</summary>\n\n```\n{}\n```\n</details>\n",
                    r.output.trim()
                );
            }
            _ => {
                let _ =
                    writeln!(md, " No PyTorch reference in this run (no Python with torch, or no reference script).\n");
            }
        }
        write(
            out,
            &format!("model-{size}.svg"),
            svg::bars(
                &format!("lmoe model stages, {size} size (ms, log scale)"),
                "ms",
                &labels,
                &[("median", vals)],
                true,
            ),
        )?;
        let _ = writeln!(md, "![model {size}](model-{size}.svg)\n");
        all.insert(format!("model_{size}"), to_value(&mv)?);
    }

    // 4. Scaling.
    let _ = writeln!(md, "## How the cost grows\n");
    for size in &sizes {
        let runs = if *size == ModelSize::Default { 3 } else { 7 };
        let sc = crate::scaling::ddim_and_experts(*size, runs)?;
        let steps: Vec<f64> = sc.steps.iter().map(|&k| k as f64).collect();
        let experts: Vec<f64> = sc.experts.iter().map(|&e| e as f64).collect();
        let fit: Vec<f64> = steps.iter().map(|k| sc.intercept_ms + sc.slope_ms_per_step * k).collect();
        write(
            out,
            &format!("ddim_steps-{size}.svg"),
            svg::lines(
                &format!("DDIM loop vs steps, {size} size"),
                "DDIM steps",
                "ms",
                &steps,
                &[("measured", sc.loop_ms_by_steps.clone()), ("least-squares line", fit)],
            ),
        )?;
        write(
            out,
            &format!("experts-{size}.svg"),
            svg::lines(
                &format!("DDIM loop vs number of experts, {size} size"),
                "experts",
                "ms",
                &experts,
                &[("measured", sc.loop_ms_by_experts.clone())],
            ),
        )?;
        let _ = writeln!(
            md,
            "**{size}**: DDIM loop {} ms for {:?} steps: slope **{:.2} ms per step** (one step alone: {:.2} ms). By experts {:?}: {} ms, max/min **{:.2}x** (only the top-1 expert runs).\n\n![steps](ddim_steps-{size}.svg) ![experts](experts-{size}.svg)\n",
            join(&sc.loop_ms_by_steps, 2),
            sc.steps,
            sc.slope_ms_per_step,
            sc.loop_ms_by_steps.first().copied().unwrap_or(f64::NAN),
            sc.experts,
            join(&sc.loop_ms_by_experts, 2),
            sc.experts_max_over_min
        );
        all.insert(format!("scaling_{size}"), to_value(&sc)?);
    }
    let fs = [(320u32, 240u32), (640, 480), (1280, 720), (1920, 1080)];
    let pre = crate::scaling::preprocess_by_size(&fs, 11);
    let sizes_s = fs.iter().map(|(w, h)| format!("{w}x{h}")).collect::<Vec<_>>().join(",");
    let tr2 = crate::transport::frames(&crate::transport::TransportArgs { frames: 300, rate: 250.0, sizes: sizes_s })?;
    let mp: Vec<f64> = pre.iter().map(|r| r.megapixels).collect();
    let pre_ms: Vec<f64> = pre.iter().map(|r| r.preprocess_ms).collect();
    let tr_ms: Vec<f64> = tr2.iter().map(|r| r.event.iceoryx2.p50_us / 1e3).collect();
    write(
        out,
        "frame_size.svg",
        svg::lines(
            "preprocessing and transport vs frame size",
            "megapixels",
            "ms",
            &mp,
            &[("preprocess (10 views)", pre_ms.clone()), ("iceoryx2 transport p50, event", tr_ms.clone())],
        ),
    )?;
    let _ = writeln!(md, "**Frame size** ({}): preprocessing {} ms; iceoryx2 transport p50 {} ms (300 frames each).\n\n![frame size](frame_size.svg)\n",
        fs.iter().map(|(w, h)| format!("{w}x{h}")).collect::<Vec<_>>().join(", "),
        join(&pre_ms, 2),
        join(&tr_ms, 3));
    all.insert("preprocess_by_size".into(), to_value(&pre)?);
    all.insert("transport_by_size".into(), to_value(&tr2)?);
    let rb = crate::scaling::robots(&[1, 2, 4], 8.0)?;
    let counts: Vec<f64> = rb.iter().map(|r| r.robots as f64).collect();
    let p50: Vec<f64> = rb.iter().map(|r| r.e2e_p50_ms).collect();
    let p99: Vec<f64> = rb.iter().map(|r| r.e2e_p99_ms).collect();
    let thr: Vec<f64> = rb.iter().map(|r| r.chunks_per_s).collect();
    write(
        out,
        "robots.svg",
        svg::lines(
            "robots sharing one server (tiny model)",
            "robots",
            "end-to-end ms",
            &counts,
            &[("p50", p50.clone()), ("p99 (worst robot)", p99.clone())],
        ),
    )?;
    let _ = writeln!(md, "**Robots sharing one server** (tiny model, 8 s each) {:?}: end-to-end p50 {} ms, p99 {} ms, {} chunks/s in all.\n\n![robots](robots.svg)\n",
        counts, join(&p50, 1), join(&p99, 1), join(&thr, 1));
    all.insert("robots".into(), to_value(&rb)?);

    // 5. End-to-end demo and live swaps.
    let _ = writeln!(md, "## Three-process demo, end to end\n");
    for size in &sizes {
        let secs = if *size == ModelSize::Default { 30.0 } else { 15.0 };
        let d = demo(*size, secs, out)?;
        let e2e = d.stage("end to end")?;
        let age = &d.observation_age_at_execution_ms;
        let _ = writeln!(md, "**{size}**, {secs} s at 50 Hz: {} chunks OK, {} errors, {} timeouts; end to end p50 {:.1} / p95 {:.1} / p99 {:.1} ms (n = {}); observation age when an action executes p50 {:.1} / p99 {:.1} ms (n = {}); {} of {} ticks had no action left.\n\n![demo {size}](demo-{size}.svg)\n",
            d.ok, d.error_count(), d.timeouts, e2e.p50, e2e.p95, e2e.p99, e2e.n, age.p50, age.p99, age.n, d.starved_ticks, d.ticks);
        all.insert(format!("demo_{size}"), to_value(&d)?);
    }
    let _ = writeln!(md, "## Live checkpoint swap\n");
    for size in &sizes {
        let sa = if *size == ModelSize::Default {
            crate::swap::SwapArgs { size: ModelSize::Default, swaps: 4, steady_s: 20.0, gap_s: 2.0 }
        } else {
            crate::swap::SwapArgs { size: ModelSize::Tiny, swaps: 6, steady_s: 8.0, gap_s: 1.0 }
        };
        let s = crate::swap::swap(&sa)?;
        let _ = writeln!(md, "**{size}** ({} swaps, {:.1} MiB of heads): server step p50/p99 steady {:.1} / {:.1} ms (n = {}), overlapping a swap {:.1} / {:.1} ms (n = {}): **p99 ratio {:.2}x**; load + checks + warm-up (swap request to live) p50 {:.0} ms; swap request to first response on the new version p50 {:.0} ms, max {:.0} ms; RSS before {:.0} MiB, peak during {:.0} MiB, after {:.0} MiB; {} failed responses.\n",
            s.swaps, s.heads_mib, s.steady_ms.p50, s.steady_ms.p99, s.steady_ms.n, s.during_swap_ms.p50, s.during_swap_ms.p99, s.during_swap_ms.n, s.p99_ratio,
            s.swap_to_live_ms.p50, s.swap_to_first_response_ms.p50, s.swap_to_first_response_ms.max, s.rss_mib.before, s.rss_mib.during_peak, s.rss_mib.after, s.failed_responses);
        all.insert(format!("swap_{size}"), to_value(&s)?);
    }
    let _ = writeln!(md, "Total benchmark time: {:.0} s.", t0.elapsed().as_secs_f64());
    write(out, "summary.md", &md)?;
    write(out, "results.json", serde_json::to_string_pretty(&all).map_err(|e| e.to_string())?)?;
    println!(
        "\nwrote {}/summary.md, results.json and the SVG plots in {:.0} s",
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
