//! The opt-in int8 backbone: its vision and text features stay within cosine 0.999 of the
//! f32 backbone's on the golden inputs of both fixtures, and a whole step's actions move by
//! a bounded fraction of the action range at a fixed noise. It runs on this CPU's best int8
//! kernel; the kernels are bit-identical to each other (`kernels::int8`'s unit tests), so
//! this holds on every CPU.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use lmoe_model::engine::{ImageInput, Noise, StepRequest};
use lmoe_model::kernels::bf16::cosine;
use lmoe_model::kernels::int8::Int8Kernel;
use lmoe_model::{Backbone, Engine, FrameRef, Mode, Precision};
use lmoe_tests::golden::{decode_png, load};
use lmoe_tests::{backbone_dir, TempDir};

#[test]
fn int8_features_stay_within_cosine_0999_of_f32_and_actions_stay_close() {
    eprintln!("int8 kernel: {}", Int8Kernel::best().name());
    assert_eq!("int8".parse::<Precision>().unwrap(), Precision::Int8);
    let tmp = TempDir::new("int8");
    for name in ["tiny", "alt"] {
        let (f32_bb, policy, g) = load(name, &tmp, Mode::Kernel);
        let mut bb = Backbone::load(backbone_dir(name, tmp.path()).to_str().unwrap(), &Device::Cpu).unwrap();
        bb.set_precision(Precision::Int8).expect("int8 backbone");
        assert_eq!(bb.precision(), Precision::Int8);
        assert!(bb.precision().to_string().starts_with("int8 ("), "labelled with its kernel");
        let s = bb.config.vision_config.image_size;
        let px = Tensor::from_slice(g.get("pixel_values"), (10, 3, s, s), &Device::Cpu).unwrap();
        let flat = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (v32, v8) = (flat(f32_bb.vision_hidden(&px).unwrap()), flat(bb.vision_hidden(&px).unwrap()));
        assert_ne!(v32, v8, "{name}: the int8 path did not run");
        let per_view = v32.len() / 10;
        for (i, (a, b)) in v32.chunks(per_view).zip(v8.chunks(per_view)).enumerate() {
            let c = cosine(a, b);
            eprintln!("{name}: view {i} vision cosine {c:.6}");
            assert!(c >= 0.999, "{name}: view {i} vision features cosine {c}");
        }
        let ids = bb.tokenizer.encode(&g.metadata["instruction"]).unwrap();
        let (t32, t8) = (flat(f32_bb.text_hidden(&ids).unwrap()), flat(bb.text_hidden(&ids).unwrap()));
        let c = cosine(&t32, &t8);
        eprintln!("{name}: text cosine {c:.6}");
        assert!(c >= 0.999, "{name}: text features cosine {c}");

        // A whole step from the fixture's frame at the golden noise: the actions' largest
        // change, in units of the action range (normalised actions span [-1, 1]).
        let (rgb, w, h) = decode_png(name);
        let step = |bb: Arc<Backbone>| {
            let req = StepRequest {
                image: ImageInput::Frame(FrameRef::rgb(&rgb, w, h)),
                instruction: &g.metadata["instruction"],
                proprio: g.get("proprio"),
                noise: Noise::Given(g.get("noise").to_vec()),
                prefix: None,
            };
            Engine::new(bb, 8).step(&policy, &req).expect("step").actions_norm
        };
        let (a32, a8) = (step(f32_bb), step(Arc::new(bb)));
        let dev = a32.iter().zip(&a8).map(|(x, y)| (x - y).abs() / 2.0).fold(0f32, f32::max);
        eprintln!("{name}: largest action change {dev:.5} of the action range");
        assert!(dev < 0.05, "{name}: int8 moved an action by {dev} of its range");
    }
}
