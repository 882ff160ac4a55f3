//! The Meta-World summary, a function of the records in `--keep` alone (no run, no clock,
//! no git): success per task and method with Wilson intervals, the verdicts of
//! `bench/metaworld/PROTOCOL.md` with intervals that resample seeds and episodes, the
//! routing per task, the times, and the filmed episodes; as Markdown, JSON and SVG.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use lmoe_sim::stats::{paired_bootstrap, seed_bootstrap, wilson};

use crate::ablation::verdict;
use lmoe_tools::svg;
use serde_json::{json, Value};

/// The protocol's methods in their order, then the references.
const METHODS: [&str; 8] = ["base", "blind", "m1", "ne1-total", "ne1-active", "mgda-steps", "mgda-wall", "state"];
const REFERENCES: [&str; 2] = ["expert", "random"];

/// The claims: (claim, method, comparison, in words). Each verdict is the difference
/// method minus comparison.
const CLAIMS: [(&str, &str, &str, &str); 6] = [
    ("D1", "base", "blind", "language tells the tasks apart (LCVR)"),
    ("D2", "base", "m1", "several MDN components beat one"),
    ("D3", "base", "ne1-total", "several experts beat one at matched total parameters"),
    ("D3", "base", "ne1-active", "several experts beat one at matched active parameters"),
    ("D4", "mgda-steps", "base", "MGDA helps at the same steps"),
    ("D4", "mgda-wall", "base", "MGDA helps at the same training time"),
];

/// Above this share of all evaluation steps on one expert, the gate is named collapsed.
const COLLAPSED: f64 = 0.95;

/// The two-level bootstrap's draws and seed (fixed: the summary is reproducible).
const RESAMPLES: usize = 10_000;
const BOOT_SEED: u64 = 17;

fn label(n: &str) -> String {
    match n {
        "base" => "lmoe served, pixels (base)".into(),
        "state" => "lmoe served, state (control)".into(),
        "expert" => "scripted expert (noise 0.1)".into(),
        "random" => "uniform random actions".into(),
        other => format!("lmoe served, {other}"),
    }
}

/// One run's record: its name, seed, the whole JSON, and its episodes' outcomes.
struct Record {
    run: String,
    seed: u64,
    v: Value,
    /// (task, episode) -> success.
    outcomes: BTreeMap<(String, u64), bool>,
}

impl Record {
    fn new(run: String, seed: u64, v: Value) -> Self {
        let outcomes = v["episodes"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|e| Some(((e["task"].as_str()?.to_string(), e["episode"].as_u64()?), e["success"].as_bool()?)))
            .collect();
        Self { run, seed, v, outcomes }
    }
}

fn load(keep: &Path) -> Result<Vec<Record>, String> {
    let mut out = Vec::new();
    let dir = std::fs::read_dir(keep).map_err(|e| format!("{}: {e}", keep.display()))?;
    let mut files: Vec<_> =
        dir.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x == "json")).collect();
    files.sort();
    for f in files {
        let v: Value = serde_json::from_slice(&std::fs::read(&f).map_err(|e| format!("{}: {e}", f.display()))?)
            .map_err(|e| format!("{}: {e}", f.display()))?;
        let (Some(run), Some(seed)) = (v["run"].as_str().map(str::to_string), v["plan"]["seed"].as_u64()) else {
            return Err(format!("{}: a record names its run and its plan's seed", f.display()));
        };
        out.push(Record::new(run, seed, v));
    }
    Ok(out)
}

/// A success count with its Wilson interval, as the tables print it.
fn cell(k: usize, n: usize) -> String {
    let (lo, hi) = wilson(k, n, 1.959964);
    let rate = if n > 0 { k as f64 / n as f64 } else { 0.0 };
    format!("{k}/{n} ({:.0}%, {:.0}-{:.0}%)", 100.0 * rate, 100.0 * lo, 100.0 * hi)
}

/// Write `metaworld-{tag}.md`, `.json` and `.svg` into `out` from the records in `keep`.
pub fn write(keep: &Path, out: &Path, tag: &str) -> Result<(), String> {
    let (md, j, charts) = from_records(keep, out, tag)?;
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let stem = out.join(format!("metaworld-{tag}"));
    let files = [
        (stem.with_extension("md"), md),
        (stem.with_extension("json"), serde_json::to_string_pretty(&j).map_err(|e| e.to_string())? + "\n"),
        (stem.with_extension("svg"), svg::stack(&charts)),
    ];
    for (f, text) in files {
        std::fs::write(&f, text).map_err(|e| format!("{}: {e}", f.display()))?;
        println!("metaworld: wrote {}", f.display());
    }
    Ok(())
}

/// The summary of the records in `keep`, with the convergence pilot's from
/// `results/metaworld-pilot-runs` when the full sweep has them beside its own.
fn from_records(keep: &Path, results: &Path, tag: &str) -> Result<(String, Value, Vec<svg::Chart>), String> {
    let records = load(keep)?;
    let (mut md, mut j, charts) = summarise(&records, tag)?;
    let pilot_dir = results.join("metaworld-pilot-runs");
    if tag == "full" && pilot_dir.exists() {
        let (text, v) = pilot(&records, &load(&pilot_dir)?)?;
        md.push_str(&text);
        j["pilot"] = v;
    }
    Ok((md, j, charts))
}

/// The convergence pilot (bench/metaworld/PROTOCOL.md, "The pilot"): base at seed 0 at two
/// step counts, paired over the (task, episode) outcomes; base has not converged at the
/// fewer steps when the interval of the difference is above 0. The longer run is the
/// sweep's base once the pilot changed the plan, the pilot's own before.
fn pilot(records: &[Record], pilot: &[Record]) -> Result<(String, Value), String> {
    let steps = |r: &Record| r.v["plan"]["steps"].as_u64().unwrap_or(0);
    let mut runs: Vec<&Record> = pilot.iter().chain(records).filter(|r| r.run == "base" && r.seed == 0).collect();
    runs.sort_by_key(|r| steps(r));
    let (Some(&short), Some(&long)) = (runs.first(), runs.last()) else {
        return Err("the pilot needs base at seed 0 at two step counts".into());
    };
    let (long_steps, short_steps) = (steps(long), steps(short));
    if long_steps == short_steps {
        return Err("the pilot needs base at seed 0 at two step counts".into());
    }
    let (long, short) = (&long.outcomes, &short.outcomes);
    let keys: Vec<_> = short.keys().filter(|k| long.contains_key(*k)).cloned().collect();
    if keys.len() != short.len() || keys.len() != long.len() {
        return Err(format!("the pilot's episodes ({}) are not the sweep's ({})", long.len(), short.len()));
    }
    let a: Vec<bool> = keys.iter().map(|k| long[k]).collect();
    let b: Vec<bool> = keys.iter().map(|k| short[k]).collect();
    let (diff, lo, hi) = paired_bootstrap(&a, &b, RESAMPLES, 0.05, BOOT_SEED);
    let (ka, kb) = (a.iter().filter(|&&x| x).count(), b.iter().filter(|&&x| x).count());
    let converged = lo <= 0.0;
    let text = format!(
        "\n## Convergence pilot\n\nThe rule, fixed before the pilot ran (bench/metaworld/PROTOCOL.md): base at seed 0 trained for {long_steps} steps against {short_steps}, paired over the same {} held-out episodes, 95% percentile interval of {RESAMPLES} bootstrap resamples; base has not converged at {short_steps} steps when the interval is above 0.\n\n| base | successes |\n|---|---|\n| {long_steps} steps | {} |\n| {short_steps} steps (`metaworld-pilot-runs/`) | {} |\n\nDifference {:+.1} points, interval {:+.1} to {:+.1}: {}.\n",
        keys.len(),
        cell(ka, a.len()),
        cell(kb, b.len()),
        100.0 * diff,
        100.0 * lo,
        100.0 * hi,
        if converged {
            format!("the interval is not above 0, so {short_steps} steps stand for every method")
        } else {
            format!("**not converged** at {short_steps} steps: every method of every seed trains for {long_steps}")
        }
    );
    let v = json!({"steps": long_steps, "against_steps": short_steps, "episodes": keys.len(), "successes": ka,
        "against_successes": kb, "difference": diff, "interval": [lo, hi], "converged": converged});
    Ok((text, v))
}

fn summarise(records: &[Record], tag: &str) -> Result<(String, Value, Vec<svg::Chart>), String> {
    let get = |run: &str, seed: u64| records.iter().find(|r| r.run == run && r.seed == seed);
    let seeds: BTreeSet<u64> = records.iter().map(|r| r.seed).collect();
    let present: Vec<&str> =
        METHODS.iter().chain(REFERENCES.iter()).copied().filter(|m| records.iter().any(|r| r.run == *m)).collect();
    let trained: Vec<&str> = present.iter().copied().filter(|m| METHODS.contains(m)).collect();
    let commits: BTreeSet<&str> = records.iter().filter_map(|r| r.v["commit"].as_str()).collect();
    let worlds: BTreeSet<&str> = records.iter().filter_map(|r| r.v["world"].as_str()).collect();
    let plan = trained.first().and_then(|m| records.iter().find(|r| r.run == *m)).map(|r| r.v["plan"].clone());
    let plan = plan.unwrap_or(Value::Null);
    let seed_list = seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    let mut md = format!(
        "# Meta-World MT10 through the served processes ({tag} run)\n\n`cargo run --release -p lmoe-bench -- metaworld{}` (this file: `--summary-only`, from the records in `metaworld-{tag}-runs/`), commits {}, world {}: seeds {seed_list}; {} demonstrations per task, {} training steps at batch {}, lr {}, {}x{} `corner` frames, {} evaluation episodes per task per seed on held-out variants (Meta-World's own `info[\"success\"]` within 500 steps), every action from `lmoe serve` on the frozen SYNTHETIC `sim` backbone (seeded random CLIP, not a trained model).\n\nMethods run: {}. {}\n\n",
        if tag == "quick" { " --quick" } else { "" },
        commits.iter().copied().collect::<Vec<_>>().join(", "),
        worlds.iter().copied().collect::<Vec<_>>().join(", "),
        plan["demos_per_task"],
        plan["steps"],
        plan["batch"],
        plan["lr"],
        plan["size"],
        plan["size"],
        plan["episodes_per_task"],
        trained.join(", "),
        if trained.len() == METHODS.len() && seeds.len() >= 5 {
            "The protocol's eight methods at five seeds or more (bench/metaworld/PROTOCOL.md)."
        } else {
            "Not yet the whole protocol (bench/metaworld/PROTOCOL.md: eight methods, five seeds): what is here is what the records hold."
        }
    );
    for &s in &seeds {
        if let Some(p) = get("probe", s) {
            md.push_str(&format!("{}\n\n", probe_line(s, &p.v)));
        }
    }

    // Success per task, pooled over the seeds each method has.
    let tasks: Vec<String> = {
        let mut t: Vec<String> = Vec::new();
        // In the harness's order (MT10's), as the episodes come.
        for r in records.iter().filter(|r| present.contains(&r.run.as_str())) {
            for task in r.v["episodes"].as_array().into_iter().flatten().filter_map(|e| e["task"].as_str()) {
                if !t.iter().any(|x| x == task) {
                    t.push(task.to_string());
                }
            }
        }
        t
    };
    let pooled = |m: &str, task: Option<&str>| -> (usize, usize) {
        let o: Vec<bool> = records
            .iter()
            .filter(|r| r.run == m)
            .flat_map(|r| r.outcomes.iter().filter(|((t, _), _)| task.is_none_or(|x| x == t)).map(|(_, &s)| s))
            .collect();
        (o.iter().filter(|&&s| s).count(), o.len())
    };
    md.push_str("## Success\n\n| task |");
    for m in &present {
        md.push_str(&format!(" {} |", label(m)));
    }
    md.push_str(&format!("\n|---|{}\n", "---|".repeat(present.len())));
    let mut bars: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    // (method, task or None for all) -> (successes, episodes), counted once.
    let mut counts: BTreeMap<(&str, Option<&str>), (usize, usize)> = BTreeMap::new();
    let mut methods_json = serde_json::Map::new();
    for task in tasks.iter().map(|t| Some(t.as_str())).chain([None]) {
        md.push_str(&format!("| {} |", task.unwrap_or("**mean**")));
        for m in &present {
            let (k, n) = pooled(m, task);
            counts.insert((m, task), (k, n));
            md.push_str(&format!(" {} |", cell(k, n)));
            bars.entry(m).or_default().push(100.0 * k as f64 / n.max(1) as f64);
        }
        md.push('\n');
    }
    md.push_str("| per seed |");
    for m in &present {
        let per: Vec<String> = seeds
            .iter()
            .filter_map(|&s| get(m, s))
            .map(|r| {
                let o = &r.outcomes;
                format!(
                    "s{}: {:.0}%",
                    r.seed,
                    100.0 * o.values().filter(|&&x| x).count() as f64 / o.len().max(1) as f64
                )
            })
            .collect();
        md.push_str(&format!(" {} |", per.join(", ")));
        let (k, n) = counts[&(*m, None)];
        let (lo, hi) = wilson(k, n, 1.959964);
        let per_task: BTreeMap<&str, Value> = tasks
            .iter()
            .map(|t| {
                let (k, n) = counts[&(*m, Some(t.as_str()))];
                (t.as_str(), json!({"successes": k, "episodes": n}))
            })
            .collect();
        methods_json.insert(m.to_string(), json!({"successes": k, "episodes": n, "rate": k as f64 / n.max(1) as f64,
            "wilson95": [lo, hi], "per_task": per_task, "seeds": seeds.iter().filter(|&&s| get(m, s).is_some()).collect::<Vec<_>>()}));
    }
    md.push_str("\n\n");

    // Verdicts.
    let mut verdicts = Vec::new();
    md.push_str(&format!("## Verdicts\n\nThe rule, fixed before the runs (bench/metaworld/PROTOCOL.md): the difference of success rates (method minus comparison, the mean of the seeds' differences over their paired (task, episode) outcomes), with a 95% interval from a two-level bootstrap that resamples the seeds, then each resampled seed's pairs ({RESAMPLES} resamples); **reproduced** when the interval is above 0, **contradicted** when below 0, **inconclusive** otherwise. A claim is decided only where both methods have records at the same seeds.\n\n| claim | comparison | seeds | difference | 95% interval | verdict | per seed |\n|---|---|---|---|---|---|---|\n"));
    for (claim, x, y, words) in CLAIMS {
        let common: Vec<u64> = seeds.iter().copied().filter(|&s| get(x, s).is_some() && get(y, s).is_some()).collect();
        if common.is_empty() {
            md.push_str(&format!("| {claim}: {words} | {x} vs {y} | none yet | | | not run | |\n"));
            verdicts.push(json!({"claim": claim, "words": words, "a": x, "b": y, "seeds": [], "verdict": "not run"}));
            continue;
        }
        let mut by_seed = Vec::new();
        for &s in &common {
            let (Some(rx), Some(ry)) = (get(x, s), get(y, s)) else { continue };
            let (ox, oy) = (&rx.outcomes, &ry.outcomes);
            if ox.keys().ne(oy.keys()) {
                return Err(format!("{x} and {y} at seed {s} were evaluated on different episodes"));
            }
            by_seed.push(ox.iter().zip(oy.values()).map(|((_, &a), &b)| (a, b)).collect::<Vec<_>>());
        }
        let (d, lo, hi) = seed_bootstrap(&by_seed, RESAMPLES, 0.05, BOOT_SEED);
        let per_seed: Vec<f64> = by_seed
            .iter()
            .map(|v| v.iter().map(|&(a, b)| a as u8 as f64 - b as u8 as f64).sum::<f64>() / v.len().max(1) as f64)
            .collect();
        let v = verdict(lo, hi);
        md.push_str(&format!(
            "| {claim}: {words} | {x} vs {y} | {} | {:+.1} pts | {:+.1} to {:+.1} | **{v}** | {} |\n",
            common.iter().map(u64::to_string).collect::<Vec<_>>().join(", "),
            100.0 * d,
            100.0 * lo,
            100.0 * hi,
            common
                .iter()
                .zip(&per_seed)
                .map(|(s, d)| format!("s{s}: {:+.1}", 100.0 * d))
                .collect::<Vec<_>>()
                .join("; ")
        ));
        verdicts.push(json!({"claim": claim, "words": words, "a": x, "b": y, "seeds": common, "difference": d,
            "ci95": [lo, hi], "verdict": v, "per_seed": per_seed}));
    }
    if seeds.len() == 1 {
        md.push_str("\nOne seed: the interval resamples the episodes only.\n");
    }

    // Times and the gate's training metrics.
    md.push_str("\n## Runs\n\n| run | seed | steps | demonstrations | frames | record s (render s) | train s (loop s) | LoadVar | Top1Mean | evaluation s (render, wait) | chunks |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    for m in &trained {
        for &s in &seeds {
            let Some(r) = get(m, s) else { continue };
            let (v, t) = (&r.v, &r.v["training"]);
            md.push_str(&format!(
                "| {m} | {s} | {} | {} | {} | {:.0} ({:.0}) | {:.0} ({:.0}) | {:.4} | {:.3} | {:.0} ({:.0}, {:.0}) | {} |\n",
                v["steps_trained"],
                v["demonstrations"],
                v["frames"],
                f(&v["record_s"]),
                f(&v["render_s"]),
                f(&v["train_s"]),
                f(&t["loop_s"]),
                f(&t["load_var"]),
                f(&t["top1_mean"]),
                f(&v["eval_s"]),
                f(&v["eval_render_s"]),
                f(&v["eval_wait_s"]),
                v["chunks"]
            ));
        }
    }
    md.push_str("\nLoadVar (the variance of the experts' top-1 fractions) and Top1Mean (the mean largest gate probability) are the last tenth of training's means; the demonstrations are recorded once per seed and setting and shared by its methods (their record time is the same).\n");

    // Routing.
    let labels: Vec<String> = tasks.iter().cloned().chain(["mean".to_string()]).collect();
    let series: Vec<(String, Vec<f64>)> = present.iter().map(|m| (label(m), bars[m].clone())).collect();
    let series: Vec<(&str, Vec<f64>)> = series.iter().map(|(n, v)| (n.as_str(), v.clone())).collect();
    let mut charts =
        vec![svg::bars("Meta-World MT10: success per task (%, pooled over seeds)", "%", &labels, &series, false)];
    let mut routing_json = serde_json::Map::new();
    for m in &trained {
        let runs: Vec<&Record> = records.iter().filter(|r| r.run == *m).collect();
        let Some(routing) = Routing::of(&runs, &tasks) else { continue };
        let (k, top) = routing.top();
        // A gate over one expert has nothing to collapse onto: named as one expert instead.
        let experts = routing.steps.first().map_or(0, Vec::len);
        routing_json.insert(
            m.to_string(),
            json!({"shares": routing.shares(), "busiest": k, "busiest_share": top, "experts": experts,
                "collapsed": experts > 1 && top > COLLAPSED}),
        );
        if *m == "base" || *m == "state" {
            md.push_str(&routing.markdown(&label(m)));
            charts.push(routing.chart(&format!("{}: DDIM steps per expert and task", label(m))));
        }
    }
    let others: Vec<String> = trained
        .iter()
        .filter(|m| **m != "base" && **m != "state")
        .filter_map(|m| {
            let r = routing_json.get(*m)?;
            if r["experts"] == 1 {
                return Some(format!("{m}: one expert (no gate choice)"));
            }
            Some(format!(
                "{m}: expert {} takes {:.1}%{}",
                r["busiest"],
                100.0 * r["busiest_share"].as_f64()?,
                if r["collapsed"] == true { " (**collapsed**)" } else { "" }
            ))
        })
        .collect();
    if !others.is_empty() {
        md.push_str(&format!("\nThe busiest expert of the other methods: {}.\n", others.join("; ")));
    }

    // The filmed episodes.
    for &s in &seeds {
        if let Some(v) = get("videos", s) {
            md.push_str(&videos_md(&v.v));
        }
    }
    let j = json!({"sweep": tag, "seeds": seeds, "plan": plan, "commits": commits, "worlds": worlds,
        "methods": methods_json, "verdicts": verdicts, "routing": routing_json,
        "probe": seeds.iter().filter_map(|&s| get("probe", s).map(|p| (s.to_string(), p.v["report"].clone()))).collect::<BTreeMap<_, _>>()});
    Ok((md, j, charts))
}

/// The probe's verdict in one sentence.
fn probe_line(seed: u64, probe: &Value) -> String {
    let r = &probe["report"];
    let min = r["r2_gated_min"].as_f64().unwrap_or(f64::NAN);
    let r2: Vec<String> = r["r2"]
        .as_array()
        .map(|v| v.iter().map(|x| format!("{:.3}", x.as_f64().unwrap_or(f64::NAN))).collect())
        .unwrap_or_default();
    format!(
        "Probe, seed {seed} (ridge from the frozen backbone's tokens of {} renders to the task object's position, {} held-out renders of evaluation variants): object x, y, z and hand x, y, z R^2 {}; gated minimum {min:.4} against 0.9: **{}**{}",
        r["train_frames"],
        r["held_out_frames"],
        r2.join(", "),
        if r["passed"] == true { "passed" } else { "failed" },
        if r["passed"] == true { "." } else { ", so no pixel claim rests on this backbone." }
    )
}

/// Where a method's DDIM steps went: per task, the steps routed to each expert (the
/// episodes' `expert_steps`), over all its seeds.
struct Routing {
    tasks: Vec<String>,
    steps: Vec<Vec<u64>>,
}

impl Routing {
    fn of(runs: &[&Record], tasks: &[String]) -> Option<Self> {
        let episodes: Vec<&Value> =
            runs.iter().flat_map(|r| r.v["episodes"].as_array().into_iter().flatten()).collect();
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

    /// The expert with the largest share of all steps, and that share.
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

/// The filmed episodes, linked.
fn videos_md(v: &Value) -> String {
    let dir = v["dir"].as_str().unwrap_or("videos");
    let mut md = format!(
        "\n## Served episodes, filmed\n\nThe first evaluation episode of each task, base method, seed {}, served again from the same checkpoint and filmed at real time (`{dir}/`); {}.\n\n",
        v["plan"]["seed"],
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A made-up run: `rate(task, episode)` decides each of 10 tasks x 10 episodes, and the
    /// gate sends every step of task t to expert `route(t)`.
    fn run(name: &str, seed: u64, ok: impl Fn(usize, u64) -> bool, route: impl Fn(usize) -> usize) -> Record {
        let episodes: Vec<Value> = (0..10)
            .flat_map(|t| (0..10u64).map(move |e| (t, e)))
            .map(|(t, e)| {
                let mut steps = vec![0u64; 4];
                steps[route(t)] = 100;
                json!({"task": format!("task-{t}"), "episode": e, "success": ok(t, e), "steps": 100, "expert_steps": steps})
            })
            .collect();
        let v = json!({"run": name, "plan": {"seed": seed, "method": name, "steps": 10, "demos_per_task": 1,
            "episodes_per_task": 10, "batch": 2, "lr": 0.001, "size": 64}, "commit": "abc", "world": "mt10-v1",
            "episodes": episodes});
        Record::new(name.to_string(), seed, v)
    }

    fn verdict_of<'a>(j: &'a Value, a: &str, b: &str) -> &'a str {
        j["verdicts"].as_array().unwrap().iter().find(|v| v["a"] == a && v["b"] == b).unwrap()["verdict"]
            .as_str()
            .unwrap()
    }

    #[test]
    fn the_verdict_rule_on_made_up_records() {
        let mut r = Vec::new();
        for s in 0..5u64 {
            // base succeeds on 8 tasks of 10; blind on 2 (D1 reproduced); m1 as base (D2
            // inconclusive); mgda-steps on 5 (D4 contradicted); ne1-total better than base on
            // seed 0 (10 tasks), worse on the others (7): +4 points on average, but the
            // seeds disagree (D3 inconclusive).
            r.push(run("base", s, |t, _| t < 8, |t| t % 4));
            r.push(run("blind", s, |t, _| t < 2, |_| 0));
            r.push(run("m1", s, |t, _| t < 8, |_| 1));
            r.push(run("mgda-steps", s, |t, _| t < 5, |t| t % 2));
            let mut ne1 = run("ne1-total", s, move |t, _| if s == 0 { t < 10 } else { t < 7 }, |_| 0);
            // One expert: each episode's steps on it alone.
            for e in ne1.v["episodes"].as_array_mut().into_iter().flatten() {
                e["expert_steps"] = json!([100]);
            }
            r.push(ne1);
        }
        let (md, j, _) = summarise(&r, "test").unwrap();
        assert_eq!(verdict_of(&j, "base", "blind"), "reproduced");
        assert_eq!(verdict_of(&j, "base", "m1"), "inconclusive");
        assert_eq!(verdict_of(&j, "mgda-steps", "base"), "contradicted");
        assert_eq!(verdict_of(&j, "base", "ne1-total"), "inconclusive", "one seed in five went the other way");
        assert_eq!(verdict_of(&j, "base", "ne1-active"), "not run");
        assert_eq!(verdict_of(&j, "mgda-wall", "base"), "not run");
        let d1 = &j["verdicts"][0];
        assert!((d1["difference"].as_f64().unwrap() - 0.6).abs() < 1e-12, "{d1}");
        assert!(d1["ci95"][0].as_f64().unwrap() > 0.4, "{d1}");
        // The routing: base spreads the tasks over four experts, blind sends all to one.
        assert_eq!(j["routing"]["base"]["collapsed"], false);
        assert_eq!(j["routing"]["blind"]["collapsed"], true);
        assert!(md.contains("blind: expert 0 takes 100.0% (**collapsed**)"), "{md}");
        // A one-expert method is not a collapsed gate.
        assert_eq!(j["routing"]["ne1-total"]["collapsed"], false);
        assert!(md.contains("ne1-total: one expert (no gate choice)"), "{md}");
        assert!(md.contains("| **mean** | 400/500 (80%"), "{md}");
        // Episodes that do not pair up are refused, not compared.
        let mut bad = r;
        bad.push(run("blind", 9, |_, _| true, |_| 0));
        let mut short = run("base", 9, |_, _| true, |_| 0).v;
        if let Some(e) = short["episodes"].as_array_mut() {
            e.pop();
        }
        bad.push(Record::new("base".into(), 9, short));
        assert!(summarise(&bad, "test").unwrap_err().contains("different episodes"));
    }

    #[test]
    fn the_pilot_rule_on_made_up_records() {
        // Longer training (20 steps against 10) wins on 2 more tasks of 10 (+20 points): not
        // converged. One more episode of 100 is within noise: the steps stand.
        let longer = |ok: fn(usize, u64) -> bool| {
            let mut r = run("base", 0, ok, |_| 0);
            r.v["plan"]["steps"] = json!(20);
            r
        };
        let base = vec![run("base", 0, |t, _| t < 5, |_| 0)];
        let (md, v) = pilot(&base, &[longer(|t, _| t < 7)]).unwrap();
        assert_eq!((v["converged"].clone(), v["steps"].clone()), (json!(false), json!(20)), "{v}");
        assert!(md.contains("**not converged**"), "{md}");
        let (_, v) = pilot(&base, &[longer(|t, e| t < 5 || (t == 5 && e == 0))]).unwrap();
        assert_eq!(v["converged"], true, "{v}");
        // Either side may hold the longer run.
        let (_, v) = pilot(&[longer(|t, _| t < 7)], &base).unwrap();
        assert_eq!(v["converged"], false, "{v}");
        assert!(pilot(&base, &[run("m1", 0, |_, _| true, |_| 0)]).is_err(), "one step count, no verdict");
    }

    /// The committed summaries are what their committed records say.
    #[test]
    fn the_committed_summaries_are_regenerated_from_their_records() {
        let results = Path::new(env!("CARGO_MANIFEST_DIR")).join("results");
        for tag in ["quick", "full"] {
            let keep = results.join(format!("metaworld-{tag}-runs"));
            if !keep.exists() {
                continue;
            }
            let (md, j, charts) = from_records(&keep, &results, tag).unwrap();
            let read = |ext: &str| std::fs::read_to_string(results.join(format!("metaworld-{tag}.{ext}"))).unwrap();
            assert_eq!(read("md"), md, "metaworld-{tag}.md: rerun lmoe-bench metaworld --summary-only");
            assert_eq!(read("json"), serde_json::to_string_pretty(&j).unwrap() + "\n");
            assert_eq!(read("svg"), svg::stack(&charts));
        }
    }
}
