//! Seeded uniform random vectors for tests and synthetic benchmark inputs.

use rand::{Rng, SeedableRng};

/// `n` values uniform in `(-scale, scale)`, reproducible from `seed`.
pub fn randn(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| r.random_range(-scale..scale)).collect()
}

/// `op(a) op(b)` by the definition, in f64 after mapping every input through `value` (the
/// reference of the GEMM tests; `a_t`: `a` stored k x m, `b_t`: `b` stored n x k).
#[allow(clippy::too_many_arguments)]
pub fn naive_product(m: usize, n: usize, k: usize, a: &[f32], a_t: bool, b: &[f32], b_t: bool, value: impl Fn(f32) -> f64) -> Vec<f64> {
    let mut c = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            for p in 0..k {
                let av = if a_t { a[p * m + i] } else { a[i * k + p] };
                let bv = if b_t { b[j * k + p] } else { b[p * n + j] };
                c[i * n + j] += value(av) * value(bv);
            }
        }
    }
    c
}
