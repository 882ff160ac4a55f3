//! Golden checks against fixtures written by the PyTorch reference
//! (`tests/fixtures/make_fixtures.py`), shared by `tests/golden.rs` (the CPU kernels) and
//! `tests/golden_portable.rs` (candle's portable ops, the path CUDA takes, and the
//! differentiable compositions training uses): each loads the model in its [`Mode`].
//!
//! Tolerance: every float stage must agree within 1e-4 of the golden tensor's scale
//! (`max(1, max |value|)`). Both sides compute in f32 but sum in different orders
//! (gemm blocking, fused softmax/layer norm), which drifts by ~1e-6 relative per
//! stage; 1e-4 leaves room for that through 12-layer towers, while any real deviation
//! (a missing bias or norm weight of size ~0.02, a wrong eps, a transposed head) is
//! orders of magnitude larger. Discrete outputs (views in u8: within 1 level; experts
//! and MDN components) must match exactly.

use std::sync::Arc;

use crate::{assert_close, backbone_dir, fixture, Golden, TempDir};
use candle_core::{Device, Tensor};
use lmoe_model::engine::{ImageInput, Noise, StepRequest};
use lmoe_model::preprocess::{FrameRef, Preprocessor};
use lmoe_model::{Backbone, Engine, Mode, Policy, Target};

pub const REL: f32 = 1e-4;

pub fn load(name: &str, tmp: &TempDir, mode: Mode) -> (Arc<Backbone>, Policy, Golden) {
    let target = Target::new(&Device::Cpu, mode);
    let bb = Backbone::load(backbone_dir(name, tmp.path()).to_str().unwrap(), &target).expect("backbone loads");
    let policy =
        Policy::load(&fixture(name).join("policy.safetensors"), &bb.config.block(), bb.tokenizer.max_tokens(), &target)
            .expect("checkpoint loads");
    (Arc::new(bb), policy, Golden::load(&fixture(name).join("golden.safetensors")))
}

pub fn decode_png(name: &str) -> (Vec<u8>, usize, usize) {
    let img = image::open(fixture(name).join("frame.png")).expect("png").to_rgb8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w as usize, h as usize)
}

/// Every stage of fixture `name`, each on the golden inputs of that stage, with the model
/// in `mode`.
pub fn check_stages(name: &str, mode: Mode) {
    let tmp = TempDir::new(&format!("golden-{name}-{mode}"));
    let (bb, policy, g) = load(name, &tmp, mode);
    let c = &policy.config;
    let dev = Device::Cpu;

    // 1. Views: our resizer against Pillow, within 1 level; then normalisation.
    let (rgb, w, h) = decode_png(name);
    assert_eq!(&g.get("frame").iter().map(|&v| v as u8).collect::<Vec<_>>(), &rgb, "PNG decodes to the golden frame");
    let mut pre = Preprocessor::new(c.backbone.image_size);
    let views = pre.run(&FrameRef::rgb(&rgb, w, h)).expect("preprocess");
    let gv = g.get("views_u8");
    let d_u8 = views.views_u8.iter().zip(gv).map(|(&a, &b)| (a as f32 - b).abs()).fold(0.0, f32::max);
    let n_diff = views.views_u8.iter().zip(gv).filter(|(&a, &b)| a as f32 != b).count();
    eprintln!("{name}: {n_diff} of {} view values differ from Pillow (max {d_u8} level)", gv.len());
    assert!(d_u8 <= 1.0, "{name}: views_u8 differ by {d_u8} levels");
    // Normalisation exactly (same f32 op order) on the reference's own views.
    let golden_u8: Vec<u8> = gv.iter().map(|&v| v as u8).collect();
    assert_close("pixel_values", &pre.normalize(&golden_u8), g.get("pixel_values"), 1e-6);
    assert_eq!(pre.normalize(&views.views_u8), views.pixel_values, "run() normalises its own views");

    // 2. Tokens.
    let ids = bb.tokenizer.encode(&g.metadata["instruction"]).expect("tokenize");
    let golden_ids: Vec<u32> = g.get("input_ids").iter().map(|&v| v as u32).collect();
    assert_eq!(ids, golden_ids, "{name}: input_ids");

    // 3. Vision on the golden pixel values; text on the ids.
    let s = c.backbone.image_size;
    let px = Tensor::from_slice(g.get("pixel_values"), (10, 3, s, s), &dev).unwrap();
    let vh = bb.vision_hidden(&px).expect("vision");
    assert_eq!(vh.dims(), g.shape("vision_hidden"));
    assert_close("vision_hidden", &vh.flatten_all().unwrap().to_vec1::<f32>().unwrap(), g.get("vision_hidden"), REL);
    let th = bb.text_hidden(&ids).expect("text");
    assert_eq!(th.dims(), g.shape("text_hidden"));
    assert_close("text_hidden", &th.flatten_all().unwrap().to_vec1::<f32>().unwrap(), g.get("text_hidden"), REL);

    // 4. LCVR on the golden hidden states.
    let gvh = Tensor::from_slice(g.get("vision_hidden"), g.shape("vision_hidden"), &dev).unwrap();
    let gth = Tensor::from_slice(g.get("text_hidden"), g.shape("text_hidden"), &dev).unwrap();
    let (z, trace) = policy.heads.lcvr.forward(&gvh, &gth).expect("lcvr");
    assert_close(
        "lcvr.f_vision",
        &trace.f_vision.flatten_all().unwrap().to_vec1().unwrap(),
        g.get("lcvr.f_vision"),
        REL,
    );
    assert_close(
        "lcvr.tokens_out",
        &trace.tokens_out.flatten_all().unwrap().to_vec1().unwrap(),
        g.get("lcvr.tokens_out"),
        REL,
    );
    assert_close("z_lcvr", &z.to_vec1::<f32>().unwrap(), g.get("z_lcvr"), REL);

    // 5. DDIM loop on the golden z and noise: every step's routing and values.
    let engine = Engine::new(bb.clone(), 8);
    let mut t = lmoe_model::Trace::default();
    let proprio = g.get("proprio").to_vec();
    let (a0, steps) =
        engine.sample(&policy, g.get("z_lcvr"), &proprio, g.get("noise").to_vec(), Some(&mut t)).expect("sample");
    assert_close("cond_s", &t.cond_s, g.get("cond_s"), REL);
    let timesteps: Vec<usize> = g.get("timesteps").iter().map(|&v| v as usize).collect();
    assert_eq!(steps.iter().map(|s| s.timestep).collect::<Vec<_>>(), timesteps, "{name}: timesteps");
    for (j, (st, tr)) in steps.iter().zip(&t.steps).enumerate() {
        let p = |n: &str| format!("step.{j}.{n}");
        assert_close(&p("time_emb"), &tr.time_emb, g.get(&p("time_emb")), REL);
        assert_close(&p("memory"), &tr.memory, g.get(&p("memory")), REL);
        assert_close(&p("x_feat"), &tr.x_feat, g.get(&p("x_feat")), REL);
        assert_close(&p("gate_probs"), &st.gate, g.get(&p("gate_probs")), REL);
        assert_eq!(st.expert, g.scalar(&p("expert")) as usize, "{name}: {}", p("expert"));
        assert_close(&p("expert_out"), &tr.expert_out, g.get(&p("expert_out")), REL);
        let comps: Vec<usize> = g.get(&p("components")).iter().map(|&v| v as usize).collect();
        assert_eq!(tr.components, comps, "{name}: {}", p("components"));
        assert_close(&p("eps_pred"), &tr.eps_pred, g.get(&p("eps_pred")), REL);
        assert_close(&p("x0"), &tr.x0, g.get(&p("x0")), REL);
        assert_close(&p("sample"), &tr.sample, g.get(&p("sample")), REL);
    }
    assert_close("actions_norm", &a0, g.get("actions_norm"), REL);
    let actions = policy.heads.normalizer.unnormalize_action(&a0);
    assert_close("actions", &actions, g.get("actions"), REL);
}

/// One step from the fixture's PNG to unnormalised actions, then again from the text cache.
pub fn check_end_to_end(name: &str, mode: Mode) {
    let tmp = TempDir::new(&format!("e2e-{name}-{mode}"));
    let (bb, policy, g) = load(name, &tmp, mode);
    let (rgb, w, h) = decode_png(name);
    let engine = Engine::new(bb, 8);
    let req = StepRequest {
        image: ImageInput::Frame(FrameRef::rgb(&rgb, w, h)),
        instruction: &g.metadata["instruction"],
        proprio: g.get("proprio"),
        noise: Noise::Given(g.get("noise").to_vec()),
        prefix: None,
    };
    let out = engine.step(&policy, &req).expect("step");
    assert_eq!((out.horizon, out.action_dim), (g.shape("actions")[0], g.shape("actions")[1]));
    for (j, st) in out.steps.iter().enumerate() {
        assert_eq!(st.expert, g.scalar(&format!("step.{j}.expert")) as usize, "{name}: expert at step {j}");
    }
    assert_close("end-to-end actions", &out.actions, g.get("actions"), REL);
    // The second call hits the text cache and gives the same chunk.
    let again = engine.step(&policy, &req).expect("step");
    assert!(again.timings.text_cached && !out.timings.text_cached);
    assert_eq!(again.actions, out.actions);
}
