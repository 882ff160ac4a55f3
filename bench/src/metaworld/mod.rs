//! `lmoe-bench metaworld`: Meta-World MT10 through the served processes, by the protocol of
//! `bench/metaworld/PROTOCOL.md`. For each training seed it measures the scripted expert and
//! uniform random actions in the harness, probes the frozen backbone on MuJoCo renders,
//! records scripted-expert demonstrations once per observation setting
//! (`bench/metaworld/lmoe_metaworld.py record`, written as a LeRobotDataset v3), and for each
//! method trains the heads with `lmoe train` on the frozen synthetic `sim` backbone, serves
//! the result with `lmoe serve` and evaluates it with the harness as camera and robot
//! (`serve`: every action from the server) on held-out task variants.
//!
//! Every run leaves a record in `--keep` (its plan, the commit and world version, each
//! episode's outcome and routing, the render, train and evaluation times, the gate's
//! training metrics); the summary (`summary.rs`: Markdown, JSON, charts) is a function of
//! those records alone, so `--summary-only` rewrites it from committed records. The full
//! protocol (eight methods, five seeds) takes longer than one sitting: `--resume` keeps the
//! records of the same plan and runs only what is missing.

mod summary;

use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use lmoe_model::PolicyConfig;
use lmoe_tools::metaworld::{harness, run_harness, summary_line, write_dataset};
use serde_json::{json, Value};

use crate::ablation::{param_matched_single_expert, trainable, with};
use crate::util::{lmoe_exe, p, sh, start_server};

#[derive(clap::Args)]
pub struct MetaworldArgs {
    /// Checks the pipeline: 3 demonstrations and 2 evaluation episodes per task, 100 training
    /// steps, 112-pixel frames (minutes, not a result).
    #[arg(long)]
    pub quick: bool,
    /// Training seeds; each draws its own demonstration and evaluation variants (the
    /// protocol: 0,1,2,3,4).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seeds: Vec<u64>,
    /// Methods of the protocol to run, or `all` (base, blind, m1, ne1-total, ne1-active,
    /// mgda-steps, mgda-wall, state).
    #[arg(long, value_delimiter = ',', default_value = "base,state")]
    pub methods: Vec<String>,
    /// Demonstrations per task (default 20; 3 with --quick).
    #[arg(long)]
    pub demos: Option<usize>,
    /// Evaluation episodes per task (default 50; 2 with --quick).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Training steps (default 6000, the convergence pilot's outcome; 100 with --quick).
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
    /// Served episodes per task filmed as GIFs, base method, first seed, from its trained
    /// checkpoint (default 1; 0 with --quick). They are the evaluation's first episodes again.
    #[arg(long)]
    pub videos: Option<usize>,
    /// Keep every run whose record in `--keep` has this plan, and run only the others: a
    /// sweep resumed across invocations. The plan, not the commit, decides: do not resume
    /// across a change of the harness or the model.
    #[arg(long)]
    pub resume: bool,
    /// Run nothing: rewrite the summary from the records in `--keep`.
    #[arg(long)]
    pub summary_only: bool,
    /// Datasets and runs.
    #[arg(long, default_value = "target/metaworld")]
    pub work: PathBuf,
    /// Summary, JSON and charts.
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
    lr: f64,
}

impl Plan {
    fn of(a: &MetaworldArgs) -> Self {
        let q = a.quick;
        Plan {
            tag: if q { "quick" } else { "full" },
            demos: a.demos.unwrap_or(if q { 3 } else { 20 }),
            episodes: a.episodes.unwrap_or(if q { 2 } else { 50 }),
            steps: a.steps.unwrap_or(if q { 100 } else { 6000 }),
            batch: a.batch.unwrap_or(if q { 16 } else { 32 }),
            size: a.size.unwrap_or(if q { 112 } else { 224 }),
            lr: a.lr,
        }
    }

    /// What a record must match to stand for run `method` at `seed` of this plan.
    fn json(&self, method: &str, seed: u64) -> Value {
        json!({"sweep": self.tag, "seed": seed, "demos_per_task": self.demos, "episodes_per_task": self.episodes,
            "steps": self.steps, "batch": self.batch, "lr": self.lr, "size": self.size, "method": method,
            "backbone": "sim (SYNTHETIC: seeded random CLIP, frozen)"})
    }
}

/// The instruction of the language-blind method, in training and evaluation.
const BLIND: &str = "do the task";

/// One method of the protocol.
struct Method {
    name: &'static str,
    what: &'static str,
    /// Observation setting: `pixels` or `state`.
    obs: &'static str,
    config: PolicyConfig,
    modulation: &'static str,
    blind: bool,
    /// Train for as many steps as fit base's training time at this method's time per step
    /// (both measured alternately in one sitting: `wall_matched_steps`).
    wall_matched: bool,
}

fn mt10_config(obs: &str) -> Result<PolicyConfig, String> {
    let f = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("metaworld/mt10-{obs}.json"));
    let text = std::fs::read_to_string(&f).map_err(|e| format!("{}: {e}", f.display()))?;
    PolicyConfig::from_json_str(&text).map_err(|e| format!("{}: {e}", f.display()))
}

/// The protocol's methods, in the order they are run.
fn methods() -> Result<Vec<Method>, String> {
    let (pixels, state) = (mt10_config("pixels")?, mt10_config("state")?);
    let m = |name, what, obs, config, modulation, blind, wall_matched| Method {
        name,
        what,
        obs,
        config,
        modulation,
        blind,
        wall_matched,
    };
    let one = |h: Option<usize>| {
        with(&pixels, |v| {
            v["moe"]["experts"] = json!(1);
            if let Some(h) = h {
                v["moe"]["expert_hidden"] = json!(h);
            }
        })
    };
    let total = param_matched_single_expert(&pixels);
    Ok(vec![
        m("base", "language, M = 3, Ne = 4, no modulation", "pixels", pixels.clone(), "none", false, false),
        m("blind", "D1: one constant instruction", "pixels", pixels.clone(), "none", true, false),
        m(
            "m1",
            "D2: M = 1 component",
            "pixels",
            with(&pixels, |v| v["moe"]["components"] = json!(1)),
            "none",
            false,
            false,
        ),
        m("ne1-total", "D3: Ne = 1, total trainable parameters matched", "pixels", total, "none", false, false),
        m(
            "ne1-active",
            "D3: Ne = 1 at base's expert width (active parameters matched)",
            "pixels",
            one(None),
            "none",
            false,
            false,
        ),
        m("mgda-steps", "D4: MGDA, base's steps", "pixels", pixels.clone(), "mgda", false, false),
        m("mgda-wall", "D4: MGDA, base's training time", "pixels", pixels, "mgda", false, true),
        m("state", "base in the state setting (control)", "state", state, "none", false, false),
    ])
}

pub fn metaworld(a: &MetaworldArgs) -> Result<(), String> {
    let plan = Plan::of(a);
    let keep = a.keep.clone().unwrap_or_else(|| a.out.join(format!("metaworld-{}-runs", plan.tag)));
    if a.summary_only {
        return summary::write(&keep, &a.out, plan.tag);
    }
    let all = methods()?;
    let chosen: Vec<&Method> = if a.methods.iter().any(|m| m == "all") {
        all.iter().collect()
    } else {
        if let Some(bad) = a.methods.iter().find(|n| !all.iter().any(|m| m.name == n.as_str())) {
            let known: Vec<&str> = all.iter().map(|m| m.name).collect();
            return Err(format!("--methods: no method is called {bad:?} (the methods: {}, or all)", known.join(", ")));
        }
        all.iter().filter(|m| a.methods.iter().any(|n| n == m.name)).collect()
    };
    for d in [&a.work, &a.out, &keep] {
        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
    }
    for &seed in &a.seeds {
        references(a, &plan, &keep, seed)?;
        let name = format!("probe-s{seed}");
        if !kept(a, &plan.json("probe", seed), &keep, &name) {
            write_record(&keep, &name, &probe(a, &plan, seed)?)?;
        }
        for m in &chosen {
            let name = format!("{}-s{seed}", m.name);
            if kept(a, &plan.json(m.name, seed), &keep, &name) {
                continue;
            }
            let record = run_method(a, &plan, seed, m)?;
            write_record(&keep, &name, &record)?;
        }
    }
    let videos = a.videos.unwrap_or(if a.quick { 0 } else { 1 });
    if let (true, Some(&seed)) = (videos > 0 && chosen.iter().any(|m| m.name == "base"), a.seeds.first()) {
        let name = format!("videos-base-s{seed}");
        if !kept(a, &plan.json("videos", seed), &keep, &name) {
            write_record(&keep, &name, &film(a, &plan, &keep, seed, videos)?)?;
        }
    }
    summary::write(&keep, &a.out, plan.tag)
}

fn commit() -> String {
    sh("git", &["rev-parse", "--short", "HEAD"])
}

/// The scripted expert and uniform random actions, in the same harness and on the same
/// evaluation variants as the methods.
fn references(a: &MetaworldArgs, plan: &Plan, keep: &Path, seed: u64) -> Result<(), String> {
    for policy in ["expert", "random"] {
        let name = format!("{policy}-s{seed}");
        if kept(a, &plan.json(policy, seed), keep, &name) {
            continue;
        }
        let (s, n) = (seed.to_string(), plan.episodes.to_string());
        let lines = run_harness(&a.python, &["reference", "--policy", policy, "--episodes", &n, "--seed", &s])?;
        let sum = summary_line(&lines)?;
        println!("metaworld: seed {seed}: {policy}: {} of {} episodes", sum["successes"], sum["episodes"]);
        let record = json!({"run": policy, "plan": plan.json(policy, seed), "commit": commit(),
            "episodes": &lines[..lines.len() - 1], "summary": sum});
        write_record(keep, &name, &record)?;
    }
    Ok(())
}

/// The gate before any pixel claim: ridge regression from the frozen `sim` backbone's tokens
/// of MuJoCo renders to the task object's position (`lmoe sim probe --frames`), training
/// frames from demonstration variants, held-out frames from evaluation variants.
fn probe(a: &MetaworldArgs, plan: &Plan, seed: u64) -> Result<Value, String> {
    let (train, held) = if a.quick { (300, 100) } else { (3000, 300) };
    let file = a.work.join(format!("probe-{}-s{seed}.jsonl", plan.size));
    let out = std::fs::File::create(&file).map_err(|e| format!("{}: {e}", file.display()))?;
    let t = Instant::now();
    let st = Command::new(&a.python)
        .arg(harness())
        .args(["probe", "--frames", &train.to_string(), "--held-out", &held.to_string()])
        .args(["--seed", &seed.to_string(), "--size", &plan.size.to_string()])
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
        "metaworld: seed {seed}: probe on {train} + {held} renders: gated R^2 min {:.4}, {}",
        report["r2_gated_min"].as_f64().unwrap_or(f64::NAN),
        if report["passed"] == true { "passed" } else { "FAILED" }
    );
    Ok(json!({"run": "probe", "plan": plan.json("probe", seed), "commit": commit(), "frames_s": render_s,
        "report": report}))
}

/// With `--resume`: whether `keep` holds the record `name` of this very plan (then it is
/// kept and not run again).
fn kept(a: &MetaworldArgs, plan: &Value, keep: &Path, name: &str) -> bool {
    let same = a.resume && read_record(keep, name).is_some_and(|r| r["plan"] == *plan);
    if same {
        println!("metaworld: {} kept (--resume: the same plan)", keep.join(format!("{name}.json")).display());
    }
    same
}

fn write_record(keep: &Path, name: &str, v: &Value) -> Result<(), String> {
    let f = keep.join(format!("{name}.json"));
    let text = serde_json::to_string_pretty(v).map_err(|e| e.to_string())?;
    std::fs::write(&f, text + "\n").map_err(|e| format!("{}: {e}", f.display()))
}

fn read_record(keep: &Path, name: &str) -> Option<Value> {
    std::fs::read(keep.join(format!("{name}.json"))).ok().and_then(|b| serde_json::from_slice(&b).ok())
}

/// The demonstrations of one seed and observation setting, recorded once and shared by every
/// method of that setting: the dataset and what recording it took.
fn demonstrations(a: &MetaworldArgs, plan: &Plan, seed: u64, obs: &str) -> Result<(PathBuf, Value), String> {
    let dir = a.work.join(format!("{}-s{seed}-demos-{obs}", plan.tag));
    let (data, done) = (dir.join("demos"), dir.join("recorded.json"));
    let want = json!({"seed": seed, "obs": obs, "demos_per_task": plan.demos, "size": plan.size});
    if let Some(r) = std::fs::read(&done).ok().and_then(|b| serde_json::from_slice::<Value>(&b).ok()) {
        if r["plan"] == want {
            return Ok((data, r));
        }
    }
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    let (s, n, size) = (seed.to_string(), plan.demos.to_string(), plan.size.to_string());
    // The harness's episodes stream straight into the dataset writer.
    let t = Instant::now();
    let mut child = Command::new(&a.python)
        .arg(harness())
        .args(["record", "--episodes", &n, "--seed", &s, "--obs", obs, "--size", &size])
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
        "metaworld: seed {seed}: {obs}: {} demonstrations, {} frames in {record_s:.0} s ({:.0} s rendering)",
        written.summary.episodes, written.frames, written.summary.render_s
    );
    let r = json!({"plan": want, "demonstrations": written.summary.episodes, "frames": written.frames,
        "record_s": record_s, "render_s": written.summary.render_s});
    std::fs::write(&done, r.to_string()).map_err(|e| format!("{}: {e}", done.display()))?;
    Ok((data, r))
}

/// What a run's `log.jsonl` says: the training loop's time, and the gate's LoadVar and
/// Top1Mean over the last tenth of the steps.
fn training_log(log: &Path) -> Result<Value, String> {
    let text = std::fs::read_to_string(log).map_err(|e| format!("{}: {e}", log.display()))?;
    let lines: Vec<Value> = text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let last = lines.last().ok_or_else(|| format!("{}: no steps", log.display()))?;
    let tail = &lines[lines.len() - (lines.len() / 10).max(1)..];
    let mean = |k: &str| tail.iter().filter_map(|l| l[k].as_f64()).sum::<f64>() / tail.len() as f64;
    Ok(json!({"steps": last["step"], "loop_s": last["elapsed_s"], "load_var": mean("load_var"),
        "top1_mean": mean("top1_mean"), "loss_mix": mean("loss_mix")}))
}

/// Steps of each timing trial of mgda-wall's step match, and the first steps each leaves out
/// (feature loading, allocation).
const MATCH_STEPS: usize = 60;
const MATCH_SKIP: usize = 10;
/// Trials of each modulation, alternating, in one sitting.
const MATCH_ROUNDS: usize = 3;

/// mgda-wall's steps: as many as fit base's training time at MGDA's time per step. Both times
/// per step are measured here, in one sitting, by short trainings of base's very run with and
/// without MGDA taken in turn (the median trial of each), so a host that was busier during one
/// method's long training cannot move the ratio. The result is kept in the work directory: a
/// resumed sitting trains the same number of steps.
fn wall_matched_steps(a: &MetaworldArgs, plan: &Plan, seed: u64, m: &Method, data: &Path) -> Result<Value, String> {
    let file = a.work.join(format!("{}-s{seed}-wall-match.json", plan.tag));
    let want = json!({"seed": seed, "steps": plan.steps, "batch": plan.batch, "lr": plan.lr, "config": m.config,
        "data": p(data), "trial_steps": MATCH_STEPS, "skipped": MATCH_SKIP, "rounds": MATCH_ROUNDS});
    if let Some(r) = std::fs::read(&file).ok().and_then(|b| serde_json::from_slice::<Value>(&b).ok()) {
        if r["plan"] == want {
            return Ok(r);
        }
    }
    let config = a.work.join(format!("{}-s{seed}-wall-match-config.json", plan.tag));
    std::fs::write(&config, serde_json::to_string_pretty(&m.config).map_err(|e| e.to_string())?)
        .map_err(|e| format!("{}: {e}", config.display()))?;
    let (mut none, mut mgda) = (Vec::new(), Vec::new());
    for round in 0..MATCH_ROUNDS {
        for modulation in ["none", "mgda"] {
            let s = step_time(a, plan, seed, &config, data, modulation)?;
            println!("metaworld: seed {seed}: mgda-wall step match, round {round}: {modulation}: {:.3} s/step", s);
            if modulation == "none" {
                none.push(s)
            } else {
                mgda.push(s)
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (base_s, mgda_s) = (median(&mut none.clone()), median(&mut mgda.clone()));
    let steps = ((plan.steps as f64 * base_s / mgda_s).round() as usize).clamp(1, plan.steps);
    let r = json!({"plan": want, "base_s_per_step": none, "mgda_s_per_step": mgda,
        "base_median_s": base_s, "mgda_median_s": mgda_s, "steps": steps});
    std::fs::write(&file, r.to_string()).map_err(|e| format!("{}: {e}", file.display()))?;
    println!(
        "metaworld: seed {seed}: mgda-wall trains {steps} steps ({base_s:.3} s/step without MGDA, {mgda_s:.3} with)"
    );
    Ok(r)
}

/// Seconds per optimiser step of a short training (`--stop-after`) of the given modulation,
/// from the training log's clock, after its first `MATCH_SKIP` steps.
fn step_time(
    a: &MetaworldArgs,
    plan: &Plan,
    seed: u64,
    config: &Path,
    data: &Path,
    modulation: &str,
) -> Result<f64, String> {
    let out = a.work.join(format!("{}-s{seed}-wall-match-run", plan.tag));
    if out.exists() {
        std::fs::remove_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    }
    let (st, stop) = (plan.steps.to_string(), MATCH_STEPS.to_string());
    let (s, b, lr) = (seed.to_string(), plan.batch.to_string(), plan.lr.to_string());
    let o = Command::new(lmoe_exe()?)
        .args(["train", "--data", p(data), "--config", p(config), "--backbone", "sim", "--steps", &st])
        .args(["--stop-after", &stop, "--batch", &b, "--lr", &lr, "--seed", &s, "--modulation", modulation])
        .args(["--out", p(&out), "--cache", p(&a.work.join("feature-cache"))])
        .env("RUST_LOG", "warn")
        .output()
        .map_err(|e| format!("lmoe train: {e}"))?;
    if !o.status.success() {
        return Err(format!("lmoe train (step match, {modulation}): {}", String::from_utf8_lossy(&o.stderr).trim()));
    }
    let text = std::fs::read_to_string(out.join("log.jsonl")).map_err(|e| format!("{}: {e}", out.display()))?;
    let clock = |step: usize| {
        text.lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .find(|l| l["step"].as_u64() == Some(step as u64))
            .and_then(|l| l["elapsed_s"].as_f64())
            .ok_or_else(|| format!("step match: the log has no clock at step {step}"))
    };
    Ok((clock(MATCH_STEPS)? - clock(MATCH_SKIP)?) / (MATCH_STEPS - MATCH_SKIP) as f64)
}

/// Train, serve and evaluate one method at one seed.
fn run_method(a: &MetaworldArgs, plan: &Plan, seed: u64, m: &Method) -> Result<Value, String> {
    let (data, recorded) = demonstrations(a, plan, seed, m.obs)?;
    let dir = a.work.join(format!("{}-s{seed}-run-{}", plan.tag, m.name));
    let matched = if m.wall_matched { wall_matched_steps(a, plan, seed, m, &data)? } else { Value::Null };
    let steps = matched["steps"].as_u64().map_or(plan.steps, |s| s as usize);
    let run = dir.join("run");
    // A finished training of this very run (method, config, seed, steps, batch, rate, data)
    // is reused: an evaluation that failed reruns without training for half an hour again.
    let key = json!({"method": m.name, "config": m.config, "seed": seed, "steps": steps, "batch": plan.batch,
        "lr": plan.lr, "modulation": m.modulation, "blind": m.blind, "data": p(&data)});
    let reused = std::fs::read_to_string(dir.join("trained.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .filter(|t| t["key"] == key && run.join("policy.safetensors").exists())
        .and_then(|t| t["train_s"].as_f64());
    let train_s = match reused {
        Some(train_s) => {
            println!("metaworld: seed {seed}: {}: reusing its finished training", m.name);
            train_s
        }
        None => train_run(a, plan, m, &dir, &data, (seed, steps), &key)?,
    };
    let training = training_log(&run.join("log.jsonl"))?;
    println!("metaworld: seed {seed}: {}: trained {steps} steps in {train_s:.0} s", m.name);
    // Serve and evaluate on held-out variants. The simulation waits for each chunk, so a frame
    // cannot age in simulated time: the server's bound would only turn a busy host into a
    // failed run.
    let ns = format!("mw{}{}", std::process::id(), m.name.replace('-', ""));
    let ckpt = run.join("policy.safetensors");
    let mut server = start_server(&ns, "sim", &["--checkpoint", p(&ckpt), "--max-frame-age", "60s"])?;
    let (s, n, size) = (seed.to_string(), plan.episodes.to_string(), plan.size.to_string());
    let mut args = vec!["serve", "--namespace", &ns, "--obs", m.obs, "--episodes", &n, "--seed", &s, "--size", &size];
    if m.blind {
        args.extend(["--instruction", BLIND]);
    }
    let t = Instant::now();
    let lines = run_harness(&a.python, &args);
    server.stop(std::time::Duration::from_secs(10));
    let lines = lines?;
    let eval_s = t.elapsed().as_secs_f64();
    let sum = summary_line(&lines)?;
    println!(
        "metaworld: seed {seed}: {}: served {} of {} episodes in {eval_s:.0} s",
        m.name, sum["successes"], sum["episodes"]
    );
    Ok(json!({
        "run": m.name, "what": m.what, "obs": m.obs, "plan": plan.json(m.name, seed), "commit": commit(),
        "dirty": !sh("git", &["status", "--porcelain", "--untracked-files=no"]).is_empty(),
        "world": sum["world"], "trainable_params": trainable(&m.config), "modulation": m.modulation, "blind": m.blind,
        "steps_trained": steps, "step_match": matched, "demonstrations": recorded["demonstrations"], "frames": recorded["frames"],
        "record_s": recorded["record_s"], "render_s": recorded["render_s"], "train_s": train_s, "training": training,
        "eval_s": eval_s, "eval_render_s": sum["render_s"], "eval_wait_s": sum["wait_s"], "chunks": sum["chunks"],
        "episodes": &lines[..lines.len() - 1], "summary": sum,
    }))
}

/// Train `m` into `dir`; returns the training's wall time and leaves `trained.json` (`key`
/// and that time) for a rerun to reuse. A training of this very `key` that was interrupted
/// (its `training.json` written at the start, the trainer's state saved every 500 steps)
/// resumes from its last saved state, so a killed sitting loses at most 500 steps; any other
/// directory is removed and trained afresh. The time counts every sitting (the log's clock
/// goes on across resumes) plus this sitting's feature and start-up time.
fn train_run(
    a: &MetaworldArgs,
    plan: &Plan,
    m: &Method,
    dir: &Path,
    data: &Path,
    (seed, steps): (u64, usize),
    key: &Value,
) -> Result<f64, String> {
    let (run, cache) = (dir.join("run"), a.work.join("feature-cache"));
    let started = dir.join("training.json");
    let resumable = std::fs::read_to_string(&started)
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .is_some_and(|t| t["key"] == *key)
        && run.join("state.safetensors").exists();
    let st = steps.to_string();
    let mut train = Command::new(lmoe_exe()?);
    let before = if resumable {
        let before = training_log(&run.join("log.jsonl")).ok().and_then(|t| t["loop_s"].as_f64()).unwrap_or(0.0);
        println!("metaworld: seed {seed}: {}: resuming its interrupted training", m.name);
        // The resumed run keeps its own config, seed, batch, rate, modulation and instruction.
        train.args(["train", "--data", p(data), "--resume", p(&run), "--steps", &st]);
        before
    } else {
        if dir.exists() {
            std::fs::remove_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let config = dir.join("config.json");
        std::fs::write(&config, serde_json::to_string_pretty(&m.config).map_err(|e| e.to_string())?)
            .map_err(|e| format!("{}: {e}", config.display()))?;
        let begun = serde_json::to_string_pretty(&json!({"key": key})).map_err(|e| e.to_string())?;
        std::fs::write(&started, begun).map_err(|e| format!("{}: {e}", started.display()))?;
        let (s, b, lr) = (seed.to_string(), plan.batch.to_string(), plan.lr.to_string());
        train.args(["train", "--data", p(data), "--config", p(&config), "--backbone", "sim"]).args([
            "--steps",
            &st,
            "--batch",
            &b,
            "--lr",
            &lr,
            "--seed",
            &s,
            "--modulation",
            m.modulation,
        ]);
        if m.blind {
            train.args(["--instruction", BLIND]);
        }
        0.0
    };
    train.args(["--out", p(&run), "--cache", p(&cache)]).env("RUST_LOG", "warn");
    let t = Instant::now();
    let out = train.output().map_err(|e| format!("lmoe train: {e}"))?;
    if !out.status.success() {
        return Err(format!("lmoe train ({}): {}", m.name, String::from_utf8_lossy(&out.stderr).trim()));
    }
    let train_s = before + t.elapsed().as_secs_f64();
    let done = serde_json::to_string_pretty(&json!({"key": key, "train_s": train_s})).map_err(|e| e.to_string())?;
    std::fs::write(dir.join("trained.json"), done).map_err(|e| format!("{}: {e}", dir.display()))?;
    Ok(train_s)
}

/// Serve base's trained checkpoint again for the first `episodes` evaluation episodes of
/// every task, filmed (`serve --video`) into `OUT/metaworld-{tag}-videos`. The server and
/// the simulation are deterministic, so each filmed episode must end as the same episode of
/// the evaluation did: the record says whether it does.
fn film(a: &MetaworldArgs, plan: &Plan, keep: &Path, seed: u64, episodes: usize) -> Result<Value, String> {
    let ckpt = a.work.join(format!("{}-s{seed}-run-base", plan.tag)).join("run/policy.safetensors");
    if !ckpt.exists() {
        return Err(format!("videos: no trained checkpoint {}", ckpt.display()));
    }
    let dir = a.out.join(format!("metaworld-{}-videos", plan.tag));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let ns = format!("mwv{}", std::process::id());
    let mut server = start_server(&ns, "sim", &["--checkpoint", p(&ckpt)])?;
    let (s, size, n) = (seed.to_string(), plan.size.to_string(), episodes.to_string());
    let args = ["serve", "--namespace", &ns, "--obs", "pixels", "--episodes", &n, "--seed", &s, "--size", &size];
    let lines = run_harness(&a.python, &[&args[..], &["--video", p(&dir)]].concat());
    server.stop(std::time::Duration::from_secs(10));
    let lines = lines?;
    let eval = read_record(keep, &format!("base-s{seed}")).unwrap_or(Value::Null);
    let outcome = |e: &Value| (e["task"].clone(), e["episode"].clone(), e["success"].clone(), e["steps"].clone());
    let evaluated: Vec<_> = eval["episodes"].as_array().map(|v| v.iter().map(outcome).collect()).unwrap_or_default();
    let filmed = &lines[..lines.len() - 1];
    let same = !evaluated.is_empty() && filmed.iter().all(|e| evaluated.contains(&outcome(e)));
    println!(
        "metaworld: filmed {} episodes into {}; {} the evaluation's outcomes",
        filmed.len(),
        dir.display(),
        if same { "the same as" } else { "NOT the same as" }
    );
    Ok(json!({"run": "videos", "plan": plan.json("videos", seed), "commit": commit(),
        "dir": dir.file_name().map(|d| d.to_string_lossy().to_string()), "episodes": filmed,
        "same_as_evaluation": same}))
}
