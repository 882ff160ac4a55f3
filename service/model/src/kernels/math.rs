//! Shared arithmetic of the kernels: a vectorised `exp`, `erf`, and 16-lane reductions.

/// Dot product with 16 independent lanes (vectorises; order differs from a serial sum).
#[inline(always)]
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (ca, ra) = a.as_chunks::<16>();
    let (cb, rb) = b.as_chunks::<16>();
    for (x, y) in ca.iter().zip(cb) {
        for l in 0..16 {
            acc[l] = x[l].mul_add(y[l], acc[l]);
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s = x.mul_add(*y, s);
    }
    s
}

/// `exp(x)`, Cephes' single-precision polynomial (relative error about 1e-7), written so
/// that it vectorises; `exp_in_place` picks AVX-512 or AVX2 at run time.
#[inline(always)]
pub(super) fn expf_poly(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    let fx = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - fx * 0.693_359_4 - fx * -2.121_944_4e-4;
    let z = r * r;
    let p = ((((1.987_569_1e-4f32 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 0.166_666_65)
        * r
        + 0.5;
    let y = p * z + r + 1.0;
    // 2^fx without a float-to-int cast: `fx` is a small integer, so adding 1.5 * 2^23
    // leaves it in the low mantissa bits (two's complement once the constant's bits are
    // taken away). A saturating `as i32` cast would not vectorise, and this stays
    // defined for NaN.
    let n = (fx + 12_582_912.0).to_bits().wrapping_sub(0x4B40_0000);
    y * f32::from_bits(n.wrapping_add(127) << 23)
}

#[inline(always)]
fn exp_body(xs: &mut [f32]) {
    for x in xs {
        *x = expf_poly(*x);
    }
}

multiversion!(
    /// `x = exp(x)` element-wise.
    pub(crate) fn exp_in_place(xs: &mut [f32]) => exp_body
);

/// Largest value, over 16 independent lanes (a serial fold is one dependency chain).
#[inline(always)]
pub(super) fn max_lanes(xs: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 16];
    let (c, r) = xs.as_chunks::<16>();
    for x in c {
        for l in 0..16 {
            acc[l] = acc[l].max(x[l]);
        }
    }
    r.iter().chain(acc.iter()).copied().fold(f32::NEG_INFINITY, f32::max)
}

/// Sum over 16 independent lanes.
#[inline(always)]
pub(super) fn sum_lanes(xs: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (c, r) = xs.as_chunks::<16>();
    for x in c {
        for l in 0..16 {
            acc[l] += x[l];
        }
    }
    acc.iter().sum::<f32>() + r.iter().sum::<f32>()
}

/// erf with |error| < 1.2e-7 (Numerical Recipes' erfc Chebyshev fit), f64 inside.
pub(super) fn erf(x: f32) -> f32 {
    let z = (x as f64).abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    let v = 1.0 - r;
    (if x >= 0.0 { v } else { -v }) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate() {
        for i in -2000..2000 {
            let x = i as f32 * 0.043;
            let (a, b) = (expf_poly(x), x.exp());
            assert!(((a - b) / b).abs() < 3e-7, "exp({x}) = {a} vs {b}");
        }
        assert_eq!(expf_poly(-1e30), expf_poly(-87.3));
        assert!(expf_poly(-87.3) < 1e-37);
    }
}
