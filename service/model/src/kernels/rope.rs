//! Rotary position embedding over rows of heads, in the "half" layout candle's `rope` and
//! the reference use: dimensions `i` and `i + hd/2` of a head rotate together.

/// `x` is one or more samples of `(rows, heads * hd)` row-major, row `r` of each sample at
/// position `r`; `cos` and `sin` are `(positions, hd / 2)` with at least `rows` positions.
/// The same f32 expressions as candle's CPU `rope`, so the two agree bit for bit.
///
/// # Panics
/// If `hd` is odd, `x` is not whole samples of `rows * heads * hd`, or the tables are too
/// short.
pub fn rope_rows(x: &[f32], rows: usize, heads: usize, hd: usize, cos: &[f32], sin: &[f32]) -> Vec<f32> {
    assert!(hd.is_multiple_of(2), "head_dim is even");
    let w = heads * hd;
    assert!(rows > 0 && w > 0 && x.len().is_multiple_of(rows * w), "x is samples of rows x heads*hd");
    let half = hd / 2;
    assert!(cos.len() >= rows * half && sin.len() >= rows * half, "a table row per position");
    let mut y = vec![0f32; x.len()];
    for (r, (xr, yr)) in x.chunks_exact(w).zip(y.chunks_exact_mut(w)).enumerate() {
        let p = r % rows;
        let (c, s) = (&cos[p * half..(p + 1) * half], &sin[p * half..(p + 1) * half]);
        for (xh, yh) in xr.chunks_exact(hd).zip(yr.chunks_exact_mut(hd)) {
            for i in 0..half {
                let (a, b) = (xh[i], xh[i + half]);
                yh[i] = a * c[i] - b * s[i];
                yh[i + half] = a * s[i] + b * c[i];
            }
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotates_each_pair_by_its_position_angle() {
        let (rows, heads, hd) = (3, 2, 4);
        let x: Vec<f32> = (0..rows * heads * hd).map(|i| i as f32 * 0.25 - 1.0).collect();
        let angle = |p: usize, i: usize| p as f32 * 0.3 + i as f32;
        let cos: Vec<f32> = (0..rows * 2).map(|j| angle(j / 2, j % 2).cos()).collect();
        let sin: Vec<f32> = (0..rows * 2).map(|j| angle(j / 2, j % 2).sin()).collect();
        let y = rope_rows(&x, rows, heads, hd, &cos, &sin);
        for r in 0..rows {
            for h in 0..heads {
                for i in 0..2 {
                    let o = r * heads * hd + h * hd;
                    let (a, b) = (x[o + i], x[o + i + 2]);
                    let t = angle(r, i);
                    assert!((y[o + i] - (a * t.cos() - b * t.sin())).abs() < 1e-6);
                    assert!((y[o + i + 2] - (a * t.sin() + b * t.cos())).abs() < 1e-6);
                }
            }
        }
        // Rotation keeps each pair's length.
        let n = |v: &[f32]| v.iter().map(|a| a * a).sum::<f32>();
        assert!((n(&x) - n(&y)).abs() < 1e-3);
    }
}
