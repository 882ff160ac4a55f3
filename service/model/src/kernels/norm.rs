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
}
