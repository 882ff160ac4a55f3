//! The policy configuration (docs/model.md section 9): parsed from JSON, validated field by
//! field so that an error names the first offending field, in the reference's order.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{ModelError, Result};

/// Number of camera views: the whole frame and a 3 x 3 grid (docs/model.md section 2).
pub const N_VIEWS: usize = 10;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneBlock {
    pub vision_hidden: usize,
    pub text_hidden: usize,
    pub image_size: usize,
    pub patch_size: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LcvrConfig {
    pub d_model: usize,
    pub fusion_heads: usize,
    pub fusion_ffn: usize,
    pub layers: usize,
    pub q_heads: usize,
    pub kv_heads: usize,
    pub ffn_hidden: usize,
    pub rope_theta: f64,
    pub rms_eps: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenoiserConfig {
    pub d_model: usize,
    pub heads: usize,
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    pub obs_steps: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MoeConfig {
    pub experts: usize,
    pub components: usize,
    pub expert_hidden: usize,
    /// Floor added to every component's sigma (`exp(log_sigma) + sigma_min`, docs/model.md
    /// section 6) in the training NLL. Inference never reads it: a step takes the most
    /// likely component's mean, which sigma does not change, so here it is only validated.
    pub sigma_min: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionConfig {
    pub train_timesteps: usize,
    pub inference_steps: usize,
    pub clip_sample: f64,
}

/// The whole policy configuration, exactly the JSON of docs/model.md section 9.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub action_dim: usize,
    pub proprio_dim: usize,
    pub horizon: usize,
    pub n_action_steps: usize,
    pub backbone: BackboneBlock,
    pub lcvr: LcvrConfig,
    pub denoiser: DenoiserConfig,
    pub moe: MoeConfig,
    pub diffusion: DiffusionConfig,
}

const DEFAULT_JSON: &str = r#"{"action_dim": 7, "proprio_dim": 7, "horizon": 16, "n_action_steps": 8,
 "backbone": {"vision_hidden": 768, "text_hidden": 512, "image_size": 224, "patch_size": 16},
 "lcvr": {"d_model": 512, "fusion_heads": 8, "fusion_ffn": 2048, "layers": 4,
          "q_heads": 8, "kv_heads": 2, "ffn_hidden": 1536, "rope_theta": 10000.0, "rms_eps": 1e-6},
 "denoiser": {"d_model": 512, "heads": 8, "encoder_layers": 2, "decoder_layers": 8, "obs_steps": 1},
 "moe": {"experts": 4, "components": 5, "expert_hidden": 1008, "sigma_min": 0.0001},
 "diffusion": {"train_timesteps": 100, "inference_steps": 10, "clip_sample": 1.0}}"#;

/// The simulated benchmark's heads (`lmoe sim`, docs/training.md): a gripper's (x, y, grip) as
/// proprio and action, on the `sim` backbone (the tiny widths on 112-pixel views), heads
/// between tiny and default. `sigma_min` is 0.1, not the default's 1e-4: at 1e-4 the mixture
/// NLL is ruled by the high-noise timesteps, where `eps` is read off the noisy chunk and sigma
/// shrinks towards the floor, and the heads never learn to look (docs/training.md, "Why the first
/// sim policies ignored vision"). Inference reads only the means, so the floor changes what
/// training weighs, not what a step computes.
const SIM_JSON: &str = r#"{"action_dim": 3, "proprio_dim": 3, "horizon": 16, "n_action_steps": 8,
 "backbone": {"vision_hidden": 32, "text_hidden": 32, "image_size": 112, "patch_size": 16},
 "lcvr": {"d_model": 128, "fusion_heads": 4, "fusion_ffn": 256, "layers": 2,
          "q_heads": 4, "kv_heads": 2, "ffn_hidden": 256, "rope_theta": 10000.0, "rms_eps": 1e-6},
 "denoiser": {"d_model": 128, "heads": 4, "encoder_layers": 1, "decoder_layers": 4, "obs_steps": 1},
 "moe": {"experts": 4, "components": 3, "expert_hidden": 128, "sigma_min": 0.1},
 "diffusion": {"train_timesteps": 100, "inference_steps": 10, "clip_sample": 1.0}}"#;

const TINY_JSON: &str = r#"{"action_dim": 7, "proprio_dim": 7, "horizon": 8, "n_action_steps": 4,
 "backbone": {"vision_hidden": 32, "text_hidden": 32, "image_size": 224, "patch_size": 16},
 "lcvr": {"d_model": 32, "fusion_heads": 4, "fusion_ffn": 64, "layers": 2,
          "q_heads": 4, "kv_heads": 2, "ffn_hidden": 48, "rope_theta": 10000.0, "rms_eps": 1e-6},
 "denoiser": {"d_model": 32, "heads": 4, "encoder_layers": 1, "decoder_layers": 2, "obs_steps": 1},
 "moe": {"experts": 3, "components": 2, "expert_hidden": 24, "sigma_min": 0.0001},
 "diffusion": {"train_timesteps": 100, "inference_steps": 10, "clip_sample": 1.0}}"#;

/// A value of `got`'s field `path` must be of the same kind as the default's: a positive
/// integer where the default has an integer, a positive finite float where it has a float.
fn check_scalar(default: &Value, got: &Value, path: &str) -> Result<()> {
    let (ok, what) = if default.is_f64() {
        (got.as_f64().is_some_and(|x| x.is_finite() && x > 0.0), "float")
    } else {
        (got.as_u64().is_some_and(|x| x > 0) && !got.is_f64(), "int")
    };
    if ok {
        Ok(())
    } else {
        Err(ModelError::config(path, format!("expected a positive {what}, got {got}")))
    }
}

fn as_object<'a>(v: &'a Value, path: &str) -> Result<&'a serde_json::Map<String, Value>> {
    v.as_object()
        .ok_or_else(|| ModelError::config(if path.is_empty() { "<root>" } else { path }, "expected a JSON object"))
}

/// Check `got` against the shape of `default` (the default configuration, whose field
/// order is the reference's): every field present and of the default's kind, in that
/// order, then no unknown field.
fn check_like(default: &Value, got: &Value, path: &str) -> Result<()> {
    let Some(fields) = default.as_object() else { return check_scalar(default, got, path) };
    let obj = as_object(got, path)?;
    let join = |k: &str| if path.is_empty() { k.to_string() } else { format!("{path}.{k}") };
    for (key, d) in fields {
        let g = obj.get(key).ok_or_else(|| ModelError::config(join(key), "missing"))?;
        check_like(d, g, &join(key))?;
    }
    match obj.keys().find(|k| !fields.contains_key(*k)) {
        Some(extra) => Err(ModelError::config(join(extra), "unknown field")),
        None => Ok(()),
    }
}

impl PolicyConfig {
    /// docs/model.md's default configuration (58,471,980 trainable parameters).
    pub fn default_config() -> Self {
        Self::from_json_str(DEFAULT_JSON).expect("the built-in default config is valid")
    }

    /// The tiny configuration used by tests and the reference's fixtures.
    pub fn tiny() -> Self {
        Self::from_json_str(TINY_JSON).expect("the built-in tiny config is valid")
    }

    /// The simulated benchmark's configuration (see `SIM_JSON`).
    pub fn sim() -> Self {
        Self::from_json_str(SIM_JSON).expect("the built-in sim config is valid")
    }

    /// Parse and validate; the error names the first offending field.
    pub fn from_json_str(text: &str) -> Result<Self> {
        let v: Value =
            serde_json::from_str(text).map_err(|e| ModelError::config("<root>", format!("not JSON: {e}")))?;
        Self::from_value(&v)
    }

    /// Validate a JSON value and convert it.
    pub fn from_value(v: &Value) -> Result<Self> {
        let default: Value = serde_json::from_str(DEFAULT_JSON).expect("the built-in default config is JSON");
        check_like(&default, v, "")?;
        let cfg: Self = serde_json::from_value(v.clone()).map_err(|e| ModelError::config("<root>", e.to_string()))?;
        cfg.check_rules()?;
        Ok(cfg)
    }

    fn check_rules(&self) -> Result<()> {
        let (b, lc, dn, df) = (&self.backbone, &self.lcvr, &self.denoiser, &self.diffusion);
        let rules: [(&str, bool, &str); 10] = [
            ("backbone.patch_size", b.image_size % b.patch_size == 0, "must divide backbone.image_size"),
            ("lcvr.fusion_heads", lc.d_model % lc.fusion_heads == 0, "must divide lcvr.d_model"),
            ("lcvr.q_heads", lc.d_model % lc.q_heads == 0, "must divide lcvr.d_model"),
            ("lcvr.q_heads", (lc.d_model / lc.q_heads) % 2 == 0, "head_dim d_model/q_heads must be even (RoPE)"),
            ("lcvr.kv_heads", lc.q_heads % lc.kv_heads == 0, "must divide lcvr.q_heads"),
            ("denoiser.heads", dn.d_model % dn.heads == 0, "must divide denoiser.d_model"),
            ("denoiser.d_model", dn.d_model % 2 == 0 && dn.d_model >= 4, "must be even and >= 4 (time embedding)"),
            ("denoiser.obs_steps", dn.obs_steps == 1, "only 1 is defined by docs/model.md"),
            ("n_action_steps", self.n_action_steps <= self.horizon, "must be <= horizon"),
            ("diffusion.inference_steps", df.inference_steps <= df.train_timesteps, "must be <= train_timesteps"),
        ];
        match rules.iter().find(|(_, ok, _)| !ok) {
            Some((field, _, why)) => Err(ModelError::config(*field, *why)),
            None => Ok(()),
        }
    }

    /// Canonical JSON, as written into checkpoint metadata.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serialises")
    }

    /// Tokens per CLIP view: patches plus the class token (197 for 224 / 16).
    pub fn tokens_per_view(&self) -> usize {
        let g = self.backbone.image_size / self.backbone.patch_size;
        g * g + 1
    }

    /// Width of the MDN expert output per token: `M * (1 + 2 * Da)`.
    pub fn expert_out(&self) -> usize {
        self.moe.components * (1 + 2 * self.action_dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refused(edit: impl FnOnce(&mut Value), field: &str) {
        let mut v: Value = serde_json::from_str(DEFAULT_JSON).unwrap();
        edit(&mut v);
        match PolicyConfig::from_value(&v) {
            Err(ModelError::Config { field: f, .. }) => assert_eq!(f, field),
            other => panic!("expected a config error on {field}, got {other:?}"),
        }
    }

    #[test]
    fn builtins_are_valid_and_round_trip() {
        let d = PolicyConfig::default_config();
        assert_eq!(PolicyConfig::from_json_str(&d.to_json()).unwrap(), d);
        assert_eq!(d.tokens_per_view(), 197);
        assert_eq!(PolicyConfig::tiny().horizon, 8);
    }

    #[test]
    fn each_defect_names_its_field() {
        refused(|v| drop(v["moe"].as_object_mut().unwrap().remove("experts")), "moe.experts");
        refused(|v| v["lcvr"]["extra"] = 1.into(), "lcvr.extra");
        refused(|v| v["extra"] = 1.into(), "extra");
        refused(|v| v["horizon"] = 0.into(), "horizon");
        refused(|v| v["horizon"] = 16.5.into(), "horizon");
        refused(|v| v["lcvr"]["layers"] = 0.into(), "lcvr.layers");
        refused(|v| v["lcvr"]["rope_theta"] = (-1.0).into(), "lcvr.rope_theta");
        refused(|v| v["denoiser"]["obs_steps"] = 2.into(), "denoiser.obs_steps");
        refused(|v| v["lcvr"]["kv_heads"] = 3.into(), "lcvr.kv_heads");
        refused(|v| v["n_action_steps"] = 17.into(), "n_action_steps");
        refused(|v| v["diffusion"]["inference_steps"] = 101.into(), "diffusion.inference_steps");
        refused(|v| v["backbone"] = 3.into(), "backbone");
    }
}
