//! Admitting a request, and writing its answer: the computed chunk or the refusal.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Result;
use lmoe_client::monotonic_ns;
use lmoe_client::server::ActiveAct;
use lmoe_model::engine::Noise;
use lmoe_model::FrameRef;
use lmoe_schema::{ActionChunk, PixelFormat, RtcInfo, Status, MAX_ACTIONS, MAX_DDIM_STEPS, MAX_EXPERTS};

use super::admission::{admit_checked, FrameView};
use super::inference::{Cameras, Job, Observed, Prepared};
use super::rtc::rtc_prefix;
use super::{live, record, Refusal, Server};

impl Server {
    /// Answer a request with a computed chunk or a refusal, and count it; an OK chunk's
    /// stamps as sent when it was delivered. An OK chunk sent after the request's deadline
    /// says so (`deadline_missed`) and is counted as a miss, server-wide and for its head set.
    pub(super) fn respond(
        &mut self,
        req: &ActiveAct,
        live: &live::Live,
        received: u64,
        rtc: RtcInfo,
        cameras: &[(String, u64)],
        outcome: Result<Filled, Refusal>,
    ) -> Option<lmoe_schema::StageStamps> {
        let status = match &outcome {
            Ok(_) => Status::Ok,
            Err(r) => r.status,
        };
        let mut stamps = lmoe_schema::StageStamps::default();
        // Whether anyone waits, read before sending: a client that takes the response at
        // once and lets go of the request has had it delivered.
        let connected = req.is_connected();
        let deadline = super::deadline_of(req);
        let mut missed = false;
        let sent = self.ports.respond_act(req, rtc, |c| {
            c.checkpoint_version = live.version;
            c.checkpoint_hash = live.hash;
            c.set_heads(&live.heads);
            c.backbone_precision = super::precision_code(self.models.engine.backbone().precision());
            c.heads_precision = super::precision_code(live.policy.heads_precision());
            c.stamps.request_sent_ns = req.payload().sent_ns;
            c.stamps.server_received_ns = received;
            c.action_period_ns = req.payload().action_period_ns;
            // The server's own stream names: valid, and at most MAX_CAMERAS (checked at start).
            let _ = c.set_cameras(cameras.iter().map(|(n, s)| (n.as_str(), *s)));
            match outcome {
                Ok(filled) => {
                    filled.write(c);
                    missed = deadline.is_some_and(|d| monotonic_ns() > d);
                    c.deadline_missed = missed as u32;
                }
                Err(Refusal { status: s, message: msg }) => {
                    c.frame_sequence = cameras.first().map_or(0, |c| c.1);
                    c.set_error(s, &msg)
                }
            }
            stamps = c.stamps;
        });
        match sent {
            // A response to a client that let go meanwhile is delivered to nobody.
            Ok(_) if !connected => {
                self.counters.requests_abandoned += 1;
                None
            }
            Ok(at) => {
                stamps.response_sent_ns = at;
                let ok = status == Status::Ok;
                if let Some(m) = &self.metrics {
                    m.response(status, &stamps);
                    m.head_set(&live.heads, ok, ok && deadline.is_some(), missed);
                }
                if ok {
                    let h = self.head_stats.entry(live.heads.clone()).or_default();
                    h.0 += 1;
                    if deadline.is_some() {
                        self.counters.deadline_requests += 1;
                        self.counters.deadline_misses += missed as u64;
                        h.1 += missed as u64;
                    }
                    self.counters.responses_ok += 1;
                    Some(stamps)
                } else {
                    self.counters.responses_error += 1;
                    tracing::debug!(status = status.name(), "request refused");
                    None
                }
            }
            Err(e) => {
                self.counters.requests_abandoned += 1;
                self.counters.ipc_errors += 1;
                self.logged.warn("answering a request (client gone?)", &e);
                None
            }
        }
    }

    /// Admit a request (see [`admission`]) and preprocess the newest frame for it, reading
    /// the pixels in place from shared memory; returns the inference thread's job.
    pub(super) fn prepare(
        &mut self,
        req: &ActiveAct,
        received: u64,
        live: &Arc<live::Live>,
    ) -> Result<Prepared, Refusal> {
        // The prefix's wire checks come before the frame is looked at, like the request's.
        let rtc = req.rtc().map(|r| r.validate()).transpose()?;
        let checked = req.payload().validate()?;
        let camera = checked.camera;
        if !self.ports.follows(camera) {
            return Err(Refusal::new(
                Status::BadRequest,
                format!("{}: start it with --cameras", self.unknown_camera(camera)),
            ));
        }
        let cameras = self.cameras_of(camera);
        let frame = self.ports.latest_frame(camera);
        let view = frame.map(|f| FrameView { header: *f.user_header(), payload_len: f.payload().len() });
        self.noise_counter += 1;
        let drawn = received ^ self.noise_counter.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let admitted = admit_checked(checked, view.as_ref(), received, self.max_frame_age_ns, drawn)?;
        let (Some(frame), Some(view)) = (frame, view) else {
            return Err(Refusal::new(Status::Internal, "admitted without a frame"));
        };
        let (info, act) = (admitted.frame, admitted.act);
        let engine = &self.models.engine;
        let noise = Noise::Seed(admitted.noise_seed);
        // Cheap checks first: a bad proprio costs no preprocessing.
        engine.check_inputs(&live.policy, act.proprio, &noise)?;
        let (prefix, inpainted) = match &rtc {
            Some(r) => rtc_prefix(r, &live.policy.config, view.header.capture_ns, self.models.rtc_form())?,
            None => (None, RtcInfo::default()),
        };
        let format = match info.format {
            PixelFormat::Rgb8 => lmoe_model::PixelFormat::Rgb8,
            PixelFormat::Bgr8 => lmoe_model::PixelFormat::Bgr8,
        };
        let image =
            FrameRef { data: frame.payload(), width: info.width, height: info.height, stride: info.stride, format };
        let pixels = engine.preprocess(&image)?;
        let observed = self.recorder.as_ref().filter(|r| r.wants()).map(|r| Observed {
            rgb: image.packed_rgb(),
            width: info.width,
            height: info.height,
            proprio: act.proprio.to_vec(),
            instruction: act.instruction.to_string(),
            noise_seed: admitted.noise_seed,
            streams: r.streams().iter().map(|c| self.stream_frame(c)).collect(),
        });
        let job = Job {
            live: live.clone(),
            pixels,
            instruction: act.instruction.to_string(),
            proprio: act.proprio.to_vec(),
            seed: admitted.noise_seed,
            prefix,
        };
        Ok(Prepared { job, header: view.header, observed, rtc: inpainted, cameras })
    }

    /// A copy of `camera`'s newest frame as packed RGB, for the recording.
    pub(super) fn stream_frame(&self, camera: &str) -> Option<record::StreamFrame> {
        let f = self.ports.latest_frame(camera)?;
        let h = f.user_header();
        let info = h.validate(f.payload().len()).ok()?;
        let format = match info.format {
            PixelFormat::Rgb8 => lmoe_model::PixelFormat::Rgb8,
            PixelFormat::Bgr8 => lmoe_model::PixelFormat::Bgr8,
        };
        let image = FrameRef { data: f.payload(), width: info.width, height: info.height, stride: info.stride, format };
        Some(record::StreamFrame {
            rgb: image.packed_rgb(),
            width: info.width,
            height: info.height,
            sequence: h.sequence,
        })
    }

    /// The followed cameras' sequences, `first` first.
    pub(super) fn cameras_of(&self, first: &str) -> Cameras {
        self.ports.camera_sequences(first).into_iter().map(|(n, s)| (n.to_string(), s)).collect()
    }

    /// The sequences a refusal reports: the request's camera first when it names one this
    /// server follows, else the default stream.
    pub(super) fn cameras_for(&self, req: &ActiveAct) -> Cameras {
        let camera = req.payload().validate().map_or("", |a| a.camera);
        self.cameras_of(if self.ports.follows(camera) { camera } else { "" })
    }

    /// Why a request's camera cannot be served, naming the ones that can.
    pub(super) fn unknown_camera(&self, camera: &str) -> String {
        let names: Vec<String> = self
            .ports
            .cameras()
            .map(|c| if c.is_empty() { "the default stream".into() } else { format!("'{c}'") })
            .collect();
        format!("camera '{camera}' is not followed by this server (it follows {})", names.join(", "))
    }
}

/// A computed chunk, ready to be written into a response.
pub(super) struct Filled {
    pub(super) frame_sequence: u64,
    pub(super) capture_ns: u64,
    pub(super) publish_ns: u64,
    /// preprocess, vision, LCVR and denoise done.
    pub(super) stamps: [u64; 4],
    pub(super) out: lmoe_model::StepOutput,
}

impl Filled {
    /// A finished step on the frame `h`, started and ended at `start` and `done`.
    pub(super) fn new(
        h: &lmoe_schema::FrameHeader,
        out: lmoe_model::StepOutput,
        start: u64,
        done: u64,
    ) -> Result<Self, Refusal> {
        if out.actions.len() > MAX_ACTIONS || out.steps.len() > MAX_DDIM_STEPS {
            return Err(Refusal::new(Status::Internal, "the chunk does not fit the wire bounds"));
        }
        let t = out.timings;
        let ns = |d: Duration| d.as_nanos() as u64;
        let pre_done = start + ns(t.text) + ns(t.preprocess);
        let vis_done = pre_done + ns(t.vision);
        let lcvr_done = vis_done + ns(t.lcvr);
        Ok(Filled {
            frame_sequence: h.sequence,
            capture_ns: h.capture_ns,
            publish_ns: h.publish_ns,
            stamps: [pre_done.min(done), vis_done.min(done), lcvr_done.min(done), done],
            out,
        })
    }

    /// The recorder's record of this chunk and its inputs (request id and stamps are
    /// filled in once it is sent).
    pub(super) fn observation(&self, o: Observed, live: &live::Live) -> record::Observation {
        let out = &self.out;
        record::Observation {
            rgb: o.rgb,
            width: o.width,
            height: o.height,
            proprio: o.proprio,
            instruction: o.instruction,
            noise_seed: o.noise_seed,
            streams: o.streams,
            actions: out.actions.clone(),
            horizon: out.horizon,
            action_dim: out.action_dim,
            experts: out.steps.iter().map(|s| s.expert as u32).collect(),
            version: live.version,
            hash: live.hash,
            request_id: 0,
            frame_sequence: self.frame_sequence,
            stamps: [0; 9],
        }
    }

    pub(super) fn write(self, c: &mut ActionChunk) {
        let o = &self.out;
        c.status = Status::Ok.code();
        c.frame_sequence = self.frame_sequence;
        c.stamps.capture_ns = self.capture_ns;
        c.stamps.publish_ns = self.publish_ns;
        c.stamps.preprocess_done_ns = self.stamps[0];
        c.stamps.vision_done_ns = self.stamps[1];
        c.stamps.lcvr_done_ns = self.stamps[2];
        c.stamps.denoise_done_ns = self.stamps[3];
        c.horizon = o.horizon as u32;
        c.action_dim = o.action_dim as u32;
        c.n_action_steps = o.n_action_steps as u32;
        c.actions[..o.actions.len()].copy_from_slice(&o.actions);
        c.n_steps = o.steps.len() as u32;
        let n_exp = o.steps.first().map_or(0, |s| s.gate.len()).min(MAX_EXPERTS);
        c.n_experts = n_exp as u32;
        for (i, s) in o.steps.iter().enumerate() {
            c.experts[i] = s.expert as u32;
            c.timesteps[i] = s.timestep as u32;
            c.gate[i][..n_exp].copy_from_slice(&s.gate[..n_exp]);
        }
    }
}
