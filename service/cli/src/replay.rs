//! `lmoe replay DIR`: re-run every request of a `serve --record` recording.
//!
//! Without `--checkpoint` each row runs on the checkpoint version that served it (loaded
//! from the recording's sidecar, its content hash checked), and the replay must reproduce
//! every chunk bit for bit: it exits 1 otherwise. With `--checkpoint F` every row runs on F
//! instead: an offline A/B, reported as the deviation per action dimension and how often
//! the same expert was chosen.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_data::{ExtraValue, FrameImage};
use lmoe_model::engine::{ImageInput, Noise, StepRequest};
use lmoe_model::{Engine, FrameRef, Policy};
use serde::Serialize;

use crate::server::record::{self, CHUNK, EXPERTS, HASH, NOISE_SEED, VERSION};

#[derive(Args, Debug, Clone)]
pub struct Replay {
    /// A recording (`lmoe serve --record DIR`).
    pub dir: PathBuf,
    /// Run every row on this checkpoint (file, `default` or `sim`) instead of the one that
    /// served it: an A/B against the recording.
    #[arg(long)]
    pub checkpoint: Option<crate::models::CheckpointArg>,
    /// The backbone; default: the recording server's.
    #[arg(long)]
    pub backbone: Option<crate::models::BackboneArg>,
    /// Replay only the first N rows (0: all).
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// What a replay found.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub rows: usize,
    /// Rows whose every action equals the recorded one bit for bit.
    pub identical: usize,
    /// Largest |replayed - recorded| over all actions.
    pub max_abs_diff: f32,
    /// Per action dimension: the largest and the mean |difference|, and the recorded
    /// actions' range (max - min), the scale to read them against.
    pub per_dim: Vec<DimDiff>,
    /// DDIM steps whose chosen expert equals the recorded one, of all steps.
    pub expert_agreement: f64,
    /// `recorded` (each row on its own checkpoint) or the A/B checkpoint's source.
    pub against: String,
    pub dropped_while_recording: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct DimDiff {
    pub max: f32,
    pub mean: f32,
    pub range: f32,
}

fn as_i64(v: &ExtraValue) -> Option<i64> {
    match v {
        ExtraValue::I64(v) if v.len() == 1 => Some(v[0]),
        _ => None,
    }
}

pub fn run(a: Replay) -> Result<()> {
    let sidecar = record::read_sidecar(&a.dir)?;
    let ds = lmoe_data::read_with(&a.dir, Some("camera"), &record::EXTRAS)
        .with_context(|| format!("reading the recording {}", a.dir.display()))?;
    let col = |name: &str| ds.extras.iter().position(|x| x.name == name).expect("asked for");
    let (c_chunk, c_seed, c_version, c_hash, c_experts) =
        (col(CHUNK), col(NOISE_SEED), col(VERSION), col(HASH), col(EXPERTS));
    let dev = crate::models::device(&sidecar.device)?;
    let precision = sidecar.backbone_precision.parse().context("the recording's backbone precision")?;
    let heads_precision = sidecar.heads_precision.parse().context("the recording's heads precision")?;
    let backbone_arg = a.backbone.clone().unwrap_or_else(|| sidecar.backbone.as_str().into());
    let backbone = crate::models::load_backbone(&backbone_arg, &dev, precision)?;
    let engine = Engine::new(backbone.clone(), 64);

    // The policies: the A/B checkpoint for every row, or each recorded version's own.
    let mut by_version: BTreeMap<u64, Policy> = BTreeMap::new();
    let ab = match &a.checkpoint {
        Some(c) => {
            let mut p = crate::models::load_policy(c, &backbone)?;
            crate::models::set_heads_precision(&mut p, heads_precision)?;
            Some(p)
        }
        None => {
            for c in &sidecar.checkpoints {
                let mut p = crate::models::load_policy(&c.checkpoint.as_str().into(), &backbone)
                    .with_context(|| format!("checkpoint version {} ('{}')", c.version, c.checkpoint))?;
                crate::models::set_heads_precision(&mut p, heads_precision)?;
                let hash = format!("{:016x}", p.content_hash);
                if hash != c.hash {
                    bail!(
                        "checkpoint version {} ('{}') has content hash {hash}; the recording's is {}: it changed since",
                        c.version,
                        c.checkpoint,
                        c.hash
                    );
                }
                by_version.insert(c.version, p);
            }
            None
        }
    };

    let (h, w) = ds.image_hw;
    let dim = sidecar.action_dim;
    let mut rep = ReplayReport {
        rows: 0,
        identical: 0,
        max_abs_diff: 0.0,
        per_dim: vec![DimDiff { max: 0.0, mean: 0.0, range: 0.0 }; dim],
        expert_agreement: 0.0,
        against: ab.as_ref().map_or("recorded".into(), |p| p.source.to_string()),
        dropped_while_recording: sidecar.dropped,
    };
    let (mut lo, mut hi, mut sums, mut n_values) =
        (vec![f32::INFINITY; dim], vec![f32::NEG_INFINITY; dim], vec![0f64; dim], 0usize);
    let (mut same_expert, mut steps) = (0usize, 0usize);
    'rows: for ep in &ds.episodes {
        for f in &ep.frames {
            if a.limit > 0 && rep.rows >= a.limit {
                break 'rows;
            }
            let FrameImage::Png(png) = &f.image else { bail!("a recording stores its frames as PNG") };
            let img = image::load_from_memory(png).context("a recorded frame")?.to_rgb8();
            if img.dimensions() != (w as u32, h as u32) {
                bail!("a recorded frame is {:?}, the recording says {w} x {h}", img.dimensions());
            }
            let ExtraValue::F32(recorded) = &f.extra[c_chunk] else { bail!("{CHUNK}: not float32") };
            let seed = as_i64(&f.extra[c_seed]).context(NOISE_SEED)? as u64;
            let version = as_i64(&f.extra[c_version]).context(VERSION)? as u64;
            let hash = as_i64(&f.extra[c_hash]).context(HASH)? as u64;
            let policy = match &ab {
                Some(p) => p,
                None => by_version
                    .get(&version)
                    .with_context(|| format!("row {}: checkpoint version {version} is not in the sidecar", rep.rows))?,
            };
            if ab.is_none() && policy.content_hash != hash {
                bail!(
                    "row {}: recorded hash {hash:016x}, version {version} has {:016x}",
                    rep.rows,
                    policy.content_hash
                );
            }
            let step = StepRequest {
                image: ImageInput::Frame(FrameRef::rgb(img.as_raw(), w, h)),
                instruction: &ep.task,
                proprio: &f.state,
                noise: Noise::Seed(seed),
                prefix: None,
            };
            let out = engine.step(policy, &step).with_context(|| format!("row {}", rep.rows))?;
            if out.actions.len() != recorded.len() {
                bail!(
                    "row {}: the checkpoint gives {} actions, the recording has {} (another horizon or action_dim)",
                    rep.rows,
                    out.actions.len(),
                    recorded.len()
                );
            }
            if out.actions.iter().zip(recorded).all(|(x, y)| x.to_bits() == y.to_bits()) {
                rep.identical += 1;
            }
            for (i, (x, y)) in out.actions.iter().zip(recorded).enumerate() {
                let d = (x - y).abs();
                let k = i % dim;
                rep.per_dim[k].max = rep.per_dim[k].max.max(d);
                sums[k] += d as f64;
                lo[k] = lo[k].min(*y);
                hi[k] = hi[k].max(*y);
                rep.max_abs_diff = rep.max_abs_diff.max(d);
            }
            n_values += out.horizon;
            if let ExtraValue::I64(e) = &f.extra[c_experts] {
                steps += e.len();
                same_expert += out.steps.iter().zip(e).filter(|(s, &r)| s.expert as i64 == r).count();
            }
            rep.rows += 1;
        }
    }
    for (k, d) in rep.per_dim.iter_mut().enumerate() {
        d.mean = (sums[k] / n_values.max(1) as f64) as f32;
        d.range = hi[k] - lo[k];
    }
    rep.expert_agreement = same_expert as f64 / steps.max(1) as f64;

    if a.json {
        println!("{}", serde_json::to_string(&rep)?);
    } else {
        println!(
            "replayed {} rows of {} against {}: {} bit-identical, max |diff| {:.3e}, same expert at {:.1}% of DDIM steps ({} records were dropped while recording)",
            rep.rows,
            a.dir.display(),
            rep.against,
            rep.identical,
            rep.max_abs_diff,
            100.0 * rep.expert_agreement,
            rep.dropped_while_recording
        );
        if rep.identical < rep.rows {
            println!("{:<10} {:>12} {:>12} {:>12}", "action dim", "max |diff|", "mean |diff|", "range");
            for (k, d) in rep.per_dim.iter().enumerate() {
                println!("{k:<10} {:>12.4e} {:>12.4e} {:>12.4e}", d.max, d.mean, d.range);
            }
        }
    }
    if ab.is_none() && rep.identical < rep.rows {
        bail!("{} of {} rows did not replay bit for bit on their own checkpoint", rep.rows - rep.identical, rep.rows);
    }
    Ok(())
}
