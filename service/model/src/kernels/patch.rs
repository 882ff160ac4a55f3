//! The ViT's patch unfolding: pixel values `(B, C, S, S)` to rows of patches
//! `(B * G * G, C * P * P)`, `G = S / P`, each row one patch's channels, then its rows,
//! then its columns (the order of the patch convolution's weight). A copy of `P` contiguous
//! floats at a time, one image per parallel task.

use rayon::prelude::*;

/// Unfold `x` (B, C, S, S) row-major into `P`-pixel patches, (B G G, C P P).
///
/// # Panics
/// If `x` is not `b * c * s * s` values or `p` does not divide `s`.
pub fn patchify(x: &[f32], (b, c, s): (usize, usize, usize), p: usize) -> Vec<f32> {
    assert_eq!(x.len(), b * c * s * s, "x is (b, c, s, s)");
    assert!(p > 0 && s.is_multiple_of(p), "the patch size divides the image size");
    let g = s / p;
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(c * s * s).zip(x.par_chunks(c * s * s)).for_each(|(o, img)| {
        for (patch, row) in o.chunks_exact_mut(c * p * p).enumerate() {
            let (gy, gx) = (patch / g, patch % g);
            for ch in 0..c {
                for py in 0..p {
                    let src = &img[(ch * s + gy * p + py) * s + gx * p..][..p];
                    row[(ch * p + py) * p..][..p].copy_from_slice(src);
                }
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_row_is_one_patch_channel_then_row_then_column() {
        let (b, c, s, p) = (2usize, 3usize, 8usize, 4usize);
        let x: Vec<f32> = (0..b * c * s * s).map(|i| i as f32).collect();
        let y = patchify(&x, (b, c, s), p);
        let g = s / p;
        for bi in 0..b {
            for gy in 0..g {
                for gx in 0..g {
                    let row = &y[((bi * g + gy) * g + gx) * c * p * p..][..c * p * p];
                    for ch in 0..c {
                        for py in 0..p {
                            for px in 0..p {
                                let want = x[((bi * c + ch) * s + gy * p + py) * s + gx * p + px];
                                assert_eq!(row[(ch * p + py) * p + px], want);
                            }
                        }
                    }
                }
            }
        }
    }
}
