//! Choosing and loading models for the command line: a backbone directory or the embedded
//! synthetic default, a checkpoint file or the embedded synthetic heads, and the device.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use lmoe_model::{Backbone, Policy, PolicyConfig, Precision};

/// Seed of the embedded synthetic backbone.
pub const DEFAULT_BACKBONE_SEED: u64 = 0;
/// Seed of the embedded synthetic policy heads.
pub const DEFAULT_POLICY_SEED: u64 = 1;

/// `cpu` or `cuda` (`cuda:N` for another ordinal).
pub fn device(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        n if n == "cuda" || n.starts_with("cuda:") => cuda(n.strip_prefix("cuda:").unwrap_or("0")),
        other => bail!("--device {other}: expected cpu, cuda or cuda:N"),
    }
}

#[cfg(feature = "cuda")]
fn cuda(ordinal: &str) -> Result<Device> {
    let i: usize = ordinal.parse().with_context(|| format!("cuda ordinal '{ordinal}'"))?;
    Device::new_cuda(i).with_context(|| format!("opening CUDA device {i}"))
}

#[cfg(not(feature = "cuda"))]
fn cuda(_ordinal: &str) -> Result<Device> {
    bail!("--device cuda: this binary was built without the `cuda` feature (cargo build --features cuda)")
}

/// `default` (synthetic ViT-B/16), `tiny` (synthetic tiny), a directory, or a Hugging
/// Face repo id in the offline cache.
pub fn load_backbone(arg: &str, device: &Device, precision: Precision) -> Result<Arc<Backbone>> {
    let mut b = match arg {
        "default" => Backbone::synthetic("vit-b16", DEFAULT_BACKBONE_SEED, device),
        "tiny" => Backbone::synthetic("tiny", DEFAULT_BACKBONE_SEED, device),
        path => Backbone::load(path, device),
    }
    .with_context(|| format!("loading backbone '{arg}'"))?;
    b.set_precision(precision).context("--backbone-precision")?;
    Ok(Arc::new(b))
}

/// `default` (synthetic heads of the config matching the backbone: default or tiny) or a
/// checkpoint file.
pub fn load_policy(arg: &str, backbone: &Backbone) -> Result<Policy> {
    let dev = &backbone.device;
    let max = backbone.tokenizer.max_tokens();
    if arg == "default" {
        let (cfg, label) = if backbone.config.block() == PolicyConfig::tiny().backbone {
            (PolicyConfig::tiny(), "tiny")
        } else {
            (PolicyConfig::default_config(), "default")
        };
        lmoe_model::checkpoint::check_backbone(&cfg, &backbone.config.block())
            .context("the embedded default heads need the default or tiny backbone")?;
        return Policy::synthetic(cfg, label, DEFAULT_POLICY_SEED, max, dev).context("building the default heads");
    }
    Policy::load(Path::new(arg), &backbone.config.block(), max, dev)
        .with_context(|| format!("loading checkpoint '{arg}'"))
}

/// Read `--config default|tiny|sim|FILE.json`.
pub fn policy_config(arg: &str) -> Result<PolicyConfig> {
    if let Some(c) = PolicyConfig::named(arg) {
        return Ok(c);
    }
    let text = std::fs::read_to_string(arg).with_context(|| format!("reading {arg}"))?;
    PolicyConfig::from_json_str(&text).with_context(|| format!("config {arg}"))
}
