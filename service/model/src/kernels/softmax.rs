//! Softmax over rows, and its backward pass: the fused op of the differentiable mode
//! (`crate::nn::softmax_last_dim`), where candle's composition (max, subtract, exp, sum,
//! divide, each with its own backward) costs several passes over the scores. The same
//! expression, `exp(x - max) / sum`, with the kernels' vectorised `exp` (relative error
//! about 1e-7, as libm's) and lane-wise reductions.

use rayon::prelude::*;

use super::math::{expf_poly, max_lanes, sum_lanes};

/// Rows per parallel task: about 32 K values each.
fn rows_per_task(n: usize) -> usize {
    (32 * 1024 / n.max(1)).max(1)
}

/// In-place softmax of the first `valid` entries of each `sk`-long row; the rest (masked)
/// become 0. `causal` rows `i` keep `i + 1` entries. (Also the kernel attention's.)
#[inline(always)]
fn in_place_body(scores: &mut [f32], sk: usize, causal: bool) {
    for (i, row) in scores.chunks_exact_mut(sk).enumerate() {
        let valid = if causal { (i + 1).min(sk) } else { sk };
        let m = max_lanes(&row[..valid]);
        for v in &mut row[..valid] {
            *v = expf_poly(*v - m);
        }
        let inv = 1.0 / sum_lanes(&row[..valid]);
        for v in &mut row[..valid] {
            *v *= inv;
        }
        row[valid..].fill(0.0);
    }
}

multiversion!(pub(super) fn softmax_rows_in_place(scores: &mut [f32], sk: usize, causal: bool) => in_place_body);

#[inline(always)]
fn backward_in_place_body(y: &[f32], g: &mut [f32], n: usize) {
    for (gr, yr) in g.chunks_exact_mut(n).zip(y.chunks_exact(n)) {
        let dot = super::math::dot(yr, gr);
        for (d, &yv) in gr.iter_mut().zip(yr) {
            *d = yv * (*d - dot);
        }
    }
}

multiversion!(
    /// [`softmax_rows_backward`] of one block of rows, overwriting the gradient `g` (the
    /// attention backward's `dP` becoming `dS`).
    pub(super) fn softmax_rows_backward_in_place(y: &[f32], g: &mut [f32], n: usize) => backward_in_place_body
);

/// `softmax` of each `n`-long row of `x`.
pub fn softmax_rows(x: &[f32], n: usize) -> Vec<f32> {
    assert!(n > 0 && x.len().is_multiple_of(n), "softmax_rows: {} values are not rows of {n}", x.len());
    let mut y = x.to_vec();
    y.par_chunks_mut(rows_per_task(n) * n).for_each(|rows| softmax_rows_in_place(rows, n, false));
    y
}

/// The gradient of the rows' softmax input from its output `y` and the output's gradient
/// `g`: `dx = y * (g - sum(g * y))` per row.
pub fn softmax_rows_backward(y: &[f32], g: &[f32], n: usize) -> Vec<f32> {
    assert!(n > 0 && y.len().is_multiple_of(n) && g.len() == y.len(), "softmax_rows_backward: mismatched rows of {n}");
    let mut dx = g.to_vec();
    let c = rows_per_task(n) * n;
    dx.par_chunks_mut(c).zip(y.par_chunks(c)).for_each(|(d, yi)| softmax_rows_backward_in_place(yi, d, n));
    dx
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_and_backward_match_their_definitions() {
        let n = 7;
        let x: Vec<f32> = (0..5 * n).map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.4).collect();
        let g: Vec<f32> = (0..5 * n).map(|i| ((i * 13 % 17) as f32 - 8.0) * 0.1).collect();
        let y = softmax_rows(&x, n);
        let dx = softmax_rows_backward(&y, &g, n);
        for r in 0..5 {
            let row = &x[r * n..(r + 1) * n];
            let m = row.iter().cloned().fold(f64::NEG_INFINITY, |a, b| a.max(b as f64));
            let e: Vec<f64> = row.iter().map(|&v| (v as f64 - m).exp()).collect();
            let s: f64 = e.iter().sum();
            let p: Vec<f64> = e.iter().map(|v| v / s).collect();
            // dL/dx_j = sum_i g_i dp_i/dx_j = p_j (g_j - sum_i g_i p_i).
            let dot: f64 = (0..n).map(|i| g[r * n + i] as f64 * p[i]).sum();
            for j in 0..n {
                assert!((y[r * n + j] as f64 - p[j]).abs() < 1e-6);
                assert!((dx[r * n + j] as f64 - p[j] * (g[r * n + j] as f64 - dot)).abs() < 1e-6);
            }
        }
    }
}
