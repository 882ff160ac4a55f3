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
//!
//! A server that follows named cameras (`--cameras`) records every followed stream too, for
//! models that see more than one: one image column per stream ([`stream_feature`]) holding
//! its newest frame when the request was taken (null while that stream has sent none), and
//! their frame sequences in [`STREAM_SEQUENCES`]. Each stream's size is fixed by its first
//! frame; a stream with no frame before the first episode is written is left out (and named
//! in the sidecar); a frame of another size later stops the recording, as a shape change does.

mod dataset;

pub use dataset::*;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_data::{Dataset, Episode, ExtraFeature, ExtraKind, FrameImage, Writer};

use dataset::{extras, frame, keep_streams};

/// Rows per episode at most, and the longest time an episode stays in memory.
const EPISODE_ROWS: usize = 200;
const FLUSH_EVERY: Duration = Duration::from_secs(5);
/// Records waiting for the encoder before new ones are dropped (about 1 MB each at 640 x 480,
/// once more for each recorded camera stream).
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
    streams: Vec<String>,
}

impl Recorder {
    /// Start recording into `args.record` (which must be new or empty); `streams`: the
    /// followed camera streams to record beside the model's view (none: only that).
    pub fn start(args: &RecordArgs, dir: &Path, base: Sidecar, streams: Vec<String>) -> Result<Self> {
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
            streams: streams.iter().map(|c| Stream { camera: c.clone(), hw: None }).collect(),
            kept: None,
            image_hw: None,
        };
        let thread = std::thread::Builder::new().name("recorder".into()).spawn(move || t.run(rx))?;
        Ok(Self { tx: Some(tx), thread: Some(thread), dropped, stopped, streams })
    }

    /// The camera streams recorded beside the model's view: an [`Observation`] holds their
    /// frames in this order.
    pub fn streams(&self) -> &[String] {
        &self.streams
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
    streams: Vec<Stream>,
    /// Which streams are columns, fixed when the dataset is created (at the first flush).
    kept: Option<Vec<bool>>,
    /// The model's view's (height, width), fixed by the first record.
    image_hw: Option<(usize, usize)>,
}

struct Stream {
    camera: String,
    /// Its frames' (height, width), fixed by its first frame.
    hw: Option<(usize, usize)>,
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
                    if self.image_hw.is_none() {
                        self.fix_shapes(&obs);
                    }
                    if let Some(why) = self.changed(&obs) {
                        self.stop(why);
                    } else {
                        if episode.as_ref().is_some_and(|e| e.task != obs.instruction) {
                            self.flush(&mut writer, &mut episode)?;
                            since_flush = Instant::now();
                        }
                        let frame = frame(&obs)?;
                        if let FrameImage::Png(b) = &frame.image {
                            png_bytes += b.len() as u64;
                        }
                        png_bytes += frame.other_images.iter().flatten().map(|b| b.len() as u64).sum::<u64>();
                        let index = writer.as_ref().map_or(0, Writer::episodes);
                        if episode.is_none() {
                            // An episode is held at most FLUSH_EVERY from its first row.
                            since_flush = Instant::now();
                        }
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
            if episode.is_some() && (full || stale || self.sidecar.stopped.is_some()) {
                self.flush(&mut writer, &mut episode)?;
                since_flush = Instant::now();
            }
        }
        self.flush(&mut writer, &mut episode)?;
        self.sidecar.dropped = self.dropped.load(Ordering::Relaxed);
        self.write_sidecar()?;
        Ok(self.sidecar.clone())
    }

    fn stop(&mut self, why: String) {
        tracing::warn!("recording stopped: {why}; the server goes on serving");
        self.sidecar.stopped = Some(why);
        self.stopped.store(true, Ordering::Relaxed);
    }

    /// The recording's shapes, from its first record.
    fn fix_shapes(&mut self, first: &Observation) {
        self.sidecar.horizon = first.horizon;
        self.sidecar.action_dim = first.action_dim;
        self.sidecar.proprio_dim = first.proprio.len();
        self.sidecar.ddim_steps = first.experts.len();
        self.image_hw = Some((first.height, first.width));
    }

    /// Why `obs` cannot join the recording, if it cannot (a shape other than the first
    /// record's, or a recorded stream's frame of another size than its first); a stream's
    /// first frame before the dataset is created fixes its size here.
    fn changed(&mut self, obs: &Observation) -> Option<String> {
        let shape = (obs.horizon, obs.action_dim, obs.proprio.len(), obs.experts.len());
        let want = (self.sidecar.horizon, self.sidecar.action_dim, self.sidecar.proprio_dim, self.sidecar.ddim_steps);
        if shape != want {
            return Some(format!(
                "checkpoint version {} has other shapes (horizon, action_dim, proprio_dim, DDIM steps) {shape:?} than the recording's {want:?}",
                obs.version
            ));
        }
        let hw = (obs.height, obs.width);
        if let Some(first) = self.image_hw.filter(|f| *f != hw) {
            return Some(format!(
                "the model's frames are now {} x {}, the recording's {} x {}",
                hw.0, hw.1, first.0, first.1
            ));
        }
        if obs.streams.len() != self.streams.len() {
            return Some(format!(
                "{} camera streams in a record, {} in the recording",
                obs.streams.len(),
                self.streams.len()
            ));
        }
        for (i, (s, f)) in self.streams.iter_mut().zip(&obs.streams).enumerate() {
            let Some(f) = f else { continue };
            let hw = (f.height, f.width);
            match s.hw {
                None if self.kept.is_none() => s.hw = Some(hw),
                Some(first) if first != hw && self.kept.as_ref().is_none_or(|k| k[i]) => {
                    return Some(format!(
                        "camera stream {} is now {} x {}, the recording's {} x {}",
                        stream_name(&s.camera),
                        hw.0,
                        hw.1,
                        first.0,
                        first.1
                    ));
                }
                _ => {}
            }
        }
        None
    }

    /// The dataset, shaped by the records so far: the streams that have sent a frame are its
    /// other cameras, those that have not are left out for good.
    fn create(&mut self) -> Result<Writer> {
        let (h, w) = self.image_hw.context("a recording is created after its first record")?;
        let mut other_cameras = Vec::new();
        let mut kept = Vec::new();
        for s in &self.streams {
            kept.push(s.hw.is_some());
            match s.hw {
                Some((height, width)) => {
                    let feature = stream_feature(&s.camera);
                    other_cameras.push(lmoe_data::OtherCamera { key: feature.clone(), image_hw: (height, width) });
                    self.sidecar.streams.push(StreamColumn { camera: s.camera.clone(), feature, height, width });
                }
                None => self.sidecar.streams_left_out.push(format!(
                    "camera stream {}: no frame before the first episode was written",
                    stream_name(&s.camera)
                )),
            }
        }
        for why in &self.sidecar.streams_left_out {
            tracing::warn!("recording without {why}");
        }
        let mut extras = extras(&self.sidecar);
        if !other_cameras.is_empty() {
            extras.push(ExtraFeature { name: STREAM_SEQUENCES.into(), kind: ExtraKind::I64, dim: other_cameras.len() });
        }
        let shape = Dataset {
            fps: self.limits.fps,
            camera: CAMERA.into(),
            image_hw: (h, w),
            state_dim: self.sidecar.proprio_dim,
            action_dim: self.sidecar.action_dim,
            extras,
            other_cameras,
            episodes: Vec::new(),
        };
        self.kept = Some(kept);
        Ok(Writer::create(&self.dir, &shape, false)?)
    }

    /// Write the episode held, if any (creating the dataset for the first), and the sidecar.
    fn flush(&mut self, writer: &mut Option<Writer>, episode: &mut Option<Episode>) -> Result<()> {
        if let Some(mut e) = episode.take() {
            let w = match writer {
                Some(w) => w,
                None => writer.insert(self.create()?),
            };
            let kept = self.kept.as_deref().unwrap_or(&[]);
            for f in &mut e.frames {
                keep_streams(f, kept);
            }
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

/// A stream's name in messages.
fn stream_name(camera: &str) -> String {
    if camera.is_empty() {
        "the default stream".into()
    } else {
        format!("'{camera}'")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmoe_data::ExtraValue;

    fn base() -> Sidecar {
        Sidecar::new("test", "tiny", ("f32", "f32"), "cpu")
    }

    fn stream(w: usize, h: usize, sequence: u64) -> Option<StreamFrame> {
        Some(StreamFrame { rgb: vec![sequence as u8; w * h * 3], width: w, height: h, sequence })
    }

    fn obs(id: u64, task: &str, streams: Vec<Option<StreamFrame>>) -> Observation {
        Observation {
            rgb: vec![7; 8 * 6 * 3],
            width: 8,
            height: 6,
            proprio: vec![0.5; 3],
            instruction: task.into(),
            noise_seed: id,
            streams,
            actions: vec![0.25; 4 * 3],
            horizon: 4,
            action_dim: 3,
            experts: vec![1, 2],
            version: 1,
            hash: 9,
            request_id: id,
            frame_sequence: id,
            stamps: [0; 9],
        }
    }

    fn args(dir: &Path) -> RecordArgs {
        RecordArgs {
            record: Some(dir.to_path_buf()),
            record_max_mib: 1024,
            record_duration: Duration::ZERO,
            record_fps: 10.0,
        }
    }

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("lmoe-record-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// Records handed over in order, and every one of them kept (blocking, unlike the
    /// server's try_send, so a slow test machine drops nothing).
    fn record_all(r: &Recorder, records: Vec<Observation>) {
        for o in records {
            r.tx.as_ref().unwrap().send(Msg::Obs(Box::new(o))).unwrap();
        }
    }

    #[test]
    fn a_stream_is_a_column_once_it_sends_a_frame_and_null_before() {
        let dir = tmp("streams");
        let r = Recorder::start(&args(&dir), &dir, base(), vec!["".into(), "wrist".into()]).unwrap();
        assert_eq!(r.streams(), ["", "wrist"]);
        record_all(
            &r,
            vec![
                obs(1, "a", vec![stream(8, 6, 3), None]),
                obs(2, "a", vec![stream(8, 6, 4), stream(4, 2, 11)]),
                obs(3, "a", vec![stream(8, 6, 5), stream(4, 2, 12)]),
            ],
        );
        let sc = r.finish().unwrap();
        assert_eq!((sc.rows, sc.stopped.as_deref(), sc.streams_left_out.len()), (3, None, 0));
        let cols: Vec<_> = sc.streams.iter().map(|s| (s.feature.as_str(), s.height, s.width)).collect();
        assert_eq!(cols, [("observation.images.frames", 6, 8), ("observation.images.frames.wrist", 2, 4)]);
        let keys = ["frames", "frames.wrist"];
        let ds = lmoe_data::read_cameras(&dir, Some("camera"), &[REQUEST_ID, STREAM_SEQUENCES], &keys).unwrap();
        let f = &ds.episodes[0].frames;
        assert_eq!(f[0].other_images[1], None, "no wrist frame yet");
        assert!(f[1].other_images.iter().all(Option::is_some));
        let seqs: Vec<_> = f.iter().map(|f| f.extra[1].clone()).collect();
        assert_eq!(seqs, [ExtraValue::I64(vec![3, 0]), ExtraValue::I64(vec![4, 11]), ExtraValue::I64(vec![5, 12])]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_stream_silent_until_the_dataset_exists_is_left_out_and_a_resized_one_stops_it() {
        let dir = tmp("left-out");
        let r = Recorder::start(&args(&dir), &dir, base(), vec!["".into(), "wrist".into()]).unwrap();
        record_all(
            &r,
            vec![
                obs(1, "a", vec![stream(8, 6, 3), None]),
                // A new instruction writes the first episode: the dataset exists without the wrist.
                obs(2, "b", vec![stream(8, 6, 4), None]),
                obs(3, "b", vec![stream(8, 6, 5), stream(4, 2, 12)]),
                // The default stream at another size: the recording stops here.
                obs(4, "b", vec![stream(16, 12, 6), stream(4, 2, 13)]),
                obs(5, "b", vec![stream(8, 6, 7), stream(4, 2, 14)]),
            ],
        );
        let sc = r.finish().unwrap();
        assert_eq!(sc.rows, 3, "{sc:?}");
        assert_eq!(sc.streams.iter().map(|s| s.camera.as_str()).collect::<Vec<_>>(), [""]);
        assert_eq!(sc.streams_left_out, ["camera stream 'wrist': no frame before the first episode was written"]);
        assert_eq!(
            sc.stopped.as_deref(),
            Some("camera stream the default stream is now 12 x 16, the recording's 6 x 8")
        );
        let ds = lmoe_data::read_cameras(&dir, Some("camera"), &[STREAM_SEQUENCES], &["frames"]).unwrap();
        assert_eq!(ds.frames(), 3);
        let seqs: Vec<_> = ds.episodes.iter().flat_map(|e| &e.frames).map(|f| f.extra[0].clone()).collect();
        assert_eq!(seqs, [ExtraValue::I64(vec![3]), ExtraValue::I64(vec![4]), ExtraValue::I64(vec![5])]);
        assert!(ds.episodes.iter().flat_map(|e| &e.frames).all(|f| f.other_images.len() == 1));
        let e = lmoe_data::read_cameras(&dir, Some("camera"), &[], &["frames.wrist"]).unwrap_err().to_string();
        assert!(e.contains("no camera feature"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
