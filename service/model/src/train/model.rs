//! The policy heads as trainable variables, and one training step's losses, gradients and
//! MGDA-modulated update (docs/model.md section 10).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Tensor, Var};

use super::objective::{losses, mdn_log_probs, min_norm_weights, quadratic, top_k, Losses, SampleTerms};
use crate::checkpoint::{CheckpointSource, FORMAT};
use crate::ddim::Ddim;
use crate::error::{CandleContext, ModelError, Result};
use crate::nn::{Mode, Target};
use crate::policy::{policy_spec, PolicyHeads};
use crate::weights::{to_vec_f32, write_safetensors, HostTensors, NamedTensor, Role, TensorSpec, WeightFile, Weights};
use crate::Policy;
use crate::PolicyConfig;

/// One training sample (docs/model.md section 10): the frozen backbone's hidden states, raw
/// proprio, a raw action chunk, the diffusion timestep and the target noise.
#[derive(Debug, Clone)]
pub struct Sample {
    /// (10, tokens per view, vision hidden).
    pub vision_hidden: Tensor,
    /// (text tokens, text hidden).
    pub text_hidden: Tensor,
    /// Raw proprio (proprio_dim).
    pub proprio: Vec<f32>,
    /// Raw actions, (L, Da) row-major.
    pub actions: Vec<f32>,
    /// DDPM timestep `k` in `0..T`.
    pub k: usize,
    /// Target noise, (L, Da) row-major.
    pub eps: Vec<f32>,
}

/// How the shared parameters' gradient is formed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Modulation<'a> {
    /// The plain gradient of `L` everywhere.
    None,
    /// MGDA's min-norm combination of the active experts' gradients plus the mixture
    /// NLL's gradient (what the paper calls FAMO; section 10).
    Mgda,
    /// The real FAMO (Liu et al. 2023; [`super::famo`]): `sum_i c_i grad L_i` with the
    /// coefficients from its current task weights.
    Famo(&'a super::famo::Famo),
}

/// The FAMO part of a step.
#[derive(Debug, Clone)]
pub struct FamoTerms {
    /// Active experts, ascending.
    pub active: Vec<usize>,
    /// Their losses `L_i` before the step.
    pub losses: Vec<f64>,
    /// Their task weights `z` and loss coefficients `c`.
    pub weights: Vec<f64>,
    pub coefficients: Vec<f64>,
}

/// One trainable tensor.
#[derive(Debug, Clone)]
pub struct Param {
    pub name: String,
    pub var: Var,
    /// Outside `moe.experts.*`: modulated by MGDA.
    pub shared: bool,
    /// Takes weight decay (not a bias, norm weight or embedding).
    pub decay: bool,
}

/// The MGDA part of a step.
#[derive(Debug, Clone)]
pub struct MgdaTerms {
    /// Active experts, ascending.
    pub active: Vec<usize>,
    /// Gram matrix of their shared-parameter gradients, row-major.
    pub gram: Vec<f64>,
    /// Min-norm weights on the simplex.
    pub alpha: Vec<f64>,
    /// `alpha^T gram alpha`.
    pub min_norm_sq: f64,
    /// `|g_i|` per active expert.
    pub norms: Vec<f64>,
}

/// The paper's routing and conflict metrics (section IV), for one batch.
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
pub struct Metrics {
    /// Mean pairwise cosine of the active experts' shared gradients (1 with fewer than two;
    /// only measured under MGDA, which computes those gradients).
    pub grad_cos: Option<f64>,
    /// Population variance of the top-1 fractions `f`.
    pub load_var: f64,
    /// Mean over the batch of the largest gate probability.
    pub top1_mean: f64,
}

/// Everything one training step computes before the optimiser.
#[derive(Debug)]
pub struct StepGrads {
    pub losses: Losses,
    /// The plain gradient of `L` per parameter (zeros where none flows), in parameter order.
    pub plain: Vec<Tensor>,
    /// What the optimiser applies: `plain` for the experts (and everywhere without
    /// modulation); for the shared parameters under MGDA `sum_i a_i g_i + grad L_mix`.
    pub update: Vec<Tensor>,
    pub mgda: Option<MgdaTerms>,
    pub famo: Option<FamoTerms>,
    pub metrics: Metrics,
    /// Gate probabilities (B, Ne).
    pub gates: Vec<Vec<f32>>,
}

/// Policy heads built from trainable variables in differentiable mode.
pub struct TrainModel {
    pub config: PolicyConfig,
    pub heads: PolicyHeads,
    pub params: Vec<Param>,
    spec: Vec<(TensorSpec, Role)>,
    /// The section-7 `alpha_bar` table (float32).
    alphas: Vec<f32>,
}

fn no_decay(name: &str, role: Role) -> bool {
    matches!(role, Role::Bias | Role::NormWeight)
        || name.ends_with("_embed")
        || name.ends_with("_emb")
        || name.ends_with("summary_token")
}

impl TrainModel {
    /// Trainable heads for `config` from `tensors` (every tensor of the policy spec,
    /// normaliser included), on `target.device` in differentiable mode.
    pub fn from_host(
        config: PolicyConfig,
        tensors: HostTensors,
        device: &candle_core::Device,
        max_text_tokens: usize,
    ) -> Result<Self> {
        let vb = Weights::from_host(tensors, Target::new(device, Mode::Differentiable)).trainable();
        Self::build(config, vb, max_text_tokens)
    }

    /// Trainable heads from a checkpoint file (docs/model.md section 9), with its config.
    pub fn from_file(path: &Path, device: &candle_core::Device, max_text_tokens: usize) -> Result<Self> {
        let wf = WeightFile::open(path)?;
        let (config, _) = crate::checkpoint::read_config(&wf)?;
        let vb = Weights::from_file(wf, Target::new(device, Mode::Differentiable)).trainable();
        Self::build(config, vb, max_text_tokens)
    }

    fn build(config: PolicyConfig, vb: Weights, max_text_tokens: usize) -> Result<Self> {
        let heads = PolicyHeads::new(&vb, &config, max_text_tokens)?;
        let loaded = vb.finish(|_| false)?;
        let roles: HashMap<&str, Role> = loaded.spec.iter().map(|(s, r)| (s.name.as_str(), *r)).collect();
        let params = loaded
            .vars
            .into_iter()
            .map(|(name, var)| {
                let role = roles.get(name.as_str()).copied().unwrap_or(Role::Weight);
                Param { shared: !name.starts_with("moe.experts."), decay: !no_decay(&name, role), name, var }
            })
            .collect();
        let spec = policy_spec(&config)?;
        let df = &config.diffusion;
        let alphas = Ddim::new(df.train_timesteps, df.inference_steps, df.clip_sample as f32).alphas_cumprod().to_vec();
        Ok(Self { config, heads, params, spec, alphas })
    }

    /// Section 10's forward for one sample: routing and the top-2 experts' likelihoods.
    pub fn sample_terms(&self, s: &Sample) -> Result<SampleTerms> {
        sample_terms(&self.heads, &self.config, &self.alphas, s)
    }

    /// The losses of a batch (no gradients taken).
    pub fn losses(&self, batch: &[Sample], alpha: f64, beta: f64) -> Result<Losses> {
        let terms = batch_terms(&self.heads, &self.config, &self.alphas, batch)?;
        losses(&terms, alpha, beta).ctx("section-10 losses")
    }

    fn grads_of(&self, loss: &Tensor, which: impl Fn(&Param) -> bool) -> Result<Vec<Option<Tensor>>> {
        let store = loss.backward().ctx("backward pass")?;
        self.params
            .iter()
            .map(|p| {
                if !which(p) {
                    return Ok(None);
                }
                Ok(Some(match store.get(p.var.as_tensor()) {
                    Some(g) => g.clone(),
                    None => p.var.as_tensor().zeros_like().ctx("a zero gradient")?,
                }))
            })
            .collect()
    }

    /// One step's losses, plain gradients and update direction.
    pub fn step_grads(&self, batch: &[Sample], alpha: f64, beta: f64, modulation: Modulation) -> Result<StepGrads> {
        let terms = batch_terms(&self.heads, &self.config, &self.alphas, batch)?;
        let gates: Vec<Vec<f32>> =
            terms.iter().map(|t| t.gate.to_vec1::<f32>()).collect::<candle_core::Result<_>>().ctx("gates")?;
        let l = losses(&terms, alpha, beta).ctx("section-10 losses")?;
        let plain: Vec<Tensor> = self.grads_of(&l.total, |_| true)?.into_iter().flatten().collect();
        let f = &l.top1_fraction;
        let fm = f.iter().sum::<f64>() / f.len() as f64;
        let load_var = f.iter().map(|x| (x - fm).powi(2)).sum::<f64>() / f.len() as f64;
        let top1_mean =
            gates.iter().map(|g| g.iter().cloned().fold(f32::MIN, f32::max) as f64).sum::<f64>() / gates.len() as f64;
        let mut metrics = Metrics { grad_cos: None, load_var, top1_mean };
        if matches!(modulation, Modulation::None) {
            return Ok(StepGrads { update: plain.clone(), plain, losses: l, mgda: None, famo: None, metrics, gates });
        }
        if let Modulation::Famo(famo) = modulation {
            let losses: Vec<f64> = l.active.iter().map(|i| scalar_f64(&l.per_expert[i])).collect::<Result<_>>()?;
            let coefficients = famo.coefficients(&l.active, &losses);
            let mut combined: Option<Tensor> = None;
            for (i, c) in l.active.iter().zip(&coefficients) {
                let t = (&l.per_expert[i] * *c).ctx("a FAMO-weighted loss")?;
                combined = Some(match combined {
                    Some(acc) => (acc + t).ctx("the FAMO loss")?,
                    None => t,
                });
            }
            let combined = combined.ok_or_else(|| ModelError::Training("no active expert".into()))?;
            let shared = self.grads_of(&combined, |p| p.shared)?;
            let update = self
                .params
                .iter()
                .zip(shared)
                .zip(&plain)
                .map(|((p, s), pl)| if p.shared { s.unwrap_or_else(|| pl.clone()) } else { pl.clone() })
                .collect();
            let weights = famo.weights(&l.active);
            let terms = FamoTerms { active: l.active.clone(), losses, weights, coefficients };
            return Ok(StepGrads { plain, update, losses: l, mgda: None, famo: Some(terms), metrics, gates });
        }
        let mut per: Vec<Vec<Tensor>> = Vec::with_capacity(l.active.len());
        for i in &l.active {
            per.push(self.grads_of(&l.per_expert[i], |p| p.shared)?.into_iter().flatten().collect());
        }
        let n = per.len();
        let mut gram = vec![0f64; n * n];
        for i in 0..n {
            for j in i..n {
                let mut s = 0f64;
                for (a, b) in per[i].iter().zip(&per[j]) {
                    s += (a * b).and_then(|t| t.sum_all()).and_then(|t| t.to_scalar::<f32>()).ctx("a Gram entry")?
                        as f64;
                }
                gram[i * n + j] = s;
                gram[j * n + i] = s;
            }
        }
        let a = min_norm_weights(&gram, n, 20_000);
        let norms: Vec<f64> = (0..n).map(|i| gram[i * n + i].sqrt()).collect();
        let mut cos = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                cos.push(gram[i * n + j] / (norms[i] * norms[j]));
            }
        }
        metrics.grad_cos = Some(if cos.is_empty() { 1.0 } else { cos.iter().sum::<f64>() / cos.len() as f64 });
        let mix = self.grads_of(&l.mix, |p| p.shared)?;
        let mut update = Vec::with_capacity(self.params.len());
        let mut shared_idx = 0;
        for (pi, p) in self.params.iter().enumerate() {
            if !p.shared {
                update.push(plain[pi].clone());
                continue;
            }
            let mut u = mix[pi].clone().ok_or_else(|| ModelError::Training("no mixture gradient".into()))?;
            for (ai, g) in a.iter().zip(&per) {
                u = (u + (&g[shared_idx] * *ai).ctx("weighted gradient")?).ctx("update")?;
            }
            update.push(u);
            shared_idx += 1;
        }
        let min_norm_sq = quadratic(&gram, n, &a);
        let mgda = MgdaTerms { active: l.active.clone(), gram, alpha: a, min_norm_sq, norms };
        Ok(StepGrads { plain, update, losses: l, mgda: Some(mgda), famo: None, metrics, gates })
    }

    /// The current values of every tensor of the checkpoint (parameters, then the
    /// normaliser), in file order; `values` overrides the parameters (EMA weights).
    pub fn host_tensors(&self, values: Option<&[Tensor]>) -> Result<Vec<NamedTensor>> {
        let mut by_name: HashMap<&str, Vec<f32>> = HashMap::new();
        for (i, p) in self.params.iter().enumerate() {
            let t = values.map(|v| &v[i]).unwrap_or(p.var.as_tensor());
            by_name.insert(&p.name, to_vec_f32(t)?);
        }
        let buffers = self.spec.iter().filter(|(_, r)| *r == Role::Buffer);
        for ((s, _), v) in buffers.zip(self.heads.normalizer.buffers()) {
            by_name.insert(&s.name, v);
        }
        self.spec
            .iter()
            .map(|(s, _)| {
                let data = by_name
                    .remove(s.name.as_str())
                    .ok_or_else(|| ModelError::tensor(&s.name, "missing from the trainer"))?;
                Ok((s.name.clone(), s.shape.clone(), data))
            })
            .collect()
    }

    /// Write a checkpoint (docs/model.md section 9) to `path` atomically: a temporary file in the
    /// same directory, renamed over `path`, so a watcher never reads half a file.
    pub fn export(&self, path: &Path, values: Option<&[Tensor]>, name: &str, backbone: &str) -> Result<()> {
        let tensors = self.host_tensors(values)?;
        let meta = HashMap::from([
            ("lmoe.format".to_string(), FORMAT.to_string()),
            ("lmoe.config".to_string(), self.config.to_json()),
            ("lmoe.name".to_string(), name.to_string()),
            ("lmoe.backbone".to_string(), backbone.to_string()),
        ]);
        write_atomically(path, |tmp| write_safetensors(tmp, &tensors, &[], meta))
    }

    /// A servable [`Policy`] of the current weights (or `values`, the EMA), in `target`'s
    /// mode: what the trainer itself would sample, for comparison with a loaded export.
    pub fn policy(
        &self,
        values: Option<&[Tensor]>,
        step: usize,
        max_text_tokens: usize,
        target: impl Into<Target>,
    ) -> Result<Policy> {
        let tensors =
            HostTensors { tensors: self.host_tensors(values)?.into_iter().map(|(n, s, d)| (n, (s, d))).collect() };
        Policy::from_tensors(self.config.clone(), tensors, CheckpointSource::Training { step }, max_text_tokens, target)
    }

    /// The parameters' current values, detached copies.
    pub fn values(&self) -> Result<Vec<Tensor>> {
        self.params.iter().map(|p| p.var.as_tensor().detach().copy().ctx("a parameter copy")).collect()
    }
}

/// Section 10's forward for one sample on any heads (a trainer's, or a loaded policy's in
/// kernel mode, to check the two agree): routing and the top-2 experts' likelihoods.
pub fn sample_terms(heads: &PolicyHeads, c: &PolicyConfig, alphas: &[f32], s: &Sample) -> Result<SampleTerms> {
    let mut terms = batch_terms(heads, c, alphas, std::slice::from_ref(s))?;
    terms.pop().ok_or_else(|| ModelError::Training("no terms for one sample".into()))
}

/// [`sample_terms`] of a batch, in its order. Samples whose instructions have the same
/// number of text tokens go through the heads together, so each layer runs one product
/// for all of them and each weight gets one gradient product instead of one per sample.
pub fn batch_terms(
    heads: &PolicyHeads,
    c: &PolicyConfig,
    alphas: &[f32],
    batch: &[Sample],
) -> Result<Vec<SampleTerms>> {
    let mut groups: Vec<(usize, Vec<usize>)> = Vec::new();
    for (i, s) in batch.iter().enumerate() {
        let t = s.text_hidden.dims().first().copied().unwrap_or(0);
        match groups.iter_mut().find(|(n, _)| *n == t) {
            Some((_, g)) => g.push(i),
            None => groups.push((t, vec![i])),
        }
    }
    let mut out: Vec<Option<SampleTerms>> = vec![None; batch.len()];
    for (_, idx) in groups {
        let group: Vec<&Sample> = idx.iter().map(|&i| &batch[i]).collect();
        for (i, t) in idx.into_iter().zip(group_terms(heads, c, alphas, &group)?) {
            out[i] = Some(t);
        }
    }
    out.into_iter().map(|t| t.ok_or_else(|| ModelError::Training("a sample lost its terms".into()))).collect()
}

/// One group of samples with equally long instructions, through the heads as one batch.
fn group_terms(heads: &PolicyHeads, c: &PolicyConfig, alphas: &[f32], batch: &[&Sample]) -> Result<Vec<SampleTerms>> {
    let (l, da, m) = (c.horizon, c.action_dim, c.moe.components);
    let nz = &heads.normalizer;
    let b = batch.len();
    let (mut x, mut eps, mut proprio, mut ks) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for s in batch {
        if s.actions.len() != l * da || s.eps.len() != l * da || s.proprio.len() != c.proprio_dim {
            return Err(ModelError::Training(format!(
                "a training sample needs {} proprio values and {l} x {da} actions and noise; got {}, {} and {}",
                c.proprio_dim,
                s.proprio.len(),
                s.actions.len(),
                s.eps.len()
            )));
        }
        let k = s.k;
        let ab: f32 =
            *alphas.get(k).ok_or_else(|| ModelError::Training(format!("timestep {k} outside 0..{}", alphas.len())))?;
        let (sa, sb) = (ab.sqrt(), (1.0 - ab).sqrt());
        x.extend(s.actions.iter().zip(&s.eps).enumerate().map(|(i, (&a, &e))| {
            let (lo, hi) = (nz.action_min[i % da], nz.action_max[i % da]);
            let a = 2.0 * (a - lo) / (hi - lo).max(1e-4) - 1.0;
            sa * a + sb * e
        }));
        eps.extend_from_slice(&s.eps);
        proprio.extend(nz.normalize_proprio(&s.proprio));
        ks.push(k);
    }
    let Some(first) = batch.first() else { return Ok(Vec::new()) };
    let dev = first.vision_hidden.device();
    let x = Tensor::from_vec(x, (b, l, da), dev).ctx("noisy actions")?;
    let eps = Tensor::from_vec(eps, (b, l, da), dev).ctx("target noise")?;
    let stack = |f: fn(&Sample) -> &Tensor, what: &'static str| {
        Tensor::stack(&batch.iter().map(|s| f(s)).collect::<Vec<_>>(), 0).ctx(what)
    };
    let vision = stack(|s| &s.vision_hidden, "a batch of vision features")?;
    let text = stack(|s| &s.text_hidden, "a batch of text features")?;
    let (z, _) = heads.lcvr.forward_batch(&vision, &text).ctx("LCVR")?;
    let p = Tensor::from_vec(proprio, (b, c.proprio_dim), dev).ctx("proprio")?;
    let state = Tensor::cat(&[z, p], 1).ctx("state vectors")?;
    let cond = heads.denoiser.cond_obs(&state).ctx("condition")?;
    let (_, x_feat) = heads.denoiser.forward_batch(&x, &ks, &cond).ctx("denoiser")?;
    let gates = heads.moe.gate_probs(&x_feat).ctx("gate")?;
    let gate_values = gates.to_vec2::<f32>().ctx("gate values")?;
    let tops: Vec<Vec<usize>> = gate_values.iter().map(|g| top_k(g, 2)).collect();
    let mut log_p: Vec<BTreeMap<usize, Tensor>> = vec![BTreeMap::new(); b];
    for e in 0..c.moe.experts {
        let routed: Vec<u32> = (0..b).filter(|&i| tops[i].contains(&e)).map(|i| i as u32).collect();
        if routed.is_empty() {
            continue;
        }
        let idx = Tensor::new(routed.as_slice(), dev).ctx("routing indices")?;
        let out = heads.moe.expert(e, &x_feat.index_select(&idx, 0).ctx("routed features")?).ctx("expert")?;
        let eps_e = eps.index_select(&idx, 0).ctx("routed noise")?;
        let lp = mdn_log_probs(&out, &eps_e, m, da, c.moe.sigma_min).ctx("MDN likelihood")?;
        for (j, &i) in routed.iter().enumerate() {
            log_p[i as usize].insert(e, lp.get(j).ctx("a likelihood")?);
        }
    }
    tops.into_iter()
        .zip(log_p)
        .enumerate()
        .map(|(i, (top, log_p))| Ok(SampleTerms { gate: gates.get(i).ctx("a sample's gate")?, top, log_p }))
        .collect()
}

/// The value of a one-element tensor (a loss) as f64.
pub(crate) fn scalar_f64(t: &Tensor) -> Result<f64> {
    Ok(to_vec_f32(t)?.first().copied().unwrap_or(f32::NAN) as f64)
}

/// Run `write` on a temporary sibling of `path`, then rename it over `path`.
pub fn write_atomically(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let file = path.file_name().ok_or_else(|| ModelError::file(path, "not a file path"))?;
    let tmp = path.with_file_name(format!(".{}.tmp-{}", file.to_string_lossy(), std::process::id()));
    if let Err(e) = write(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| ModelError::file(path, e))
}
