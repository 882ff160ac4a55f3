//! The inference thread and what passes between it and the loop: the job of one admitted
//! request, the finished step, and what answering it will need.

use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Result;
use iceoryx2::prelude::EventId;
use lmoe_client::server::ActiveAct;
use lmoe_client::{monotonic_ns, Peer};
use lmoe_model::engine::{ImageInput, Noise, Prefix, StepRequest};
use lmoe_model::Engine;
use lmoe_schema::services::WAKE_INTERNAL;
use lmoe_schema::RtcInfo;

use super::{live, record, Refusal};

/// One step for the inference thread: everything it needs, owned.
pub(super) struct Job {
    pub(super) live: Arc<live::Live>,
    pub(super) pixels: Vec<f32>,
    pub(super) instruction: String,
    pub(super) proprio: Vec<f32>,
    pub(super) seed: u64,
    /// Real-time chunking's known prefix (an `NS/act_rtc` request with rows).
    pub(super) prefix: Option<Prefix>,
}

/// An admitted request's job and what answering it will need.
pub(super) struct Prepared {
    pub(super) job: Job,
    pub(super) header: lmoe_schema::FrameHeader,
    pub(super) observed: Option<Observed>,
    pub(super) rtc: RtcInfo,
    pub(super) cameras: Cameras,
}

/// Every followed camera and its newest frame's sequence, the request's camera first.
pub(super) type Cameras = Vec<(String, u64)>;

/// A finished step: (output, start and end stamps), or why it failed.
pub(super) type Done = Result<(lmoe_model::StepOutput, u64, u64), Refusal>;

/// A batch's finished steps, in its jobs' order.
pub(super) type DoneBatch = Vec<Done>;

/// What answering the request under computation needs.
pub(super) struct InFlight {
    pub(super) req: ActiveAct,
    pub(super) live: Arc<live::Live>,
    pub(super) received: u64,
    pub(super) header: lmoe_schema::FrameHeader,
    /// With `--record`: the observation, copied before the frame could be replaced.
    pub(super) observed: Option<Observed>,
    /// What an `NS/act_rtc` response says was inpainted.
    pub(super) rtc: RtcInfo,
    /// The camera streams' sequences when the frame was taken.
    pub(super) cameras: Cameras,
}

/// A request's inputs as the recorder keeps them.
pub(super) struct Observed {
    pub(super) rgb: Vec<u8>,
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) proprio: Vec<f32>,
    pub(super) instruction: String,
    pub(super) noise_seed: u64,
    /// The newest frame of each followed camera stream, in the recording's stream order
    /// (empty when the server follows only the default stream).
    pub(super) streams: Vec<Option<record::StreamFrame>>,
}

/// The inference thread: runs each batch of jobs on the engine (one batch of steps; a
/// guidance-form RTC job alone) and wakes the server loop (through its own node, so nothing
/// of the loop's is shared across threads).
pub(super) fn spawn_inference(
    engine: Arc<Engine>,
    namespace: &str,
    delay: Duration,
    (placement, allowed): (crate::args::PlacementArgs, crate::placement::CpuList),
) -> Result<(mpsc::Sender<Vec<Job>>, mpsc::Receiver<DoneBatch>)> {
    let (job_tx, job_rx) = mpsc::channel::<Vec<Job>>();
    let (done_tx, done_rx) = mpsc::channel::<DoneBatch>();
    let ns = namespace.to_string();
    std::thread::Builder::new().name("inference".into()).spawn(move || {
        // The compute workers took the same placement already, so this cannot be refused.
        if let Err(e) = placement.enter_compute(&allowed) {
            tracing::warn!(error = %e, "the inference thread kept its inherited placement");
        }
        let wake = Peer::new(&ns, "inference").and_then(|p| {
            let sw = p.server_wake()?;
            let n = sw.notifier_builder().create().map_err(|e| lmoe_client::ClientError::Ipc {
                op: "inference notifier".into(),
                detail: format!("{e:?}"),
            })?;
            Ok((p, sw, n))
        });
        if let Err(e) = &wake {
            tracing::warn!(error = %e, "the inference thread cannot wake the server; answers wait for its tick");
        }
        for batch in job_rx {
            std::thread::sleep(delay);
            let start = monotonic_ns();
            let out = run_batch(&engine, &batch);
            let done = monotonic_ns();
            if done_tx.send(out.into_iter().map(|o| o.map(|o| (o, start, done))).collect()).is_err() {
                return;
            }
            if let Ok((_, _, n)) = &wake {
                let _ = n.notify_with_custom_event_id(EventId::new(WAKE_INTERNAL));
            }
        }
    })?;
    Ok((job_tx, done_rx))
}

/// A job's step request.
fn request(job: &Job) -> StepRequest<'_> {
    StepRequest {
        image: ImageInput::Pixels(&job.pixels),
        instruction: &job.instruction,
        proprio: &job.proprio,
        noise: Noise::Seed(job.seed),
        prefix: job.prefix.clone(),
    }
}

/// One batch's steps, in its order ([`Engine::step_batch_guided`]: the guidance form of RTC
/// alone, every other job in one batch).
fn run_batch(engine: &Engine, batch: &[Job]) -> Vec<Result<lmoe_model::StepOutput, Refusal>> {
    let items: Vec<_> = batch.iter().map(|j| (&j.live.policy, j.live.guide.as_ref(), request(j))).collect();
    engine.step_batch_guided(&items).into_iter().map(|r| r.map_err(Refusal::from)).collect()
}
