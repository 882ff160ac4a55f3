//! The simulated benchmark's world: a top-down table with a gripper, three
//! coloured blocks, six bins (brown rims, named by colour tags) and a wall with two gaps; six tasks (the red block into
//! one of the bins) told apart only by their instruction (every task of a seed starts from the same pixels); a scripted expert whose
//! demonstrations take either gap at random; the renderer; recording as a LeRobotDataset
//! v3; an episode loop over any chunk source; success statistics. It knows nothing of
//! tensors or transport: the policy is a closure.

pub mod expert;
pub mod render;
pub mod rng;
pub mod stats;
pub mod world;

use image::RgbImage;
use lmoe_data::{Dataset, Episode, Frame, FrameImage};
use rayon::prelude::*;

pub use expert::Expert;
pub use render::{render, render_into, HEIGHT, WIDTH};
pub use world::{BadAction, Bin, Outcome, Scene, Side, Task, World};

/// Proprio and action: gripper x, y, grip.
pub const DIM: usize = 3;
/// The recordings' frame rate (ticks per second of simulated time).
pub const FPS: f64 = 10.0;
/// The recordings. camera feature.
pub const CAMERA: &str = "observation.images.top";

/// The seed of demonstration episode `k`'s scene. Demonstrations and evaluations draw from
/// different streams, so evaluation scenes are never demonstration scenes.
pub fn demo_scene_seed(seed: u64, k: u64) -> u64 {
    rng::derive(seed, "demo-scene", k)
}

/// Whether demonstration `k` takes the left gap (else the right one).
pub fn demo_route(seed: u64, k: u64) -> Side {
    if rng::Rng::new(rng::derive(seed, "demo-route", k)).coin() {
        Side::Left
    } else {
        Side::Right
    }
}

/// The seed of evaluation episode `k`'s scene.
pub fn eval_scene_seed(seed: u64, k: u64) -> u64 {
    rng::derive(seed, "eval-scene", k)
}

/// The noise seed of chunk request `r` of evaluation episode `k`: the same for every method.
pub fn eval_noise_seed(seed: u64, k: u64, r: u64) -> u64 {
    rng::derive(rng::derive(seed, "eval-noise", k), "request", r)
}

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("encoding frame {frame} of episode {episode} as PNG: {reason}")]
    Png { episode: usize, frame: usize, reason: String },
    #[error("the expert failed episode {episode} ({outcome:?}): a bug in the expert")]
    ExpertFailed { episode: usize, outcome: Outcome },
    #[error(transparent)]
    Data(#[from] lmoe_data::DataError),
}

/// One step of an expert demonstration: the world and proprio before the action.
#[derive(Debug, Clone)]
pub struct DemoStep {
    pub world: World,
    pub proprio: [f32; DIM],
    pub action: [f32; DIM],
}

impl DemoStep {
    /// The camera frame before the action.
    pub fn frame(&self) -> RgbImage {
        render(&self.world)
    }
}

/// The expert's episode on `scene` for `task` along `route`, and how it ended.
pub fn expert_episode(scene: &Scene, task: Task, route: Side) -> (Vec<DemoStep>, Outcome) {
    let mut w = World::new(scene, task);
    let mut ex = Expert::new(route);
    let mut steps = Vec::new();
    loop {
        let action = ex.act(&w);
        steps.push(DemoStep { world: w.clone(), proprio: w.proprio(), action });
        match w.step(&action) {
            Ok(Some(o)) => return (steps, o),
            Ok(None) => {}
            Err(_) => unreachable!("the expert's actions are finite"),
        }
    }
}

/// PNG bytes of a frame.
pub fn png(img: &RgbImage) -> Result<Vec<u8>, String> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).map_err(|e| e.to_string())?;
    Ok(out.into_inner())
}

/// `per_task` expert demonstrations of each task, episode `k` (task-major order) on scene
/// `demo_scene_seed(seed, k)` along `demo_route(seed, k)`, as a dataset with PNG frames.
/// `instruction` replaces every task's text when given (a language-blind baseline);
/// `first_frames` keeps only each episode's first frames (the reach for the block).
pub fn record(
    tasks: &[Task],
    per_task: usize,
    seed: u64,
    instruction: Option<&str>,
    first_frames: Option<usize>,
) -> Result<Dataset, SimError> {
    let jobs: Vec<(usize, Task)> = tasks.iter().flat_map(|&t| std::iter::repeat_n(t, per_task)).enumerate().collect();
    let episodes = jobs
        .par_iter()
        .map(|&(k, task)| record_one(k, task, seed, instruction, first_frames))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Dataset {
        fps: FPS,
        camera: CAMERA.into(),
        image_hw: (HEIGHT as usize, WIDTH as usize),
        state_dim: DIM,
        action_dim: DIM,
        extras: Vec::new(),
        other_cameras: Vec::new(),
        episodes,
    })
}

/// `per_task` more demonstrations of each task cut to their first `frames` frames (the reach
/// for the block), numbered from `first_index` on (their scenes are those of episodes
/// `first_index..`, so none repeats a full demonstration's scene): appended to a recording,
/// they weight up the part of the task only the camera can solve.
pub fn record_reaches(
    tasks: &[Task],
    per_task: usize,
    seed: u64,
    instruction: Option<&str>,
    frames: usize,
    first_index: usize,
) -> Result<Vec<Episode>, SimError> {
    let jobs: Vec<(usize, Task)> = tasks
        .iter()
        .flat_map(|&t| std::iter::repeat_n(t, per_task))
        .enumerate()
        .map(|(i, t)| (first_index + i, t))
        .collect();
    jobs.par_iter().map(|&(k, task)| record_one(k, task, seed, instruction, Some(frames))).collect()
}

fn record_one(
    k: usize,
    task: Task,
    seed: u64,
    instruction: Option<&str>,
    first_frames: Option<usize>,
) -> Result<Episode, SimError> {
    let scene = Scene::from_seed(demo_scene_seed(seed, k as u64));
    let (steps, outcome) = expert_episode(&scene, task, demo_route(seed, k as u64));
    if outcome != Outcome::Success {
        return Err(SimError::ExpertFailed { episode: k, outcome });
    }
    // Cut before rendering and encoding: the dropped frames cost nothing.
    let frames = steps
        .iter()
        .take(first_frames.unwrap_or(usize::MAX))
        .enumerate()
        .map(|(f, s)| {
            let bytes = png(&s.frame()).map_err(|reason| SimError::Png { episode: k, frame: f, reason })?;
            Ok(Frame {
                state: s.proprio.to_vec(),
                action: s.action.to_vec(),
                image: FrameImage::Png(bytes),
                extra: Vec::new(),
                other_images: Vec::new(),
            })
        })
        .collect::<Result<_, SimError>>()?;
    Ok(Episode { index: k, task: instruction.map_or_else(|| task.instruction(), str::to_string), frames })
}

/// How one closed-loop episode went.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpisodeResult {
    pub outcome: &'static str,
    pub success: bool,
    pub ticks: usize,
    pub chunks: usize,
    /// The proprio before every tick and at the end, when the loop was asked to keep it.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub path: Vec<[f32; DIM]>,
}

/// Run one episode: render, ask `policy(frame, proprio, request_index)` for a chunk (rows
/// of `DIM` values, row-major), execute its first `steps_per_chunk` rows, repeat until the
/// world ends the episode. With `keep_path` the result holds the gripper's path. Errors
/// are the policy's own, or an action the world refused (`E: From<BadAction>`).
pub fn run_episode<E: From<BadAction>>(
    scene: &Scene,
    task: Task,
    steps_per_chunk: usize,
    keep_path: bool,
    mut policy: impl FnMut(&RgbImage, [f32; DIM], usize) -> Result<Vec<f32>, E>,
) -> Result<EpisodeResult, E> {
    let mut w = World::new(scene, task);
    let mut frame = RgbImage::new(WIDTH, HEIGHT);
    let mut chunks = 0;
    let mut path = Vec::new();
    loop {
        render_into(&w, &mut frame);
        let chunk = policy(&frame, w.proprio(), chunks)?;
        chunks += 1;
        if chunk.is_empty() || chunk.len() % DIM != 0 {
            return Err(BadAction(chunk).into());
        }
        for row in chunk.chunks(DIM).take(steps_per_chunk.max(1)) {
            if keep_path {
                path.push(w.proprio());
            }
            if let Some(o) = w.step(row)? {
                if keep_path {
                    path.push(w.proprio());
                }
                let success = o == Outcome::Success;
                return Ok(EpisodeResult { outcome: o.name(), success, ticks: w.tick, chunks, path });
            }
        }
    }
}
