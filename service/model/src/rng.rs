//! A small seeded generator, the same everywhere it is used: the server's noise for a
//! request's seed, `lmoe infer --noise-seed`, and the synthetic weight generators.
//! SplitMix64 for uniform bits, Box-Muller for normals; fully specified here so that a
//! seed means the same numbers on every machine and crate version.

/// Deterministic generator of uniform and standard-normal f32 values.
#[derive(Debug, Clone)]
pub struct SeededRng {
    state: u64,
    spare: Option<f32>,
}

impl SeededRng {
    pub fn new(seed: u64) -> Self {
        Self { state: seed ^ 0x6c6d_6f65_5f72_6e67, spare: None }
    }

    /// The generator's whole state (for a trainer's `--resume`).
    pub fn state(&self) -> (u64, Option<f32>) {
        (self.state, self.spare)
    }

    /// A generator continuing from [`state`](Self::state).
    pub fn from_state(state: u64, spare: Option<f32>) -> Self {
        Self { state, spare }
    }

    /// Uniform integer in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.uniform() * n as f64) as usize).min(n.saturating_sub(1))
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in the open interval (0, 1), with 53 bits.
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal.
    pub fn normal(&mut self) -> f32 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare = Some((r * s) as f32);
        (r * c) as f32
    }

    /// `n` standard normals.
    pub fn normals(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.normal()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_numbers_and_roughly_standard() {
        let a = SeededRng::new(7).normals(20_000);
        let b = SeededRng::new(7).normals(20_000);
        assert_eq!(a, b);
        assert_ne!(a, SeededRng::new(8).normals(20_000));
        let mean = a.iter().map(|&v| v as f64).sum::<f64>() / a.len() as f64;
        let var = a.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / a.len() as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }
}
