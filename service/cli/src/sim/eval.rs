//! Closed-loop episodes and their report: `lmoe sim eval` (the policy in this process, or a
//! reference) and what `run` shares with it.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::Args;
use lmoe_model::engine::{ImageInput, Noise, StepRequest};
use lmoe_model::{Engine, FrameRef};
use lmoe_sim::stats::wilson;
use lmoe_sim::{run_episode, BadAction, EpisodeResult, Scene, Task, DIM, HEIGHT, WIDTH};

use crate::models;

use super::exec;
use super::tasks;

/// Which episodes to run and how to report them (shared by `eval` and `run`).
#[derive(Args, Clone)]
pub(super) struct EpisodeArgs {
    /// `all` or task indices.
    #[arg(long, default_value = "all")]
    pub(super) tasks: String,
    /// Episodes per task. Episode `j` of every task starts from evaluation scene `j`
    /// (never a demonstration scene) with the same noise seeds for every method.
    #[arg(long, default_value_t = 10)]
    pub(super) episodes: usize,
    /// Seed of the evaluation scenes and the policy's noise.
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    /// Send this instruction instead of each task's (a language-blind policy's own).
    #[arg(long)]
    pub(super) instruction: Option<String>,
    /// Write every episode and the summary as JSON here.
    #[arg(long)]
    pub(super) json_out: Option<PathBuf>,
    /// Keep each episode's gripper path (x, y, grip per tick) in the JSON.
    #[arg(long)]
    pub(super) paths: bool,
}

/// One episode's record.
#[derive(Debug, Clone, serde::Serialize)]
pub(super) struct EpisodeRow {
    pub(super) task: usize,
    pub(super) instruction: String,
    pub(super) scene: usize,
    #[serde(flatten)]
    pub(super) result: EpisodeResult,
}

/// Success per task and overall with Wilson 95% intervals.
#[derive(Debug, Clone, serde::Serialize)]
pub(super) struct SuccessRow {
    pub(super) task: String,
    pub(super) successes: usize,
    pub(super) episodes: usize,
    pub(super) rate: f64,
    pub(super) wilson95: (f64, f64),
}

#[derive(Debug, serde::Serialize)]
pub(super) struct EvalReport {
    pub(super) checkpoint: String,
    pub(super) mode: &'static str,
    pub(super) seed: u64,
    pub(super) per_task: Vec<SuccessRow>,
    pub(super) overall: SuccessRow,
    pub(super) outcomes: std::collections::BTreeMap<&'static str, usize>,
    /// How the chunks ran (in-process runs: the delay and the executor).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) execution: Option<exec::ExecSummary>,
    pub(super) wall_s: f64,
    pub(super) episodes: Vec<EpisodeRow>,
}

pub(super) fn success_row(task: String, rows: &[&EpisodeRow]) -> SuccessRow {
    let k = rows.iter().filter(|r| r.result.success).count();
    let n = rows.len();
    SuccessRow { task, successes: k, episodes: n, rate: k as f64 / n.max(1) as f64, wilson95: wilson(k, n, 1.959964) }
}

/// Summarise, print and write the episodes.
pub(super) fn report_episodes(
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
pub(super) struct Planned {
    pub(super) task: Task,
    pub(super) scene_index: usize,
    pub(super) scene: Scene,
    pub(super) ep: u64,
}

pub(super) fn planned(a: &EpisodeArgs) -> Result<Vec<Planned>> {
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
pub(super) fn episodes(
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
pub(super) enum Reference {
    /// The scripted expert, each episode along a route drawn from the noise seed.
    Expert,
    /// Uniform random actions anywhere on the table, random grip.
    Random,
}

#[derive(Args)]
pub(super) struct Eval {
    /// Backbone (`sim`, or a directory).
    #[arg(long, default_value = "sim")]
    pub(super) backbone: models::BackboneArg,
    /// A checkpoint of the `sim` config (or one with the same proprio and action), or `sim`
    /// (the trained policy shipped with lmoe).
    #[arg(long, required_unless_present = "reference")]
    pub(super) checkpoint: Option<models::CheckpointArg>,
    /// Evaluate a reference instead of a checkpoint.
    #[arg(long, value_enum, conflicts_with = "checkpoint")]
    pub(super) reference: Option<Reference>,
    /// The backbone's linear layers: `f32` (exact), or the opt-in `bf16` or `int8` (as `lmoe
    /// serve --backbone-precision`), to measure a reduced mode's closed-loop success.
    #[arg(long, default_value = "f32")]
    pub(super) backbone_precision: lmoe_model::Precision,
    /// The heads' linear layers: `f32` (exact), or the opt-in `bf16` or `int8` (as `lmoe
    /// serve --heads-precision`). Not with `--rtc-guidance`.
    #[arg(long, default_value = "f32")]
    pub(super) heads_precision: lmoe_model::Precision,
    #[command(flatten)]
    pub(super) episodes: EpisodeArgs,
    #[command(flatten)]
    pub(super) delay: exec::DelayArgs,
}

/// The expert or the random policy on the evaluation scenes.
pub(super) fn eval_reference(a: &EpisodeArgs, r: Reference, stop: &AtomicBool) -> Result<()> {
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

/// The engine and a checkpoint of the simulator's dimensions, on the CPU, the backbone and
/// the heads at their precisions.
pub(super) fn sim_policy(
    backbone: &models::BackboneArg,
    checkpoint: &models::CheckpointArg,
    (backbone_precision, heads_precision): (lmoe_model::Precision, lmoe_model::Precision),
) -> Result<(Engine, lmoe_model::Policy)> {
    let backbone = models::load_backbone(backbone, &Device::Cpu, backbone_precision)?;
    let mut policy = models::load_policy(checkpoint, &backbone)?;
    models::set_heads_precision(&mut policy, heads_precision)?;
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
pub(super) struct InProcess<'a> {
    pub(super) engine: &'a Engine,
    pub(super) policy: &'a lmoe_model::Policy,
    pub(super) guide: Option<&'a lmoe_model::Policy>,
}

impl InProcess<'_> {
    /// One chunk for a rendered frame.
    pub(super) fn chunk(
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

pub(super) fn eval(a: Eval, stop: Arc<AtomicBool>) -> Result<()> {
    if let Some(r) = a.reference {
        return eval_reference(&a.episodes, r, &stop);
    }
    let checkpoint = a.checkpoint.clone().context("--checkpoint or --reference")?;
    if a.delay.rtc_guidance.is_some() && a.heads_precision != lmoe_model::Precision::F32 {
        bail!(
            "--heads-precision {} with --rtc-guidance: the guidance form differentiates f32 heads",
            a.heads_precision.name()
        );
    }
    let (engine, policy) = sim_policy(&a.backbone, &checkpoint, (a.backbone_precision, a.heads_precision))?;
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
    let mut label = checkpoint.to_string();
    if a.backbone_precision != lmoe_model::Precision::F32 {
        label += &format!(", {} backbone", engine.backbone().precision());
    }
    if a.heads_precision != lmoe_model::Precision::F32 {
        label += &format!(", {} heads", policy.heads_precision());
    }
    report_episodes(e, label, "in process", rows, Some(x), t0.elapsed(), false)
}
