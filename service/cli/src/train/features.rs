//! What the trainer learns from: each demonstration frame's backbone features (cached on
//! disk) and each episode's instruction features, paired with the chunk of actions ahead.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use lmoe_model::train::model::write_atomically;
use lmoe_model::train::Item;
use lmoe_model::{Backbone, Engine, FrameRef, PolicyConfig};

/// The user's feature cache: `$XDG_CACHE_HOME/lmoe/features`, else `$HOME/.cache/lmoe/features`
/// (the XDG base-directory rule; a relative `XDG_CACHE_HOME` is ignored, as the rule says).
pub(super) fn default_cache() -> Result<PathBuf> {
    let xdg = std::env::var_os("XDG_CACHE_HOME").map(PathBuf::from).filter(|p| p.is_absolute());
    let home = || std::env::var_os("HOME").map(PathBuf::from).filter(|p| p.is_absolute()).map(|h| h.join(".cache"));
    let base =
        xdg.or_else(home).context("no cache directory: neither XDG_CACHE_HOME nor HOME is set; give --cache DIR")?;
    Ok(base.join("lmoe").join("features"))
}

/// One frame's backbone features, cached on disk under the backbone's hash, the frame's
/// hash and the view size, so later runs and sweeps skip the backbone.
fn vision_features(
    engine: &Engine,
    bb: &Backbone,
    pixels: &lmoe_data::Pixels,
    (h, w): (usize, usize),
    cache: &Path,
) -> Result<Tensor> {
    let (bytes, kind) = match pixels {
        lmoe_data::Pixels::Png(b) => (*b, ""),
        lmoe_data::Pixels::Rgb(b) => (b.as_slice(), "-rgb"),
    };
    let key = xxhash_rust::xxh3::xxh3_64(bytes);
    let size = bb.config.vision_config.image_size;
    let path = cache.join(format!("{:016x}", bb.content_hash)).join(format!("{key:016x}{kind}-{size}.safetensors"));
    if let Ok(t) = candle_core::safetensors::load(&path, &Device::Cpu) {
        if let Some(v) = t.get("vision_hidden") {
            return Ok(v.clone());
        }
    }
    let pixels = match pixels {
        lmoe_data::Pixels::Png(png) => {
            let img = image::load_from_memory(png).context("decoding a frame")?.to_rgb8();
            let (w, h) = img.dimensions();
            engine.preprocess(&FrameRef::rgb(img.as_raw(), w as usize, h as usize))?
        }
        lmoe_data::Pixels::Rgb(rgb) => engine.preprocess(&FrameRef::rgb(rgb, w, h))?,
    };
    let pv = Tensor::from_vec(pixels, (lmoe_model::N_VIEWS, 3, size, size), &bb.device)?;
    let v = bb.vision_hidden(&pv)?.to_device(&Device::Cpu)?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating the feature cache {}", dir.display()))?;
    }
    let tensors = HashMap::from([("vision_hidden".to_string(), v.clone())]);
    write_atomically(&path, |tmp| {
        candle_core::safetensors::save(&tensors, tmp)
            .map_err(|e| lmoe_model::ModelError::File { path: tmp.to_path_buf(), reason: e.to_string() })
    })
    .context("writing the feature cache")?;
    Ok(v)
}

/// Chunks of `horizon` actions from each frame of each episode (past the end, the last
/// action repeated, as Diffusion Policy pads), with that frame's features and state, and
/// the features of the episode's task or of `instruction` for every episode.
#[allow(clippy::too_many_arguments)]
pub(super) fn items(
    ds: &lmoe_data::Dataset,
    episodes: &[usize],
    instruction: Option<&str>,
    c: &PolicyConfig,
    engine: &Engine,
    bb: &Backbone,
    cache: &Path,
    bar: &indicatif::ProgressBar,
) -> Result<Vec<Item>> {
    let mut text: HashMap<String, Tensor> = HashMap::new();
    let mut out = Vec::new();
    for &e in episodes {
        let ep = &ds.episodes[e];
        let task = instruction.unwrap_or(&ep.task);
        let th = match text.get(task) {
            Some(t) => t.clone(),
            None => {
                let ids = bb.tokenizer.encode(task).with_context(|| format!("episode {}'s instruction", ep.index))?;
                let t = bb.text_hidden(&ids)?.to_device(&Device::Cpu)?;
                text.insert(task.to_string(), t.clone());
                t
            }
        };
        let n = ep.frames.len();
        let images = ds.episode_pixels(e).with_context(|| format!("episode {}'s frames", ep.index))?;
        for (t, px) in images.iter().enumerate() {
            let vh = vision_features(engine, bb, px, ds.image_hw, cache)
                .with_context(|| format!("episode {} frame {t}", ep.index))?;
            let actions = (0..c.horizon).flat_map(|k| ep.frames[(t + k).min(n - 1)].action.iter().copied()).collect();
            out.push(Item { vision_hidden: vh, text_hidden: th.clone(), proprio: ep.frames[t].state.clone(), actions });
            bar.inc(1);
        }
    }
    Ok(out)
}
