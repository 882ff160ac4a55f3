//! Golden tests against fixtures written by the PyTorch reference, on two different
//! configurations, through the CPU kernels (the default path). The checks and the
//! tolerance they use are in `lmoe_tests::golden`.

use lmoe_model::Mode;
use lmoe_tests::golden::{check_end_to_end, check_stages};

#[test]
fn tiny_golden_every_stage() {
    check_stages("tiny", Mode::Kernel);
}

#[test]
fn alt_config_golden_every_stage() {
    check_stages("alt", Mode::Kernel);
}

#[test]
fn tiny_golden_end_to_end_from_png() {
    check_end_to_end("tiny", Mode::Kernel);
}

#[test]
fn alt_config_golden_end_to_end_from_png() {
    check_end_to_end("alt", Mode::Kernel);
}
