//! Writing the LeRobotDataset v3 layout, all at once ([`write`], [`write_video`]) or in
//! parts ([`Writer::append`]: each call adds its episodes as a new data file, and video
//! file, and rewrites `meta/` so the dataset on disk is complete after every call; a
//! recording that is cut short keeps what was appended).

use std::path::{Path, PathBuf};

use crate::parquet_io::{self, EpisodeRow};
use crate::{DataError, Dataset, Episode, ExtraKind, ExtraValue, FrameImage, Result, ACTION, STATE};

const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// LeRobot v3's video path template.
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
pub const CODEBASE_VERSION: &str = "v3.0";

/// Write `ds` at `root` in the LeRobotDataset v3 layout: one data file, one episodes
/// file, images as PNG bytes in the parquet (dtype `image`), timestamps `frame_index / fps`.
/// Every frame must be [`FrameImage::Png`].
pub fn write(root: &Path, ds: &Dataset) -> Result<()> {
    Writer::create(root, ds, false)?.append(&ds.episodes)
}

/// [`write`] with the camera as video (dtype `video`), as LeRobot records by default: the
/// episodes back to back in `videos/<camera>/chunk-000/file-000.mp4`, encoded losslessly by
/// ffmpeg ([`crate::video::encode_pngs`]), and each episode's `videos/<camera>/*` columns.
pub fn write_video(root: &Path, ds: &Dataset) -> Result<()> {
    Writer::create(root, ds, true)?.append(&ds.episodes)
}

/// [`write`] without the writer's checks (tests of the reader's).
#[cfg(test)]
pub(crate) fn write_unchecked(root: &Path, ds: &Dataset) -> Result<()> {
    Writer::create(root, ds, false)?.append_unchecked(&ds.episodes)
}

/// Per-dimension running min / max / sum / sum of squares, for `meta/stats.json`.
#[derive(Debug, Clone)]
struct Acc {
    n: u64,
    lo: Vec<f64>,
    hi: Vec<f64>,
    sum: Vec<f64>,
    sq: Vec<f64>,
}

impl Acc {
    fn new(dim: usize) -> Self {
        Self {
            n: 0,
            lo: vec![f64::INFINITY; dim],
            hi: vec![f64::NEG_INFINITY; dim],
            sum: vec![0.0; dim],
            sq: vec![0.0; dim],
        }
    }

    fn add(&mut self, v: &[f32]) {
        self.n += 1;
        for (i, &x) in v.iter().enumerate() {
            let x = x as f64;
            self.lo[i] = self.lo[i].min(x);
            self.hi[i] = self.hi[i].max(x);
            self.sum[i] += x;
            self.sq[i] += x * x;
        }
    }

    fn json(&self) -> serde_json::Value {
        let n = self.n as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = self.sq.iter().zip(&mean).map(|(q, m)| (q / n - m * m).max(0.0).sqrt()).collect();
        serde_json::json!({ "min": self.lo, "max": self.hi, "mean": mean, "std": std, "count": [self.n] })
    }
}

/// A dataset being written in parts. The shape (fps, camera, image size, dimensions, extra
/// features) is fixed at [`create`](Self::create); each [`append`](Self::append) checks its
/// frames against it before writing anything.
pub struct Writer {
    root: PathBuf,
    shape: Dataset,
    video: bool,
    rows: Vec<EpisodeRow>,
    tasks: Vec<String>,
    state: Acc,
    action: Acc,
    files: usize,
    frames: usize,
}

impl Writer {
    /// A new, empty dataset at `root` with the shape of `shape` (its episodes are not
    /// written); `video`: the camera as video files (ffmpeg), else PNG in the parquet.
    pub fn create(root: &Path, shape: &Dataset, video: bool) -> Result<Self> {
        for d in ["meta/episodes/chunk-000", "data/chunk-000"] {
            std::fs::create_dir_all(root.join(d)).map_err(|e| DataError::file(root.join(d), e))?;
        }
        let shape = Dataset { episodes: Vec::new(), ..shape.clone() };
        Ok(Self {
            root: root.to_path_buf(),
            state: Acc::new(shape.state_dim),
            action: Acc::new(shape.action_dim),
            shape,
            video,
            rows: Vec::new(),
            tasks: Vec::new(),
            files: 0,
            frames: 0,
        })
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Episodes written so far.
    pub fn episodes(&self) -> usize {
        self.rows.len()
    }

    /// Add `episodes` (none may be empty or reuse an index already written) as data file
    /// (and video file) number N, then rewrite `meta/`.
    pub fn append(&mut self, episodes: &[Episode]) -> Result<()> {
        self.check(episodes)?;
        self.append_unchecked(episodes)
    }

    /// [`append`](Self::append) without the checks: for tests of what the reader refuses.
    pub(crate) fn append_unchecked(&mut self, episodes: &[Episode]) -> Result<()> {
        if episodes.is_empty() {
            return Ok(());
        }
        let file = self.files;
        let name = format!("file-{file:03}");
        for e in episodes {
            if !self.tasks.contains(&e.task) {
                self.tasks.push(e.task.clone());
            }
        }
        let tasks = self.tasks.clone();
        let task_index = |t: &str| tasks.iter().position(|x| x == t).unwrap_or(0) as i64;
        if self.video {
            let dir = self.root.join(format!("videos/{}/chunk-000", self.shape.camera));
            std::fs::create_dir_all(&dir).map_err(|e| DataError::file(&dir, e))?;
            let pngs = episodes.iter().flat_map(|e| &e.frames).filter_map(|f| match &f.image {
                FrameImage::Png(b) => Some(b.as_slice()),
                FrameImage::Video { .. } => None,
            });
            crate::video::encode_pngs(&dir.join(format!("{name}.mp4")), self.shape.fps, pngs)?;
        }
        let data = self.root.join(format!("data/chunk-000/{name}.parquet"));
        parquet_io::write_data(&data, &self.shape, episodes, self.frames, &task_index, self.video)?;
        let mut in_file = 0;
        for e in episodes {
            let len = e.frames.len();
            self.rows.push(EpisodeRow {
                index: e.index,
                task: e.task.clone(),
                length: len,
                file,
                from: self.frames,
                first_in_file: in_file,
            });
            self.frames += len;
            in_file += len;
            for f in &e.frames {
                self.state.add(&f.state);
                self.action.add(&f.action);
            }
        }
        self.files += 1;
        self.write_meta()
    }

    /// Everything a reader would refuse, refused before a byte is written.
    fn check(&self, episodes: &[Episode]) -> Result<()> {
        let s = &self.shape;
        for e in episodes {
            let here = |what: String| DataError::file(&self.root, format!("episode {}: {what}", e.index));
            if e.frames.is_empty() {
                return Err(here("no frames".into()));
            }
            if self.rows.iter().any(|r| r.index == e.index)
                || episodes.iter().filter(|x| x.index == e.index).count() > 1
            {
                return Err(here("its index is already in the dataset".into()));
            }
            for (i, f) in e.frames.iter().enumerate() {
                if f.state.len() != s.state_dim || f.action.len() != s.action_dim {
                    return Err(here(format!(
                        "frame {i}: {} state and {} action values, the dataset has {} and {}",
                        f.state.len(),
                        f.action.len(),
                        s.state_dim,
                        s.action_dim
                    )));
                }
                match &f.image {
                    FrameImage::Video { file, .. } => {
                        return Err(DataError::file(file, "the writer takes PNG frames; decode video frames first"));
                    }
                    FrameImage::Png(b) => {
                        png_of_size(b, s.image_hw).map_err(|e| here(format!("frame {i}: the image {e}")))?
                    }
                }
                if f.other_images.len() != s.other_cameras.len() {
                    return Err(here(format!(
                        "frame {i}: {} other camera images, the dataset has {} other cameras",
                        f.other_images.len(),
                        s.other_cameras.len()
                    )));
                }
                for (c, png) in s.other_cameras.iter().zip(&f.other_images) {
                    if let Some(png) = png {
                        png_of_size(png, c.image_hw).map_err(|e| here(format!("frame {i}: '{}' {e}", c.key)))?;
                    }
                }
                if f.extra.len() != s.extras.len() {
                    return Err(here(format!(
                        "frame {i}: {} extra values, the dataset has {}",
                        f.extra.len(),
                        s.extras.len()
                    )));
                }
                for (x, v) in s.extras.iter().zip(&f.extra) {
                    let ok = match (x.kind, v) {
                        (ExtraKind::F32, ExtraValue::F32(v)) => v.len() == x.dim,
                        (ExtraKind::I64, ExtraValue::I64(v)) => v.len() == x.dim,
                        _ => false,
                    };
                    if !ok {
                        return Err(here(format!("frame {i}: '{}' is not {} {:?} values", x.name, x.dim, x.kind)));
                    }
                }
            }
        }
        Ok(())
    }

    fn write_meta(&self) -> Result<()> {
        let s = &self.shape;
        let (h, w) = s.image_hw;
        let scalar = |dtype: &str| serde_json::json!({ "dtype": dtype, "shape": [1], "names": null });
        let mut features = serde_json::Map::new();
        features.insert(STATE.into(), serde_json::json!({ "dtype": "float32", "shape": [s.state_dim], "names": null }));
        features
            .insert(ACTION.into(), serde_json::json!({ "dtype": "float32", "shape": [s.action_dim], "names": null }));
        features.insert(
            s.camera.clone(),
            serde_json::json!({
                "dtype": if self.video { "video" } else { "image" },
                "shape": [h, w, 3],
                "names": ["height", "width", "channel"],
            }),
        );
        for c in &s.other_cameras {
            let (h, w) = c.image_hw;
            features.insert(
                c.key.clone(),
                serde_json::json!({ "dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channel"] }),
            );
        }
        for x in &s.extras {
            let dtype = match x.kind {
                ExtraKind::F32 => "float32",
                ExtraKind::I64 => "int64",
            };
            features.insert(x.name.clone(), serde_json::json!({ "dtype": dtype, "shape": [x.dim], "names": null }));
        }
        for (n, t) in [
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
        ] {
            features.insert(n.into(), scalar(t));
        }
        let info = serde_json::json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": null,
            "total_episodes": self.rows.len(),
            "total_frames": self.frames,
            "total_tasks": self.tasks.len(),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": s.fps,
            "splits": { "train": format!("0:{}", self.rows.len()) },
            "data_path": DATA_PATH,
            "video_path": if self.video { serde_json::Value::from(VIDEO_PATH) } else { serde_json::Value::Null },
            "features": features,
        });
        let st = serde_json::json!({ STATE: self.state.json(), ACTION: self.action.json() });
        // Tables first, info.json last: a reader that sees the new totals finds their files.
        parquet_io::write_tasks(&self.root.join("meta/tasks.parquet"), &self.tasks)?;
        let video = self.video.then_some(s.camera.as_str());
        parquet_io::write_episodes(
            &self.root.join("meta/episodes/chunk-000/file-000.parquet"),
            &self.rows,
            s.fps,
            video,
        )?;
        write_json(&self.root.join("meta/stats.json"), &st)?;
        write_json(&self.root.join("meta/info.json"), &info)
    }
}

/// Whether `png` is PNG bytes of `(height, width)`; else what it is.
fn png_of_size(png: &[u8], (h, w): (usize, usize)) -> std::result::Result<(), String> {
    match crate::read::png_size(png) {
        Some(wh) if wh == (w, h) => Ok(()),
        Some((fw, fh)) => Err(format!("is {fh} x {fw}, the dataset's {h} x {w}")),
        None => Err("is not PNG bytes".into()),
    }
}

/// Write through a temporary name and rename, so a reader never sees half a file.
fn write_json(p: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| DataError::file(p, e))?;
    let tmp = p.with_extension("json.tmp");
    std::fs::write(&tmp, text + "\n").map_err(|e| DataError::file(&tmp, e))?;
    std::fs::rename(&tmp, p).map_err(|e| DataError::file(p, e))
}
