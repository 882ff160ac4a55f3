//! LayerNorm and RMSNorm over the last dimension, one parallel task per ~16 K values.

use rayon::prelude::*;

use super::math::{dot, sum_lanes};

/// LayerNorm of each `d`-wide row: two-pass mean and variance (as PyTorch), over lanes.
#[inline(always)]
fn layer_norm_body(x: &[f32], y: &mut [f32], d: usize, w: &[f32], b: &[f32], eps: f32) {
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let mean = sum_lanes(xr) / d as f32;
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = v - mean;
        }
        let var = dot(yr, yr) / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for ((o, &g), &bb) in yr.iter_mut().zip(w).zip(b) {
            *o = (*o * inv).mul_add(g, bb);
        }
    }
}

/// RMSNorm of each `d`-wide row: `x * rsqrt(mean(x^2) + eps) * w`.
#[inline(always)]
fn rms_norm_body(x: &[f32], y: &mut [f32], d: usize, w: &[f32], eps: f32) {
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let ms = dot(xr, xr) / d as f32;
        let inv = 1.0 / (ms + eps).sqrt();
        for ((o, &v), &g) in yr.iter_mut().zip(xr).zip(w) {
            *o = v * inv * g;
        }
    }
}

multiversion!(fn layer_norm_rows(x: &[f32], y: &mut [f32], d: usize, w: &[f32], b: &[f32], eps: f32) => layer_norm_body);
multiversion!(fn rms_norm_rows(x: &[f32], y: &mut [f32], d: usize, w: &[f32], eps: f32) => rms_norm_body);

/// Rows per parallel task: about 16 K values.
fn norm_chunk(d: usize) -> usize {
    d * (16_384 / d.max(1)).max(1)
}

/// LayerNorm over the last dimension of `x` (rows of `d`), weight `w`, bias `b`.
///
/// # Panics
/// If `x` is not whole rows of `d`, or `w` or `b` is not `d` long.
pub fn layer_norm(x: &[f32], d: usize, w: &[f32], b: &[f32], eps: f32) -> Vec<f32> {
    assert!(d > 0 && x.len().is_multiple_of(d), "x is rows of d");
    assert!(w.len() == d && b.len() == d, "w and b have d values");
    let mut y = vec![0f32; x.len()];
    let c = norm_chunk(d);
    y.par_chunks_mut(c).zip(x.par_chunks(c)).for_each(|(y, x)| layer_norm_rows(x, y, d, w, b, eps));
    y
}

/// RMSNorm over the last dimension of `x` (rows of `d`), weight `w`.
///
/// # Panics
/// If `x` is not whole rows of `d`, or `w` is not `d` long.
pub fn rms_norm(x: &[f32], d: usize, w: &[f32], eps: f32) -> Vec<f32> {
    assert!(d > 0 && x.len().is_multiple_of(d), "x is rows of d");
    assert_eq!(w.len(), d, "w has d values");
    let mut y = vec![0f32; x.len()];
    let c = norm_chunk(d);
    y.par_chunks_mut(c).zip(x.par_chunks(c)).for_each(|(y, x)| rms_norm_rows(x, y, d, w, eps));
    y
}

/// Rows' statistics for the backward passes: `(mean, 1 / sqrt(var + eps))` of a LayerNorm
/// row, or `(0, 1 / sqrt(mean(x^2) + eps))` of an RMSNorm row.
#[inline(always)]
fn row_stats(xr: &[f32], eps: f32, centred: bool) -> (f32, f32) {
    let d = xr.len() as f32;
    if centred {
        let mean = sum_lanes(xr) / d;
        let var = xr.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / d;
        (mean, 1.0 / (var + eps).sqrt())
    } else {
        (0.0, 1.0 / (dot(xr, xr) / d + eps).sqrt())
    }
}

/// One block of rows of a norm's backward pass: `dx` for the rows, and the block's partial
/// `dw` (`sum g * xhat`) and `db` (`sum g`). With `xhat = (x - mean) * inv` and
/// `h = g * w`: LayerNorm `dx = inv * (h - mean(h) - xhat * mean(h * xhat))`, RMSNorm
/// (mean 0, no centring) `dx = inv * (h - xhat * mean(h * xhat))`.
#[inline(always)]
fn backward_body(x: &[f32], g: &[f32], dx: &mut [f32], w: &[f32], eps: f32, centred: bool) -> (Vec<f64>, Vec<f64>) {
    let d = w.len();
    // dw and db in f64: a batch sums thousands of rows into each, and a bias gradient is
    // often a small difference of large terms.
    let (mut dw, mut db) = (vec![0f64; d], vec![0f64; d]);
    for ((xr, gr), dr) in x.chunks_exact(d).zip(g.chunks_exact(d)).zip(dx.chunks_exact_mut(d)) {
        let (mean, inv) = row_stats(xr, eps, centred);
        let (mut sum_h, mut sum_hx) = (0f32, 0f32);
        for i in 0..d {
            let xhat = (xr[i] - mean) * inv;
            let h = gr[i] * w[i];
            sum_h += h;
            sum_hx += h * xhat;
            dw[i] += (gr[i] * xhat) as f64;
            db[i] += gr[i] as f64;
        }
        let (mh, mhx) = (if centred { sum_h / d as f32 } else { 0.0 }, sum_hx / d as f32);
        for i in 0..d {
            let xhat = (xr[i] - mean) * inv;
            dr[i] = inv * (gr[i] * w[i] - mh - xhat * mhx);
        }
    }
    (dw, db)
}

multiversion!(fn backward_rows(x: &[f32], g: &[f32], dx: &mut [f32], w: &[f32], eps: f32, centred: bool) -> (Vec<f64>, Vec<f64>) => backward_body);

/// The gradients of [`layer_norm`] (`centred`) or [`rms_norm`] with respect to `x`, `w`
/// and (LayerNorm) `b`, from `g`, the gradient of the output: `(dx, dw, db)`. The rows are
/// split into parallel blocks whose partial `dw`, `db` are summed.
///
/// # Panics
/// If `x` and `g` are not the same whole rows of `d = w.len()`.
pub fn norm_backward(x: &[f32], g: &[f32], w: &[f32], eps: f32, centred: bool) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let d = w.len();
    assert!(d > 0 && x.len().is_multiple_of(d) && g.len() == x.len(), "x and g are rows of d");
    let mut dx = vec![0f32; x.len()];
    let c = norm_chunk(d);
    let parts: Vec<(Vec<f64>, Vec<f64>)> = dx
        .par_chunks_mut(c)
        .zip(x.par_chunks(c).zip(g.par_chunks(c)))
        .map(|(dx, (x, g))| backward_rows(x, g, dx, w, eps, centred))
        .collect();
    let (mut dw, mut db) = (vec![0f64; d], vec![0f64; d]);
    for (pw, pb) in parts {
        for i in 0..d {
            dw[i] += pw[i];
            db[i] += pb[i];
        }
    }
    let f32s = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
    (dx, f32s(dw), f32s(db))
}

#[cfg(test)]
mod norm_tests {
    use super::*;

    #[test]
    fn norms_match_their_definitions_in_f64() {
        let mut rng = crate::rng::SeededRng::new(5);
        for d in [7usize, 16, 33, 768] {
            let rows = 5;
            let x: Vec<f32> = rng.normals(rows * d).iter().map(|v| v * 3.0 + 1.5).collect();
            let w = rng.normals(d);
            let b = rng.normals(d);
            let ln = layer_norm(&x, d, &w, &b, 1e-5);
            let rms = rms_norm(&x, d, &w, 1e-6);
            for r in 0..rows {
                let xr: Vec<f64> = x[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
                let m = xr.iter().sum::<f64>() / d as f64;
                let var = xr.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / d as f64;
                let ms = xr.iter().map(|v| v * v).sum::<f64>() / d as f64;
                for i in 0..d {
                    let want_ln = (xr[i] - m) / (var + 1e-5).sqrt() * w[i] as f64 + b[i] as f64;
                    let want_rms = xr[i] / (ms + 1e-6).sqrt() * w[i] as f64;
                    assert!((ln[r * d + i] as f64 - want_ln).abs() < 1e-5, "ln d={d} r={r} i={i}");
                    assert!((rms[r * d + i] as f64 - want_rms).abs() < 1e-5, "rms d={d} r={r} i={i}");
                }
            }
        }
    }

    #[test]
    fn norm_backward_matches_finite_differences_in_f64() {
        let mut rng = crate::rng::SeededRng::new(9);
        for (d, centred) in [(7usize, true), (33, true), (16, false), (48, false)] {
            let rows = 3;
            let eps = 1e-5f32;
            let x: Vec<f32> = rng.normals(rows * d).iter().map(|v| v * 2.0 + 0.5).collect();
            let w = rng.normals(d);
            let g = rng.normals(rows * d);
            let (dx, dw, db) = norm_backward(&x, &g, &w, eps, centred);
            // loss = sum g * y, in f64, with y = norm(x) * w (+ b).
            let loss = |x: &[f64], w: &[f64], b: &[f64]| -> f64 {
                let mut l = 0.0;
                for r in 0..rows {
                    let xr = &x[r * d..(r + 1) * d];
                    let m = if centred { xr.iter().sum::<f64>() / d as f64 } else { 0.0 };
                    let v = xr.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / d as f64;
                    for i in 0..d {
                        l += g[r * d + i] as f64 * ((xr[i] - m) / (v + eps as f64).sqrt() * w[i] + b[i]);
                    }
                }
                l
            };
            let (x64, w64): (Vec<f64>, Vec<f64>) =
                (x.iter().map(|&v| v as f64).collect(), w.iter().map(|&v| v as f64).collect());
            let b64 = vec![0.0; d];
            let h = 1e-6;
            let num = |f: &dyn Fn(usize) -> f64, i: usize| (f(i) - loss(&x64, &w64, &b64)) / h;
            for (i, &got) in dx.iter().enumerate() {
                let f = |i: usize| {
                    let mut xp = x64.clone();
                    xp[i] += h;
                    loss(&xp, &w64, &b64)
                };
                assert!((num(&f, i) - got as f64).abs() < 1e-3, "dx d={d} i={i}: {} vs {got}", num(&f, i));
            }
            for i in 0..d {
                let fw = |i: usize| {
                    let mut wp = w64.clone();
                    wp[i] += h;
                    loss(&x64, &wp, &b64)
                };
                let fb = |i: usize| {
                    let mut bp = b64.clone();
                    bp[i] += h;
                    loss(&x64, &w64, &bp)
                };
                assert!((num(&fw, i) - dw[i] as f64).abs() < 1e-3, "dw d={d} i={i}");
                assert!((num(&fb, i) - db[i] as f64).abs() < 1e-3, "db d={d} i={i}");
            }
        }
    }
}
