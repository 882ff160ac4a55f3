//! What a recording holds: its columns, the extra features and the sidecar
//! `meta/lmoe_recording.json`, and how one answered request becomes a dataset row.

use std::path::Path;

use anyhow::{Context, Result};
use lmoe_data::{ExtraFeature, ExtraKind, ExtraValue, Frame, FrameImage};
use serde::{Deserialize, Serialize};

/// The camera feature of a recording.
pub const CAMERA: &str = "observation.images.camera";
/// The sidecar with what a replay needs beyond the rows.
pub const SIDECAR: &str = "meta/lmoe_recording.json";
/// Extra features, in this order: the whole chunk (row-major), the noise seed, the
/// checkpoint's version and content hash (u64 bits as int64), the request id, the frame's
/// sequence number, the nine wire stamps (`StageStamps::NAMES`) and the expert of each
/// DDIM step.
pub const CHUNK: &str = "lmoe.chunk";
pub const NOISE_SEED: &str = "lmoe.noise_seed";
pub const VERSION: &str = "lmoe.checkpoint_version";
pub const HASH: &str = "lmoe.checkpoint_hash";
pub const REQUEST_ID: &str = "lmoe.request_id";
pub const FRAME_SEQUENCE: &str = "lmoe.frame_sequence";
pub const STAMPS: &str = "lmoe.stamps_ns";
pub const EXPERTS: &str = "lmoe.experts";
pub const EXTRAS: [&str; 8] = [CHUNK, NOISE_SEED, VERSION, HASH, REQUEST_ID, FRAME_SEQUENCE, STAMPS, EXPERTS];
/// With several camera streams: each recorded stream's frame sequence (0: none yet), in the
/// sidecar's `streams` order.
pub const STREAM_SEQUENCES: &str = "lmoe.stream_sequences";

/// The image feature of camera stream `camera` (`""`: the default stream `NS/frames`):
/// `observation.images.frames` and `observation.images.frames.<camera>`, after the streams'
/// service names, so no camera name can collide with the model's `camera` column.
pub fn stream_feature(camera: &str) -> String {
    match camera {
        "" => "observation.images.frames".into(),
        c => format!("observation.images.frames.{c}"),
    }
}

/// One camera stream's newest frame when a request was taken.
pub struct StreamFrame {
    /// Packed RGB8, `width * height * 3` bytes.
    pub rgb: Vec<u8>,
    pub width: usize,
    pub height: usize,
    pub sequence: u64,
}

/// What the server knows of one answered request.
pub struct Observation {
    /// Packed RGB8, `width * height * 3` bytes.
    pub rgb: Vec<u8>,
    pub width: usize,
    pub height: usize,
    pub proprio: Vec<f32>,
    pub instruction: String,
    pub noise_seed: u64,
    /// Each followed stream's newest frame, in [`super::Recorder::streams`] order (empty when only
    /// the default stream is followed).
    pub streams: Vec<Option<StreamFrame>>,
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    pub experts: Vec<u32>,
    pub version: u64,
    pub hash: u64,
    pub request_id: u64,
    pub frame_sequence: u64,
    pub stamps: [u64; 9],
}

/// One checkpoint version that served while recording, and the `--checkpoint` argument
/// that loads it again.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CheckpointEntry {
    pub version: u64,
    /// Content hash (16 hex digits).
    pub hash: String,
    pub checkpoint: String,
}

/// `meta/lmoe_recording.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sidecar {
    pub namespace: String,
    /// `--backbone`, `--backbone-precision`, `--heads-precision` and `--device` of the
    /// recording server.
    pub backbone: String,
    pub backbone_precision: String,
    /// `f32` in recordings from before `--heads-precision` existed.
    #[serde(default = "f32_name")]
    pub heads_precision: String,
    pub device: String,
    pub checkpoints: Vec<CheckpointEntry>,
    pub rows: u64,
    /// Records dropped because the encoder was behind.
    pub dropped: u64,
    /// Why recording stopped before the server did (a bound, a shape change), if it did.
    pub stopped: Option<String>,
    /// The shapes every row has (fixed by the first one).
    pub horizon: usize,
    pub action_dim: usize,
    pub proprio_dim: usize,
    pub ddim_steps: usize,
    /// The camera streams recorded beside the model's view, in column order.
    #[serde(default)]
    pub streams: Vec<StreamColumn>,
    /// Followed streams that are not in the recording, and why.
    #[serde(default)]
    pub streams_left_out: Vec<String>,
}

fn f32_name() -> String {
    "f32".into()
}

impl Sidecar {
    /// The sidecar of a recording not yet started: what the server is, nothing recorded.
    pub fn new(
        namespace: &str,
        backbone: &str,
        (backbone_precision, heads_precision): (&str, &str),
        device: &str,
    ) -> Self {
        Self {
            namespace: namespace.into(),
            backbone: backbone.into(),
            backbone_precision: backbone_precision.into(),
            heads_precision: heads_precision.into(),
            device: device.into(),
            checkpoints: Vec::new(),
            rows: 0,
            dropped: 0,
            stopped: None,
            horizon: 0,
            action_dim: 0,
            proprio_dim: 0,
            ddim_steps: 0,
            streams: Vec::new(),
            streams_left_out: Vec::new(),
        }
    }
}

/// A recorded camera stream.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamColumn {
    /// The camera's name (`""`: the default stream).
    pub camera: String,
    /// Its image feature ([`stream_feature`]).
    pub feature: String,
    pub height: usize,
    pub width: usize,
}

/// Drop a row's images and sequences of the streams that are not columns (a row of a
/// recording with streams ends its extras with their sequences).
pub(super) fn keep_streams(f: &mut Frame, kept: &[bool]) {
    if kept.is_empty() {
        return;
    }
    let mut k = kept.iter();
    f.other_images.retain(|_| k.next().copied().unwrap_or(false));
    if f.other_images.is_empty() {
        f.extra.pop();
    } else if let Some(ExtraValue::I64(seq)) = f.extra.last_mut() {
        let mut k = kept.iter();
        seq.retain(|_| k.next().copied().unwrap_or(false));
    }
}

/// The extra features of a recording of these shapes (the streams' sequences apart).
pub(super) fn extras(s: &Sidecar) -> Vec<ExtraFeature> {
    let f = |name: &str, kind, dim| ExtraFeature { name: name.into(), kind, dim };
    vec![
        f(CHUNK, ExtraKind::F32, s.horizon * s.action_dim),
        f(NOISE_SEED, ExtraKind::I64, 1),
        f(VERSION, ExtraKind::I64, 1),
        f(HASH, ExtraKind::I64, 1),
        f(REQUEST_ID, ExtraKind::I64, 1),
        f(FRAME_SEQUENCE, ExtraKind::I64, 1),
        f(STAMPS, ExtraKind::I64, 9),
        f(EXPERTS, ExtraKind::I64, s.ddim_steps),
    ]
}

/// A record as a dataset row (the PNG encoded here, on the recorder's thread).
pub(super) fn frame(o: &Observation) -> Result<Frame> {
    let bits = |v: u64| ExtraValue::I64(vec![v as i64]);
    let other_images = o
        .streams
        .iter()
        .map(|s| s.as_ref().map(|s| encode(&s.rgb, s.width, s.height)).transpose())
        .collect::<Result<Vec<_>>>()?;
    let mut extra = vec![
        ExtraValue::F32(o.actions.clone()),
        bits(o.noise_seed),
        bits(o.version),
        bits(o.hash),
        bits(o.request_id),
        bits(o.frame_sequence),
        ExtraValue::I64(o.stamps.iter().map(|&v| v as i64).collect()),
        ExtraValue::I64(o.experts.iter().map(|&v| v as i64).collect()),
    ];
    if !o.streams.is_empty() {
        extra.push(ExtraValue::I64(o.streams.iter().map(|s| s.as_ref().map_or(0, |s| s.sequence as i64)).collect()));
    }
    Ok(Frame {
        state: o.proprio.clone(),
        action: o.actions[..o.action_dim].to_vec(),
        image: FrameImage::Png(encode(&o.rgb, o.width, o.height)?),
        extra,
        other_images,
    })
}

/// Packed RGB8 as PNG (fast compression: the recorder must keep up with the server).
fn encode(rgb: &[u8], width: usize, height: usize) -> Result<Vec<u8>> {
    let mut png = Vec::new();
    let enc = image::codecs::png::PngEncoder::new_with_quality(
        &mut png,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    );
    image::ImageEncoder::write_image(enc, rgb, width as u32, height as u32, image::ExtendedColorType::Rgb8)
        .context("encoding a recorded frame")?;
    Ok(png)
}

/// Read a recording's sidecar.
pub fn read_sidecar(dir: &Path) -> Result<Sidecar> {
    let p = dir.join(SIDECAR);
    let text = std::fs::read_to_string(&p).with_context(|| format!("{}: not an lmoe recording", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}", p.display()))
}
