//! Policy checkpoints (docs/model.md section 9): one safetensors file of the policy heads with
//! `lmoe.format` and `lmoe.config` metadata. Loading refuses a wrong format, an invalid
//! config, a backbone mismatch and missing, extra, mis-shaped or non-finite tensors, naming
//! the first offending field or tensor.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::backbone::Precision;
use crate::config::{BackboneBlock, PolicyConfig};
use crate::ddim::Ddim;
use crate::error::{ModelError, Result};
use crate::nn::Target;
use crate::policy::{policy_spec, Normalizer, PolicyHeads};
use crate::weights::synthetic::{self, Scheme};
use crate::weights::{write_safetensors, HostTensors, Role, TensorSpec, WeightFile, Weights};

pub const FORMAT: &str = "1";

/// Where a checkpoint came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CheckpointSource {
    File(PathBuf),
    /// Random heads from a seed (the embedded default): not a trained policy.
    Synthetic {
        config: String,
        seed: u64,
    },
    /// A trainer's weights in memory (`lmoe_model::train`), after `step` optimiser steps.
    Training {
        step: usize,
    },
}

impl std::fmt::Display for CheckpointSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::File(p) => write!(f, "{}", p.display()),
            Self::Synthetic { config, seed } => {
                write!(f, "SYNTHETIC {config} policy heads (seeded random, seed {seed})")
            }
            Self::Training { step } => write!(f, "trainer weights after {step} steps (not saved)"),
        }
    }
}

/// A loaded, validated policy: configuration, heads on the device and the DDIM schedule.
#[derive(Debug, Clone)]
pub struct Policy {
    pub config: PolicyConfig,
    pub heads: PolicyHeads,
    pub ddim: Ddim,
    pub source: CheckpointSource,
    /// `lmoe.name` metadata, when present.
    pub name: Option<String>,
    /// `lmoe.backbone` metadata (the backbone the heads were trained or made for), when
    /// present.
    pub trained_on: Option<String>,
    /// xxh3-64 over tensor names, shapes and values in spec order (not the file bytes,
    /// whose metadata order is not deterministic).
    pub content_hash: u64,
    /// The arithmetic of the heads' linear layers ([`Self::set_heads_precision`]; f32 as
    /// loaded).
    heads_precision: Precision,
}

/// Check the `backbone` block of a policy config against the resident backbone.
pub fn check_backbone(cfg: &PolicyConfig, resident: &BackboneBlock) -> Result<()> {
    let b = &cfg.backbone;
    for (field, ours, theirs) in [
        ("vision_hidden", b.vision_hidden, resident.vision_hidden),
        ("text_hidden", b.text_hidden, resident.text_hidden),
        ("image_size", b.image_size, resident.image_size),
        ("patch_size", b.patch_size, resident.patch_size),
    ] {
        if ours != theirs {
            return Err(ModelError::config(
                format!("backbone.{field}"),
                format!("checkpoint says {ours}, the resident backbone has {theirs}"),
            ));
        }
    }
    Ok(())
}

/// Read and validate the metadata of a checkpoint file: format and config.
pub fn read_config(wf: &WeightFile) -> Result<(PolicyConfig, HashMap<String, String>)> {
    let meta = wf.metadata()?;
    match meta.get("lmoe.format").map(String::as_str) {
        Some(FORMAT) => {}
        other => {
            return Err(ModelError::Metadata {
                key: "lmoe.format".into(),
                reason: format!("expected \"{FORMAT}\", got {other:?}"),
            })
        }
    }
    let text = meta
        .get("lmoe.config")
        .ok_or_else(|| ModelError::Metadata { key: "lmoe.config".into(), reason: "missing".into() })?;
    let v: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| ModelError::Metadata { key: "lmoe.config".into(), reason: format!("not JSON ({e})") })?;
    Ok((PolicyConfig::from_value(&v)?, meta))
}

impl Policy {
    /// Load a checkpoint file for the resident backbone described by `resident` and
    /// `max_text_tokens`. `target`: a device (kernel mode) or a [`Target`].
    pub fn load(
        path: &Path,
        resident: &BackboneBlock,
        max_text_tokens: usize,
        target: impl Into<Target>,
    ) -> Result<Self> {
        Self::load_opened(WeightFile::open(path)?, path, resident, max_text_tokens, target)
    }

    /// [`load`](Self::load) from a file already opened (and checked to be a regular file).
    pub fn load_opened(
        wf: WeightFile,
        path: &Path,
        resident: &BackboneBlock,
        max_text_tokens: usize,
        target: impl Into<Target>,
    ) -> Result<Self> {
        let (config, meta) = read_config(&wf)?;
        check_backbone(&config, resident)?;
        let source = CheckpointSource::File(path.to_path_buf());
        let vb = Weights::from_file(wf, target);
        let mut p = Self::build(config, vb, source, meta.get("lmoe.name").cloned(), max_text_tokens)?;
        p.trained_on = meta.get("lmoe.backbone").cloned();
        Ok(p)
    }

    /// The seeded synthetic heads for `config` (the embedded default model).
    pub fn synthetic(
        config: PolicyConfig,
        label: &str,
        seed: u64,
        max_text_tokens: usize,
        target: impl Into<Target>,
    ) -> Result<Self> {
        let tensors = synthetic_tensors(&config, seed)?.0;
        let source = CheckpointSource::Synthetic { config: label.into(), seed };
        Self::build(config, Weights::from_host(tensors, target), source, None, max_text_tokens)
    }

    /// Heads from tensors in memory (a trainer's snapshot), labelled by `source`.
    pub fn from_tensors(
        config: PolicyConfig,
        tensors: HostTensors,
        source: CheckpointSource,
        max_text_tokens: usize,
        target: impl Into<Target>,
    ) -> Result<Self> {
        Self::build(config, Weights::from_host(tensors, target), source, None, max_text_tokens)
    }

    fn build(
        config: PolicyConfig,
        vb: Weights,
        source: CheckpointSource,
        name: Option<String>,
        max_text_tokens: usize,
    ) -> Result<Self> {
        let heads = PolicyHeads::new(&vb, &config, max_text_tokens)?;
        let loaded = vb.finish(|_| false)?;
        let df = &config.diffusion;
        let ddim = Ddim::new(df.train_timesteps, df.inference_steps, df.clip_sample as f32);
        Ok(Self {
            config,
            heads,
            ddim,
            source,
            name,
            trained_on: None,
            content_hash: loaded.content_hash,
            heads_precision: Precision::F32,
        })
    }

    /// The arithmetic of the heads' linear layers.
    pub fn heads_precision(&self) -> Precision {
        self.heads_precision
    }

    /// Run the heads' linear layers (LCVR, the denoiser's blocks, gate, experts) at `p` from
    /// now on, on this CPU's best kernel for it (the backbone's kernels,
    /// [`Backbone::set_precision`](crate::Backbone::set_precision)); the denoiser's two
    /// embeddings of raw signals (noisy actions; `[z_LCVR, proprio]`), norms, attention, the
    /// DDIM arithmetic and the MDN selection stay f32. Needs heads on the CPU in the
    /// serving mode; f32 heads are docs/model.md's, a reduced mode is opt-in and its
    /// chunks say so.
    pub fn set_heads_precision(&mut self, p: Precision) -> Result<()> {
        if p == self.heads_precision {
            return Ok(());
        }
        let device = self.heads.device();
        p.check_switch("heads", self.heads_precision, &device, self.heads.mode())?;
        self.heads.use_precision(p)?;
        self.heads_precision = p;
        Ok(())
    }

    /// The content hash of the backbone the heads were trained on, when their metadata
    /// names one (`... (content xxh3 <16 hex digits>)`, as `lmoe train` writes it).
    pub fn trained_backbone_hash(&self) -> Option<u64> {
        let s = self.trained_on.as_deref()?;
        let hex = s.split("content xxh3 ").nth(1)?.get(..16)?;
        u64::from_str_radix(hex, 16).ok()
    }
}

/// Synthetic heads for `config` (the reference's init scheme) and their spec, in file order.
pub fn synthetic_tensors(config: &PolicyConfig, seed: u64) -> Result<(HostTensors, Vec<(TensorSpec, Role)>)> {
    let spec = policy_spec(config)?;
    let mut t = synthetic::generate(&spec, seed, Scheme::Policy);
    let mut rng = synthetic::tensor_rng(seed, spec.len());
    let buffers = spec.iter().filter(|(_, r)| *r == Role::Buffer);
    for ((s, _), data) in buffers.zip(Normalizer::synthetic_buffers(config, &mut rng)) {
        t.tensors.insert(s.name.clone(), (s.shape.clone(), data));
    }
    Ok((t, spec))
}

/// Write a synthetic policy checkpoint file; returns its trainable parameter count.
pub fn write_synthetic(config: &PolicyConfig, seed: u64, out: &Path, backbone: &str) -> Result<usize> {
    let (t, spec) = synthetic_tensors(config, seed)?;
    let n = crate::policy::trainable_in(&spec);
    let meta = HashMap::from([
        ("lmoe.format".to_string(), FORMAT.to_string()),
        ("lmoe.config".to_string(), config.to_json()),
        ("lmoe.name".to_string(), format!("SYNTHETIC random-init seed {seed}")),
        ("lmoe.backbone".to_string(), backbone.to_string()),
    ]);
    write_safetensors(out, &t.ordered(spec.iter().map(|(s, _)| s)), &[], meta)?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trained_backbone_hash_is_read_from_the_metadata() {
        let mut p = Policy::synthetic(PolicyConfig::tiny(), "tiny", 1, 77, &candle_core::Device::Cpu).expect("heads");
        assert_eq!(p.trained_backbone_hash(), None);
        p.trained_on = Some("SYNTHETIC sim backbone (seeded) (content xxh3 dd83aaba0d3e7ffc)".into());
        assert_eq!(p.trained_backbone_hash(), Some(0xdd83_aaba_0d3e_7ffc));
        p.trained_on = Some("openai/clip-vit-base-patch16".into());
        assert_eq!(p.trained_backbone_hash(), None);
    }
}
