//! What the simulated sweep (`sim`) and Meta-World (`metaworld`) share to test the paper's
//! claims: the policy config variants of the ablations, and the verdict rule.

use lmoe_model::PolicyConfig;
use serde_json::{json, Value};

/// `base` with `f` applied to its JSON form.
pub fn with(base: &PolicyConfig, f: impl FnOnce(&mut Value)) -> PolicyConfig {
    let mut v = serde_json::to_value(base).expect("a config serialises");
    f(&mut v);
    PolicyConfig::from_json_str(&v.to_string()).expect("a valid variant of the config")
}

/// Trainable parameters of a policy config (the heads; the backbone is frozen).
pub fn trainable(c: &PolicyConfig) -> usize {
    lmoe_model::policy::trainable_params(c).expect("a valid config")
}

/// Ne = 1 with its expert widened until the policy has as many trainable parameters as
/// `base` (within one hidden unit's worth).
pub fn param_matched_single_expert(base: &PolicyConfig) -> PolicyConfig {
    let target = trainable(base) as i64;
    (1..=64 * base.moe.expert_hidden)
        .map(|h| {
            with(base, |v| {
                v["moe"]["experts"] = json!(1);
                v["moe"]["expert_hidden"] = json!(h);
            })
        })
        .min_by_key(|c| (trainable(c) as i64 - target).abs())
        .expect("some width")
}

/// The verdict rule both benchmarks fixed before their runs, on the 95% interval of a
/// method's success rate minus its comparison's.
pub fn verdict(lo: f64, hi: f64) -> &'static str {
    if lo > 0.0 {
        "reproduced"
    } else if hi < 0.0 {
        "contradicted"
    } else {
        "inconclusive"
    }
}
