//! `lmoe-bench model` times one policy step per stage at the default (or
//! tiny) size on a 480 x 640 frame, reports peak RSS, and runs the PyTorch reference's own
//! benchmark in the same invocation when Python with torch is available, so that every
//! speed claim is a ratio measured on the same machine in the same run.

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use lmoe_model::engine::{ImageInput, Noise, StepRequest};
use lmoe_model::{Backbone, Engine, FrameRef, Mode, Policy, Precision, Target};

use crate::results::{Bf16Figures, HeadsFigures, ModelResult, Reference, ReferenceMode, Round, Stage};
use crate::util::{peak_rss_mib, time, ModelSize, ReferenceArgs};

#[derive(clap::Args)]
pub struct ModelArgs {
    /// default (ViT-B/16 + the docs/model.md heads) or tiny.
    #[arg(long, value_parser = crate::util::served_size(), default_value_t = ModelSize::Default)]
    pub size: ModelSize,
    /// Timed runs per stage (after one warm-up).
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// The reference's `bench` runs in the same invocation when `--python` has torch.
    #[command(flatten)]
    pub reference: ReferenceArgs,
    /// The reference's modes to time, each `f32`, `bf16` or `bf16w` (bf16 weights), with
    /// `-compile` for `torch.compile`; the fastest is PyTorch's best mode on this machine.
    #[arg(long, value_delimiter = ',', default_value = "f32,bf16,bf16w-compile")]
    pub reference_modes: Vec<String>,
    /// Also write the figures as JSON here.
    #[arg(long)]
    pub json_out: Option<PathBuf>,
    /// After the full pass, this many more rounds of only the two whole steps that decide the
    /// goal, alternated: lmoe's fastest mode (the reduced backbone with its fastest heads) and
    /// PyTorch's best mode, one ratio per round, so a drift of this machine's speed shows
    /// as a spread instead of a bias (needs the reference).
    #[arg(long, default_value_t = 0)]
    pub rounds: usize,
}

struct Row {
    name: &'static str,
    median: Duration,
    min: Duration,
    /// The stage's matrix-product GFLOP, where it has products.
    gflop: Option<f64>,
}

/// Deterministic test frame: colour gradients and rectangles (like the reference's).
fn synthetic_frame(h: usize, w: usize, seed: u64) -> Vec<u8> {
    let mut rng = lmoe_model::rng::SeededRng::new(seed);
    let mut img = vec![0u8; h * w * 3];
    for y in 0..h {
        for x in 0..w {
            let p = &mut img[(y * w + x) * 3..(y * w + x) * 3 + 3];
            p[0] = (255 * x / w) as u8;
            p[1] = (255 * y / h) as u8;
            p[2] = (255 * (x + y) / (h + w)) as u8;
        }
    }
    for _ in 0..12 {
        let (y0, x0) = ((rng.uniform() * (h - 8) as f64) as usize, (rng.uniform() * (w - 8) as f64) as usize);
        let (hh, ww) = (8 + (rng.uniform() * (h / 3) as f64) as usize, 8 + (rng.uniform() * (w / 3) as f64) as usize);
        let c = [(rng.uniform() * 255.0) as u8, (rng.uniform() * 255.0) as u8, (rng.uniform() * 255.0) as u8];
        for y in y0..(y0 + hh).min(h) {
            for x in x0..(x0 + ww).min(w) {
                img[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
            }
        }
    }
    img
}

pub fn model(a: ModelArgs) -> Result<ModelResult, String> {
    let dev = Device::Cpu;
    let (bsize, cfg) = (a.size, a.size.policy());
    let t_load = Instant::now();
    let mut backbone = std::sync::Arc::new(Backbone::synthetic(bsize, 0, &dev).map_err(|e| e.to_string())?);
    let policy = Policy::synthetic(cfg.clone(), a.size.name(), 1, backbone.tokenizer.max_tokens(), &dev)
        .map_err(|e| e.to_string())?;
    let load = t_load.elapsed();
    let engine = Engine::new(backbone.clone(), 16);
    let (h, w) = (480, 640);
    let frame = synthetic_frame(h, w, 0);
    let fr = FrameRef::rgb(&frame, w, h);
    let instruction = "pick up the red cup and put it on the plate";
    let proprio = vec![0.0f32; cfg.proprio_dim];
    let noise = lmoe_model::engine::noise_from_seed(0, cfg.horizon * cfg.action_dim);
    let s = cfg.backbone.image_size;
    let mut pre = lmoe_model::Preprocessor::new(s);
    let px = pre.run(&fr).map_err(|e| e.to_string())?.pixel_values;
    let ids = backbone.tokenizer.encode(instruction).map_err(|e| e.to_string())?;
    let mut rows = Vec::new();
    let g = crate::flops::StageGflop::of(&cfg, Some(&backbone.config), ids.len(), 1);
    let ddim_gflop = g.denoiser_step * cfg.diffusion.inference_steps as f64;
    let req = StepRequest {
        image: ImageInput::Frame(fr),
        instruction,
        proprio: &proprio,
        noise: Noise::Given(noise.clone()),
        prefix: None,
    };
    engine.step(&policy, &req).map_err(|e| e.to_string())?; // warms the text cache
    dev.with_context(|| -> Result<(), String> {
        let (m, n) = time(a.runs, || pre.run(&fr).map(|v| v.pixel_values.len()));
        rows.push(Row { name: "preprocess (10 views, 480x640)", median: m, min: n, gflop: None });
        let pxt = Tensor::from_slice(&px, (10, 3, s, s), &dev).map_err(|e| e.to_string())?;
        let (m, n) = time(a.runs, || backbone.vision_hidden(&pxt).map(|t| t.dims().to_vec()));
        rows.push(Row { name: "CLIP vision, 10 views batched", median: m, min: n, gflop: Some(g.clip_vision) });
        let (m, n) = time(a.runs, || {
            backbone.tokenizer.encode(instruction).and_then(|i| backbone.text_hidden(&i)).map(|t| t.dims().to_vec())
        });
        rows.push(Row {
            name: "CLIP text (tokenize + forward), uncached",
            median: m,
            min: n,
            gflop: Some(g.clip_text),
        });
        let vh = backbone.vision_hidden(&pxt).map_err(|e| e.to_string())?;
        let th = backbone.text_hidden(&ids).map_err(|e| e.to_string())?;
        let (m, n) = time(a.runs, || policy.heads.lcvr.forward(&vh, &th).map(|(z, _)| z.dims().to_vec()));
        rows.push(Row { name: "LCVR", median: m, min: n, gflop: Some(g.lcvr) });
        let (z, _) = policy.heads.lcvr.forward(&vh, &th).map_err(|e| e.to_string())?;
        let z = lmoe_model::weights::to_vec_f32(&z).map_err(|e| e.to_string())?;
        let mut sv = z.clone();
        sv.extend(policy.heads.normalizer.normalize_proprio(&proprio));
        let svt = Tensor::from_vec(sv, z.len() + proprio.len(), &dev).map_err(|e| e.to_string())?;
        let cond = policy.heads.denoiser.cond_obs(&svt).map_err(|e| e.to_string())?;
        let sample = Tensor::from_slice(&noise, (cfg.horizon, cfg.action_dim), &dev).map_err(|e| e.to_string())?;
        let k0 = policy.ddim.timesteps()[0];
        let (m, n) = time(a.runs, || -> candle_core::Result<Vec<f32>> {
            let (_, xf) = policy.heads.denoiser.forward(&sample, k0, &cond)?;
            let routed = policy.heads.moe.route(&xf).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            routed.out.flatten_all()?.to_vec1::<f32>()
        });
        rows.push(Row {
            name: "one denoiser step (denoiser + gate + 1 expert)",
            median: m,
            min: n,
            gflop: Some(g.denoiser_step),
        });
        let (m, n) = time(a.runs, || engine.sample(&policy, &z, &proprio, noise.clone(), None).map(|r| r.0.len()));
        rows.push(Row { name: "DDIM loop (all steps)", median: m, min: n, gflop: Some(ddim_gflop) });
        Ok(())
    })?;
    let (m, n) = time(a.runs, || engine.step(&policy, &req).map(|o| o.actions.len()));
    rows.push(Row {
        name: "whole step, text cached",
        median: m,
        min: n,
        gflop: Some(g.clip_vision + g.lcvr + ddim_gflop),
    });
    let text_cached = engine.step(&policy, &req).map_err(|e| e.to_string())?.timings.text;
    // Peak RSS of the default path, before the comparisons below allocate their own.
    let peak_rss = peak_rss_mib();
    println!(
        "lmoe model bench: size={} runs={} threads={} (candle CPU pool) backbone=SYNTHETIC seed 0; load {:.1} s",
        a.size,
        a.runs,
        candle_core::utils::get_num_threads(),
        load.as_secs_f64()
    );
    // The f32 product peak in this run, for each stage's fraction of it.
    let peak = crate::train::f32_peak_gflops();
    let fraction = |r: &Row| r.gflop.map(|g| g / r.median.as_secs_f64() / peak);
    println!("{:<48} {:>10} {:>9} {:>9} {:>9}", "stage", "median ms", "min ms", "GFLOP", "% peak");
    for r in &rows {
        let (gf, pc) = match (r.gflop, fraction(r)) {
            (Some(g), Some(p)) => (format!("{g:.3}"), format!("{:.0}%", 100.0 * p)),
            _ => ("-".into(), "-".into()),
        };
        println!(
            "{:<48} {:>10.1} {:>9.1} {:>9} {:>9}",
            r.name,
            r.median.as_secs_f64() * 1e3,
            r.min.as_secs_f64() * 1e3,
            gf,
            pc
        );
    }
    println!(
        "% peak: the stage's matrix products (counted from the configs) over its median time, against the f32 \
         product peak measured in this run: {peak:.1} GFLOP/s (2048^3 through lmoe's gemm kernel, both threads); \
         the rest of a stage's time is its elementwise work (norms, softmax, GELU, RoPE, residuals), small \
         products below the kernel's efficient size, and thread hand-offs"
    );
    println!("{:<48} {:>10.3}", "CLIP text, cached (lookup)", text_cached.as_secs_f64() * 1e3);
    let whole = rows.last().map_or(f64::NAN, |r| r.median.as_secs_f64() * 1e3);
    println!("peak RSS: {peak_rss:.0} MiB");
    // The opt-in bf16 backbone (its best kernel on this CPU): the same backbone converted in place, so the f32
    // figures above are unaffected by its extra memory.
    let vision_f32 = {
        let pxt = Tensor::from_slice(&px, (10, 3, s, s), &dev).map_err(|e| e.to_string())?;
        let f = backbone.vision_hidden(&pxt).map_err(|e| e.to_string())?;
        (pxt, lmoe_model::weights::to_vec_f32(&f).map_err(|e| e.to_string())?)
    };
    drop(engine);
    let bf16 = reduced(&mut backbone, Precision::Bf16, (&policy, &req), &vision_f32, (a.runs, whole))?;
    let int8 = reduced(&mut backbone, Precision::Int8, (&policy, &req), &vision_f32, (a.runs, whole))?;
    let heads = reduced_heads(&backbone, &policy, &req, (&vision_f32.0, &ids, &proprio, &noise), (a.runs, whole))?;
    // The same step on candle's ops alone (a second model built in portable mode): what the
    // kernels give, and the path other devices take. Last, so the peak RSS figures above
    // do not include this second copy.
    let portable = {
        let target = Target::new(&dev, Mode::Portable);
        let bb = std::sync::Arc::new(Backbone::synthetic(bsize, 0, &target).map_err(|e| e.to_string())?);
        let p = Policy::synthetic(cfg.clone(), a.size.name(), 1, bb.tokenizer.max_tokens(), &target)
            .map_err(|e| e.to_string())?;
        let e = Engine::new(bb, 16);
        e.step(&p, &req).map_err(|e| e.to_string())?;
        time(a.runs.min(2), || e.step(&p, &req).map(|o| o.actions.len())).0
    };
    let portable_ms = portable.as_secs_f64() * 1e3;
    println!(
        "{:<48} {:>10.1}   (kernels: {:.2}x faster)",
        "whole step, candle ops only (portable mode)",
        portable_ms,
        portable_ms / whole
    );
    let ours = [
        ("f32", Some(whole)),
        ("bf16", bf16.as_ref().map(|b| b.whole_step_ms)),
        ("int8", int8.as_ref().map(|b| b.whole_step_ms)),
    ];
    let with_heads: Vec<(String, Option<f64>)> =
        heads.iter().map(|h| (format!("{}+{}h", h.backbone, h.heads), Some(h.whole_step_ms))).collect();
    let ours: Vec<(&str, Option<f64>)> =
        ours.into_iter().chain(with_heads.iter().map(|(n, ms)| (n.as_str(), *ms))).collect();
    let modes = reference_modes(&a, &ours)?;
    let fastest_heads = {
        let mut c: Vec<(&str, f64)> = int8.iter().map(|b| ("f32", b.whole_step_ms)).collect();
        c.extend(heads.iter().map(|h| (h.heads.as_str(), h.whole_step_ms)));
        c.into_iter().min_by(|x, y| x.1.total_cmp(&y.1)).map(|(n, _)| n.to_string())
    };
    let rounds = alternated_rounds(&a, &modes, (&backbone, &policy, &req), fastest_heads.as_deref())?;
    let theirs = modes.iter().find(|(m, _)| m.mode == "f32").map(|(m, out)| (m.whole_step_ms, out.clone()));
    let theirs = theirs.and_then(|(t, out)| Some((t?, out)));
    let v = ModelResult {
        size: a.size.to_string(),
        runs: a.runs,
        threads: candle_core::utils::get_num_threads(),
        stages: rows
            .iter()
            .map(|r| Stage {
                name: r.name.into(),
                median_ms: r.median.as_secs_f64() * 1e3,
                gflop: r.gflop,
                fraction_of_peak: fraction(r),
            })
            .collect(),
        f32_peak_gflops: Some(peak),
        text_cached_ms: text_cached.as_secs_f64() * 1e3,
        whole_step_ms: whole,
        whole_step_portable_ms: portable_ms,
        peak_rss_mib: peak_rss,
        bf16,
        int8,
        heads,
        ratio_lmoe_over_pytorch: theirs.as_ref().map(|(t, _)| whole / t),
        reference: theirs.map(|(whole_step_ms, output)| Reference { whole_step_ms, output }),
        reference_modes: modes.into_iter().map(|(m, _)| m).collect(),
        rounds,
    };
    if let Some(p) = &a.json_out {
        let text = serde_json::to_string(&v).map_err(|e| e.to_string())?;
        std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(v)
}

/// The backbone converted in place to `p` (on this CPU's best kernel for it): its vision
/// time, whole step, lowest per-view feature cosine to f32 and peak RSS; `None` (said)
/// where the conversion is refused. In place, so the f32 figures before it are unaffected
/// by the extra packed weights.
fn reduced(
    backbone: &mut std::sync::Arc<Backbone>,
    p: Precision,
    (policy, req): (&Policy, &StepRequest<'_>),
    vision_f32: &(Tensor, Vec<f32>),
    (runs, whole): (usize, f64),
) -> Result<Option<Bf16Figures>, String> {
    let dev = backbone.device.clone();
    match std::sync::Arc::get_mut(backbone).map(|b| b.set_precision(p)) {
        Some(Ok(())) => {}
        Some(Err(e)) => {
            println!("{p} backbone: not run ({e})");
            return Ok(None);
        }
        None => return Err("the backbone is still shared".into()),
    }
    let engine = Engine::new(backbone.clone(), 16);
    engine.step(policy, req).map_err(|e| e.to_string())?;
    let (vis, _) = dev.with_context(|| time(runs, || backbone.vision_hidden(&vision_f32.0).map(|t| t.dims().to_vec())));
    let (step, _) = time(runs, || engine.step(policy, req).map(|o| o.actions.len()));
    let f = backbone.vision_hidden(&vision_f32.0).map_err(|e| e.to_string())?;
    let f = lmoe_model::weights::to_vec_f32(&f).map_err(|e| e.to_string())?;
    let per = f.len() / 10;
    let cos = f
        .chunks(per)
        .zip(vision_f32.1.chunks(per))
        .map(|(a, b)| lmoe_model::kernels::bf16::cosine(a, b))
        .fold(f64::INFINITY, f64::min);
    let (vis, step) = (vis.as_secs_f64() * 1e3, step.as_secs_f64() * 1e3);
    let label = p.to_string();
    println!("{:<48} {:>10.1}", format!("CLIP vision, {label} backbone"), vis);
    println!("{:<48} {:>10.1}   ({:.2}x of f32)", format!("whole step, {label} backbone"), step, step / whole);
    println!("{} vision features: lowest cosine to f32 over the 10 views {cos:.6}", p.name());
    println!("peak RSS with the f32 and {} weights resident: {:.0} MiB", p.name(), peak_rss_mib());
    Ok(Some(Bf16Figures { vision_ms: vis, whole_step_ms: step, min_view_cosine: cos, peak_rss_mib: peak_rss_mib() }))
}

/// The heads at bf16 and at int8 (copies of `policy`) on `backbone` as it now is (the last
/// reduced mode that ran): LCVR, the DDIM loop and the whole step, and the actions' largest
/// deviation from f32 heads on the same backbone, noise and input, in units of each action
/// dimension's range.
fn reduced_heads(
    backbone: &std::sync::Arc<Backbone>,
    policy: &Policy,
    req: &StepRequest<'_>,
    (pxt, ids, proprio, noise): (&Tensor, &[u32], &[f32], &[f32]),
    (runs, whole): (usize, f64),
) -> Result<Vec<HeadsFigures>, String> {
    let engine = Engine::new(backbone.clone(), 16);
    let f32_actions = engine.step(policy, req).map_err(|e| e.to_string())?.actions;
    let range: Vec<f32> = {
        let n = &policy.heads.normalizer;
        let [_, _, lo, hi] = n.buffers();
        lo.iter().zip(&hi).map(|(l, h)| (h - l).max(1e-4)).collect()
    };
    let vh = backbone.vision_hidden(pxt).map_err(|e| e.to_string())?;
    let th = backbone.text_hidden(ids).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for p in [Precision::Bf16, Precision::Int8] {
        let mut heads = policy.clone();
        if let Err(e) = heads.set_heads_precision(p) {
            println!("{p} heads: not run ({e})");
            continue;
        }
        let actions = engine.step(&heads, req).map_err(|e| e.to_string())?.actions;
        let dev = actions
            .iter()
            .zip(&f32_actions)
            .enumerate()
            .map(|(i, (a, b))| f64::from((a - b).abs() / range[i % range.len()]))
            .fold(0.0, f64::max);
        let (lcvr, _) = time(runs, || heads.heads.lcvr.forward(&vh, &th).map(|(z, _)| z.dims().to_vec()));
        let (z, _) = heads.heads.lcvr.forward(&vh, &th).map_err(|e| e.to_string())?;
        let z = lmoe_model::weights::to_vec_f32(&z).map_err(|e| e.to_string())?;
        let (ddim, _) = time(runs, || engine.sample(&heads, &z, proprio, noise.to_vec(), None).map(|r| r.0.len()));
        let (step, _) = time(runs, || engine.step(&heads, req).map(|o| o.actions.len()));
        let (lcvr, ddim, step) = (lcvr.as_secs_f64() * 1e3, ddim.as_secs_f64() * 1e3, step.as_secs_f64() * 1e3);
        let b = backbone.precision().name();
        println!("{:<48} {:>10.1}", format!("LCVR, {} heads", p.name()), lcvr);
        println!("{:<48} {:>10.1}", format!("DDIM loop, {} heads", p.name()), ddim);
        println!(
            "{:<48} {:>10.1}   ({:.2}x of f32)",
            format!("whole step, {b} backbone + {} heads", p.name()),
            step,
            step / whole
        );
        println!(
            "{} heads: largest action deviation from f32 heads (same backbone, noise) {dev:.2e} of the range",
            p.name()
        );
        out.push(HeadsFigures {
            backbone: b.into(),
            heads: p.name().into(),
            lcvr_ms: lcvr,
            ddim_ms: ddim,
            whole_step_ms: step,
            max_action_deviation: dev,
        });
    }
    Ok(out)
}

/// Each of `--reference-modes` as the reference's own `bench` (2 threads) in this
/// invocation: its whole step (absent when it did not run) and output, then a table of
/// each lmoe mode that ran (`ours`: name and whole step) against each, and against the
/// fastest.
fn reference_modes(a: &ModelArgs, ours: &[(&str, Option<f64>)]) -> Result<Vec<(ReferenceMode, String)>, String> {
    let Some(path) = a.reference.script() else { return Ok(vec![]) };
    let mut out = Vec::new();
    for mode in &a.reference_modes {
        let (dtype, compile) = reference_mode(mode)?;
        println!("\nPyTorch reference, mode {mode}, same machine, same invocation:");
        let (ms, text) = reference_step(a, &path, dtype, compile);
        out.push((ReferenceMode { mode: mode.clone(), whole_step_ms: ms }, text));
    }
    println!("\nwhole step, lmoe against each PyTorch mode (same invocation):");
    let head: Vec<String> = ours.iter().map(|(n, _)| format!("{:>22}", format!("lmoe {n} / it"))).collect();
    println!("{:<20} {:>12} {}", "PyTorch mode", "PyTorch ms", head.join(""));
    for (m, _) in &out {
        let Some(t) = m.whole_step_ms else {
            println!("{:<20} {:>12}", m.mode, "did not run");
            continue;
        };
        let cells: Vec<String> = ours
            .iter()
            .map(|(_, ms)| format!("{:>22}", ms.map_or("not run".to_string(), |v| format!("{:.2}", v / t))))
            .collect();
        println!("{:<20} {:>12.1} {}", m.mode, t, cells.join(""));
    }
    let best =
        out.iter().filter_map(|(m, _)| Some((m.mode.as_str(), m.whole_step_ms?))).min_by(|x, y| x.1.total_cmp(&y.1));
    if let Some((mode, t)) = best {
        let ratios: Vec<String> =
            ours.iter().filter_map(|(n, ms)| Some(format!("lmoe {n} / best = {:.2}", (*ms)? / t))).collect();
        println!("PyTorch's best mode here: {mode}, {t:.1} ms; {}", ratios.join(", "));
    }
    Ok(out)
}

/// One run of the reference's own `bench` at `dtype` (with `torch.compile` when `compile`),
/// its output printed: its whole step (absent when it did not run) and its output.
fn reference_step(a: &ModelArgs, path: &std::path::Path, dtype: &str, compile: bool) -> (Option<f64>, String) {
    let runs = a.runs.to_string();
    let mut args = vec!["bench", "--size", a.size.name(), "--dtype", dtype, "--threads", "2", "--runs", &runs];
    if compile {
        args.push("--compile");
    }
    let (ms, text) = match Command::new(&a.reference.python).arg(path).args(&args).output() {
        Ok(o) => {
            let text = String::from_utf8_lossy(&o.stdout).to_string();
            print!("{text}");
            if !o.status.success() {
                println!("reference exited with {}: {}", o.status, String::from_utf8_lossy(&o.stderr));
            }
            let ms = text
                .lines()
                .find(|l| l.starts_with("end-to-end step"))
                .and_then(|l| l.split_whitespace().rev().nth(2)?.parse::<f64>().ok());
            (ms, text)
        }
        Err(e) => {
            println!("reference could not start: {e}");
            (None, String::new())
        }
    };
    (ms, text)
}

/// A `--reference-modes` entry as the reference's `--dtype` and whether it compiles.
fn reference_mode(mode: &str) -> Result<(&str, bool), String> {
    let (dtype, compile) = match mode.strip_suffix("-compile") {
        Some(d) => (d, true),
        None => (mode, false),
    };
    if !["f32", "bf16", "bf16w"].contains(&dtype) {
        return Err(format!("--reference-modes: '{mode}' is not f32, bf16 or bf16w, with or without -compile"));
    }
    Ok((dtype, compile))
}

/// `--rounds`: lmoe's fastest mode (the backbone as it now is, the last reduced one, with
/// `heads`, the fastest heads precision on it) and PyTorch's best mode of `modes`, timed
/// alternately, one ratio per round.
fn alternated_rounds(
    a: &ModelArgs,
    modes: &[(ReferenceMode, String)],
    (backbone, policy, req): (&std::sync::Arc<Backbone>, &Policy, &StepRequest<'_>),
    heads: Option<&str>,
) -> Result<Vec<Round>, String> {
    if a.rounds == 0 {
        return Ok(vec![]);
    }
    let (Some(path), Some(heads)) = (a.reference.script(), heads) else {
        println!("--rounds: no reference or no reduced mode ran; no rounds");
        return Ok(vec![]);
    };
    let best =
        modes.iter().filter_map(|(m, _)| Some((m.mode.as_str(), m.whole_step_ms?))).min_by(|x, y| x.1.total_cmp(&y.1));
    let Some((best, _)) = best else {
        println!("--rounds: no reference mode ran; no rounds");
        return Ok(vec![]);
    };
    let (dtype, compile) = reference_mode(best)?;
    let mut ours = policy.clone();
    ours.set_heads_precision(heads.parse().map_err(|e: lmoe_model::ModelError| e.to_string())?)
        .map_err(|e| e.to_string())?;
    let lmoe_mode = format!("{} backbone + {heads} heads", backbone.precision().name());
    let engine = Engine::new(backbone.clone(), 16);
    engine.step(&ours, req).map_err(|e| e.to_string())?;
    println!("\nAlternated rounds: lmoe {lmoe_mode} against PyTorch {best}, {} rounds, {} runs each", a.rounds, a.runs);
    let mut out = Vec::new();
    for r in 1..=a.rounds {
        let (lmoe, _) = time(a.runs, || engine.step(&ours, req).map(|o| o.actions.len()));
        let lmoe_ms = lmoe.as_secs_f64() * 1e3;
        let (pytorch_ms, _) = reference_step(a, &path, dtype, compile);
        let ratio = pytorch_ms.map(|t| lmoe_ms / t);
        println!(
            "round {r}: lmoe {lmoe_ms:.1} ms, PyTorch {} ms, ratio {}",
            pytorch_ms.map_or("-".into(), |t| format!("{t:.1}")),
            ratio.map_or("-".into(), |x| format!("{x:.2}"))
        );
        out.push(Round { lmoe_mode: lmoe_mode.clone(), pytorch_mode: best.into(), lmoe_ms, pytorch_ms, ratio });
    }
    let mut r: Vec<f64> = out.iter().filter_map(|x| x.ratio).collect();
    r.sort_by(f64::total_cmp);
    if let (Some(lo), Some(hi)) = (r.first(), r.last()) {
        println!("rounds: lmoe {lmoe_mode} / PyTorch {best}: median {:.2}, range {lo:.2}-{hi:.2}", r[r.len() / 2]);
    }
    Ok(out)
}
