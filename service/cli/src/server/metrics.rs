//! `lmoe serve --metrics ADDR`: the server's counters and per-stage latency histograms as
//! Prometheus text on `http://ADDR/metrics`.
//!
//! The server loop owns every number: it records each answered request's stage durations
//! into histograms and, once per round, copies its [`Counters`] into counters and gauges, so
//! a scrape shows exactly what `lmoe status` shows. The HTTP side is one thread that only
//! renders; a scraper can neither slow the loop nor send it anything.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::time::Duration;

use anyhow::{Context, Result};
use metrics::{Counter, Gauge, Histogram};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

use lmoe_schema::{Counters, StageStamps, Status};

/// `PORT` (on 127.0.0.1) or `HOST:PORT`.
pub fn address(s: &str) -> std::result::Result<SocketAddr, String> {
    if let Ok(port) = s.parse::<u16>() {
        return Ok(SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), port));
    }
    s.parse::<SocketAddr>().map_err(|_| format!("'{s}': want PORT or HOST:PORT (e.g. 127.0.0.1:9100)"))
}

/// Server-side stages of an answered request: (name, from, to) as indices into its stamps
/// (`StageStamps::as_array`: capture, publish, request sent, server received, preprocess,
/// vision, LCVR and denoise done, response sent).
const STAGES: [(&str, usize, usize); 8] = [
    ("frame_age", 0, 3),
    ("request_transport", 2, 3),
    ("preprocess", 3, 4),
    ("vision", 4, 5),
    ("lcvr", 5, 6),
    ("denoise", 6, 7),
    ("respond", 7, 8),
    ("server", 3, 8),
];

/// Histogram buckets (s): 1-2-5 steps from 50 us to 20 s.
fn buckets() -> Vec<f64> {
    (-5..=1)
        .flat_map(|p| [1.0, 2.0, 5.0].map(|m| m * 10f64.powi(p)))
        .filter(|&b| (4.9e-5..=20.1).contains(&b))
        .collect()
}

/// Handles of every series, registered once at start-up.
pub struct Metrics {
    stages: Vec<Histogram>,
    batch: Histogram,
    responses: Vec<(Status, Counter)>,
    requests: Counter,
    abandoned: Counter,
    frames: Counter,
    bad_frames: Counter,
    swaps_ok: Counter,
    swaps_failed: Counter,
    control: Counter,
    ipc_errors: Counter,
    budget_waits: Counter,
    dead_nodes: Counter,
    version: Gauge,
    heap: Gauge,
    waiting: Gauge,
    uptime: Gauge,
}

impl Metrics {
    /// Install the Prometheus recorder and serve it on `addr`; returns the handles and the
    /// bound address (port 0 picks a free one).
    pub fn serve(addr: SocketAddr) -> Result<(Self, SocketAddr)> {
        let handle = PrometheusBuilder::new()
            .set_buckets_for_metric(Matcher::Full("lmoe_stage_seconds".into()), &buckets())
            .context("metrics buckets")?
            .set_buckets_for_metric(Matcher::Full("lmoe_batch_size".into()), &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0])
            .context("batch size buckets")?
            .install_recorder()
            .context("installing the metrics recorder")?;
        let http = tiny_http::Server::http(addr).map_err(|e| anyhow::anyhow!("--metrics {addr}: {e}"))?;
        let bound = http.server_addr().to_ip().context("--metrics: not an IP listener")?;
        std::thread::Builder::new().name("metrics".into()).spawn(move || answer(http, handle))?;
        metrics::describe_histogram!(
            "lmoe_stage_seconds",
            metrics::Unit::Seconds,
            "Server-side stages of each OK chunk, from its wire stamps"
        );
        metrics::describe_counter!("lmoe_responses_total", "Act responses sent, by status");
        metrics::describe_histogram!("lmoe_batch_size", "Act requests computed together in one batch (--max-batch)");
        metrics::describe_counter!("lmoe_head_set_responses_total", "Act responses sent, by head set and outcome");
        metrics::describe_counter!(
            "lmoe_deadline_requests_total",
            "OK chunks whose request said a deadline, by head set"
        );
        metrics::describe_counter!("lmoe_deadline_misses_total", "OK chunks sent after their deadline, by head set");
        metrics::describe_gauge!("lmoe_head_set_version", "Each head set's live checkpoint version");
        Ok((Self::register(), bound))
    }

    fn register() -> Self {
        let stages =
            STAGES.iter().map(|(name, _, _)| metrics::histogram!("lmoe_stage_seconds", "stage" => *name)).collect();
        let responses = Status::ALL
            .iter()
            .filter(|s| s.is_server_act())
            .map(|s| (*s, metrics::counter!("lmoe_responses_total", "status" => s.name())))
            .collect();
        Self {
            stages,
            batch: metrics::histogram!("lmoe_batch_size"),
            responses,
            requests: metrics::counter!("lmoe_requests_total"),
            abandoned: metrics::counter!("lmoe_requests_abandoned_total"),
            frames: metrics::counter!("lmoe_frames_received_total"),
            bad_frames: metrics::counter!("lmoe_frames_bad_total"),
            swaps_ok: metrics::counter!("lmoe_swaps_total", "outcome" => "ok"),
            swaps_failed: metrics::counter!("lmoe_swaps_total", "outcome" => "failed"),
            control: metrics::counter!("lmoe_control_requests_total"),
            ipc_errors: metrics::counter!("lmoe_ipc_errors_total"),
            budget_waits: metrics::counter!("lmoe_budget_waits_total"),
            dead_nodes: metrics::counter!("lmoe_dead_nodes_cleaned_total"),
            version: metrics::gauge!("lmoe_checkpoint_version"),
            heap: metrics::gauge!("lmoe_heap_live_bytes"),
            waiting: metrics::gauge!("lmoe_requests_waiting"),
            uptime: metrics::gauge!("lmoe_uptime_seconds"),
        }
    }

    /// One response sent with `status`; an OK chunk's stages go into the histograms.
    pub fn response(&self, status: Status, stamps: &StageStamps) {
        if let Some((_, c)) = self.responses.iter().find(|(s, _)| *s == status) {
            c.increment(1);
        }
        if status == Status::Ok {
            let s = stamps.as_array();
            for ((_, a, b), h) in STAGES.iter().zip(&self.stages) {
                h.record(Duration::from_nanos(s[*b].saturating_sub(s[*a])).as_secs_f64());
            }
        }
    }

    /// A response of head set `heads`: OK or not, whether it had a deadline, and whether an
    /// OK chunk missed it.
    pub fn head_set(&self, heads: &str, ok: bool, with_deadline: bool, missed: bool) {
        let outcome = if ok { "ok" } else { "error" };
        metrics::counter!("lmoe_head_set_responses_total", "heads" => heads.to_string(), "outcome" => outcome)
            .increment(1);
        if with_deadline {
            metrics::counter!("lmoe_deadline_requests_total", "heads" => heads.to_string()).increment(1);
        }
        if missed {
            metrics::counter!("lmoe_deadline_misses_total", "heads" => heads.to_string()).increment(1);
        }
    }

    /// Each head set's live checkpoint version.
    pub fn versions<'a>(&self, sets: impl IntoIterator<Item = (&'a str, u64)>) {
        for (heads, version) in sets {
            metrics::gauge!("lmoe_head_set_version", "heads" => heads.to_string()).set(version as f64);
        }
    }

    /// A batch of `size` admitted requests went to the inference thread.
    pub fn batch(&self, size: usize) {
        self.batch.record(size as f64);
    }

    /// The server's counters as they are now (the same numbers `lmoe status` reports).
    pub fn counters(&self, c: &Counters, live_version: u64) {
        self.requests.absolute(c.requests);
        self.abandoned.absolute(c.requests_abandoned);
        self.frames.absolute(c.frames_received);
        self.bad_frames.absolute(c.bad_frames);
        self.swaps_ok.absolute(c.swaps_ok);
        self.swaps_failed.absolute(c.swaps_failed);
        self.control.absolute(c.control_requests);
        self.ipc_errors.absolute(c.ipc_errors);
        self.budget_waits.absolute(c.budget_waits);
        self.dead_nodes.absolute(c.dead_nodes_cleaned);
        self.version.set(live_version as f64);
        self.heap.set(c.heap_live_bytes as f64);
        self.waiting.set(c.requests_waiting as f64);
        self.uptime.set(c.uptime_ns as f64 * 1e-9);
    }
}

/// Answer scrapes until the process ends: `GET /metrics` gets the text, anything else 404
/// (or 405 for other methods). Nothing a client sends reaches the server loop.
fn answer(http: tiny_http::Server, handle: PrometheusHandle) {
    let text_type = tiny_http::Header::from_bytes("Content-Type", "text/plain; version=0.0.4; charset=utf-8")
        .expect("a valid header");
    for req in http.incoming_requests() {
        let path = req.url().split('?').next().unwrap_or("");
        let resp = if *req.method() != tiny_http::Method::Get {
            tiny_http::Response::from_string("only GET\n").with_status_code(405)
        } else if path == "/metrics" {
            handle.run_upkeep();
            tiny_http::Response::from_string(handle.render()).with_header(text_type.clone())
        } else {
            tiny_http::Response::from_string("see /metrics\n").with_status_code(404)
        };
        // A scraper that hangs up early is its own problem.
        let _ = req.respond(resp);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bare_port_listens_on_loopback_and_bad_addresses_are_refused() {
        assert_eq!(address("9100").unwrap(), "127.0.0.1:9100".parse().unwrap());
        assert_eq!(address("0.0.0.0:9100").unwrap(), "0.0.0.0:9100".parse().unwrap());
        assert_eq!(address("[::1]:9").unwrap(), "[::1]:9".parse().unwrap());
        for bad in ["", "localhost", "127.0.0.1", "70000", "1.2.3.4:x"] {
            assert!(address(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn buckets_rise_from_50_us_to_20_s() {
        let b = buckets();
        assert!(b.windows(2).all(|w| w[0] < w[1]));
        assert!((b[0] - 5e-5).abs() < 1e-12 && (b[b.len() - 1] - 20.0).abs() < 1e-9, "{b:?}");
    }
}
