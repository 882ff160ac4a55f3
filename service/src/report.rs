//! Latency ledger, percentiles and plots of the robot's requests.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use hdrhistogram::Histogram;
use lmoe_schema::{ActionChunk, StageStamps};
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
    /// The nine wire stamps (`StageStamps::NAMES`), then the client's receive time (ns).
    pub stamps_ns: [u64; 10],
    pub experts: Vec<u32>,
    pub actions: Vec<Vec<f32>>,
    /// The proprioception the robot sent with the request.
    pub proprio: Vec<f32>,
}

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
            stamps_ns,
            experts: c.experts[..n].to_vec(),
            actions: c.action_rows().unwrap_or_default().into_iter().map(|r| r.to_vec()).collect(),
            proprio: Vec::new(),
        }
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

pub fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 3_600_000_000, 3).expect("static bounds are valid")
}

/// Percentiles in ms of a histogram of µs.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Pcts {
    pub n: u64,
    pub p50: f64,
    pub p95: f64,
    pub p99: f64,
    pub max: f64,
}

pub fn pcts(h: &Histogram<u64>) -> Pcts {
    let ms = |v: u64| v as f64 / 1e3;
    Pcts {
        n: h.len(),
        p50: ms(h.value_at_quantile(0.5)),
        p95: ms(h.value_at_quantile(0.95)),
        p99: ms(h.value_at_quantile(0.99)),
        max: ms(h.max()),
    }
}

/// Per-stage percentiles over the OK rows, plus the overhead line.
pub fn stage_table(rows: &[LedgerRow]) -> Vec<(String, Pcts)> {
    let ok: Vec<_> = rows.iter().filter(|r| r.is_ok()).collect();
    let mut out = Vec::new();
    for (name, a, b) in STAGES {
        let mut h = histogram();
        for r in &ok {
            let us = r.stamps_ns[b].saturating_sub(r.stamps_ns[a]) / 1000;
            let _ = h.record(us.max(1));
        }
        out.push((name.to_string(), pcts(&h)));
    }
    let mut h = histogram();
    for r in &ok {
        let _ = h.record((overhead_ns(r) / 1000).max(1));
    }
    out.push(("overhead (no model)".to_string(), pcts(&h)));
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
            "request_id,status,checkpoint_version,checkpoint_hash,frame_sequence,{},experts,error",
            names.join(",")
        )?;
        for r in rows {
            let stamps: Vec<String> = r.stamps_ns.iter().map(|v| v.to_string()).collect();
            let experts: Vec<String> = r.experts.iter().map(|v| v.to_string()).collect();
            writeln!(
                f,
                "{},{},{},{},{},{},{},\"{}\"",
                r.request_id,
                r.status,
                r.checkpoint_version,
                r.checkpoint_hash,
                r.frame_sequence,
                stamps.join(","),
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

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// An SVG with the end-to-end latency histogram and the per-stage p50 / p99 bars.
///
/// Written by hand: two bar charts need no plotting library, and SVG text needs no font
/// metrics on the machine.
pub fn write_svg(path: &Path, title: &str, rows: &[LedgerRow]) -> Result<()> {
    let ok: Vec<_> = rows.iter().filter(|r| r.is_ok()).collect();
    let e2e: Vec<f64> = ok.iter().map(|r| r.stamps_ns[9].saturating_sub(r.stamps_ns[2]) as f64 / 1e6).collect();
    let (w, h) = (900.0, 620.0);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"20\" y=\"24\" font-size=\"15\">{}</text>\n",
        esc(title)
    );
    // Panel 1: histogram of end-to-end latency.
    let (x0, y0, pw, ph) = (60.0, 50.0, 800.0, 200.0);
    s.push_str(&format!(
        "<text x=\"{x0}\" y=\"{}\">end-to-end latency, {} OK requests (ms)</text>\n",
        y0 - 6.0,
        e2e.len()
    ));
    if !e2e.is_empty() {
        let lo = e2e.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = e2e.iter().cloned().fold(0.0, f64::max);
        let bins = 40usize;
        let span = (hi - lo).max(1e-6);
        let mut counts = vec![0usize; bins];
        for v in &e2e {
            counts[(((v - lo) / span) * bins as f64).min(bins as f64 - 1.0) as usize] += 1;
        }
        let cmax = *counts.iter().max().unwrap_or(&1) as f64;
        let bw = pw / bins as f64;
        for (i, c) in counts.iter().enumerate() {
            let bh = ph * *c as f64 / cmax;
            s.push_str(&format!(
                "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"#4477aa\"/>\n",
                x0 + i as f64 * bw,
                y0 + ph - bh,
                (bw - 1.0).max(0.5),
                bh
            ));
        }
        s.push_str(&format!(
            "<line x1=\"{x0}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/>\n<text x=\"{x0}\" y=\"{}\">{lo:.3}</text>\n<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{hi:.3}</text>\n<text x=\"{}\" y=\"{}\">count max {cmax}</text>\n",
            y0 + ph, x0 + pw, y0 + ph, y0 + ph + 14.0, x0 + pw, y0 + ph + 14.0, x0 + pw - 120.0, y0 + 12.0
        ));
    }
    // Panel 2: per-stage p50 and p99 (log scale, ms).
    let table = stage_table(rows);
    let (x0, y0, pw) = (200.0, 320.0, 560.0);
    s.push_str(&format!(
        "<text x=\"20\" y=\"{}\">per-stage latency, p50 (dark) and p99 (light), log scale</text>\n",
        y0 - 14.0
    ));
    let vmax = table.iter().map(|(_, p)| p.p99).fold(1e-3, f64::max);
    let lmin = -3.0f64; // 1 µs
    let lmax = vmax.log10().ceil().max(lmin + 1.0);
    let scale = |v: f64| pw * ((v.max(1e-3).log10() - lmin) / (lmax - lmin)).clamp(0.0, 1.0);
    for (i, (name, p)) in table.iter().enumerate() {
        let y = y0 + i as f64 * 26.0;
        s.push_str(&format!(
            "<text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\n",
            x0 - 8.0,
            y + 14.0,
            esc(name)
        ));
        s.push_str(&format!(
            "<rect x=\"{x0}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"9\" fill=\"#99bbdd\"/>\n",
            scale(p.p99)
        ));
        s.push_str(&format!(
            "<rect x=\"{x0}\" y=\"{:.1}\" width=\"{:.1}\" height=\"9\" fill=\"#224466\"/>\n",
            y + 9.0,
            scale(p.p50)
        ));
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\">{:.3} / {:.3}</text>\n",
            x0 + scale(p.p99) + 6.0,
            y + 14.0,
            p.p50,
            p.p99
        ));
    }
    s.push_str("</svg>\n");
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}
