//! `lmoe-bench sim`: the paper's four claims tested on the simulated benchmark. It records
//! demonstrations (`lmoe sim record`), gates on the backbone probe (`lmoe sim probe`),
//! trains every method with `lmoe train` for each seed, evaluates each checkpoint in closed
//! loop on the same held-out scenes and noise (`lmoe sim eval`), and decides each claim by
//! the rule below, written before any run:
//!
//! - A claim compares the base method (language, M = 3 components, Ne = 4 experts) with one
//!   ablation, over every (seed, task, scene) pair of the two. The base trains without
//!   gradient modulation (MGDA's |A| + 1 backward passes make a step about four times
//!   dearer on this CPU); D4 adds MGDA (the paper's whole method) and FAMO to it.
//! - The difference of success rates gets a 95% percentile bootstrap interval over the
//!   pairs (10,000 resamples). **Reproduced** when the interval's lower end is above 0;
//!   **contradicted** when its upper end is below 0; **inconclusive** otherwise.
//! - D1: language vs one constant instruction. D2: M = 3 vs M = 1 (M = 5 reported). D3:
//!   Ne = 4 vs a parameter-matched Ne = 1 (Ne = 1 and 2 at the base's expert width
//!   reported). D4: MGDA vs no modulation (FAMO reported).
//!
//! Datasets, runs and full evaluations land in `--work`; every finished run also leaves a
//! small record in `--keep` (its plan, outcome per episode, times and training curves),
//! which is what the summary reads. The records are meant to be committed: the full sweep
//! takes longer than one sitting, so it runs across invocations (and machines), each
//! training what no record covers yet, seed by seed so that a partial sweep already holds
//! every method at the seeds done. `--budget-min` stops it before a run that would not
//! finish in time; a killed run resumes from its last saved state while `--work` survives.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use lmoe_model::PolicyConfig;
use serde_json::{json, Value};

use crate::ablation::{param_matched_single_expert, with};
use crate::util::{lmoe_exe, p};

mod summary;

use summary::{summarise, Plan};

#[derive(clap::Args)]
pub struct SimArgs {
    /// One seed, fewer demonstrations, steps and episodes (about 20 minutes here).
    #[arg(long)]
    pub quick: bool,
    /// Training seeds (default 3; 1 with --quick).
    #[arg(long)]
    pub seeds: Option<u64>,
    /// Training steps per run (default 6000; 300 with --quick).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Demonstrations per task (default 100; 10 with --quick).
    #[arg(long)]
    pub demos: Option<usize>,
    /// Evaluation episodes per task per seed (default 50; 10 with --quick).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Batch size (default 32; 16 with --quick).
    #[arg(long)]
    pub batch: Option<usize>,
    #[arg(long, default_value_t = 5e-4)]
    pub lr: f64,
    /// Train only these methods (default: all); the summary waits until every method's runs
    /// are recorded, and an unknown name is refused before anything is written.
    #[arg(long, value_delimiter = ',')]
    pub methods: Vec<String>,
    /// Datasets, runs and evaluations (kept between invocations: the sweep resumes).
    #[arg(long, default_value = "target/sim-sweep")]
    pub work: PathBuf,
    /// Summary, JSON and plots.
    #[arg(long, default_value = "bench/results")]
    pub out: PathBuf,
    /// One record per finished run, read by the summary (default: OUT/sim-{quick,full}-runs).
    #[arg(long)]
    pub keep: Option<PathBuf>,
    /// Start no run expected to end after this many minutes from now (its estimate: the
    /// longest recorded run of that method, else of any); what is done stays recorded.
    #[arg(long)]
    pub budget_min: Option<f64>,
}

/// The instruction every episode of the language-blind method gets, in training and
/// evaluation.
const BLIND: &str = "do the task";

/// One trained method.
struct Method {
    name: &'static str,
    what: &'static str,
    config: PolicyConfig,
    modulation: &'static str,
    blind: bool,
}

fn methods() -> Vec<Method> {
    let base = PolicyConfig::sim();
    let m = |name, what, config, modulation, blind| Method { name, what, config, modulation, blind };
    vec![
        m("base", "language, M=3, Ne=4, no modulation", base.clone(), "none", false),
        m("blind", "D1: one constant instruction", base.clone(), "none", true),
        m("m1", "D2: M=1 component", with(&base, |v| v["moe"]["components"] = json!(1)), "none", false),
        m("m5", "D2: M=5 components", with(&base, |v| v["moe"]["components"] = json!(5)), "none", false),
        m("ne1-matched", "D3: Ne=1, parameter-matched", param_matched_single_expert(&base), "none", false),
        m("ne1", "D3: Ne=1 at the base's expert width", with(&base, |v| v["moe"]["experts"] = json!(1)), "none", false),
        m("ne2", "D3: Ne=2", with(&base, |v| v["moe"]["experts"] = json!(2)), "none", false),
        m("mgda", "D4: MGDA (the paper's whole method)", base.clone(), "mgda", false),
        m("famo", "D4: FAMO", base, "famo", false),
    ]
}

/// The claims: (name, the method, the ablation, the claim in words).
const CLAIMS: [(&str, &str, &str, &str); 4] = [
    ("D1", "base", "blind", "language resolves visually identical tasks (LCVR)"),
    ("D2", "base", "m1", "several MDN components beat one"),
    ("D3", "base", "ne1-matched", "several experts beat one (parameter-matched)"),
    ("D4", "mgda", "base", "gradient modulation (MGDA) helps"),
];
/// Reported beside the claims, not deciding them.
const SECONDARY: [(&str, &str, &str); 4] =
    [("D2", "m5", "m1"), ("D3", "base", "ne1"), ("D3", "ne2", "ne1-matched"), ("D4", "famo", "base")];

fn lmoe(args: &[&str]) -> Result<String, String> {
    let out = Command::new(lmoe_exe()?)
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .map_err(|e| format!("running lmoe {}: {e}", args.join(" ")))?;
    if !out.status.success() {
        return Err(format!("lmoe {} failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

fn read_json(file: &Path) -> Result<Value, String> {
    serde_json::from_slice(&std::fs::read(file).map_err(|e| format!("{}: {e}", file.display()))?)
        .map_err(|e| format!("{}: {e}", file.display()))
}

/// Per-episode success of an evaluation report (`lmoe sim eval --json-out`) or a run
/// record, keyed by (task, scene).
fn outcomes(v: &Value, what: &Path) -> Result<BTreeMap<(u64, u64), bool>, String> {
    let eps = v["episodes"].as_array().ok_or_else(|| format!("{}: no episodes", what.display()))?;
    eps.iter()
        .map(|e| {
            let (t, j, ok) = match e.as_array() {
                // A record's compact row: [task, scene, success].
                Some(r) => (r.first(), r.get(1), r.get(2)),
                None => (e.get("task"), e.get("scene"), e.get("success")),
            };
            match (t.and_then(Value::as_u64), j.and_then(Value::as_u64), ok.and_then(Value::as_bool)) {
                (Some(t), Some(j), Some(ok)) => Ok(((t, j), ok)),
                _ => Err(format!("{}: an episode without task, scene or success: {e}", what.display())),
            }
        })
        .collect()
}

/// The fraction of an evaluation file's episodes that succeeded.
fn success_rate(file: &Path) -> Result<f64, String> {
    let o = outcomes(&read_json(file)?, file)?;
    Ok(o.values().filter(|&&s| s).count() as f64 / o.len().max(1) as f64)
}

/// The training metrics the summary plots, averaged over windows of 1% of the run so the
/// curves are readable (and the record small).
const CURVES: [&str; 4] = ["loss_mix", "val_nll", "grad_cos", "load_var"];

fn curves(log: &str) -> Value {
    let lines: Vec<Value> = log.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let mut out = serde_json::Map::new();
    for key in CURVES {
        let pts: Vec<(f64, f64)> = lines.iter().filter_map(|v| Some((v["step"].as_f64()?, v[key].as_f64()?))).collect();
        let w = (pts.len() / 100).max(1);
        let avg: Vec<[f64; 2]> = pts
            .chunks(w)
            .map(|c| [c.last().map_or(0.0, |x| x.0), c.iter().map(|x| x.1).sum::<f64>() / c.len() as f64])
            .collect();
        out.insert(key.to_string(), json!(avg));
    }
    Value::Object(out)
}

/// What a run's record must match to stand for a run of this sweep.
fn plan_of(m: &Method, plan: &Plan, lr: f64) -> Value {
    json!({"steps": plan.steps, "batch": plan.batch, "lr": lr, "demos_per_task": plan.demos,
        "episodes_per_task": plan.episodes, "eval_seed": 1000, "modulation": m.modulation, "blind": m.blind,
        "config": m.config})
}

fn record_path(keep: &Path, method: &str, seed: u64) -> PathBuf {
    keep.join(format!("{method}-s{seed}.json"))
}

/// A run's record, when there is one for this plan; an error when there is one for another
/// (a changed sweep must not mix with the old one's results).
fn recorded(keep: &Path, m: &Method, seed: u64, plan: &Value) -> Result<Option<Value>, String> {
    let f = record_path(keep, m.name, seed);
    if !f.exists() {
        return Ok(None);
    }
    let r = read_json(&f)?;
    if r["plan"] != *plan {
        return Err(format!(
            "{} records a run of another plan than this sweep's (steps, batch, lr, data, evaluation or config \
             differ): move it away or choose another --keep",
            f.display()
        ));
    }
    Ok(Some(r))
}

pub fn sim(a: &SimArgs) -> Result<(), String> {
    let t_all = Instant::now();
    let seeds = a.seeds.unwrap_or(if a.quick { 1 } else { 3 });
    let steps = a.steps.unwrap_or(if a.quick { 300 } else { 6000 });
    let batch = a.batch.unwrap_or(if a.quick { 16 } else { 32 });
    let demos = a.demos.unwrap_or(if a.quick { 10 } else { 100 });
    let episodes = a.episodes.unwrap_or(if a.quick { 10 } else { 50 });
    let tag = if a.quick { "quick" } else { "full" };
    let all = methods();
    // A misspelt name would otherwise train nothing and leave an empty sweep behind.
    if let Some(bad) = a.methods.iter().find(|n| !all.iter().any(|m| m.name == n.as_str())) {
        let known: Vec<&str> = all.iter().map(|m| m.name).collect();
        return Err(format!("--methods: no method is called {bad:?} (the methods: {})", known.join(", ")));
    }
    let work = a.work.join(tag);
    std::fs::create_dir_all(&work).map_err(|e| format!("{}: {e}", work.display()))?;
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let chosen: Vec<&Method> =
        all.iter().filter(|m| a.methods.is_empty() || a.methods.iter().any(|n| n == m.name)).collect();
    println!(
        "sim sweep ({tag}): {} methods x {seeds} seeds, {steps} steps at batch {}, {demos} demonstrations and {episodes} evaluation episodes per task",
        chosen.len(),
        batch
    );

    // The gate: the frozen features must carry the blocks' positions.
    let probe_file = work.join("probe.json");
    if !probe_file.exists() {
        let out = lmoe(&["sim", "probe", "--json", "--gate", "0"])?;
        std::fs::write(&probe_file, out.trim()).map_err(|e| e.to_string())?;
    }
    let probe: Value =
        serde_json::from_slice(&std::fs::read(&probe_file).map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
    let r2 = probe["r2_blocks_min"].as_f64().unwrap_or(f64::NAN);
    println!("probe: blocks' R^2 min {r2:.4} (gate 0.9)");
    if r2.is_nan() || r2 < 0.9 {
        return Err(format!("the probe gate failed (R^2 {r2:.4} < 0.9): no claim can be tested on this backbone"));
    }

    // Demonstrations: one dataset with the tasks' instructions, one with the constant one
    // (the same frames and actions).
    let data = work.join("demos");
    let blind_data = work.join("demos-blind");
    for (dir, instr) in [(&data, None), (&blind_data, Some(BLIND))] {
        if !dir.join("meta/info.json").exists() {
            let n = demos.to_string();
            let mut args = vec!["sim", "record", "--episodes", &n, "--seed", "0", "--out", p(dir)];
            if let Some(i) = instr {
                args.extend(["--instruction", i]);
            }
            print!("{}", lmoe(&args)?);
        }
    }

    // Train and evaluate every method and seed (skipping what a record covers), seed by
    // seed, so that a partial sweep has every method at the seeds it reached.
    let plan = Plan { seeds, steps, batch, demos, episodes };
    let keep = a.keep.clone().unwrap_or_else(|| a.out.join(format!("sim-{tag}-runs")));
    let evals = work.join("evals");
    for dir in [&evals, &keep] {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    for m in &chosen {
        let cfg = work.join(format!("config-{}.json", m.name));
        std::fs::write(&cfg, serde_json::to_string_pretty(&m.config).map_err(|e| e.to_string())?)
            .map_err(|e| e.to_string())?;
    }
    let mut over_budget = false;
    for seed in 0..seeds {
        for m in &chosen {
            let plan_v = plan_of(m, &plan, a.lr);
            if let Some(r) = recorded(&keep, m, seed, &plan_v)? {
                println!(
                    "  {:<12} seed {seed}: success {:>5.1}% (recorded, {:.0} s)",
                    m.name,
                    100.0 * r["rate"].as_f64().unwrap_or(f64::NAN),
                    r["train_s"].as_f64().unwrap_or(0.0) + r["eval_s"].as_f64().unwrap_or(0.0)
                );
                continue;
            }
            if let Some(budget) = a.budget_min {
                let estimate = expected_run_s(&keep, m.name);
                if t_all.elapsed().as_secs_f64() + estimate > 60.0 * budget {
                    over_budget = true;
                    continue;
                }
            }
            let record = run_one(a, &work, m, seed, &plan, plan_v)?;
            let f = record_path(&keep, m.name, seed);
            std::fs::write(&f, serde_json::to_string(&record).map_err(|e| e.to_string())?)
                .map_err(|e| format!("{}: {e}", f.display()))?;
            println!(
                "  {:<12} seed {seed}: success {:>5.1}% ({:.0} s train, {:.0} s eval)",
                m.name,
                100.0 * record["rate"].as_f64().unwrap_or(f64::NAN),
                record["train_s"].as_f64().unwrap_or(0.0),
                record["eval_s"].as_f64().unwrap_or(0.0)
            );
        }
    }
    // The summary and its verdicts cover every method, so they wait for every method's runs,
    // whichever methods this invocation trained.
    let progress_file = a.out.join(format!("sim-{tag}-progress.md"));
    let left = unrecorded(&keep, &all, &plan, a.lr)?;
    if !left.is_empty() {
        progress(&progress_file, &keep, &all, seeds, &left)?;
        let why = match a.budget_min {
            Some(b) if over_budget => format!("stopped by --budget-min {b:.0}"),
            _ => "--methods left other methods out".to_string(),
        };
        println!(
            "{why}: {} run(s) left ({}), so no summary yet; the same command without --methods resumes",
            left.len(),
            left.join(", ")
        );
        return Ok(());
    }
    // References on the same scenes.
    let mut refs = BTreeMap::new();
    for r in ["expert", "random"] {
        let f = evals.join(format!("reference-{r}.json"));
        if !f.exists() {
            let n = episodes.to_string();
            lmoe(&["sim", "eval", "--reference", r, "--episodes", &n, "--seed", "1000", "--json-out", p(&f)])?;
        }
        refs.insert(r, success_rate(&f)?);
    }
    summarise(a, &keep, &all, &plan, &probe, &refs, t_all.elapsed().as_secs_f64())?;
    // The summary is written: the progress file it replaces goes.
    if progress_file.exists() {
        std::fs::remove_file(&progress_file).map_err(|e| format!("{}: {e}", progress_file.display()))?;
    }
    Ok(())
}

/// The runs of the sweep that no record of its plan covers yet (`method-sSEED`), over
/// `methods` and the plan's seeds; an error when a record of another plan is in the way.
fn unrecorded(keep: &Path, methods: &[Method], plan: &Plan, lr: f64) -> Result<Vec<String>, String> {
    let mut left = Vec::new();
    for seed in 0..plan.seeds {
        for m in methods {
            if recorded(keep, m, seed, &plan_of(m, plan, lr))?.is_none() {
                left.push(format!("{}-s{seed}", m.name));
            }
        }
    }
    Ok(left)
}

/// The runs a partial sweep has recorded, for the reader before the summary exists.
fn progress(file: &Path, keep: &Path, every: &[Method], seeds: u64, left: &[String]) -> Result<(), String> {
    let mut md = format!(
        "# Simulated benchmark, full sweep: progress\n\nNot the summary: {} of {} runs are recorded (in `{}`); no verdict is drawn before all are. Left: {}.\n\n| run | what | success | Wilson 95% | train min | eval min |\n|---|---|---|---|---|---|\n",
        every.len() * seeds as usize - left.len(),
        every.len() * seeds as usize,
        keep.display(),
        left.join(", ")
    );
    for seed in 0..seeds {
        for m in every {
            let f = record_path(keep, m.name, seed);
            if !f.exists() {
                continue;
            }
            let r = read_json(&f)?;
            let (k, n) =
                (r["successes"].as_u64().unwrap_or(0) as usize, r["episodes_total"].as_u64().unwrap_or(0) as usize);
            let (lo, hi) = lmoe_sim::stats::wilson(k, n, 1.959964);
            md.push_str(&format!(
                "| {}-s{seed} | {} | {:.1}% ({k}/{n}) | {:.1}-{:.1}% | {:.1} | {:.1} |\n",
                m.name,
                m.what,
                100.0 * k as f64 / n.max(1) as f64,
                100.0 * lo,
                100.0 * hi,
                r["train_s"].as_f64().unwrap_or(0.0) / 60.0,
                r["eval_s"].as_f64().unwrap_or(0.0) / 60.0
            ));
        }
    }
    std::fs::write(file, md).map_err(|e| format!("{}: {e}", file.display()))
}

/// The time a run of `method` is expected to take: the longest recorded run of that
/// method, else of any, else nothing known (0).
fn expected_run_s(keep: &Path, method: &str) -> f64 {
    let mut any: f64 = 0.0;
    let mut mine: Option<f64> = None;
    for e in std::fs::read_dir(keep).into_iter().flatten().flatten() {
        let Ok(r) = read_json(&e.path()) else { continue };
        let t = r["train_s"].as_f64().unwrap_or(0.0) + r["eval_s"].as_f64().unwrap_or(0.0);
        any = any.max(t);
        if r["method"].as_str() == Some(method) {
            mine = Some(mine.unwrap_or(0.0).max(t));
        }
    }
    mine.unwrap_or(any)
}

/// Train (or resume) and evaluate one method at one seed; its record.
fn run_one(a: &SimArgs, work: &Path, m: &Method, seed: u64, plan: &Plan, plan_v: Value) -> Result<Value, String> {
    let run = work.join(format!("runs/{}-s{seed}", m.name));
    let eval = work.join(format!("evals/{}-s{seed}.json", m.name));
    let steps = plan.steps;
    let log_file = run.join("log.jsonl");
    let done = std::fs::read_to_string(&log_file)
        .is_ok_and(|l| l.lines().last().is_some_and(|x| x.contains(&format!("\"step\":{steps},"))));
    if !done {
        let (st, b, lr, sd) = (steps.to_string(), plan.batch.to_string(), a.lr.to_string(), seed.to_string());
        let ve = (steps / 10).max(1).to_string();
        // Saved six times a run, so an interrupted run loses at most a sixth of it.
        let se = (steps / 6).max(1).to_string();
        let dataset = work.join(if m.blind { "demos-blind" } else { "demos" });
        let cfg = work.join(format!("config-{}.json", m.name));
        let mut args = vec!["train", "--data", p(&dataset), "--config", p(&cfg), "--backbone", "sim"];
        args.extend(["--steps", &st, "--batch", &b, "--lr", &lr, "--modulation", m.modulation, "--seed", &sd]);
        args.extend(["--val-every", &ve, "--save-every", &se]);
        // `lmoe train` writes to --out, and --resume names the run to continue (here the same).
        args.extend(["--out", p(&run)]);
        if run.join("state.safetensors").exists() {
            args.extend(["--resume", p(&run)]);
        }
        lmoe(&args)?;
    }
    // The training time the log measured (across resumes: each part's last elapsed_s).
    let log = std::fs::read_to_string(&log_file).map_err(|e| format!("{}: {e}", log_file.display()))?;
    let train_s = train_seconds(&log);
    let t_eval = Instant::now();
    if !eval.exists() {
        let (n, ck) = (plan.episodes.to_string(), run.join("policy.safetensors"));
        let mut args = vec!["sim", "eval", "--checkpoint", p(&ck), "--episodes", &n, "--seed", "1000"];
        args.extend(["--json-out", p(&eval)]);
        if m.blind {
            args.extend(["--instruction", BLIND]);
        }
        lmoe(&args)?;
    }
    let report = read_json(&eval)?;
    let eval_s = report["wall_s"].as_f64().unwrap_or_else(|| t_eval.elapsed().as_secs_f64());
    let o = outcomes(&report, &eval)?;
    let k = o.values().filter(|&&s| s).count();
    let rows: Vec<Value> = o.iter().map(|((t, j), ok)| json!([t, j, ok])).collect();
    Ok(json!({"method": m.name, "seed": seed, "plan": plan_v, "train_s": train_s, "eval_s": eval_s,
        "successes": k, "episodes_total": o.len(), "rate": k as f64 / o.len().max(1) as f64,
        "outcomes": report["outcomes"], "episodes": rows, "curves": curves(&log)}))
}

/// Training seconds from a run's log: `elapsed_s` restarts at every resume, so the sum of
/// each stretch's last value.
fn train_seconds(log: &str) -> f64 {
    let mut total = 0.0;
    let mut last = 0.0;
    for v in log.lines().filter_map(|l| serde_json::from_str::<Value>(l).ok()) {
        let e = v["elapsed_s"].as_f64().unwrap_or(0.0);
        if e < last {
            total += last;
        }
        last = e;
    }
    total + last
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh scratch path (not created) for one test.
    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("lmoe-bench-sim-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// The full sweep's plan at its default lr, as the committed records were run.
    const FULL: Plan = Plan { seeds: 3, steps: 6000, batch: 32, demos: 100, episodes: 50 };

    #[test]
    fn only_a_record_of_the_same_plan_counts_as_done_over_every_method() {
        let keep = scratch("keep");
        std::fs::create_dir_all(&keep).unwrap();
        let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("results/sim-full-runs/base-s0.json");
        std::fs::copy(&committed, keep.join("base-s0.json")).unwrap();
        let all = methods();
        let left = unrecorded(&keep, &all, &FULL, 5e-4).unwrap();
        assert_eq!(left.len(), all.len() * 3 - 1, "{left:?}");
        assert!(!left.iter().any(|r| r == "base-s0"), "{left:?}");
        for r in ["base-s1", "blind-s0", "mgda-s2", "famo-s0"] {
            assert!(left.iter().any(|x| x == r), "{r} missing from {left:?}");
        }
        // The same record read by a sweep of another lr is refused, not counted or skipped.
        let err = unrecorded(&keep, &all, &FULL, 1e-3).unwrap_err();
        assert!(err.contains("another plan") && err.contains("base-s0.json"), "{err}");
        std::fs::remove_dir_all(&keep).unwrap();
    }

    #[test]
    fn an_unknown_method_is_refused_before_anything_is_written() {
        let root = scratch("unknown");
        let a = SimArgs {
            quick: true,
            seeds: None,
            steps: None,
            demos: None,
            episodes: None,
            batch: None,
            lr: 5e-4,
            methods: vec!["base".into(), "mgdaa".into()],
            work: root.join("work"),
            out: root.join("out"),
            keep: None,
            budget_min: None,
        };
        let err = sim(&a).unwrap_err();
        assert!(err.contains("\"mgdaa\"") && err.contains("mgda"), "{err}");
        assert!(!root.exists(), "{} was created", root.display());
    }
}
