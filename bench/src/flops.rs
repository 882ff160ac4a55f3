//! Matrix-product FLOP of the policy's stages, counted from the configurations (2 FLOP per
//! multiply-add; elementwise work, softmax and norms not counted), for the fraction of the
//! measured product peak each stage reaches.

use lmoe_model::clip::ClipConfig;
use lmoe_model::PolicyConfig;

fn f(a: usize, b: usize, k: usize) -> f64 {
    2.0 * a as f64 * b as f64 * k as f64
}

/// One transformer encoder layer of width `h`, MLP `i`, on `n` tokens (CLIP's).
fn clip_layer(n: usize, h: usize, i: usize) -> f64 {
    f(n, 3 * h, h) + 2.0 * f(n, n, h) + f(n, h, h) + f(n, i, h) + f(n, h, i)
}

/// The forward products of one policy step, by stage (GFLOP).
#[derive(Debug, Clone, Copy)]
pub struct StageGflop {
    /// CLIP's vision tower over the ten views (patch embedding and every layer).
    pub clip_vision: f64,
    /// CLIP's text tower over the instruction's tokens.
    pub clip_text: f64,
    /// LCVR: view projection, fusion, language projection, the GQA layers.
    pub lcvr: f64,
    /// One denoiser step: encoder, decoder, input and output projections, the gate and
    /// `experts` experts.
    pub denoiser_step: f64,
}

impl StageGflop {
    /// The stages of one step of `c` on `clip` with `text_tokens` instruction tokens, with
    /// `experts` experts scored per denoiser step (1 at inference, 2 in training).
    pub fn of(c: &PolicyConfig, clip: Option<&ClipConfig>, text_tokens: usize, experts: usize) -> Self {
        let t = c.tokens_per_view();
        let (clip_vision, clip_text) = match clip {
            Some(cc) => {
                let (v, x) = (&cc.vision_config, &cc.text_config);
                let p = v.patch_size;
                let vis = 10.0
                    * (f(t - 1, v.hidden_size, 3 * p * p)
                        + v.num_hidden_layers as f64 * clip_layer(t, v.hidden_size, v.intermediate_size));
                let text = x.num_hidden_layers as f64 * clip_layer(text_tokens, x.hidden_size, x.intermediate_size);
                (vis / 1e9, text / 1e9)
            }
            None => (0.0, 0.0),
        };
        let (l, d) = (&c.lcvr, c.lcvr.d_model);
        let hd = d / l.q_heads;
        let vis = f(10 * t, d, c.backbone.vision_hidden);
        let fusion = f(t, d, d) + f(9 * t, 2 * d, d) + 2.0 * f(t, 9 * t, d) + f(t, d, d) + 2.0 * f(t, l.fusion_ffn, d);
        let lang = f(text_tokens, d, c.backbone.text_hidden);
        let s = 1 + t + text_tokens;
        let layer =
            f(s, d, d) + f(s, 2 * l.kv_heads * hd, d) + 2.0 * f(s, s, d) + f(s, d, d) + 3.0 * f(s, l.ffn_hidden, d);
        let (dn, h) = (c.denoiser.d_model, c.horizon);
        let enc = f(2, 3 * dn, dn) + 2.0 * f(2, 2, dn) + f(2, dn, dn) + 2.0 * f(2, 4 * dn, dn);
        let dec = f(h, 3 * dn, dn) + 2.0 * f(h, h, dn) + f(h, dn, dn) // self-attention
            + f(h, dn, dn) + f(2, 2 * dn, dn) + 2.0 * f(h, 2, dn) + f(h, dn, dn) // cross-attention
            + 2.0 * f(h, 4 * dn, dn);
        let io = f(h, dn, c.action_dim) + f(1, dn, dn + c.proprio_dim) + f(1, c.moe.experts, dn);
        let expert = f(h, c.moe.expert_hidden, dn) + f(h, c.expert_out(), c.moe.expert_hidden);
        let step = c.denoiser.encoder_layers as f64 * enc
            + c.denoiser.decoder_layers as f64 * dec
            + io
            + experts as f64 * expert;
        Self {
            clip_vision,
            clip_text,
            lcvr: (vis + fusion + lang + l.layers as f64 * layer) / 1e9,
            denoiser_step: step / 1e9,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_vit_b16_on_ten_views_is_the_issues_352_gflop_and_training_counts_are_unchanged() {
        let c = PolicyConfig::default_config();
        let g = StageGflop::of(&c, Some(&ClipConfig::vit_b16()), 12, 1);
        // ViT-B/16 at 224 pixels: 17.6 GMAC a view (the usual "17.6 GFLOPs"), 10 views.
        assert!((g.clip_vision - 351.3).abs() < 0.5, "{}", g.clip_vision);
        // The training step's count, tested in train.rs, is three forward passes of LCVR and
        // the denoiser with two experts.
        let t = StageGflop::of(&c, None, 12, 2);
        assert_eq!(t.clip_vision, 0.0);
        assert!(t.denoiser_step > g.denoiser_step, "two experts cost more than one");
    }
}
