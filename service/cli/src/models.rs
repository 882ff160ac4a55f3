//! Choosing and loading models for the command line: a backbone directory or the embedded
//! synthetic default, a checkpoint file or the embedded synthetic heads, and the device.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use lmoe_model::{Backbone, ModelSize, Policy, PolicyConfig, Precision};

/// `--backbone`: a built-in size's seeded SYNTHETIC backbone (`default`, `tiny`, `sim`), or a
/// directory in the Hugging Face layout (or a repo id in the offline cache).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BackboneArg {
    Synthetic(ModelSize),
    Dir(String),
}

impl From<&str> for BackboneArg {
    fn from(s: &str) -> Self {
        s.parse().map(Self::Synthetic).unwrap_or_else(|_| Self::Dir(s.to_string()))
    }
}

impl std::str::FromStr for BackboneArg {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Self::from(s))
    }
}

impl std::fmt::Display for BackboneArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Synthetic(s) => write!(f, "{s}"),
            Self::Dir(d) => f.write_str(d),
        }
    }
}

/// `--checkpoint`: `default` (the seeded SYNTHETIC heads that fit the backbone), `sim` (the
/// trained simulator policy embedded in the binary) or a checkpoint file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CheckpointArg {
    Default,
    Sim,
    File(PathBuf),
}

impl From<&str> for CheckpointArg {
    fn from(s: &str) -> Self {
        match s {
            "default" => Self::Default,
            "sim" => Self::Sim,
            path => Self::File(PathBuf::from(path)),
        }
    }
}

impl std::str::FromStr for CheckpointArg {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Self::from(s))
    }
}

impl std::fmt::Display for CheckpointArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Default => f.write_str("default"),
            Self::Sim => f.write_str("sim"),
            Self::File(p) => write!(f, "{}", p.display()),
        }
    }
}

/// `--checkpoint [NAME=]CHECKPOINT`: a head set's name and its checkpoint. Without a name
/// (or when the text before `=` is not a head-set name, as in a path holding `=`) the name is
/// [`DEFAULT_HEADS`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NamedCheckpoint {
    pub name: String,
    pub checkpoint: CheckpointArg,
}

/// The name of a head set given without one.
pub const DEFAULT_HEADS: &str = "default";

impl std::str::FromStr for NamedCheckpoint {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s.split_once('=') {
            Some((name, file)) if lmoe_schema::validate_heads(name).is_ok() && !file.is_empty() => {
                Self { name: name.to_string(), checkpoint: CheckpointArg::from(file) }
            }
            _ => Self { name: DEFAULT_HEADS.to_string(), checkpoint: CheckpointArg::from(s) },
        })
    }
}

/// Check a server's head sets: 1 to [`MAX_HEAD_SETS`](lmoe_schema::MAX_HEAD_SETS), each name
/// once.
pub fn check_head_sets(sets: &[NamedCheckpoint]) -> Result<()> {
    let max = lmoe_schema::MAX_HEAD_SETS;
    if sets.is_empty() || sets.len() > max {
        bail!("--checkpoint: {} head sets; a server serves 1 to {max}", sets.len());
    }
    for (i, s) in sets.iter().enumerate() {
        if sets[..i].iter().any(|o| o.name == s.name) {
            bail!("--checkpoint: the head set '{}' is named twice (name each one: --checkpoint NAME=FILE)", s.name);
        }
    }
    Ok(())
}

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

/// The backbone `arg` names, on `device` at `precision`.
pub fn load_backbone(arg: &BackboneArg, device: &Device, precision: Precision) -> Result<Arc<Backbone>> {
    let mut b = match arg {
        BackboneArg::Synthetic(size) => Backbone::synthetic(*size, DEFAULT_BACKBONE_SEED, device),
        BackboneArg::Dir(path) => Backbone::load(path, device),
    }
    .with_context(|| format!("loading backbone '{arg}'"))?;
    b.set_precision(precision).context("--backbone-precision")?;
    Ok(Arc::new(b))
}

/// `policy`'s heads at `precision` (`--heads-precision`).
pub fn set_heads_precision(policy: &mut Policy, precision: Precision) -> Result<()> {
    policy.set_heads_precision(precision).context("--heads-precision")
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
        lmoe_model::checkpoint::CheckpointSource::Synthetic { .. } => CheckpointArg::Default.to_string(),
        lmoe_model::checkpoint::CheckpointSource::File(p) if *p == sim_policy_path() => CheckpointArg::Sim.to_string(),
        lmoe_model::checkpoint::CheckpointSource::File(p) => p.display().to_string(),
        lmoe_model::checkpoint::CheckpointSource::Training { .. } => fallback.into(),
    }
}

/// The heads `arg` names, for `backbone`: `default` builds the synthetic heads of the
/// built-in size whose backbone it is (default or tiny).
pub fn load_policy(arg: &CheckpointArg, backbone: &Backbone) -> Result<Policy> {
    load_policy_in(arg, backbone, lmoe_model::Mode::Kernel)
}

/// [`load_policy`] in another mode: [`Mode::Differentiable`](lmoe_model::Mode) gives the
/// heads that real-time chunking's guidance form differentiates through.
pub fn load_policy_in(arg: &CheckpointArg, backbone: &Backbone, mode: lmoe_model::Mode) -> Result<Policy> {
    let dev = &lmoe_model::Target::new(&backbone.device, mode);
    let max = backbone.tokenizer.max_tokens();
    if *arg == CheckpointArg::Default {
        let size = match ModelSize::of_block(&backbone.config.block()) {
            Some(s @ (ModelSize::Default | ModelSize::Tiny)) => s,
            _ => bail!("the embedded default heads need the default or tiny backbone"),
        };
        let cfg = size.policy();
        return Policy::synthetic(cfg, size.name(), DEFAULT_POLICY_SEED, max, dev)
            .context("building the default heads");
    }
    let p = Policy::load(&checkpoint_path(arg)?, &backbone.config.block(), max, dev).with_context(|| match arg {
        CheckpointArg::Sim => "loading the embedded sim checkpoint (it needs --backbone sim)".to_string(),
        other => format!("loading checkpoint '{other}'"),
    })?;
    warn_other_backbone(&p, backbone);
    Ok(p)
}

/// The file of a checkpoint argument: for `sim` the embedded sim checkpoint's
/// ([`sim_policy_file`]); `default` has none.
pub fn checkpoint_path(arg: &CheckpointArg) -> Result<PathBuf> {
    match arg {
        CheckpointArg::Sim => sim_policy_file(),
        CheckpointArg::File(p) => Ok(p.clone()),
        CheckpointArg::Default => bail!("the default checkpoint is built in memory and has no file"),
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
    if let Ok(size) = arg.parse::<ModelSize>() {
        return Ok(size.policy());
    }
    let text = std::fs::read_to_string(arg).with_context(|| format!("reading {arg}"))?;
    PolicyConfig::from_json_str(&text).with_context(|| format!("config {arg}"))
}

/// A checkpoint's action range (its normaliser's `action_min` and `action_max`, robot units),
/// or the built-in sim policy's for `sim`: the robot's default bounds.
pub fn action_range(arg: &CheckpointArg) -> Result<(Vec<f32>, Vec<f32>)> {
    let file = checkpoint_path(arg)?;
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
