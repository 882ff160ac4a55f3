//! A camera driver in a few dozen lines: write each frame straight into the shared memory
//! the server reads (no copy), stamp it with the capture time, and keep going while no
//! server exists yet.
//!
//! ```sh
//! lmoe serve --backbone tiny &
//! cargo run -p lmoe-client --example camera_driver -- lmoe 300
//! ```
//! Arguments: the namespace (default `lmoe`) and the number of frames (default 300, at 30 Hz).

use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use lmoe_client::{monotonic_ns, CameraPublisher, ClientError, FrameGeometry, Peer};
use lmoe_schema::PixelFormat;

fn main() -> Result<(), ClientError> {
    let mut args = std::env::args().skip(1);
    let namespace = args.next().unwrap_or_else(|| "lmoe".into());
    let frames: u64 = args.next().and_then(|n| n.parse().ok()).unwrap_or(300);
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error); // its config notice
    let peer = Peer::new(&namespace, "example-camera")?;
    let geom = FrameGeometry::packed(640, 480, PixelFormat::Rgb8);
    let period = Duration::from_secs_f64(1.0 / 30.0);
    let start = Instant::now();
    let mut camera: Option<CameraPublisher> = None;
    let mut sent = 0;
    for i in 0..frames {
        std::thread::sleep((start + period * i as u32).saturating_duration_since(Instant::now()));
        // The server creates the frame stream: until one runs, try again each frame.
        let cam = match camera.as_mut() {
            Some(c) => c,
            None => match CameraPublisher::new(&peer, geom.bytes()) {
                Ok(c) => camera.insert(c),
                Err(ClientError::NoServer { .. }) => continue,
                Err(e) => return Err(e),
            },
        };
        // A real driver copies (or DMAs) its sensor's rows here; this one draws a moving
        // gradient. The capture time is when the sensor exposed the frame.
        let capture_ns = monotonic_ns();
        cam.publish(geom, Some(capture_ns), |buf| {
            for (k, px) in buf.iter_mut().enumerate() {
                let x = (k / 3) % geom.width as usize;
                *px = MaybeUninit::new(((x as u64 + i * 4) % 256) as u8);
            }
        })?;
        sent += 1;
    }
    println!("camera_driver: published {sent} of {frames} frames on {namespace}/frames");
    Ok(())
}
