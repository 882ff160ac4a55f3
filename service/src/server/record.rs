//! `lmoe serve --record DIR`: every delivered OK chunk and the observation it was computed
//! from (the frame as the server saw it, proprio, instruction, the noise seed, even one the
//! server drew) as a LeRobotDataset v3 that `lmoe replay` re-runs and LeRobot opens.
//!
//! The server loop copies the frame (packed RGB) and hands the record to a thread that
//! encodes the PNG and appends to the dataset, so recording never waits on a disk: when
//! that thread falls behind, records are dropped and counted, never queued without bound.
//!
//! Layout: one row per chunk; `observation.state` is the proprio sent, `action` the chunk's
//! first row, `observation.images.camera` the frame; an episode is a run of requests with
//! one instruction, cut every [`EPISODE_ROWS`] rows or [`FLUSH_EVERY`] so that a killed server
//! loses at most that much. The rest is in extra features (below) and in
//! `meta/lmoe_recording.json`: the backbone, each checkpoint version's hash and how to load
//! it, what was dropped and why the recording stopped.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_data::{Dataset, Episode, ExtraFeature, ExtraKind, ExtraValue, Frame, FrameImage, Writer};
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

/// Rows per episode at most, and the longest time an episode stays in memory.
const EPISODE_ROWS: usize = 200;
const FLUSH_EVERY: Duration = Duration::from_secs(5);
/// Records waiting for the encoder before new ones are dropped (about 1 MB each).
const QUEUE: usize = 32;

#[derive(Args, Debug, Clone)]
pub struct RecordArgs {
    /// Record every delivered OK chunk and its observation into DIR, a LeRobotDataset v3 that
    /// `lmoe replay` re-runs (DIR must not exist or be empty).
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Stop recording once the PNG frames reach this many MiB.
    #[arg(long, default_value_t = 1024, value_name = "MIB")]
    pub record_max_mib: u64,
    /// Stop recording after this long (0s: no time limit).
    #[arg(long, default_value = "0s", value_parser = crate::args::duration)]
    pub record_duration: Duration,
    /// The frame rate LeRobot's `timestamp` column assumes (frame_index / fps); each row's
    /// real capture and response times are in `lmoe.stamps_ns`.
    #[arg(long, default_value_t = 10.0)]
    pub record_fps: f64,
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
    /// `--backbone`, `--backbone-precision` and `--device` of the recording server.
    pub backbone: String,
    pub backbone_precision: String,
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
}

enum Msg {
    Obs(Box<Observation>),
    Checkpoint(CheckpointEntry),
}

/// The server's handle on the recording thread.
pub struct Recorder {
    tx: Option<SyncSender<Msg>>,
    thread: Option<std::thread::JoinHandle<Result<Sidecar>>>,
    dropped: Arc<AtomicU64>,
    /// Set by the thread when a bound is reached: the loop stops copying frames.
    stopped: Arc<AtomicBool>,
}

impl Recorder {
    /// Start recording into `args.record` (which must be new or empty).
    pub fn start(args: &RecordArgs, dir: &Path, base: Sidecar) -> Result<Self> {
        if dir.exists()
            && std::fs::read_dir(dir).with_context(|| format!("--record {}", dir.display()))?.next().is_some()
        {
            bail!("--record {}: the directory is not empty (a recording is never appended to)", dir.display());
        }
        if !(args.record_fps.is_finite() && args.record_fps > 0.0) {
            bail!("--record-fps {}: want a positive rate", args.record_fps);
        }
        std::fs::create_dir_all(dir).with_context(|| format!("--record {}", dir.display()))?;
        let (tx, rx) = mpsc::sync_channel(QUEUE);
        let dropped = Arc::new(AtomicU64::new(0));
        let stopped = Arc::new(AtomicBool::new(false));
        let limits = Limits {
            max_bytes: args.record_max_mib.saturating_mul(1 << 20),
            duration: (args.record_duration > Duration::ZERO).then_some(args.record_duration),
            fps: args.record_fps,
        };
        let mut t = Thread {
            dir: dir.to_path_buf(),
            limits,
            sidecar: base,
            dropped: dropped.clone(),
            stopped: stopped.clone(),
        };
        let thread = std::thread::Builder::new().name("recorder".into()).spawn(move || t.run(rx))?;
        Ok(Self { tx: Some(tx), thread: Some(thread), dropped, stopped })
    }

    /// Whether records are still wanted (no bound reached): copy the frame only then.
    pub fn wants(&self) -> bool {
        !self.stopped.load(Ordering::Relaxed)
    }

    /// Hand over a record; when the encoder is behind it is dropped and counted.
    pub fn record(&self, obs: Observation) {
        if let Some(tx) = &self.tx {
            match tx.try_send(Msg::Obs(Box::new(obs))) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) => {
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                }
                Err(TrySendError::Disconnected(_)) => self.stopped.store(true, Ordering::Relaxed),
            }
        }
    }

    /// A checkpoint version went live (the start-up one, or a swap).
    pub fn checkpoint(&self, version: u64, hash: u64, checkpoint: String) {
        if let Some(tx) = &self.tx {
            // Blocking: a few bytes, and the replay cannot do without them.
            let _ = tx.send(Msg::Checkpoint(CheckpointEntry { version, hash: format!("{hash:016x}"), checkpoint }));
        }
    }

    /// Flush and close the recording; returns what was written.
    pub fn finish(mut self) -> Result<Sidecar> {
        self.tx = None;
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => bail!("the recorder thread panicked"),
            None => bail!("the recorder was already finished"),
        }
    }
}

struct Limits {
    max_bytes: u64,
    duration: Option<Duration>,
    fps: f64,
}

struct Thread {
    dir: PathBuf,
    limits: Limits,
    sidecar: Sidecar,
    dropped: Arc<AtomicU64>,
    stopped: Arc<AtomicBool>,
}

impl Thread {
    fn run(&mut self, rx: Receiver<Msg>) -> Result<Sidecar> {
        let start = Instant::now();
        let mut writer: Option<Writer> = None;
        let mut episode: Option<Episode> = None;
        let mut since_flush = Instant::now();
        let mut png_bytes = 0u64;
        loop {
            let msg = match rx.recv_timeout(Duration::from_millis(500)) {
                Ok(m) => Some(m),
                Err(mpsc::RecvTimeoutError::Timeout) => None,
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            };
            if self.sidecar.stopped.is_none() {
                if let Some(d) = self.limits.duration.filter(|d| start.elapsed() >= *d) {
                    self.stop(format!("--record-duration {d:?} reached"));
                }
            }
            match msg {
                Some(Msg::Checkpoint(c)) => {
                    self.sidecar.checkpoints.push(c);
                    self.write_sidecar()?;
                }
                Some(Msg::Obs(obs)) if self.sidecar.stopped.is_none() => {
                    let w = match &mut writer {
                        Some(w) => w,
                        None => writer.insert(self.create(&obs)?),
                    };
                    let shape = (obs.horizon, obs.action_dim, obs.proprio.len(), obs.experts.len());
                    let want = (
                        self.sidecar.horizon,
                        self.sidecar.action_dim,
                        self.sidecar.proprio_dim,
                        self.sidecar.ddim_steps,
                    );
                    if shape != want {
                        self.stop(format!(
                            "checkpoint version {} has other shapes (horizon, action_dim, proprio_dim, DDIM steps) {shape:?} than the recording's {want:?}",
                            obs.version
                        ));
                    } else {
                        if episode.as_ref().is_some_and(|e| e.task != obs.instruction) {
                            self.flush(w, &mut episode)?;
                            since_flush = Instant::now();
                        }
                        let frame = frame(&obs)?;
                        if let FrameImage::Png(b) = &frame.image {
                            png_bytes += b.len() as u64;
                        }
                        let index = w.episodes();
                        let e = episode.get_or_insert_with(|| Episode {
                            index,
                            task: obs.instruction.clone(),
                            frames: Vec::new(),
                        });
                        e.frames.push(frame);
                        self.sidecar.rows += 1;
                        if png_bytes >= self.limits.max_bytes {
                            self.stop(format!("--record-max-mib {} reached", self.limits.max_bytes >> 20));
                        }
                    }
                }
                Some(Msg::Obs(_)) => {}
                None => {}
            }
            let full = episode.as_ref().is_some_and(|e| e.frames.len() >= EPISODE_ROWS);
            let stale = episode.is_some() && since_flush.elapsed() >= FLUSH_EVERY;
            if let Some(w) = writer.as_mut().filter(|_| full || stale || self.sidecar.stopped.is_some()) {
                self.flush(w, &mut episode)?;
                since_flush = Instant::now();
            }
        }
        if let Some(w) = &mut writer {
            self.flush(w, &mut episode)?;
        }
        self.sidecar.dropped = self.dropped.load(Ordering::Relaxed);
        self.write_sidecar()?;
        Ok(self.sidecar.clone())
    }

    fn stop(&mut self, why: String) {
        tracing::warn!("recording stopped: {why}; the server goes on serving");
        self.sidecar.stopped = Some(why);
        self.stopped.store(true, Ordering::Relaxed);
    }

    /// The dataset, shaped by the first record.
    fn create(&mut self, first: &Observation) -> Result<Writer> {
        self.sidecar.horizon = first.horizon;
        self.sidecar.action_dim = first.action_dim;
        self.sidecar.proprio_dim = first.proprio.len();
        self.sidecar.ddim_steps = first.experts.len();
        let shape = Dataset {
            fps: self.limits.fps,
            camera: CAMERA.into(),
            image_hw: (first.height, first.width),
            state_dim: first.proprio.len(),
            action_dim: first.action_dim,
            extras: extras(first),
            episodes: Vec::new(),
        };
        Ok(Writer::create(&self.dir, &shape, false)?)
    }

    fn flush(&mut self, w: &mut Writer, episode: &mut Option<Episode>) -> Result<()> {
        if let Some(e) = episode.take() {
            w.append(std::slice::from_ref(&e)).context("writing the recording")?;
        }
        self.sidecar.dropped = self.dropped.load(Ordering::Relaxed);
        self.write_sidecar()
    }

    fn write_sidecar(&self) -> Result<()> {
        let p = self.dir.join(SIDECAR);
        std::fs::create_dir_all(self.dir.join("meta"))?;
        let tmp = p.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&self.sidecar)? + "\n")?;
        std::fs::rename(&tmp, &p).with_context(|| format!("writing {}", p.display()))
    }
}

/// The extra features of a recording whose rows are shaped like `first`.
fn extras(first: &Observation) -> Vec<ExtraFeature> {
    let f = |name: &str, kind, dim| ExtraFeature { name: name.into(), kind, dim };
    vec![
        f(CHUNK, ExtraKind::F32, first.horizon * first.action_dim),
        f(NOISE_SEED, ExtraKind::I64, 1),
        f(VERSION, ExtraKind::I64, 1),
        f(HASH, ExtraKind::I64, 1),
        f(REQUEST_ID, ExtraKind::I64, 1),
        f(FRAME_SEQUENCE, ExtraKind::I64, 1),
        f(STAMPS, ExtraKind::I64, 9),
        f(EXPERTS, ExtraKind::I64, first.experts.len()),
    ]
}

/// A record as a dataset row (the PNG encoded here, on the recorder's thread).
fn frame(o: &Observation) -> Result<Frame> {
    let mut png = Vec::new();
    let enc = image::codecs::png::PngEncoder::new_with_quality(
        &mut png,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    );
    image::ImageEncoder::write_image(enc, &o.rgb, o.width as u32, o.height as u32, image::ExtendedColorType::Rgb8)
        .context("encoding a recorded frame")?;
    let bits = |v: u64| ExtraValue::I64(vec![v as i64]);
    Ok(Frame {
        state: o.proprio.clone(),
        action: o.actions[..o.action_dim].to_vec(),
        image: FrameImage::Png(png),
        extra: vec![
            ExtraValue::F32(o.actions.clone()),
            bits(o.noise_seed),
            bits(o.version),
            bits(o.hash),
            bits(o.request_id),
            bits(o.frame_sequence),
            ExtraValue::I64(o.stamps.iter().map(|&v| v as i64).collect()),
            ExtraValue::I64(o.experts.iter().map(|&v| v as i64).collect()),
        ],
    })
}

/// Read a recording's sidecar.
pub fn read_sidecar(dir: &Path) -> Result<Sidecar> {
    let p = dir.join(SIDECAR);
    let text = std::fs::read_to_string(&p).with_context(|| format!("{}: not an lmoe recording", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}", p.display()))
}
