//! `lmoe-bench metaworld`: Meta-World MT10 through the served processes. For each
//! observation setting it records scripted-expert demonstrations with the Python harness
//! (`bench/metaworld/lmoe_metaworld.py record`, written as a LeRobotDataset v3), trains the
//! heads with `lmoe train` on the frozen synthetic `sim` backbone, serves the result with
//! `lmoe serve`, and evaluates it with the harness as camera and robot (`serve`: every
//! action from the server) on held-out task variants, next to the scripted expert and
//! uniform random actions measured in the same harness. Every run leaves a record (its plan,
//! the commit and world version, each episode's outcome, the render, train and evaluation
//! times) in `--keep`; the summary (Markdown, JSON, a per-task bar chart) is written from
//! the records.
//!
//! This is the base method only (language, M = 3, Ne = 4, no modulation): the paper's claims
//! on MT10 need the ablations and seeds of `bench/metaworld/PROTOCOL.md`, not run yet.

use std::collections::BTreeMap;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use lmoe_tools::metaworld::{harness, run_harness, summary_line, write_dataset};
use lmoe_tools::svg;
use serde_json::{json, Value};

use crate::util::{lmoe_exe, p, sh, start_server};

#[derive(clap::Args)]
pub struct MetaworldArgs {
    /// Checks the pipeline: 3 demonstrations and 2 evaluation episodes per task, 100 training
    /// steps, 112-pixel frames (minutes, not a result).
    #[arg(long)]
    pub quick: bool,
    /// Training seed; the demonstration and evaluation variants are drawn from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Demonstrations per task (default 20; 3 with --quick).
    #[arg(long)]
    pub demos: Option<usize>,
    /// Evaluation episodes per task (default 50; 2 with --quick).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Training steps (default 3000; 100 with --quick).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Batch size (default 32; 16 with --quick).
    #[arg(long)]
    pub batch: Option<usize>,
    #[arg(long, default_value_t = 5e-4)]
    pub lr: f64,
    /// Camera frame side in pixels (default 224; 112 with --quick).
    #[arg(long)]
    pub size: Option<usize>,
    /// Observation settings: `pixels` (the arm's own state as proprio, objects only through
    /// the camera) and `state` (Meta-World's observation as proprio, the control).
    #[arg(long, value_delimiter = ',', default_value = "pixels,state")]
    pub obs: Vec<String>,
    /// Served episodes per task filmed as GIFs in the pixels setting, from the trained
    /// checkpoint (default 1; 0 with --quick). They are the evaluation's first episodes again.
    #[arg(long)]
    pub videos: Option<usize>,
    /// Keep every run whose record in `--keep` has this plan and seed, and run only the
    /// others: a full run resumed after an interruption. The plan, not the commit, decides:
    /// do not resume across a change of the harness or the model.
    #[arg(long)]
    pub resume: bool,
    /// Datasets and runs.
    #[arg(long, default_value = "target/metaworld")]
    pub work: PathBuf,
    /// Summary, JSON and chart.
    #[arg(long, default_value = "bench/results")]
    pub out: PathBuf,
    /// One record per run (default: OUT/metaworld-{quick,full}-runs).
    #[arg(long)]
    pub keep: Option<PathBuf>,
    /// Python with metaworld, mujoco, iceoryx2, numpy and pillow.
    #[arg(long, env = "LMOE_PYTHON", default_value = "python3")]
    pub python: String,
}

struct Plan {
    tag: &'static str,
    demos: usize,
    episodes: usize,
    steps: usize,
    batch: usize,
    size: usize,
}

fn config_path(obs: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("metaworld/mt10-{obs}.json"))
}

pub fn metaworld(a: &MetaworldArgs) -> Result<(), String> {
    let plan = match a.quick {
        true => Plan {
            tag: "quick",
            demos: a.demos.unwrap_or(3),
            episodes: a.episodes.unwrap_or(2),
            steps: a.steps.unwrap_or(100),
            batch: a.batch.unwrap_or(16),
            size: a.size.unwrap_or(112),
        },
        false => Plan {
            tag: "full",
            demos: a.demos.unwrap_or(20),
            episodes: a.episodes.unwrap_or(50),
            steps: a.steps.unwrap_or(3000),
            batch: a.batch.unwrap_or(32),
            size: a.size.unwrap_or(224),
        },
    };
    for o in &a.obs {
        if o != "pixels" && o != "state" {
            return Err(format!("--obs {o}: `pixels` or `state`"));
        }
    }
    let keep = a.keep.clone().unwrap_or_else(|| a.out.join(format!("metaworld-{}-runs", plan.tag)));
    for d in [&a.work, &a.out, &keep] {
        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
    }
    let t0 = Instant::now();
    let seed = a.seed.to_string();
    let episodes = plan.episodes.to_string();
    // The references, in the same harness and on the same evaluation variants.
    for policy in ["expert", "random"] {
        if kept(a, &plan, &keep, &format!("{policy}-s{}", a.seed)) {
            continue;
        }
        let lines =
            run_harness(&a.python, &["reference", "--policy", policy, "--episodes", &episodes, "--seed", &seed])?;
        let s = summary_line(&lines)?;
        println!("metaworld: {policy}: {} of {} episodes", s["successes"], s["episodes"]);
        let record = json!({"run": policy, "plan": plan_json(&plan, a), "commit": sh("git", &["rev-parse", "--short", "HEAD"]),
            "episodes": &lines[..lines.len() - 1], "summary": s});
        write_record(&keep, &format!("{policy}-s{}", a.seed), &record)?;
    }
    if !kept(a, &plan, &keep, &format!("probe-s{}", a.seed)) {
        let probe = probe(a, &plan)?;
        write_record(&keep, &format!("probe-s{}", a.seed), &probe)?;
    }
    for obs in &a.obs {
        if kept(a, &plan, &keep, &format!("{obs}-s{}", a.seed)) {
            continue;
        }
        let record = run_one(a, &plan, obs)?;
        write_record(&keep, &format!("{obs}-s{}", a.seed), &record)?;
    }
    let videos = a.videos.unwrap_or(if a.quick { 0 } else { 1 });
    let name = format!("videos-pixels-s{}", a.seed);
    if videos > 0 && a.obs.iter().any(|o| o == "pixels") && !kept(a, &plan, &keep, &name) {
        let record = film(a, &plan, &keep, "pixels", videos)?;
        write_record(&keep, &name, &record)?;
    }
    summarise(a, &plan, &keep, t0.elapsed().as_secs_f64())
}

/// The gate before any pixel claim: ridge regression from the frozen `sim` backbone's tokens
/// of MuJoCo renders to the task object's position (`lmoe sim probe --frames`), training
/// frames from demonstration variants, held-out frames from evaluation variants.
fn probe(a: &MetaworldArgs, plan: &Plan) -> Result<Value, String> {
    let (train, held) = if a.quick { (300, 100) } else { (3000, 300) };
    let file = a.work.join(format!("probe-{}-s{}.jsonl", plan.size, a.seed));
    let out = std::fs::File::create(&file).map_err(|e| format!("{}: {e}", file.display()))?;
    let t = Instant::now();
    let st = Command::new(&a.python)
        .arg(harness())
        .args(["probe", "--frames", &train.to_string(), "--held-out", &held.to_string()])
        .args(["--seed", &a.seed.to_string(), "--size", &plan.size.to_string()])
        .stdout(out)
        .status()
        .map_err(|e| format!("the harness's probe: {e}"))?;
    if !st.success() {
        return Err("the harness's probe failed".into());
    }
    let render_s = t.elapsed().as_secs_f64();
    // `lmoe sim probe` exits 1 below the gate, after printing its report: both are results.
    let o = Command::new(lmoe_exe()?)
        .args(["sim", "probe", "--backbone", "sim", "--json", "--frames", p(&file)])
        .env("RUST_LOG", "warn")
        .output()
        .map_err(|e| format!("lmoe sim probe: {e}"))?;
    let report: Value = String::from_utf8_lossy(&o.stdout)
        .lines()
        .find_map(|l| serde_json::from_str(l).ok())
        .ok_or_else(|| format!("lmoe sim probe printed no report: {}", String::from_utf8_lossy(&o.stderr).trim()))?;
    println!(
        "metaworld: probe on {train} + {held} renders: gated R^2 min {:.4}, {}",
        report["r2_gated_min"].as_f64().unwrap_or(f64::NAN),
        if report["passed"] == true { "passed" } else { "FAILED" }
    );
    Ok(json!({"run": "probe", "plan": plan_json(plan, a), "commit": sh("git", &["rev-parse", "--short", "HEAD"]),
        "frames_s": render_s, "report": report}))
}

fn plan_json(plan: &Plan, a: &MetaworldArgs) -> Value {
    json!({"sweep": plan.tag, "seed": a.seed, "demos_per_task": plan.demos, "episodes_per_task": plan.episodes,
        "steps": plan.steps, "batch": plan.batch, "lr": a.lr, "size": plan.size, "method": "base",
        "backbone": "sim (SYNTHETIC: seeded random CLIP, frozen)"})
}

/// With `--resume`: whether `keep` holds the record `name` of this very plan (then it is
/// kept and not run again).
fn kept(a: &MetaworldArgs, plan: &Plan, keep: &Path, name: &str) -> bool {
    let f = keep.join(format!("{name}.json"));
    let same = a.resume
        && std::fs::read(&f)
            .ok()
            .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
            .is_some_and(|r| r["plan"] == plan_json(plan, a));
    if same {
        println!("metaworld: {} kept (--resume: the same plan)", f.display());
    }
    same
}

fn write_record(keep: &Path, name: &str, v: &Value) -> Result<(), String> {
    let f = keep.join(format!("{name}.json"));
    let text = serde_json::to_string_pretty(v).map_err(|e| e.to_string())?;
    std::fs::write(&f, text + "\n").map_err(|e| format!("{}: {e}", f.display()))
}

/// Record, train, serve and evaluate one observation setting.
fn run_one(a: &MetaworldArgs, plan: &Plan, obs: &str) -> Result<Value, String> {
    let dir = a.work.join(format!("{}-{obs}-s{}", plan.tag, a.seed));
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    let data = dir.join("demos");
    let (seed, demos, size) = (a.seed.to_string(), plan.demos.to_string(), plan.size.to_string());
    // Record: the harness's episodes stream straight into the dataset writer.
    let t = Instant::now();
    let mut child = Command::new(&a.python)
        .arg(harness())
        .args(["record", "--episodes", &demos, "--seed", &seed, "--obs", obs, "--size", &size])
        .stdout(Stdio::piped())
        .spawn()
        .map_err(|e| format!("starting the harness: {e}"))?;
    let out = child.stdout.take().ok_or("the harness's stdout")?;
    let written = write_dataset(BufReader::new(out), &data);
    let status = child.wait().map_err(|e| e.to_string())?;
    let written = written?;
    if !status.success() {
        return Err("the harness failed while recording".into());
    }
    let record_s = t.elapsed().as_secs_f64();
    println!(
        "metaworld: {obs}: {} demonstrations, {} frames in {record_s:.0} s ({:.0} s rendering)",
        written.summary.episodes, written.frames, written.summary.render_s
    );
    // Train.
    let run = dir.join("run");
    let t = Instant::now();
    let (steps, batch, lr) = (plan.steps.to_string(), plan.batch.to_string(), a.lr.to_string());
    let cache = dir.join("cache");
    let train = Command::new(lmoe_exe()?)
        .args(["train", "--data", p(&data), "--config", p(&config_path(obs)), "--backbone", "sim"])
        .args(["--steps", &steps, "--batch", &batch, "--lr", &lr, "--seed", &seed, "--modulation", "none"])
        .args(["--out", p(&run), "--cache", p(&cache)])
        .env("RUST_LOG", "warn")
        .output()
        .map_err(|e| format!("lmoe train: {e}"))?;
    if !train.status.success() {
        return Err(format!("lmoe train failed: {}", String::from_utf8_lossy(&train.stderr).trim()));
    }
    let train_s = t.elapsed().as_secs_f64();
    println!("metaworld: {obs}: trained {} steps in {train_s:.0} s", plan.steps);
    // Serve and evaluate on held-out variants.
    let ns = format!("mw{}{obs}", std::process::id());
    let ckpt = run.join("policy.safetensors");
    let mut server = start_server(&ns, "sim", &["--checkpoint", p(&ckpt)])?;
    let t = Instant::now();
    let lines = run_harness(
        &a.python,
        &[
            "serve",
            "--namespace",
            &ns,
            "--obs",
            obs,
            "--episodes",
            &plan.episodes.to_string(),
            "--seed",
            &seed,
            "--size",
            &size,
        ],
    );
    server.stop(std::time::Duration::from_secs(10));
    let lines = lines?;
    let eval_s = t.elapsed().as_secs_f64();
    let s = summary_line(&lines)?;
    println!("metaworld: {obs}: served {} of {} episodes in {eval_s:.0} s", s["successes"], s["episodes"]);
    Ok(json!({
        "run": obs, "plan": plan_json(plan, a), "commit": sh("git", &["rev-parse", "--short", "HEAD"]),
        "dirty": !sh("git", &["status", "--porcelain", "--untracked-files=no"]).is_empty(),
        "world": s["world"], "demonstrations": written.summary.episodes, "frames": written.frames,
        "record_s": record_s, "render_s": written.summary.render_s, "train_s": train_s, "eval_s": eval_s,
        "eval_render_s": s["render_s"], "eval_wait_s": s["wait_s"], "chunks": s["chunks"],
        "episodes": &lines[..lines.len() - 1], "summary": s,
    }))
}

/// Serve the trained checkpoint of one setting again for the first `episodes` evaluation
/// episodes of every task, filmed (`serve --video`) into `OUT/metaworld-{tag}-videos`. The
/// server and the simulation are deterministic, so each filmed episode must end as the same
/// episode of the evaluation did: the record says whether it does.
fn film(a: &MetaworldArgs, plan: &Plan, keep: &Path, obs: &str, episodes: usize) -> Result<Value, String> {
    let ckpt = a.work.join(format!("{}-{obs}-s{}", plan.tag, a.seed)).join("run/policy.safetensors");
    if !ckpt.exists() {
        return Err(format!("videos: no trained checkpoint {}", ckpt.display()));
    }
    let dir = a.out.join(format!("metaworld-{}-videos", plan.tag));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let ns = format!("mwv{}{obs}", std::process::id());
    let mut server = start_server(&ns, "sim", &["--checkpoint", p(&ckpt)])?;
    let (seed, size, n) = (a.seed.to_string(), plan.size.to_string(), episodes.to_string());
    let args = ["serve", "--namespace", &ns, "--obs", obs, "--episodes", &n, "--seed", &seed, "--size", &size];
    let lines = run_harness(&a.python, &[&args[..], &["--video", p(&dir)]].concat());
    server.stop(std::time::Duration::from_secs(10));
    let lines = lines?;
    let eval = std::fs::read(keep.join(format!("{obs}-s{}.json", a.seed)))
        .ok()
        .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
        .unwrap_or(Value::Null);
    let outcome = |e: &Value| (e["task"].clone(), e["episode"].clone(), e["success"].clone(), e["steps"].clone());
    let evaluated: Vec<_> = eval["episodes"].as_array().map(|v| v.iter().map(outcome).collect()).unwrap_or_default();
    let filmed = &lines[..lines.len() - 1];
    let same = !evaluated.is_empty() && filmed.iter().all(|e| evaluated.contains(&outcome(e)));
    println!(
        "metaworld: {obs}: filmed {} episodes into {}; {} the evaluation's outcomes",
        filmed.len(),
        dir.display(),
        if same { "the same as" } else { "NOT the same as" }
    );
    Ok(json!({"run": "videos", "plan": plan_json(plan, a), "commit": sh("git", &["rev-parse", "--short", "HEAD"]),
        "obs": obs, "dir": dir.file_name().map(|d| d.to_string_lossy().to_string()),
        "episodes": filmed, "same_as_evaluation": same}))
}

/// Success per task of each run in `keep` of this plan's seed, with Wilson intervals.
/// The probe's verdict in one sentence for the summary.
fn probe_line(probe: &Value) -> String {
    let r = &probe["report"];
    let Some(min) = r["r2_gated_min"].as_f64() else {
        return "Probe: not run for this seed.".into();
    };
    let r2: Vec<String> = r["r2"]
        .as_array()
        .map(|v| v.iter().map(|x| format!("{:.3}", x.as_f64().unwrap_or(f64::NAN))).collect())
        .unwrap_or_default();
    format!(
        "Probe (ridge from the frozen backbone's tokens of {} renders to the task object's position, {} held-out renders of evaluation variants): object x, y, z and hand x, y, z R^2 {}; gated minimum {min:.4} against 0.9: **{}**{}",
        r["train_frames"],
        r["held_out_frames"],
        r2.join(", "),
        if r["passed"] == true { "passed" } else { "failed" },
        if r["passed"] == true { "." } else { ", so no pixel claim rests on this backbone." }
    )
}

fn summarise(a: &MetaworldArgs, plan: &Plan, keep: &Path, wall_s: f64) -> Result<(), String> {
    use lmoe_sim::stats::wilson;
    let probe = std::fs::read(keep.join(format!("probe-s{}.json", a.seed)))
        .ok()
        .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
        .unwrap_or(Value::Null);
    let mut runs: Vec<(String, Value)> = Vec::new();
    for name in ["pixels", "state", "expert", "random"] {
        let f = keep.join(format!("{name}-s{}.json", a.seed));
        if let Ok(bytes) = std::fs::read(&f) {
            runs.push((name.to_string(), serde_json::from_slice(&bytes).map_err(|e| format!("{}: {e}", f.display()))?));
        }
    }
    let tasks: Vec<String> = runs
        .first()
        .and_then(|(_, r)| r["summary"]["per_task"].as_object().map(|o| o.keys().cloned().collect()))
        .unwrap_or_default();
    let label = |n: &str| match n {
        "pixels" => "lmoe served, pixels",
        "state" => "lmoe served, state (control)",
        "expert" => "scripted expert (noise 0.1)",
        _ => "uniform random actions",
    };
    let mut md = format!(
        "# Meta-World MT10 through the served processes ({} run)\n\n`cargo run --release -p lmoe-bench -- metaworld{}` at commit {}: seed {}, {} demonstrations per task, {} training steps at batch {}, lr {}, {}x{} `corner` frames, {} evaluation episodes per task on held-out variants (Meta-World's own `info[\"success\"]` within 500 steps). Base method only (language, M = 3, Ne = 4, no modulation) on the frozen SYNTHETIC `sim` backbone: not the paper's protocol (bench/metaworld/PROTOCOL.md). This invocation took {:.1} min.\n\n{}\n\n",
        plan.tag,
        if a.quick { " --quick" } else { "" },
        sh("git", &["rev-parse", "--short", "HEAD"]),
        a.seed,
        plan.demos,
        plan.steps,
        plan.batch,
        a.lr,
        plan.size,
        plan.size,
        plan.episodes,
        wall_s / 60.0,
        probe_line(&probe)
    );
    md.push_str("| task |");
    for (n, _) in &runs {
        md.push_str(&format!(" {} |", label(n)));
    }
    md.push_str("\n|---|");
    md.push_str(&"---|".repeat(runs.len()));
    md.push('\n');
    let mut bars: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for task in tasks.iter().map(String::as_str).chain(["mean"]) {
        md.push_str(&format!("| {task} |"));
        for (n, r) in &runs {
            let s = &r["summary"];
            let (k, e) = match task {
                "mean" => (s["successes"].as_u64().unwrap_or(0), s["episodes"].as_u64().unwrap_or(0)),
                t => (
                    s["per_task"][t]["successes"].as_u64().unwrap_or(0),
                    s["per_task"][t]["episodes"].as_u64().unwrap_or(0),
                ),
            };
            let (lo, hi) = wilson(k as usize, e as usize, 1.959964);
            let rate = if e > 0 { k as f64 / e as f64 } else { 0.0 };
            md.push_str(&format!(" {k}/{e} ({:.0}%, {:.0}-{:.0}%) |", 100.0 * rate, 100.0 * lo, 100.0 * hi));
            bars.entry(n.clone()).or_default().push(100.0 * rate);
        }
        md.push('\n');
    }
    md.push_str("\n| run | demonstrations | frames | record s (render s) | train s | evaluation s (render, wait) | chunks |\n|---|---|---|---|---|---|---|\n");
    for (n, r) in runs.iter().filter(|(n, _)| n == "pixels" || n == "state") {
        md.push_str(&format!(
            "| {} | {} | {} | {:.0} ({:.0}) | {:.0} | {:.0} ({:.0}, {:.0}) | {} |\n",
            label(n),
            r["demonstrations"],
            r["frames"],
            r["record_s"].as_f64().unwrap_or(0.0),
            r["render_s"].as_f64().unwrap_or(0.0),
            r["train_s"].as_f64().unwrap_or(0.0),
            r["eval_s"].as_f64().unwrap_or(0.0),
            r["eval_render_s"].as_f64().unwrap_or(0.0),
            r["eval_wait_s"].as_f64().unwrap_or(0.0),
            r["chunks"]
        ));
    }
    let labels: Vec<String> = tasks.iter().cloned().chain(["mean".to_string()]).collect();
    let series: Vec<(&str, Vec<f64>)> = runs.iter().map(|(n, _)| (label(n), bars[n].clone())).collect();
    let mut charts = vec![svg::bars("Meta-World MT10: success per task (%)", "%", &labels, &series, false)];
    for (n, r) in runs.iter().filter(|(n, _)| n == "pixels" || n == "state") {
        let Some(routing) = Routing::of(r, &tasks) else { continue };
        md.push_str(&routing.markdown(label(n)));
        charts.push(routing.chart(&format!("Meta-World MT10, {}: DDIM steps per expert and task", label(n))));
    }
    let videos = std::fs::read(keep.join(format!("videos-pixels-s{}.json", a.seed)))
        .ok()
        .and_then(|b| serde_json::from_slice::<Value>(&b).ok());
    if let Some(v) = videos {
        md.push_str(&videos_md(&v));
    }
    let stem = a.out.join(format!("metaworld-{}", plan.tag));
    let files = [
        (stem.with_extension("md"), md),
        (stem.with_extension("svg"), svg::stack(&charts)),
        (
            stem.with_extension("json"),
            serde_json::to_string_pretty(&json!({"plan": plan_json(plan, a),
                "runs": runs.iter().map(|(n, r)| (n.clone(), r["summary"].clone())).collect::<BTreeMap<_, _>>()}))
            .map_err(|e| e.to_string())?,
        ),
    ];
    for (f, text) in files {
        std::fs::write(&f, text).map_err(|e| format!("{}: {e}", f.display()))?;
        println!("metaworld: wrote {}", f.display());
    }
    Ok(())
}

/// Above this share of all evaluation steps on one expert, the gate is named collapsed
/// (bench/metaworld/PROTOCOL.md).
const COLLAPSED: f64 = 0.95;

/// Where a served run's DDIM steps went: per task, the steps routed to each expert (the
/// episodes' `expert_steps`).
struct Routing {
    tasks: Vec<String>,
    steps: Vec<Vec<u64>>,
}

impl Routing {
    fn of(record: &Value, tasks: &[String]) -> Option<Self> {
        let episodes = record["episodes"].as_array()?;
        let width = episodes.iter().filter_map(|e| e["expert_steps"].as_array().map(Vec::len)).max()?;
        let mut steps = vec![vec![0u64; width]; tasks.len()];
        for e in episodes {
            let Some(t) = tasks.iter().position(|t| e["task"] == t.as_str()) else { continue };
            for (k, n) in e["expert_steps"].as_array().into_iter().flatten().enumerate() {
                steps[t][k] += n.as_u64().unwrap_or(0);
            }
        }
        Some(Self { tasks: tasks.to_vec(), steps })
    }

    /// Each task's fractions, then all tasks together.
    fn shares(&self) -> Vec<Vec<f64>> {
        let width = self.steps.first().map_or(0, Vec::len);
        let all: Vec<u64> = (0..width).map(|k| self.steps.iter().map(|r| r[k]).sum()).collect();
        self.steps
            .iter()
            .chain(std::iter::once(&all))
            .map(|r| {
                let n = r.iter().sum::<u64>().max(1) as f64;
                r.iter().map(|&x| x as f64 / n).collect()
            })
            .collect()
    }

    /// The largest share of all steps on one expert, and that expert.
    fn top(&self) -> (usize, f64) {
        let all = self.shares().pop().unwrap_or_default();
        all.iter().copied().enumerate().fold((0, 0.0), |b, (k, v)| if v > b.1 { (k, v) } else { b })
    }

    fn rows(&self) -> Vec<String> {
        self.tasks.iter().cloned().chain(["all tasks".to_string()]).collect()
    }

    fn cols(&self) -> Vec<String> {
        (0..self.steps.first().map_or(0, Vec::len)).map(|k| format!("expert {k}")).collect()
    }

    fn markdown(&self, run: &str) -> String {
        let (k, top) = self.top();
        let verdict = if top > COLLAPSED {
            format!("**collapsed**: expert {k} takes {:.1}% of all steps (over {:.0}%)", 100.0 * top, 100.0 * COLLAPSED)
        } else {
            format!("not collapsed: the busiest expert, {k}, takes {:.1}% of all steps", 100.0 * top)
        };
        let mut md = format!(
            "\n## Routing, {run}\n\nThe share of each task's evaluation DDIM steps that the gate sent to each expert; {verdict}.\n\n| task |"
        );
        for c in self.cols() {
            md.push_str(&format!(" {c} |"));
        }
        md.push_str(&format!("\n|---|{}\n", "---|".repeat(self.cols().len())));
        for (r, row) in self.rows().iter().zip(self.shares()) {
            md.push_str(&format!("| {r} |"));
            for v in row {
                md.push_str(&format!(" {:.1}% |", 100.0 * v));
            }
            md.push('\n');
        }
        md
    }

    fn chart(&self, title: &str) -> svg::Chart {
        svg::heatmap(title, &self.rows(), &self.cols(), &self.shares())
    }
}

/// The filmed episodes, linked, for the summary.
fn videos_md(v: &Value) -> String {
    let dir = v["dir"].as_str().unwrap_or("videos");
    let mut md = format!(
        "\n## Served episodes, filmed\n\nThe first evaluation episode of each task in the pixels setting, served again from the same checkpoint and filmed at real time (`{dir}/`); {}.\n\n",
        if v["same_as_evaluation"] == true {
            "each ended exactly as in the evaluation (same outcome and step)"
        } else {
            "**they did not all end as in the evaluation**"
        }
    );
    for e in v["episodes"].as_array().into_iter().flatten() {
        let outcome = if e["success"] == true { "success" } else { "failed" };
        md.push_str(&format!(
            "- [{}]({dir}/{}): {outcome} at step {}\n",
            e["task"].as_str().unwrap_or("?"),
            e["video"].as_str().unwrap_or("?"),
            e["steps"]
        ));
    }
    md
}
