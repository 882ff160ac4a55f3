//! `lmoe swap` and `lmoe status`: the control service from the command line.

use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_client::{ControlClient, Peer};
use lmoe_schema::{ControlResponse, Status};
use serde_json::json;

#[derive(Args, Debug, Clone)]
pub struct Swap {
    /// The checkpoint to switch to (resolved by the server; relative to its
    /// --checkpoint-dir when it has one).
    #[arg(long)]
    pub checkpoint: String,
    /// The head set to replace (`lmoe serve --checkpoint NAME=FILE`); the others keep
    /// serving. Default: the server's default head set.
    #[arg(long, value_name = "NAME")]
    pub name: Option<String>,
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    /// Wait until the load has ended and report whether it went live.
    #[arg(long)]
    pub wait: bool,
    /// How long to wait for the server's answer (and, with --wait, for the load).
    #[arg(long, default_value = "120s", value_parser = crate::args::duration)]
    pub timeout: Duration,
}

#[derive(Args, Debug, Clone)]
pub struct StatusArgs {
    #[command(flatten)]
    pub ns: crate::args::NamespaceArgs,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// How long to wait for the server's answer.
    #[arg(long, default_value = "5s", value_parser = crate::args::duration)]
    pub timeout: Duration,
    /// A health check for service managers and scripts: one line, and exit status 0 only
    /// when a server answers within --timeout with a live checkpoint (a server still starting
    /// is waited for until then).
    #[arg(long, conflicts_with = "json")]
    pub check: bool,
}

/// A backbone precision code's name (`f32`, `bf16`, `int8`).
fn precision_name(code: u32) -> &'static str {
    match code {
        lmoe_schema::PRECISION_F32 => "f32",
        lmoe_schema::PRECISION_BF16 => "bf16 (opt-in)",
        lmoe_schema::PRECISION_INT8 => "int8 (opt-in)",
        _ => "unknown",
    }
}

fn status_name(code: u32) -> &'static str {
    Status::from_code(code).map_or("unknown", |s| s.name())
}

pub fn swap(a: Swap) -> Result<()> {
    let peer = Peer::new(&a.ns.namespace, "swap")?;
    let ctl = ControlClient::new(&peer)?;
    // The path is sent as given; the server resolves it (the CLI may run elsewhere).
    let out = ctl.swap_heads(a.name.as_deref().unwrap_or(""), &a.checkpoint, a.wait, a.timeout)?;
    let first = &out.first;
    if first.status() != Some(Status::Accepted) {
        bail!("swap refused ({}): {}", status_name(first.status), first.message_text());
    }
    println!("swap accepted: ticket {}: {}", first.ticket, first.message_text());
    if let Some(last) = &out.last {
        if last.status() != Some(Status::Ok) {
            bail!(
                "swap failed ({}): {}; version {} keeps serving",
                status_name(last.status),
                last.message_text(),
                last.live_version
            );
        }
        let heads = a.name.as_deref().unwrap_or("");
        let set = last.head_sets().iter().find(|h| heads.is_empty() || h.name_text() == heads).copied();
        println!("swap done: {} (hash {:016x})", last.message_text(), set.map_or(last.live_hash, |s| s.hash));
    }
    Ok(())
}

/// `status --check`: `serving ...` or an error that starts with `not serving`.
fn check(a: &StatusArgs) -> Result<()> {
    let ns = &a.ns.namespace;
    // A server that is still starting (loading its model) counts until --timeout ends, so a
    // service manager can wait on this for readiness.
    let deadline = std::time::Instant::now() + a.timeout;
    let answer = loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        match Peer::new(ns, "status").and_then(|peer| ControlClient::new(&peer).and_then(|ctl| ctl.status(left))) {
            Ok(r) => break r,
            Err(e) if left > Duration::from_millis(100) => {
                tracing::debug!(error = %e, "not serving yet");
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => return Err(e).with_context(|| format!("not serving in namespace '{ns}'")),
        }
    };
    if answer.live_version == 0 {
        bail!("not serving in namespace '{ns}': the server has no live checkpoint");
    }
    println!(
        "serving in namespace '{ns}': checkpoint version {} ({}), up {:.1} s, {} requests ({} ok)",
        answer.live_version,
        answer.live_source_text(),
        answer.counters.uptime_ns as f64 / 1e9,
        answer.counters.requests,
        answer.counters.responses_ok
    );
    Ok(())
}

fn history_json(r: &ControlResponse) -> serde_json::Value {
    json!(r
        .history()
        .iter()
        .map(|h| json!({
            "ticket": h.ticket,
            "version": h.version,
            "hash": format!("{:016x}", h.hash),
            "status": status_name(h.status),
            "source": h.source_text(),
            "reason": h.reason_text(),
            "heads": h.heads_text(),
            "load_ms": if h.finished_ns > 0 { (h.finished_ns - h.requested_ns) as f64 / 1e6 } else { -1.0 },
        }))
        .collect::<Vec<_>>())
}

pub fn status(a: StatusArgs) -> Result<()> {
    if a.check {
        return check(&a);
    }
    let peer = Peer::new(&a.ns.namespace, "status")?;
    let ctl = ControlClient::new(&peer)?;
    let r = ctl.status(a.timeout)?;
    let c = r.counters;
    if a.json {
        println!(
            "{}",
            json!({
                "live": {
                    "version": r.live_version, "hash": format!("{:016x}", r.live_hash), "source": r.live_source_text(),
                    "proprio_dim": r.live_proprio_dim, "action_dim": r.live_action_dim, "horizon": r.live_horizon,
                    "action_steps": r.live_action_steps,
                },
                "backbone_precision": precision_name(r.backbone_precision),
                "head_sets": r.head_sets().iter().map(|h| json!({
                    "name": h.name_text(), "version": h.version, "hash": format!("{:016x}", h.hash),
                    "source": h.source_text(), "proprio_dim": h.proprio_dim, "action_dim": h.action_dim,
                    "horizon": h.horizon, "action_steps": h.action_steps, "requests": h.requests,
                    "deadline_misses": h.deadline_misses, "precision": precision_name(h.precision),
                })).collect::<Vec<_>>(),
                "history": history_json(&r),
                "threads": r.message_text().strip_prefix("threads: ").unwrap_or(""),
                "counters": {
                    "uptime_s": c.uptime_ns as f64 / 1e9, "frames_received": c.frames_received, "bad_frames": c.bad_frames,
                    "requests": c.requests, "responses_ok": c.responses_ok, "responses_error": c.responses_error,
                    "swaps_ok": c.swaps_ok, "swaps_failed": c.swaps_failed, "control_requests": c.control_requests,
                    "dead_nodes_cleaned": c.dead_nodes_cleaned, "heap_live_bytes": c.heap_live_bytes,
                    "requests_abandoned": c.requests_abandoned, "requests_waiting": c.requests_waiting,
                    "ipc_errors": c.ipc_errors, "budget_waits": c.budget_waits,
                    "dead_nodes_unremovable": c.dead_nodes_unremovable,
                    "dead_node_scan_running_ms": c.dead_node_scan_running_ms,
                    "deadline_requests": c.deadline_requests, "deadline_misses": c.deadline_misses,
                },
            })
        );
        return Ok(());
    }
    println!("live checkpoint: version {} hash {:016x}: {}", r.live_version, r.live_hash, r.live_source_text());
    println!(
        "shapes: proprio_dim {}, action_dim {}, horizon {} ({} executed per chunk)",
        r.live_proprio_dim, r.live_action_dim, r.live_horizon, r.live_action_steps
    );
    println!("backbone precision: {}", precision_name(r.backbone_precision));
    if let Some(t) = r.message_text().strip_prefix("threads: ") {
        println!("threads: {t}");
    }
    println!("head sets (the default first):");
    for h in r.head_sets() {
        println!(
            "  {:<16} version {:>3} hash {:016x}  {} heads  {} requests, {} deadline misses  {}",
            h.name_text(),
            h.version,
            h.hash,
            precision_name(h.precision),
            h.requests,
            h.deadline_misses,
            h.source_text()
        );
    }
    println!("load history (oldest first):");
    for h in r.history() {
        println!(
            "  ticket {:>3}  {:<16} {:<12} version {:>3}  {}  ({})",
            h.ticket,
            status_name(h.status),
            h.heads_text(),
            h.version,
            h.source_text(),
            h.reason_text()
        );
    }
    println!(
        "counters: uptime {:.1} s, frames {}, bad frames {}, requests {} ({} ok, {} errors, {} abandoned, {} waiting), \
         deadlines {} ({} missed), swaps {} ok / {} failed, dead nodes cleaned {} ({} unremovable), ipc errors {}, \
         budget waits {}, heap {:.1} MiB",
        c.uptime_ns as f64 / 1e9,
        c.frames_received,
        c.bad_frames,
        c.requests,
        c.responses_ok,
        c.responses_error,
        c.requests_abandoned,
        c.requests_waiting,
        c.deadline_requests,
        c.deadline_misses,
        c.swaps_ok,
        c.swaps_failed,
        c.dead_nodes_cleaned,
        c.dead_nodes_unremovable,
        c.ipc_errors,
        c.budget_waits,
        c.heap_live_bytes as f64 / (1 << 20) as f64
    );
    Ok(())
}
