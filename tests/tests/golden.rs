//! Golden tests against fixtures written by the PyTorch reference, on two different
//! configurations, through the CPU kernels (the default path). The checks and the
//! tolerance they use are in `lmoe_tests::golden`.

use lmoe_tests::golden::{check_end_to_end, check_stages};

#[test]
fn tiny_golden_every_stage() {
    check_stages("tiny");
}

#[test]
fn alt_config_golden_every_stage() {
    check_stages("alt");
}

#[test]
fn tiny_golden_end_to_end_from_png() {
    check_end_to_end("tiny");
}

#[test]
fn alt_config_golden_end_to_end_from_png() {
    check_end_to_end("alt");
}
