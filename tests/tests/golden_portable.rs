//! The golden checks again with the model built in the other two modes: candle's portable
//! ops (the code path a CUDA device takes, `--device cuda`, checked here on a machine
//! without a GPU) and the differentiable compositions training uses. Each mode is a value
//! the model is built with, so these run in parallel with the kernel-path tests.

use candle_core::{Device, Tensor};
use lmoe_model::Mode;
use lmoe_tests::golden::{check_end_to_end, check_stages, load};
use lmoe_tests::{max_abs_diff, TempDir};

/// Vision features of the `alt` fixture's golden pixels with the backbone in `mode`.
fn vision(mode: Mode) -> Vec<f32> {
    let tmp = TempDir::new(&format!("golden-vision-{mode}"));
    let (bb, _, g) = load("alt", &tmp, mode);
    let s = bb.config.vision_config.image_size;
    let px = Tensor::from_slice(g.get("pixel_values"), (10, 3, s, s), &Device::Cpu).unwrap();
    bb.vision_hidden(&px).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn portable_ops_pass_every_golden_and_differ_from_the_kernels() {
    // The mode must change the path: the two sum in different orders, so the same inputs
    // give close but not bit-identical vision features.
    let d = max_abs_diff(&vision(Mode::Kernel), &vision(Mode::Portable));
    assert!(d > 0.0, "portable mode changed nothing: the portable path did not run");
    assert!(d < 1e-3, "the two paths disagree by {d}");
    for name in ["tiny", "alt"] {
        check_stages(name, Mode::Portable);
        check_end_to_end(name, Mode::Portable);
    }
}

#[test]
fn differentiable_ops_pass_every_golden() {
    for name in ["tiny", "alt"] {
        check_stages(name, Mode::Differentiable);
        check_end_to_end(name, Mode::Differentiable);
    }
}
