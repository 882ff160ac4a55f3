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

/// `default` (synthetic ViT-B/16), `tiny` (synthetic tiny), `sim` (synthetic tiny at 112
/// pixels), a directory, or a Hugging
/// Face repo id in the offline cache.
pub fn load_backbone(arg: &str, device: &Device, precision: Precision) -> Result<Arc<Backbone>> {
    let mut b = match arg {
        "default" => Backbone::synthetic("vit-b16", DEFAULT_BACKBONE_SEED, device),
        "tiny" => Backbone::synthetic("tiny", DEFAULT_BACKBONE_SEED, device),
        "sim" => Backbone::synthetic("sim", DEFAULT_BACKBONE_SEED, device),
        path => Backbone::load(path, device),
    }
    .with_context(|| format!("loading backbone '{arg}'"))?;
    b.set_precision(precision).context("--backbone-precision")?;
    Ok(Arc::new(b))
}

/// The trained simulator policy shipped with lmoe (`--checkpoint sim`, on `--backbone sim`):
/// the `sim` config trained by `lmoe train` on `lmoe sim record` demonstrations (docs/training.md).
pub const SIM_POLICY: &[u8] = include_bytes!("../../../assets/sim/policy.safetensors");

/// The embedded sim checkpoint as a file (the loader's checks read files): written once
/// per content to the temporary directory, through a temporary name and a rename.
pub fn sim_policy_file() -> Result<std::path::PathBuf> {
    let path = sim_policy_path();
    if std::fs::read(&path).is_ok_and(|b| b == SIM_POLICY) {
        return Ok(path);
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, SIM_POLICY).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// Where [`sim_policy_file`] puts the embedded sim checkpoint.
fn sim_policy_path() -> std::path::PathBuf {
    let hash = xxhash_rust::xxh3::xxh3_64(SIM_POLICY);
    std::env::temp_dir().join(format!("lmoe-sim-policy-{hash:016x}.safetensors"))
}

/// The `--checkpoint` argument that loads `policy` again: `default` for the synthetic heads,
/// `sim` for the embedded sim checkpoint, else its file (`fallback` when it has none).
pub fn checkpoint_arg(policy: &Policy, fallback: &str) -> String {
    match &policy.source {
        lmoe_model::checkpoint::CheckpointSource::Synthetic { .. } => "default".into(),
        lmoe_model::checkpoint::CheckpointSource::File(p) => {
            if *p == sim_policy_path() {
                "sim".into()
            } else {
                p.display().to_string()
            }
        }
        lmoe_model::checkpoint::CheckpointSource::Training { .. } => fallback.into(),
    }
}

/// `default` (synthetic heads of the config matching the backbone: default or tiny), `sim`
/// (the trained simulator policy shipped with lmoe) or a checkpoint file.
pub fn load_policy(arg: &str, backbone: &Backbone) -> Result<Policy> {
    load_policy_in(arg, backbone, lmoe_model::Mode::Kernel)
}

/// [`load_policy`] in another mode: [`Mode::Differentiable`](lmoe_model::Mode) gives the
/// heads that real-time chunking's guidance form differentiates through.
pub fn load_policy_in(arg: &str, backbone: &Backbone, mode: lmoe_model::Mode) -> Result<Policy> {
    let dev = &lmoe_model::Target::new(&backbone.device, mode);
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
    let p = Policy::load(&checkpoint_path(arg)?, &backbone.config.block(), max, dev).with_context(|| {
        if arg == "sim" {
            "loading the embedded sim checkpoint (it needs --backbone sim)".to_string()
        } else {
            format!("loading checkpoint '{arg}'")
        }
    })?;
    warn_other_backbone(&p, backbone);
    Ok(p)
}

/// The file of a checkpoint argument: `sim` is the embedded sim checkpoint's
/// ([`sim_policy_file`]), anything else a path.
pub fn checkpoint_path(arg: &str) -> Result<std::path::PathBuf> {
    if arg == "sim" {
        sim_policy_file()
    } else {
        Ok(Path::new(arg).to_path_buf())
    }
}

/// Heads trained on other frozen features than the resident backbone's load (the shapes
/// agree) but their actions mean little: say so.
pub fn warn_other_backbone(p: &Policy, backbone: &Backbone) {
    if let Some(h) = p.trained_backbone_hash().filter(|&h| h != backbone.content_hash) {
        tracing::warn!(
            trained_on = %format!("{h:016x}"),
            resident = %format!("{:016x}", backbone.content_hash),
            "the checkpoint was trained on another backbone than this one (its actions may be meaningless)"
        );
    }
}

/// Read `--config default|tiny|sim|FILE.json`.
pub fn policy_config(arg: &str) -> Result<PolicyConfig> {
    if let Some(c) = PolicyConfig::named(arg) {
        return Ok(c);
    }
    let text = std::fs::read_to_string(arg).with_context(|| format!("reading {arg}"))?;
    PolicyConfig::from_json_str(&text).with_context(|| format!("config {arg}"))
}

/// A checkpoint's action range (its normaliser's `action_min` and `action_max`, robot units),
/// or the built-in sim policy's for `sim`: the robot's default bounds.
pub fn action_range(path: &std::path::Path) -> Result<(Vec<f32>, Vec<f32>)> {
    let file = if path.as_os_str() == "sim" { sim_policy_file()? } else { path.to_path_buf() };
    let t = candle_core::safetensors::load(&file, &Device::Cpu)
        .with_context(|| format!("reading the checkpoint {}", file.display()))?;
    let get = |name: &str| -> Result<Vec<f32>> {
        let v = t.get(name).with_context(|| format!("{}: no tensor {name}", file.display()))?;
        v.to_dtype(candle_core::DType::F32)
            .and_then(|v| v.flatten_all())
            .and_then(|v| v.to_vec1::<f32>())
            .with_context(|| format!("{}: {name}", file.display()))
    };
    let (lo, hi) = (get("normalizer.action_min")?, get("normalizer.action_max")?);
    if !lmoe_client::exec::Limits::is_range(&lo, &hi) {
        bail!("{}: the action normaliser's min and max do not form a range", file.display());
    }
    Ok((lo, hi))
}
