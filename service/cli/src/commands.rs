//! The model subcommands: generators, one-shot inference and parameter counts.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_model::engine::{ImageInput, Noise, StepRequest};
use lmoe_model::policy::trainable_params;
use lmoe_model::weights::{count_params, read_one_f32};
use lmoe_model::{Engine, FrameRef};
use serde_json::json;

use crate::models;

#[derive(Args)]
pub struct MakeBackbone {
    /// `default` (openai/clip-vit-base-patch16 shapes, 600 MB), `tiny` or `sim`.
    #[arg(long)]
    size: lmoe_model::ModelSize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
}

pub fn make_backbone(a: MakeBackbone) -> Result<()> {
    let cfg = a.size.clip();
    let n = lmoe_model::backbone::write_synthetic_dir(a.size, a.seed, &a.out)?;
    println!(
        "wrote {}: SYNTHETIC {} backbone, seed {}, {n} parameters (model.safetensors, config.json, tokenizer.json)",
        a.out.display(),
        a.size,
        a.seed
    );
    println!("policy config backbone block: {}", serde_json::to_string(&cfg.block())?);
    Ok(())
}

#[derive(Args)]
pub struct MakeCheckpoint {
    /// default, tiny, sim or a JSON config file.
    #[arg(long, default_value = "default")]
    config: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
}

pub fn make_checkpoint(a: MakeCheckpoint) -> Result<()> {
    let cfg = models::policy_config(&a.config)?;
    let n = lmoe_model::checkpoint::write_synthetic(&cfg, a.seed, &a.out, &format!("config {}", a.config))?;
    println!("wrote {}: SYNTHETIC checkpoint, seed {}, {n} trainable parameters", a.out.display(), a.seed);
    Ok(())
}

#[derive(Args)]
pub struct Infer {
    #[command(flatten)]
    model: crate::args::ModelArgs,
    /// An RGB image (PNG, JPEG).
    #[arg(long, conflicts_with = "pixels", required_unless_present = "pixels")]
    image: Option<PathBuf>,
    /// A safetensors file with `pixel_values` (10 x 3 x S x S).
    #[arg(long)]
    pixels: Option<PathBuf>,
    #[arg(long)]
    instruction: String,
    /// Comma-separated proprioception (use --proprio=-0.1,... for a leading minus).
    #[arg(long, allow_hyphen_values = true)]
    proprio: String,
    /// A safetensors file with `noise` (L x Da), the initial DDIM sample.
    #[arg(long, conflicts_with = "noise_seed")]
    noise: Option<PathBuf>,
    /// Draw the initial sample with the server's seeded generator.
    #[arg(long)]
    noise_seed: Option<u64>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// After the first step, time this many more of the same step (warm: caches filled,
    /// kernels loaded) and report their median and minimum.
    #[arg(long, default_value_t = 0)]
    repeat: usize,
}

fn parse_proprio(s: &str) -> Result<Vec<f32>> {
    s.split(',').map(|v| v.trim().parse::<f32>().with_context(|| format!("--proprio value '{v}'"))).collect()
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

pub fn infer(a: Infer) -> Result<()> {
    let (backbone, policy) = a.model.load()?;
    let proprio = parse_proprio(&a.proprio)?;
    let c = policy.config.clone();
    let noise = match (&a.noise, a.noise_seed) {
        (Some(p), _) => {
            let (shape, data) = read_one_f32(p, "noise")?;
            if shape != [c.horizon, c.action_dim] {
                bail!("--noise {}: shape {shape:?}, the policy needs [{}, {}]", p.display(), c.horizon, c.action_dim);
            }
            Noise::Given(data)
        }
        (None, Some(seed)) => Noise::Seed(seed),
        (None, None) => Noise::Seed(0),
    };
    let rgb;
    let pixels;
    let image = match (&a.image, &a.pixels) {
        (Some(p), _) => {
            let img = image::open(p).with_context(|| format!("reading image {}", p.display()))?.to_rgb8();
            let (w, h) = img.dimensions();
            rgb = (img.into_raw(), w as usize, h as usize);
            ImageInput::Frame(FrameRef::rgb(&rgb.0, rgb.1, rgb.2))
        }
        (None, Some(p)) => {
            let (shape, data) = read_one_f32(p, "pixel_values")?;
            let s = backbone.config.vision_config.image_size;
            if shape != [10, 3, s, s] {
                bail!("--pixels {}: shape {shape:?}, expected [10, 3, {s}, {s}]", p.display());
            }
            pixels = data;
            ImageInput::Pixels(&pixels)
        }
        (None, None) => bail!("give --image or --pixels"),
    };
    let engine = Engine::new(backbone.clone(), 16);
    let req = StepRequest { image, instruction: &a.instruction, proprio: &proprio, noise, prefix: None };
    let out = engine.step(&policy, &req)?;
    let mut warm: Vec<f64> = (0..a.repeat)
        .map(|_| engine.step(&policy, &req).map(|o| ms(o.timings.total)))
        .collect::<std::result::Result<_, _>>()?;
    warm.sort_by(f64::total_cmp);
    let repeat = (!warm.is_empty())
        .then(|| json!({"n": warm.len(), "median_total_ms": warm[warm.len() / 2], "min_total_ms": warm[0]}));
    let rows: Vec<Vec<f32>> = out.actions.chunks(out.action_dim).map(<[f32]>::to_vec).collect();
    let t = &out.timings;
    if a.json {
        let v = json!({
            "repeat": repeat,
            "actions": rows,
            "n_action_steps": out.n_action_steps,
            "steps": out.steps.iter().map(|s| json!({"timestep": s.timestep, "expert": s.expert, "gate": s.gate})).collect::<Vec<_>>(),
            "timings_ms": {
                "text": ms(t.text), "preprocess": ms(t.preprocess), "vision": ms(t.vision),
                "lcvr": ms(t.lcvr), "denoise": ms(t.denoise), "total": ms(t.total),
            },
            "backbone": backbone.source.to_string(),
            "checkpoint": policy.source.to_string(),
            "content_hash": format!("{:016x}", policy.content_hash),
            "backbone_precision": backbone.precision().name(),
            "heads_precision": policy.heads_precision().name(),
        });
        println!("{v}");
    } else {
        if !warm.is_empty() {
            println!("warm steps: {}, median {:.2} ms, min {:.2} ms", warm.len(), warm[warm.len() / 2], warm[0]);
        }
        println!("backbone:   {} ({})", backbone.source, backbone.precision());
        println!(
            "checkpoint: {} (hash {:016x}; {} heads)",
            policy.source,
            policy.content_hash,
            policy.heads_precision()
        );
        for s in &out.steps {
            let g: Vec<String> = s.gate.iter().map(|v| format!("{v:.4}")).collect();
            println!("  k={:3}  expert {}  gate [{}]", s.timestep, s.expert, g.join(", "));
        }
        println!("actions ({} x {}, execute the first {}):", out.horizon, out.action_dim, out.n_action_steps);
        for r in &rows {
            let v: Vec<String> = r.iter().map(|v| format!("{v:+.5}")).collect();
            println!("  [{}]", v.join(", "));
        }
        println!(
            "timings ms: text {:.1}  preprocess {:.1}  vision {:.1}  lcvr {:.1}  denoise {:.1}  total {:.1}",
            ms(t.text),
            ms(t.preprocess),
            ms(t.vision),
            ms(t.lcvr),
            ms(t.denoise),
            ms(t.total)
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct Info {
    /// A checkpoint file, `default` or `sim` (the shipped trained sim policy).
    #[arg(long, default_value = "default")]
    checkpoint: crate::models::CheckpointArg,
}

pub fn info(a: Info) -> Result<()> {
    let (cfg, meta) = if a.checkpoint == crate::models::CheckpointArg::Default {
        (lmoe_model::PolicyConfig::default_config(), Default::default())
    } else {
        let wf = lmoe_model::weights::WeightFile::open(&crate::models::checkpoint_path(&a.checkpoint)?)?;
        lmoe_model::checkpoint::read_config(&wf)?
    };
    let trainable = trainable_params(&cfg)?;
    // The frozen part is the CLIP the checkpoint's backbone block describes; ViT-B/16's
    // count is exact, other widths are counted from the tiny layout's depth.
    let clip = lmoe_model::ModelSize::of_block(&cfg.backbone);
    println!("checkpoint: {}", a.checkpoint);
    for key in ["lmoe.name", "lmoe.backbone"] {
        if let Some(v) = meta.get(key) {
            println!("{key}: {v}");
        }
    }
    println!("trainable parameters: {}", group(trainable));
    match clip {
        Some(size) => {
            let frozen = count_params(&size.clip().spec()?);
            println!("frozen parameters:    {} ({size} CLIP, {})", group(frozen), size.shapes());
            println!("total parameters:     {}", group(trainable + frozen));
        }
        None => {
            println!("frozen parameters:    unknown (backbone block {:?} is none of the built-in sizes)", cfg.backbone)
        }
    }
    print_cpu_kernels();
    Ok(())
}

/// What this CPU runs each precision on.
fn print_cpu_kernels() {
    use lmoe_model::kernels::bf16::Bf16Kernel;
    use lmoe_model::kernels::int8::Int8Kernel;
    let runs: Vec<&str> = Bf16Kernel::ALL.into_iter().filter(|k| k.available()).map(|k| k.name()).collect();
    let runs8: Vec<&str> = Int8Kernel::ALL.into_iter().filter(|k| k.available()).map(|k| k.name()).collect();
    println!("this CPU: {}", lmoe_tools::host::label());
    println!("--backbone-precision f32: f32 kernels (the default, exact to docs/model.md)");
    println!(
        "--backbone-precision bf16: the {} kernel (this CPU runs: {})",
        Bf16Kernel::best().name(),
        runs.join(", ")
    );
    println!(
        "--backbone-precision int8: the {} kernel (this CPU runs: {}; all give the same outputs)",
        Int8Kernel::best().name(),
        runs8.join(", ")
    );
    println!("--heads-precision f32, bf16, int8: the same kernels for the policy heads' linear layers");
}

/// `208092717` -> `208,092,717`.
fn group(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}
