//! `lmoe serve`'s flags.

use std::path::PathBuf;
use std::time::Duration;

use clap::Args;

use super::{metrics, record};

#[derive(Args, Debug, Clone)]
pub struct Serve {
    #[command(flatten)]
    pub file: crate::settings::ConfigFile,
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    #[command(flatten)]
    pub model: crate::args::ModelArgs,
    /// Refuse frames captured longer ago than this (a request may ask for less).
    #[arg(long, default_value = "500ms", value_parser = crate::args::duration)]
    pub max_frame_age: Duration,
    /// Named cameras to follow besides the default stream `NS/frames`: each publishes on
    /// `NS/frames/<camera>` (`lmoe camera --camera NAME`), a request may name the one the
    /// model sees, and every chunk reports each stream's frame sequence (at most 3 here).
    #[arg(long, value_delimiter = ',', value_name = "NAME,...")]
    pub cameras: Vec<String>,
    /// Only swap to checkpoints inside this directory (relative paths resolve in it).
    #[arg(long)]
    pub checkpoint_dir: Option<PathBuf>,
    /// Swap to the newest valid `*.safetensors` that appears in this directory. Write
    /// files elsewhere (or under a name not ending in .safetensors) and rename them in.
    #[arg(long)]
    pub watch: Option<PathBuf>,
    /// Distinct instructions whose text features are cached.
    #[arg(long, default_value_t = 64)]
    pub text_cache: usize,
    /// Compute up to N waiting act requests as one batch (one vision pass over all their
    /// views, one denoiser pass per DDIM step for each head set). Each chunk is bit-identical
    /// to its request computed alone; 1 computes one request at a time.
    #[arg(long, default_value_t = 1, value_name = "N", value_parser = clap::value_parser!(u16).range(1..=64))]
    pub max_batch: u16,
    /// With --max-batch above 1: when fewer than N requests wait, wait at most this long
    /// after the oldest arrived for more before computing (0: compute what waits at once;
    /// requests that arrive during a step join the next batch either way).
    #[arg(long, default_value = "0s", value_parser = crate::args::duration)]
    pub batch_window: Duration,
    /// Housekeeping period (dead-node clean-up, watched directory, shutdown check).
    #[arg(long, default_value = "250ms", value_parser = crate::args::duration)]
    pub tick: Duration,
    /// Serve Prometheus metrics (per-stage latency histograms, responses by status, frames,
    /// swaps, checkpoint version, heap bytes) on http://ADDR/metrics. A bare PORT listens on
    /// 127.0.0.1; off by default.
    #[arg(long, value_name = "ADDR", value_parser = metrics::address)]
    pub metrics: Option<std::net::SocketAddr>,
    #[command(flatten)]
    pub wait: crate::args::WaitArgs,
    #[command(flatten)]
    pub placement: crate::args::PlacementArgs,
    #[command(flatten)]
    pub record: record::RecordArgs,
    /// Answer `NS/act_rtc` with real-time chunking's guidance form, its weight clipped at
    /// BETA (the paper's 5), instead of the gradient-free inpainting: every checkpoint's
    /// heads are loaded a second time in differentiable mode (twice their memory) and each
    /// RTC step runs a backward pass through the denoiser and the top-1 expert per DDIM step.
    #[arg(long, value_name = "BETA")]
    pub rtc_guidance: Option<f32>,
    /// Tests only: a checkpoint load waits this long between opening the file and reading
    /// it, so a test can change the file during the load.
    #[arg(long, default_value = "0s", value_parser = crate::args::duration, hide = true)]
    pub test_load_pause: Duration,
    /// Tests only: the inference thread sleeps this long before each step (a slow model).
    #[arg(long, default_value = "0s", value_parser = crate::args::duration, hide = true)]
    pub test_step_delay: Duration,
}
