//! Typed results of every benchmark: what each one returns and writes as JSON, and what
//! `all` formats. A field renamed on one side is a compile error (or a parse error for a
//! child's JSON), never a silent NaN in the summary.

use serde::{Deserialize, Serialize};

pub use lmoe_tools::robot::RobotReport;

/// Percentiles in µs.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct PctUs {
    pub n: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl From<lmoe_tools::pct::Pcts> for PctUs {
    fn from(p: lmoe_tools::pct::Pcts) -> Self {
        Self { n: p.n, p50_us: p.p50, p99_us: p.p99, max_us: p.max }
    }
}

/// One wake-up path of the frame transport: iceoryx2 against a Unix-socket copy.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WakePath {
    pub iceoryx2: PctUs,
    pub unix_socket: PctUs,
    pub socket_over_iceoryx2_p50: f64,
    pub socket_over_iceoryx2_p99: f64,
}

/// Frame transport at one frame size.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FrameRow {
    pub width: u32,
    pub height: u32,
    pub bytes: usize,
    /// Receiver asleep until an event wakes it (as the server is).
    pub event: WakePath,
    /// Receiver spinning on the port (the transport alone).
    pub spin: WakePath,
    pub memcpy: PctUs,
}

/// One stage of the request-response overhead.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RrRow {
    pub stage: String,
    pub pct: PctUs,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Idle {
    pub seconds: f64,
    pub cpu_seconds: f64,
    pub percent_of_core: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stage {
    pub name: String,
    pub median_ms: f64,
    /// Its matrix products' GFLOP (counted from the configs; absent for stages without).
    #[serde(default)]
    pub gflop: Option<f64>,
    /// Those GFLOP over the median time, as a fraction of the f32 product peak measured in
    /// the same run.
    #[serde(default)]
    pub fraction_of_peak: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Bf16Figures {
    pub vision_ms: f64,
    pub whole_step_ms: f64,
    pub min_view_cosine: f64,
    pub peak_rss_mib: f64,
}

/// One alternated round of `lmoe-bench model --rounds`: lmoe's fastest mode and PyTorch's
/// best, timed back to back.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Round {
    pub lmoe_mode: String,
    pub pytorch_mode: String,
    pub lmoe_ms: f64,
    pub pytorch_ms: Option<f64>,
    pub ratio: Option<f64>,
}

/// One heads precision on a reduced backbone: the heads' stages, the whole step and how
/// far its actions move from f32 heads' on the same backbone, noise and input.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HeadsFigures {
    pub backbone: String,
    pub heads: String,
    pub lcvr_ms: f64,
    pub ddim_ms: f64,
    pub whole_step_ms: f64,
    /// The largest |action - f32 heads' action| over the chunk, in units of each action
    /// dimension's range (the checkpoint's normaliser).
    pub max_action_deviation: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Reference {
    pub whole_step_ms: f64,
    pub output: String,
}

/// `lmoe-bench model`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelResult {
    pub size: String,
    pub runs: usize,
    pub threads: usize,
    pub stages: Vec<Stage>,
    pub text_cached_ms: f64,
    pub whole_step_ms: f64,
    pub whole_step_portable_ms: f64,
    pub peak_rss_mib: f64,
    /// Absent where the CPU or OS has no AMX-BF16.
    pub bf16: Option<Bf16Figures>,
    /// The int8 backbone's figures (absent in records from before it existed).
    #[serde(default)]
    pub int8: Option<Bf16Figures>,
    /// Reduced-precision heads on the last reduced backbone (absent in records from before
    /// `--heads-precision` existed).
    #[serde(default)]
    pub heads: Vec<HeadsFigures>,
    /// `--rounds` (absent in records from before it existed).
    #[serde(default)]
    pub rounds: Vec<Round>,
    /// Absent where no Python with torch or no reference script was found.
    pub reference: Option<Reference>,
    pub ratio_lmoe_over_pytorch: Option<f64>,
    /// Every reference mode timed (`--reference-modes`), f32 included.
    #[serde(default)]
    pub reference_modes: Vec<ReferenceMode>,
    /// The f32 product peak measured in this run (GFLOP/s; 2048^3 through lmoe's kernel).
    #[serde(default)]
    pub f32_peak_gflops: Option<f64>,
}

/// One PyTorch mode's whole step (absent when it did not run).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReferenceMode {
    pub mode: String,
    pub whole_step_ms: Option<f64>,
}

/// The DDIM loop by step count and by expert count.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Scaling {
    pub size: String,
    pub runs: usize,
    pub steps: Vec<usize>,
    pub loop_ms_by_steps: Vec<f64>,
    pub slope_ms_per_step: f64,
    pub intercept_ms: f64,
    pub experts: Vec<usize>,
    pub loop_ms_by_experts: Vec<f64>,
    pub experts_max_over_min: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PreprocessRow {
    pub width: u32,
    pub height: u32,
    pub megapixels: f64,
    pub preprocess_ms: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RobotsRow {
    pub robots: usize,
    pub e2e_p50_ms: f64,
    pub e2e_p99_ms: f64,
    pub chunks_per_s: f64,
    pub starved_ticks: u64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct PctMs {
    pub n: u64,
    pub p50: f64,
    pub p99: f64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct SpanMs {
    pub n: u64,
    pub p50: f64,
    pub max: f64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct RssMib {
    pub before: f64,
    pub during_peak: f64,
    pub after: f64,
}

/// `lmoe-bench swap`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SwapResult {
    pub size: String,
    pub swaps: usize,
    pub heads_mib: f64,
    pub failed_responses: u64,
    pub steady_ms: PctMs,
    pub during_swap_ms: PctMs,
    pub p99_ratio: f64,
    pub swap_to_live_ms: SpanMs,
    pub swap_to_first_response_ms: SpanMs,
    pub rss_mib: RssMib,
}

/// `lmoe-bench status`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StatusResult {
    pub size: String,
    pub idle: PctUs,
    pub computing: PctUs,
    pub steps_meanwhile: u64,
    pub seconds: f64,
}

/// The fields of a robot ledger line (`lmoe robot --ledger F.jsonl`) the benchmarks read.
#[derive(Debug, Clone, Deserialize)]
pub struct LedgerLine {
    pub status: String,
    /// The nine wire stamps, then the client's receive time (ns).
    pub stamps_ns: [u64; 10],
    pub checkpoint_version: u64,
}

impl LedgerLine {
    pub fn parse(line: &str) -> Result<Self, String> {
        serde_json::from_str(line).map_err(|e| format!("ledger line: {e}"))
    }

    pub fn is_ok(&self) -> bool {
        self.status == "ok"
    }
}
