//! The training loop's state: parameters, AdamW, EMA and the seeded generator that draws
//! batches, timesteps and noise, saved together so a resumed run continues exactly.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use super::famo::{likelihood_floor, Famo};
use super::model::{scalar_f64, write_atomically, Modulation, Sample, TrainModel};
use super::optim::{AdamW, Ema, OptimConfig, OptimStep};
use crate::error::{CandleContext, ModelError, Result};
use crate::policy::policy_spec;
use crate::rng::SeededRng;
use crate::weights::{to_vec_f32, write_safetensors, HostTensors, WeightFile};
use crate::PolicyConfig;

/// One frame's frozen features with its raw proprio and the raw action chunk that follows
/// it (L rows; past an episode's end, its last action repeated).
#[derive(Debug, Clone)]
pub struct Item {
    pub vision_hidden: Tensor,
    pub text_hidden: Tensor,
    pub proprio: Vec<f32>,
    pub actions: Vec<f32>,
}

/// What a run is asked to do, beyond the optimiser.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainOptions {
    pub batch: usize,
    /// Weight of `L_load`.
    pub alpha: f64,
    /// Weight of `L_importance`.
    pub beta: f64,
    pub modulation: ModulationKind,
    pub seed: u64,
    pub optim: OptimConfig,
}

/// Which gradient modulation a run uses (docs/model.md section 10).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModulationKind {
    None,
    Mgda,
    Famo,
}

/// One step's record (a line of the JSONL log).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct StepLog {
    pub step: usize,
    pub loss_mix: f64,
    pub loss_load: f64,
    pub loss_importance: f64,
    pub loss_total: f64,
    pub active: Vec<usize>,
    pub min_norm_sq: Option<f64>,
    /// FAMO's task weights over the active experts (under `--modulation famo`).
    pub famo_weights: Option<Vec<f64>>,
    #[serde(flatten)]
    pub metrics: super::model::Metrics,
    #[serde(flatten)]
    pub optim: OptimStep,
}

/// A training run in progress.
pub struct Trainer {
    pub model: TrainModel,
    pub opt: AdamW,
    pub ema: Ema,
    pub options: TrainOptions,
    /// FAMO's task logits (under `--modulation famo`).
    pub famo: Option<Famo>,
    rng: SeededRng,
}

impl Item {
    /// A training sample of this item: a timestep `k ~ U{0..T-1}` and noise `eps ~ N(0, I)`
    /// drawn from `rng` (docs/model.md section 10).
    pub fn noised(&self, c: &PolicyConfig, rng: &mut SeededRng) -> Sample {
        Sample {
            vision_hidden: self.vision_hidden.clone(),
            text_hidden: self.text_hidden.clone(),
            proprio: self.proprio.clone(),
            actions: self.actions.clone(),
            k: rng.below(c.diffusion.train_timesteps),
            eps: rng.normals(c.horizon * c.action_dim),
        }
    }
}

impl Trainer {
    pub fn new(model: TrainModel, options: TrainOptions) -> Result<Self> {
        if options.batch == 0 {
            return Err(ModelError::Training("the batch size must be at least 1".into()));
        }
        let opt = AdamW::new(options.optim, &model.params)?;
        let ema = Ema::new(options.optim.ema_decay, &model.params)?;
        let famo = (options.modulation == ModulationKind::Famo)
            .then(|| Famo::new(model.config.moe.experts, likelihood_floor(&model.config)));
        Ok(Self { model, opt, ema, rng: SeededRng::new(options.seed), options, famo })
    }

    /// Optimiser steps taken.
    pub fn steps_done(&self) -> usize {
        self.opt.step
    }

    /// One optimiser step on a batch drawn (with replacement) from `items`.
    pub fn step(&mut self, items: &[Item]) -> Result<StepLog> {
        if items.is_empty() {
            return Err(ModelError::Training("no training samples".into()));
        }
        let c = self.model.config.clone();
        let batch: Vec<Sample> = (0..self.options.batch)
            .map(|_| {
                let i = self.rng.below(items.len());
                items[i].noised(&c, &mut self.rng)
            })
            .collect();
        let o = self.options;
        let modulation = match (o.modulation, &self.famo) {
            (ModulationKind::None, _) => Modulation::None,
            (ModulationKind::Mgda, _) => Modulation::Mgda,
            (ModulationKind::Famo, Some(f)) => Modulation::Famo(f),
            (ModulationKind::Famo, None) => return Err(ModelError::Training("FAMO without its state".into())),
        };
        let g = self.model.step_grads(&batch, o.alpha, o.beta, modulation)?;
        let l = &g.losses;
        let total = scalar_f64(&l.total)?;
        if !total.is_finite() {
            return Err(ModelError::NonFinite("the training loss"));
        }
        let optim = self.opt.apply(&self.model.params, &g.update)?;
        self.ema.update(&self.model.params)?;
        if let (Some(f), Some(terms)) = (self.famo.as_mut(), g.famo.as_ref()) {
            // FAMO's second half: the same batch's losses after the step move the logits.
            let after = self.model.losses(&batch, o.alpha, o.beta)?;
            let mut now = Vec::with_capacity(terms.active.len());
            for i in &terms.active {
                now.push(match after.per_expert.get(i) {
                    Some(t) => Some(scalar_f64(t)?),
                    None => None,
                });
            }
            f.update(&terms.active, &terms.losses, &now);
        }
        Ok(StepLog {
            step: self.opt.step,
            loss_mix: scalar_f64(&l.mix)?,
            loss_load: scalar_f64(&l.load)?,
            loss_importance: scalar_f64(&l.importance)?,
            loss_total: total,
            active: l.active.clone(),
            min_norm_sq: g.mgda.as_ref().map(|m| m.min_norm_sq),
            famo_weights: g.famo.as_ref().map(|f| f.weights.clone()),
            metrics: g.metrics,
            optim,
        })
    }

    /// `L_mix` over `items` with timesteps and noise drawn from `seed` (the same draws
    /// every call, so values are comparable across steps): the paper's Val-NLL.
    pub fn mix_nll(&self, items: &[Item], seed: u64) -> Result<f64> {
        let c = &self.model.config;
        let mut rng = SeededRng::new(seed);
        let mut sum = 0.0;
        for chunk in items.chunks(self.options.batch.max(1)) {
            let batch: Vec<Sample> = chunk.iter().map(|it| it.noised(c, &mut rng)).collect();
            let l = self.model.losses(&batch, self.options.alpha, self.options.beta)?;
            sum += scalar_f64(&l.mix)? * chunk.len() as f64;
        }
        Ok(sum / items.len().max(1) as f64)
    }

    /// Write the EMA weights as a checkpoint (atomically).
    pub fn export(&self, path: &Path, name: &str, backbone: &str) -> Result<()> {
        self.model.export(path, Some(&self.ema.values), name, backbone)
    }

    /// Save everything `resume` needs: parameters, normaliser, moments, EMA, step and
    /// generator state.
    pub fn save_state(&self, path: &Path) -> Result<()> {
        let mut tensors = Vec::new();
        for (n, s, d) in self.model.host_tensors(None)? {
            tensors.push((format!("param.{n}"), s, d));
        }
        for (i, p) in self.model.params.iter().enumerate() {
            let shape = p.var.as_tensor().dims().to_vec();
            for (prefix, t) in [("m", &self.opt.m[i]), ("v", &self.opt.v[i]), ("ema", &self.ema.values[i])] {
                tensors.push((format!("{prefix}.{}", p.name), shape.clone(), to_vec_f32(t)?));
            }
        }
        let (state, spare) = self.rng.state();
        let options = serde_json::to_string(&self.options).map_err(|e| ModelError::file(path, e))?;
        let meta = HashMap::from([
            ("lmoe.train_state".to_string(), "1".to_string()),
            ("lmoe.config".to_string(), self.model.config.to_json()),
            ("options".to_string(), options),
            ("step".to_string(), self.opt.step.to_string()),
            ("ema_updates".to_string(), self.ema.updates.to_string()),
            ("rng_state".to_string(), state.to_string()),
            ("rng_spare".to_string(), spare.map(|s| s.to_bits().to_string()).unwrap_or_default()),
            ("famo".to_string(), serde_json::to_string(&self.famo).map_err(|e| ModelError::file(path, e))?),
        ]);
        write_atomically(path, |tmp| write_safetensors(tmp, &tensors, &[], meta))
    }

    /// Continue the run saved at `path`. `options` may change only the total step count
    /// (a longer run); anything else differing is refused, since it would not continue the
    /// same run.
    pub fn resume(path: &Path, device: &Device, max_text_tokens: usize, total_steps: Option<usize>) -> Result<Self> {
        // The weight file reader's checks: a regular, untruncated file, each tensor by name
        // with its dtype and shape.
        let wf = WeightFile::open(path)?;
        let meta = wf.metadata()?;
        let get = |k: &str| {
            meta.get(k)
                .ok_or_else(|| ModelError::Metadata { key: k.into(), reason: "missing from the training state".into() })
        };
        if get("lmoe.train_state")? != "1" {
            return Err(ModelError::file(path, "not a training state file"));
        }
        let num = |k: &str| -> Result<u64> {
            get(k)?.parse().map_err(|_| ModelError::Metadata { key: k.into(), reason: "not an integer".into() })
        };
        let config = PolicyConfig::from_value(
            &serde_json::from_str(get("lmoe.config")?).map_err(|e| ModelError::file(path, e))?,
        )?;
        let mut options: TrainOptions = serde_json::from_str(get("options")?).map_err(|e| ModelError::file(path, e))?;
        if let Some(t) = total_steps {
            options.optim.total_steps = t;
        }
        let mut host = HostTensors::default();
        for (s, _) in policy_spec(&config)? {
            let data = wf.read_checked(&format!("param.{}", s.name), &s.shape)?;
            host.tensors.insert(s.name, (s.shape, data));
        }
        let model = TrainModel::from_host(config, host, device, max_text_tokens)?;
        let mut t = Self::new(model, options)?;
        let read = |key: String, like: &Tensor| -> Result<Tensor> {
            Tensor::from_vec(wf.read_checked(&key, like.dims())?, like.dims(), device).ctx("optimiser state")
        };
        for (i, p) in t.model.params.iter().enumerate() {
            let like = p.var.as_tensor().clone();
            t.opt.m[i] = read(format!("m.{}", p.name), &like)?;
            t.opt.v[i] = read(format!("v.{}", p.name), &like)?;
            t.ema.values[i] = read(format!("ema.{}", p.name), &like)?;
        }
        t.opt.step = num("step")? as usize;
        t.ema.updates = num("ema_updates")? as usize;
        let spare = match get("rng_spare")?.as_str() {
            "" => None,
            s => Some(f32::from_bits(
                s.parse()
                    .map_err(|_| ModelError::Metadata { key: "rng_spare".into(), reason: "not an integer".into() })?,
            )),
        };
        t.rng = SeededRng::from_state(num("rng_state")?, spare);
        t.famo = serde_json::from_str(get("famo")?).map_err(|e| ModelError::file(path, e))?;
        Ok(t)
    }
}

/// Per-dimension minimum and maximum of the items' proprio and actions, in the order of the
/// normaliser's buffers (`proprio_min`, `proprio_max`, `action_min`, `action_max`): docs/model.md
/// section 10 sets the normaliser from the training data.
pub fn data_ranges(items: &[Item], c: &PolicyConfig) -> Result<[Vec<f32>; 4]> {
    if items.is_empty() {
        return Err(ModelError::Training("no samples to take the normaliser's ranges from".into()));
    }
    let (dp, da) = (c.proprio_dim, c.action_dim);
    let (mut pl, mut ph) = (vec![f32::INFINITY; dp], vec![f32::NEG_INFINITY; dp]);
    let (mut al, mut ah) = (vec![f32::INFINITY; da], vec![f32::NEG_INFINITY; da]);
    for (n, it) in items.iter().enumerate() {
        if it.proprio.len() != dp || it.actions.len() != c.horizon * da {
            return Err(ModelError::Training(format!(
                "sample {n}: {} proprio values and {} actions, expected {dp} and {} x {da}",
                it.proprio.len(),
                it.actions.len(),
                c.horizon
            )));
        }
        for (i, &v) in it.proprio.iter().enumerate() {
            pl[i] = pl[i].min(v);
            ph[i] = ph[i].max(v);
        }
        for (i, &v) in it.actions.iter().enumerate() {
            al[i % da] = al[i % da].min(v);
            ah[i % da] = ah[i % da].max(v);
        }
    }
    Ok([pl, ph, al, ah])
}

/// Fresh trainable heads for `config`: the reference's initialisation from `seed`, the
/// normaliser from `items`' ranges.
pub fn init_model(
    config: &PolicyConfig,
    seed: u64,
    items: &[Item],
    device: &Device,
    max_text_tokens: usize,
) -> Result<TrainModel> {
    let (mut t, _) = crate::checkpoint::synthetic_tensors(config, seed)?;
    set_normaliser(&mut t, config, items)?;
    TrainModel::from_host(config.clone(), t, device, max_text_tokens)
}

/// Replace the normaliser buffers of `t` with `items`' ranges (how every run sets them).
fn set_normaliser(t: &mut HostTensors, config: &PolicyConfig, items: &[Item]) -> Result<()> {
    let spec = policy_spec(config)?;
    let buffers = spec.iter().filter(|(_, r)| *r == crate::weights::Role::Buffer);
    for ((s, _), v) in buffers.zip(data_ranges(items, config)?) {
        t.tensors.insert(s.name.clone(), (s.shape.clone(), v));
    }
    Ok(())
}

/// A checkpoint to start a run from (a curriculum's next stage, or a fine-tune), opened and
/// checked to have the run's config before any work.
pub struct StartPoint {
    file: WeightFile,
    config: PolicyConfig,
}

impl StartPoint {
    /// Open `path` and require its config to be `config`.
    pub fn open(path: &Path, config: &PolicyConfig) -> Result<Self> {
        let file = WeightFile::open(path)?;
        let (theirs, _) = crate::checkpoint::read_config(&file)?;
        if &theirs != config {
            return Err(ModelError::file(
                path,
                "its config is not this run's (--config): a start point must have the same shapes and settings",
            ));
        }
        Ok(Self { file, config: theirs })
    }

    /// Trainable heads with every tensor from the file except the normaliser, which is set
    /// from `items`' ranges as for a fresh run.
    pub fn model(&self, items: &[Item], device: &Device, max_text_tokens: usize) -> Result<TrainModel> {
        let mut host = HostTensors::default();
        for (s, _) in policy_spec(&self.config)? {
            let data = self.file.read_checked(&s.name, &s.shape)?;
            host.tensors.insert(s.name, (s.shape, data));
        }
        set_normaliser(&mut host, &self.config, items)?;
        TrainModel::from_host(self.config.clone(), host, device, max_text_tokens)
    }
}
