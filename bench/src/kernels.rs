//! `lmoe-bench kernels`: each of lmoe's CPU kernels at the model's own shapes, through its
//! layer in [`Mode::Kernel`], against the same layer in [`Mode::Portable`] (candle's ops)
//! on the same weights and input, in the same run. A kernel that stops paying for itself
//! shows up here as a ratio below 1, long before it moves the whole step. The bf16
//! products follow, each kernel this CPU runs against the f32 kernel on the same shapes.

use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use lmoe_model::nn::{Act, Attention, Cols, LayerNorm, Linear, Mode, RmsNorm, Rope, Target};
use lmoe_model::rng::SeededRng;
use lmoe_model::weights::{HostTensors, Weights};

#[derive(clap::Args)]
pub struct KernelArgs {
    /// Timed runs per kernel and mode (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// Also write the rows as JSON here.
    #[arg(long)]
    pub json_out: Option<std::path::PathBuf>,
}

/// One kernel's figures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct KernelRow {
    pub kernel: String,
    pub shape: String,
    pub kernel_ms: f64,
    /// The baseline's time: the same layer in portable mode, or for a bf16 product the f32
    /// kernel ([`KernelRow::baseline`]).
    pub portable_ms: f64,
    /// `portable_ms / kernel_ms`: how many times faster the kernel is.
    pub speedup: f64,
    /// What `portable_ms` timed: `portable` or `f32 kernel`.
    pub baseline: &'static str,
}

fn median(runs: usize, mut f: impl FnMut() -> candle_core::Result<Tensor>) -> Result<Duration, String> {
    f().map_err(|e| e.to_string())?;
    let mut v = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        std::hint::black_box(f().map_err(|e| e.to_string())?);
        v.push(t.elapsed());
    }
    v.sort();
    Ok(v[v.len() / 2])
}

fn random(rng: &mut SeededRng, shape: &[usize]) -> Vec<f32> {
    rng.normals(shape.iter().product())
}

/// The same random tensors for both modes.
fn weights(seed: u64, tensors: &[(&str, Vec<usize>)], mode: Mode) -> Weights {
    let mut rng = SeededRng::new(seed);
    let t = tensors.iter().map(|(n, s)| (n.to_string(), (s.clone(), random(&mut rng, s)))).collect();
    Weights::from_host(HostTensors { tensors: t }, Target::new(&Device::Cpu, mode))
}

/// Time `build(mode)`'s forward in both modes on input `x`.
fn row<L: Sync>(
    kernel: &str,
    shape: String,
    runs: usize,
    build: impl Fn(Mode) -> Result<L, String>,
    forward: impl Fn(&L) -> candle_core::Result<Tensor> + Sync,
) -> Result<KernelRow, String> {
    let k = build(Mode::Kernel)?;
    let p = build(Mode::Portable)?;
    let (tk, tp) =
        Device::Cpu.with_context(|| Ok::<_, String>((median(runs, || forward(&k))?, median(runs, || forward(&p))?)))?;
    let (kernel_ms, portable_ms) = (tk.as_secs_f64() * 1e3, tp.as_secs_f64() * 1e3);
    Ok(KernelRow {
        kernel: kernel.to_string(),
        shape,
        kernel_ms,
        portable_ms,
        speedup: portable_ms / kernel_ms,
        baseline: "portable",
    })
}

fn input(seed: u64, shape: &[usize]) -> Result<Tensor, String> {
    Tensor::from_vec(random(&mut SeededRng::new(seed), shape), shape, &Device::Cpu).map_err(|e| e.to_string())
}

pub fn kernels(a: &KernelArgs) -> Result<Vec<KernelRow>, String> {
    let e = |e: lmoe_model::ModelError| e.to_string();
    let mut rows = Vec::new();
    // Linear layers: CLIP's fc1 over 10 views (many rows, gemm) and a denoiser FFN (16
    // rows, the weight-streaming tiles).
    for (name, r, k, n, act) in [
        ("linear + QuickGELU (CLIP fc1)", 10 * 197, 768, 3072, Act::QuickGelu),
        ("linear + GELU (denoiser linear1)", 16, 512, 2048, Act::GeluErf),
        ("linear (LCVR o_proj)", 212, 512, 512, Act::None),
    ] {
        let x = input(1, &[r, k])?;
        let build = |m| {
            let vb = weights(2, &[("weight", vec![n, k]), ("bias", vec![n])], m);
            Linear::new(&vb, n, k, true).map_err(e)
        };
        rows.push(row(name, format!("{r}x{k} -> {n}"), a.runs, build, |l: &Linear| l.forward_act(&x, act))?);
    }
    // Attention: CLIP vision self-attention over packed qkv (10 views x 12 heads) and
    // LCVR's grouped-query attention (8 query heads on 2 kv heads).
    let qkv = input(3, &[10, 197, 3 * 768])?;
    rows.push(row(
        "attention (CLIP vision, packed qkv)",
        "10 x 12 heads x 197 x 64".into(),
        a.runs,
        |m| Ok(Attention::new(12, 12, 64, m)),
        |at: &Attention| at.forward(Cols::new(&qkv, 0), Cols::new(&qkv, 768), Cols::new(&qkv, 1536), false),
    )?);
    let (q, kv) = (input(4, &[212, 512])?, input(5, &[212, 256])?);
    rows.push(row(
        "attention (LCVR, grouped-query)",
        "8 q / 2 kv heads x 212 x 64".into(),
        a.runs,
        |m| Ok(Attention::new(8, 2, 64, m)),
        |at: &Attention| at.forward(Cols::new(&q, 0), Cols::new(&kv, 0), Cols::new(&kv, 128), false),
    )?);
    let causal = input(6, &[16, 3 * 512])?;
    rows.push(row(
        "attention (denoiser, causal)",
        "8 heads x 16 x 64".into(),
        a.runs,
        |m| Ok(Attention::new(8, 8, 64, m)),
        |at: &Attention| at.forward(Cols::new(&causal, 0), Cols::new(&causal, 512), Cols::new(&causal, 1024), true),
    )?);
    // Norms and RoPE.
    let xv = input(7, &[10, 197, 768])?;
    rows.push(row(
        "layer norm (CLIP)",
        "1970 x 768".into(),
        a.runs,
        |m| LayerNorm::new(&weights(8, &[("weight", vec![768]), ("bias", vec![768])], m), 768, 1e-5).map_err(e),
        |l: &LayerNorm| l.forward(&xv),
    )?);
    rows.push(row(
        "RMS norm (LCVR)",
        "212 x 512".into(),
        a.runs,
        |m| RmsNorm::new(&weights(9, &[("weight", vec![512])], m), 512, 1e-6).map_err(e),
        |l: &RmsNorm| l.forward(&q),
    )?);
    rows.push(row(
        "RoPE (LCVR queries)",
        "212 x 8 heads x 64".into(),
        a.runs,
        |m| Rope::new(64, 300, 10_000.0, &Target::new(&Device::Cpu, m)).map_err(e),
        |r: &Rope| r.forward(&q, 8),
    )?);
    rows.extend(bf16_rows(a.runs)?);
    rows.extend(int8_rows(a.runs)?);
    println!("host: {}", crate::util::host_label());
    println!("lmoe kernel bench: each kernel's layer in kernel mode against the same layer on candle's ops");
    println!("(portable mode), same weights and input, median of {} runs; bf16 rows against the f32 kernel", a.runs);
    println!("{:<38} {:<28} {:>10} {:>12} {:>8}", "kernel", "shape", "kernel ms", "portable ms", "speedup");
    for r in &rows {
        println!("{:<38} {:<28} {:>10.3} {:>12.3} {:>7.2}x", r.kernel, r.shape, r.kernel_ms, r.portable_ms, r.speedup);
    }
    if let Some(p) = &a.json_out {
        let text = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
        std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(rows)
}

/// The products of one CLIP ViT-B/16 block over 10 views (rows, k, n): the reduced
/// kernels are timed on each.
const CLIP_PRODUCTS: [(&str, usize, usize, usize); 4] = [
    ("CLIP qkv", 10 * 197, 768, 2304),
    ("CLIP out", 10 * 197, 768, 768),
    ("CLIP fc1", 10 * 197, 768, 3072),
    ("CLIP fc2", 10 * 197, 3072, 768),
];

/// Each bf16 kernel this CPU runs on a CLIP block's products (10 views), against the f32
/// kernel on the same input and weight (`x W^T`, no bias or activation).
fn bf16_rows(runs: usize) -> Result<Vec<KernelRow>, String> {
    use lmoe_model::kernels::bf16::{matmul_with, Bf16Kernel, PackedBf16};
    let kernels = Bf16Kernel::ALL.into_iter().filter(|k| k.available()).collect::<Vec<_>>();
    reduced_rows(
        runs,
        "bf16",
        &kernels,
        PackedBf16::pack,
        |k| k.name(),
        |kernel, x, r, k, p| matmul_with(*kernel, x, r, k, p),
    )
}

/// Each int8 kernel this CPU runs (but the scalar one) on the same products, quantizing the
/// activations included, against the f32 kernel.
fn int8_rows(runs: usize) -> Result<Vec<KernelRow>, String> {
    use lmoe_model::kernels::int8::{matmul_with, Int8Kernel, PackedInt8};
    let kernels = Int8Kernel::ALL.into_iter().filter(|k| k.available() && *k != Int8Kernel::Scalar).collect::<Vec<_>>();
    reduced_rows(
        runs,
        "int8",
        &kernels,
        PackedInt8::pack,
        |k| k.name(),
        |kernel, x, r, k, p| matmul_with(*kernel, x, r, k, p),
    )
}

/// For each of [`CLIP_PRODUCTS`]: the f32 kernel's time, then each of `kernels` on the weight
/// as `pack` packs it, run by `run`.
fn reduced_rows<K, P>(
    runs: usize,
    what_kind: &str,
    kernels: &[K],
    pack: impl Fn(&[f32], usize, usize) -> P,
    name: impl Fn(&K) -> &'static str,
    run: impl Fn(&K, &[f32], usize, usize, &P) -> Vec<f32>,
) -> Result<Vec<KernelRow>, String> {
    let time = |f: &mut dyn FnMut() -> Vec<f32>| crate::util::time(runs, f).0.as_secs_f64() * 1e3;
    let mut out = Vec::new();
    for (what, r, k, n) in CLIP_PRODUCTS {
        let mut rng = SeededRng::new(11);
        let (x, w) = (rng.normals(r * k), rng.normals(n * k));
        let f32_ms = time(&mut || lmoe_model::kernels::linear(&x, r, k, &w, n, None, Act::None));
        let packed = pack(&w, n, k);
        for kernel in kernels {
            let ms = time(&mut || run(kernel, &x, r, k, &packed));
            out.push(KernelRow {
                kernel: format!("{what_kind} x W^T, {} ({what})", name(kernel)),
                shape: format!("{r}x{k} -> {n}"),
                kernel_ms: ms,
                portable_ms: f32_ms,
                speedup: f32_ms / ms,
                baseline: "f32 kernel",
            });
        }
    }
    Ok(out)
}
