//! `--rate-hz auto`: the highest control rate whose chunks outlast a timed round trip.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use lmoe_client::{ActQuery, ClientError, PolicyClient};
use lmoe_schema::Status;

use crate::report::{self, LedgerRow};

use super::{Robot, AUTO_MARGIN, AUTO_MAX_HZ, AUTO_WARMUP_STEPS};

/// `--rate-hz auto`: time [`AUTO_WARMUP_STEPS`] steps through the server end to end and take
/// the highest rate, at most [`AUTO_MAX_HZ`], at which a chunk's executed rows
/// (`n_action_steps`) last [`AUTO_MARGIN`] times the last (warm) one. Refusals while the camera
/// starts (`no_frame`) are retried; the rate and the reason in words.
pub(super) fn auto_rate(
    client: &mut PolicyClient,
    a: &Robot,
    stop: &AtomicBool,
) -> Result<(f64, String, Vec<LedgerRow>)> {
    let proprio = vec![0.0f32; a.dof];
    let give_up = Instant::now() + a.timeout.max(Duration::from_secs(60));
    let mut rows = Vec::new();
    // The last warm-up step: its round trip and the chunk's n_action_steps.
    let mut warm = (Duration::ZERO, 1);
    let mut last_refusal = String::from("no answer");
    while rows.len() < AUTO_WARMUP_STEPS {
        if stop.load(Ordering::SeqCst) {
            bail!("stopped during the warm-up of --rate-hz auto");
        }
        if Instant::now() > give_up {
            bail!(
                "--rate-hz auto: no warm-up step was answered in time (last: {last_refusal}); give a fixed --rate-hz"
            );
        }
        let mut q = ActQuery::new(&a.instruction, &proprio);
        q.camera = &a.camera;
        q.heads = &a.heads;
        q.max_frame_age = a.max_frame_age;
        q.noise_seed = a.noise_seed;
        let id = match client.send(&q) {
            Ok(id) => id,
            Err(ClientError::NoServer { .. }) => {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        match client.wait_for(id, a.timeout) {
            Ok(r) if r.status == Status::Ok => {
                warm = (r.round_trip(), (r.chunk.n_action_steps as usize).max(1));
                let mut row = LedgerRow::from_chunk(&r.chunk, r.status.name(), r.received_ns);
                row.proprio = proprio.clone();
                row.dropped = report::WARM_UP.into();
                rows.push(row);
            }
            Ok(r) => {
                last_refusal = format!("{}: {}", r.status.name(), r.chunk.error_text());
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e @ (ClientError::Timeout { .. } | ClientError::ServerGone { .. })) => last_refusal = e.to_string(),
            Err(e) => return Err(e.into()),
        }
    }
    let (step, steps) = warm;
    let fit = steps as f64 / (AUTO_MARGIN * step.as_secs_f64().max(1e-6));
    let hz = (fit.min(AUTO_MAX_HZ) * 10.0).floor().max(1.0) / 10.0;
    let why = match fit >= AUTO_MAX_HZ {
        true => format!(
            "the most it picks: a warm-up step took {:.1} ms end to end, far less than {steps} rows last",
            step.as_secs_f64() * 1e3
        ),
        false => format!(
            "the fastest at which a chunk's {steps} executed rows ({:.2} s) last {AUTO_MARGIN}x the warm-up step of {:.0} ms end to end (a fixed --rate-hz overrides)",
            steps as f64 / hz,
            step.as_secs_f64() * 1e3
        ),
    };
    Ok((hz, why, rows))
}

pub(super) fn median(v: &[f32]) -> f32 {
    lmoe_tools::pct::nearest_rank(&lmoe_tools::pct::sorted(v), 0.5)
}
