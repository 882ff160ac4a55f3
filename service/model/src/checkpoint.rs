//! Policy checkpoints (MODEL.md section 9): one safetensors file of the policy heads with
//! `lmoe.format` and `lmoe.config` metadata. Loading refuses a wrong format, an invalid
//! config, a backbone mismatch and missing, extra, mis-shaped or non-finite tensors, naming
//! the first offending field or tensor.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::Device;
use candle_nn::VarBuilder;

use crate::config::{BackboneBlock, PolicyConfig};
use crate::ddim::Ddim;
use crate::error::{ModelError, Result};
use crate::policy::{policy_spec, PolicyHeads};
use crate::weights::{HostTensors, WeightFile};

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
}

impl std::fmt::Display for CheckpointSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::File(p) => write!(f, "{}", p.display()),
            Self::Synthetic { config, seed } => {
                write!(f, "SYNTHETIC {config} policy heads (seeded random, seed {seed})")
            }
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
    /// xxh3-64 over tensor names, shapes and values in spec order (not the file bytes,
    /// whose metadata order is not deterministic).
    pub content_hash: u64,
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
    /// `max_text_tokens`.
    pub fn load(path: &Path, resident: &BackboneBlock, max_text_tokens: usize, device: &Device) -> Result<Self> {
        Self::load_opened(&WeightFile::open(path)?, path, resident, max_text_tokens, device)
    }

    /// [`load`](Self::load) from a file already opened (and checked to be a regular file).
    pub fn load_opened(
        wf: &WeightFile,
        path: &Path,
        resident: &BackboneBlock,
        max_text_tokens: usize,
        device: &Device,
    ) -> Result<Self> {
        let (config, meta) = read_config(wf)?;
        check_backbone(&config, resident)?;
        let tensors = wf.load(&policy_spec(&config), |_| false)?;
        let source = CheckpointSource::File(path.to_path_buf());
        Self::from_tensors(config, tensors, source, meta.get("lmoe.name").cloned(), max_text_tokens, device)
    }

    /// The seeded synthetic heads for `config` (the embedded default model).
    pub fn synthetic(
        config: PolicyConfig,
        label: &str,
        seed: u64,
        max_text_tokens: usize,
        device: &Device,
    ) -> Result<Self> {
        let tensors = crate::generate::policy_tensors(&config, seed);
        let source = CheckpointSource::Synthetic { config: label.into(), seed };
        Self::from_tensors(config, tensors, source, None, max_text_tokens, device)
    }

    /// Build from tensors already checked against the spec of `config`.
    pub fn from_tensors(
        config: PolicyConfig,
        tensors: HostTensors,
        source: CheckpointSource,
        name: Option<String>,
        max_text_tokens: usize,
        device: &Device,
    ) -> Result<Self> {
        let spec = policy_spec(&config);
        let mut h = xxhash_rust::xxh3::Xxh3::new();
        for s in &spec {
            let (shape, data) = tensors.tensors.get(&s.name).ok_or_else(|| ModelError::tensor(&s.name, "missing"))?;
            h.update(s.name.as_bytes());
            for d in shape {
                h.update(&(*d as u64).to_le_bytes());
            }
            for v in data {
                h.update(&v.to_le_bytes());
            }
        }
        let vec =
            |n: &str| tensors.tensors.get(n).map(|(_, d)| d.clone()).ok_or_else(|| ModelError::tensor(n, "missing"));
        let normalizer = crate::policy::Normalizer {
            proprio_min: vec("normalizer.proprio_min")?,
            proprio_max: vec("normalizer.proprio_max")?,
            action_min: vec("normalizer.action_min")?,
            action_max: vec("normalizer.action_max")?,
        };
        for (kind, lo, hi) in [
            ("proprio", &normalizer.proprio_min, &normalizer.proprio_max),
            ("action", &normalizer.action_min, &normalizer.action_max),
        ] {
            if let Some(i) = lo.iter().zip(hi.iter()).position(|(a, b)| a > b) {
                return Err(ModelError::tensor(
                    format!("normalizer.{kind}_min"),
                    format!("min {} > max {} in dimension {i}", lo[i], hi[i]),
                ));
            }
        }
        let map = tensors.into_device(device)?;
        let vb = VarBuilder::from_tensors(map, candle_core::DType::F32, device);
        let heads = PolicyHeads::load(&vb, &config, max_text_tokens, normalizer)?;
        let df = &config.diffusion;
        let ddim = Ddim::new(df.train_timesteps, df.inference_steps, df.clip_sample as f32);
        Ok(Self { config, heads, ddim, source, name, content_hash: h.digest() })
    }
}
