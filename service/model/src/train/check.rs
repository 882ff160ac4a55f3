//! Checking a trainer's numerics against a `lmoe_reference.py train-golden` file: the batch
//! it stores is recomputed here, and every loss part, gradient and MGDA term is compared
//! with the reference's float64 values, relative to each tensor's scale.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use safetensors::{Dtype, SafeTensors};

use super::model::{scalar_f64, Modulation, Sample, TrainModel};
use crate::error::{CandleContext, ModelError, Result};
use crate::weights::to_vec_f32;

/// A `train-golden` file read into float64 values.
pub struct Golden {
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f64>)>,
    pub metadata: BTreeMap<String, String>,
}

impl Golden {
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| ModelError::file(path, e))?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| ModelError::file(path, e))?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| ModelError::file(path, e))?;
        let metadata: BTreeMap<String, String> = header.metadata().clone().unwrap_or_default().into_iter().collect();
        if metadata.get("lmoe.train_golden").map(String::as_str) != Some("1") {
            return Err(ModelError::file(path, "not a train-golden file (no 'lmoe.train_golden' = '1' metadata)"));
        }
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let d = view.data();
            let values: Vec<f64> = match view.dtype() {
                Dtype::F64 => d.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect(),
                Dtype::F32 => {
                    d.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])) as f64).collect()
                }
                Dtype::I64 => {
                    d.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f64).collect()
                }
                other => return Err(ModelError::tensor(&name, format!("dtype {other:?} in a train-golden file"))),
            };
            tensors.insert(name, (view.shape().to_vec(), values));
        }
        Ok(Self { tensors, metadata })
    }

    fn get(&self, name: &str) -> Result<&(Vec<usize>, Vec<f64>)> {
        self.tensors.get(name).ok_or_else(|| ModelError::tensor(name, "missing from the train-golden file"))
    }

    fn scalar_meta(&self, key: &str) -> Result<f64> {
        self.metadata
            .get(key)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| ModelError::Metadata { key: key.into(), reason: "missing or not a number".into() })
    }

    /// The auxiliary loss weights the reference used.
    pub fn alpha_beta(&self) -> Result<(f64, f64)> {
        Ok((self.scalar_meta("alpha_load")?, self.scalar_meta("beta_importance")?))
    }

    /// The batch it stored (`batch.B.*`), as f32 samples on `device`.
    pub fn batch(&self, device: &Device) -> Result<Vec<Sample>> {
        let mut out = Vec::new();
        for b in 0.. {
            let key = |n: &str| format!("batch.{b}.{n}");
            if !self.tensors.contains_key(&key("k")) {
                break;
            }
            let f32s = |n: &str| -> Result<(Vec<usize>, Vec<f32>)> {
                let (s, v) = self.get(&key(n))?;
                Ok((s.clone(), v.iter().map(|&x| x as f32).collect()))
            };
            let tensor = |n: &str| -> Result<Tensor> {
                let (s, v) = f32s(n)?;
                Tensor::from_vec(v, s, device).ctx("a golden batch tensor")
            };
            out.push(Sample {
                vision_hidden: tensor("vision_hidden")?,
                text_hidden: tensor("text_hidden")?,
                proprio: f32s("proprio")?.1,
                actions: f32s("actions")?.1,
                k: self.get(&key("k"))?.1.first().copied().unwrap_or(-1.0) as usize,
                eps: f32s("eps")?.1,
            });
        }
        if out.is_empty() {
            return Err(ModelError::tensor("batch.0.k", "missing: the file stores no batch"));
        }
        Ok(out)
    }
}

/// The worst relative error of one group of tensors.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GroupError {
    pub group: String,
    /// Tensors compared.
    pub tensors: usize,
    /// The tensor with the largest error.
    pub worst: String,
    /// `max |ours - reference| / max |reference|` of that tensor.
    pub rel_err: f64,
}

/// The comparison of one training step with a golden file.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CheckReport {
    pub groups: Vec<GroupError>,
    /// The active expert sets agree exactly.
    pub active_equal: bool,
    pub active: Vec<usize>,
    pub reference_active: Vec<usize>,
}

impl CheckReport {
    pub fn worst(&self) -> f64 {
        self.groups.iter().map(|g| g.rel_err).fold(0.0, f64::max)
    }

    pub fn passes(&self, tolerance: f64) -> bool {
        self.active_equal && self.worst() <= tolerance
    }
}

/// Error of `ours` against `reference`, relative to the reference's largest magnitude.
pub fn rel_err(ours: &[f64], reference: &[f64]) -> f64 {
    rel_err_to(ours, reference, reference.iter().fold(0f64, |m, x| m.max(x.abs())))
}

/// Error of `ours` against `reference`, relative to `scale` (at least 1e-12).
pub fn rel_err_to(ours: &[f64], reference: &[f64], scale: f64) -> f64 {
    if ours.len() != reference.len() {
        return f64::INFINITY;
    }
    let scale = scale.max(1e-12);
    let diff = ours.iter().zip(reference).fold(0f64, |m, (a, b)| m.max((a - b).abs()));
    if ours.iter().any(|x| !x.is_finite()) {
        return f64::INFINITY;
    }
    diff / scale
}

/// Recompute the step stored in `golden` with `model` and compare every part of it.
pub fn check(model: &TrainModel, golden: &Golden, device: &Device) -> Result<CheckReport> {
    let batch = golden.batch(device)?;
    let (alpha, beta) = golden.alpha_beta()?;
    let step = model.step_grads(&batch, alpha, beta, Modulation::Mgda)?;
    let mut groups: BTreeMap<&str, GroupError> = BTreeMap::new();
    // `a^T G a` at the minimum is a difference of Gram-sized terms (the experts' gradients
    // nearly cancel): its error is measured against the Gram matrix's scale.
    let gram_scale = golden.get("mgda.gram")?.1.iter().fold(0f64, |m, x| m.max(x.abs()));
    let mut add = |group: &'static str, name: &str, ours: &[f64]| -> Result<()> {
        let (_, reference) = golden.get(name)?;
        let e =
            if name == "mgda.min_norm_sq" { rel_err_to(ours, reference, gram_scale) } else { rel_err(ours, reference) };
        let g = groups.entry(group).or_insert(GroupError {
            group: group.into(),
            tensors: 0,
            worst: String::new(),
            rel_err: -1.0,
        });
        g.tensors += 1;
        if e > g.rel_err {
            g.rel_err = e;
            g.worst = name.to_string();
        }
        Ok(())
    };
    let l = &step.losses;
    for (n, t) in [("mix", &l.mix), ("load", &l.load), ("importance", &l.importance), ("total", &l.total)] {
        add("loss", &format!("loss.{n}"), &[scalar_f64(t)?])?;
    }
    let gates: Vec<f64> = step.gates.iter().flatten().map(|&x| x as f64).collect();
    add("gates", "gates", &gates)?;
    add("top1_fraction", "top1_fraction", &l.top1_fraction)?;
    for (p, g) in model.params.iter().zip(&step.plain) {
        let v: Vec<f64> = to_vec_f32(g)?.into_iter().map(f64::from).collect();
        add("grad", &format!("grad.{}", p.name), &v)?;
    }
    let mgda = step.mgda.as_ref().ok_or_else(|| ModelError::Training("no MGDA terms".into()))?;
    let reference_active: Vec<usize> = golden.get("mgda.active")?.1.iter().map(|&x| x as usize).collect();
    let active_equal = reference_active == mgda.active;
    if active_equal {
        for (i, t) in &l.per_expert {
            add("loss.per_expert", &format!("loss.per_expert.{i}"), &[scalar_f64(t)?])?;
        }
        add("mgda.gram", "mgda.gram", &mgda.gram)?;
        add("mgda.alpha", "mgda.alpha", &mgda.alpha)?;
        add("mgda.min_norm_sq", "mgda.min_norm_sq", &[mgda.min_norm_sq])?;
        for (i, n) in mgda.active.iter().zip(&mgda.norms) {
            add("mgda.grad_expert_norm", &format!("mgda.grad_expert.{i}.norm"), &[*n])?;
        }
        for (p, u) in model.params.iter().zip(&step.update) {
            if p.shared {
                let v: Vec<f64> = to_vec_f32(u)?.into_iter().map(f64::from).collect();
                add("mgda.update", &format!("mgda.update.{}", p.name), &v)?;
            }
        }
    }
    let m = &step.metrics;
    add("metric", "metric.grad_cos", &[m.grad_cos.unwrap_or(f64::NAN)])?;
    add("metric", "metric.load_var", &[m.load_var])?;
    add("metric", "metric.top1_mean", &[m.top1_mean])?;
    Ok(CheckReport {
        groups: groups.into_values().collect(),
        active_equal,
        active: mgda.active.clone(),
        reference_active,
    })
}
