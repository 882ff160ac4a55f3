//! `lmoe sim sensitivity`: whether the first chunk's reach follows the task's block.

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_sim::stats::{pearson, std_dev};
use lmoe_sim::{Scene, Task, DIM};

use crate::models;

use super::eval::{sim_policy, InProcess};

#[derive(Args)]
pub(super) struct Sensitivity {
    #[arg(long, default_value = "sim")]
    pub(super) backbone: models::BackboneArg,
    /// A sim checkpoint, or `sim`.
    #[arg(long)]
    pub(super) checkpoint: models::CheckpointArg,
    /// Evaluation scenes per task.
    #[arg(long, default_value_t = 40)]
    pub(super) scenes: usize,
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    #[arg(long)]
    pub(super) json: bool,
}

#[derive(Debug, serde::Serialize)]
pub(super) struct SensitivityRow {
    pub(super) task: String,
    /// Pearson correlation over scenes between the task block's x and the gripper's x after
    /// the first chunk's executed steps: the policy's (none when its reach does not vary by
    /// 1e-4), and the expert's.
    pub(super) policy_r: Option<f64>,
    pub(super) expert_r: f64,
    /// Standard deviation over scenes of that x.
    pub(super) policy_std: f64,
    pub(super) expert_std: f64,
}

/// From the first frame of each evaluation scene, for each task: the x the gripper reaches
/// after the first chunk's executed steps (the same noise for every scene), against the
/// x of the task's block; the same for the expert. A policy that ignores the frame has the
/// same reach in every scene (correlation 0, spread 0).
pub(super) fn sensitivity(a: Sensitivity) -> Result<()> {
    if a.scenes < 3 {
        bail!("--scenes must be at least 3");
    }
    let (engine, policy) =
        sim_policy(&a.backbone, &a.checkpoint, (lmoe_model::Precision::F32, lmoe_model::Precision::F32))?;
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
