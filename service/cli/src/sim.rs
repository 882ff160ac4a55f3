//! `lmoe sim`: the simulated benchmark's world (crate `lmoe-sim`) joined to the model and
//! the transport. `record` writes expert demonstrations; `probe` checks that the frozen
//! backbone's features carry the blocks' positions; `eval` runs closed-loop episodes with
//! the policy in this process; `run` runs the same episodes through a live `lmoe serve`,
//! publishing each rendered frame as the camera and asking for chunks as the robot.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use clap::{Args, Subcommand};
use lmoe_client::{ActQuery, CameraPublisher, ClientError, FrameGeometry, Peer, PolicyClient, RtcQuery};
use lmoe_model::engine::{ImageInput, Noise, StepRequest};
use lmoe_model::{Engine, FrameRef};
use lmoe_schema::{FrameSelector, PixelFormat};
use lmoe_sim::stats::wilson;
use lmoe_sim::{run_episode, BadAction, EpisodeResult, Scene, Task, DIM, HEIGHT, WIDTH};

use crate::args::NamespaceArgs;
use crate::{models, report};

mod exec;

#[derive(Args)]
pub struct Sim {
    #[command(subcommand)]
    command: SimCommand,
}

#[derive(Subcommand)]
enum SimCommand {
    /// Record scripted-expert demonstrations as a LeRobotDataset v3.
    Record(Record),
    /// Ridge-regress the blocks' positions from the frozen backbone's tokens (the gate
    /// before any claim): R^2 on held-out scenes.
    Probe(Probe),
    /// Closed-loop episodes with the policy in this process.
    Eval(Eval),
    /// Closed-loop episodes through a running `lmoe serve`: this process is the camera and
    /// the robot.
    Run(RunArgs),
    /// Whether a policy looks: how its first chunk's reach follows the task's block across
    /// scenes, next to the expert's.
    Sensitivity(Sensitivity),
}

pub fn run(a: Sim, stop: Arc<AtomicBool>) -> Result<()> {
    match a.command {
        SimCommand::Record(r) => record(r),
        SimCommand::Probe(p) => probe(p),
        SimCommand::Eval(e) => eval(e, stop),
        SimCommand::Run(r) => run_served(r, stop),
        SimCommand::Sensitivity(s) => sensitivity(s),
    }
}

fn tasks(s: &str) -> Result<Vec<Task>> {
    Task::parse_list(s).map_err(anyhow::Error::msg)
}

#[derive(Args)]
struct Record {
    /// `all` or task indices (`0,3`): the red block into the 0 yellow, 1 orange, 2 purple,
    /// 3 cyan, 4 pink or 5 brown bin.
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Episodes per task.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
    /// Store the camera as lossless MP4 (LeRobot's default) instead of PNG in the parquet.
    #[arg(long)]
    video: bool,
    /// Give every episode this instruction instead of its task's (a language-blind dataset
    /// with the same frames and actions).
    #[arg(long)]
    instruction: Option<String>,
    /// Keep only each demonstration's first N frames: the reach for the block, where the
    /// instruction and proprio are the same in every episode of a task and only the frame
    /// says where to go (a quick check that a config learns to look; docs/training.md).
    #[arg(long)]
    first_frames: Option<usize>,
    /// Add this many more demonstrations per task cut to their first `--reach-frames` frames
    /// (on scenes of their own): the reach for the block, the part only the camera can
    /// solve, weighted up in the recording (docs/training.md).
    #[arg(long, default_value_t = 0)]
    reach_extra: usize,
    #[arg(long, default_value_t = 12)]
    reach_frames: usize,
}

fn record(a: Record) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if a.first_frames == Some(0) {
        bail!("--first-frames must be at least 1");
    }
    let tasks = tasks(&a.tasks)?;
    let t0 = Instant::now();
    let mut ds = lmoe_sim::record(&tasks, a.episodes, a.seed, a.instruction.as_deref(), a.first_frames)?;
    if a.reach_extra > 0 {
        if a.reach_frames == 0 {
            bail!("--reach-frames must be at least 1");
        }
        let first = ds.episodes.len();
        let extra =
            lmoe_sim::record_reaches(&tasks, a.reach_extra, a.seed, a.instruction.as_deref(), a.reach_frames, first)?;
        ds.episodes.extend(extra);
    }
    if a.video {
        lmoe_data::write_video(&a.out, &ds)?;
    } else {
        lmoe_data::write(&a.out, &ds)?;
    }
    let left =
        (0..ds.episodes.len() as u64).filter(|&k| lmoe_sim::demo_route(a.seed, k) == lmoe_sim::Side::Left).count();
    println!(
        "recorded {} episodes ({} tasks x {}{}), {} frames, {} via the left gap, in {:.1} s: {}",
        ds.episodes.len(),
        tasks.len(),
        a.episodes,
        if a.reach_extra > 0 {
            format!(" + {} reaches of {} frames", a.reach_extra, a.reach_frames)
        } else {
            String::new()
        },
        ds.frames(),
        left,
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

#[derive(Args)]
struct Probe {
    /// Backbone: `sim` (the benchmark's), `tiny`, `default` or a directory.
    #[arg(long, default_value = "sim")]
    backbone: models::BackboneArg,
    /// Training scenes of the regression (the last fifth chooses the ridge).
    #[arg(long, default_value_t = 3000)]
    scenes: usize,
    /// Held-out scenes the R^2 is measured on.
    #[arg(long, default_value_t = 300)]
    held_out: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Exit 1 when the smallest R^2 of the six block coordinates is below this (the
    /// gripper's position is in the proprio, so its R^2 is reported, not gated).
    #[arg(long, default_value_t = 0.9)]
    gate: f64,
    #[arg(long)]
    json: bool,
    /// Probe frames from this file instead of the simulated table: JSON lines as
    /// `bench/metaworld/lmoe_metaworld.py probe` writes them (a header naming the targets and
    /// how many of the first are gated, then one frame a line: split, PNG, target values).
    #[arg(long, value_name = "FILE")]
    frames: Option<PathBuf>,
}

/// The probe's result on frames from a file (`--frames`).
#[derive(Debug, serde::Serialize)]
struct FramesProbeReport {
    backbone: String,
    features: usize,
    train_frames: usize,
    held_out_frames: usize,
    ridge_lambda: f64,
    targets: Vec<String>,
    /// R^2 on the held-out frames per target.
    r2: Vec<f64>,
    /// The smallest R^2 of the gated targets.
    r2_gated_min: f64,
    gate: f64,
    passed: bool,
}

/// `--frames`: the probe on another world's renders.
fn probe_frames(a: &Probe, file: &Path) -> Result<()> {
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
fn frame_features(engine: &Engine, backbone: &lmoe_model::Backbone, frame: &FrameRef<'_>) -> Result<Vec<f64>> {
    let size = backbone.config.vision_config.image_size;
    let px = engine.preprocess(frame)?;
    let pv = Tensor::from_vec(px, (lmoe_model::N_VIEWS, 3, size, size), &Device::Cpu)?;
    Ok(backbone.vision_hidden(&pv)?.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?)
}

/// The probe's result.
#[derive(Debug, serde::Serialize)]
struct ProbeReport {
    backbone: String,
    features: usize,
    train_scenes: usize,
    held_out_scenes: usize,
    ridge_lambda: f64,
    /// R^2 on the held-out scenes per target: red x, red y, green x, green y, blue x, blue
    /// y, gripper x, gripper y.
    r2: Vec<f64>,
    /// The smallest and the mean R^2 of the six block coordinates (what the gate reads).
    r2_blocks_min: f64,
    r2_blocks_mean: f64,
    gate: f64,
    passed: bool,
}

fn probe(a: Probe) -> Result<()> {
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
fn ridge_probe(feats: &[Vec<f64>], targets: &[f64], n_train: usize, gated: usize) -> Result<(f64, Vec<f64>)> {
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
struct Split {
    k_ff: Vec<Vec<f64>>,
    k_tf: Vec<Vec<f64>>,
    y_f: Vec<Vec<f64>>,
    y_t: Vec<Vec<f64>>,
}

impl Split {
    fn new(x: &Tensor, y: &Tensor, fit: (usize, usize), test: (usize, usize)) -> Result<Self> {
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

    fn r2(&self, lambda: f64) -> Result<Vec<f64>> {
        lmoe_sim::stats::kernel_ridge_r2(&self.k_ff, &self.k_tf, &self.y_f, &self.y_t, lambda)
            .context("the ridge system is not positive definite")
    }
}

/// Which episodes to run and how to report them (shared by `eval` and `run`).
#[derive(Args, Clone)]
struct EpisodeArgs {
    /// `all` or task indices.
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Episodes per task. Episode `j` of every task starts from evaluation scene `j`
    /// (never a demonstration scene) with the same noise seeds for every method.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of the evaluation scenes and the policy's noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Send this instruction instead of each task's (a language-blind policy's own).
    #[arg(long)]
    instruction: Option<String>,
    /// Write every episode and the summary as JSON here.
    #[arg(long)]
    json_out: Option<PathBuf>,
    /// Keep each episode's gripper path (x, y, grip per tick) in the JSON.
    #[arg(long)]
    paths: bool,
}

/// One episode's record.
#[derive(Debug, Clone, serde::Serialize)]
struct EpisodeRow {
    task: usize,
    instruction: String,
    scene: usize,
    #[serde(flatten)]
    result: EpisodeResult,
}

/// Success per task and overall with Wilson 95% intervals.
#[derive(Debug, Clone, serde::Serialize)]
struct SuccessRow {
    task: String,
    successes: usize,
    episodes: usize,
    rate: f64,
    wilson95: (f64, f64),
}

#[derive(Debug, serde::Serialize)]
struct EvalReport {
    checkpoint: String,
    mode: &'static str,
    seed: u64,
    per_task: Vec<SuccessRow>,
    overall: SuccessRow,
    outcomes: std::collections::BTreeMap<&'static str, usize>,
    /// How the chunks ran (in-process runs: the delay and the executor).
    #[serde(skip_serializing_if = "Option::is_none")]
    execution: Option<exec::ExecSummary>,
    wall_s: f64,
    episodes: Vec<EpisodeRow>,
}

fn success_row(task: String, rows: &[&EpisodeRow]) -> SuccessRow {
    let k = rows.iter().filter(|r| r.result.success).count();
    let n = rows.len();
    SuccessRow { task, successes: k, episodes: n, rate: k as f64 / n.max(1) as f64, wilson95: wilson(k, n, 1.959964) }
}

/// Summarise, print and write the episodes.
fn report_episodes(
    a: &EpisodeArgs,
    checkpoint: String,
    mode: &'static str,
    rows: Vec<EpisodeRow>,
    execution: Option<exec::ExecSummary>,
    wall: Duration,
    json: bool,
) -> Result<()> {
    let per_task: Vec<SuccessRow> = tasks(&a.tasks)?
        .iter()
        .map(|t| success_row(t.instruction(), &rows.iter().filter(|r| r.task == t.index()).collect::<Vec<_>>()))
        .collect();
    let overall = success_row("all tasks".into(), &rows.iter().collect::<Vec<_>>());
    let mut outcomes = std::collections::BTreeMap::new();
    for r in &rows {
        *outcomes.entry(r.result.outcome).or_insert(0) += 1;
    }
    for s in per_task.iter().chain([&overall]).filter(|_| !json) {
        println!(
            "sim: {:<36} {:>3}/{:<3} success {:>5.1}%  (Wilson 95%: {:.1}-{:.1}%)",
            s.task,
            s.successes,
            s.episodes,
            100.0 * s.rate,
            100.0 * s.wilson95.0,
            100.0 * s.wilson95.1
        );
    }
    if !json {
        println!("sim: outcomes {outcomes:?}; {} episodes in {:.1} s ({mode})", rows.len(), wall.as_secs_f64());
        if let Some(x) = &execution {
            println!(
                "sim: {}, delay {} ticks: boundary jump p50 {:.4} (p95 {:.4}, max {:.4}) against a within-chunk step p50 {:.4} ({:.2}x); timing error p50/p99 {}/{} ticks; {} chunks, {} late, {} ticks held",
                x.mode,
                x.delay_ticks,
                x.boundary_jump_p50,
                x.boundary_jump_p95,
                x.boundary_jump_max,
                x.within_step_p50,
                x.jump_ratio_p50,
                x.timing_error_p50,
                x.timing_error_p99,
                x.chunks_taken,
                x.chunks_late,
                x.starved_ticks
            );
        }
    }
    let rep = EvalReport {
        checkpoint,
        mode,
        seed: a.seed,
        per_task,
        overall,
        outcomes,
        execution,
        wall_s: wall.as_secs_f64(),
        episodes: rows,
    };
    if json {
        println!("{}", serde_json::to_string(&rep)?);
    }
    if let Some(p) = &a.json_out {
        std::fs::write(p, serde_json::to_string_pretty(&rep)?).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// One episode of `a`: episode `j` of every task starts from evaluation scene `j`; `ep`
/// numbers the episode for its noise seeds.
struct Planned {
    task: Task,
    scene_index: usize,
    scene: Scene,
    ep: u64,
}

fn planned(a: &EpisodeArgs) -> Result<Vec<Planned>> {
    let mut v = Vec::new();
    for task in tasks(&a.tasks)? {
        for j in 0..a.episodes {
            let scene = Scene::from_seed(lmoe_sim::eval_scene_seed(a.seed, j as u64));
            v.push(Planned { task, scene_index: j, scene, ep: (task.index() * a.episodes + j) as u64 });
        }
    }
    Ok(v)
}

/// Run every (task, scene) episode of `a` with `chunk(frame, proprio, instruction, noise
/// seed)` as the policy.
fn episodes(
    a: &EpisodeArgs,
    steps_per_chunk: usize,
    stop: &AtomicBool,
    mut chunk: impl FnMut(&image::RgbImage, [f32; DIM], &str, u64) -> Result<Vec<f32>>,
) -> Result<Vec<EpisodeRow>> {
    let mut rows = Vec::new();
    for e in planned(a)? {
        if stop.load(Ordering::SeqCst) {
            bail!("stopped");
        }
        let instruction = a.instruction.clone().unwrap_or_else(|| e.task.instruction());
        let result = run_episode(&e.scene, e.task, steps_per_chunk, a.paths, |frame, proprio, r| {
            chunk(frame, proprio, &instruction, lmoe_sim::eval_noise_seed(a.seed, e.ep, r as u64))
        })
        .map_err(|err| if err.is::<BadAction>() { err.context("the policy's chunk") } else { err })
        .with_context(|| format!("task {}, scene {}", e.task.index(), e.scene_index))?;
        rows.push(EpisodeRow { task: e.task.index(), instruction, scene: e.scene_index, result });
    }
    Ok(rows)
}

/// The reference rows of the benchmark, evaluated on the same scenes as a policy.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum Reference {
    /// The scripted expert, each episode along a route drawn from the noise seed.
    Expert,
    /// Uniform random actions anywhere on the table, random grip.
    Random,
}

#[derive(Args)]
struct Eval {
    /// Backbone (`sim`, or a directory).
    #[arg(long, default_value = "sim")]
    backbone: models::BackboneArg,
    /// A checkpoint of the `sim` config (or one with the same proprio and action), or `sim`
    /// (the trained policy shipped with lmoe).
    #[arg(long, required_unless_present = "reference")]
    checkpoint: Option<models::CheckpointArg>,
    /// Evaluate a reference instead of a checkpoint.
    #[arg(long, value_enum, conflicts_with = "checkpoint")]
    reference: Option<Reference>,
    #[command(flatten)]
    episodes: EpisodeArgs,
    #[command(flatten)]
    delay: exec::DelayArgs,
}

/// The expert or the random policy on the evaluation scenes.
fn eval_reference(a: &EpisodeArgs, r: Reference, stop: &AtomicBool) -> Result<()> {
    let t0 = Instant::now();
    let rows = match r {
        Reference::Expert => planned(a)?
            .into_iter()
            .map(|e| {
                let mut rng = lmoe_sim::rng::Rng::new(lmoe_sim::eval_noise_seed(a.seed, e.ep, 0));
                let route = if rng.coin() { lmoe_sim::Side::Left } else { lmoe_sim::Side::Right };
                let (steps, o) = lmoe_sim::expert_episode(&e.scene, e.task, route);
                let path = if a.paths { steps.iter().map(|s| s.proprio).collect() } else { Vec::new() };
                let result = EpisodeResult {
                    outcome: o.name(),
                    success: o == lmoe_sim::Outcome::Success,
                    ticks: steps.len() - 1,
                    chunks: 0,
                    path,
                };
                EpisodeRow { task: e.task.index(), instruction: e.task.instruction(), scene: e.scene_index, result }
            })
            .collect(),
        Reference::Random => episodes(a, usize::MAX, stop, |_, _, _, seed| {
            let mut rng = lmoe_sim::rng::Rng::new(seed);
            Ok((0..8)
                .flat_map(|_| {
                    let (x, y) = (rng.range(0.0, lmoe_sim::world::TABLE_W), rng.range(0.0, lmoe_sim::world::TABLE_H));
                    [x as f32, y as f32, if rng.coin() { 1.0 } else { 0.0 }]
                })
                .collect())
        })?,
    };
    let name = match r {
        Reference::Expert => "reference: scripted expert",
        Reference::Random => "reference: random actions",
    };
    report_episodes(a, name.into(), "reference", rows, None, t0.elapsed(), false)
}

/// The engine and a checkpoint of the simulator's dimensions, on the CPU.
fn sim_policy(
    backbone: &models::BackboneArg,
    checkpoint: &models::CheckpointArg,
) -> Result<(Engine, lmoe_model::Policy)> {
    let backbone = models::load_backbone(backbone, &Device::Cpu, lmoe_model::Precision::F32)?;
    let policy = models::load_policy(checkpoint, &backbone)?;
    let c = &policy.config;
    if c.proprio_dim != DIM || c.action_dim != DIM {
        bail!(
            "checkpoint '{checkpoint}': proprio/action dims {}/{}, the simulator's are {DIM}/{DIM}",
            c.proprio_dim,
            c.action_dim
        );
    }
    Ok((Engine::new(backbone, 16), policy))
}

/// The policy run in this process: its engine and heads, and for the guidance form of RTC
/// the same heads in differentiable mode.
struct InProcess<'a> {
    engine: &'a Engine,
    policy: &'a lmoe_model::Policy,
    guide: Option<&'a lmoe_model::Policy>,
}

impl InProcess<'_> {
    /// One chunk for a rendered frame.
    fn chunk(
        &self,
        frame: &image::RgbImage,
        instruction: &str,
        proprio: [f32; DIM],
        seed: u64,
        prefix: Option<lmoe_model::Prefix>,
    ) -> Result<Vec<f32>> {
        let req = StepRequest {
            image: ImageInput::Frame(FrameRef::rgb(frame.as_raw(), WIDTH as usize, HEIGHT as usize)),
            instruction,
            proprio: &proprio,
            noise: Noise::Seed(seed),
            prefix,
        };
        Ok(match self.guide {
            Some(g) => self.engine.step_guided(self.policy, g, &req)?.actions,
            None => self.engine.step(self.policy, &req)?.actions,
        })
    }
}

fn eval(a: Eval, stop: Arc<AtomicBool>) -> Result<()> {
    if let Some(r) = a.reference {
        return eval_reference(&a.episodes, r, &stop);
    }
    let checkpoint = a.checkpoint.clone().context("--checkpoint or --reference")?;
    let (engine, policy) = sim_policy(&a.backbone, &checkpoint)?;
    // The guidance form differentiates through a second copy of the heads.
    let guide = match a.delay.rtc_guidance {
        Some(_) => Some(models::load_policy_in(&checkpoint, engine.backbone(), lmoe_model::Mode::Differentiable)?),
        None => None,
    };
    let model = InProcess { engine: &engine, policy: &policy, guide: guide.as_ref() };
    let t0 = Instant::now();
    let e = &a.episodes;
    let mut rows = Vec::new();
    let mut recs = Vec::new();
    for p in planned(e)? {
        if stop.load(Ordering::SeqCst) {
            bail!("stopped");
        }
        let instruction = e.instruction.clone().unwrap_or_else(|| p.task.instruction());
        let steps = policy.config.n_action_steps;
        let (result, rec) = exec::episode(&p.scene, p.task, steps, &a.delay, e.paths, |frame, proprio, r, prefix| {
            let seed = lmoe_sim::eval_noise_seed(e.seed, p.ep, r as u64);
            model.chunk(frame, &instruction, proprio, seed, prefix)
        })
        .map_err(|err| if err.is::<BadAction>() { err.context("the policy's chunk") } else { err })
        .with_context(|| format!("task {}, scene {}", p.task.index(), p.scene_index))?;
        rows.push(EpisodeRow { task: p.task.index(), instruction, scene: p.scene_index, result });
        recs.push(rec);
    }
    let x = exec::ExecSummary::of(&a.delay, &recs);
    report_episodes(e, checkpoint.to_string(), "in process", rows, Some(x), t0.elapsed(), false)
}

#[derive(Args)]
struct RunArgs {
    #[command(flatten)]
    ns: NamespaceArgs,
    /// How long to wait for each chunk (and for a server to appear at the start).
    #[arg(long, value_parser = crate::args::duration, default_value = "30s")]
    timeout: Duration,
    #[command(flatten)]
    episodes: EpisodeArgs,
    /// `--delay`, `--rtc` (sent on `NS/act_rtc`), `--no-align`, `--aggregate`: executed as the
    /// in-process evaluator does, on simulated ticks.
    #[command(flatten)]
    delay: exec::DelayArgs,
    #[command(flatten)]
    report: crate::report::ReportArgs,
}

fn run_served(a: RunArgs, stop: Arc<AtomicBool>) -> Result<()> {
    if a.delay.rtc_guidance.is_some() {
        bail!("--rtc-guidance is the server's choice here (lmoe serve --rtc-guidance BETA); sim run sends the prefixes with --rtc");
    }
    let peer = Peer::new(&a.ns.namespace, "sim")?;
    let mut camera = CameraPublisher::new(&peer, (WIDTH * HEIGHT * 3) as usize)?;
    let mut client = PolicyClient::new(&peer)?;
    let geom = FrameGeometry::packed(WIDTH, HEIGHT, PixelFormat::Rgb8);
    let mut ledger = Vec::new();
    let t0 = Instant::now();
    let e = &a.episodes;
    let (mut rows, mut recs) = (Vec::new(), Vec::new());
    // Rows of a chunk to execute: the live checkpoint's n_action_steps.
    let steps = served_action_steps(&peer, a.timeout, &stop)?;
    for p in planned(e)? {
        if stop.load(Ordering::SeqCst) {
            bail!("stopped");
        }
        let instruction = e.instruction.clone().unwrap_or_else(|| p.task.instruction());
        let mut request =
            |frame: &image::RgbImage, proprio: [f32; DIM], r: usize, prefix: Option<lmoe_model::Prefix>| {
                let published = camera.publish(geom, None, |buf| {
                    for (d, s) in buf.iter_mut().zip(frame.as_raw()) {
                        d.write(*s);
                    }
                })?;
                let mut q = ActQuery::new(&instruction, &proprio);
                q.frame = FrameSelector::AtLeast(published.sequence);
                q.noise_seed = Some(lmoe_sim::eval_noise_seed(e.seed, p.ep, r as u64));
                // The prefix's row 0 is meant for the observation's tick: no shift.
                q.rtc = prefix.as_ref().map(|x| RtcQuery {
                    prefix: &x.actions,
                    prefix_dim: DIM,
                    delay: x.delay,
                    // The evaluator has cut the prefix to `horizon - s` rows already; the
                    // server cuts the same (a no-op then), and says so in its RtcInfo.
                    execution_horizon: a.delay.rtc_execution_horizon,
                    action_period: None,
                    prefix_start_ns: None,
                });
                let started = Instant::now();
                let reply = loop {
                    match client.request(&q, a.timeout) {
                        Err(ClientError::NoServer { .. })
                            if started.elapsed() < a.timeout && !stop.load(Ordering::SeqCst) =>
                        {
                            std::thread::sleep(Duration::from_millis(100));
                        }
                        r => break r?,
                    }
                };
                let received = reply.received_ns;
                let status = reply.status;
                let chunk = reply.ok().with_context(|| "the server refused a chunk")?;
                ledger.push(report::LedgerRow::from_chunk(&chunk, status.name(), received));
                if chunk.n_action_steps as usize != steps {
                    bail!("the server's checkpoint changed its n_action_steps during the run (a swap?)");
                }
                let rows = chunk.action_rows().context("a malformed chunk")?;
                anyhow::Ok(rows.iter().flat_map(|r| r.iter().copied()).collect::<Vec<f32>>())
            };
        let (result, rec) = exec::episode(&p.scene, p.task, steps, &a.delay, e.paths, &mut request)
            .map_err(|err| if err.is::<BadAction>() { err.context("the policy's chunk") } else { err })
            .with_context(|| format!("task {}, scene {}", p.task.index(), p.scene_index))?;
        rows.push(EpisodeRow { task: p.task.index(), instruction: instruction.clone(), scene: p.scene_index, result });
        recs.push(rec);
    }
    if let Some(p) = &a.report.ledger {
        report::write_ledger(p, &ledger)?;
    }
    if let Some(p) = &a.report.plot {
        report::write_svg(p, &format!("lmoe sim run, namespace {}", a.ns.namespace), &ledger)?;
    }
    if !a.report.json {
        println!("{}", report::format_table(&report::stage_table(&ledger)));
    }
    let label = format!("served ({})", a.ns.namespace);
    let x = exec::ExecSummary::of(&a.delay, &recs);
    report_episodes(e, label, "through lmoe serve", rows, Some(x), t0.elapsed(), a.report.json)
}

/// The live checkpoint's `n_action_steps`, from the server's status (waiting for a server up
/// to `timeout`).
fn served_action_steps(peer: &Peer, timeout: Duration, stop: &AtomicBool) -> Result<usize> {
    let started = Instant::now();
    loop {
        let status = lmoe_client::ControlClient::new(peer).and_then(|c| c.status(timeout));
        match status {
            Ok(r) if r.live_action_steps > 0 => return Ok(r.live_action_steps as usize),
            Ok(_) => bail!("the server reports a checkpoint with no action steps"),
            Err(ClientError::NoServer { .. }) if started.elapsed() < timeout && !stop.load(Ordering::SeqCst) => {
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => return Err(e).context("asking the server for its checkpoint"),
        }
    }
}

#[derive(Args)]
struct Sensitivity {
    #[arg(long, default_value = "sim")]
    backbone: models::BackboneArg,
    /// A sim checkpoint, or `sim`.
    #[arg(long)]
    checkpoint: models::CheckpointArg,
    /// Evaluation scenes per task.
    #[arg(long, default_value_t = 40)]
    scenes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, serde::Serialize)]
struct SensitivityRow {
    task: String,
    /// Pearson correlation over scenes between the task block's x and the gripper's x after
    /// the first chunk's executed steps: the policy's (none when its reach does not vary by
    /// 1e-4), and the expert's.
    policy_r: Option<f64>,
    expert_r: f64,
    /// Standard deviation over scenes of that x.
    policy_std: f64,
    expert_std: f64,
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    if va == 0.0 || vb == 0.0 {
        0.0
    } else {
        cov / (va * vb).sqrt()
    }
}

fn std_dev(a: &[f64]) -> f64 {
    let n = a.len() as f64;
    let m = a.iter().sum::<f64>() / n;
    (a.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt()
}

/// From the first frame of each evaluation scene, for each task: the x the gripper reaches
/// after the first chunk's executed steps (the same noise for every scene), against the
/// x of the task's block; the same for the expert. A policy that ignores the frame has the
/// same reach in every scene (correlation 0, spread 0).
fn sensitivity(a: Sensitivity) -> Result<()> {
    if a.scenes < 3 {
        bail!("--scenes must be at least 3");
    }
    let (engine, policy) = sim_policy(&a.backbone, &a.checkpoint)?;
    let model = InProcess { engine: &engine, policy: &policy, guide: None };
    let steps = policy.config.n_action_steps;
    let mut rows = Vec::new();
    for task in Task::all() {
        let bi = task.block().index();
        let (mut target, mut pol, mut exp) = (Vec::new(), Vec::new(), Vec::new());
        for j in 0..a.scenes {
            let scene = Scene::from_seed(lmoe_sim::eval_scene_seed(a.seed, j as u64));
            let mut w = lmoe_sim::World::new(&scene, task);
            let frame = lmoe_sim::render(&w);
            let actions = model.chunk(&frame, &task.instruction(), w.proprio(), a.seed, None)?;
            for row in actions.chunks(DIM).take(steps) {
                w.step(row).context("the policy's chunk")?;
            }
            pol.push(w.gripper.0);
            let (demo, _) = lmoe_sim::expert_episode(&scene, task, lmoe_sim::Side::Left);
            exp.push(demo.get(steps).map_or(demo[demo.len() - 1].proprio[0], |d| d.proprio[0]) as f64);
            target.push(scene.blocks[bi].0);
        }
        let policy_std = std_dev(&pol);
        rows.push(SensitivityRow {
            task: task.instruction(),
            policy_r: (policy_std >= 1e-4).then(|| pearson(&target, &pol)),
            expert_r: pearson(&target, &exp),
            policy_std,
            expert_std: std_dev(&exp),
        });
    }
    if a.json {
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(());
    }
    println!(
        "sensitivity: the gripper's x after the first chunk ({steps} steps) against the task block's x, {} scenes",
        a.scenes
    );
    println!("{:<36} {:>9} {:>9} {:>10} {:>10}", "task", "policy r", "expert r", "policy sd", "expert sd");
    for r in &rows {
        let pr = r.policy_r.map_or("-".to_string(), |v| format!("{v:.3}"));
        println!("{:<36} {:>9} {:>9.3} {:>10.4} {:>10.4}", r.task, pr, r.expert_r, r.policy_std, r.expert_std);
    }
    Ok(())
}
