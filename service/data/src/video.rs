//! Video cameras (dtype `video`): frames decoded, and recordings encoded, by an `ffmpeg`
//! subprocess. LeRobot stores each camera's episodes back to back in
//! `videos/<camera>/chunk-*/file-*.mp4`; an episode's frames start at its
//! `videos/<camera>/from_timestamp` in that file.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use crate::{DataError, Result};

/// The environment variable naming the ffmpeg binary (else `ffmpeg` on the PATH).
pub const FFMPEG_ENV: &str = "LMOE_FFMPEG";

/// The ffmpeg to run: `$LMOE_FFMPEG`, else `ffmpeg`.
pub fn ffmpeg() -> PathBuf {
    std::env::var_os(FFMPEG_ENV).map(PathBuf::from).unwrap_or_else(|| PathBuf::from("ffmpeg"))
}

/// Whether [`ffmpeg`] runs.
pub fn ffmpeg_available() -> bool {
    Command::new(ffmpeg())
        .arg("-version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// The one-line error for a video camera without ffmpeg: the feature, and the fix.
pub(crate) fn missing(info_path: &Path, camera: &str) -> DataError {
    DataError::file(
        info_path,
        format!(
            "camera '{camera}' is stored as video, and decoding it needs ffmpeg, which did not run as '{}': \
             install it (apt install ffmpeg, or pip install imageio-ffmpeg) and put it on the PATH or set \
             {FFMPEG_ENV} to its path",
            ffmpeg().display()
        ),
    )
}

/// Frames `first .. first + count` of `file` as RGB, `h x w x 3` bytes each. Seeks to half a
/// frame before `first` (ffmpeg then decodes from the keyframe before and drops the frames
/// ahead of that time, so the first frame kept is `first`), and refuses a frame size or
/// count other than asked for.
pub fn decode(file: &Path, fps: f64, first: usize, count: usize, (h, w): (usize, usize)) -> Result<Vec<Vec<u8>>> {
    if count == 0 {
        return Ok(Vec::new());
    }
    let start = (first as f64 - 0.5).max(0.0) / fps;
    let out = Command::new(ffmpeg())
        .args(["-v", "error", "-nostdin", "-ss", &format!("{start:.6}"), "-i"])
        .arg(file)
        .args(["-frames:v", &count.to_string(), "-fps_mode", "passthrough", "-f", "rawvideo", "-pix_fmt", "rgb24"])
        .arg("pipe:1")
        .stdin(Stdio::null())
        .output()
        .map_err(|e| DataError::file(file, format!("running {}: {e}", ffmpeg().display())))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(DataError::file(file, format!("ffmpeg could not decode it: {}", err.trim().replace('\n', "; "))));
    }
    let frame = h * w * 3;
    if out.stdout.len() != count * frame {
        return Err(DataError::file(
            file,
            format!(
                "decoded {} bytes from frame {first}, not {count} frames of {h} x {w} RGB: the video's frame size \
                 differs from the feature's, or it holds fewer frames",
                out.stdout.len()
            ),
        ));
    }
    Ok(out.stdout.chunks_exact(frame).map(<[u8]>::to_vec).collect())
}

/// Encode PNG frames, in order, into `file` at `fps`, losslessly (H.264 in RGB at
/// quantiser 0, in MP4): what [`crate::write`] does for a video camera, so a recording
/// decodes to exactly the pixels it was given.
pub fn encode_pngs<'a>(file: &Path, fps: f64, pngs: impl Iterator<Item = &'a [u8]>) -> Result<()> {
    let mut child = Command::new(ffmpeg())
        .args(["-v", "error", "-y", "-f", "image2pipe", "-c:v", "png", "-framerate", &format!("{fps}"), "-i", "pipe:0"])
        .args(["-c:v", "libx264rgb", "-qp", "0", "-preset", "ultrafast", "-pix_fmt", "rgb24", "-f", "mp4"])
        .arg(file)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| DataError::file(file, format!("running {}: {e}", ffmpeg().display())))?;
    let mut stdin = child.stdin.take().ok_or_else(|| DataError::file(file, "ffmpeg's stdin"))?;
    let mut stderr = child.stderr.take().ok_or_else(|| DataError::file(file, "ffmpeg's stderr"))?;
    // Read ffmpeg's messages while feeding it, so neither side blocks on a full pipe.
    let errors = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    let mut fed = Ok(());
    for png in pngs {
        if let Err(e) = stdin.write_all(png) {
            fed = Err(e);
            break;
        }
    }
    drop(stdin);
    let status = child.wait().map_err(|e| DataError::file(file, format!("waiting for ffmpeg: {e}")))?;
    let err = errors.join().unwrap_or_default();
    if !status.success() || fed.is_err() {
        return Err(DataError::file(file, format!("ffmpeg could not encode it: {}", err.trim().replace('\n', "; "))));
    }
    Ok(())
}
