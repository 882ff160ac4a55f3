//! The 2-D sweep's summary: pooled outcomes per method, the verdicts, the tables and charts.

use std::collections::BTreeMap;
use std::path::Path;

use lmoe_tools::svg;
use serde_json::{json, Value};

use crate::ablation::{trainable, verdict};

use super::{outcomes, read_json, record_path, Method, SimArgs, CLAIMS, SECONDARY};

/// One episode of a method: (seed, task, scene) and whether it succeeded.
pub(super) type Pair = ((u64, u64, u64), bool);

/// Every (seed, task, scene) outcome of a method, in a fixed order.
pub(super) fn pooled(keep: &Path, method: &str, seeds: u64) -> Result<Vec<Pair>, String> {
    let mut v = Vec::new();
    for s in 0..seeds {
        let f = record_path(keep, method, s);
        for ((t, j), ok) in outcomes(&read_json(&f)?, &f)? {
            v.push(((s, t, j), ok));
        }
    }
    Ok(v)
}

/// What a sweep ran.
#[derive(Clone, Copy)]
pub(super) struct Plan {
    pub(super) seeds: u64,
    pub(super) steps: usize,
    pub(super) batch: usize,
    pub(super) demos: usize,
    pub(super) episodes: usize,
}

pub(super) fn summarise(
    a: &SimArgs,
    keep: &Path,
    every: &[Method],
    plan: &Plan,
    probe: &Value,
    refs: &BTreeMap<&str, f64>,
    wall_s: f64,
) -> Result<(), String> {
    use lmoe_sim::stats::{paired_bootstrap, seed_bootstrap, wilson};
    let Plan { seeds, steps, batch, demos, episodes } = *plan;
    let tag = if a.quick { "quick" } else { "full" };
    let mut runs_s = 0.0;
    for m in every {
        for s in 0..seeds {
            let r = read_json(&record_path(keep, m.name, s))?;
            runs_s += r["train_s"].as_f64().unwrap_or(0.0) + r["eval_s"].as_f64().unwrap_or(0.0);
        }
    }
    let mut rows = Vec::new();
    let mut md = format!(
        "# Simulated benchmark: the paper's four claims ({tag} sweep)\n\n`lmoe-bench sim{}`: {seeds} seed(s), {steps} steps at batch {}, lr {}, {demos} demonstrations per task, {episodes} evaluation episodes per task per seed (held-out scenes, the same scenes and noise for every method). Run time {:.1} h: the runs' recorded training and evaluation times summed (the sweep runs across invocations, resuming from the records in `{}`; this last invocation took {:.1} min).\n\nProbe gate (ridge from the frozen sim backbone's tokens to block positions, held-out scenes): min R^2 {:.4}, mean {:.4} (gate 0.9).\n\n| method | what | trainable params | success | Wilson 95% | per seed |\n|---|---|---|---|---|---|\n",
        if a.quick { " --quick" } else { "" },
        batch,
        a.lr,
        runs_s / 3600.0,
        keep.display(),
        wall_s / 60.0,
        probe["r2_blocks_min"].as_f64().unwrap_or(f64::NAN),
        probe["r2_blocks_mean"].as_f64().unwrap_or(f64::NAN),
    );
    let mut rate_of = BTreeMap::new();
    for m in every {
        let v = pooled(keep, m.name, seeds)?;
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
    md.push_str("## Verdicts\n\nRule, fixed before the runs (bench/src/sim.rs): the paired difference of success rates (method minus ablation) over every (seed, task, scene), 95% percentile bootstrap over the pairs (10,000 resamples): reproduced when the interval is above 0, contradicted when below 0, inconclusive otherwise. That interval covers the spread of scenes, not of training seeds. Beside it, added after the runs and so not the rule that decides: the difference as the mean of the seeds' differences, with a two-level bootstrap that resamples the seeds and then each resampled seed's pairs (10,000 resamples), and the verdict that interval would give; the last column gives each seed's difference with its own interval (the pairs bootstrap over that seed's pairs), to show which seeds carry a verdict.\n\n| claim | comparison | difference | 95% interval | verdict | seeds resampled too: difference, 95% interval | verdict, seeds resampled | per seed (95% interval) |\n|---|---|---|---|---|---|---|---|\n");
    let mut verdicts = Vec::new();
    // The pooled difference with its interval, the seed-level one, and each seed's own.
    type Diff = ((f64, f64, f64), (f64, f64, f64), Vec<(f64, f64, f64)>);
    let diff = |x: &str, y: &str| -> Result<Diff, String> {
        let (vx, vy) = (pooled(keep, x, seeds)?, pooled(keep, y, seeds)?);
        if vx.iter().map(|e| e.0).ne(vy.iter().map(|e| e.0)) {
            return Err(format!("{x} and {y} were evaluated on different episodes"));
        }
        let pairs = |seed: Option<u64>| -> (Vec<bool>, Vec<bool>) {
            vx.iter().zip(&vy).filter(|(p, _)| seed.is_none_or(|s| p.0 .0 == s)).map(|(p, q)| (p.1, q.1)).unzip()
        };
        let (bx, by) = pairs(None);
        let (by_seed, per_seed): (Vec<Vec<(bool, bool)>>, Vec<_>) = (0..seeds)
            .map(|s| {
                let (sx, sy) = pairs(Some(s));
                let own = paired_bootstrap(&sx, &sy, 10_000, 0.05, 17);
                (sx.into_iter().zip(sy).collect(), own)
            })
            .unzip();
        Ok((paired_bootstrap(&bx, &by, 10_000, 0.05, 17), seed_bootstrap(&by_seed, 10_000, 0.05, 17), per_seed))
    };
    let seed_cells = |per_seed: &[(f64, f64, f64)]| -> String {
        let cell =
            |&(d, lo, hi): &(f64, f64, f64)| format!("{:+.1} ({:+.1} to {:+.1})", 100.0 * d, 100.0 * lo, 100.0 * hi);
        per_seed.iter().map(cell).collect::<Vec<_>>().join("; ")
    };
    let seed_json = |per_seed: &[(f64, f64, f64)]| -> Vec<Value> {
        per_seed.iter().map(|&(d, lo, hi)| json!({"difference": d, "ci95": [lo, hi]})).collect()
    };
    for (claim, x, y, words) in CLAIMS {
        let ((d, lo, hi), (sd, slo, shi), per_seed) = diff(x, y)?;
        let (rule, seeds_too) = (verdict(lo, hi), verdict(slo, shi));
        md.push_str(&format!(
            "| {claim}: {words} | {x} vs {y} | {:+.1} pts | {:+.1} to {:+.1} | **{rule}** | {:+.1} pts, {:+.1} to {:+.1} | {seeds_too} | {} |\n",
            100.0 * d,
            100.0 * lo,
            100.0 * hi,
            100.0 * sd,
            100.0 * slo,
            100.0 * shi,
            seed_cells(&per_seed)
        ));
        verdicts.push(json!({"claim": claim, "words": words, "a": x, "b": y, "difference": d, "ci95": [lo, hi], "verdict": rule,
            "seed_level": {"difference": sd, "ci95": [slo, shi], "verdict": seeds_too}, "per_seed": seed_json(&per_seed)}));
    }
    md.push_str("\nReported beside them (not deciding a claim):\n\n| | comparison | difference | 95% interval | seeds resampled too: difference, 95% interval | per seed (95% interval) |\n|---|---|---|---|---|---|\n");
    let mut secondary = Vec::new();
    for (claim, x, y) in SECONDARY {
        let ((d, lo, hi), (sd, slo, shi), per_seed) = diff(x, y)?;
        md.push_str(&format!(
            "| {claim} | {x} vs {y} | {:+.1} pts | {:+.1} to {:+.1} | {:+.1} pts, {:+.1} to {:+.1} | {} |\n",
            100.0 * d,
            100.0 * lo,
            100.0 * hi,
            100.0 * sd,
            100.0 * slo,
            100.0 * shi,
            seed_cells(&per_seed)
        ));
        secondary.push(json!({"claim": claim, "a": x, "b": y, "difference": d, "ci95": [lo, hi],
            "seed_level": {"difference": sd, "ci95": [slo, shi]}, "per_seed": seed_json(&per_seed)}));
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
        for m in ["base", "mgda", "famo"] {
            let r = read_json(&record_path(keep, m, 0))?;
            let avg: Vec<(f64, f64)> = r["curves"][key]
                .as_array()
                .map(|a| a.iter().filter_map(|p| Some((p.get(0)?.as_f64()?, p.get(1)?.as_f64()?))).collect())
                .unwrap_or_default();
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
    let labels: Vec<String> = every.iter().map(|m| m.name.to_string()).collect();
    let success: Vec<f64> = every.iter().map(|m| 100.0 * rate_of[m.name]).collect();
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
        "episodes_per_task_per_seed": episodes, "runs_s": runs_s, "last_invocation_s": wall_s, "probe": probe, "methods": rows, "references": refs,
        "verdicts": verdicts, "secondary": secondary});
    std::fs::write(a.out.join(format!("sim-{tag}.json")), serde_json::to_string_pretty(&j).map_err(|e| e.to_string())?)
        .map_err(|e| e.to_string())?;
    println!("{md}");
    Ok(())
}
