//! Meta-World MT10 beside lmoe: where the Python harness is
//! (`bench/metaworld/lmoe_metaworld.py`, the simulator, its scripted experts and the served
//! camera-and-robot process), and the writer that turns its recorded demonstrations (one
//! JSON line per episode, frames as base64 PNG) into a LeRobotDataset v3 that `lmoe train`
//! reads. No model and no transport.

use std::io::BufRead;
use std::path::{Path, PathBuf};

use base64::Engine as _;
use lmoe_data::{Dataset, Episode, Frame, FrameImage, Writer};
use serde::Deserialize;

/// The harness script of this checkout.
pub fn harness() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../bench/metaworld/lmoe_metaworld.py")
}

/// Run the harness with the interpreter `py` to completion: its stdout's JSON lines (episodes,
/// then a summary); a failure carries the harness's stderr.
pub fn run_harness(py: &str, args: &[&str]) -> Result<Vec<serde_json::Value>, String> {
    let o = std::process::Command::new(py)
        .arg(harness())
        .args(args)
        .output()
        .map_err(|e| format!("running the Meta-World harness with {py}: {e}"))?;
    if !o.status.success() {
        return Err(format!(
            "lmoe_metaworld.py {} failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        ));
    }
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).map_err(|e| format!("harness output: {e}: {l}")))
        .collect()
}

/// The summary line a harness run ends with.
pub fn summary_line(lines: &[serde_json::Value]) -> Result<&serde_json::Value, String> {
    lines.last().filter(|s| s["summary"] == true).ok_or_else(|| "the harness printed no summary".to_string())
}

/// The camera feature the demonstrations are written under (`lmoe train --camera camera`).
pub const CAMERA: &str = "observation.images.camera";

/// Episodes written per data file.
const EPISODES_PER_FILE: usize = 10;

/// One recorded episode as the harness prints it.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordedEpisode {
    pub task: String,
    pub instruction: String,
    pub episode: usize,
    pub variant: usize,
    /// Control steps per second.
    pub fps: f64,
    pub state: Vec<Vec<f32>>,
    pub action: Vec<Vec<f32>>,
    /// Base64 PNG of the frame before each action.
    pub png: Vec<String>,
}

impl RecordedEpisode {
    /// The PNG bytes of frame `i`.
    pub fn frame_png(&self, i: usize) -> Result<Vec<u8>, String> {
        let text = self.png.get(i).ok_or_else(|| format!("no frame {i}"))?;
        base64::engine::general_purpose::STANDARD.decode(text).map_err(|e| format!("frame {i}: not base64: {e}"))
    }
}

/// The harness's last line of a recording.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct RecordSummary {
    pub world: String,
    pub episodes: usize,
    pub obs: String,
    pub size: usize,
    pub fps: f64,
    pub state_dim: usize,
    pub action_dim: usize,
    /// Seconds spent rendering frames, and in all.
    pub render_s: f64,
    pub wall_s: f64,
}

/// What [`write_dataset`] wrote.
#[derive(Debug, Clone)]
pub struct Written {
    pub summary: RecordSummary,
    pub frames: usize,
}

/// Write the episodes of a recording (`lmoe_metaworld.py record` output on `lines`) to a
/// new LeRobotDataset v3 at `out`, the instruction as each episode's task, in data files of
/// ten episodes. Every episode is checked (same number of states, actions and frames, the
/// dimensions and frame size of the first) before it is written; a malformed line is an
/// error naming it.
pub fn write_dataset(lines: impl BufRead, out: &Path) -> Result<Written, String> {
    let mut writer: Option<Writer> = None;
    let mut batch: Vec<Episode> = Vec::new();
    let mut summary = None;
    for (n, line) in lines.lines().enumerate() {
        let line = line.map_err(|e| format!("reading the recording: {e}"))?;
        if line.trim().is_empty() {
            continue;
        }
        let value: serde_json::Value =
            serde_json::from_str(&line).map_err(|e| format!("recording line {}: not JSON: {e}", n + 1))?;
        if value.get("summary").is_some() {
            summary = Some(
                serde_json::from_value::<RecordSummary>(value)
                    .map_err(|e| format!("recording line {}: summary: {e}", n + 1))?,
            );
            continue;
        }
        let ep: RecordedEpisode =
            serde_json::from_value(value).map_err(|e| format!("recording line {}: episode: {e}", n + 1))?;
        let index = writer.as_ref().map_or(0, Writer::episodes) + batch.len();
        let episode = episode(&ep, index)
            .map_err(|e| format!("recording line {} ({} episode {}): {e}", n + 1, ep.task, ep.episode))?;
        let w = match &mut writer {
            Some(w) => w,
            None => {
                let first = &episode.frames[0];
                let (width, height) = match &first.image {
                    FrameImage::Png(b) => png_size(b)?,
                    FrameImage::Video { .. } => return Err("a recorded frame is not a PNG".into()),
                };
                let shape = Dataset {
                    fps: ep.fps,
                    camera: CAMERA.into(),
                    image_hw: (height, width),
                    state_dim: first.state.len(),
                    action_dim: first.action.len(),
                    extras: Vec::new(),
                    other_cameras: Vec::new(),
                    episodes: Vec::new(),
                };
                writer.insert(Writer::create(out, &shape, false).map_err(|e| e.to_string())?)
            }
        };
        batch.push(episode);
        if batch.len() == EPISODES_PER_FILE {
            w.append(&batch).map_err(|e| e.to_string())?;
            batch.clear();
        }
    }
    let summary = summary.ok_or("the recording has no summary line: the harness stopped early")?;
    let mut w = writer.ok_or("the recording holds no episode")?;
    if !batch.is_empty() {
        w.append(&batch).map_err(|e| e.to_string())?;
    }
    if w.episodes() != summary.episodes {
        return Err(format!("the summary counts {} episodes; {} were written", summary.episodes, w.episodes()));
    }
    let sidecar = out.join("meta/lmoe_metaworld.json");
    let text = serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?;
    std::fs::write(&sidecar, text).map_err(|e| format!("{}: {e}", sidecar.display()))?;
    Ok(Written { frames: w.frames(), summary })
}

fn episode(ep: &RecordedEpisode, index: usize) -> Result<Episode, String> {
    let n = ep.state.len();
    if n == 0 || ep.action.len() != n || ep.png.len() != n {
        return Err(format!("{} states, {} actions and {} frames", n, ep.action.len(), ep.png.len()));
    }
    let frames = (0..n)
        .map(|i| {
            let png = ep.frame_png(i)?;
            Ok(Frame {
                state: ep.state[i].clone(),
                action: ep.action[i].clone(),
                image: FrameImage::Png(png),
                extra: Vec::new(),
                other_images: Vec::new(),
            })
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok(Episode { index, task: ep.instruction.clone(), frames })
}

/// Width and height from a PNG's header.
fn png_size(png: &[u8]) -> Result<(usize, usize), String> {
    let d = image::ImageReader::with_format(std::io::Cursor::new(png), image::ImageFormat::Png);
    let (w, h) = d.into_dimensions().map_err(|e| format!("the first frame is not a PNG: {e}"))?;
    Ok((w as usize, h as usize))
}
