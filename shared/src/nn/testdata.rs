//! Seeded uniform random vectors for tests and synthetic benchmark inputs.

use rand::{Rng, SeedableRng};

/// `n` values uniform in `(-scale, scale)`, reproducible from `seed`.
pub fn randn(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| r.random_range(-scale..scale)).collect()
}
