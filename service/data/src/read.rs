//! Reading a LeRobotDataset v3: every defect named by file, row and column.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{read_rows, video, Cell};
use super::{
    DataError, Dataset, Episode, ExtraFeature, ExtraKind, ExtraValue, Feature, Frame, FrameImage, OtherCamera, Result,
    ACTION, IMAGES, STATE,
};

pub(super) fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::file(path, e))?;
    serde_json::from_str(&text).map_err(|e| DataError::file(path, format!("not JSON: {e}")))
}

pub(super) fn feature(info: &serde_json::Value, path: &Path, name: &str) -> Result<Option<Feature>> {
    match info.get("features").and_then(|f| f.get(name)) {
        None => Ok(None),
        Some(v) => serde_json::from_value(v.clone())
            .map(Some)
            .map_err(|e| DataError::file(path, format!("feature '{name}': {e}"))),
    }
}

/// The parquet files of `dir/<sub>/chunk-*/file-*.parquet`, in chunk then file order.
pub(super) fn shards(root: &Path, sub: &str) -> Result<Vec<PathBuf>> {
    let base = root.join(sub);
    let mut out = Vec::new();
    let chunks = std::fs::read_dir(&base).map_err(|e| DataError::file(&base, e))?;
    let mut chunk_dirs: Vec<PathBuf> = chunks.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
    chunk_dirs.sort();
    for c in chunk_dirs {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&c)
            .map_err(|e| DataError::file(&c, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
            .collect();
        files.sort();
        out.extend(files);
    }
    if out.is_empty() {
        return Err(DataError::file(&base, "no chunk-*/file-*.parquet files"));
    }
    Ok(out)
}

/// Which camera feature to read: `camera` if given, else the only image feature.
pub(super) fn pick_camera(
    info: &serde_json::Value,
    info_path: &Path,
    camera: Option<&str>,
) -> Result<(String, Feature)> {
    let cams: Vec<String> = info
        .get("features")
        .and_then(|f| f.as_object())
        .map(|f| f.keys().filter(|k| k.starts_with(IMAGES)).cloned().collect())
        .unwrap_or_default();
    let key = match camera {
        Some(c) => {
            let k = if c.starts_with(IMAGES) { c.to_string() } else { format!("{IMAGES}{c}") };
            if !cams.contains(&k) {
                return Err(DataError::file(info_path, format!("no camera feature '{k}' (the dataset has {cams:?})")));
            }
            k
        }
        None => match cams.as_slice() {
            [one] => one.clone(),
            [] => return Err(DataError::file(info_path, "no camera feature (observation.images.*)")),
            many => {
                return Err(DataError::file(info_path, format!("several cameras {many:?}: choose one with --camera")))
            }
        },
    };
    let f = feature(info, info_path, &key)?.ok_or_else(|| DataError::file(info_path, format!("no feature '{key}'")))?;
    match f.dtype.as_str() {
        "image" => {}
        "video" if video::ffmpeg_available() => {}
        "video" => return Err(video::missing(info_path, &key)),
        other => {
            return Err(DataError::file(
                info_path,
                format!("camera '{key}' has dtype '{other}', expected 'image' or 'video'"),
            ))
        }
    }
    if f.shape.len() != 3 || f.shape[2] != 3 {
        return Err(DataError::file(
            info_path,
            format!("camera '{key}' shape {:?}, expected [height, width, 3]", f.shape),
        ));
    }
    Ok((key, f))
}

pub(super) fn vector_dim(f: Option<Feature>, info_path: &Path, name: &str) -> Result<usize> {
    let f = f.ok_or_else(|| DataError::file(info_path, format!("no feature '{name}'")))?;
    if f.dtype != "float32" && f.dtype != "float64" {
        return Err(DataError::file(info_path, format!("feature '{name}' has dtype '{}', expected float32", f.dtype)));
    }
    match f.shape.as_slice() {
        [d] if *d > 0 => Ok(*d),
        s => Err(DataError::file(info_path, format!("feature '{name}' shape {s:?}, expected [dim]"))),
    }
}

/// Integer column `column` of row `r` of the table at `path`, or the error naming all three.
pub(super) fn int_at(row: &BTreeMap<String, Cell>, path: &Path, r: usize, column: &str) -> Result<i64> {
    row.get(column).and_then(Cell::as_i64).ok_or_else(|| DataError::at(path, r, column, "missing or not an integer"))
}

/// Width and height from a PNG's IHDR chunk, without decoding it.
pub(crate) fn png_size(bytes: &[u8]) -> Option<(usize, usize)> {
    if bytes.len() < 24 || &bytes[..8] != b"\x89PNG\r\n\x1a\n" || &bytes[12..16] != b"IHDR" {
        return None;
    }
    let w = u32::from_be_bytes(bytes[16..20].try_into().ok()?) as usize;
    let h = u32::from_be_bytes(bytes[20..24].try_into().ok()?) as usize;
    Some((w, h))
}

/// Read the dataset at `root`, with camera `camera` (a name like `top`, or the whole key),
/// or the only camera when `None`.
pub fn read(root: &Path, camera: Option<&str>) -> Result<Dataset> {
    read_with(root, camera, &[])
}

/// [`read`], and the extra features named in `extras` (float32 or int64, as `meta/info.json`
/// declares them; each must be there, in every row).
pub fn read_with(root: &Path, camera: Option<&str>, extras: &[&str]) -> Result<Dataset> {
    read_cameras(root, camera, extras, &[])
}

/// [`read_with`], and the PNG bytes of the image features `others` (names like `camera`, or
/// whole keys): each must be an `image` feature of `[height, width, 3]`; a row may hold a
/// null image there ([`Frame::other_images`] `None`), never one of another size.
pub fn read_cameras(root: &Path, camera: Option<&str>, extras: &[&str], others: &[&str]) -> Result<Dataset> {
    let info_path = root.join("meta/info.json");
    let info = read_json(&info_path)?;
    let version = info.get("codebase_version").and_then(|v| v.as_str()).unwrap_or("");
    if !version.starts_with("v3.") {
        return Err(DataError::file(
            &info_path,
            format!("codebase_version '{version}': lmoe reads LeRobotDataset v3 (convert v2.1 with LeRobot's convert_dataset_v21_to_v30)"),
        ));
    }
    let fps = info.get("fps").and_then(|v| v.as_f64()).unwrap_or(0.0);
    let state_dim = vector_dim(feature(&info, &info_path, STATE)?, &info_path, STATE)?;
    let action_dim = vector_dim(feature(&info, &info_path, ACTION)?, &info_path, ACTION)?;
    let (cam_key, cam) = pick_camera(&info, &info_path, camera)?;
    let image_hw = (cam.shape[0], cam.shape[1]);
    let is_video = cam.dtype == "video";
    let extras = extras
        .iter()
        .map(|&name| {
            let f = feature(&info, &info_path, name)?
                .ok_or_else(|| DataError::file(&info_path, format!("no feature '{name}'")))?;
            let kind = match f.dtype.as_str() {
                "float32" => ExtraKind::F32,
                "int64" => ExtraKind::I64,
                d => return Err(DataError::file(&info_path, format!("feature '{name}' is {d}, not float32 or int64"))),
            };
            Ok(ExtraFeature { name: name.to_string(), kind, dim: f.shape.iter().product() })
        })
        .collect::<Result<Vec<_>>>()?;
    let other_cameras = others
        .iter()
        .map(|&name| {
            let key = if name.starts_with(IMAGES) { name.to_string() } else { format!("{IMAGES}{name}") };
            let f = feature(&info, &info_path, &key)?
                .ok_or_else(|| DataError::file(&info_path, format!("no camera feature '{key}'")))?;
            match (f.dtype.as_str(), f.shape.as_slice()) {
                ("image", [h, w, 3]) => Ok(OtherCamera { key, image_hw: (*h, *w) }),
                (d, s) => Err(DataError::file(
                    &info_path,
                    format!(
                        "camera '{key}' is {d} of shape {s:?}; lmoe reads other cameras as image [height, width, 3]"
                    ),
                )),
            }
        })
        .collect::<Result<Vec<_>>>()?;
    let video_path = match info.get("video_path").and_then(|v| v.as_str()) {
        Some(t) => t.to_string(),
        None if is_video => {
            return Err(DataError::file(&info_path, format!("camera '{cam_key}' is video, but there is no video_path")))
        }
        None => String::new(),
    };
    if is_video && fps <= 0.0 {
        return Err(DataError::file(&info_path, "a video camera needs a positive fps"));
    }

    // Tasks: text by task_index. pandas writes the text as the index column ("task", or
    // "__index_level_0__" when the index has no name).
    let tasks_path = root.join("meta/tasks.parquet");
    let mut tasks: BTreeMap<i64, String> = BTreeMap::new();
    for (r, row) in read_rows(&tasks_path)?.into_iter().enumerate() {
        let idx = int_at(&row, &tasks_path, r, "task_index")?;
        let text = row
            .get("task")
            .or_else(|| row.get("__index_level_0__"))
            .and_then(Cell::as_str)
            .ok_or_else(|| DataError::at(&tasks_path, r, "task", "missing or not text"))?;
        tasks.insert(idx, text.to_string());
    }

    // Episodes: their lengths, to find empty ones and check the frame counts, and for a
    // video camera where their frames are.
    let mut lengths: BTreeMap<i64, (usize, PathBuf, usize)> = BTreeMap::new();
    let mut videos: BTreeMap<i64, (PathBuf, usize)> = BTreeMap::new();
    for p in shards(root, "meta/episodes")? {
        for (r, row) in read_rows(&p)?.into_iter().enumerate() {
            let ep = int_at(&row, &p, r, "episode_index")?;
            let len = int_at(&row, &p, r, "length")?;
            if len <= 0 {
                return Err(DataError::at(&p, r, "length", format!("episode {ep} is empty ({len} frames)")));
            }
            lengths.insert(ep, (len as usize, p.clone(), r));
            if is_video {
                videos.insert(ep, video_location(root, &video_path, &cam_key, &row, &p, r, fps)?);
            }
        }
    }

    // Frames.
    let img_col = cam_key.as_str();
    let mut by_episode: BTreeMap<i64, Vec<(i64, i64, Frame)>> = BTreeMap::new();
    for p in shards(root, "data")? {
        for (r, row) in read_rows(&p)?.into_iter().enumerate() {
            let vector = |c: &str, dim: usize| -> Result<Vec<f32>> {
                let v = row
                    .get(c)
                    .and_then(Cell::as_f32s)
                    .ok_or_else(|| DataError::at(&p, r, c, "missing or not a list of numbers"))?;
                if v.len() != dim {
                    return Err(DataError::at(&p, r, c, format!("{} values, expected {dim}", v.len())));
                }
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return Err(DataError::at(&p, r, c, format!("non-finite value {} at index {i}", v[i])));
                }
                Ok(v)
            };
            let int = |c: &str| int_at(&row, &p, r, c);
            let (ep, fi, ti) = (int("episode_index")?, int("frame_index")?, int("task_index")?);
            let state = vector(STATE, state_dim)?;
            let action = vector(ACTION, action_dim)?;
            let image = if is_video {
                let (file, first) = videos.get(&ep).ok_or_else(|| {
                    DataError::file(
                        root.join("meta/episodes"),
                        format!("episode {ep} has frames in data/ but no entry"),
                    )
                })?;
                let fi = usize::try_from(fi).map_err(|_| DataError::at(&p, r, "frame_index", "negative"))?;
                FrameImage::Video { file: file.clone(), index: first + fi }
            } else {
                let png = row
                    .get(img_col)
                    .and_then(Cell::image_bytes)
                    .ok_or_else(|| DataError::at(&p, r, img_col, "missing, or not an image struct with PNG bytes"))?
                    .to_vec();
                match png_size(&png) {
                    Some((w, h)) if (h, w) == image_hw => {}
                    Some((w, h)) => {
                        return Err(DataError::at(
                            &p,
                            r,
                            img_col,
                            format!("frame is {h} x {w}, the feature says {} x {}", image_hw.0, image_hw.1),
                        ))
                    }
                    None => return Err(DataError::at(&p, r, img_col, "not PNG bytes")),
                }
                FrameImage::Png(png)
            };
            if !tasks.contains_key(&ti) {
                return Err(DataError::at(&p, r, "task_index", format!("task {ti} is not in meta/tasks.parquet")));
            }
            let extra = extras
                .iter()
                .map(|x| {
                    let cell = row.get(&x.name).ok_or_else(|| DataError::at(&p, r, &x.name, "missing"))?;
                    let v = match x.kind {
                        ExtraKind::F32 => {
                            cell.as_f32s().or_else(|| cell.as_f64().map(|v| vec![v as f32])).map(ExtraValue::F32)
                        }
                        ExtraKind::I64 => cell.as_i64s().map(ExtraValue::I64),
                    };
                    let n = match &v {
                        Some(ExtraValue::F32(v)) => v.len(),
                        Some(ExtraValue::I64(v)) => v.len(),
                        None => return Err(DataError::at(&p, r, &x.name, format!("not {:?} values", x.kind))),
                    };
                    if n != x.dim {
                        return Err(DataError::at(&p, r, &x.name, format!("{n} values, expected {}", x.dim)));
                    }
                    Ok(v.expect("matched above"))
                })
                .collect::<Result<Vec<_>>>()?;
            let other_images = other_cameras
                .iter()
                .map(|c| match row.get(&c.key) {
                    None => Err(DataError::at(&p, r, &c.key, "missing")),
                    Some(Cell::Null) => Ok(None),
                    Some(cell) => {
                        let png = cell.image_bytes().ok_or_else(|| {
                            DataError::at(&p, r, &c.key, "not a null or an image struct with PNG bytes")
                        })?;
                        match png_size(png) {
                            Some((w, h)) if (h, w) == c.image_hw => Ok(Some(png.to_vec())),
                            Some((w, h)) => Err(DataError::at(
                                &p,
                                r,
                                &c.key,
                                format!("frame is {h} x {w}, the feature says {} x {}", c.image_hw.0, c.image_hw.1),
                            )),
                            None => Err(DataError::at(&p, r, &c.key, "not PNG bytes")),
                        }
                    }
                })
                .collect::<Result<Vec<_>>>()?;
            by_episode.entry(ep).or_default().push((fi, ti, Frame { state, action, image, extra, other_images }));
        }
    }
    let mut episodes = Vec::with_capacity(lengths.len());
    for (ep, (len, p, r)) in &lengths {
        let mut frames = by_episode.remove(ep).unwrap_or_default();
        if frames.len() != *len {
            return Err(DataError::at(
                p,
                *r,
                "length",
                format!("episode {ep}: {len} frames listed, {} in data/", frames.len()),
            ));
        }
        frames.sort_by_key(|f| f.0);
        let ti = frames[0].1;
        let task = tasks.get(&ti).cloned().unwrap_or_default();
        episodes.push(Episode { index: *ep as usize, task, frames: frames.into_iter().map(|f| f.2).collect() });
    }
    if let Some(ep) = by_episode.keys().next() {
        return Err(DataError::file(
            root.join("meta/episodes"),
            format!("episode {ep} has frames in data/ but no entry"),
        ));
    }
    if episodes.is_empty() {
        return Err(DataError::file(root, "no episodes"));
    }
    Ok(Dataset { fps, camera: cam_key, image_hw, state_dim, action_dim, extras, other_cameras, episodes })
}

/// An episode's video file and first frame in it, from its `videos/<camera>/*` columns.
pub(super) fn video_location(
    root: &Path,
    template: &str,
    camera: &str,
    row: &BTreeMap<String, Cell>,
    p: &Path,
    r: usize,
    fps: f64,
) -> Result<(PathBuf, usize)> {
    let col = |c: &str| format!("videos/{camera}/{c}");
    let chunk = int_at(row, p, r, &col("chunk_index"))?;
    let file = int_at(row, p, r, &col("file_index"))?;
    let from_col = col("from_timestamp");
    let from = match row.get(&from_col) {
        Some(Cell::Float(v)) => *v,
        Some(Cell::Int(v)) => *v as f64,
        _ => return Err(DataError::at(p, r, &from_col, "missing or not a number")),
    };
    if !from.is_finite() || from < 0.0 {
        return Err(DataError::at(p, r, &from_col, format!("{from} is not a time in the file")));
    }
    let rel = template
        .replace("{video_key}", camera)
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"));
    let path = root.join(rel);
    if !path.is_file() {
        return Err(DataError::at(p, r, &col("file_index"), format!("video file {} not found", path.display())));
    }
    Ok((path, (from * fps).round() as usize))
}
