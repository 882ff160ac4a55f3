//! `lmoe sim`: the simulated benchmark's world (crate `lmoe-sim`) joined to the model and
//! the transport. `record` writes expert demonstrations; `probe` checks that the frozen
//! backbone's features carry the blocks' positions; `eval` runs closed-loop episodes with
//! the policy in this process; `run` runs the same episodes through a live `lmoe serve`,
//! publishing each rendered frame as the camera and asking for chunks as the robot.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use lmoe_sim::Task;

mod eval;
mod probe;
mod sensitivity;
mod served;

use eval::{eval, Eval};
use probe::{probe, Probe};
use sensitivity::{sensitivity, Sensitivity};
use served::{run_served, RunArgs};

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
