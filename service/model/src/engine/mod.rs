//! One policy step end to end: preprocess, CLIP vision (10 views batched), cached CLIP
//! text, LCVR, and the DDIM loop in which only the top-1 expert runs.
//!
//! The [`Engine`] owns the frozen backbone (shared by every checkpoint) and the text
//! cache; a [`Policy`] (the swappable heads) is passed per call, so a caller can switch
//! checkpoints between two steps.

use std::num::NonZeroUsize;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod batch;

use candle_core::{Device, Tensor};

use crate::backbone::Backbone;
use crate::checkpoint::Policy;
use crate::config::N_VIEWS;
use crate::error::{CandleContext, ModelError, Result};
use crate::policy::StepInfo;
use crate::preprocess::{FrameRef, Preprocessor};
use crate::rng::SeededRng;
use crate::weights::to_vec_f32;

/// The largest proprio magnitude a step accepts (robot units). Min-max normalisation divides
/// by a range as small as 1e-4, so a finite value near f32's limit would normalise to infinity;
/// values beyond this bound are refused as bad proprio instead of failing inside the model.
pub const PROPRIO_ABS_MAX: f32 = 1e6;

/// The picture of one step: a camera frame, or preprocessed `pixel_values` (10, 3, S, S).
#[derive(Debug, Clone, Copy)]
pub enum ImageInput<'a> {
    Frame(FrameRef<'a>),
    Pixels(&'a [f32]),
}

/// The initial DDIM sample `A^K`.
#[derive(Debug, Clone)]
pub enum Noise {
    /// Given values, (L, Da) row-major.
    Given(Vec<f32>),
    /// Drawn from N(0, I) with [`SeededRng`] and this seed.
    Seed(u64),
}

impl Noise {
    /// The initial sample itself, `len` values (a seed's drawn with [`noise_from_seed`]).
    pub fn initial(&self, len: usize) -> Vec<f32> {
        match self {
            Noise::Given(n) => n.clone(),
            Noise::Seed(seed) => noise_from_seed(*seed, len),
        }
    }
}

/// Draw the initial sample of a step from a seed (what `--noise-seed` and a request's
/// noise seed mean).
pub fn noise_from_seed(seed: u64, len: usize) -> Vec<f32> {
    SeededRng::new(seed).normals(len)
}

/// Real-time chunking's known prefix (Black et al. 2025): the rows of the previous chunk
/// that will still be queued when this observation's chunk could start, in robot units. The
/// new chunk's row `i` is meant for the same tick as the prefix's row `i`; its first `delay`
/// rows run before the new chunk arrives, so they are held to the prefix (weight 1), the rest
/// of the overlap is weighted by a decaying soft mask, and rows past the prefix are free;
/// `form` says how the weights are applied.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Prefix {
    /// Rows of `action_dim` values, row-major.
    pub actions: Vec<f32>,
    /// `d`: rows that execute before the new chunk arrives (held exactly).
    pub delay: usize,
    /// The chunk's row of the prefix's row 0 (ticks between the observation and the
    /// prefix's first tick); the rows before it are free (already run when it arrives).
    pub offset: usize,
    /// How the chunk is made to agree with the prefix.
    pub form: RtcForm,
}

/// The two forms of real-time chunking.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum RtcForm {
    /// Gradient-free (RePaint-style): every step's `x0` estimate is pulled to the prefix by
    /// the soft mask, so held rows come out exactly. Runs on the serving kernels at no extra
    /// cost: the default.
    #[default]
    Inpaint,
    /// Guidance (the paper's form, see [`crate::guidance`]): a vector-Jacobian product
    /// through the denoiser and the top-1 expert at every step, clipped at `beta`. Needs the
    /// heads in differentiable mode ([`Engine::step_guided`]).
    Guidance { beta: f32 },
}

impl Prefix {
    /// The soft mask over the prefix's `rows` rows: 1 for the first `delay`, then
    /// `c (e^c - 1) / (e - 1)` with `c = (rows - i) / (rows - delay + 1)`, as in the paper
    /// with its overlap `H - s` equal to the prefix's length.
    pub fn weights(&self, rows: usize) -> Vec<f32> {
        let e = std::f64::consts::E;
        (0..rows)
            .map(|i| {
                if i < self.delay {
                    1.0
                } else {
                    let c = (rows - i) as f64 / (rows - self.delay + 1) as f64;
                    (c * (c.exp() - 1.0) / (e - 1.0)) as f32
                }
            })
            .collect()
    }

    /// Check the prefix against a policy's shapes.
    pub fn check(&self, horizon: usize, action_dim: usize) -> Result<()> {
        let bad = |m: String| Err(ModelError::Prefix(m));
        if action_dim == 0 || !self.actions.len().is_multiple_of(action_dim) {
            return bad(format!("{} values are not whole rows of {action_dim}", self.actions.len()));
        }
        let rows = self.actions.len() / action_dim;
        if rows + self.offset > horizon {
            return bad(format!("{rows} rows from row {}, the chunk has {horizon}", self.offset));
        }
        if self.delay > rows {
            return bad(format!("delay {} is over its {rows} rows", self.delay));
        }
        if self.actions.iter().any(|v| !v.is_finite()) {
            return bad("non-finite value".into());
        }
        Ok(())
    }
}

/// Intermediates of one DDIM step, kept when tracing.
#[derive(Debug, Clone, Default)]
pub struct StepTrace {
    pub time_emb: Vec<f32>,
    pub memory: Vec<f32>,
    pub x_feat: Vec<f32>,
    pub expert_out: Vec<f32>,
    pub components: Vec<usize>,
    pub eps_pred: Vec<f32>,
    pub x0: Vec<f32>,
    pub sample: Vec<f32>,
}

/// Wall time of each stage of a step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    pub preprocess: Duration,
    pub text: Duration,
    pub vision: Duration,
    pub lcvr: Duration,
    pub denoise: Duration,
    pub total: Duration,
    /// Whether the text features came from the cache.
    pub text_cached: bool,
}

/// The result of a step.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// (L, Da) row-major, unnormalised (robot units).
    pub actions: Vec<f32>,
    /// (L, Da) row-major, normalised (`A^0`).
    pub actions_norm: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    pub n_action_steps: usize,
    pub steps: Vec<StepInfo>,
    pub timings: StageTimings,
}

impl StepOutput {
    /// `A^0` of `policy`'s step with its routing and stage times, and the actions it gives
    /// in robot units.
    pub(crate) fn new(policy: &Policy, actions_norm: Vec<f32>, steps: Vec<StepInfo>, timings: StageTimings) -> Self {
        let c = &policy.config;
        Self {
            actions: policy.heads.normalizer.unnormalize_action(&actions_norm),
            actions_norm,
            horizon: c.horizon,
            action_dim: c.action_dim,
            n_action_steps: c.n_action_steps,
            steps,
            timings,
        }
    }
}

/// Everything a golden test compares, stage by stage.
#[derive(Debug, Clone, Default)]
pub struct Trace {
    pub cond_s: Vec<f32>,
    pub noise: Vec<f32>,
    pub steps: Vec<StepTrace>,
}

/// A step's non-image inputs.
#[derive(Debug, Clone)]
pub struct StepRequest<'a> {
    pub image: ImageInput<'a>,
    pub instruction: &'a str,
    pub proprio: &'a [f32],
    pub noise: Noise,
    /// Real-time chunking's known prefix, when the caller has one.
    pub prefix: Option<Prefix>,
}

/// Fixed backbone features for warm-up steps (see [`Engine::warm_up`]).
#[derive(Debug, Clone)]
pub struct WarmupFeatures {
    vision: Tensor,
    text: Tensor,
}

/// Text features of one instruction.
#[derive(Debug, Clone)]
struct TextEntry {
    hidden: Tensor,
}

/// The frozen backbone, its preprocessor and the text cache.
pub struct Engine {
    backbone: Arc<Backbone>,
    pre: Mutex<Preprocessor>,
    text_cache: Mutex<lru::LruCache<String, TextEntry>>,
}

impl Engine {
    /// `text_cache` bounds the number of distinct instructions whose features are kept.
    pub fn new(backbone: Arc<Backbone>, text_cache: usize) -> Self {
        let size = backbone.config.vision_config.image_size;
        let cap = NonZeroUsize::new(text_cache.max(1)).expect("max(1) is non-zero");
        Self { backbone, pre: Mutex::new(Preprocessor::new(size)), text_cache: Mutex::new(lru::LruCache::new(cap)) }
    }

    pub fn backbone(&self) -> &Arc<Backbone> {
        &self.backbone
    }

    pub fn device(&self) -> &Device {
        &self.backbone.device
    }

    /// Run a step.
    pub fn step(&self, policy: &Policy, req: &StepRequest<'_>) -> Result<StepOutput> {
        self.run(policy, None, req)
    }

    /// Run a step whose prefix may use [`RtcForm::Guidance`]: `guide` is the same
    /// checkpoint in [`Mode::Differentiable`](crate::Mode) (its content hash must match).
    pub fn step_guided(&self, policy: &Policy, guide: &Policy, req: &StepRequest<'_>) -> Result<StepOutput> {
        if guide.content_hash != policy.content_hash {
            return Err(ModelError::Prefix(format!(
                "the guidance heads (content {:016x}) are not the policy's ({:016x})",
                guide.content_hash, policy.content_hash
            )));
        }
        self.run(policy, Some(guide), req)
    }

    /// Preprocess a frame into `pixel_values` (10, 3, S, S), reading its pixels in place: a
    /// server does this where the frame lives and hands the values to its inference thread.
    pub fn preprocess(&self, frame: &FrameRef<'_>) -> Result<Vec<f32>> {
        Ok(self.pre.lock().unwrap_or_else(|p| p.into_inner()).run(frame)?.pixel_values)
    }

    /// Validate the non-image inputs against a policy (cheap; before any compute): proprio
    /// of the policy's length, finite and within [`PROPRIO_ABS_MAX`]; noise of its shape.
    pub fn check_inputs(&self, policy: &Policy, proprio: &[f32], noise: &Noise) -> Result<()> {
        let c = &policy.config;
        if proprio.len() != c.proprio_dim {
            return Err(ModelError::Proprio(format!("{} values, the policy needs {}", proprio.len(), c.proprio_dim)));
        }
        if let Some(i) = proprio.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Proprio(format!("value {i} is {}", proprio[i])));
        }
        if let Some(i) = proprio.iter().position(|v| v.abs() > PROPRIO_ABS_MAX) {
            return Err(ModelError::Proprio(format!(
                "value {i} is {}, beyond the accepted magnitude {PROPRIO_ABS_MAX:e}",
                proprio[i]
            )));
        }
        if let Noise::Given(n) = noise {
            let want = c.horizon * c.action_dim;
            if n.len() != want {
                return Err(ModelError::Noise(format!(
                    "{} values, expected {} x {}",
                    n.len(),
                    c.horizon,
                    c.action_dim
                )));
            }
            if n.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::Noise("non-finite value".into()));
            }
        }
        Ok(())
    }

    /// Token ids and text hidden states of an instruction, from the cache when present.
    fn text(&self, instruction: &str) -> Result<(TextEntry, bool)> {
        if let Some(e) = self.text_cache.lock().unwrap_or_else(|p| p.into_inner()).get(instruction) {
            return Ok((e.clone(), true));
        }
        let ids = self.backbone.tokenizer.encode(instruction)?;
        let hidden = self.backbone.text_hidden(&ids)?;
        let e = TextEntry { hidden };
        self.text_cache.lock().unwrap_or_else(|p| p.into_inner()).put(instruction.to_string(), e.clone());
        Ok((e, false))
    }

    fn run(&self, policy: &Policy, guide: Option<&Policy>, req: &StepRequest<'_>) -> Result<StepOutput> {
        let (beta, g) = match (req.prefix.as_ref().map(|p| p.form), guide) {
            (Some(RtcForm::Guidance { beta }), Some(g)) => (beta, g),
            // Everything else is the served step: a batch of one.
            _ => {
                let mut out = self.step_batch(&[(policy, req.clone())]);
                return out.remove(0);
            }
        };
        let t0 = Instant::now();
        let checked = self.check(policy, guide, req)?;
        let (c, dev) = (&policy.config, self.device().clone());
        let mut ready = [(0, checked)];
        let (actions_norm, steps, vision, lcvr, denoise) = dev.with_context(|| -> Result<_> {
            let (vh, t_vis) = self.vision(&mut ready)?;
            let t3 = Instant::now();
            let (z, _) = policy.heads.lcvr.forward(&vh, &ready[0].1.text).ctx("LCVR forward")?;
            let z_host = to_vec_f32(&z)?;
            if z_host.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::NonFinite("LCVR"));
            }
            let t_lcvr = t3.elapsed();
            let t4 = Instant::now();
            let noise = req.noise.initial(c.horizon * c.action_dim);
            let (y, w) = batch::known_rows(&policy.heads, req, c.action_dim).unwrap_or_default();
            let (a, steps) = crate::guidance::sample(g, &dev, &z_host, req.proprio, noise, &y, &w, beta)?;
            Ok((a, steps, t_vis, t_lcvr, t4.elapsed()))
        })?;
        let chk = &ready[0].1;
        let timings = StageTimings {
            preprocess: chk.t_pre,
            text: chk.t_text,
            vision,
            lcvr,
            denoise,
            total: t0.elapsed(),
            text_cached: chk.text_cached,
        };
        Ok(StepOutput::new(policy, actions_norm, steps, timings))
    }

    /// Backbone features of a mid-grey frame and a fixed instruction: the inputs of
    /// [`warm_up`](Self::warm_up), computed once per backbone.
    pub fn warmup_features(&self) -> Result<WarmupFeatures> {
        let s = self.backbone.config.vision_config.image_size;
        let px = vec![0.0f32; N_VIEWS * 3 * s * s];
        let dev = self.device().clone();
        let ids = self.backbone.tokenizer.encode("warm up")?;
        dev.with_context(|| {
            let px = Tensor::from_vec(px, (N_VIEWS, 3, s, s), &dev).ctx("pixel values")?;
            let vision = self.backbone.vision_hidden(&px)?;
            let text = self.backbone.text_hidden(&ids)?;
            Ok(WarmupFeatures { vision, text })
        })
    }

    /// Run a policy's heads (LCVR and the whole DDIM loop) on fixed backbone features and
    /// require finite actions: the check a checkpoint passes before it may serve.
    pub fn warm_up(&self, policy: &Policy, f: &WarmupFeatures) -> Result<()> {
        let c = &policy.config;
        let dev = self.device().clone();
        dev.with_context(|| {
            let (z, _) = policy.heads.lcvr.forward(&f.vision, &f.text).ctx("LCVR forward")?;
            let z = to_vec_f32(&z)?;
            if z.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::NonFinite("LCVR"));
            }
            let proprio = vec![0.0f32; c.proprio_dim];
            let noise = noise_from_seed(0, c.horizon * c.action_dim);
            let (a, _) = self.sample(policy, &z, &proprio, noise, None)?;
            if policy.heads.normalizer.unnormalize_action(&a).iter().any(|v| !v.is_finite()) {
                return Err(ModelError::NonFinite("actions"));
            }
            Ok(())
        })
    }

    /// The DDIM loop from `z_LCVR`: returns `A^0` (normalised) and the routing per step.
    pub fn sample(
        &self,
        policy: &Policy,
        z: &[f32],
        proprio: &[f32],
        noise: Vec<f32>,
        trace: Option<&mut Trace>,
    ) -> Result<(Vec<f32>, Vec<StepInfo>)> {
        self.sample_inpainted(policy, z, proprio, noise, None, trace)
    }

    /// [`sample`](Self::sample) with a known prefix: normalised rows and their soft mask
    /// (see [`Prefix`]), applied to every step's `x0` estimate.
    pub fn sample_inpainted(
        &self,
        policy: &Policy,
        z: &[f32],
        proprio: &[f32],
        noise: Vec<f32>,
        known: Option<(&[f32], &[f32])>,
        mut trace: Option<&mut Trace>,
    ) -> Result<(Vec<f32>, Vec<StepInfo>)> {
        let (known, weights) = known.unwrap_or((&[], &[]));
        let (s, cond_obs) = policy.heads.conditioning(z, proprio, self.device())?;
        if let Some(t) = trace.as_deref_mut() {
            t.cond_s = s;
            t.noise = noise.clone();
        }
        let cond_obs = cond_obs.unsqueeze(0).ctx("conditioning")?;
        let start = crate::ddim::Start { noise, known, weights };
        let (mut xs, mut steps) = batch::top_expert_sample(policy, &cond_obs, self.device(), vec![start], trace)?;
        Ok((xs.remove(0), steps.remove(0)))
    }
}
