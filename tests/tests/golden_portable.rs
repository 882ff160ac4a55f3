//! The golden checks again with lmoe's CPU kernels switched off, so every layer runs
//! candle's portable ops: the code path a CUDA device takes (`--device cuda`), checked here
//! on a machine without a GPU. One test, because the switch is process-wide.

use candle_core::{Device, Tensor};
use lmoe_model::cpu;
use lmoe_tests::golden::{check_end_to_end, check_stages, load};
use lmoe_tests::{max_abs_diff, TempDir};

#[test]
fn portable_ops_pass_every_golden_and_differ_from_the_kernels() {
    // The switch must change the path: the two sum in different orders, so the same
    // inputs give close but not bit-identical vision features.
    let tmp = TempDir::new("golden-portable");
    let (bb, _, g) = load("alt", &tmp);
    let s = bb.config.vision_config.image_size;
    let px = Tensor::from_slice(g.get("pixel_values"), (10, 3, s, s), &Device::Cpu).unwrap();
    let vision = || bb.vision_hidden(&px).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(cpu::kernels_enabled(), "kernels are on by default");
    let with_kernels = vision();
    cpu::set_kernels(false);
    let portable = vision();
    let d = max_abs_diff(&with_kernels, &portable);
    assert!(d > 0.0, "switching the kernels off changed nothing: the portable path did not run");
    assert!(d < 1e-3, "the two paths disagree by {d}");

    for name in ["tiny", "alt"] {
        check_stages(name);
        check_end_to_end(name);
    }
    cpu::set_kernels(true);
}
