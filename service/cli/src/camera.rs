//! `lmoe camera`: publish frames at a fixed rate from an image, a directory of images
//! (looped) or a synthetic moving scene, writing pixels straight into loaned shared memory.

use std::mem::MaybeUninit;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_client::{CameraPublisher, FrameGeometry, Peer};
use lmoe_schema::PixelFormat;

#[derive(Args, Debug, Clone)]
pub struct Camera {
    #[command(flatten)]
    pub file: crate::settings::ConfigFile,
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    /// An image file, a directory of images (played in name order, looped) or
    /// `synthetic` (a moving scene drawn in place).
    #[arg(long, default_value = "synthetic")]
    pub source: String,
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Size of the synthetic scene.
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Channel order on the wire: rgb or bgr.
    #[arg(long, value_enum, default_value_t = WireFormat::Rgb)]
    pub format: WireFormat,
    /// Stop after this many frames (0: until stopped).
    #[arg(long, default_value_t = 0)]
    pub frames: u64,
    /// Publish as this named camera, on `NS/frames/<camera>` (the server must follow it:
    /// `lmoe serve --cameras NAME`); default: the default stream `NS/frames`.
    #[arg(long, value_name = "NAME", default_value = "")]
    pub camera: String,
    #[command(flatten)]
    pub rt: crate::args::RtArgs,
}

/// Decoded images, tightly packed RGB8.
struct Still {
    rgb: Vec<u8>,
    width: u32,
    height: u32,
}

fn decode(path: &Path) -> Result<Still> {
    let img = image::open(path).with_context(|| format!("decoding {}", path.display()))?.to_rgb8();
    let (width, height) = img.dimensions();
    Ok(Still { rgb: img.into_raw(), width, height })
}

enum Source {
    Stills(Vec<Still>),
    Synthetic { width: u32, height: u32 },
}

fn open_source(a: &Camera) -> Result<Source> {
    if a.source == "synthetic" {
        if a.width == 0 || a.height == 0 {
            bail!("--width and --height must be positive");
        }
        return Ok(Source::Synthetic { width: a.width, height: a.height });
    }
    let p = PathBuf::from(&a.source);
    if p.is_dir() {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&p)
            .with_context(|| format!("reading {}", p.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|f| {
                let ext = f.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
                matches!(ext.as_str(), "png" | "jpg" | "jpeg")
            })
            .collect();
        files.sort();
        if files.is_empty() {
            bail!("{}: no PNG or JPEG images", p.display());
        }
        let stills = files.iter().map(|f| decode(f)).collect::<Result<Vec<_>>>()?;
        return Ok(Source::Stills(stills));
    }
    Ok(Source::Stills(vec![decode(&p)?]))
}

/// Copy packed RGB rows into the loaned buffer, swapping channels for BGR.
fn write_still(buf: &mut [MaybeUninit<u8>], s: &Still, format: PixelFormat) {
    match format {
        PixelFormat::Rgb8 => {
            for (d, v) in buf.iter_mut().zip(&s.rgb) {
                d.write(*v);
            }
        }
        PixelFormat::Bgr8 => {
            for (d, v) in buf.chunks_exact_mut(3).zip(s.rgb.chunks_exact(3)) {
                d[0].write(v[2]);
                d[1].write(v[1]);
                d[2].write(v[0]);
            }
        }
    }
}

/// A moving scene: a gradient whose hue drifts, and a bright square circling the frame.
pub fn draw_synthetic(buf: &mut [MaybeUninit<u8>], width: u32, height: u32, t: u64, format: PixelFormat) {
    let (w, h) = (width as usize, height as usize);
    let phase = t as f32 * 0.05;
    let cx = (0.5 + 0.3 * phase.cos()) * w as f32;
    let cy = (0.5 + 0.3 * phase.sin()) * h as f32;
    let half = (w.min(h) / 10).max(1) as f32;
    let shift = (t % 256) as usize;
    for y in 0..h {
        let row = &mut buf[y * w * 3..(y + 1) * w * 3];
        let g = (y * 255 / h.max(1)) as u8;
        let inside_y = (y as f32 - cy).abs() < half;
        for x in 0..w {
            let mut px = [((x * 255 / w.max(1) + shift) % 256) as u8, g, 96];
            if inside_y && (x as f32 - cx).abs() < half {
                px = [240, 40, 40];
            }
            if format == PixelFormat::Bgr8 {
                px.swap(0, 2);
            }
            row[x * 3].write(px[0]);
            row[x * 3 + 1].write(px[1]);
            row[x * 3 + 2].write(px[2]);
        }
    }
}

/// `--format`: the channel order a camera publishes.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum WireFormat {
    Rgb,
    Bgr,
}

impl From<WireFormat> for PixelFormat {
    fn from(f: WireFormat) -> Self {
        match f {
            WireFormat::Rgb => PixelFormat::Rgb8,
            WireFormat::Bgr => PixelFormat::Bgr8,
        }
    }
}

pub fn run(a: Camera, stop: Arc<AtomicBool>) -> Result<()> {
    a.file.log();
    if !(a.fps > 0.0 && a.fps <= 1000.0) {
        bail!("--fps {}: expected 0 < fps <= 1000", a.fps);
    }
    let format = PixelFormat::from(a.format);
    let source = open_source(&a)?;
    let max_bytes = match &source {
        Source::Stills(s) => s.iter().map(|s| s.rgb.len()).max().unwrap_or(0),
        Source::Synthetic { width, height } => *width as usize * *height as usize * 3,
    };
    if !a.camera.is_empty() {
        lmoe_schema::validate_camera(&a.camera).context("--camera")?;
    }
    a.rt.apply("camera")?;
    let peer = Peer::new(&a.ns.namespace, "camera")?;
    peer.cleanup_dead_nodes();
    // The server creates the services; a camera started first waits for it.
    let mut waited = false;
    let mut cam = loop {
        match CameraPublisher::for_camera(&peer, &a.camera, max_bytes) {
            Ok(c) => break c,
            Err(lmoe_client::ClientError::NoServer { .. }) if stop.load(Ordering::SeqCst) => return Ok(()),
            Err(lmoe_client::ClientError::NoServer { .. }) => {
                if !waited {
                    tracing::info!(namespace = %a.ns.namespace, camera = %a.camera, "waiting for a policy server to create the services (and follow this camera)");
                    waited = true;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => return Err(e.into()),
        }
    };
    let period = Duration::from_secs_f64(1.0 / a.fps);
    let start = Instant::now();
    let mut n = 0u64;
    tracing::info!(source = %a.source, fps = a.fps, "camera publishing");
    while !stop.load(Ordering::SeqCst) && (a.frames == 0 || n < a.frames) {
        match &source {
            Source::Stills(stills) => {
                let s = &stills[(n % stills.len() as u64) as usize];
                let g = FrameGeometry::packed(s.width, s.height, format);
                cam.publish(g, None, |buf| write_still(buf, s, format))?;
            }
            Source::Synthetic { width, height } => {
                let g = FrameGeometry::packed(*width, *height, format);
                cam.publish(g, None, |buf| draw_synthetic(buf, *width, *height, n, format))?;
            }
        }
        n += 1;
        // Absolute deadlines: no drift when a frame takes longer to draw.
        let next = start + period.mul_f64(n as f64);
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    tracing::info!(frames = n, "camera stopped");
    Ok(())
}
