//! Latency ledger, percentiles and plots of the robot's requests.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use lmoe_schema::{ActionChunk, StageStamps};
use lmoe_tools::pct::{Pcts, Samples};
use lmoe_tools::svg;
use serde::Serialize;

/// Where the robot's report goes (`lmoe robot` takes these; `lmoe demo` passes them on).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ReportArgs {
    /// Write every request (CSV when the name ends in .csv, else JSON lines).
    #[arg(long)]
    pub ledger: Option<PathBuf>,
    /// Draw the latency histogram and per-stage breakdown (SVG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

impl ReportArgs {
    /// The same flags, for a `lmoe robot` child process.
    pub fn pass_to(&self, cmd: &mut std::process::Command) {
        if let Some(p) = &self.ledger {
            cmd.arg("--ledger").arg(p);
        }
        if let Some(p) = &self.plot {
            cmd.arg("--plot").arg(p);
        }
        if self.json {
            cmd.arg("--json");
        }
    }
}

/// One request as the robot saw it.
#[derive(Debug, Clone, Serialize)]
pub struct LedgerRow {
    pub request_id: u64,
    pub status: String,
    pub error: String,
    pub checkpoint_version: u64,
    pub checkpoint_hash: String,
    pub frame_sequence: u64,
    /// Every camera stream the server follows and its frame sequence when the chunk's frame
    /// was taken, the chunk's own camera first (`""`: the default stream).
    pub cameras: Vec<(String, u64)>,
    /// The action period the chunk's rows are meant for (ns; the robot's, echoed), 0: not said.
    pub action_period_ns: u64,
    /// The nine wire stamps (`StageStamps::NAMES`), then the client's receive time (ns).
    pub stamps_ns: [u64; 10],
    pub experts: Vec<u32>,
    pub actions: Vec<Vec<f32>>,
    /// The proprioception the robot sent with the request.
    pub proprio: Vec<f32>,
    /// `d`: control ticks consumed between the frame's capture and the chunk's arrival (OK
    /// chunks of a robot that executes them).
    pub delay_ticks: Option<u64>,
    /// Why the robot did not execute an OK chunk: `late` (after its last row),
    /// `non_finite`, or [`WARM_UP`] (timed by `--rate-hz auto` before the loop); empty when
    /// it did.
    pub dropped: String,
}

/// `dropped` of a warm-up chunk: served and recorded, not executed, and left out of the
/// latency table (the first one pays one-off costs).
pub const WARM_UP: &str = "warm-up";

impl LedgerRow {
    pub fn from_chunk(c: &ActionChunk, status: &str, received_ns: u64) -> Self {
        let s = c.stamps.as_array();
        let mut stamps_ns = [0; 10];
        stamps_ns[..9].copy_from_slice(&s);
        stamps_ns[9] = received_ns;
        let n = (c.n_steps as usize).min(c.experts.len());
        Self {
            request_id: c.request_id,
            status: status.to_string(),
            error: c.error_text().to_string(),
            checkpoint_version: c.checkpoint_version,
            checkpoint_hash: format!("{:016x}", c.checkpoint_hash),
            frame_sequence: c.frame_sequence,
            cameras: c.cameras().unwrap_or_default().into_iter().map(|(n, s)| (n.to_string(), s)).collect(),
            action_period_ns: c.action_period_ns,
            stamps_ns,
            experts: c.experts[..n].to_vec(),
            actions: c.action_rows().unwrap_or_default().into_iter().map(|r| r.to_vec()).collect(),
            proprio: Vec::new(),
            delay_ticks: None,
            dropped: String::new(),
        }
    }

    /// Whether the row counts in the latency table: an OK chunk that is not a warm-up.
    pub fn is_timed(&self) -> bool {
        self.is_ok() && self.dropped != WARM_UP
    }

    pub fn is_ok(&self) -> bool {
        self.status == "ok"
    }
}

/// Stage durations derived from the stamps: (name, from index, to index) into `stamps_ns`.
pub const STAGES: [(&str, usize, usize); 9] = [
    ("frame age at request", 0, 3),
    ("request transport", 2, 3),
    ("preprocess + text", 3, 4),
    ("vision", 4, 5),
    ("LCVR", 5, 6),
    ("denoise", 6, 7),
    ("respond", 7, 8),
    ("response transport", 8, 9),
    ("end to end", 2, 9),
];

/// Transport and bookkeeping of a request, without model compute: request transport +
/// filling the response + response transport.
pub fn overhead_ns(r: &LedgerRow) -> u64 {
    let s = &r.stamps_ns;
    (s[3].saturating_sub(s[2])) + (s[8].saturating_sub(s[7])) + (s[9].saturating_sub(s[8]))
}

/// Per-stage percentiles over the timed rows (OK, warm-up chunks left out), plus the overhead
/// line.
pub fn stage_table(rows: &[LedgerRow]) -> Vec<(String, Pcts)> {
    let ok: Vec<_> = rows.iter().filter(|r| r.is_timed()).collect();
    let mut out = Vec::new();
    for (name, a, b) in STAGES {
        let s = Samples::of(ok.iter().map(|r| r.stamps_ns[b].saturating_sub(r.stamps_ns[a])));
        out.push((name.to_string(), s.ms()));
    }
    out.push(("overhead (no model)".to_string(), Samples::of(ok.iter().map(|r| overhead_ns(r))).ms()));
    out
}

pub fn format_table(rows: &[(String, Pcts)]) -> String {
    let mut s = format!("{:<24} {:>6} {:>10} {:>10} {:>10} {:>10}\n", "stage (ms)", "n", "p50", "p95", "p99", "max");
    for (name, p) in rows {
        s.push_str(&format!(
            "{:<24} {:>6} {:>10.3} {:>10.3} {:>10.3} {:>10.3}\n",
            name, p.n, p.p50, p.p95, p.p99, p.max
        ));
    }
    s
}

/// Write the ledger: `.csv` as CSV, anything else as JSON lines.
pub fn write_ledger(path: &Path, rows: &[LedgerRow]) -> Result<()> {
    let mut f =
        std::io::BufWriter::new(std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?);
    if path.extension().and_then(|e| e.to_str()) == Some("csv") {
        let names: Vec<String> =
            StageStamps::NAMES.iter().map(|n| format!("{n}_ns")).chain(["client_received_ns".to_string()]).collect();
        writeln!(
            f,
            "request_id,status,checkpoint_version,checkpoint_hash,frame_sequence,{},delay_ticks,dropped,experts,error",
            names.join(",")
        )?;
        for r in rows {
            let stamps: Vec<String> = r.stamps_ns.iter().map(|v| v.to_string()).collect();
            let experts: Vec<String> = r.experts.iter().map(|v| v.to_string()).collect();
            writeln!(
                f,
                "{},{},{},{},{},{},{},{},{},\"{}\"",
                r.request_id,
                r.status,
                r.checkpoint_version,
                r.checkpoint_hash,
                r.frame_sequence,
                stamps.join(","),
                r.delay_ticks.map_or(String::new(), |d| d.to_string()),
                r.dropped,
                experts.join(" "),
                r.error.replace('"', "'")
            )?;
        }
    } else {
        for r in rows {
            serde_json::to_writer(&mut f, r)?;
            writeln!(f)?;
        }
    }
    f.flush()?;
    Ok(())
}

/// An SVG with the end-to-end latency histogram and the per-stage p50 / p99 bars.
pub fn write_svg(path: &Path, title: &str, rows: &[LedgerRow]) -> Result<()> {
    let ok: Vec<_> = rows.iter().filter(|r| r.is_timed()).collect();
    let e2e: Vec<f64> = ok.iter().map(|r| r.stamps_ns[9].saturating_sub(r.stamps_ns[2]) as f64 / 1e6).collect();
    let table = stage_table(rows);
    let labels: Vec<String> = table.iter().map(|(n, _)| n.clone()).collect();
    let p50 = table.iter().map(|(_, p)| p.p50).collect();
    let p99 = table.iter().map(|(_, p)| p.p99).collect();
    let charts = [
        svg::histogram(&format!("{title}: end-to-end latency of {} OK requests", e2e.len()), "ms", &e2e, 40),
        svg::bars("per-stage latency (ms, log scale)", "ms", &labels, &[("p50", p50), ("p99", p99)], true),
    ];
    std::fs::write(path, svg::stack(&charts)).with_context(|| format!("writing {}", path.display()))
}
