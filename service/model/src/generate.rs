//! Seeded synthetic weights: the embedded default model and the `make-backbone` /
//! `make-checkpoint` generators. Deterministic for a seed (one generator per tensor,
//! seeded from the model seed and the tensor's index), so tensors are made in parallel.

use std::collections::HashMap;
use std::path::Path;

use rayon::prelude::*;

use crate::backbone::CLIP_TOKENIZER_JSON;
use crate::clip::ClipConfig;
use crate::config::PolicyConfig;
use crate::error::{ModelError, Result};
use crate::policy::policy_spec;
use crate::rng::SeededRng;
use crate::weights::{write_safetensors, HostTensors, TensorSpec};

fn tensor_rng(seed: u64, index: usize) -> SeededRng {
    SeededRng::new(seed.wrapping_mul(0x1000_0000_01B3).wrapping_add(index as u64))
}

fn is_norm_weight(name: &str) -> bool {
    let Some(stem) = name.strip_suffix(".weight") else { return false };
    let last = stem.rsplit('.').next().unwrap_or(stem);
    last.contains("norm") || last == "ln_f" || last.contains("layrnorm")
}

fn generate(
    spec: &[TensorSpec],
    seed: u64,
    init: impl Fn(&str, &mut SeededRng, usize) -> Vec<f32> + Sync,
) -> HostTensors {
    let tensors: HashMap<String, (Vec<usize>, Vec<f32>)> = spec
        .par_iter()
        .enumerate()
        .map(|(i, s)| {
            let mut rng = tensor_rng(seed, i);
            (s.name.clone(), (s.shape.clone(), init(&s.name, &mut rng, s.numel())))
        })
        .collect();
    HostTensors { tensors }
}

/// Synthetic CLIP weights: matrices and embeddings N(0, 0.02^2), biases N(0, 0.02^2),
/// norm weights 1 + N(0, 0.02^2), `logit_scale` = 2.6592 (CLIP's initial value).
pub fn backbone_tensors(config: &ClipConfig, seed: u64) -> HostTensors {
    generate(&config.spec(), seed, |name, rng, n| {
        if name == "logit_scale" {
            vec![2.6592]
        } else if is_norm_weight(name) {
            (0..n).map(|_| 1.0 + 0.02 * rng.normal()).collect()
        } else {
            (0..n).map(|_| 0.02 * rng.normal()).collect()
        }
    })
}

/// Synthetic policy heads, the reference's init scheme: weights N(0, 0.02^2) plus a
/// N(0, 0.02^2) perturbation, biases N(0, 0.02^2), norm weights 1 + N(0, 0.02^2), and
/// normaliser ranges `min = 0.5 n - 0.5`, `max = min + 0.25 + 1.5 u`.
pub fn policy_tensors(config: &PolicyConfig, seed: u64) -> HostTensors {
    let spec = policy_spec(config);
    let mut t = generate(&spec, seed, |name, rng, n| {
        if name.starts_with("normalizer.") {
            Vec::new() // filled below, as pairs
        } else if is_norm_weight(name) {
            (0..n).map(|_| 1.0 + 0.02 * rng.normal()).collect()
        } else if name.ends_with("bias") {
            (0..n).map(|_| 0.02 * rng.normal()).collect()
        } else {
            (0..n).map(|_| 0.02 * rng.normal() + 0.02 * rng.normal()).collect()
        }
    });
    let mut rng = tensor_rng(seed, spec.len());
    for (kind, n) in [("proprio", config.proprio_dim), ("action", config.action_dim)] {
        let lo: Vec<f32> = (0..n).map(|_| 0.5 * rng.normal() - 0.5).collect();
        let hi: Vec<f32> = lo.iter().map(|&l| l + 0.25 + 1.5 * rng.uniform() as f32).collect();
        t.tensors.insert(format!("normalizer.{kind}_min"), (vec![n], lo));
        t.tensors.insert(format!("normalizer.{kind}_max"), (vec![n], hi));
    }
    t
}

fn ordered(spec: &[TensorSpec], mut t: HostTensors) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    spec.iter().filter_map(|s| t.tensors.remove(&s.name).map(|(shape, data)| (s.name.clone(), shape, data))).collect()
}

/// Write a synthetic backbone directory in the Hugging Face layout: `model.safetensors`
/// (with the two int64 `position_ids`), `config.json` and the real CLIP `tokenizer.json`.
pub fn write_backbone_dir(config: &ClipConfig, size: &str, seed: u64, out: &Path) -> Result<usize> {
    std::fs::create_dir_all(out).map_err(|e| ModelError::file(out, e))?;
    let spec = config.spec();
    let tensors = ordered(&spec, backbone_tensors(config, seed));
    let n_params: usize = tensors.iter().map(|(_, _, d)| d.len()).sum();
    let n_vis = config.tokens_per_view();
    let n_txt = config.text_config.max_position_embeddings;
    let ids = vec![
        ("text_model.embeddings.position_ids".to_string(), vec![1, n_txt], (0..n_txt as i64).collect()),
        ("vision_model.embeddings.position_ids".to_string(), vec![1, n_vis], (0..n_vis as i64).collect()),
    ];
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    write_safetensors(&out.join("model.safetensors"), &tensors, &ids, meta)?;
    let label = format!("SYNTHETIC: seeded random CLIP weights ({size}, seed {seed}) written by lmoe make-backbone; not a trained model");
    let json = serde_json::json!({
        "architectures": ["CLIPModel"],
        "model_type": "clip",
        "lmoe_synthetic": label,
        "projection_dim": config.projection_dim,
        "logit_scale_init_value": 2.6592,
        "text_config": config.text_config,
        "vision_config": config.vision_config,
    });
    let cfg_path = out.join("config.json");
    std::fs::write(&cfg_path, serde_json::to_string_pretty(&json).expect("json"))
        .map_err(|e| ModelError::file(&cfg_path, e))?;
    let tok = out.join("tokenizer.json");
    std::fs::write(&tok, CLIP_TOKENIZER_JSON).map_err(|e| ModelError::file(&tok, e))?;
    Ok(n_params)
}

/// Write a synthetic policy checkpoint file.
pub fn write_checkpoint(config: &PolicyConfig, seed: u64, out: &Path, backbone: &str) -> Result<usize> {
    let spec = policy_spec(config);
    let tensors = ordered(&spec, policy_tensors(config, seed));
    let n: usize = tensors.iter().filter(|(n, _, _)| !n.starts_with("normalizer.")).map(|(_, _, d)| d.len()).sum();
    let meta = HashMap::from([
        ("lmoe.format".to_string(), crate::checkpoint::FORMAT.to_string()),
        ("lmoe.config".to_string(), config.to_json()),
        ("lmoe.name".to_string(), format!("SYNTHETIC random-init seed {seed}")),
        ("lmoe.backbone".to_string(), backbone.to_string()),
    ]);
    write_safetensors(out, &tensors, &[], meta)?;
    Ok(n)
}
