//! Steps of several requests computed together: one CLIP vision pass over every view of
//! every request, one LCVR pass per head set and instruction length, and one denoiser pass per DDIM step
//! for all the requests of one head set, each routed to its own top-1 expert (the rows of
//! the requests that chose an expert go through it together).
//!
//! Batch invariance: a request's chunk is bit-identical whatever else is in its batch and
//! wherever it sits. Every linear kernel picks its path by the rows of one sample and sums
//! each output in an order that depends on the reduction length alone
//! ([`crate::kernels::linear_in_samples`]); attention, norms and activations work sample by
//! sample or row by row; the DDIM update is element by element. A single step is a batch
//! of one, so `lmoe infer` and a served chunk agree under any load.

use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};

use super::{Engine, ImageInput, StageTimings, StepOutput, StepRequest, StepTrace, Trace};
use crate::checkpoint::Policy;
use crate::config::N_VIEWS;
use crate::ddim::{NoiseEstimate, Start};
use crate::error::{CandleContext, ModelError, Result};
use crate::policy::{PolicyHeads, Routed, StepInfo};
use crate::weights::to_vec_f32;

/// A request's sample: `A^0`, its routing per step, and its head set's denoising time.
type Sampled = (Vec<f32>, Vec<StepInfo>, Duration);

/// Each sample's `A^0` and its routing per step.
type Samples = (Vec<Vec<f32>>, Vec<Vec<StepInfo>>);

/// A request whose inputs passed every check, with its text features and pixel values.
pub(super) struct Checked {
    pub(super) text: Tensor,
    pub(super) text_cached: bool,
    pub(super) pixels: Vec<f32>,
    pub(super) t_text: Duration,
    pub(super) t_pre: Duration,
}

impl Engine {
    /// Run the steps of several requests as one batch (see the module's docs); each
    /// request's own heads, instruction, picture, proprio, noise and prefix. Results in the
    /// requests' order, each equal bit for bit to its [`step`](Self::step) alone. A request
    /// with bad input fails alone; if the batch's compute fails, each request is computed
    /// alone so that only the one at fault fails. Stage times of the shared stages (vision,
    /// and the denoising of a head set's requests) are the batch's. A prefix of the guidance
    /// form is refused here ([`step_guided`](Self::step_guided) computes it alone).
    pub fn step_batch(&self, items: &[(&Policy, StepRequest<'_>)]) -> Vec<Result<StepOutput>> {
        let t0 = Instant::now();
        let mut out: Vec<Option<Result<StepOutput>>> = items.iter().map(|_| None).collect();
        let mut ready: Vec<(usize, Checked)> = Vec::with_capacity(items.len());
        for (i, (policy, req)) in items.iter().enumerate() {
            match self.check(policy, None, req) {
                Ok(c) => ready.push((i, c)),
                Err(e) => out[i] = Some(Err(e)),
            }
        }
        let dev = self.device().clone();
        let alone = |i: usize, c: Checked, t0: Instant| {
            dev.with_context(|| self.compute(&items[i..=i], &mut [(0, c)], t0)).map(|mut v| v.remove(0))
        };
        if ready.len() > 1 {
            let indices: Vec<usize> = ready.iter().map(|(i, _)| *i).collect();
            match dev.with_context(|| self.compute(items, &mut ready, t0)) {
                Ok(done) => {
                    for (i, o) in indices.iter().zip(done) {
                        out[*i] = Some(Ok(o));
                    }
                }
                // Each request computed alone (its inputs checked again: the batch took
                // their pixels), so that only the one at fault fails.
                Err(_) => {
                    for i in indices {
                        let (policy, req) = &items[i];
                        out[i] = Some(self.check(policy, None, req).and_then(|c| alone(i, c, Instant::now())));
                    }
                }
            }
        } else if let Some((i, c)) = ready.pop() {
            out[i] = Some(alone(i, c, t0));
        }
        out.into_iter().map(|o| o.unwrap_or(Err(ModelError::NonFinite("a request the batch did not answer")))).collect()
    }

    /// [`step_batch`](Self::step_batch) where each request may come with its heads'
    /// differentiable copy (`lmoe serve --rtc-guidance`): a request whose prefix is of the
    /// guidance form and that has one is computed alone by
    /// [`step_guided`](Self::step_guided) (a backward pass per DDIM step through its own
    /// heads); every other request goes into the one batch. Results in the requests' order,
    /// each equal bit for bit to its step alone.
    pub fn step_batch_guided(&self, items: &[(&Policy, Option<&Policy>, StepRequest<'_>)]) -> Vec<Result<StepOutput>> {
        let guided = |(_, guide, req): &(&Policy, Option<&Policy>, StepRequest<'_>)| {
            guide.is_some() && req.prefix.as_ref().is_some_and(|p| matches!(p.form, super::RtcForm::Guidance { .. }))
        };
        let together: Vec<usize> = (0..items.len()).filter(|&i| !guided(&items[i])).collect();
        let batch: Vec<(&Policy, StepRequest<'_>)> =
            together.iter().map(|&i| (items[i].0, items[i].2.clone())).collect();
        let mut out: Vec<Option<Result<StepOutput>>> = items.iter().map(|_| None).collect();
        for (&i, r) in together.iter().zip(self.step_batch(&batch)) {
            out[i] = Some(r);
        }
        for (i, item) in items.iter().enumerate() {
            if let (true, (policy, Some(guide), req)) = (guided(item), item) {
                out[i] = Some(self.step_guided(policy, guide, req));
            }
        }
        out.into_iter().map(|o| o.unwrap_or(Err(ModelError::NonFinite("a request the batch did not answer")))).collect()
    }

    /// Check a request's inputs against its heads (the cheap checks first: a bad
    /// instruction costs no vision compute) and fetch its text features and pixel values.
    /// `guide`: the differentiable heads, for a prefix of the guidance form.
    pub(super) fn check(&self, policy: &Policy, guide: Option<&Policy>, req: &StepRequest<'_>) -> Result<Checked> {
        let t0 = Instant::now();
        let c = &policy.config;
        self.check_inputs(policy, req.proprio, &req.noise)?;
        if let Some(p) = &req.prefix {
            p.check(c.horizon, c.action_dim)?;
            if let super::RtcForm::Guidance { beta } = p.form {
                if !(beta.is_finite() && beta >= 0.0) {
                    return Err(ModelError::Prefix(format!("guidance beta {beta} is not a finite value >= 0")));
                }
                if guide.is_none() {
                    return Err(ModelError::Prefix(
                        "the guidance form needs the differentiable heads (Engine::step_guided)".into(),
                    ));
                }
            }
        }
        let s = self.backbone.config.vision_config.image_size;
        let (text, text_cached) = self.text(req.instruction)?;
        let t_text = t0.elapsed();
        let t1 = Instant::now();
        let pixels: Vec<f32> = match req.image {
            ImageInput::Frame(f) => self.pre.lock().unwrap_or_else(|p| p.into_inner()).run(&f)?.pixel_values,
            ImageInput::Pixels(p) => {
                if p.len() != N_VIEWS * 3 * s * s {
                    return Err(ModelError::Frame(format!(
                        "pixel_values has {} values, expected 10 x 3 x {s} x {s}",
                        p.len()
                    )));
                }
                if p.iter().any(|v| !v.is_finite()) {
                    return Err(ModelError::Frame("pixel_values has non-finite values".into()));
                }
                p.to_vec()
            }
        };
        Ok(Checked { text: text.hidden, text_cached, pixels, t_text, t_pre: t1.elapsed() })
    }

    /// CLIP vision over every view of `ready` at once: (10 per request, N, Hv), synced.
    /// Each request's pixel values move into its tensor (taken from `ready`, not copied).
    pub(super) fn vision(&self, ready: &mut [(usize, Checked)]) -> Result<(Tensor, Duration)> {
        let t = Instant::now();
        let s = self.backbone.config.vision_config.image_size;
        let px = ready
            .iter_mut()
            .map(|(_, c)| Tensor::from_vec(std::mem::take(&mut c.pixels), (N_VIEWS, 3, s, s), self.device()))
            .collect::<candle_core::Result<Vec<_>>>()
            .ctx("pixel values")?;
        let vh = self.backbone.vision_hidden_of(&px)?;
        // Force completion so the stage time is honest on asynchronous devices.
        let sync = vh.sum_all().and_then(|t| t.to_scalar::<f32>()).ctx("vision sync")?;
        if !sync.is_finite() {
            return Err(ModelError::NonFinite("CLIP vision"));
        }
        Ok((vh, t.elapsed()))
    }

    /// The batch's compute: `ready` are indices into `items` and their checked inputs. The
    /// stage times of a shared pass are that pass's.
    fn compute(
        &self,
        items: &[(&Policy, StepRequest<'_>)],
        ready: &mut [(usize, Checked)],
        t0: Instant,
    ) -> Result<Vec<StepOutput>> {
        let dev = self.device();
        let (vh, vision) = self.vision(ready)?;
        // LCVR once per head set and instruction length (the text tokens join the visual
        // ones in its blocks), over those requests' views and texts.
        let heads_of = |j: usize| items[ready[j].0].0;
        let mut zs: Vec<(Vec<f32>, Duration)> = ready.iter().map(|_| (Vec::new(), Duration::ZERO)).collect();
        let lcvr_groups = groups(ready.len(), |a, b| {
            std::ptr::eq(heads_of(a), heads_of(b)) && ready[a].1.text.dims() == ready[b].1.text.dims()
        });
        for group in lcvr_groups {
            let policy = heads_of(group[0]);
            let t = Instant::now();
            let views = group
                .iter()
                .map(|&j| vh.narrow(0, N_VIEWS * j, N_VIEWS))
                .collect::<candle_core::Result<Vec<_>>>()
                .and_then(|v| Tensor::stack(&v, 0))
                .ctx("the group's views")?;
            let texts = Tensor::stack(&group.iter().map(|&j| &ready[j].1.text).collect::<Vec<_>>(), 0).ctx("texts")?;
            let (z, _) = policy.heads.lcvr.forward_batch(&views, &texts).ctx("LCVR forward")?;
            let z = to_vec_f32(&z)?;
            if z.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::NonFinite("LCVR"));
            }
            let (per, took) = (z.len() / group.len(), t.elapsed());
            for (&j, zj) in group.iter().zip(z.chunks_exact(per)) {
                zs[j] = (zj.to_vec(), took);
            }
        }
        // One DDIM loop per head set, over all of its requests.
        let mut sampled: Vec<Option<Sampled>> = ready.iter().map(|_| None).collect();
        for group in groups(ready.len(), |a, b| std::ptr::eq(heads_of(a), heads_of(b))) {
            let policy = heads_of(group[0]);
            let t = Instant::now();
            let c = &policy.config;
            let req = |j: usize| &items[ready[j].0].1;
            let knowns: Vec<_> = group.iter().map(|&j| known_rows(&policy.heads, req(j), c.action_dim)).collect();
            let conds = group
                .iter()
                .map(|&j| Ok(policy.heads.conditioning(&zs[j].0, req(j).proprio, dev)?.1))
                .collect::<Result<Vec<_>>>()?;
            let starts = group
                .iter()
                .zip(&knowns)
                .map(|(&j, k)| {
                    let noise = req(j).noise.initial(c.horizon * c.action_dim);
                    match k {
                        Some((y, w)) => Start { noise, known: y, weights: w },
                        None => Start::free(noise),
                    }
                })
                .collect();
            let cond_obs = Tensor::stack(&conds, 0).ctx("conditioning")?;
            let (xs, steps) = top_expert_sample(policy, &cond_obs, dev, starts, None)?;
            let den = t.elapsed();
            for ((j, x), s) in group.into_iter().zip(xs).zip(steps) {
                sampled[j] = Some((x, s, den));
            }
        }
        let total = t0.elapsed();
        ready
            .iter()
            .zip(zs)
            .zip(sampled)
            .map(|(((i, c), (_, lcvr)), s)| {
                let policy = items[*i].0;
                let (actions_norm, steps, denoise) = s.ok_or(ModelError::NonFinite("a request without a sample"))?;
                let timings = StageTimings {
                    preprocess: c.t_pre,
                    text: c.t_text,
                    vision,
                    lcvr,
                    denoise,
                    total,
                    text_cached: c.text_cached,
                };
                Ok(StepOutput::new(policy, actions_norm, steps, timings))
            })
            .collect()
    }
}

/// Indices `0..n` in groups of those `same` says belong together (an equivalence), each
/// group in ascending order, groups in the order of their first member.
fn groups(n: usize, same: impl Fn(usize, usize) -> bool) -> Vec<Vec<usize>> {
    let mut out: Vec<Vec<usize>> = Vec::new();
    for j in 0..n {
        match out.iter_mut().find(|g| same(g[0], j)) {
            Some(g) => g.push(j),
            None => out.push(vec![j]),
        }
    }
    out
}

/// A request's known prefix over the chunk's rows, normalised, with its weights (zero
/// before the prefix's offset): the `known` and `weights` of its DDIM [`Start`].
pub(super) fn known_rows(heads: &PolicyHeads, req: &StepRequest<'_>, da: usize) -> Option<(Vec<f32>, Vec<f32>)> {
    req.prefix.as_ref().map(|p| {
        let rows = p.actions.len() / da;
        let mut y = vec![0.0; p.offset * da];
        y.extend(heads.normalizer.normalize_action(&p.actions));
        let mut w = vec![0.0; p.offset];
        w.extend(p.weights(rows));
        (y, w)
    })
}

/// The served DDIM loop of one head set over `starts` (conditioning `cond_obs` (B, 1, D)):
/// each sample's `A^0` and routing per step. `trace` (a batch of one) keeps every
/// intermediate.
pub(super) fn top_expert_sample(
    policy: &Policy,
    cond_obs: &Tensor,
    dev: &Device,
    starts: Vec<Start<'_>>,
    trace: Option<&mut Trace>,
) -> Result<Samples> {
    let c = &policy.config;
    let n = starts.len();
    let mut est = TopExpert {
        heads: &policy.heads,
        cond_obs,
        dev,
        shape: (c.horizon, c.action_dim, c.moe.components),
        steps: (0..n).map(|_| Vec::with_capacity(policy.ddim.timesteps().len())).collect(),
        trace: trace.filter(|_| n == 1),
    };
    let xs = policy.ddim.sample(starts, &mut est)?;
    Ok((xs, est.steps))
}

/// The served noise estimate: the denoiser over the batch, each sample's top-1 expert, and
/// each row's most likely component's mean; every intermediate kept when tracing.
struct TopExpert<'a> {
    heads: &'a PolicyHeads,
    /// (B, 1, D).
    cond_obs: &'a Tensor,
    dev: &'a Device,
    /// Horizon, action dimension, mixture components.
    shape: (usize, usize, usize),
    steps: Vec<Vec<StepInfo>>,
    trace: Option<&'a mut Trace>,
}

impl NoiseEstimate for TopExpert<'_> {
    fn estimate(&mut self, xs: &[Vec<f32>], k: usize) -> Result<Vec<Vec<f32>>> {
        let (l, da, m) = self.shape;
        let (b, h) = (xs.len(), self.heads);
        let sample = Tensor::from_vec(xs.concat(), (b, l, da), self.dev).ctx("sample")?;
        let (memory, x_feat) = h.denoiser.forward_batch(&sample, &vec![k; b], self.cond_obs).ctx("denoiser forward")?;
        let routed = h.moe.route_batch(&x_feat)?;
        let mut eps_all = Vec::with_capacity(b);
        for (i, r) in routed.into_iter().enumerate() {
            let (eps, components) = Routed::most_likely_eps(&r.out, m, da)?;
            if let Some(t) = self.trace.as_deref_mut() {
                t.steps.push(StepTrace {
                    time_emb: h.denoiser.time_embedding(k),
                    memory: to_vec_f32(&memory)?,
                    x_feat: to_vec_f32(&x_feat)?,
                    expert_out: r.out,
                    components,
                    eps_pred: eps.clone(),
                    x0: Vec::new(),
                    sample: Vec::new(),
                });
            }
            self.steps[i].push(StepInfo { timestep: k, expert: r.expert, gate: r.gate });
            eps_all.push(eps);
        }
        Ok(eps_all)
    }

    fn stepped(&mut self, _i: usize, x0: Vec<f32>, x: &[f32]) {
        if let Some(step) = self.trace.as_deref_mut().and_then(|t| t.steps.last_mut()) {
            step.x0 = x0;
            step.sample = x.to_vec();
        }
    }
}
