//! Success rates with their uncertainty: Wilson score intervals, a paired bootstrap for the
//! difference of two methods evaluated on the same scenes and noise, and a two-level one
//! that also resamples the training seeds.

use crate::rng::Rng;

/// The Wilson score interval of `k` successes in `n` trials at z (1.96 for 95%).
pub fn wilson(k: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / (1.0 + z2 / n);
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// The mean of `a - b` over paired trials (1 = success) and its percentile bootstrap
/// interval (`resamples` draws of the pairs, seeded), at coverage `1 - alpha`.
pub fn paired_bootstrap(a: &[bool], b: &[bool], resamples: usize, alpha: f64, seed: u64) -> (f64, f64, f64) {
    assert_eq!(a.len(), b.len(), "paired outcomes must have the same length");
    let n = a.len();
    if n == 0 {
        return (0.0, 0.0, 0.0);
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(&x, &y)| x as u8 as f64 - y as u8 as f64).collect();
    let mean = d.iter().sum::<f64>() / n as f64;
    let mut rng = Rng::new(seed);
    let means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| d[(rng.next_u64() % n as u64) as usize]).sum::<f64>() / n as f64)
        .collect();
    let (lo, hi) = percentile_interval(means, alpha);
    (mean, lo, hi)
}

/// The `alpha / 2` and `1 - alpha / 2` percentiles of bootstrap draws.
fn percentile_interval(mut draws: Vec<f64>, alpha: f64) -> (f64, f64) {
    draws.sort_by(f64::total_cmp);
    let last = draws.len() - 1;
    let at = |q: f64| draws[((q * last as f64).round() as usize).min(last)];
    (at(alpha / 2.0), at(1.0 - alpha / 2.0))
}

/// The difference of two methods over several training seeds, each seed with its own
/// paired trials (`seeds[s]` holds seed `s`'s `(a, b)` outcomes): the mean over seeds of
/// each seed's mean `a - b`, and its two-level percentile bootstrap interval. Each of the
/// `resamples` draws picks as many seeds as there are, with replacement, then within each
/// picked seed as many of its pairs, with replacement; so the interval covers how much a
/// result changes with the training seed as well as with the episodes. Seeded; coverage
/// `1 - alpha`.
pub fn seed_bootstrap(seeds: &[Vec<(bool, bool)>], resamples: usize, alpha: f64, seed: u64) -> (f64, f64, f64) {
    let d: Vec<Vec<f64>> = seeds
        .iter()
        .filter(|s| !s.is_empty())
        .map(|s| s.iter().map(|&(x, y)| x as u8 as f64 - y as u8 as f64).collect())
        .collect();
    if d.is_empty() {
        return (0.0, 0.0, 0.0);
    }
    let mean_of = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let mean = d.iter().map(|s| mean_of(s)).sum::<f64>() / d.len() as f64;
    let mut rng = Rng::new(seed);
    let mut pick = |n: usize| (rng.next_u64() % n as u64) as usize;
    let means: Vec<f64> = (0..resamples)
        .map(|_| {
            let total: f64 = (0..d.len())
                .map(|_| {
                    let s = &d[pick(d.len())];
                    (0..s.len()).map(|_| s[pick(s.len())]).sum::<f64>() / s.len() as f64
                })
                .sum();
            total / d.len() as f64
        })
        .collect();
    let (lo, hi) = percentile_interval(means, alpha);
    (mean, lo, hi)
}

/// Pearson's correlation of two equally long series; 0 when either is constant.
pub fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    if va == 0.0 || vb == 0.0 {
        0.0
    } else {
        cov / (va * vb).sqrt()
    }
}

/// The population standard deviation.
pub fn std_dev(a: &[f64]) -> f64 {
    let n = a.len() as f64;
    let m = a.iter().sum::<f64>() / n;
    (a.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt()
}

/// Kernel ridge regression's held-out R^2 per target. `k_ff` is the (n x n) kernel of the
/// fitting rows, `k_tf` the (m x n) kernel of the test rows against them (both of centred
/// features), `y_f` (n x t) and `y_t` (m x t) the targets. Solves `(K + lambda I) alpha =
/// y - mean(y)` by Cholesky; `None` when that matrix is not positive definite.
pub fn kernel_ridge_r2(
    k_ff: &[Vec<f64>],
    k_tf: &[Vec<f64>],
    y_f: &[Vec<f64>],
    y_t: &[Vec<f64>],
    lambda: f64,
) -> Option<Vec<f64>> {
    let n = k_ff.len();
    let t = y_f.first().map_or(0, Vec::len);
    let mut a = k_ff.to_vec();
    for (i, row) in a.iter_mut().enumerate() {
        row[i] += lambda;
    }
    let l = cholesky(a)?;
    let mean: Vec<f64> = (0..t).map(|j| y_f.iter().map(|r| r[j]).sum::<f64>() / n as f64).collect();
    let alpha: Vec<Vec<f64>> =
        (0..t).map(|j| cho_solve(&l, &y_f.iter().map(|r| r[j] - mean[j]).collect::<Vec<_>>())).collect();
    Some(
        (0..t)
            .map(|j| {
                let pred: Vec<f64> = k_tf
                    .iter()
                    .map(|row| mean[j] + row.iter().zip(&alpha[j]).map(|(k, a)| k * a).sum::<f64>())
                    .collect();
                let m = y_t.iter().map(|r| r[j]).sum::<f64>() / y_t.len() as f64;
                let sst: f64 = y_t.iter().map(|r| (r[j] - m).powi(2)).sum();
                let sse: f64 = y_t.iter().zip(&pred).map(|(r, p)| (r[j] - p).powi(2)).sum();
                1.0 - sse / sst
            })
            .collect(),
    )
}

/// Lower Cholesky factor of a symmetric positive-definite matrix, or `None`.
fn cholesky(mut a: Vec<Vec<f64>>) -> Option<Vec<Vec<f64>>> {
    for j in 0..a.len() {
        let d = a[j][j] - a[j][..j].iter().map(|v| v * v).sum::<f64>();
        if d <= 0.0 || !d.is_finite() {
            return None;
        }
        a[j][j] = d.sqrt();
        let rj = a[j][..=j].to_vec();
        for row in a.iter_mut().skip(j + 1) {
            let s = row[j] - row[..j].iter().zip(&rj[..j]).map(|(x, y)| x * y).sum::<f64>();
            row[j] = s / rj[j];
        }
    }
    for (i, row) in a.iter_mut().enumerate() {
        row[i + 1..].iter_mut().for_each(|v| *v = 0.0);
    }
    Some(a)
}

/// Solve `L L^T x = b` with `L` from [`cholesky`].
fn cho_solve(l: &[Vec<f64>], b: &[f64]) -> Vec<f64> {
    let n = l.len();
    let mut z = vec![0.0; n];
    for i in 0..n {
        z[i] = (b[i] - l[i][..i].iter().zip(&z[..i]).map(|(a, b)| a * b).sum::<f64>()) / l[i][i];
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        x[i] = (z[i] - (i + 1..n).map(|k| l[k][i] * x[k]).sum::<f64>()) / l[i][i];
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pearson_is_one_for_a_line_minus_one_reversed_and_zero_for_a_constant() {
        let a = [1.0, 2.0, 3.0, 4.0];
        assert!((pearson(&a, &[3.0, 5.0, 7.0, 9.0]) - 1.0).abs() < 1e-12);
        assert!((pearson(&a, &[4.0, 3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        assert_eq!(pearson(&a, &[2.0; 4]), 0.0);
        assert!((std_dev(&a) - 1.25f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn wilson_matches_known_values() {
        // 8 of 10 at 95%: (0.4902, 0.9433) (Wilson 1927; e.g. statsmodels proportion_confint).
        let (lo, hi) = wilson(8, 10, 1.959964);
        assert!((lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson(50, 50, 1.959964);
        assert!((hi - 1.0).abs() < 1e-12 && (lo - 0.9287).abs() < 1e-3, "{lo} {hi}");
    }

    /// Linear features: `x = [y, noise]` per row, kernel `x x^T`.
    fn kernels(rows: &[(Vec<f64>, f64)], fit: usize) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let (f, t) = rows.split_at(fit);
        let mean: Vec<f64> = (0..f[0].0.len()).map(|j| f.iter().map(|r| r.0[j]).sum::<f64>() / fit as f64).collect();
        let c = |r: &[f64]| r.iter().zip(&mean).map(|(a, m)| a - m).collect::<Vec<_>>();
        let fc: Vec<_> = f.iter().map(|r| c(&r.0)).collect();
        let tc: Vec<_> = t.iter().map(|r| c(&r.0)).collect();
        (
            fc.iter().map(|a| fc.iter().map(|b| dot(a, b)).collect()).collect(),
            tc.iter().map(|a| fc.iter().map(|b| dot(a, b)).collect()).collect(),
        )
    }

    #[test]
    fn ridge_recovers_a_linear_target_and_not_noise() {
        let mut rng = Rng::new(3);
        let rows: Vec<(Vec<f64>, f64)> = (0..120)
            .map(|_| {
                let x: Vec<f64> = (0..6).map(|_| rng.range(-1.0, 1.0)).collect();
                let y = 2.0 * x[0] - x[3] + 0.5;
                (x, y)
            })
            .collect();
        let (kff, ktf) = kernels(&rows, 100);
        let yf: Vec<Vec<f64>> = rows[..100].iter().map(|r| vec![r.1, rng.range(0.0, 1.0)]).collect();
        let yt: Vec<Vec<f64>> = rows[100..].iter().map(|r| vec![r.1, rng.range(0.0, 1.0)]).collect();
        let r2 = kernel_ridge_r2(&kff, &ktf, &yf, &yt, 1e-6).expect("positive definite");
        assert!(r2[0] > 0.999, "linear target: {}", r2[0]);
        assert!(r2[1] < 0.2, "noise target: {}", r2[1]);
        // Six features cannot span 100 rows: without a ridge the kernel is singular.
        assert!(kernel_ridge_r2(&kff, &ktf, &yf, &yt, -1.0).is_none());
    }

    #[test]
    fn bootstrap_brackets_the_mean_and_is_zero_for_equal_methods() {
        let a: Vec<bool> = (0..100).map(|i| i % 3 != 0).collect();
        let b: Vec<bool> = (0..100).map(|i| i % 2 == 0).collect();
        let (m, lo, hi) = paired_bootstrap(&a, &b, 2000, 0.05, 7);
        assert!(lo < m && m < hi, "{lo} {m} {hi}");
        assert_eq!(paired_bootstrap(&a, &a, 500, 0.05, 7), (0.0, 0.0, 0.0));
    }

    /// `n` pairs of which the first `wins` have a succeed where b fails, the rest tie.
    fn seed_of(n: usize, wins: usize) -> Vec<(bool, bool)> {
        (0..n).map(|i| (i < wins, false)).collect()
    }

    #[test]
    fn the_seed_bootstrap_widens_the_interval_when_seeds_disagree() {
        // Three seeds: +60, +50 and -10 points (a loses on seed 2's first 10 pairs).
        let mut third = seed_of(100, 0);
        third[..10].iter_mut().for_each(|p| *p = (false, true));
        let seeds = vec![seed_of(100, 60), seed_of(100, 50), third];
        let (m, lo, hi) = seed_bootstrap(&seeds, 4000, 0.05, 7);
        assert!((m - 0.333333).abs() < 1e-5, "{m}");
        // Over the pooled pairs alone the difference looks certain...
        let (a, b): (Vec<bool>, Vec<bool>) = seeds.concat().into_iter().unzip();
        let (_, plo, phi) = paired_bootstrap(&a, &b, 4000, 0.05, 7);
        assert!(plo > 0.2, "{plo}");
        // ...resampling the seeds as well, it is not: one seed in three went the other way.
        assert!(lo < 0.0 && hi > 0.5 && hi - lo > 2.0 * (phi - plo), "{lo} {hi} against {plo} {phi}");
    }

    #[test]
    fn the_seed_bootstrap_is_exact_when_every_seed_agrees_on_every_pair() {
        let seeds = vec![seed_of(40, 40); 5];
        assert_eq!(seed_bootstrap(&seeds, 1000, 0.05, 1), (1.0, 1.0, 1.0));
        assert_eq!(seed_bootstrap(&[], 1000, 0.05, 1), (0.0, 0.0, 0.0));
        // Seeds that agree only on average keep an interval around their mean.
        let seeds = vec![seed_of(50, 20), seed_of(50, 25), seed_of(50, 30)];
        let (m, lo, hi) = seed_bootstrap(&seeds, 4000, 0.05, 3);
        assert!((m - 0.5).abs() < 1e-9 && lo > 0.3 && hi < 0.7 && lo < m && m < hi, "{lo} {m} {hi}");
    }
}
