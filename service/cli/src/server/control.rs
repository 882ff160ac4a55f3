//! The control service's answers: status, counters, swaps.

use lmoe_client::monotonic_ns;
use lmoe_client::server::ActiveControl;
use lmoe_schema::{CheckedControl, ControlResponse, Counters, HeadSetInfo, Pod, Status, MAX_HEAD_SETS, MAX_HISTORY};

use super::live::LoadDone;
use super::Server;

impl Server {
    pub(super) fn status_response(&self) -> ControlResponse {
        let mut r = ControlResponse::zeroed();
        let live = self.models.live();
        r.live_version = live.version;
        r.live_hash = live.hash;
        r.set_live_source(&live.source);
        let c = &live.policy.config;
        (r.live_proprio_dim, r.live_action_dim, r.live_horizon, r.live_action_steps) =
            (c.proprio_dim as u32, c.action_dim as u32, c.horizon as u32, c.n_action_steps as u32);
        r.counters = self.counters_now();
        let h = self.models.history();
        let skip = h.len().saturating_sub(MAX_HISTORY);
        for (i, rec) in h.iter().skip(skip).enumerate() {
            r.history[i] = *rec;
        }
        r.n_history = (h.len() - skip) as u32;
        let sets = self.models.all_live();
        for (i, l) in sets.iter().take(MAX_HEAD_SETS).enumerate() {
            let mut info = HeadSetInfo::zeroed();
            (info.version, info.hash) = (l.version, l.hash);
            (info.requests, info.deadline_misses) = self.head_stats.get(&l.heads).copied().unwrap_or_default();
            let c = &l.policy.config;
            (info.proprio_dim, info.action_dim, info.horizon, info.action_steps) =
                (c.proprio_dim as u32, c.action_dim as u32, c.horizon as u32, c.n_action_steps as u32);
            info.precision = super::precision_code(l.policy.heads_precision());
            info.set_name(&l.heads);
            info.set_source(&l.source);
            r.head_sets[i] = info;
        }
        r.n_head_sets = sets.len().min(MAX_HEAD_SETS) as u32;
        r.backbone_precision = super::precision_code(self.models.engine.backbone().precision());
        r
    }

    /// The counters with the live values filled in (uptime, heap, dead-node scans).
    pub(super) fn counters_now(&self) -> Counters {
        let mut c = self.counters;
        c.uptime_ns = monotonic_ns() - self.started_ns;
        c.heap_live_bytes = lmoe_tools::heap::live_bytes();
        c.dead_nodes_unremovable = self.ports.unremovable_dead_nodes();
        c.dead_node_scan_running_ms = lmoe_client::janitor::running_for().as_millis() as u64;
        c
    }

    pub(super) fn control(&mut self, req: ActiveControl) {
        self.counters.control_requests += 1;
        let mut r = self.status_response();
        match req.payload().validate() {
            Err(e) => {
                r.final_response = 1;
                r.set_message(e.status(), &e.to_string());
            }
            Ok(CheckedControl::Status) => {
                r.final_response = 1;
                // What each thread got (policy, nice, CPUs), for `lmoe status`.
                r.set_message(Status::Ok, &format!("threads: {}", crate::placement::summary(std::process::id())));
            }
            Ok(CheckedControl::Swap { path, heads }) => {
                let (path, heads) = (path.to_string(), heads.to_string());
                match self.models.start_swap(&heads, &path) {
                    Ok(ticket) => {
                        let name = if heads.is_empty() { self.models.live().heads.clone() } else { heads };
                        tracing::info!(ticket, path = %path, heads = %name, "swap: loading");
                        r.ticket = ticket;
                        r.set_message(
                            Status::Accepted,
                            &format!("loading {path} as ticket {ticket} for head set '{name}'"),
                        );
                        if let Err(e) = self.ports.respond_control(&req, r) {
                            tracing::warn!(error = %e, "could not answer a swap request");
                        }
                        self.pending_swaps.push((ticket, req));
                        return;
                    }
                    Err(refused) => {
                        self.logged.warn("swap refused", &format!("{path}: {}", refused.message));
                        self.counters.swaps_failed += 1;
                        r = self.status_response();
                        r.final_response = 1;
                        r.set_message(refused.status, &refused.message);
                    }
                }
            }
        }
        if let Err(e) = self.ports.respond_control(&req, r) {
            tracing::warn!(error = %e, "could not answer a control request");
        }
    }

    pub(super) fn finish_swap(&mut self, d: LoadDone) {
        match &d.outcome {
            Ok(v) => {
                self.counters.swaps_ok += 1;
                tracing::info!(ticket = d.ticket, version = v, heads = %d.heads, "swap: live");
                if let (Some(r), Ok(live)) = (&self.recorder, self.models.live_named(&d.heads)) {
                    let arg = crate::models::checkpoint_arg(&live.policy, &live.source);
                    r.checkpoint(live.version, live.hash, arg);
                }
            }
            Err(refused) => {
                self.counters.swaps_failed += 1;
                let detail = format!("ticket {} ({}): {}", d.ticket, refused.status.name(), refused.message);
                self.logged.warn("swap failed; the old checkpoint keeps serving", &detail);
            }
        }
        let Some(pos) = self.pending_swaps.iter().position(|(t, _)| *t == d.ticket) else { return };
        let (_, req) = self.pending_swaps.swap_remove(pos);
        let mut r = self.status_response();
        r.ticket = d.ticket;
        r.final_response = 1;
        match d.outcome {
            Ok(v) => r.set_message(
                Status::Ok,
                &format!("ticket {} is live as version {v} of head set '{}'", d.ticket, d.heads),
            ),
            Err(refused) => r.set_message(refused.status, &refused.message),
        }
        if let Err(e) = self.ports.respond_control(&req, r) {
            tracing::debug!(error = %e, "swap client gone before the load ended");
        }
    }
}
