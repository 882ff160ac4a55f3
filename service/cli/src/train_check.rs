//! `lmoe train-check`: a trainer's numerics against a float64 golden step.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_model::checkpoint::check_backbone;
use lmoe_model::train::check::{check, Golden};
use lmoe_model::train::TrainModel;
use lmoe_model::Precision;

use crate::models;

#[derive(Args)]
pub struct TrainCheck {
    /// Backbone the golden's features came from (directory, `tiny` or `default`): its
    /// block must match the checkpoint's, and its text context sizes the RoPE table.
    #[arg(long, default_value = "tiny")]
    backbone: models::BackboneArg,
    /// The checkpoint the golden step started from.
    #[arg(long)]
    checkpoint: PathBuf,
    /// A `lmoe_reference.py train-golden` file.
    #[arg(long)]
    golden: PathBuf,
    /// Largest error allowed relative to each tensor's scale (f32 against float64).
    #[arg(long, default_value_t = 1e-4)]
    tolerance: f64,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

pub fn train_check(a: TrainCheck) -> Result<()> {
    let dev = candle_core::Device::Cpu;
    let backbone = models::load_backbone(&a.backbone, &dev, Precision::F32)?;
    let model = TrainModel::from_file(&a.checkpoint, &dev, backbone.tokenizer.max_tokens())
        .with_context(|| format!("checkpoint {}", a.checkpoint.display()))?;
    check_backbone(&model.config, &backbone.config.block())?;
    let golden = Golden::read(&a.golden)?;
    let report = check(&model, &golden, &dev)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("{:<24} {:>7} {:>12}  worst tensor", "group", "tensors", "rel. error");
        for g in &report.groups {
            println!("{:<24} {:>7} {:>12.3e}  {}", g.group, g.tensors, g.rel_err, g.worst);
        }
        println!("active experts: ours {:?}, reference {:?}", report.active, report.reference_active);
    }
    if !report.passes(a.tolerance) {
        bail!(
            "train-check failed: worst relative error {:.3e} (tolerance {:.1e}), active sets {}",
            report.worst(),
            a.tolerance,
            if report.active_equal { "equal" } else { "differ" }
        );
    }
    eprintln!("train-check passed: worst relative error {:.3e} <= {:.1e}", report.worst(), a.tolerance);
    Ok(())
}
