//! The opt-in bf16 backbone: its vision and text features stay within cosine 0.9999 of the
//! f32 backbone's on the golden inputs of both fixtures, on every bf16 kernel this CPU runs
//! (the FMA fallback on every CPU; AVX512-BF16 and AMX where present).

use candle_core::{Device, Tensor};
use lmoe_model::kernels::bf16::{cosine, Bf16Kernel};
use lmoe_model::Mode;
use lmoe_model::{Backbone, Precision};
use lmoe_tests::golden::load;
use lmoe_tests::{backbone_dir, TempDir};

#[test]
fn bf16_features_stay_within_cosine_09999_of_f32() {
    eprintln!("bf16 kernel: {}", Bf16Kernel::best().name());
    assert!("fp8".parse::<Precision>().is_err());
    let tmp = TempDir::new("bf16");
    for name in ["tiny", "alt"] {
        let (f32_bb, _, g) = load(name, &tmp, Mode::Kernel);
        let mut bb = Backbone::load(backbone_dir(name, tmp.path()).to_str().unwrap(), &Device::Cpu).unwrap();
        bb.set_precision(Precision::Bf16).expect("bf16 backbone");
        assert_eq!(bb.precision(), Precision::Bf16);
        let s = bb.config.vision_config.image_size;
        let px = Tensor::from_slice(g.get("pixel_values"), (10, 3, s, s), &Device::Cpu).unwrap();
        let flat = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (v32, v16) = (flat(f32_bb.vision_hidden(&px).unwrap()), flat(bb.vision_hidden(&px).unwrap()));
        assert_ne!(v32, v16, "{name}: the bf16 path did not run");
        let per_view = v32.len() / 10;
        for (i, (a, b)) in v32.chunks(per_view).zip(v16.chunks(per_view)).enumerate() {
            let c = cosine(a, b);
            eprintln!("{name}: view {i} vision cosine {c:.6}");
            assert!(c >= 0.9999, "{name}: view {i} vision features cosine {c}");
        }
        let ids = bb.tokenizer.encode(&g.metadata["instruction"]).unwrap();
        let (t32, t16) = (flat(f32_bb.text_hidden(&ids).unwrap()), flat(bb.text_hidden(&ids).unwrap()));
        let c = cosine(&t32, &t16);
        eprintln!("{name}: text cosine {c:.6}");
        assert!(c >= 0.9999, "{name}: text features cosine {c}");
    }
}
