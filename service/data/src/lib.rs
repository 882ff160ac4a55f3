//! Demonstrations in the LeRobotDataset v3 layout, the format robot-learning users already
//! record with LeRobot:
//!
//! ```text
//! meta/info.json         features (dtype, shape), fps, path templates, totals
//! meta/stats.json        per-feature min / max / mean / std / count
//! meta/tasks.parquet     task_index and the task's text
//! meta/episodes/chunk-000/file-000.parquet   episode_index, tasks, length, row ranges
//! data/chunk-000/file-000.parquet            one row per frame
//! ```
//!
//! [`read`] loads a dataset's proprio (`observation.state`), actions (`action`), task text
//! and one camera's frames (`observation.images.<camera>`: PNG bytes stored in the parquet,
//! or frames of `videos/<camera>/chunk-*/file-*.mp4` that [`Dataset::episode_pixels`]
//! decodes through an `ffmpeg` subprocess, [`video`]); every defect is a [`DataError`]
//! naming the file, row and column. [`write`] and [`write_video`] write the same layout
//! (the simulator records its demonstrations with them). Nothing here knows tensors or the
//! policy.

use std::path::PathBuf;

mod read;

pub use read::{read, read_cameras, read_with};

mod parquet_io;
pub mod video;
mod write;

pub use parquet_io::{read_rows, Cell};
pub use write::{write, write_video, Writer, CODEBASE_VERSION, VIDEO_PATH};

/// A defect in a dataset, located as precisely as it is known.
#[derive(Debug, thiserror::Error)]
#[error("{}{}{}: {reason}", path.display(), row.map(|r| format!(" row {r}")).unwrap_or_default(), column.as_ref().map(|c| format!(" column '{c}'")).unwrap_or_default())]
pub struct DataError {
    pub path: PathBuf,
    pub row: Option<usize>,
    pub column: Option<String>,
    pub reason: String,
}

impl DataError {
    pub fn file(path: impl Into<PathBuf>, reason: impl std::fmt::Display) -> Self {
        Self { path: path.into(), row: None, column: None, reason: reason.to_string() }
    }
    pub fn at(path: impl Into<PathBuf>, row: usize, column: &str, reason: impl std::fmt::Display) -> Self {
        Self { path: path.into(), row: Some(row), column: Some(column.to_string()), reason: reason.to_string() }
    }
    pub fn column(path: impl Into<PathBuf>, column: &str, reason: impl std::fmt::Display) -> Self {
        Self { path: path.into(), row: None, column: Some(column.to_string()), reason: reason.to_string() }
    }
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;

/// The proprio feature.
pub const STATE: &str = "observation.state";
/// The action feature.
pub const ACTION: &str = "action";
/// Prefix of camera features.
pub const IMAGES: &str = "observation.images.";

/// One feature of `meta/info.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Feature {
    pub dtype: String,
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: serde_json::Value,
}

/// Where a frame's image is.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameImage {
    /// PNG bytes stored in the parquet (dtype `image`).
    Png(Vec<u8>),
    /// Frame `index` of a video file (dtype `video`), decoded when asked for
    /// ([`Dataset::episode_pixels`]).
    Video { file: PathBuf, index: usize },
}

/// One frame of an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Raw proprio (`observation.state`).
    pub state: Vec<f32>,
    /// Raw action (`action`).
    pub action: Vec<f32>,
    /// The camera's frame.
    pub image: FrameImage,
    /// The values of the dataset's [`Dataset::extras`], in their order.
    pub extra: Vec<ExtraValue>,
    /// PNG bytes of each of the dataset's [`Dataset::other_cameras`], in their order; `None`
    /// where that camera had no frame for this row (a null image in the parquet).
    pub other_images: Vec<Option<Vec<u8>>>,
}

/// A camera feature besides the dataset's own camera, kept as PNG bytes (dtype `image`) and
/// never decoded by lmoe: a recording's other camera streams, for other models.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OtherCamera {
    /// The whole feature key (`observation.images.<name>`).
    pub key: String,
    /// Its frames' height and width.
    pub image_hw: (usize, usize),
}

/// A per-frame feature beyond state, action and the camera, such as a recording's
/// (`lmoe.chunk`, `lmoe.noise_seed`): `dim` values of one kind per frame, stored as a
/// scalar column when `dim` is 1 and a list otherwise (as pyarrow writes LeRobot's).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExtraFeature {
    pub name: String,
    pub kind: ExtraKind,
    pub dim: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExtraKind {
    F32,
    I64,
}

/// One frame's values of an [`ExtraFeature`].
#[derive(Debug, Clone, PartialEq)]
pub enum ExtraValue {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

/// A frame's pixels as a trainer reads them.
#[derive(Debug, Clone, PartialEq)]
pub enum Pixels<'a> {
    /// PNG bytes, to decode.
    Png(&'a [u8]),
    /// Decoded RGB, `h x w x 3`, the dataset's `image_hw`.
    Rgb(Vec<u8>),
}

/// One episode: its task's text and its frames in `frame_index` order.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub index: usize,
    pub task: String,
    pub frames: Vec<Frame>,
}

/// A dataset as lmoe trains on it: one camera, proprio, actions and task text.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub fps: f64,
    /// The camera (`observation.images.<camera>`).
    pub camera: String,
    /// Frame height and width of that camera.
    pub image_hw: (usize, usize),
    pub state_dim: usize,
    pub action_dim: usize,
    /// Extra per-frame features: written by [`write`] and [`Writer`], read by [`read_with`].
    pub extras: Vec<ExtraFeature>,
    /// Camera features beyond `camera`: written by [`write`] and [`Writer`], read by
    /// [`read_cameras`].
    pub other_cameras: Vec<OtherCamera>,
    pub episodes: Vec<Episode>,
}

impl Dataset {
    pub fn frames(&self) -> usize {
        self.episodes.iter().map(|e| e.frames.len()).sum()
    }

    /// Episode `e`'s frames in order: PNG bytes as stored, video frames decoded (one
    /// ffmpeg run per stretch of consecutive frames of one file).
    pub fn episode_pixels(&self, e: usize) -> Result<Vec<Pixels<'_>>> {
        let ep = self.episodes.get(e).ok_or_else(|| DataError::file("", format!("no episode {e}")))?;
        let mut out = Vec::with_capacity(ep.frames.len());
        let mut i = 0;
        while i < ep.frames.len() {
            match &ep.frames[i].image {
                FrameImage::Png(b) => {
                    out.push(Pixels::Png(b));
                    i += 1;
                }
                FrameImage::Video { file, index } => {
                    let run = ep.frames[i..]
                        .iter()
                        .enumerate()
                        .take_while(|(j, f)| {
                            matches!(&f.image, FrameImage::Video { file: g, index: k } if g == file && *k == index + j)
                        })
                        .count();
                    let frames = video::decode(file, self.fps, *index, run, self.image_hw)?;
                    out.extend(frames.into_iter().map(Pixels::Rgb));
                    i += run;
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn png(w: u32, h: u32, seed: u8) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([seed, x as u8 * 20, y as u8 * 30]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).expect("encode png");
        out.into_inner()
    }

    fn sample() -> Dataset {
        let frame = |e: usize, t: usize| Frame {
            state: vec![e as f32, t as f32 * 0.5, -1.25],
            action: vec![t as f32, 0.1 * e as f32],
            image: FrameImage::Png(png(6, 4, (10 * e + t) as u8)),
            extra: Vec::new(),
            other_images: Vec::new(),
        };
        Dataset {
            fps: 10.0,
            camera: "observation.images.top".into(),
            image_hw: (4, 6),
            state_dim: 3,
            action_dim: 2,
            extras: Vec::new(),
            other_cameras: Vec::new(),
            episodes: vec![
                Episode {
                    index: 0,
                    task: "push the red block left".into(),
                    frames: (0..3).map(|t| frame(0, t)).collect(),
                },
                Episode {
                    index: 1,
                    task: "push the blue block right".into(),
                    frames: (0..2).map(|t| frame(1, t)).collect(),
                },
                Episode {
                    index: 2,
                    task: "push the red block left".into(),
                    frames: (0..4).map(|t| frame(2, t)).collect(),
                },
            ],
        }
    }

    struct Tmp(PathBuf);
    impl Tmp {
        fn new(tag: &str) -> Self {
            let p = std::env::temp_dir().join(format!("lmoe-data-{tag}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&p);
            Self(p)
        }
    }
    impl Drop for Tmp {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn edit_info(root: &Path, f: impl Fn(&mut serde_json::Value)) {
        let p = root.join("meta/info.json");
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        f(&mut v);
        std::fs::write(&p, v.to_string()).unwrap();
    }

    fn err_of(ds: &Dataset, tag: &str, edit: impl Fn(&Path)) -> String {
        let t = Tmp::new(tag);
        write::write_unchecked(&t.0, ds).unwrap();
        edit(&t.0);
        read(&t.0, None).err().map(|e| e.to_string()).unwrap_or_else(|| panic!("{tag}: read accepted a defect"))
    }

    #[test]
    fn written_datasets_read_back_exactly() {
        let t = Tmp::new("roundtrip");
        let ds = sample();
        write(&t.0, &ds).unwrap();
        assert_eq!(read(&t.0, None).unwrap(), ds);
        assert_eq!(read(&t.0, Some("top")).unwrap(), ds);
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(t.0.join("meta/info.json")).unwrap()).unwrap();
        assert_eq!(info["codebase_version"], "v3.0");
        assert_eq!(info["total_frames"], 9);
        assert_eq!(info["total_tasks"], 2);
        let stats: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(t.0.join("meta/stats.json")).unwrap()).unwrap();
        assert_eq!(stats[STATE]["max"][1], 1.5);
        let e = read(&t.0, Some("wrist")).unwrap_err().to_string();
        assert!(e.contains("no camera feature 'observation.images.wrist'"), "{e}");
    }

    #[test]
    fn each_class_of_bad_data_is_refused_by_name() {
        let ds = sample();
        // Wrong dimensions: the info says 3 state values, a row holds 2.
        let mut bad = ds.clone();
        bad.episodes[1].frames[1].state.pop();
        let e = err_of(&bad, "dims", |_| {});
        assert!(
            e.contains("data/chunk-000/file-000.parquet row 4 column 'observation.state': 2 values, expected 3"),
            "{e}"
        );
        // NaN.
        let mut bad = ds.clone();
        bad.episodes[0].frames[2].action[1] = f32::NAN;
        let e = err_of(&bad, "nan", |_| {});
        assert!(e.contains("row 2 column 'action': non-finite value NaN at index 1"), "{e}");
        // Empty episode.
        let mut bad = ds.clone();
        bad.episodes[1].frames.clear();
        let e = err_of(&bad, "empty", |_| {});
        assert!(
            e.contains("meta/episodes/chunk-000/file-000.parquet row 1 column 'length': episode 1 is empty"),
            "{e}"
        );
        // Camera size: the feature says 4 x 6, a frame is 5 x 6.
        let mut bad = ds.clone();
        bad.episodes[2].frames[0].image = FrameImage::Png(png(6, 5, 1));
        let e = err_of(&bad, "camera", |_| {});
        assert!(e.contains("row 5 column 'observation.images.top': frame is 5 x 6, the feature says 4 x 6"), "{e}");
        // Missing column: a data file without `action`.
        let e = err_of(&ds, "missing", |root| {
            let p = root.join("data/chunk-000/file-000.parquet");
            parquet_io::write_without(&p, &ds, crate::ACTION).unwrap();
        });
        assert!(e.contains("row 0 column 'action': missing"), "{e}");
        // A feature the info lacks, another format version.
        let e = err_of(&ds, "nofeature", |r| {
            edit_info(r, |v| {
                v["features"].as_object_mut().unwrap().remove(STATE);
            })
        });
        assert!(e.contains("meta/info.json: no feature 'observation.state'"), "{e}");
        let e = err_of(&ds, "v21", |r| edit_info(r, |v| v["codebase_version"] = "v2.1".into()));
        assert!(e.contains("codebase_version 'v2.1'"), "{e}");
        // Not parquet at all.
        let e = err_of(&ds, "garbage", |root| std::fs::write(root.join("meta/tasks.parquet"), b"not a table").unwrap());
        assert!(e.contains("meta/tasks.parquet: not parquet"), "{e}");
    }

    /// Whether ffmpeg runs; without it a video test skips, unless `LMOE_REQUIRE_FFMPEG` is
    /// set (CI), where it fails.
    fn have_ffmpeg(test: &str) -> bool {
        if video::ffmpeg_available() {
            return true;
        }
        let ffmpeg = video::ffmpeg();
        assert!(
            std::env::var_os("LMOE_REQUIRE_FFMPEG").is_none(),
            "{test}: LMOE_REQUIRE_FFMPEG is set, but '{}' does not run",
            ffmpeg.display()
        );
        eprintln!("{test}: skipped, '{}' does not run (set {} to an ffmpeg)", ffmpeg.display(), video::FFMPEG_ENV);
        false
    }

    #[test]
    fn video_datasets_read_back_exactly_and_bad_videos_are_refused_by_name() {
        if !have_ffmpeg("video round trip") {
            return;
        }
        let t = Tmp::new("video");
        let ds = sample();
        write_video(&t.0, &ds).unwrap();
        let file = t.0.join("videos/observation.images.top/chunk-000/file-000.mp4");
        assert!(file.is_file(), "the episodes' video file");
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(t.0.join("meta/info.json")).unwrap()).unwrap();
        assert_eq!(info["features"]["observation.images.top"]["dtype"], "video");
        let got = read(&t.0, None).unwrap();
        assert_eq!((got.fps, got.image_hw, got.state_dim, got.action_dim), (ds.fps, ds.image_hw, 3, 2));
        // Episodes lie back to back in the one file; every frame decodes to the pixels it
        // was recorded from (the writer's encoding is lossless).
        let mut next = 0;
        for (e, (g, want)) in got.episodes.iter().zip(&ds.episodes).enumerate() {
            assert_eq!((g.index, &g.task, g.frames.len()), (want.index, &want.task, want.frames.len()));
            let pixels = got.episode_pixels(e).unwrap();
            for ((gf, wf), px) in g.frames.iter().zip(&want.frames).zip(&pixels) {
                assert_eq!((&gf.state, &gf.action), (&wf.state, &wf.action));
                assert_eq!(gf.image, FrameImage::Video { file: file.clone(), index: next });
                next += 1;
                let FrameImage::Png(png) = &wf.image else { unreachable!("the sample is PNG") };
                let rgb = image::load_from_memory(png).unwrap().to_rgb8().into_raw();
                assert_eq!(px, &Pixels::Rgb(rgb), "episode {e}: a decoded frame differs from the recorded one");
            }
        }
        // The camera's size in the info differs from the video's: decoding refuses it,
        // naming the file.
        edit_info(&t.0, |v| v["features"]["observation.images.top"]["shape"] = serde_json::json!([4, 8, 3]));
        let e = read(&t.0, None).unwrap().episode_pixels(1).unwrap_err().to_string();
        assert!(e.contains("file-000.mp4") && e.contains("not 2 frames of 4 x 8 RGB"), "{e}");
        edit_info(&t.0, |v| v["features"]["observation.images.top"]["shape"] = serde_json::json!([4, 6, 3]));
        // The video file is gone: refused at read, naming the episode row and column.
        std::fs::remove_file(&file).unwrap();
        let e = read(&t.0, None).unwrap_err().to_string();
        assert!(
            e.contains(
                "meta/episodes/chunk-000/file-000.parquet row 0 column 'videos/observation.images.top/file_index'"
            ) && e.contains("not found"),
            "{e}"
        );
        // Not a video: ffmpeg's own message, on one line, naming the file.
        std::fs::write(&file, b"not a video").unwrap();
        let e = read(&t.0, None).unwrap().episode_pixels(0).unwrap_err().to_string();
        assert!(e.contains("file-000.mp4: ffmpeg could not decode it") && !e.contains('\n'), "{e}");
    }

    /// The sample with two extra features: a float32 vector and an int64 scalar.
    fn with_extras() -> Dataset {
        let mut ds = sample();
        ds.extras = vec![
            ExtraFeature { name: "lmoe.chunk".into(), kind: ExtraKind::F32, dim: 4 },
            ExtraFeature { name: "lmoe.noise_seed".into(), kind: ExtraKind::I64, dim: 1 },
            ExtraFeature { name: "lmoe.experts".into(), kind: ExtraKind::I64, dim: 2 },
        ];
        for (e, ep) in ds.episodes.iter_mut().enumerate() {
            for (t, f) in ep.frames.iter_mut().enumerate() {
                f.extra = vec![
                    ExtraValue::F32(vec![e as f32, t as f32, -0.5, 1e-7]),
                    ExtraValue::I64(vec![u64::MAX as i64 - (e * 10 + t) as i64]),
                    ExtraValue::I64(vec![e as i64, t as i64]),
                ];
            }
        }
        ds
    }

    #[test]
    fn appends_and_extra_features_read_back_exactly() {
        let t = Tmp::new("append");
        let ds = with_extras();
        let mut w = Writer::create(&t.0, &ds, false).unwrap();
        let names = ["lmoe.chunk", "lmoe.noise_seed", "lmoe.experts"];
        // After each append the dataset on disk is complete: it reads back as the
        // episodes appended so far, in three data files.
        for k in 0..ds.episodes.len() {
            w.append(&ds.episodes[k..k + 1]).unwrap();
            let got = read_with(&t.0, None, &names).unwrap();
            assert_eq!(got.episodes, ds.episodes[..=k].to_vec(), "after append {k}");
            assert_eq!(got.extras, ds.extras);
        }
        assert_eq!((w.episodes(), w.frames()), (3, 9));
        assert!(t.0.join("data/chunk-000/file-002.parquet").is_file());
        // Without asking for them, the extras are not read; the rest is the same.
        let plain = read(&t.0, None).unwrap();
        assert!(plain.extras.is_empty() && plain.episodes[1].frames[0].extra.is_empty());
        // The global index runs on across files.
        let rows = read_rows(&t.0.join("data/chunk-000/file-002.parquet")).unwrap();
        assert_eq!(rows[0]["index"], Cell::Int(5));
        // A frame whose extras do not fit the dataset is refused before anything is written.
        let mut bad = ds.episodes[0].clone();
        bad.index = 7;
        bad.frames[1].extra[0] = ExtraValue::F32(vec![1.0]);
        let e = w.append(&[bad]).unwrap_err().to_string();
        assert!(e.contains("episode 7: frame 1: 'lmoe.chunk' is not 4 F32 values"), "{e}");
        let e = w.append(&ds.episodes[..1]).unwrap_err().to_string();
        assert!(e.contains("episode 0: its index is already in the dataset"), "{e}");
        assert!(!t.0.join("data/chunk-000/file-003.parquet").exists());
        let e = read_with(&t.0, None, &["lmoe.missing"]).unwrap_err().to_string();
        assert!(e.contains("no feature 'lmoe.missing'"), "{e}");
    }

    #[test]
    fn other_cameras_read_back_exactly_with_their_nulls() {
        let t = Tmp::new("others");
        let mut ds = sample();
        ds.other_cameras = vec![
            OtherCamera { key: "observation.images.frames.wrist".into(), image_hw: (3, 5) },
            OtherCamera { key: "observation.images.frames".into(), image_hw: (4, 6) },
        ];
        for (e, ep) in ds.episodes.iter_mut().enumerate() {
            for (k, f) in ep.frames.iter_mut().enumerate() {
                // The wrist has no frame for the first row of each episode.
                let wrist = (k > 0).then(|| png(5, 3, (e * 7 + k) as u8));
                f.other_images = vec![wrist, Some(png(6, 4, 200 - k as u8))];
            }
        }
        write(&t.0, &ds).unwrap();
        let both = ["frames.wrist", "observation.images.frames"];
        assert_eq!(read_cameras(&t.0, Some("top"), &[], &both).unwrap(), ds);
        // Not asked for, they are not read; the dataset's own camera must then be named.
        let plain = read(&t.0, Some("top")).unwrap();
        assert!(plain.other_cameras.is_empty() && plain.episodes[0].frames[1].other_images.is_empty());
        let e = read(&t.0, None).unwrap_err().to_string();
        assert!(e.contains("several cameras"), "{e}");
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(t.0.join("meta/info.json")).unwrap()).unwrap();
        assert_eq!(info["features"]["observation.images.frames.wrist"]["shape"], serde_json::json!([3, 5, 3]));
        // A camera read as the dataset's own may not hold nulls.
        let e = read(&t.0, Some("frames.wrist")).unwrap_err().to_string();
        assert!(e.contains("observation.images.frames.wrist") && e.contains("missing"), "{e}");
        // An image of another size than its camera's, or a row without every camera, is
        // refused before anything is written.
        let mut w = Writer::create(&t.0.join("more"), &ds, false).unwrap();
        let mut bad = ds.episodes[0].clone();
        bad.frames[2].other_images[0] = Some(png(6, 4, 1));
        let e = w.append(&[bad]).unwrap_err().to_string();
        assert!(e.contains("frame 2: 'observation.images.frames.wrist' is 4 x 6, the dataset's 3 x 5"), "{e}");
        let mut bad = ds.episodes[0].clone();
        bad.frames[1].other_images.pop();
        let e = w.append(&[bad]).unwrap_err().to_string();
        assert!(e.contains("frame 1: 1 other camera images, the dataset has 2"), "{e}");
        let mut bad = ds.episodes[0].clone();
        bad.frames[0].image = FrameImage::Png(png(5, 3, 1));
        let e = w.append(&[bad]).unwrap_err().to_string();
        assert!(e.contains("frame 0: the image is 3 x 5, the dataset's 4 x 6"), "{e}");
        assert_eq!(w.frames(), 0);
        let e = read_cameras(&t.0, Some("top"), &[], &["side"]).unwrap_err().to_string();
        assert!(e.contains("no camera feature 'observation.images.side'"), "{e}");
    }

    #[test]
    fn video_appends_write_one_video_file_each() {
        if !have_ffmpeg("video appends") {
            return;
        }
        let t = Tmp::new("video-append");
        let ds = sample();
        let mut w = Writer::create(&t.0, &ds, true).unwrap();
        w.append(&ds.episodes[..2]).unwrap();
        w.append(&ds.episodes[2..]).unwrap();
        let got = read(&t.0, None).unwrap();
        let file = |k: usize| t.0.join(format!("videos/observation.images.top/chunk-000/file-{k:03}.mp4"));
        assert_eq!(got.episodes[1].frames[0].image, FrameImage::Video { file: file(0), index: 3 });
        assert_eq!(got.episodes[2].frames[1].image, FrameImage::Video { file: file(1), index: 1 });
        let pixels = got.episode_pixels(2).unwrap();
        let FrameImage::Png(png) = &ds.episodes[2].frames[3].image else { unreachable!() };
        assert_eq!(pixels[3], Pixels::Rgb(image::load_from_memory(png).unwrap().to_rgb8().into_raw()));
    }
}
