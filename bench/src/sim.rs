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
//! Everything lands in `--work` (datasets, runs, evaluations), so an interrupted sweep
//! resumes where it stopped; the summary goes to `--out`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use lmoe_model::PolicyConfig;
use lmoe_tools::svg;
use serde_json::{json, Value};

use crate::util::lmoe_exe;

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
    /// Only these methods (default: all).
    #[arg(long, value_delimiter = ',')]
    pub methods: Vec<String>,
    /// Datasets, runs and evaluations (kept between invocations: the sweep resumes).
    #[arg(long, default_value = "target/sim-sweep")]
    pub work: PathBuf,
    /// Summary, JSON and plots.
    #[arg(long, default_value = "bench/results")]
    pub out: PathBuf,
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

fn with(base: &PolicyConfig, f: impl FnOnce(&mut Value)) -> PolicyConfig {
    let mut v = serde_json::to_value(base).expect("a config serialises");
    f(&mut v);
    PolicyConfig::from_json_str(&v.to_string()).expect("a valid variant of the sim config")
}

fn trainable(c: &PolicyConfig) -> usize {
    lmoe_model::policy::trainable_params(c).expect("a valid config")
}

/// Ne = 1 with its expert widened until the policy has as many trainable parameters as
/// the base's Ne = 4 (within one hidden unit's worth).
fn param_matched_single_expert(base: &PolicyConfig) -> PolicyConfig {
    let target = trainable(base) as i64;
    (1..=64 * base.moe.expert_hidden)
        .map(|h| {
            with(base, |v| {
                v["moe"]["experts"] = json!(1);
                v["moe"]["expert_hidden"] = json!(h);
            })
        })
        .min_by_key(|c| (trainable(c) as i64 - target).abs())
        .expect("some width")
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

fn p(path: &Path) -> &str {
    path.to_str().expect("UTF-8 paths")
}

/// Per-episode success of one evaluation file, keyed by (task, scene).
fn outcomes(file: &Path) -> Result<BTreeMap<(u64, u64), bool>, String> {
    let v: Value = serde_json::from_slice(&std::fs::read(file).map_err(|e| format!("{}: {e}", file.display()))?)
        .map_err(|e| format!("{}: {e}", file.display()))?;
    let eps = v["episodes"].as_array().ok_or_else(|| format!("{}: no episodes", file.display()))?;
    Ok(eps
        .iter()
        .map(|e| {
            ((e["task"].as_u64().unwrap_or(0), e["scene"].as_u64().unwrap_or(0)), e["success"].as_bool() == Some(true))
        })
        .collect())
}

/// The fraction of an evaluation file's episodes that succeeded.
fn success_rate(file: &Path) -> Result<f64, String> {
    let o = outcomes(file)?;
    Ok(o.values().filter(|&&s| s).count() as f64 / o.len().max(1) as f64)
}

pub fn sim(a: &SimArgs) -> Result<(), String> {
    let t_all = Instant::now();
    let seeds = a.seeds.unwrap_or(if a.quick { 1 } else { 3 });
    let steps = a.steps.unwrap_or(if a.quick { 300 } else { 6000 });
    let batch = a.batch.unwrap_or(if a.quick { 16 } else { 32 });
    let demos = a.demos.unwrap_or(if a.quick { 10 } else { 100 });
    let episodes = a.episodes.unwrap_or(if a.quick { 10 } else { 50 });
    let tag = if a.quick { "quick" } else { "full" };
    let work = a.work.join(tag);
    std::fs::create_dir_all(&work).map_err(|e| format!("{}: {e}", work.display()))?;
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let all = methods();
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

    // Train and evaluate every method and seed (skipping what is done).
    let evals = work.join("evals");
    std::fs::create_dir_all(&evals).map_err(|e| format!("{}: {e}", evals.display()))?;
    for m in &chosen {
        let cfg = work.join(format!("config-{}.json", m.name));
        std::fs::write(&cfg, serde_json::to_string_pretty(&m.config).map_err(|e| e.to_string())?)
            .map_err(|e| e.to_string())?;
        for seed in 0..seeds {
            let run = work.join(format!("runs/{}-s{seed}", m.name));
            let eval = evals.join(format!("{}-s{seed}.json", m.name));
            let t0 = Instant::now();
            let done = std::fs::read_to_string(run.join("log.jsonl"))
                .is_ok_and(|l| l.lines().last().is_some_and(|x| x.contains(&format!("\"step\":{steps},"))));
            if !done {
                let (st, b, lr, sd) = (steps.to_string(), batch.to_string(), a.lr.to_string(), seed.to_string());
                let ve = (steps / 10).max(1).to_string();
                let dataset = if m.blind { &blind_data } else { &data };
                let mut args = vec!["train", "--data", p(dataset), "--config", p(&cfg), "--backbone", "sim"];
                args.extend(["--steps", &st, "--batch", &b, "--lr", &lr, "--modulation", m.modulation, "--seed", &sd]);
                args.extend(["--val-every", &ve, "--save-every", &st]);
                if run.join("state.safetensors").exists() {
                    args.extend(["--resume", p(&run)]);
                } else {
                    args.extend(["--out", p(&run)]);
                }
                lmoe(&args)?;
            }
            if !eval.exists() {
                let (n, ck) = (episodes.to_string(), run.join("policy.safetensors"));
                let mut args = vec!["sim", "eval", "--checkpoint", p(&ck), "--episodes", &n, "--seed", "1000"];
                args.extend(["--json-out", p(&eval)]);
                if m.blind {
                    args.extend(["--instruction", BLIND]);
                }
                lmoe(&args)?;
            }
            println!(
                "  {:<12} seed {seed}: success {:>5.1}% ({:.0} s)",
                m.name,
                100.0 * success_rate(&eval)?,
                t0.elapsed().as_secs_f64()
            );
        }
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
    let plan = Plan { seeds, steps, batch, demos, episodes };
    summarise(a, &work, &chosen, &plan, &probe, &refs, t_all.elapsed().as_secs_f64())
}

/// One episode of a method: (seed, task, scene) and whether it succeeded.
type Pair = ((u64, u64, u64), bool);

/// Every (seed, task, scene) outcome of a method, in a fixed order.
fn pooled(work: &Path, method: &str, seeds: u64) -> Result<Vec<Pair>, String> {
    let mut v = Vec::new();
    for s in 0..seeds {
        for ((t, j), ok) in outcomes(&work.join(format!("evals/{method}-s{s}.json")))? {
            v.push(((s, t, j), ok));
        }
    }
    Ok(v)
}

/// What a sweep ran.
#[derive(Clone, Copy)]
struct Plan {
    seeds: u64,
    steps: usize,
    batch: usize,
    demos: usize,
    episodes: usize,
}

fn summarise(
    a: &SimArgs,
    work: &Path,
    chosen: &[&Method],
    plan: &Plan,
    probe: &Value,
    refs: &BTreeMap<&str, f64>,
    wall_s: f64,
) -> Result<(), String> {
    use lmoe_sim::stats::{paired_bootstrap, wilson};
    let Plan { seeds, steps, batch, demos, episodes } = *plan;
    let tag = if a.quick { "quick" } else { "full" };
    let mut rows = Vec::new();
    let mut md = format!(
        "# Simulated benchmark: the paper's four claims ({tag} sweep)\n\n`lmoe-bench sim{}`: {seeds} seed(s), {steps} steps at batch {}, lr {}, {demos} demonstrations per task, {episodes} evaluation episodes per task per seed (held-out scenes, the same scenes and noise for every method). Wall time {:.1} min.\n\nProbe gate (ridge from the frozen sim backbone's tokens to block positions, held-out scenes): min R^2 {:.4}, mean {:.4} (gate 0.9).\n\n| method | what | trainable params | success | Wilson 95% | per seed |\n|---|---|---|---|---|---|\n",
        if a.quick { " --quick" } else { "" },
        batch,
        a.lr,
        wall_s / 60.0,
        probe["r2_blocks_min"].as_f64().unwrap_or(f64::NAN),
        probe["r2_blocks_mean"].as_f64().unwrap_or(f64::NAN),
    );
    let mut rate_of = BTreeMap::new();
    for m in chosen {
        let v = pooled(work, m.name, seeds)?;
        let k = v.iter().filter(|x| x.1).count();
        let (lo, hi) = wilson(k, v.len(), 1.959964);
        let per_seed: Vec<f64> = (0..seeds)
            .map(|s| {
                let e: Vec<_> = v.iter().filter(|x| x.0 .0 == s).collect();
                e.iter().filter(|x| x.1).count() as f64 / e.len().max(1) as f64
            })
            .collect();
        let rate = k as f64 / v.len().max(1) as f64;
        rate_of.insert(m.name, rate);
        md.push_str(&format!(
            "| {} | {} | {} | {:.1}% ({k}/{}) | {:.1}-{:.1}% | {} |\n",
            m.name,
            m.what,
            trainable(&m.config),
            100.0 * rate,
            v.len(),
            100.0 * lo,
            100.0 * hi,
            per_seed.iter().map(|r| format!("{:.0}%", 100.0 * r)).collect::<Vec<_>>().join(", ")
        ));
        rows.push(json!({"method": m.name, "what": m.what, "trainable": trainable(&m.config), "successes": k,
            "episodes": v.len(), "rate": rate, "wilson95": [lo, hi], "per_seed": per_seed, "modulation": m.modulation}));
    }
    md.push_str(&format!(
        "| expert | the scripted expert | - | {:.1}% | | |\n| random | uniform random actions | - | {:.1}% | | |\n| language-blind bound | any policy that ignores the instruction: the six tasks start from the same pixels and an episode ends at its first placement, so at most one task's episode can succeed on any trajectory | - | at most 16.7% | | |\n\n",
        100.0 * refs.get("expert").copied().unwrap_or(f64::NAN),
        100.0 * refs.get("random").copied().unwrap_or(f64::NAN)
    ));
    md.push_str("## Verdicts\n\nRule, fixed before the runs (bench/src/sim.rs): the paired difference of success rates (method minus ablation) over every (seed, task, scene), 95% percentile bootstrap over the pairs (10,000 resamples): reproduced when the interval is above 0, contradicted when below 0, inconclusive otherwise.\n\n| claim | comparison | difference | 95% interval | verdict |\n|---|---|---|---|---|\n");
    let have = |n: &str| chosen.iter().any(|m| m.name == n);
    let mut verdicts = Vec::new();
    let diff = |x: &str, y: &str| -> Result<(f64, f64, f64), String> {
        let (vx, vy) = (pooled(work, x, seeds)?, pooled(work, y, seeds)?);
        if vx.iter().map(|e| e.0).ne(vy.iter().map(|e| e.0)) {
            return Err(format!("{x} and {y} were evaluated on different episodes"));
        }
        let (bx, by): (Vec<bool>, Vec<bool>) = vx.iter().zip(&vy).map(|(p, q)| (p.1, q.1)).unzip();
        Ok(paired_bootstrap(&bx, &by, 10_000, 0.05, 17))
    };
    for (claim, x, y, words) in CLAIMS {
        if !(have(x) && have(y)) {
            continue;
        }
        let (d, lo, hi) = diff(x, y)?;
        let verdict = if lo > 0.0 {
            "reproduced"
        } else if hi < 0.0 {
            "contradicted"
        } else {
            "inconclusive"
        };
        md.push_str(&format!(
            "| {claim}: {words} | {x} vs {y} | {:+.1} pts | {:+.1} to {:+.1} | **{verdict}** |\n",
            100.0 * d,
            100.0 * lo,
            100.0 * hi
        ));
        verdicts.push(json!({"claim": claim, "words": words, "a": x, "b": y, "difference": d, "ci95": [lo, hi], "verdict": verdict}));
    }
    md.push_str("\nReported beside them (not deciding a claim):\n\n| | comparison | difference | 95% interval |\n|---|---|---|---|\n");
    let mut secondary = Vec::new();
    for (claim, x, y) in SECONDARY {
        if !(have(x) && have(y)) {
            continue;
        }
        let (d, lo, hi) = diff(x, y)?;
        md.push_str(&format!(
            "| {claim} | {x} vs {y} | {:+.1} pts | {:+.1} to {:+.1} |\n",
            100.0 * d,
            100.0 * lo,
            100.0 * hi
        ));
        secondary.push(json!({"claim": claim, "a": x, "b": y, "difference": d, "ci95": [lo, hi]}));
    }

    // D4's training metrics, seed 0.
    let mut charts = Vec::new();
    for (key, title) in [
        ("loss_mix", "D4: training L_mix (seed 0)"),
        ("val_nll", "D4: Val-NLL (seed 0)"),
        ("grad_cos", "D4: GradCos between experts' gradients (seed 0)"),
        ("load_var", "D4: LoadVar (seed 0)"),
    ] {
        let mut series = Vec::new();
        let mut xs = Vec::new();
        for m in ["base", "mgda", "famo"].into_iter().filter(|m| have(m)) {
            let log = std::fs::read_to_string(work.join(format!("runs/{m}-s0/log.jsonl"))).unwrap_or_default();
            let pts: Vec<(f64, f64)> = log
                .lines()
                .filter_map(|l| serde_json::from_str::<Value>(l).ok())
                .filter_map(|v| Some((v["step"].as_f64()?, v[key].as_f64()?)))
                .collect();
            // Averaged over windows of 1% of the run, so the curves are readable.
            let w = (pts.len() / 100).max(1);
            let avg: Vec<(f64, f64)> = pts
                .chunks(w)
                .map(|c| (c.last().map_or(0.0, |x| x.0), c.iter().map(|x| x.1).sum::<f64>() / c.len() as f64))
                .collect();
            if xs.is_empty() {
                xs = avg.iter().map(|x| x.0).collect();
            }
            let mut ys: Vec<f64> = avg.iter().map(|x| x.1).collect();
            ys.resize(xs.len(), f64::NAN);
            series.push((if m == "base" { "none" } else { m }, ys));
        }
        if !xs.is_empty() && series.iter().any(|s| s.1.iter().any(|v| v.is_finite())) {
            charts.push(svg::lines(title, "step", key, &xs, &series));
        }
    }
    let labels: Vec<String> = chosen.iter().map(|m| m.name.to_string()).collect();
    let success: Vec<f64> = chosen.iter().map(|m| 100.0 * rate_of[m.name]).collect();
    charts.insert(
        0,
        svg::bars(
            &format!("closed-loop success per method ({tag} sweep)"),
            "% of episodes",
            &labels,
            &[("success", success)],
            false,
        ),
    );
    let svg_name = format!("sim-{tag}.svg");
    std::fs::write(a.out.join(&svg_name), svg::stack(&charts)).map_err(|e| e.to_string())?;
    md.push_str(&format!(
        "\nPlots: [{svg_name}]({svg_name}) (success per method; D4's L_mix, Val-NLL, GradCos and LoadVar).\n"
    ));
    std::fs::write(a.out.join(format!("sim-{tag}.md")), &md).map_err(|e| e.to_string())?;
    let j = json!({"sweep": tag, "seeds": seeds, "steps": steps, "batch": batch, "lr": a.lr, "demos_per_task": demos,
        "episodes_per_task_per_seed": episodes, "wall_s": wall_s, "probe": probe, "methods": rows, "references": refs,
        "verdicts": verdicts, "secondary": secondary});
    std::fs::write(a.out.join(format!("sim-{tag}.json")), serde_json::to_string_pretty(&j).map_err(|e| e.to_string())?)
        .map_err(|e| e.to_string())?;
    println!("{md}");
    Ok(())
}
