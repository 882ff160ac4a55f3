//! `lmoe train`: demonstrations in, checkpoints out.

mod features;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use lmoe_model::checkpoint::check_backbone;
use lmoe_model::train::model::write_atomically;
use lmoe_model::train::{init_model, Item, ModulationKind, OptimConfig, StartPoint, StepLog, TrainOptions, Trainer};
use lmoe_model::{Engine, Precision};

use crate::models;
use features::{default_cache, items};

/// `--modulation`: how the shared parameters' gradient is formed.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModulationArg {
    /// The plain gradient of the objective.
    None,
    /// MGDA's min-norm combination of the active experts' gradients plus the mixture NLL's
    /// (what the paper calls FAMO; docs/model.md section 10).
    Mgda,
    /// The real FAMO (Liu et al. 2023): task weights from log-loss changes, one backward
    /// pass for the shared parameters (docs/training.md).
    Famo,
}

impl From<ModulationArg> for ModulationKind {
    fn from(m: ModulationArg) -> Self {
        match m {
            ModulationArg::None => Self::None,
            ModulationArg::Mgda => Self::Mgda,
            ModulationArg::Famo => Self::Famo,
        }
    }
}

#[derive(Args)]
pub struct Train {
    /// A LeRobotDataset v3 directory (meta/info.json, meta/tasks.parquet, meta/episodes/,
    /// data/), with its camera frames stored as images.
    #[arg(long)]
    data: PathBuf,
    /// Camera to train on (`observation.images.<camera>`); default: the dataset's only one.
    #[arg(long)]
    camera: Option<String>,
    /// Policy config: `tiny`, `sim`, `default` or a JSON file (docs/model.md section 1).
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Train every episode on this instruction instead of its own task (a language-blind
    /// policy, the ablation of claim D1). With --resume, the resumed run's own.
    #[arg(long)]
    instruction: Option<String>,
    /// Frozen backbone: `tiny`, `sim`, `default` (seeded SYNTHETIC) or a Hugging Face
    /// directory. Default: `tiny` for a new run; with --resume, the resumed run's own.
    #[arg(long)]
    backbone: Option<models::BackboneArg>,
    /// `cpu`, `cuda` or `cuda:N` (a build with `--features cuda`): where the backbone
    /// computes the features and the heads train. On a GPU the layers take candle's
    /// differentiable compositions (lmoe's fused training ops are CPU-only).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Output directory: checkpoints, `policy.safetensors` (the last EMA export),
    /// `state.safetensors` (for --resume), `log.jsonl`, `curves.svg`.
    #[arg(long)]
    out: PathBuf,
    /// Optimiser steps of the whole run (the cosine schedule ends here). Default: 1000 for a
    /// new run; with --resume, the resumed run's own (a larger value lengthens it).
    #[arg(long)]
    steps: Option<usize>,
    /// Stop after this many steps (saving everything) of a run planned for --steps; a
    /// later --resume continues it exactly.
    #[arg(long)]
    stop_after: Option<usize>,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// Linear warm-up steps (default: 5% of --steps).
    #[arg(long)]
    warmup: Option<usize>,
    /// AdamW's decoupled weight decay on matrices (not biases, norms or embeddings).
    #[arg(long, default_value_t = 1e-3)]
    weight_decay: f64,
    /// Clip the global gradient norm to this (0: off).
    #[arg(long, default_value_t = 1.0)]
    clip: f64,
    /// EMA decay of the exported weights.
    #[arg(long, default_value_t = 0.999)]
    ema: f64,
    #[arg(long, value_enum, default_value = "mgda")]
    modulation: ModulationArg,
    /// Weight of the load-balancing loss.
    #[arg(long, default_value_t = 0.01)]
    alpha_load: f64,
    /// Weight of the importance loss.
    #[arg(long, default_value_t = 0.01)]
    beta_importance: f64,
    /// Seed of the initialisation and of every draw (batches, timesteps, noise).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue the run whose --out directory this is (its state.safetensors), with that
    /// run's own settings; only --steps may change (a longer run).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Start from this checkpoint's heads instead of a fresh initialisation (a curriculum's
    /// next stage, or a fine-tune): same config, a new optimiser, schedule and EMA, and the
    /// normaliser set from this run's data.
    #[arg(long, conflicts_with = "resume")]
    init: Option<PathBuf>,
    /// Fraction of episodes held out for Val-NLL (whole episodes, the last ones); default 0.1,
    /// and with --resume the resumed run's own (kept in OUT/split.json).
    #[arg(long)]
    val_fraction: Option<f64>,
    /// Export a checkpoint and save the state every this many steps.
    #[arg(long, default_value_t = 500)]
    save_every: usize,
    /// Measure Val-NLL every this many steps (every step is logged).
    #[arg(long, default_value_t = 50)]
    val_every: usize,
    /// Frozen-feature cache. Default: `$XDG_CACHE_HOME/lmoe/features` (or
    /// `~/.cache/lmoe/features`), never inside the dataset, which may be read-only or shared.
    /// Entries are keyed by the backbone's and the frame's content hashes, so datasets and runs
    /// can share one cache.
    #[arg(long, value_name = "DIR")]
    cache: Option<PathBuf>,
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
fn bar(len: usize, template: &str) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new(len as u64);
    if let Ok(style) = indicatif::ProgressStyle::with_template(template) {
        b.set_style(style);
    }
    b
}

/// The run's episode split, kept beside its state so that `--resume` trains on the same
/// episodes.
#[derive(serde::Serialize, serde::Deserialize)]
struct Split {
    val_fraction: f64,
    episodes: usize,
    /// Validation episodes evenly spaced through the dataset; false (also when a split.json
    /// lacks the field) holds out the last episodes, so a resumed run keeps its split.
    #[serde(default)]
    spread: bool,
    /// The `--backbone` the run trains on, so `--resume` needs none (absent: inferred from
    /// the checkpoint's shapes).
    #[serde(default)]
    backbone: Option<String>,
    /// The `--instruction` every episode trains on, if one was given.
    #[serde(default)]
    instruction: Option<String>,
}

/// The validation episodes of `n_ep`: `n_val` of them evenly spaced (`spread`), so a dataset
/// recorded task by task keeps every task in both parts; else the last `n_val`.
fn validation_episodes(n_ep: usize, n_val: usize, spread: bool) -> Vec<usize> {
    if !spread {
        return (n_ep - n_val..n_ep).collect();
    }
    (0..n_val).map(|j| ((2 * j + 1) * n_ep) / (2 * n_val)).collect()
}

#[derive(serde::Serialize)]
struct LogLine<'a> {
    #[serde(flatten)]
    step: &'a StepLog,
    val_nll: Option<f64>,
    elapsed_s: f64,
}

/// The built-in synthetic backbone a run that predates split.json's `backbone` trained on:
/// the one whose shapes its config names (the three have different shapes).
fn backbone_of_old_run(state: &std::path::Path) -> Result<models::BackboneArg> {
    let meta = lmoe_model::weights::WeightFile::open(state)
        .and_then(|wf| wf.metadata())
        .with_context(|| format!("--resume: reading {}", state.display()))?;
    let text = meta.get("lmoe.config").with_context(|| format!("{}: no lmoe.config", state.display()))?;
    let config = lmoe_model::PolicyConfig::from_value(&serde_json::from_str(text)?)?;
    match lmoe_model::ModelSize::of_block(&config.backbone) {
        Some(size) => {
            eprintln!("resuming on --backbone {size}: the run records none (it predates that), and its config fits it");
            Ok(models::BackboneArg::Synthetic(size))
        }
        None => bail!(
            "--resume: the run records no backbone (it predates that) and its config fits no built-in one: pass the --backbone it trained on"
        ),
    }
}

pub fn train(a: Train, stop: Arc<AtomicBool>) -> Result<()> {
    let dev = models::device(&a.device)?;
    // The resumed run's split and backbone, kept beside its state.
    let recorded = match &a.resume {
        Some(dir) => match std::fs::read(dir.join("split.json")) {
            Ok(bytes) => Some(
                serde_json::from_slice::<Split>(&bytes)
                    .with_context(|| format!("reading {}", dir.join("split.json").display()))?,
            ),
            Err(_) => None,
        },
        None => None,
    };
    let run = recorded.as_ref().and_then(|r| r.backbone.as_deref()).map(models::BackboneArg::from);
    let backbone = match (a.backbone.clone(), run) {
        (Some(given), Some(run)) if given != run => {
            bail!("--backbone {given}: the resumed run trains on --backbone {run} and keeps it")
        }
        (Some(b), _) | (None, Some(b)) => b,
        (None, None) => match &a.resume {
            Some(dir) => backbone_of_old_run(&dir.join("state.safetensors"))?,
            None => models::BackboneArg::Synthetic(lmoe_model::ModelSize::Tiny),
        },
    };
    let instruction = match (&recorded, &a.instruction) {
        (Some(r), Some(i)) if r.instruction.as_ref() != Some(i) => match &r.instruction {
            Some(run) => bail!("--instruction {i:?}: the resumed run trains on {run:?} and keeps it"),
            None => bail!("--instruction {i:?}: the resumed run trains on each episode's own task and keeps it"),
        },
        (Some(r), _) => r.instruction.clone(),
        (None, i) => i.clone(),
    };
    let bb = models::load_backbone(&backbone, &dev, Precision::F32)?;
    let ds = lmoe_data::read(&a.data, a.camera.as_deref())?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let state_path = a.out.join("state.safetensors");
    let max_text = bb.tokenizer.max_tokens();
    let mut trainer = match &a.resume {
        Some(dir) => {
            let t = Trainer::resume(&dir.join("state.safetensors"), &dev, max_text, a.steps)
                .with_context(|| format!("--resume {}", dir.display()))?;
            eprintln!("resuming at step {} of {}", t.steps_done(), t.options.optim.total_steps);
            Some(t)
        }
        None => None,
    };
    let config = match &trainer {
        Some(t) => t.model.config.clone(),
        None => models::policy_config(&a.config)?,
    };
    check_backbone(&config, &bb.config.block()).context("the policy config and the backbone disagree")?;
    // Before any work: a start point of another config is refused at once.
    let start = a.init.as_deref().map(|p| StartPoint::open(p, &config)).transpose().context("--init")?;
    if ds.state_dim != config.proprio_dim || ds.action_dim != config.action_dim {
        bail!(
            "{}: observation.state has {} values and action {}, the config wants proprio_dim {} and action_dim {}",
            a.data.display(),
            ds.state_dim,
            ds.action_dim,
            config.proprio_dim,
            config.action_dim
        );
    }
    let n_ep = ds.episodes.len();
    let split_path = a.out.join("split.json");
    let val_fraction = match (&recorded, a.val_fraction) {
        (Some(r), Some(f)) if f != r.val_fraction => {
            bail!("--val-fraction {f}: the resumed run holds out {} and keeps it", r.val_fraction)
        }
        (Some(r), _) => r.val_fraction,
        (None, f) => f.unwrap_or(0.1),
    };
    if !(0.0..1.0).contains(&val_fraction) {
        bail!("--val-fraction {val_fraction} must be in [0, 1)");
    }
    if let Some(r) = recorded.as_ref().filter(|r| r.episodes != n_ep) {
        bail!("{}: {n_ep} episodes, the resumed run trained on {}", a.data.display(), r.episodes);
    }
    let n_val =
        if val_fraction > 0.0 && n_ep > 1 { ((n_ep as f64 * val_fraction).ceil() as usize).min(n_ep - 1) } else { 0 };
    let spread = recorded.as_ref().is_none_or(|r| r.spread);
    let split = Split {
        val_fraction,
        episodes: n_ep,
        spread,
        backbone: Some(backbone.to_string()),
        instruction: instruction.clone(),
    };
    write_atomically(&split_path, |tmp| {
        std::fs::write(tmp, serde_json::to_vec(&split).unwrap_or_default())
            .map_err(|e| lmoe_model::ModelError::File { path: tmp.to_path_buf(), reason: e.to_string() })
    })
    .with_context(|| format!("writing {}", split_path.display()))?;
    let val_eps = validation_episodes(n_ep, n_val, spread);
    let train_eps: Vec<usize> = (0..n_ep).filter(|e| val_eps.binary_search(e).is_err()).collect();
    let cache = match &a.cache {
        Some(dir) => dir.clone(),
        None => default_cache()?,
    };
    let engine = Engine::new(bb.clone(), 1);
    let fb = bar(ds.frames(), "features {bar:30} {pos}/{len} frames {elapsed} (ETA {eta})");
    // Features are cached on the host; the heads train where --device says.
    let on_device = |v: Vec<Item>| -> Result<Vec<Item>> {
        v.into_iter()
            .map(|it| {
                Ok(Item {
                    vision_hidden: it.vision_hidden.to_device(&dev)?,
                    text_hidden: it.text_hidden.to_device(&dev)?,
                    ..it
                })
            })
            .collect()
    };
    let text = instruction.as_deref();
    let train_items = on_device(items(&ds, &train_eps, text, &config, &engine, &bb, &cache, &fb)?)?;
    let val_items = on_device(items(&ds, &val_eps, text, &config, &engine, &bb, &cache, &fb)?)?;
    fb.finish_and_clear();
    eprintln!(
        "data: {} episodes ({} held out), {} training and {} validation samples, camera {} ({}x{}); backbone {}",
        n_ep,
        n_val,
        train_items.len(),
        val_items.len(),
        ds.camera,
        ds.image_hw.0,
        ds.image_hw.1,
        bb.source
    );
    let steps = trainer.as_ref().map_or(a.steps.unwrap_or(1000), |t| t.options.optim.total_steps);
    if let Some(t) = &trainer {
        if steps < t.steps_done() {
            bail!("--steps {steps} is fewer than the {} steps the resumed run has done", t.steps_done());
        }
    }
    let mut trainer = match trainer.take() {
        Some(t) => t,
        None => {
            let optim = OptimConfig {
                lr: a.lr,
                warmup: a.warmup.unwrap_or(steps / 20),
                total_steps: steps,
                weight_decay: a.weight_decay,
                clip_norm: a.clip,
                ema_decay: a.ema,
                ..OptimConfig::default()
            };
            let opts = TrainOptions {
                batch: a.batch,
                alpha: a.alpha_load,
                beta: a.beta_importance,
                modulation: a.modulation.into(),
                seed: a.seed,
                optim,
            };
            let model = match &start {
                Some(s) => s.model(&train_items, &dev, max_text).context("--init")?,
                None => init_model(&config, a.seed, &train_items, &dev, max_text)?,
            };
            Trainer::new(model, opts)?
        }
    };
    let backbone_label = format!("{} (content xxh3 {:016x})", bb.source, bb.content_hash);
    let end = a.stop_after.unwrap_or(steps).min(steps);
    let log_path = a.out.join("log.jsonl");
    // Steps logged after the state was saved (a run killed between saves) are redone, and
    // the log's clock goes on from the last kept step: `elapsed_s` is the run's training time
    // over all its sittings.
    let elapsed_before = if a.resume.is_some() { keep_logged_steps(&log_path, trainer.steps_done())? } else { 0.0 };
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let pb = bar(steps, "{bar:30} {pos}/{len} steps {per_sec} ETA {eta} {msg}");
    pb.set_position(trainer.steps_done() as u64);
    let started = Instant::now();
    let save = |t: &Trainer| -> Result<()> {
        let step = t.steps_done();
        let weights = if t.options.optim.ema_decay > 0.0 { "EMA weights" } else { "raw weights, --ema 0" };
        let name = format!("lmoe train step {step}: {} ({weights})", a.data.display());
        t.export(&a.out.join(format!("checkpoint-{step:06}.safetensors")), &name, &backbone_label)?;
        t.export(&a.out.join("policy.safetensors"), &name, &backbone_label)?;
        t.save_state(&state_path)?;
        Ok(())
    };
    while trainer.steps_done() < end && !stop.load(Ordering::SeqCst) {
        let s = trainer.step(&train_items)?;
        let step = trainer.steps_done();
        let val = if !val_items.is_empty() && (step % a.val_every.max(1) == 0 || step == end) {
            Some(trainer.mix_nll(&val_items, trainer.options.seed ^ 0x5eed)?)
        } else {
            None
        };
        let line = LogLine { step: &s, val_nll: val, elapsed_s: elapsed_before + started.elapsed().as_secs_f64() };
        writeln!(log, "{}", serde_json::to_string(&line)?).context("writing log.jsonl")?;
        pb.set_position(step as u64);
        pb.set_message(format!(
            "loss {:.3}{}",
            s.loss_total,
            val.map(|v| format!(" val-nll {v:.3}")).unwrap_or_default()
        ));
        if step % a.save_every.max(1) == 0 && step != end {
            save(&trainer)?;
        }
    }
    pb.finish_and_clear();
    save(&trainer)?;
    curves(&log_path, &a.out.join("curves.svg"))?;
    let done = trainer.steps_done();
    let why = if done < end { " (stopped by a signal; --resume continues)" } else { "" };
    let weights = if trainer.options.optim.ema_decay > 0.0 { "EMA weights" } else { "raw weights, --ema 0" };
    eprintln!(
        "trained {done} of {steps} steps{why}: {} ({weights}), state {}, log {}",
        a.out.join("policy.safetensors").display(),
        state_path.display(),
        log_path.display()
    );
    Ok(())
}

/// Keep the log's lines of steps `<= done`; returns the last kept line's `elapsed_s`.
fn keep_logged_steps(log: &Path, done: usize) -> Result<f64> {
    let Ok(text) = std::fs::read_to_string(log) else { return Ok(0.0) };
    let mut elapsed = 0.0;
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            let Ok(v) = serde_json::from_str::<serde_json::Value>(l) else { return false };
            let keep = v["step"].as_u64().is_some_and(|s| s as usize <= done);
            if keep {
                elapsed = v["elapsed_s"].as_f64().unwrap_or(elapsed);
            }
            keep
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    std::fs::write(log, out).with_context(|| format!("rewriting {}", log.display()))?;
    Ok(elapsed)
}

/// Training loss and Val-NLL against steps, from the JSONL log.
fn curves(log: &Path, out: &Path) -> Result<()> {
    let text = std::fs::read_to_string(log)?;
    let (mut xs, mut mix, mut vx, mut val) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for l in text.lines() {
        let v: serde_json::Value = serde_json::from_str(l)?;
        let step = v["step"].as_f64().unwrap_or(0.0);
        xs.push(step);
        mix.push(v["loss_mix"].as_f64().unwrap_or(f64::NAN));
        if let Some(n) = v["val_nll"].as_f64() {
            vx.push(step);
            val.push(n);
        }
    }
    let ylabel = "mixture NLL, nats per chunk";
    let mut charts = vec![lmoe_tools::svg::lines("lmoe train: training loss", "step", ylabel, &xs, &[("L_mix", mix)])];
    if !val.is_empty() {
        charts.push(lmoe_tools::svg::lines("held-out episodes", "step", ylabel, &vx, &[("Val-NLL", val)]));
    }
    std::fs::write(out, lmoe_tools::svg::stack(&charts)).with_context(|| format!("writing {}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::{keep_logged_steps, validation_episodes};

    #[test]
    fn a_resumed_log_drops_the_unsaved_steps_and_its_clock_goes_on() {
        let dir = std::env::temp_dir().join(format!("lmoe-keep-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("log.jsonl");
        let lines: String = (1..=5).map(|s| format!("{{\"step\":{s},\"elapsed_s\":{}.5}}\n", s * 10)).collect();
        std::fs::write(&log, lines).unwrap();
        // Saved at step 3, killed after step 5: steps 4 and 5 are redone from 30.5 s on.
        assert_eq!(keep_logged_steps(&log, 3).unwrap(), 30.5);
        let kept = std::fs::read_to_string(&log).unwrap();
        assert_eq!(kept.lines().count(), 3, "{kept}");
        assert!(kept.ends_with("{\"step\":3,\"elapsed_s\":30.5}\n"), "{kept}");
        // No log yet: the clock starts at zero.
        assert_eq!(keep_logged_steps(&dir.join("none.jsonl"), 3).unwrap(), 0.0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn validation_episodes_are_spread_through_a_task_by_task_recording() {
        // 6 tasks x 100 episodes, recorded task by task; 60 held out.
        let v = validation_episodes(600, 60, true);
        assert_eq!(v.len(), 60);
        assert!(v.windows(2).all(|w| w[0] < w[1]), "distinct and sorted");
        for task in 0..6 {
            let n = v.iter().filter(|&&e| e / 100 == task).count();
            assert_eq!(n, 10, "task {task} keeps a tenth of its episodes for validation");
        }
        // Every count the trainer can ask for gives distinct episodes in range.
        for n_ep in 2..60 {
            for n_val in 1..n_ep {
                let v = validation_episodes(n_ep, n_val, true);
                assert!(v.windows(2).all(|w| w[0] < w[1]) && v.iter().all(|&e| e < n_ep), "{n_ep} {n_val}");
            }
        }
        // A run recorded before the spread keeps its last-episodes split when resumed.
        assert_eq!(validation_episodes(10, 2, false), vec![8, 9]);
    }
}
