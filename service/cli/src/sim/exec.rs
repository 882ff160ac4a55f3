//! Closed-loop episodes with an inference delay counted in control ticks: the policy's
//! chunk for an observation before tick `t` arrives for tick `t + delay`, while the arm
//! runs what it has queued. The robot's own [`Executor`] decides which rows run.

use clap::Args;
use image::RgbImage;
use lmoe_client::exec::{Executor, Offer};
use lmoe_model::{Prefix, RtcForm};
use lmoe_sim::{render_into, BadAction, EpisodeResult, Outcome, Scene, Task, World, DIM, HEIGHT, WIDTH};
use lmoe_tools::pct::{nearest_rank, sorted};
use serde::Serialize;

use crate::args::ExecArgs;

/// `lmoe sim eval`'s execution flags.
#[derive(Args, Debug, Clone)]
pub struct DelayArgs {
    /// Inference takes this many control ticks: a chunk asked for before tick t is there
    /// for tick t + DELAY, and the arm runs its queue (or holds still) meanwhile.
    #[arg(long, default_value_t = 0)]
    pub delay: u64,
    /// Real-time chunking: each request carries the queued rows as the new chunk's known
    /// prefix (its first DELAY rows held to them, the overlap blended); implies aligned,
    /// latest.
    #[arg(long, conflicts_with_all = ["no_align", "aggregate"])]
    pub rtc: bool,
    /// With --rtc: the guidance form (a backward pass through the denoiser and the expert at
    /// every DDIM step, weight clipped at BETA; the paper's 5) instead of the gradient-free
    /// inpainting. `sim eval` only: a server answers with the form it was started with
    /// (`lmoe serve --rtc-guidance`).
    #[arg(long, value_name = "BETA", requires = "rtc")]
    pub rtc_guidance: Option<f32>,
    /// With --rtc: the execution horizon s of the paper; the prefix's first `horizon - s` rows
    /// overlap the new chunk (the delay's rows held, the rest blended by the soft mask; the
    /// rest of the chunk is free). Default: the overlap is the DELAY rows that run during
    /// inference, all held, none blended (as `lmoe serve` without one).
    #[arg(long, value_name = "S", requires = "rtc")]
    pub rtc_execution_horizon: Option<usize>,
    /// Aligned modes: ask for the next chunk once row n_action_steps is due, so each chunk
    /// runs n_action_steps rows (rows DELAY..DELAY+n_action_steps) at any delay, as at zero
    /// delay, rather than n_action_steps - DELAY rows from an earlier request (the default:
    /// the next chunk lands as row n_action_steps would run). The horizon must hold them.
    #[arg(long, conflicts_with = "no_align")]
    pub keep_cadence: bool,
    /// Aligned modes: condition each request on the proprio the arm will have when the chunk
    /// lands (the arm's own controller run through the DELAY queued rows), and run the chunk
    /// from its row 0 then: the rows of a chunk are meant for the ticks after the delay.
    #[arg(long, conflicts_with_all = ["no_align", "rtc"])]
    pub forecast: bool,
    #[command(flatten)]
    pub exec: ExecArgs,
}

impl DelayArgs {
    /// How the prefix is enforced.
    pub fn rtc_form(&self) -> RtcForm {
        self.rtc_guidance.map_or(RtcForm::Inpaint, |beta| RtcForm::Guidance { beta })
    }

    pub fn label(&self) -> String {
        let s = self.rtc_execution_horizon.map_or(String::new(), |s| format!(", execution horizon {s}"));
        let base = if let Some(b) = self.rtc_guidance {
            format!("real-time chunking, guidance beta {b}{s} (aligned, latest)")
        } else if self.rtc {
            format!("real-time chunking{s} (aligned, latest)")
        } else {
            self.exec.label()
        };
        let base = if self.forecast { format!("{base}, forecast proprio") } else { base };
        if self.keep_cadence {
            format!("{base}, n_action_steps rows a chunk")
        } else {
            base
        }
    }
}

/// What one episode's execution looked like.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ExecRecord {
    /// `|a_first_new - a_last_old|` in (x, y) at every switch from one chunk to the next.
    pub boundary_jumps: Vec<f32>,
    /// `|a_t - a_t-1|` in (x, y) between two rows of the same chunk.
    pub within_steps: Vec<f32>,
    /// The tick each action ran minus the tick it was meant for.
    pub timing_errors: Vec<i64>,
    /// `d` of every chunk taken.
    pub delays: Vec<u64>,
    pub late: u64,
    /// Ticks with nothing queued (the arm held still).
    pub starved: u64,
}

/// The (x, y) distance between two actions.
fn planar(a: &[f32], b: &[f32]) -> f32 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Whether the robot asks for a chunk before `tick`: aligned, when the row due plus the
/// delay reaches the chunk's `steps` (its answer then lands as row `steps` would run), or
/// with `keep_cadence` when row `steps` itself is due (each chunk then runs `steps` rows);
/// unaligned, when what is queued lasts no longer than the delay (lmoe's latency rule).
fn wants_chunk(ex: &Executor, tick: u64, delay: u64, steps: usize, keep_cadence: bool) -> bool {
    if ex.aligned() {
        let lead = if keep_cadence { 0 } else { delay };
        ex.next_row(tick).is_none_or(|r| r as u64 + lead >= steps as u64)
    } else {
        ex.remaining(tick) as u64 <= delay
    }
}

/// Run one episode: `policy(frame, proprio, request_index, prefix)` gives a chunk (rows of
/// `DIM`, row-major), which arrives `a.delay` ticks after its observation.
pub fn episode<E: From<BadAction>>(
    scene: &Scene,
    task: Task,
    steps: usize,
    a: &DelayArgs,
    keep_path: bool,
    mut policy: impl FnMut(&RgbImage, [f32; DIM], usize, Option<Prefix>) -> Result<Vec<f32>, E>,
) -> Result<(EpisodeResult, ExecRecord), E> {
    let mut w = World::new(scene, task);
    let mut frame = RgbImage::new(WIDTH, HEIGHT);
    let mut ex = a.exec.executor();
    if a.rtc {
        ex = Executor::new(lmoe_client::exec::Start::Aligned, lmoe_client::exec::Aggregate::Latest);
    }
    let mut rec = ExecRecord::default();
    let mut pending: Option<(u64, u64, Vec<f32>)> = None;
    let (mut chunks, mut path) = (0, Vec::new());
    // The last executed action and the observation tick of its chunk.
    let mut last: Option<(Vec<f32>, u64)> = None;
    // Rows of the last chunk that came (the policy's horizon).
    let mut horizon = usize::MAX;
    let mut tick = 0u64;
    loop {
        if pending.is_none() && wants_chunk(&ex, tick, a.delay, steps, a.keep_cadence) {
            render_into(&w, &mut frame);
            let overlap = a.rtc_execution_horizon.map_or(a.delay as usize, |s| horizon.saturating_sub(s));
            let prefix = a.rtc.then(|| ex.leftover(tick)).map(|mut l| {
                l.truncate(overlap);
                l
            });
            let prefix = prefix.filter(|l| !l.is_empty()).map(|l| Prefix {
                delay: (a.delay as usize).min(l.len()),
                actions: l.concat(),
                offset: 0,
                form: a.rtc_form(),
            });
            // With a forecast the observation is the arm as the chunk will find it, DELAY
            // ticks on: the rows queued until then run first.
            let (proprio, obs) = match a.forecast {
                true => {
                    let queued = ex.leftover(tick);
                    let ahead = &queued[..queued.len().min(a.delay as usize)];
                    (lmoe_sim::world::forecast_proprio(w.proprio(), ahead), tick + a.delay)
                }
                false => (w.proprio(), tick),
            };
            let c = policy(&frame, proprio, chunks, prefix)?;
            chunks += 1;
            if c.is_empty() || !c.len().is_multiple_of(DIM) {
                return Err(BadAction(c).into());
            }
            pending = Some((tick + a.delay, obs, c));
        }
        if let Some((_, obs, c)) = pending.take_if(|p| p.0 <= tick) {
            let rows: Vec<&[f32]> = c.chunks(DIM).collect();
            horizon = rows.len();
            match ex.offer(&rows, steps, obs, tick) {
                Offer::Taken { delay } => rec.delays.push(delay),
                Offer::Late { .. } => rec.late += 1,
                Offer::NonFinite => return Err(BadAction(c).into()),
            }
        }
        let action = match ex.next(tick) {
            Some(due) => {
                rec.timing_errors.push(tick as i64 - due.meant_tick as i64);
                let chunk_id = due.meant_tick - due.row as u64;
                if let Some((prev, prev_id)) = &last {
                    let step = planar(prev, &due.action);
                    if *prev_id == chunk_id {
                        rec.within_steps.push(step);
                    } else {
                        rec.boundary_jumps.push(step);
                    }
                }
                last = Some((due.action.clone(), chunk_id));
                due.action
            }
            None => {
                rec.starved += 1;
                last = None;
                w.proprio().to_vec()
            }
        };
        if keep_path {
            path.push(w.proprio());
        }
        if let Some(o) = w.step(&action)? {
            if keep_path {
                path.push(w.proprio());
            }
            let result =
                EpisodeResult { outcome: o.name(), success: o == Outcome::Success, ticks: w.tick, chunks, path };
            return Ok((result, rec));
        }
        tick += 1;
    }
}

/// The execution figures of a set of episodes.
#[derive(Debug, Clone, Serialize)]
pub struct ExecSummary {
    pub mode: String,
    pub delay_ticks: u64,
    pub boundary_jump_p50: f32,
    pub boundary_jump_p95: f32,
    pub boundary_jump_max: f32,
    pub within_step_p50: f32,
    /// `boundary_jump_p50 / within_step_p50`: 1 is a switch no larger than a usual step.
    pub jump_ratio_p50: f32,
    pub timing_error_p50: i64,
    pub timing_error_p99: i64,
    pub chunks_taken: usize,
    pub chunks_late: u64,
    pub starved_ticks: u64,
}

impl ExecSummary {
    pub fn of(a: &DelayArgs, recs: &[ExecRecord]) -> Self {
        let cat = |f: fn(&ExecRecord) -> &Vec<f32>| recs.iter().flat_map(|r| f(r).iter().copied()).collect::<Vec<_>>();
        let jumps = sorted(&cat(|r| &r.boundary_jumps));
        let within = sorted(&cat(|r| &r.within_steps));
        let errors: Vec<i64> = sorted(&recs.iter().flat_map(|r| r.timing_errors.iter().copied()).collect::<Vec<_>>());
        let (j50, w50) = (nearest_rank(&jumps, 0.5), nearest_rank(&within, 0.5));
        Self {
            mode: a.label(),
            delay_ticks: a.delay,
            boundary_jump_p50: j50,
            boundary_jump_p95: nearest_rank(&jumps, 0.95),
            boundary_jump_max: nearest_rank(&jumps, 1.0),
            within_step_p50: w50,
            jump_ratio_p50: if w50 > 0.0 { j50 / w50 } else { f32::NAN },
            timing_error_p50: nearest_rank(&errors, 0.5),
            timing_error_p99: nearest_rank(&errors, 0.99),
            chunks_taken: recs.iter().map(|r| r.delays.len()).sum(),
            chunks_late: recs.iter().map(|r| r.late).sum(),
            starved_ticks: recs.iter().map(|r| r.starved).sum(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(delay: u64, no_align: bool, rtc: bool) -> DelayArgs {
        let exec = ExecArgs { no_align, aggregate: lmoe_client::exec::Aggregate::Latest };
        DelayArgs {
            delay,
            rtc,
            rtc_guidance: None,
            rtc_execution_horizon: None,
            keep_cadence: false,
            forecast: false,
            exec,
        }
    }

    /// A policy whose chunk walks from the observed position in rows of +0.01 in x, and
    /// remembers each request's prefix.
    fn walker(
        prefixes: &mut Vec<Option<Prefix>>,
    ) -> impl FnMut(&RgbImage, [f32; DIM], usize, Option<Prefix>) -> Result<Vec<f32>, BadAction> + '_ {
        move |_, p, _, prefix| {
            prefixes.push(prefix);
            Ok((0..16).flat_map(|i| [p[0] + 0.01 * (i + 1) as f32, p[1], 0.0]).collect())
        }
    }

    #[test]
    fn aligned_rows_run_on_their_ticks_and_unaligned_ones_replay_the_past() {
        let scene = Scene::from_seed(lmoe_sim::eval_scene_seed(0, 0));
        let task = Task::all()[0];
        for (no_align, want_err) in [(false, 0), (true, 4)] {
            let mut pre = Vec::new();
            let (_, rec) = episode(&scene, task, 8, &args(4, no_align, false), false, walker(&mut pre)).unwrap();
            assert!(rec.delays.iter().all(|&d| d == 4), "{:?}", rec.delays);
            assert_eq!(rec.starved, 4, "the first chunk arrives at tick 4");
            let errs: std::collections::BTreeSet<i64> = rec.timing_errors.iter().copied().collect();
            assert_eq!(errs.into_iter().collect::<Vec<_>>(), vec![want_err], "no_align {no_align}");
            assert!(pre.iter().all(Option::is_none));
        }
    }

    #[test]
    fn a_forecast_request_sees_the_arm_as_its_chunk_will_find_it() {
        let scene = Scene::from_seed(lmoe_sim::eval_scene_seed(0, 3));
        let a = DelayArgs { forecast: true, ..args(4, false, false) };
        let mut seen = Vec::new();
        let policy = |_: &RgbImage, p: [f32; DIM], _: usize, _: Option<Prefix>| -> Result<Vec<f32>, BadAction> {
            seen.push(p);
            Ok((0..16).flat_map(|i| [p[0] + 0.01 * (i + 1) as f32, p[1], 0.0]).collect())
        };
        let (res, rec) = episode(&scene, Task::all()[0], 8, &a, true, policy).unwrap();
        // Every chunk runs from its row 0, on the ticks it was meant for, 8 rows each.
        assert!(rec.delays.iter().all(|&d| d == 0), "{:?}", rec.delays);
        assert!(rec.timing_errors.iter().all(|&e| e == 0));
        assert_eq!((rec.starved, rec.late), (4, 0), "only the first chunk's delay is idle");
        // Request k lands at tick 4 + 8k; what it saw is the proprio read then.
        let landed: Vec<_> = seen.iter().zip(res.path.iter().skip(4).step_by(8)).collect();
        assert!(landed.len() > 3, "{} requests landed", landed.len());
        for (k, (p, then)) in landed.into_iter().enumerate() {
            assert!(p.iter().zip(then).all(|(a, b)| (a - b).abs() < 1e-5), "request {k}: {p:?} against {then:?}");
        }
        assert!(a.label().contains("forecast proprio"));
    }

    #[test]
    fn rtc_requests_carry_the_queued_rows_and_hold_the_delay() {
        let scene = Scene::from_seed(lmoe_sim::eval_scene_seed(0, 1));
        let mut pre = Vec::new();
        let (_, rec) = episode(&scene, Task::all()[1], 8, &args(3, false, true), false, walker(&mut pre)).unwrap();
        assert!(pre[0].is_none(), "nothing is queued before the first chunk");
        let p = pre[1].as_ref().expect("the second request has a prefix");
        // Asked when row 5 (8 - 3) was due: rows 5..8 of the first chunk run during inference
        // and are all the prefix holds.
        assert_eq!((p.delay, p.actions.len()), (3, 3 * DIM));
        assert!(rec.timing_errors.iter().all(|&e| e == 0));
        assert_eq!(rec.late, 0);
        // With an execution horizon of 5 the overlap is 16 - 5 rows of the queue (rows 5..16).
        let mut pre = Vec::new();
        let a = DelayArgs { rtc_execution_horizon: Some(5), ..args(3, false, true) };
        episode(&scene, Task::all()[1], 8, &a, false, walker(&mut pre)).unwrap();
        let p = pre[1].as_ref().expect("the second request has a prefix");
        assert_eq!((p.delay, p.actions.len()), (3, 11 * DIM));
    }

    #[test]
    fn keeping_the_cadence_runs_n_action_steps_rows_a_chunk_at_any_delay() {
        let scene = Scene::from_seed(lmoe_sim::eval_scene_seed(0, 2));
        let task = Task::all()[2];
        for delay in [2u64, 4] {
            let mut per_chunk = Vec::new();
            for keep in [false, true] {
                let a = DelayArgs { keep_cadence: keep, ..args(delay, false, true) };
                let mut pre = Vec::new();
                let (res, rec) = episode(&scene, task, 8, &a, false, walker(&mut pre)).unwrap();
                assert!(rec.timing_errors.iter().all(|&e| e == 0) && rec.late == 0);
                assert!(rec.delays.iter().all(|&d| d == delay), "{:?}", rec.delays);
                // Every tick but the first chunk's `delay` ran a row: rows per chunk taken.
                per_chunk.push((res.ticks - delay as usize) as f64 / rec.delays.len() as f64);
                if keep {
                    // Asked when row 8 was due: rows 8..8+delay of the first chunk run
                    // during inference and are the prefix.
                    assert_eq!(pre[1].as_ref().expect("a prefix").actions.len(), delay as usize * DIM);
                }
            }
            let default = 8.0 - delay as f64;
            assert!((per_chunk[0] - default).abs() < 1.0, "default: 8 - {delay} rows a chunk, {per_chunk:?}");
            assert!((per_chunk[1] - 8.0).abs() < 1.0, "kept cadence at {delay}: 8 rows a chunk, {per_chunk:?}");
        }
    }

    #[test]
    fn quantiles_take_the_nearest_rank() {
        let v = sorted(&[5.0f32, 1.0, 3.0, 2.0, 4.0]);
        assert_eq!((nearest_rank(&v, 0.5), nearest_rank(&v, 1.0), nearest_rank(&v, 0.0)), (3.0, 5.0, 1.0));
        assert_eq!(nearest_rank::<f32>(&[], 0.5), 0.0);
    }
}
