//! The frozen CLIP backbone in the Hugging Face `openai/clip-vit-base-patch16` layout
//! (MODEL.md section 3): vision `last_hidden_state` (before `post_layernorm`) and text
//! `last_hidden_state` (after `final_layer_norm`, causal).
//!
//! Written out here instead of using candle-transformers' CLIP, which silently
//! random-initialises missing weights and returns only pooled vision output.

use candle_core::{Tensor, D};
use candle_nn::VarBuilder;
use serde::Deserialize;

use crate::cpu::{self, with_cpu_f32, Act};
use crate::error::{CandleContext, ModelError, Result};
use crate::layers::{attend, causal_mask, merge_heads, split_heads, LayerNorm, Linear};
use crate::weights::TensorSpec;

fn d_text_vocab() -> usize {
    49408
}
fn d_text_hidden() -> usize {
    512
}
fn d_text_inter() -> usize {
    2048
}
fn d_layers() -> usize {
    12
}
fn d_text_heads() -> usize {
    8
}
fn d_max_pos() -> usize {
    77
}
fn d_act() -> String {
    "quick_gelu".into()
}
fn d_eps() -> f64 {
    1e-5
}
fn d_vis_hidden() -> usize {
    768
}
fn d_vis_inter() -> usize {
    3072
}
fn d_vis_heads() -> usize {
    12
}
fn d_image() -> usize {
    224
}
fn d_patch() -> usize {
    32
}
fn d_channels() -> usize {
    3
}
fn d_proj() -> usize {
    512
}

/// `text_config` of a Hugging Face CLIP `config.json` (absent fields take HF's defaults).
#[derive(Debug, Clone, PartialEq, serde::Serialize, Deserialize)]
pub struct ClipTextConfig {
    #[serde(default = "d_text_vocab")]
    pub vocab_size: usize,
    #[serde(default = "d_text_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_text_inter")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_text_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "d_max_pos")]
    pub max_position_embeddings: usize,
    #[serde(default = "d_act")]
    pub hidden_act: String,
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
}

/// `vision_config` of a Hugging Face CLIP `config.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, Deserialize)]
pub struct ClipVisionConfig {
    #[serde(default = "d_vis_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_vis_inter")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_vis_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "d_image")]
    pub image_size: usize,
    #[serde(default = "d_patch")]
    pub patch_size: usize,
    #[serde(default = "d_channels")]
    pub num_channels: usize,
    #[serde(default = "d_act")]
    pub hidden_act: String,
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
}

/// A Hugging Face `CLIPModel` `config.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, Deserialize)]
pub struct ClipConfig {
    pub text_config: ClipTextConfig,
    pub vision_config: ClipVisionConfig,
    #[serde(default = "d_proj")]
    pub projection_dim: usize,
}

impl ClipConfig {
    /// The `openai/clip-vit-base-patch16` configuration.
    pub fn vit_b16() -> Self {
        Self {
            text_config: ClipTextConfig {
                vocab_size: 49408,
                hidden_size: 512,
                intermediate_size: 2048,
                num_hidden_layers: 12,
                num_attention_heads: 8,
                max_position_embeddings: 77,
                hidden_act: "quick_gelu".into(),
                layer_norm_eps: 1e-5,
            },
            vision_config: ClipVisionConfig {
                hidden_size: 768,
                intermediate_size: 3072,
                num_hidden_layers: 12,
                num_attention_heads: 12,
                image_size: 224,
                patch_size: 16,
                num_channels: 3,
                hidden_act: "quick_gelu".into(),
                layer_norm_eps: 1e-5,
            },
            projection_dim: 512,
        }
    }

    /// The reference's `tiny` backbone (2 layers, width 32).
    pub fn tiny() -> Self {
        let mut c = Self::vit_b16();
        c.text_config.hidden_size = 32;
        c.text_config.intermediate_size = 64;
        c.text_config.num_hidden_layers = 2;
        c.text_config.num_attention_heads = 2;
        c.vision_config.hidden_size = 32;
        c.vision_config.intermediate_size = 64;
        c.vision_config.num_hidden_layers = 2;
        c.vision_config.num_attention_heads = 2;
        c.projection_dim = 16;
        c
    }

    pub fn from_json_str(text: &str) -> Result<Self> {
        let c: Self = serde_json::from_str(text)
            .map_err(|e| ModelError::config("backbone config.json", format!("not a CLIP config: {e}")))?;
        c.validate()?;
        Ok(c)
    }

    fn validate(&self) -> Result<()> {
        let (t, v) = (&self.text_config, &self.vision_config);
        let checks = [
            ("text_config.hidden_act", t.hidden_act == "quick_gelu", "only quick_gelu is implemented"),
            ("vision_config.hidden_act", v.hidden_act == "quick_gelu", "only quick_gelu is implemented"),
            ("vision_config.num_channels", v.num_channels == 3, "must be 3 (RGB)"),
            (
                "text_config.num_attention_heads",
                t.num_attention_heads > 0 && t.hidden_size % t.num_attention_heads == 0,
                "must divide hidden_size",
            ),
            (
                "vision_config.num_attention_heads",
                v.num_attention_heads > 0 && v.hidden_size % v.num_attention_heads == 0,
                "must divide hidden_size",
            ),
            (
                "vision_config.patch_size",
                v.patch_size > 0 && v.image_size % v.patch_size == 0,
                "must divide image_size",
            ),
            ("text_config.max_position_embeddings", t.max_position_embeddings >= 2, "must hold start and end tokens"),
            ("text_config.vocab_size", t.vocab_size >= 49408, "must hold CLIP's 49408 tokens"),
        ];
        match checks.iter().find(|(_, ok, _)| !ok) {
            Some((f, _, why)) => Err(ModelError::config(format!("backbone {f}"), *why)),
            None => Ok(()),
        }
    }

    /// The policy config's `backbone` block this backbone satisfies.
    pub fn block(&self) -> crate::config::BackboneBlock {
        crate::config::BackboneBlock {
            vision_hidden: self.vision_config.hidden_size,
            text_hidden: self.text_config.hidden_size,
            image_size: self.vision_config.image_size,
            patch_size: self.vision_config.patch_size,
        }
    }

    pub fn tokens_per_view(&self) -> usize {
        let g = self.vision_config.image_size / self.vision_config.patch_size;
        g * g + 1
    }

    /// Every F32 tensor of the Hugging Face file (the two int64 `position_ids` excluded),
    /// in `CLIPModel.state_dict()` order.
    pub fn spec(&self) -> Vec<TensorSpec> {
        let (t, v, p) = (&self.text_config, &self.vision_config, self.projection_dim);
        let mut s = vec![
            TensorSpec::new("text_model.embeddings.token_embedding.weight", &[t.vocab_size, t.hidden_size]),
            TensorSpec::new(
                "text_model.embeddings.position_embedding.weight",
                &[t.max_position_embeddings, t.hidden_size],
            ),
        ];
        encoder_spec(&mut s, "text_model", t.num_hidden_layers, t.hidden_size, t.intermediate_size);
        s.push(TensorSpec::new("text_model.final_layer_norm.weight", &[t.hidden_size]));
        s.push(TensorSpec::new("text_model.final_layer_norm.bias", &[t.hidden_size]));
        let (h, ps) = (v.hidden_size, v.patch_size);
        s.push(TensorSpec::new("vision_model.embeddings.class_embedding", &[h]));
        s.push(TensorSpec::new("vision_model.embeddings.patch_embedding.weight", &[h, v.num_channels, ps, ps]));
        s.push(TensorSpec::new("vision_model.embeddings.position_embedding.weight", &[self.tokens_per_view(), h]));
        s.push(TensorSpec::new("vision_model.pre_layrnorm.weight", &[h]));
        s.push(TensorSpec::new("vision_model.pre_layrnorm.bias", &[h]));
        encoder_spec(&mut s, "vision_model", v.num_hidden_layers, h, v.intermediate_size);
        s.push(TensorSpec::new("vision_model.post_layernorm.weight", &[h]));
        s.push(TensorSpec::new("vision_model.post_layernorm.bias", &[h]));
        s.push(TensorSpec::new("visual_projection.weight", &[p, h]));
        s.push(TensorSpec::new("text_projection.weight", &[p, t.hidden_size]));
        s.push(TensorSpec::new("logit_scale", &[]));
        s
    }
}

fn encoder_spec(s: &mut Vec<TensorSpec>, tower: &str, layers: usize, h: usize, inter: usize) {
    for i in 0..layers {
        let p = format!("{tower}.encoder.layers.{i}");
        for n in ["k_proj", "v_proj", "q_proj", "out_proj"] {
            s.push(TensorSpec::new(format!("{p}.self_attn.{n}.weight"), &[h, h]));
            s.push(TensorSpec::new(format!("{p}.self_attn.{n}.bias"), &[h]));
        }
        s.push(TensorSpec::new(format!("{p}.layer_norm1.weight"), &[h]));
        s.push(TensorSpec::new(format!("{p}.layer_norm1.bias"), &[h]));
        s.push(TensorSpec::new(format!("{p}.mlp.fc1.weight"), &[inter, h]));
        s.push(TensorSpec::new(format!("{p}.mlp.fc1.bias"), &[inter]));
        s.push(TensorSpec::new(format!("{p}.mlp.fc2.weight"), &[h, inter]));
        s.push(TensorSpec::new(format!("{p}.mlp.fc2.bias"), &[h]));
        s.push(TensorSpec::new(format!("{p}.layer_norm2.weight"), &[h]));
        s.push(TensorSpec::new(format!("{p}.layer_norm2.bias"), &[h]));
    }
}

// ------------------------------------------------------------------------------------
// CLIP encoder
// ------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct ClipLayer {
    ln1: LayerNorm,
    qkv: Linear,
    out: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

impl ClipLayer {
    fn load(vb: &VarBuilder, p: &str, heads: usize, eps: f64) -> Result<Self> {
        let get = |n: &str| vb.get_unchecked(&format!("{p}.self_attn.{n}")).ctx("loading CLIP attention");
        // q, k and v read the same input: one matmul with the three weights stacked.
        let w =
            Tensor::cat(&[get("q_proj.weight")?, get("k_proj.weight")?, get("v_proj.weight")?], 0).ctx("fusing qkv")?;
        let b = Tensor::cat(&[get("q_proj.bias")?, get("k_proj.bias")?, get("v_proj.bias")?], 0).ctx("fusing qkv")?;
        Ok(Self {
            ln1: LayerNorm::load(vb, &format!("{p}.layer_norm1"), eps)?,
            qkv: Linear::new(w, Some(b)),
            out: Linear::load(vb, &format!("{p}.self_attn.out_proj"), true)?,
            ln2: LayerNorm::load(vb, &format!("{p}.layer_norm2"), eps)?,
            fc1: Linear::load(vb, &format!("{p}.mlp.fc1"), true)?,
            fc2: Linear::load(vb, &format!("{p}.mlp.fc2"), true)?,
            heads,
        })
    }

    fn use_bf16(&mut self) -> Result<()> {
        for l in [&mut self.qkv, &mut self.out, &mut self.fc1, &mut self.fc2] {
            l.use_bf16()?;
        }
        Ok(())
    }

    /// One pre-LN block; `causal` masks future tokens (the text tower).
    fn forward(&self, x: &Tensor, causal: bool) -> candle_core::Result<Tensor> {
        let (b, s, d) = x.dims3()?;
        let qkv = self.qkv.forward(&self.ln1.forward(x)?)?;
        if let Some(a) = with_cpu_f32(&qkv, |buf| cpu::packed_self_attention(buf, b, s, d, self.heads, causal)) {
            let a = Tensor::from_vec(a, (b, s, d), qkv.device())?;
            let x = (x + self.out.forward(&a)?)?;
            let h = self.fc1.forward_act(&self.ln2.forward(&x)?, Act::QuickGelu)?;
            return x + self.fc2.forward(&h)?;
        }
        let q = split_heads(&qkv.narrow(D::Minus1, 0, d)?, self.heads)?;
        let k = split_heads(&qkv.narrow(D::Minus1, d, d)?, self.heads)?;
        let v = split_heads(&qkv.narrow(D::Minus1, 2 * d, d)?, self.heads)?;
        let scale = ((d / self.heads) as f64).powf(-0.5);
        let mask = if causal { Some(causal_mask(s, x.device())?) } else { None };
        let a = merge_heads(&attend(&q, &k, &v, scale, mask.as_ref())?, b)?;
        let x = (x + self.out.forward(&a)?)?;
        let h = self.fc1.forward_act(&self.ln2.forward(&x)?, Act::QuickGelu)?;
        x + self.fc2.forward(&h)?
    }
}

/// The vision tower: `(B, 3, S, S)` pixel values to `last_hidden_state` `(B, N, Hv)`.
#[derive(Debug, Clone)]
pub struct ClipVision {
    patch: Linear, // (Hv, 3 P P), no bias
    class: Tensor, // (1, 1, Hv)
    pos: Tensor,   // (N, Hv)
    pre_ln: LayerNorm,
    layers: Vec<ClipLayer>,
    patch_size: usize,
    hidden: usize,
}

impl ClipVision {
    pub fn load(vb: &VarBuilder, c: &ClipVisionConfig) -> Result<Self> {
        let g = |n: &str| vb.get_unchecked(&format!("vision_model.{n}")).ctx("loading CLIP vision");
        let h = c.hidden_size;
        let layers = (0..c.num_hidden_layers)
            .map(|i| {
                ClipLayer::load(
                    vb,
                    &format!("vision_model.encoder.layers.{i}"),
                    c.num_attention_heads,
                    c.layer_norm_eps,
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            patch: Linear::new(
                g("embeddings.patch_embedding.weight")?
                    .reshape((h, c.num_channels * c.patch_size * c.patch_size))
                    .ctx("patch weight")?,
                None,
            ),
            class: g("embeddings.class_embedding")?.reshape((1, 1, h)).ctx("class embedding")?,
            pos: g("embeddings.position_embedding.weight")?,
            pre_ln: LayerNorm::load(vb, "vision_model.pre_layrnorm", c.layer_norm_eps)?,
            layers,
            patch_size: c.patch_size,
            hidden: h,
        })
    }

    /// Run the patch embedding and every block's linear layers in bf16 on AMX.
    pub fn use_bf16(&mut self) -> Result<()> {
        self.patch.use_bf16()?;
        self.layers.iter_mut().try_for_each(ClipLayer::use_bf16)
    }

    pub fn forward(&self, pixel_values: &Tensor) -> candle_core::Result<Tensor> {
        let (b, c, s, _) = pixel_values.dims4()?;
        let (p, g) = (self.patch_size, s / self.patch_size);
        // The patch convolution (stride = kernel, no bias) as one matmul over unfolded patches.
        let patches = pixel_values
            .reshape((b, c, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * g * g, c * p * p))?;
        let emb = self.patch.forward(&patches)?.reshape((b, g * g, self.hidden))?;
        let cls = self.class.broadcast_as((b, 1, self.hidden))?;
        let x = Tensor::cat(&[&cls, &emb], 1)?.broadcast_add(&self.pos)?;
        let mut x = self.pre_ln.forward(&x)?;
        for l in &self.layers {
            x = l.forward(&x, false)?;
        }
        Ok(x)
    }
}

/// The text tower: token ids `(T)` to `last_hidden_state` `(T, Ht)` after the final norm.
#[derive(Debug, Clone)]
pub struct ClipText {
    tok: Tensor,
    pos: Tensor,
    layers: Vec<ClipLayer>,
    final_ln: LayerNorm,
    max_pos: usize,
}

impl ClipText {
    pub fn load(vb: &VarBuilder, c: &ClipTextConfig) -> Result<Self> {
        let g = |n: &str| vb.get_unchecked(&format!("text_model.{n}")).ctx("loading CLIP text");
        let layers = (0..c.num_hidden_layers)
            .map(|i| {
                ClipLayer::load(vb, &format!("text_model.encoder.layers.{i}"), c.num_attention_heads, c.layer_norm_eps)
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            tok: g("embeddings.token_embedding.weight")?,
            pos: g("embeddings.position_embedding.weight")?,
            layers,
            final_ln: LayerNorm::load(vb, "text_model.final_layer_norm", c.layer_norm_eps)?,
            max_pos: c.max_position_embeddings,
        })
    }

    pub fn max_tokens(&self) -> usize {
        self.max_pos
    }

    /// Run every block's linear layers in bf16 on AMX.
    pub fn use_bf16(&mut self) -> Result<()> {
        self.layers.iter_mut().try_for_each(ClipLayer::use_bf16)
    }

    pub fn forward(&self, ids: &[u32]) -> candle_core::Result<Tensor> {
        let t = ids.len();
        let dev = self.tok.device();
        let idx = Tensor::new(ids, dev)?;
        let x = (self.tok.index_select(&idx, 0)? + self.pos.narrow(0, 0, t)?)?.unsqueeze(0)?;
        let mut x = x;
        for l in &self.layers {
            x = l.forward(&x, true)?;
        }
        self.final_ln.forward(&x)?.squeeze(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vit_b16_has_the_frozen_parameter_count_of_model_md() {
        let spec = ClipConfig::vit_b16().spec();
        assert_eq!(crate::weights::count_params(&spec), 149_620_737);
        assert_eq!(spec.len(), 398, "400 tensors in the hub file, less the two position_ids");
    }

    #[test]
    fn hf_config_json_defaults_and_checks() {
        let c = ClipConfig::from_json_str(r#"{"text_config": {}, "vision_config": {"patch_size": 16}}"#).unwrap();
        assert_eq!(c, ClipConfig::vit_b16());
        let e = ClipConfig::from_json_str(r#"{"text_config": {"hidden_act": "gelu"}, "vision_config": {}}"#);
        assert!(matches!(e, Err(ModelError::Config { field, .. }) if field == "backbone text_config.hidden_act"));
    }
}
