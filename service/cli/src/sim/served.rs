//! `lmoe sim run`: the same episodes through a live `lmoe serve`, as its camera and robot.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_client::{ActQuery, CameraPublisher, ClientError, FrameGeometry, Peer, PolicyClient, RtcQuery};
use lmoe_schema::{FrameSelector, PixelFormat};
use lmoe_sim::{BadAction, DIM, HEIGHT, WIDTH};

use crate::args::NamespaceArgs;
use crate::report;

use super::eval::{planned, report_episodes, EpisodeArgs, EpisodeRow};
use super::exec;

#[derive(Args)]
pub(super) struct RunArgs {
    #[command(flatten)]
    pub(super) ns: NamespaceArgs,
    /// How long to wait for each chunk (and for a server to appear at the start).
    #[arg(long, value_parser = crate::args::duration, default_value = "30s")]
    pub(super) timeout: Duration,
    #[command(flatten)]
    pub(super) episodes: EpisodeArgs,
    /// `--delay`, `--rtc` (sent on `NS/act_rtc`), `--no-align`, `--aggregate`: executed as the
    /// in-process evaluator does, on simulated ticks.
    #[command(flatten)]
    pub(super) delay: exec::DelayArgs,
    #[command(flatten)]
    pub(super) report: crate::report::ReportArgs,
}

pub(super) fn run_served(a: RunArgs, stop: Arc<AtomicBool>) -> Result<()> {
    if a.delay.rtc_guidance.is_some() {
        bail!("--rtc-guidance is the server's choice here (lmoe serve --rtc-guidance BETA); sim run sends the prefixes with --rtc");
    }
    let peer = Peer::new(&a.ns.namespace, "sim")?;
    let mut camera = CameraPublisher::new(&peer, (WIDTH * HEIGHT * 3) as usize)?;
    let mut client = PolicyClient::new(&peer)?;
    let geom = FrameGeometry::packed(WIDTH, HEIGHT, PixelFormat::Rgb8);
    let mut ledger = Vec::new();
    let t0 = Instant::now();
    let e = &a.episodes;
    let (mut rows, mut recs) = (Vec::new(), Vec::new());
    // Rows of a chunk to execute: the live checkpoint's n_action_steps.
    let steps = served_action_steps(&peer, a.timeout, &stop)?;
    for p in planned(e)? {
        if stop.load(Ordering::SeqCst) {
            bail!("stopped");
        }
        let instruction = e.instruction.clone().unwrap_or_else(|| p.task.instruction());
        let mut request =
            |frame: &image::RgbImage, proprio: [f32; DIM], r: usize, prefix: Option<lmoe_model::Prefix>| {
                let published = camera.publish(geom, None, |buf| {
                    for (d, s) in buf.iter_mut().zip(frame.as_raw()) {
                        d.write(*s);
                    }
                })?;
                let mut q = ActQuery::new(&instruction, &proprio);
                q.frame = FrameSelector::AtLeast(published.sequence);
                q.noise_seed = Some(lmoe_sim::eval_noise_seed(e.seed, p.ep, r as u64));
                // The prefix's row 0 is meant for the observation's tick: no shift.
                q.rtc = prefix.as_ref().map(|x| RtcQuery {
                    prefix: &x.actions,
                    prefix_dim: DIM,
                    delay: x.delay,
                    // The evaluator has cut the prefix to `horizon - s` rows already; the
                    // server cuts the same (a no-op then), and says so in its RtcInfo.
                    execution_horizon: a.delay.rtc_execution_horizon,
                    action_period: None,
                    prefix_start_ns: None,
                });
                let started = Instant::now();
                let reply = loop {
                    match client.request(&q, a.timeout) {
                        Err(ClientError::NoServer { .. })
                            if started.elapsed() < a.timeout && !stop.load(Ordering::SeqCst) =>
                        {
                            std::thread::sleep(Duration::from_millis(100));
                        }
                        r => break r?,
                    }
                };
                let received = reply.received_ns;
                let status = reply.status;
                let chunk = reply.ok().with_context(|| "the server refused a chunk")?;
                ledger.push(report::LedgerRow::from_chunk(&chunk, status.name(), received));
                if chunk.n_action_steps as usize != steps {
                    bail!("the server's checkpoint changed its n_action_steps during the run (a swap?)");
                }
                let rows = chunk.action_rows().context("a malformed chunk")?;
                anyhow::Ok(rows.iter().flat_map(|r| r.iter().copied()).collect::<Vec<f32>>())
            };
        let (result, rec) = exec::episode(&p.scene, p.task, steps, &a.delay, e.paths, &mut request)
            .map_err(|err| if err.is::<BadAction>() { err.context("the policy's chunk") } else { err })
            .with_context(|| format!("task {}, scene {}", p.task.index(), p.scene_index))?;
        rows.push(EpisodeRow { task: p.task.index(), instruction: instruction.clone(), scene: p.scene_index, result });
        recs.push(rec);
    }
    if let Some(p) = &a.report.ledger {
        report::write_ledger(p, &ledger)?;
    }
    if let Some(p) = &a.report.plot {
        report::write_svg(p, &format!("lmoe sim run, namespace {}", a.ns.namespace), &ledger)?;
    }
    if !a.report.json {
        println!("{}", report::format_table(&report::stage_table(&ledger)));
    }
    let label = format!("served ({})", a.ns.namespace);
    let x = exec::ExecSummary::of(&a.delay, &recs);
    report_episodes(e, label, "through lmoe serve", rows, Some(x), t0.elapsed(), a.report.json)
}

/// The live checkpoint's `n_action_steps`, from the server's status (waiting for a server up
/// to `timeout`).
pub(super) fn served_action_steps(peer: &Peer, timeout: Duration, stop: &AtomicBool) -> Result<usize> {
    let started = Instant::now();
    loop {
        let status = lmoe_client::ControlClient::new(peer).and_then(|c| c.status(timeout));
        match status {
            Ok(r) if r.live_action_steps > 0 => return Ok(r.live_action_steps as usize),
            Ok(_) => bail!("the server reports a checkpoint with no action steps"),
            Err(ClientError::NoServer { .. }) if started.elapsed() < timeout && !stop.load(Ordering::SeqCst) => {
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => return Err(e).context("asking the server for its checkpoint"),
        }
    }
}
