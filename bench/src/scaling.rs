//! How the step cost grows: with DDIM steps (expected linear, slope one denoiser step),
//! with the number of experts (expected flat: only the top-1 expert runs), with frame size
//! (transport flat, preprocessing linear in pixels) and with robots sharing one server.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::results::{PreprocessRow, RobotsRow, Scaling};
use candle_core::Device;
use lmoe_model::{Backbone, Engine, FrameRef, Policy, PolicyConfig, Preprocessor};

use crate::util::{median, run_robots, spawn_lmoe, start_server, ModelSize};

fn time_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..runs)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

/// Least-squares slope and intercept.
fn fit(xs: &[f64], ys: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
    let sxy: f64 = xs.iter().zip(ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = xs.iter().map(|x| (x - mx) * (x - mx)).sum();
    let b = sxy / sxx.max(1e-12);
    (b, my - b * mx)
}

/// The DDIM loop at `size` for several step counts and expert counts.
pub fn ddim_and_experts(size: ModelSize, runs: usize) -> Result<Scaling, String> {
    let dev = Device::Cpu;
    let (bsize, base) = (size, size.policy());
    let backbone = Arc::new(Backbone::synthetic(bsize, 0, &dev).map_err(|e| e.to_string())?);
    let engine = Engine::new(backbone.clone(), 4);
    let max = backbone.tokenizer.max_tokens();
    let z = vec![0.1f32; base.lcvr.d_model];
    let proprio = vec![0.0f32; base.proprio_dim];
    let noise = lmoe_model::engine::noise_from_seed(0, base.horizon * base.action_dim);
    let loop_ms = |cfg: PolicyConfig| -> Result<f64, String> {
        let p = Policy::synthetic(cfg, size.name(), 1, max, &dev).map_err(|e| e.to_string())?;
        let mut err = None;
        let t = dev.with_context(|| {
            time_ms(runs, || {
                if let Err(e) = engine.sample(&p, &z, &proprio, noise.clone(), None) {
                    err = Some(e.to_string());
                }
            })
        });
        err.map_or(Ok(t), Err)
    };
    let steps = [1usize, 2, 5, 10, 20];
    let mut step_ms = Vec::new();
    for &k in &steps {
        let mut c = base.clone();
        c.diffusion.inference_steps = k;
        step_ms.push(loop_ms(c)?);
    }
    let xs: Vec<f64> = steps.iter().map(|&k| k as f64).collect();
    let (slope, icpt) = fit(&xs, &step_ms);
    let experts = [1usize, 2, 4, 8, 16];
    let mut exp_ms = Vec::new();
    for &e in &experts {
        let mut c = base.clone();
        c.moe.experts = e;
        exp_ms.push(loop_ms(c)?);
    }
    println!("DDIM loop at {size} size (median of {runs}):");
    for (k, t) in steps.iter().zip(&step_ms) {
        println!("  {k:>2} steps: {t:8.2} ms");
    }
    println!("  fit: {slope:.2} ms per step + {icpt:.2} ms; one step alone {:.2} ms", step_ms[0]);
    println!("DDIM loop, {} steps, by number of experts (only the top-1 runs):", base.diffusion.inference_steps);
    for (e, t) in experts.iter().zip(&exp_ms) {
        println!("  {e:>2} experts: {t:8.2} ms");
    }
    let spread = exp_ms.iter().cloned().fold(0.0, f64::max) / exp_ms.iter().cloned().fold(f64::INFINITY, f64::min);
    println!("  max / min over expert counts: {spread:.2}x");
    Ok(Scaling {
        size: size.to_string(),
        runs,
        steps: steps.to_vec(),
        loop_ms_by_steps: step_ms,
        slope_ms_per_step: slope,
        intercept_ms: icpt,
        experts: experts.to_vec(),
        loop_ms_by_experts: exp_ms,
        experts_max_over_min: spread,
    })
}

/// Preprocessing time by frame size (in process).
pub fn preprocess_by_size(sizes: &[(u32, u32)], runs: usize) -> Vec<PreprocessRow> {
    let mut pre = Preprocessor::new(224);
    let mut out = Vec::new();
    println!("preprocessing (10 views to 224 x 224) by frame size:");
    for &(w, h) in sizes {
        let frame: Vec<u8> = (0..(w * h * 3) as usize).map(|i| (i * 31 % 251) as u8).collect();
        let fr = FrameRef::rgb(&frame, w as usize, h as usize);
        let t = time_ms(runs, || {
            let _ = pre.run(&fr);
        });
        println!("  {w}x{h}: {t:.2} ms");
        out.push(PreprocessRow { width: w, height: h, megapixels: (w * h) as f64 / 1e6, preprocess_ms: t });
    }
    out
}

/// Robots sharing one tiny-model server: per-robot end-to-end latency and throughput.
pub fn robots(counts: &[usize], seconds: f64) -> Result<Vec<RobotsRow>, String> {
    let ns = format!("benchrobots{}", std::process::id());
    let mut server = start_server(&ns, "tiny", &[])?;
    let mut camera = spawn_lmoe(&["camera", "--namespace", &ns, "--fps", "30"])?;
    std::thread::sleep(Duration::from_millis(500));
    let mut out = Vec::new();
    println!("robots sharing one server (tiny model, {seconds} s each):");
    for &n in counts {
        let mut p50 = Vec::new();
        let mut p99 = Vec::new();
        let mut ok = 0;
        let mut starved = 0;
        for r in run_robots(&ns, n, seconds, |_| Vec::new())? {
            ok += r.ok;
            starved += r.starved_ticks;
            let e2e = r.stage("end to end")?;
            p50.push(e2e.p50);
            p99.push(e2e.p99);
        }
        let (m50, m99) = (median(p50), p99.iter().cloned().fold(0.0, f64::max));
        println!(
            "  {n} robots: end-to-end p50 {m50:.2} ms (median over robots), p99 {m99:.2} ms (worst robot), {:.1} chunks/s in all, {starved} dry ticks",
            ok as f64 / seconds
        );
        out.push(RobotsRow {
            robots: n,
            e2e_p50_ms: m50,
            e2e_p99_ms: m99,
            chunks_per_s: ok as f64 / seconds,
            starved_ticks: starved,
        });
    }
    camera.stop(Duration::from_secs(5));
    server.stop(Duration::from_secs(5));
    Ok(out)
}
