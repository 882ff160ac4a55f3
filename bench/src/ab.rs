//! `lmoe-bench ab`: the same model benchmark from two builds, alternated round by round on
//! this machine, so a refactor's speed claim is a ratio measured in one run (the VM's speed
//! drifts by more than the margins that matter, so the two builds take turns).

use std::path::PathBuf;
use std::process::Command;

use crate::results::ModelResult;
use crate::util::{median, ModelSize};

#[derive(clap::Args)]
pub struct AbArgs {
    /// The baseline build's `lmoe-bench` (e.g. built from the commit before a change).
    #[arg(long)]
    pub baseline: PathBuf,
    /// The candidate build's `lmoe-bench` (default: this one).
    #[arg(long)]
    pub candidate: Option<PathBuf>,
    /// default or tiny.
    #[arg(long, value_parser = crate::util::served_size(), default_value_t = ModelSize::Default)]
    pub size: ModelSize,
    /// Timed runs per stage inside each model benchmark.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Baseline-then-candidate rounds.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
}

fn run(bin: &PathBuf, a: &AbArgs, tag: &str) -> Result<ModelResult, String> {
    let out = std::env::temp_dir().join(format!("lmoe-ab-{}-{tag}.json", std::process::id()));
    let o = Command::new(bin)
        .args(["model", "--size", a.size.name(), "--runs", &a.runs.to_string(), "--reference", "none", "--json-out"])
        .arg(&out)
        .output()
        .map_err(|e| format!("{}: {e}", bin.display()))?;
    if !o.status.success() {
        return Err(format!("{} model failed: {}", bin.display(), String::from_utf8_lossy(&o.stderr)));
    }
    let text = std::fs::read_to_string(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    let _ = std::fs::remove_file(&out);
    serde_json::from_str(&text).map_err(|e| format!("{}: {e}", out.display()))
}

pub fn ab(a: &AbArgs) -> Result<(), String> {
    let me = std::env::current_exe().map_err(|e| e.to_string())?;
    let cand = a.candidate.clone().unwrap_or(me);
    let (mut base, mut new) = (Vec::new(), Vec::new());
    println!("A/B, {} size, f32 whole step (text cached), median of {} runs per benchmark", a.size, a.runs);
    println!("baseline  {}\ncandidate {}", a.baseline.display(), cand.display());
    for r in 0..a.rounds.max(1) {
        let b = run(&a.baseline, a, "base")?.whole_step_ms;
        let c = run(&cand, a, "cand")?.whole_step_ms;
        println!("round {}: baseline {b:.1} ms, candidate {c:.1} ms, candidate / baseline {:.3}", r + 1, c / b);
        base.push(b);
        new.push(c);
    }
    let ratios: Vec<f64> = base.iter().zip(&new).map(|(b, c)| c / b).collect();
    println!(
        "candidate / baseline: median of rounds {:.3}; median step {:.1} vs {:.1} ms ({:.3})",
        median(ratios),
        median(new.clone()),
        median(base.clone()),
        median(new) / median(base)
    );
    Ok(())
}
