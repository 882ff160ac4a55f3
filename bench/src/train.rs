//! `lmoe-bench train`: samples per second of one docs/model.md section-10 training step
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

use crate::util::{peak_rss_mib, ModelSize, ReferenceArgs};

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Sizes to time, in order.
    #[arg(long, value_delimiter = ',', default_value = "tiny,sim,default",
        value_parser = lmoe_tools::flags::one_of(&ModelSize::ALL, ModelSize::name))]
    pub sizes: Vec<ModelSize>,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Timed steps per measurement (after one warm-up step); the median is reported.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Time only the forward + backward step (the reference's measurement), not the whole
    /// MGDA + AdamW trainer step.
    #[arg(long)]
    pub plain_only: bool,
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
    /// A whole trainer step as `lmoe train` runs it: MGDA (|A| + 2 backward passes) and AdamW
    /// (not timed with `--plain-only`).
    pub mgda_adamw_step_ms: Option<f64>,
    /// `lmoe_reference.py train-bench` median ms in the same invocation, when it ran.
    pub reference_step_ms: Option<f64>,
    /// `reference_step_ms / plain_step_ms`: above 1, lmoe is faster.
    pub speedup_vs_reference: Option<f64>,
    /// Matrix-product work of the step (forward and backward, counted from the config:
    /// [`matmul_gflop_per_sample`] times the batch).
    pub matmul_gflop: f64,
    /// `matmul_gflop` over the step's wall time, as a fraction of the f32 peak measured in
    /// this run ([`f32_peak_gflops`]).
    pub matmul_fraction_of_peak: f64,
    /// The f32 product peak measured in this run (GFLOP/s).
    pub f32_peak_gflops: f64,
    /// This process's peak RSS after this size's runs (MiB).
    pub peak_rss_mib: f64,
}

/// GFLOP of the matrix products of one sample's training step: the forward products (2
/// FLOP per multiply-add) of LCVR (view projection, fusion with its 9 x 197 key/value rows,
/// language projection, the GQA layers), the denoiser (encoder on 2 tokens, decoder on L
/// with self- and cross-attention), the gate and the two scored experts, times 3 (the
/// backward pass computes two products per forward one). Elementwise work is not counted.
pub fn matmul_gflop_per_sample(c: &lmoe_model::PolicyConfig, text_tokens: usize) -> f64 {
    let g = crate::flops::StageGflop::of(c, None, text_tokens, 2);
    3.0 * (g.lcvr + g.denoiser_step)
}

/// The f32 product peak of this machine as lmoe reaches it: the best of five 2048^3
/// products through the serving kernel (`gemm` on every rayon thread), in GFLOP/s.
pub fn f32_peak_gflops() -> f64 {
    let n = 2048;
    let mut rng = SeededRng::new(3);
    let (x, w) = (rng.normals(n * n), rng.normals(n * n));
    (0..5)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(lmoe_model::kernels::linear(&x, n, n, &w, n, None, lmoe_model::kernels::Act::None));
            2.0 * (n as f64).powi(3) / t.elapsed().as_secs_f64() / 1e9
        })
        .fold(0.0, f64::max)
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
    let peak = f32_peak_gflops();
    println!("f32 product peak (2048^3 through lmoe's gemm kernel, best of 5, this run): {peak:.1} GFLOP/s");
    for &size in &a.sizes {
        let c = size.policy();
        let data = items(&c, a.batch)?;
        let model = init_model(&c, 0, &data, &Device::Cpu, 77).map_err(e)?;
        let mut rng = SeededRng::new(1);
        let batch: Vec<Sample> = data.iter().map(|it| it.noised(&c, &mut rng)).collect();
        let plain = median_ms(a.runs, || {
            model.step_grads(&batch, 0.01, 0.01, Modulation::None).map(drop).map_err(|e| e.to_string())
        })?;
        let full = if a.plain_only {
            None
        } else {
            let optim = OptimConfig { total_steps: 1000, ..Default::default() };
            let modulation = ModulationKind::Mgda;
            let opts = TrainOptions { batch: a.batch, alpha: 0.01, beta: 0.01, modulation, seed: 0, optim };
            let mut trainer = Trainer::new(model, opts).map_err(e)?;
            Some(median_ms(a.runs, || trainer.step(&data).map(drop).map_err(|e| e.to_string()))?)
        };
        let rss = peak_rss_mib();
        let theirs = reference(a, size);
        let full_text = full.map_or(String::new(), |f| format!("; MGDA + AdamW step {f:.1} ms"));
        println!(
            "{size:>8}: batch {}: forward+backward {plain:.1} ms ({:.1} samples/s){full_text}; peak RSS {rss:.0} MiB",
            a.batch,
            a.batch as f64 / (plain / 1e3)
        );
        let gflop = matmul_gflop_per_sample(&c, 12) * a.batch as f64;
        let fraction = gflop / (plain / 1e3) / peak;
        println!(
            "          matrix products: {gflop:.1} GFLOP per step, {:.1} GFLOP/s over the step: {:.0}% of the measured peak",
            gflop / (plain / 1e3),
            100.0 * fraction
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
            matmul_gflop: gflop,
            matmul_fraction_of_peak: fraction,
            f32_peak_gflops: peak,
            peak_rss_mib: rss,
        });
    }
    if let Some(p) = &a.json_out {
        let s = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
        std::fs::write(p, s + "\n").map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(rows)
}

/// `lmoe_reference.py train-bench` for `size` in this invocation: its median step (ms).
fn reference(a: &TrainArgs, size: ModelSize) -> Option<f64> {
    let path = a.reference.script()?;
    // The reference knows tiny and default by name; other configs go as a JSON file.
    let config = match size {
        ModelSize::Sim => {
            let p = std::env::temp_dir().join(format!("lmoe-bench-{}-{}.json", size.name(), std::process::id()));
            if let Err(e) = std::fs::write(&p, size.policy().to_json()) {
                println!("reference: could not write {}: {e}", p.display());
                return None;
            }
            p.to_string_lossy().into_owned()
        }
        _ => size.name().to_string(),
    };
    let args = [
        "train-bench",
        "--config",
        &config,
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

#[cfg(test)]
mod tests {
    #[test]
    fn the_default_step_counts_the_issues_33_gflop_per_sample() {
        // 11.61 GFLOP forward (by hand: view projection 1.55, fusion 3.61, four GQA layers
        // 5.43, eight decoder layers 0.96, the rest 0.06), three times for the training step.
        let g = super::matmul_gflop_per_sample(&lmoe_model::PolicyConfig::default_config(), 12);
        assert!((g - 34.84).abs() < 0.01, "{g}");
    }
}
