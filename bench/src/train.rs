//! `lmoe-bench train`: samples per second of one MODEL.md section-10 training step
//! (forward and backward of `L`, plain gradients, no optimiser: what the reference's
//! `train-bench` times) at a batch size, per config, next to `lmoe_reference.py train-bench`
//! run in the same invocation (float32, 2 threads). Also times the step lmoe actually takes
//! by default (MGDA modulation and AdamW) and reports the process's peak RSS.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use candle_core::{Device, Tensor};
use lmoe_model::rng::SeededRng;
use lmoe_model::train::{init_model, Item, Modulation, ModulationKind, OptimConfig, Sample, TrainOptions, Trainer};

use crate::util::{config, peak_rss_mib, ReferenceArgs, Size};

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Sizes to time, in order.
    #[arg(long, value_delimiter = ',', default_value = "tiny,default")]
    pub sizes: Vec<Size>,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Timed steps per measurement (after one warm-up step); the median is reported.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    #[command(flatten)]
    pub reference: ReferenceArgs,
    /// Also write the rows as JSON here.
    #[arg(long)]
    pub json_out: Option<PathBuf>,
}

/// One config's figures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainRow {
    pub size: &'static str,
    pub batch: usize,
    /// Forward + backward of `L` (the reference's measurement), median ms.
    pub plain_step_ms: f64,
    pub plain_samples_per_s: f64,
    /// A whole trainer step as `lmoe train` runs it: MGDA (|A| + 2 backward passes) and AdamW.
    pub mgda_adamw_step_ms: f64,
    /// `lmoe_reference.py train-bench` median ms in the same invocation, when it ran.
    pub reference_step_ms: Option<f64>,
    /// `reference_step_ms / plain_step_ms`: above 1, lmoe is faster.
    pub speedup_vs_reference: Option<f64>,
    /// This process's peak RSS after this size's runs (MiB).
    pub peak_rss_mib: f64,
}

fn median_ms(runs: usize, mut f: impl FnMut() -> Result<(), String>) -> Result<f64, String> {
    f()?;
    let mut v = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    v.sort_by(f64::total_cmp);
    Ok(v[v.len() / 2])
}

/// Random frozen features and raw proprio/actions, as the reference's `train-bench` draws
/// them (12 text tokens).
fn items(c: &lmoe_model::PolicyConfig, n: usize) -> Result<Vec<Item>, String> {
    let dev = Device::Cpu;
    let mut rng = SeededRng::new(0);
    let nt = c.tokens_per_view();
    (0..n)
        .map(|_| {
            let vh = Tensor::from_vec(
                rng.normals(10 * nt * c.backbone.vision_hidden),
                (10, nt, c.backbone.vision_hidden),
                &dev,
            );
            let th = Tensor::from_vec(rng.normals(12 * c.backbone.text_hidden), (12, c.backbone.text_hidden), &dev);
            Ok(Item {
                vision_hidden: vh.map_err(|e| e.to_string())?,
                text_hidden: th.map_err(|e| e.to_string())?,
                proprio: rng.normals(c.proprio_dim),
                actions: rng.normals(c.horizon * c.action_dim),
            })
        })
        .collect()
}

pub fn train(a: &TrainArgs) -> Result<Vec<TrainRow>, String> {
    let e = |e: lmoe_model::ModelError| e.to_string();
    let mut rows = Vec::new();
    for &size in &a.sizes {
        let c = config(size);
        let data = items(&c, a.batch)?;
        let model = init_model(&c, 0, &data, &Device::Cpu, 77).map_err(e)?;
        let mut rng = SeededRng::new(1);
        let batch: Vec<Sample> = data.iter().map(|it| it.noised(&c, &mut rng)).collect();
        let plain = median_ms(a.runs, || {
            model.step_grads(&batch, 0.01, 0.01, Modulation::None).map(drop).map_err(|e| e.to_string())
        })?;
        let optim = OptimConfig { total_steps: 1000, ..Default::default() };
        let opts =
            TrainOptions { batch: a.batch, alpha: 0.01, beta: 0.01, modulation: ModulationKind::Mgda, seed: 0, optim };
        let mut trainer = Trainer::new(model, opts).map_err(e)?;
        let full = median_ms(a.runs, || trainer.step(&data).map(drop).map_err(|e| e.to_string()))?;
        let peak = peak_rss_mib();
        let theirs = reference(a, size);
        println!(
            "{size:>8}: batch {}: forward+backward {plain:.1} ms ({:.1} samples/s); MGDA + AdamW step {full:.1} ms; peak RSS {peak:.0} MiB",
            a.batch,
            a.batch as f64 / (plain / 1e3)
        );
        if let Some(t) = theirs {
            println!("          PyTorch reference (f32, same run): {t:.1} ms: lmoe is {:.2}x its speed", t / plain);
        }
        rows.push(TrainRow {
            size: size.name(),
            batch: a.batch,
            plain_step_ms: plain,
            plain_samples_per_s: a.batch as f64 / (plain / 1e3),
            mgda_adamw_step_ms: full,
            reference_step_ms: theirs,
            speedup_vs_reference: theirs.map(|t| t / plain),
            peak_rss_mib: peak,
        });
    }
    if let Some(p) = &a.json_out {
        let s = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
        std::fs::write(p, s + "\n").map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(rows)
}

/// `lmoe_reference.py train-bench` for `size` in this invocation: its median step (ms).
fn reference(a: &TrainArgs, size: Size) -> Option<f64> {
    let path = a.reference.script()?;
    let args = [
        "train-bench",
        "--config",
        size.name(),
        "--batch",
        &a.batch.to_string(),
        "--threads",
        "2",
        "--runs",
        &a.runs.to_string(),
    ];
    let o = match Command::new(&a.reference.python).arg(&path).args(args).output() {
        Ok(o) => o,
        Err(err) => {
            println!("reference could not start ({}): {err}", a.reference.python);
            return None;
        }
    };
    let text = String::from_utf8_lossy(&o.stdout);
    if !o.status.success() {
        println!(
            "reference exited with {}: {}",
            o.status,
            String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")
        );
        return None;
    }
    print!("{text}");
    // "training step (forward + backward, batch 8)   median 123.4 ms  min ..."
    text.lines()
        .find(|l| l.starts_with("training step"))
        .and_then(|l| l.split("median").nth(1)?.split_whitespace().next()?.parse::<f64>().ok())
}
