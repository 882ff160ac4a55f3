//! The world's own seeded generator (SplitMix64): scenes, routes and seeds derived from
//! one another, the same on every platform.

/// SplitMix64 (Steele, Lea and Flood 2014).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` with 53 bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    pub fn coin(&mut self) -> bool {
        self.next_u64() >> 63 == 1
    }
}

/// A seed derived from `seed` and a stream name and index: independent streams
/// (scenes, expert routes, policy noise) from one user seed.
pub fn derive(seed: u64, stream: &str, index: u64) -> u64 {
    let mut h = Rng::new(seed ^ 0x6C6D_6F65_5349_4D00);
    let mut acc = h.next_u64();
    for b in stream.bytes().chain(index.to_le_bytes()) {
        acc = Rng::new(acc ^ b as u64).next_u64();
    }
    acc
}
