//! Multi-head softmax attention reading q, k and v in place through [`HeadLayout`]s.

use rayon::prelude::*;

use super::softmax::softmax_rows_in_place as softmax_rows;

/// Where the heads of q, k or v live: element `(b, h, s, d)` is at
/// `offset + b * batch_stride + h * head_stride + s * row_stride + d`.
#[derive(Debug, Clone, Copy)]
pub struct HeadLayout {
    pub offset: usize,
    pub batch_stride: usize,
    pub head_stride: usize,
    pub row_stride: usize,
}

struct SendPtr(*mut f32);
// SAFETY: the pointer is only written through by tasks that own disjoint output elements
// (their own batch and head), and the vector outlives the parallel loop.
unsafe impl Send for SendPtr {}
// SAFETY: as for Send: no two tasks touch the same element.
unsafe impl Sync for SendPtr {}

impl HeadLayout {
    /// Whether every element `(b, h, s, d)` for `b < batch, h < heads, s < rows, d < hd`
    /// lies inside a slice of `len` values.
    pub fn fits(&self, len: usize, batch: usize, heads: usize, rows: usize, hd: usize) -> bool {
        if batch == 0 || heads == 0 || rows == 0 || hd == 0 {
            return true;
        }
        let last = (batch - 1)
            .checked_mul(self.batch_stride)
            .and_then(|a| (heads - 1).checked_mul(self.head_stride).and_then(|b| a.checked_add(b)))
            .and_then(|a| (rows - 1).checked_mul(self.row_stride).and_then(|b| a.checked_add(b)))
            .and_then(|a| a.checked_add(self.offset + hd - 1));
        last.is_some_and(|l| l < len)
    }
}

/// Multi-head attention `softmax(q k^T * scale [+ causal mask]) v`, read in place and
/// written as `(batch, sq, heads * hd)`. Query head `h` uses kv head `h / (heads /
/// kv_heads)` (grouped-query attention when `kv_heads < heads`).
///
/// # Panics
/// If `kv_heads` does not divide `heads`, or a layout reaches outside its slice.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: (&[f32], HeadLayout),
    k: (&[f32], HeadLayout),
    v: (&[f32], HeadLayout),
    batch: usize,
    heads: usize,
    kv_heads: usize,
    sq: usize,
    sk: usize,
    hd: usize,
    scale: f32,
    causal: bool,
) -> Vec<f32> {
    assert!(kv_heads > 0 && heads.is_multiple_of(kv_heads), "kv_heads divides heads");
    assert!(q.1.fits(q.0.len(), batch, heads, sq, hd), "q layout inside q");
    assert!(k.1.fits(k.0.len(), batch, kv_heads, sk, hd), "k layout inside k");
    assert!(v.1.fits(v.0.len(), batch, kv_heads, sk, hd), "v layout inside v");
    let d_out = heads * hd;
    let mut out = vec![0f32; batch * sq * d_out];
    let dst = SendPtr(out.as_mut_ptr());
    let rep = heads / kv_heads;
    (0..batch * heads).into_par_iter().for_each_init(
        || vec![0f32; sq * sk],
        |scores, task| {
            let (b, h) = (task / heads, task % heads);
            let kvh = h / rep;
            let at = |(_, l): (&[f32], HeadLayout), head: usize| l.offset + b * l.batch_stride + head * l.head_stride;
            let (qo, ko, vo) = (at(q, h), at(k, kvh), at(v, kvh));
            // SAFETY: every row gemm reads of q's and k's head blocks is inside q and k
            // (`fits`, asserted above); `scores` is this task's own sq x sk buffer.
            unsafe {
                gemm::gemm(
                    sq,
                    sk,
                    hd,
                    scores.as_mut_ptr(),
                    1,
                    sk as isize,
                    false,
                    q.0.as_ptr().add(qo),
                    1,
                    q.1.row_stride as isize,
                    k.0.as_ptr().add(ko),
                    k.1.row_stride as isize,
                    1,
                    0.0f32,
                    scale,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
            softmax_rows(scores, sk, causal);
            let dst = &dst;
            // SAFETY: v's head block is inside v (checked above); the destination block
            // (b, 0..sq, h*hd..(h+1)*hd) of `out` lies inside it and belongs to this task.
            unsafe {
                gemm::gemm(
                    sq,
                    hd,
                    sk,
                    dst.0.add(b * sq * d_out + h * hd),
                    1,
                    d_out as isize,
                    false,
                    scores.as_ptr(),
                    1,
                    sk as isize,
                    v.0.as_ptr().add(vo),
                    1,
                    v.1.row_stride as isize,
                    0.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        },
    );
    out
}

/// Self-attention over packed `[q | k | v]` rows, `(batch, s, 3 d)`, as produced by one
/// fused projection; scale `1 / sqrt(head_dim)`.
///
/// # Panics
/// If `heads` does not divide `d` or `qkv` is not `batch * s * 3 d` long.
pub fn packed_self_attention(qkv: &[f32], batch: usize, s: usize, d: usize, heads: usize, causal: bool) -> Vec<f32> {
    assert!(heads > 0 && d.is_multiple_of(heads), "heads divides d");
    assert_eq!(qkv.len(), batch * s * 3 * d, "qkv is batch x s x 3d");
    let hd = d / heads;
    let lay = |offset| HeadLayout { offset, batch_stride: s * 3 * d, head_stride: hd, row_stride: 3 * d };
    let scale = (hd as f32).powf(-0.5);
    attention((qkv, lay(0)), (qkv, lay(d)), (qkv, lay(2 * d)), batch, heads, heads, s, s, hd, scale, causal)
}

#[cfg(test)]
mod attn_tests {
    use super::*;

    /// Naive attention over (b, h, s, d) contiguous q, k, v.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        b: usize,
        h: usize,
        kvh: usize,
        sq: usize,
        sk: usize,
        hd: usize,
        causal: bool,
    ) -> Vec<f32> {
        let mut out = vec![0f32; b * sq * h * hd];
        let rep = h / kvh;
        for bi in 0..b {
            for hi in 0..h {
                let kh = hi / rep;
                for i in 0..sq {
                    let lim = if causal { i + 1 } else { sk };
                    let s: Vec<f64> = (0..lim)
                        .map(|j| {
                            (0..hd)
                                .map(|d| {
                                    q[((bi * h + hi) * sq + i) * hd + d] as f64
                                        * k[((bi * kvh + kh) * sk + j) * hd + d] as f64
                                })
                                .sum::<f64>()
                                / (hd as f64).sqrt()
                        })
                        .collect();
                    let m = s.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for d in 0..hd {
                        let o: f64 = (0..lim).map(|j| e[j] / z * v[((bi * kvh + kh) * sk + j) * hd + d] as f64).sum();
                        out[(bi * sq + i) * h * hd + hi * hd + d] = o as f32;
                    }
                }
            }
        }
        out
    }

    #[test]
    fn attention_matches_a_naive_one_with_gqa_and_causal_mask() {
        let mut rng = crate::rng::SeededRng::new(11);
        for (b, h, kvh, sq, sk, hd, causal) in
            [(2, 4, 4, 7, 7, 8, true), (1, 6, 2, 5, 9, 4, false), (3, 2, 1, 11, 11, 16, false)]
        {
            let q = rng.normals(b * h * sq * hd);
            let k = rng.normals(b * kvh * sk * hd);
            let v = rng.normals(b * kvh * sk * hd);
            let lay = |heads: usize, s: usize| HeadLayout {
                offset: 0,
                batch_stride: heads * s * hd,
                head_stride: s * hd,
                row_stride: hd,
            };
            let got = attention(
                (&q, lay(h, sq)),
                (&k, lay(kvh, sk)),
                (&v, lay(kvh, sk)),
                b,
                h,
                kvh,
                sq,
                sk,
                hd,
                1.0 / (hd as f32).sqrt(),
                causal,
            );
            let want = naive(&q, &k, &v, b, h, kvh, sq, sk, hd, causal);
            let d = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(d < 1e-5, "{b} {h} {kvh} {sq} {sk} {hd} {causal}: {d}");
        }
    }
}
