//! `lmoe sim probe`: whether the frozen backbone's features carry where things are (ridge
//! regression to the blocks' positions, or to the objects' of frames from a file).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use clap::Args;
use lmoe_model::{Engine, FrameRef};
use lmoe_sim::{Scene, Task, HEIGHT, WIDTH};

use crate::models;

#[derive(Args)]
pub(super) struct Probe {
    /// Backbone: `sim` (the benchmark's), `tiny`, `default` or a directory.
    #[arg(long, default_value = "sim")]
    pub(super) backbone: models::BackboneArg,
    /// Training scenes of the regression (the last fifth chooses the ridge).
    #[arg(long, default_value_t = 3000)]
    pub(super) scenes: usize,
    /// Held-out scenes the R^2 is measured on.
    #[arg(long, default_value_t = 300)]
    pub(super) held_out: usize,
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    /// Exit 1 when the smallest R^2 of the six block coordinates is below this (the
    /// gripper's position is in the proprio, so its R^2 is reported, not gated).
    #[arg(long, default_value_t = 0.9)]
    pub(super) gate: f64,
    #[arg(long)]
    pub(super) json: bool,
    /// Probe frames from this file instead of the simulated table: JSON lines as
    /// `bench/metaworld/lmoe_metaworld.py probe` writes them (a header naming the targets and
    /// how many of the first are gated, then one frame a line: split, PNG, target values).
    #[arg(long, value_name = "FILE")]
    pub(super) frames: Option<PathBuf>,
}

/// The probe's result on frames from a file (`--frames`).
#[derive(Debug, serde::Serialize)]
pub(super) struct FramesProbeReport {
    pub(super) backbone: String,
    pub(super) features: usize,
    pub(super) train_frames: usize,
    pub(super) held_out_frames: usize,
    pub(super) ridge_lambda: f64,
    pub(super) targets: Vec<String>,
    /// R^2 on the held-out frames per target.
    pub(super) r2: Vec<f64>,
    /// The smallest R^2 of the gated targets.
    pub(super) r2_gated_min: f64,
    pub(super) gate: f64,
    pub(super) passed: bool,
}

/// `--frames`: the probe on another world's renders.
pub(super) fn probe_frames(a: &Probe, file: &Path) -> Result<()> {
    use base64::Engine as _;
    #[derive(serde::Deserialize)]
    struct Header {
        targets: Vec<String>,
        gated: usize,
    }
    #[derive(serde::Deserialize)]
    struct Line {
        split: String,
        png: String,
        target: Vec<f64>,
    }
    use std::io::BufRead as _;
    let f = std::fs::File::open(file).with_context(|| format!("--frames {}", file.display()))?;
    // Line by line: a probe's frames are PNGs in base64, about 150 MB for 3,300 at 224 x 224.
    let mut lines = std::io::BufReader::new(f).lines().filter(|l| l.as_ref().map_or(true, |l| !l.trim().is_empty()));
    let first = lines.next().context("--frames: an empty file")?.context("--frames: reading")?;
    let header: Header = serde_json::from_str(&first).context("--frames: the first line names the targets")?;
    if header.gated == 0 || header.gated > header.targets.len() {
        bail!("--frames: gated {} of {} targets", header.gated, header.targets.len());
    }
    let backbone = models::load_backbone(&a.backbone, &Device::Cpu, lmoe_model::Precision::F32)?;
    let engine = Engine::new(backbone.clone(), 4);
    let (mut train, mut held) = (Vec::new(), Vec::new());
    for (i, l) in lines.enumerate() {
        let l = l.with_context(|| format!("--frames: reading line {}", i + 2))?;
        let l: Line = serde_json::from_str(&l).with_context(|| format!("--frames line {}", i + 2))?;
        if l.target.len() != header.targets.len() {
            bail!(
                "--frames line {}: {} target values, the header names {}",
                i + 2,
                l.target.len(),
                header.targets.len()
            );
        }
        let png = base64::engine::general_purpose::STANDARD
            .decode(&l.png)
            .with_context(|| format!("--frames line {}", i + 2))?;
        let img = image::load_from_memory(&png).with_context(|| format!("--frames line {}: the PNG", i + 2))?.to_rgb8();
        let (w, h) = img.dimensions();
        let v = frame_features(&engine, &backbone, &FrameRef::rgb(img.as_raw(), w as usize, h as usize))?;
        match l.split.as_str() {
            "train" => train.push((v, l.target)),
            "held_out" => held.push((v, l.target)),
            other => bail!("--frames line {}: split '{other}' (train or held_out)", i + 2),
        }
    }
    if train.len() < 10 || held.len() < 2 {
        bail!("--frames: {} training and {} held-out frames; at least 10 and 2", train.len(), held.len());
    }
    let (n_train, n) = (train.len(), train.len() + held.len());
    let p = train[0].0.len();
    let (feats, targets): (Vec<_>, Vec<_>) = train.into_iter().chain(held).unzip();
    let (lambda, r2) = ridge_probe(&feats, &targets.concat(), n_train, header.gated)?;
    let r2_min = r2[..header.gated].iter().copied().fold(f64::INFINITY, f64::min);
    let rep = FramesProbeReport {
        backbone: backbone.source.to_string(),
        features: p,
        train_frames: n_train,
        held_out_frames: n - n_train,
        ridge_lambda: lambda,
        targets: header.targets,
        r2,
        r2_gated_min: r2_min,
        gate: a.gate,
        passed: r2_min >= a.gate,
    };
    if a.json {
        println!("{}", serde_json::to_string(&rep)?);
    } else {
        println!(
            "probe: ridge regression from the {p} frozen features of {} ({n_train} frames of {}, lambda {lambda:.3e}); R^2 on {} held-out frames:",
            rep.backbone,
            file.display(),
            n - n_train
        );
        for (i, (name, r)) in rep.targets.iter().zip(&rep.r2).enumerate() {
            let tag = if i < header.gated { "gated" } else { "reported" };
            println!("  {name:<12} {r:.4} ({tag})");
        }
        println!(
            "probe: gated R^2 min {r2_min:.4}: gate {} ({:.2})",
            if rep.passed { "passed" } else { "FAILED" },
            a.gate
        );
    }
    if !rep.passed {
        bail!("the probe's smallest gated R^2 {r2_min:.4} is below the gate {}", a.gate);
    }
    Ok(())
}

/// The frozen backbone's vision tokens of one frame (every view), flattened: the probe's
/// features.
pub(super) fn frame_features(
    engine: &Engine,
    backbone: &lmoe_model::Backbone,
    frame: &FrameRef<'_>,
) -> Result<Vec<f64>> {
    let size = backbone.config.vision_config.image_size;
    let px = engine.preprocess(frame)?;
    let pv = Tensor::from_vec(px, (lmoe_model::N_VIEWS, 3, size, size), &Device::Cpu)?;
    Ok(backbone.vision_hidden(&pv)?.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?)
}

/// The probe's result.
#[derive(Debug, serde::Serialize)]
pub(super) struct ProbeReport {
    pub(super) backbone: String,
    pub(super) features: usize,
    pub(super) train_scenes: usize,
    pub(super) held_out_scenes: usize,
    pub(super) ridge_lambda: f64,
    /// R^2 on the held-out scenes per target: red x, red y, green x, green y, blue x, blue
    /// y, gripper x, gripper y.
    pub(super) r2: Vec<f64>,
    /// The smallest and the mean R^2 of the six block coordinates (what the gate reads).
    pub(super) r2_blocks_min: f64,
    pub(super) r2_blocks_mean: f64,
    pub(super) gate: f64,
    pub(super) passed: bool,
}

pub(super) fn probe(a: Probe) -> Result<()> {
    if let Some(file) = &a.frames {
        return probe_frames(&a, file);
    }
    if a.scenes < 10 || a.held_out < 2 {
        bail!("--scenes must be at least 10 and --held-out at least 2");
    }
    let backbone = models::load_backbone(&a.backbone, &Device::Cpu, lmoe_model::Precision::F32)?;
    let engine = Engine::new(backbone.clone(), 4);
    let n = a.scenes + a.held_out;
    let mut feats = Vec::new();
    let mut targets = Vec::with_capacity(n * 8);
    for i in 0..n {
        let scene = Scene::from_seed(lmoe_sim::rng::derive(a.seed, "probe-scene", i as u64));
        let mut world = lmoe_sim::World::new(&scene, Task::all()[0]);
        // The gripper anywhere on the table's lower half, so it is a target too.
        let mut r = lmoe_sim::rng::Rng::new(lmoe_sim::rng::derive(a.seed, "probe-gripper", i as u64));
        world.gripper = (r.range(0.05, 0.95), r.range(0.45, 0.72));
        let img = lmoe_sim::render(&world);
        feats.push(frame_features(&engine, &backbone, &FrameRef::rgb(img.as_raw(), WIDTH as usize, HEIGHT as usize))?);
        for (x, y) in scene.blocks {
            targets.extend([x, y]);
        }
        targets.extend([world.gripper.0, world.gripper.1]);
    }
    let p = feats[0].len();
    let (lambda, r2) = ridge_probe(&feats, &targets, a.scenes, 6)?;
    let r2_min = r2[..6].iter().copied().fold(f64::INFINITY, f64::min);
    let r2_mean = r2[..6].iter().sum::<f64>() / 6.0;
    let rep = ProbeReport {
        backbone: backbone.source.to_string(),
        features: p,
        train_scenes: a.scenes,
        held_out_scenes: a.held_out,
        ridge_lambda: lambda,
        r2,
        r2_blocks_min: r2_min,
        r2_blocks_mean: r2_mean,
        gate: a.gate,
        passed: r2_min >= a.gate,
    };
    if a.json {
        println!("{}", serde_json::to_string(&rep)?);
    } else {
        let names = ["red x", "red y", "green x", "green y", "blue x", "blue y", "gripper x", "gripper y"];
        println!(
            "probe: ridge regression from the {} frozen features of {} ({} scenes, lambda {:.3e}) to positions; R^2 on {} held-out scenes:",
            p, rep.backbone, a.scenes, lambda, a.held_out
        );
        for (name, r) in names.iter().zip(&rep.r2) {
            println!("  {name:<10} {r:.4}");
        }
        println!(
            "probe: blocks' R^2 min {:.4}, mean {:.4}: gate {} ({:.2})",
            r2_min,
            r2_mean,
            if rep.passed { "passed" } else { "FAILED" },
            a.gate
        );
    }
    if !rep.passed {
        bail!("the probe's smallest block R^2 {r2_min:.4} is below the gate {}", a.gate);
    }
    Ok(())
}

/// Ridge regression in its dual form (a linear kernel: 16,000 features, a few thousand
/// scenes) from one row of features per frame to `targets` (the frames' target values, row
/// after row): fit on the first `n_train` rows, choose lambda on the last fifth of those,
/// refit, and return lambda and each target's R^2 on the remaining rows. Lambda maximises the
/// mean R^2 of the first `gated` targets. Features are centred on the fitting rows. Each
/// split's kernels are computed once for every lambda.
pub(super) fn ridge_probe(
    feats: &[Vec<f64>],
    targets: &[f64],
    n_train: usize,
    gated: usize,
) -> Result<(f64, Vec<f64>)> {
    let (n, p) = (feats.len(), feats.first().map_or(0, Vec::len));
    let x = Tensor::from_vec(feats.concat(), (n, p), &Device::Cpu)?;
    let y = Tensor::from_vec(targets.to_vec(), (n, targets.len() / n.max(1)), &Device::Cpu)?;
    let n_fit = n_train - n_train / 5;
    // The mean squared norm of a training row: the trace of their kernel over n_train.
    let scale = x.narrow(0, 0, n_train)?.sqr()?.sum_all()?.to_scalar::<f64>()? / n_train as f64;
    let val = Split::new(&x, &y, (0, n_fit), (n_fit, n_train - n_fit))?;
    let mut best = (f64::NEG_INFINITY, 0.0);
    for e in -8..=1 {
        let lambda = scale * 10f64.powi(e);
        let r2 = val.r2(lambda)?;
        let mean = r2[..gated].iter().sum::<f64>() / gated as f64;
        if mean > best.0 {
            best = (mean, lambda);
        }
    }
    let r2 = Split::new(&x, &y, (0, n_train), (n_train, n - n_train))?.r2(best.1)?;
    Ok((best.1, r2))
}

/// The kernels and targets of one fit / test split of the probe's rows, `(first, count)`.
pub(super) struct Split {
    pub(super) k_ff: Vec<Vec<f64>>,
    pub(super) k_tf: Vec<Vec<f64>>,
    pub(super) y_f: Vec<Vec<f64>>,
    pub(super) y_t: Vec<Vec<f64>>,
}

impl Split {
    pub(super) fn new(x: &Tensor, y: &Tensor, fit: (usize, usize), test: (usize, usize)) -> Result<Self> {
        let xf = x.narrow(0, fit.0, fit.1)?;
        let mx = xf.mean_keepdim(0)?;
        let xf = xf.broadcast_sub(&mx)?;
        let xt = x.narrow(0, test.0, test.1)?.broadcast_sub(&mx)?;
        Ok(Self {
            k_ff: xf.matmul(&xf.t()?)?.to_vec2::<f64>()?,
            k_tf: xt.matmul(&xf.t()?)?.to_vec2::<f64>()?,
            y_f: y.narrow(0, fit.0, fit.1)?.to_vec2::<f64>()?,
            y_t: y.narrow(0, test.0, test.1)?.to_vec2::<f64>()?,
        })
    }

    pub(super) fn r2(&self, lambda: f64) -> Result<Vec<f64>> {
        lmoe_sim::stats::kernel_ridge_r2(&self.k_ff, &self.k_tf, &self.y_f, &self.y_t, lambda)
            .context("the ridge system is not positive definite")
    }
}
