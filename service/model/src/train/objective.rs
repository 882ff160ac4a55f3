//! The training objective of docs/model.md section 10 on differentiable tensors, and the MGDA
//! min-norm weights of the gradient modulation. The same arithmetic as the reference's
//! `train_losses` and `min_norm_weights` (`lmoe_reference.py`), term by term.

use std::collections::{BTreeMap, BTreeSet};

use candle_core::{Tensor, D};

/// `log sum exp` over the last dimension, shifted by the (constant) maximum.
fn logsumexp_last(x: &Tensor) -> candle_core::Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    (x.broadcast_sub(&m)?.exp()?.sum_keepdim(D::Minus1)?.log()? + m)?.squeeze(D::Minus1)
}

/// `log p` of the target noise `eps` (L, Da) under one expert's MDN output `out`
/// (L, M(1 + 2 Da), laid out `[alpha | mu (M x Da) | log_sigma (M x Da)]`, docs/model.md
/// section 6): `sum_t logsumexp_m(log_softmax(alpha) + sum_d log N(eps; mu, sigma))` with
/// `sigma = exp(log_sigma) + sigma_min`. A scalar tensor.
pub fn mdn_log_prob(out: &Tensor, eps: &Tensor, m: usize, da: usize, sigma_min: f64) -> candle_core::Result<Tensor> {
    mdn_log_probs(&out.unsqueeze(0)?, &eps.unsqueeze(0)?, m, da, sigma_min)?.squeeze(0)
}

/// [`mdn_log_prob`] of `n` samples at once: `out` (n, L, M(1 + 2 Da)), `eps` (n, L, Da) ->
/// (n,).
pub fn mdn_log_probs(out: &Tensor, eps: &Tensor, m: usize, da: usize, sigma_min: f64) -> candle_core::Result<Tensor> {
    let (n, l, w) = out.dims3()?;
    let rows = n * l;
    let out = out.reshape((rows, w))?;
    let alpha = out.narrow(1, 0, m)?;
    let mu = out.narrow(1, m, m * da)?.reshape((rows, m, da))?;
    let log_sigma = out.narrow(1, m + m * da, m * da)?.reshape((rows, m, da))?;
    let sigma = (log_sigma.exp()? + sigma_min)?;
    let z = eps.reshape((rows, da))?.unsqueeze(1)?.broadcast_sub(&mu)?.div(&sigma)?;
    let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let log_n = (((z.sqr()? * -0.5)? - sigma.log()?)? - half_log_2pi)?.sum(D::Minus1)?; // (nL, M)
    let log_pi = alpha.broadcast_sub(&logsumexp_last(&alpha)?.unsqueeze(1)?)?;
    logsumexp_last(&(log_pi + log_n)?)?.reshape((n, l))?.sum(1)
}

/// The `k` largest entries of `g`, largest first; ties go to the lowest index.
pub fn top_k(g: &[f32], k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..g.len()).collect();
    idx.sort_by(|&a, &b| g[b].total_cmp(&g[a]).then(a.cmp(&b)));
    idx.truncate(k.min(g.len()));
    idx
}

/// One sample's routing and expert likelihoods: its gate probabilities `g` (Ne,), its
/// top-2 set, and `log p_i` for each expert of that set.
#[derive(Debug, Clone)]
pub struct SampleTerms {
    pub gate: Tensor,
    /// [`top_k`]`(gate, 2)`: largest first, ties to the lowest index.
    pub top: Vec<usize>,
    pub log_p: BTreeMap<usize, Tensor>,
}

/// Every loss of section 10 for one batch, as scalar tensors.
#[derive(Debug, Clone)]
pub struct Losses {
    /// `L_mix`: the soft top-2 mixture NLL (the paper's L_MDN), batch mean.
    pub mix: Tensor,
    pub load: Tensor,
    pub importance: Tensor,
    /// `L = L_mix + alpha L_load + beta L_importance`.
    pub total: Tensor,
    /// `L_i` of each active expert (the MGDA tasks).
    pub per_expert: BTreeMap<usize, Tensor>,
    /// The union of the batch's top-2 sets, ascending.
    pub active: Vec<usize>,
    /// `f_i`: the fraction of the batch whose top-1 expert is `i`.
    pub top1_fraction: Vec<f64>,
}

/// Section 10's objective over `batch` with auxiliary weights `alpha` (load) and `beta`
/// (importance).
pub fn losses(batch: &[SampleTerms], alpha: f64, beta: f64) -> candle_core::Result<Losses> {
    let b = batch.len();
    if b == 0 {
        candle_core::bail!("an empty batch has no loss");
    }
    let ne = batch[0].gate.dim(0)?;
    let mut mix_terms = Vec::with_capacity(b);
    let mut gprime: Vec<BTreeMap<usize, Tensor>> = Vec::with_capacity(b);
    let mut f = vec![0f64; ne];
    for s in batch {
        let top_sum = s.top.iter().map(|&i| s.gate.get(i)).collect::<candle_core::Result<Vec<_>>>()?;
        let denom = Tensor::stack(&top_sum, 0)?.sum_all()?;
        let mut gp = BTreeMap::new();
        let mut terms = Vec::with_capacity(s.top.len());
        for &i in &s.top {
            let g = s.gate.get(i)?.div(&denom)?;
            let lp = s.log_p.get(&i).ok_or_else(|| candle_core::Error::Msg(format!("no log p for expert {i}")))?;
            terms.push((g.log()? + lp)?);
            gp.insert(i, g);
        }
        mix_terms.push(logsumexp_last(&Tensor::stack(&terms, 0)?)?.neg()?);
        gprime.push(gp);
        // The set is largest first (`top_k`), so its head is the top-1 expert.
        let top1 = *s.top.first().ok_or_else(|| candle_core::Error::Msg("a sample with no top set".into()))?;
        f[top1] += 1.0 / b as f64;
    }
    let mix = Tensor::stack(&mix_terms, 0)?.mean_all()?;
    let gates = Tensor::stack(&batch.iter().map(|s| s.gate.clone()).collect::<Vec<_>>(), 0)?; // (B, Ne)
    let dev = gates.device();
    let f_t = Tensor::from_vec(f.clone(), ne, dev)?.to_dtype(gates.dtype())?;
    let load = ((f_t * gates.mean(0)?)?.sum_all()? * ne as f64)?;
    let imp = gates.sum(0)?;
    let mean = imp.mean_all()?;
    let var = imp.broadcast_sub(&mean)?.sqr()?.mean_all()?;
    let importance = var.div(&mean.sqr()?)?;
    let aux = ((&load * alpha)? + (&importance * beta)?)?;
    let total = (&mix + &aux)?;
    let active: Vec<usize> =
        batch.iter().flat_map(|s| s.top.iter().copied()).collect::<BTreeSet<_>>().into_iter().collect();
    let mut per_expert = BTreeMap::new();
    for &i in &active {
        let mut nll: Option<Tensor> = None;
        for (s, gp) in batch.iter().zip(&gprime) {
            if let (Some(g), Some(lp)) = (gp.get(&i), s.log_p.get(&i)) {
                let t = (g * lp)?.neg()?;
                nll = Some(match nll {
                    Some(acc) => (acc + t)?,
                    None => t,
                });
            }
        }
        let nll = nll.ok_or_else(|| candle_core::Error::Msg(format!("expert {i} is active in no sample")))?;
        per_expert.insert(i, ((nll / b as f64)? + (&aux / active.len() as f64)?)?);
    }
    Ok(Losses { mix, load, importance, total, per_expert, active, top1_fraction: f })
}

/// MGDA's min-norm weights (Desideri 2012): `argmin over the simplex of a^T G a` for the
/// Gram matrix `gram` (n x n, row-major) of the tasks' gradients. Closed form for two tasks
/// (an even split when the two gradients are equal); beyond, projected gradient descent
/// with step `1 / lambda_max(G)` for `iters` steps, as the reference does.
pub fn min_norm_weights(gram: &[f64], n: usize, iters: usize) -> Vec<f64> {
    assert_eq!(gram.len(), n * n, "gram is n x n");
    match n {
        0 => Vec::new(),
        1 => vec![1.0],
        2 => {
            let (g11, g12, g22) = (gram[0], gram[1], gram[3]);
            let den = g11 - 2.0 * g12 + g22;
            let a0 = if den > 0.0 { ((g22 - g12) / den).clamp(0.0, 1.0) } else { 0.5 };
            vec![a0, 1.0 - a0]
        }
        _ => {
            let mv = |a: &[f64]| -> Vec<f64> { (0..n).map(|i| (0..n).map(|j| gram[i * n + j] * a[j]).sum()).collect() };
            let lr = 1.0 / lambda_max(gram, n).max(1e-30);
            let mut a = vec![1.0 / n as f64; n];
            for _ in 0..iters {
                let ga = mv(&a);
                let y: Vec<f64> = a.iter().zip(&ga).map(|(a, g)| a - lr * g).collect();
                a = project_simplex(&y);
            }
            a
        }
    }
}

/// `a^T G a`.
pub fn quadratic(gram: &[f64], n: usize, a: &[f64]) -> f64 {
    (0..n).map(|i| (0..n).map(|j| a[i] * gram[i * n + j] * a[j]).sum::<f64>()).sum()
}

/// Largest eigenvalue of a symmetric positive semi-definite matrix (power iteration).
fn lambda_max(gram: &[f64], n: usize) -> f64 {
    let mut v = vec![1.0 / (n as f64).sqrt(); n];
    let mut lambda = 0.0;
    for _ in 0..500 {
        let w: Vec<f64> = (0..n).map(|i| (0..n).map(|j| gram[i * n + j] * v[j]).sum()).collect();
        let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm == 0.0 {
            return 0.0;
        }
        lambda = norm;
        v = w.iter().map(|x| x / norm).collect();
    }
    lambda
}

/// Euclidean projection onto the probability simplex (sort-based, Held et al.).
fn project_simplex(y: &[f64]) -> Vec<f64> {
    let mut u = y.to_vec();
    u.sort_by(|a, b| b.total_cmp(a));
    let mut css = 0.0;
    let mut theta = 0.0;
    for (k, &uk) in u.iter().enumerate() {
        css += uk;
        let t = (css - 1.0) / (k + 1) as f64;
        if uk - t > 0.0 {
            theta = t;
        }
    }
    y.iter().map(|v| (v - theta).max(0.0)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn t(v: &[f64], shape: &[usize]) -> Tensor {
        Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
    }

    fn scalar(x: &Tensor) -> f64 {
        x.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    /// The MDN log-likelihood written out with scalars.
    fn naive_log_p(out: &[f64], eps: &[f64], l: usize, m: usize, da: usize, smin: f64) -> f64 {
        let w = m * (1 + 2 * da);
        let lse = |v: &[f64]| {
            let mx = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            mx + v.iter().map(|x| (x - mx).exp()).sum::<f64>().ln()
        };
        (0..l)
            .map(|ti| {
                let row = &out[ti * w..(ti + 1) * w];
                let alpha = &row[..m];
                let la = lse(alpha);
                let per: Vec<f64> = (0..m)
                    .map(|k| {
                        let mut s = alpha[k] - la;
                        for d in 0..da {
                            let mu = row[m + k * da + d];
                            let sig = row[m + m * da + k * da + d].exp() + smin;
                            let z = (eps[ti * da + d] - mu) / sig;
                            s += -0.5 * z * z - sig.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
                        }
                        s
                    })
                    .collect();
                lse(&per)
            })
            .sum()
    }

    #[test]
    fn mdn_log_prob_matches_its_scalar_definition() {
        let (l, m, da) = (3, 2, 2);
        let w = m * (1 + 2 * da);
        let out: Vec<f64> = (0..l * w).map(|i| ((i * 37 % 11) as f64 - 5.0) * 0.13).collect();
        let eps: Vec<f64> = (0..l * da).map(|i| ((i * 17 % 7) as f64 - 3.0) * 0.4).collect();
        let got = scalar(&mdn_log_prob(&t(&out, &[l, w]), &t(&eps, &[l, da]), m, da, 1e-4).unwrap());
        let want = naive_log_p(&out, &eps, l, m, da, 1e-4);
        assert!((got - want).abs() < 1e-10, "{got} vs {want}");
    }

    #[test]
    fn top_k_is_largest_first_with_ties_to_the_lowest_index() {
        assert_eq!(top_k(&[0.1, 0.4, 0.4, 0.1], 2), vec![1, 2]);
        assert_eq!(top_k(&[0.25, 0.25, 0.25, 0.25], 2), vec![0, 1]);
        assert_eq!(top_k(&[0.7, 0.3], 3), vec![0, 1]);
    }

    #[test]
    fn losses_match_their_definitions_and_reach_the_gates() {
        // Three samples, three experts; the gates are variables so gradients can be checked.
        let gates = [[0.5, 0.3, 0.2], [0.1, 0.6, 0.3], [0.2, 0.2, 0.6]];
        let log_p = [[-1.0, -2.0, -3.0], [-0.5, -1.5, -2.5], [-2.0, -0.7, -0.9]];
        let vars: Vec<Var> = gates.iter().map(|g| Var::from_tensor(&t(g, &[3])).unwrap()).collect();
        let batch: Vec<SampleTerms> = vars
            .iter()
            .zip(&gates)
            .zip(&log_p)
            .map(|((v, g), lp)| {
                let top = top_k(&g.map(|x| x as f32), 2);
                let log_p = top.iter().map(|&i| (i, t(&[lp[i]], &[]))).collect();
                SampleTerms { gate: v.as_tensor().clone(), top, log_p }
            })
            .collect();
        let (alpha, beta) = (0.01, 0.02);
        let l = losses(&batch, alpha, beta).unwrap();
        // By hand.
        let tops = [[0, 1], [1, 2], [2, 0]];
        let mut mix = 0.0;
        for b in 0..3 {
            let s: f64 = tops[b].iter().map(|&i| gates[b][i]).sum();
            let terms: Vec<f64> = tops[b].iter().map(|&i| (gates[b][i] / s).ln() + log_p[b][i]).collect();
            let mx = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            mix -= mx + terms.iter().map(|x| (x - mx).exp()).sum::<f64>().ln();
        }
        mix /= 3.0;
        let f = [1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0];
        let p: Vec<f64> = (0..3).map(|i| (0..3).map(|b| gates[b][i]).sum::<f64>() / 3.0).collect();
        let load = 3.0 * (0..3).map(|i| f[i] * p[i]).sum::<f64>();
        let imp: Vec<f64> = (0..3).map(|i| (0..3).map(|b| gates[b][i]).sum::<f64>()).collect();
        let mean = imp.iter().sum::<f64>() / 3.0;
        let importance = imp.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 3.0 / (mean * mean);
        assert!((scalar(&l.mix) - mix).abs() < 1e-12);
        assert!((scalar(&l.load) - load).abs() < 1e-12);
        assert!((scalar(&l.importance) - importance).abs() < 1e-12);
        assert!((scalar(&l.total) - (mix + alpha * load + beta * importance)).abs() < 1e-12);
        assert_eq!(l.active, vec![0, 1, 2]);
        assert_eq!(l.top1_fraction, f.to_vec());
        // L_1: samples 0 and 1 hold expert 1 in their top-2 sets.
        let gp = |b: usize, i: usize| gates[b][i] / tops[b].iter().map(|&j| gates[b][j]).sum::<f64>();
        let want1 =
            (-(gp(0, 1) * log_p[0][1]) - gp(1, 1) * log_p[1][1]) / 3.0 + (alpha * load + beta * importance) / 3.0;
        assert!((scalar(&l.per_expert[&1]) - want1).abs() < 1e-12);
        // The total reaches every gate.
        let grads = l.total.backward().unwrap();
        for v in &vars {
            let g = grads.get(v.as_tensor()).expect("a gradient for every gate");
            let n = scalar(&g.abs().unwrap().sum_all().unwrap());
            assert!(n > 0.0 && n.is_finite(), "{n}");
        }
    }

    fn brute_force(gram: &[f64], n: usize) -> f64 {
        // Every point of a grid on the simplex.
        let steps = 200;
        let mut best = f64::INFINITY;
        let mut a = vec![0usize; n];
        fn rec(k: usize, left: usize, a: &mut Vec<usize>, f: &mut dyn FnMut(&[usize])) {
            if k + 1 == a.len() {
                a[k] = left;
                f(a);
                return;
            }
            for v in 0..=left {
                a[k] = v;
                rec(k + 1, left - v, a, f);
            }
        }
        rec(0, steps, &mut a, &mut |p: &[usize]| {
            let w: Vec<f64> = p.iter().map(|&v| v as f64 / steps as f64).collect();
            best = best.min(quadratic(gram, n, &w));
        });
        best
    }

    #[test]
    fn min_norm_weights_reach_the_simplex_minimum() {
        // Two tasks: closed form, including a corner and equal gradients.
        for gram in [[4.0, 1.0, 1.0, 2.0], [1.0, 2.0, 2.0, 9.0], [3.0, 3.0, 3.0, 3.0]] {
            let a = min_norm_weights(&gram, 2, 0);
            assert!((a[0] + a[1] - 1.0).abs() < 1e-12 && a.iter().all(|&x| x >= 0.0));
            assert!(quadratic(&gram, 2, &a) <= brute_force(&gram, 2) + 1e-12, "{gram:?}: {a:?}");
        }
        // Three and four tasks from explicit gradients: projected gradient to the optimum.
        let grads = [[1.0, 0.2, -0.3], [-0.4, 1.1, 0.1], [0.3, -0.2, 0.9], [0.5, 0.5, 0.5]];
        for n in [3, 4] {
            let gram: Vec<f64> = (0..n * n).map(|k| (0..3).map(|d| grads[k / n][d] * grads[k % n][d]).sum()).collect();
            let a = min_norm_weights(&gram, n, 20_000);
            assert!((a.iter().sum::<f64>() - 1.0).abs() < 1e-9 && a.iter().all(|&x| x >= 0.0));
            let (got, want) = (quadratic(&gram, n, &a), brute_force(&gram, n));
            assert!(got <= want + 1e-9, "n = {n}: {got} > grid minimum {want}");
        }
    }
}
