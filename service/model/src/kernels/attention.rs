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

/// `dst (m x n) = alpha * dst + beta * lhs (m x k) * rhs (k x n)`, each matrix given by a
/// pointer and its (column, row) strides: one single-threaded `gemm` call.
///
/// # Safety
/// Every element the strides reach for these sizes lies inside its allocation; `dst` is
/// not read or written by anyone else meanwhile.
#[allow(clippy::too_many_arguments)]
unsafe fn mm(
    (m, n, k): (usize, usize, usize),
    dst: (*mut f32, usize, usize),
    lhs: (*const f32, usize, usize),
    rhs: (*const f32, usize, usize),
    alpha: f32,
    beta: f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.0,
            dst.1 as isize,
            dst.2 as isize,
            alpha != 0.0,
            lhs.0,
            lhs.1 as isize,
            lhs.2 as isize,
            rhs.0,
            rhs.1 as isize,
            rhs.2 as isize,
            alpha,
            beta,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// The shape of one attention call.
#[derive(Debug, Clone, Copy)]
pub struct AttentionDims {
    pub batch: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub sq: usize,
    pub sk: usize,
    pub hd: usize,
    pub scale: f32,
    pub causal: bool,
}

/// Where one input's gradient goes: buffer `buf` of the output list, in `layout`.
#[derive(Debug, Clone, Copy)]
pub struct GradOut {
    pub buf: usize,
    pub layout: HeadLayout,
}

/// The gradients of [`attention`] with q, k and v read in place (their layouts, as the
/// forward reads them) and `(dq, dk, dv)` added into zero-initialised `outs` at `targets`:
/// inputs that are column blocks of one packed projection (`[q | k | v]`, `[k | v]`) get
/// their gradients in one packed buffer, with no copies in or out. `g` is contiguous
/// `(batch, sq, heads * hd)`. The probabilities are recomputed (not stored by the forward
/// pass); with `P = softmax(S)`, `dP = g v^T`, `dS = P * (dP - rowsum(P * dP))`:
/// `dq = scale dS k`, `dk = scale dS^T q`, `dv = P^T g`, summed over the query heads of a
/// kv head. One parallel task per (batch, kv head), which owns its dk and dv blocks (and
/// its query heads' dq blocks).
///
/// # Panics
/// If `kv_heads` does not divide `heads`, a layout does not fit its slice or buffer, or
/// two targets overlap in one buffer.
pub fn attention_backward_into(
    q: (&[f32], HeadLayout),
    k: (&[f32], HeadLayout),
    v: (&[f32], HeadLayout),
    g: &[f32],
    outs: &mut [Vec<f32>],
    targets: [GradOut; 3],
    d: AttentionDims,
) {
    let AttentionDims { batch, heads, kv_heads, sq, sk, hd, scale, causal } = d;
    assert!(kv_heads > 0 && heads.is_multiple_of(kv_heads), "kv_heads divides heads");
    let wq = heads * hd;
    assert!(g.len() == batch * sq * wq, "g is (batch, sq, heads * hd)");
    assert!(q.1.fits(q.0.len(), batch, heads, sq, hd), "q layout inside q");
    assert!(k.1.fits(k.0.len(), batch, kv_heads, sk, hd), "k layout inside k");
    assert!(v.1.fits(v.0.len(), batch, kv_heads, sk, hd), "v layout inside v");
    let shapes = [(heads, sq), (kv_heads, sk), (kv_heads, sk)];
    for (t, (h, rows)) in targets.iter().zip(shapes) {
        assert!(
            t.buf < outs.len() && t.layout.fits(outs[t.buf].len(), batch, h, rows, hd),
            "a target inside its buffer"
        );
    }
    for i in 0..3 {
        for j in i + 1..3 {
            let (a, b) = (targets[i], targets[j]);
            let disjoint = a.layout.offset + shapes[i].0 * hd <= b.layout.offset
                || b.layout.offset + shapes[j].0 * hd <= a.layout.offset;
            assert!(a.buf != b.buf || (a.layout.row_stride == b.layout.row_stride && disjoint), "targets overlap");
        }
    }
    let ptrs: Vec<SendPtr> = outs.iter_mut().map(|o| SendPtr(o.as_mut_ptr())).collect();
    let rep = heads / kv_heads;
    let [tq, tk, tv] = targets;
    let at = |l: &HeadLayout, b: usize, h: usize| l.offset + b * l.batch_stride + h * l.head_stride;
    (0..batch * kv_heads).into_par_iter().for_each_init(
        || (vec![0f32; sq * sk], vec![0f32; sq * sk]),
        |(p, dp), task| {
            let (b, kh) = (task / kv_heads, task % kv_heads);
            let (ko, vo) = (at(&k.1, b, kh), at(&v.1, b, kh));
            let (dko, dvo) = (at(&tk.layout, b, kh), at(&tv.layout, b, kh));
            let (dq, dk, dv) = (&ptrs[tq.buf], &ptrs[tk.buf], &ptrs[tv.buf]);
            for h in kh * rep..(kh + 1) * rep {
                let (qo, dqo, go) = (at(&q.1, b, h), at(&tq.layout, b, h), b * sq * wq + h * hd);
                // SAFETY (every call below): the blocks addressed are inside q, k, v, g and
                // the output buffers (the layouts fit them, asserted above); dq's (b, h)
                // block and dk's, dv's (b, kh) blocks belong to this task alone, and no two
                // targets overlap; p and dp are the task's own sq x sk buffers.
                // SAFETY: as for the first block of this group: the same buffers and layouts.
                unsafe {
                    mm(
                        (sq, sk, hd),
                        (p.as_mut_ptr(), 1, sk),
                        (q.0.as_ptr().add(qo), 1, q.1.row_stride),
                        (k.0.as_ptr().add(ko), k.1.row_stride, 1),
                        0.0,
                        scale,
                    );
                }
                softmax_rows(p, sk, causal);
                // SAFETY: as for the first block of this group: the same buffers and layouts.
                unsafe {
                    mm(
                        (sq, sk, hd),
                        (dp.as_mut_ptr(), 1, sk),
                        (g.as_ptr().add(go), 1, wq),
                        (v.0.as_ptr().add(vo), v.1.row_stride, 1),
                        0.0,
                        1.0,
                    );
                }
                super::softmax::softmax_rows_backward_in_place(p, dp, sk);
                // SAFETY: as for the first block of this group: the same buffers and layouts.
                unsafe {
                    mm(
                        (sq, hd, sk),
                        (dq.0.add(dqo), 1, tq.layout.row_stride),
                        (dp.as_ptr(), 1, sk),
                        (k.0.as_ptr().add(ko), 1, k.1.row_stride),
                        0.0,
                        scale,
                    );
                    mm(
                        (sk, hd, sq),
                        (dk.0.add(dko), 1, tk.layout.row_stride),
                        (dp.as_ptr(), sk, 1),
                        (q.0.as_ptr().add(qo), 1, q.1.row_stride),
                        1.0,
                        scale,
                    );
                    mm(
                        (sk, hd, sq),
                        (dv.0.add(dvo), 1, tv.layout.row_stride),
                        (p.as_ptr(), sk, 1),
                        (g.as_ptr().add(go), 1, wq),
                        1.0,
                        1.0,
                    );
                }
            }
        },
    );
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

    /// The gradients of [`attention`] for contiguous `q (batch, sq, heads * hd)` and
    /// `k`, `v (batch, sk, kv_heads * hd)`, from `g`, the gradient of its output: `(dq, dk, dv)`
    /// in the same layouts ([`attention_backward_into`] with one buffer per input).
    ///
    /// # Panics
    /// If `kv_heads` does not divide `heads` or a slice has the wrong length.
    #[allow(clippy::too_many_arguments)]
    fn attention_backward(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        g: &[f32],
        batch: usize,
        heads: usize,
        kv_heads: usize,
        sq: usize,
        sk: usize,
        hd: usize,
        scale: f32,
        causal: bool,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (wq, wk) = (heads * hd, kv_heads * hd);
        assert!(q.len() == batch * sq * wq && g.len() == q.len(), "q and g are (batch, sq, heads * hd)");
        assert!(k.len() == batch * sk * wk && v.len() == k.len(), "k and v are (batch, sk, kv_heads * hd)");
        let lay =
            |rows: usize, w: usize| HeadLayout { offset: 0, batch_stride: rows * w, head_stride: hd, row_stride: w };
        let (ql, kl) = (lay(sq, wq), lay(sk, wk));
        let mut outs = [vec![0f32; q.len()], vec![0f32; k.len()], vec![0f32; v.len()]];
        let targets = [GradOut { buf: 0, layout: ql }, GradOut { buf: 1, layout: kl }, GradOut { buf: 2, layout: kl }];
        let dims = AttentionDims { batch, heads, kv_heads, sq, sk, hd, scale, causal };
        attention_backward_into((q, ql), (k, kl), (v, kl), g, &mut outs, targets, dims);
        let [dq, dk, dv] = outs;
        (dq, dk, dv)
    }

    /// The packed case the differentiable mode uses: q, k and v as column blocks of one
    /// `[q | k | v]` buffer, their gradients into one packed buffer, equal the gradients
    /// into separate buffers.
    #[test]
    fn packed_inputs_and_targets_equal_separate_buffers() {
        let mut rng = crate::rng::SeededRng::new(8);
        let (b, h, s, hd) = (2, 3, 5, 4);
        let d = h * hd;
        let qkv = rng.normals(b * s * 3 * d);
        let g = rng.normals(b * s * d);
        let part =
            |c: usize| -> Vec<f32> { qkv.chunks_exact(3 * d).flat_map(|r| r[c * d..(c + 1) * d].to_vec()).collect() };
        let (q, k, v) = (part(0), part(1), part(2));
        let (dq, dk, dv) = attention_backward(&q, &k, &v, &g, b, h, h, s, s, hd, 0.5, true);
        let lay = |offset| HeadLayout { offset, batch_stride: s * 3 * d, head_stride: hd, row_stride: 3 * d };
        let mut outs = vec![vec![0f32; qkv.len()]];
        let targets = [0, d, 2 * d].map(|o| GradOut { buf: 0, layout: lay(o) });
        let dims = AttentionDims { batch: b, heads: h, kv_heads: h, sq: s, sk: s, hd, scale: 0.5, causal: true };
        attention_backward_into((&qkv, lay(0)), (&qkv, lay(d)), (&qkv, lay(2 * d)), &g, &mut outs, targets, dims);
        let packed: Vec<f32> = dq
            .chunks_exact(d)
            .zip(dk.chunks_exact(d))
            .zip(dv.chunks_exact(d))
            .flat_map(|((a, b), c)| [a, b, c].concat())
            .collect();
        assert_eq!(outs[0], packed, "packed gradients differ from separate ones");
    }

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

    /// `sum g * attention(q, k, v)` in f64, for rows laid out `(batch, s, heads * hd)`.
    #[allow(clippy::too_many_arguments)]
    fn loss64(
        q: &[f64],
        k: &[f64],
        v: &[f64],
        g: &[f32],
        dims: (usize, usize, usize, usize, usize, usize),
        causal: bool,
    ) -> f64 {
        let (b, h, kvh, sq, sk, hd) = dims;
        let (wq, wk, rep) = (h * hd, kvh * hd, h / kvh);
        let mut l = 0.0;
        for bi in 0..b {
            for hi in 0..h {
                let kh = hi / rep;
                for i in 0..sq {
                    let valid = if causal { (i + 1).min(sk) } else { sk };
                    let s: Vec<f64> = (0..valid)
                        .map(|j| {
                            (0..hd)
                                .map(|d| {
                                    q[bi * sq * wq + i * wq + hi * hd + d] * k[bi * sk * wk + j * wk + kh * hd + d]
                                })
                                .sum::<f64>()
                                / (hd as f64).sqrt()
                        })
                        .collect();
                    let m = s.iter().cloned().fold(f64::MIN, f64::max);
                    let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
                    for d in 0..hd {
                        let o: f64 =
                            (0..valid).map(|j| (s[j] - m).exp() / z * v[bi * sk * wk + j * wk + kh * hd + d]).sum();
                        l += g[bi * sq * wq + i * wq + hi * hd + d] as f64 * o;
                    }
                }
            }
        }
        l
    }

    #[test]
    fn attention_backward_matches_finite_differences_with_gqa_and_causal_mask() {
        let mut rng = crate::rng::SeededRng::new(21);
        for (b, h, kvh, sq, sk, hd, causal) in [(2, 4, 2, 5, 5, 4, true), (1, 2, 1, 3, 7, 8, false)] {
            let (q, k, v) =
                (rng.normals(b * sq * h * hd), rng.normals(b * sk * kvh * hd), rng.normals(b * sk * kvh * hd));
            let g = rng.normals(q.len());
            let dims = (b, h, kvh, sq, sk, hd);
            let (dq, dk, dv) =
                attention_backward(&q, &k, &v, &g, b, h, kvh, sq, sk, hd, 1.0 / (hd as f32).sqrt(), causal);
            let f64s = |x: &[f32]| x.iter().map(|&a| a as f64).collect::<Vec<f64>>();
            let (q64, k64, v64) = (f64s(&q), f64s(&k), f64s(&v));
            let base = loss64(&q64, &k64, &v64, &g, dims, causal);
            let eps = 1e-6;
            for (which, grad) in [(0, &dq), (1, &dk), (2, &dv)] {
                for i in 0..grad.len() {
                    let (mut qp, mut kp, mut vp) = (q64.clone(), k64.clone(), v64.clone());
                    [&mut qp, &mut kp, &mut vp][which][i] += eps;
                    let num = (loss64(&qp, &kp, &vp, &g, dims, causal) - base) / eps;
                    assert!((num - grad[i] as f64).abs() < 1e-3, "input {which} index {i}: {num} vs {}", grad[i]);
                }
            }
        }
    }
}
