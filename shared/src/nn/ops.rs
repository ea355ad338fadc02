//! Matrix products and elementwise kernels. Everything is row-major f32.

/// `c = alpha * op(a) * op(b) + beta * c` with `op(a)`: m x k and `op(b)`: k x n.
/// `a_t`: `a` is stored k x m (use its transpose); `b_t`: `b` is stored n x k.
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn sgemm(m: usize, n: usize, k: usize, alpha: f32, a: &[f32], a_t: bool, b: &[f32], b_t: bool, beta: f32, c: &mut [f32]) {
    debug_assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n, "sgemm: buffer too small");
    if m == 0 || n == 0 {
        return;
    }
    let (rsa, csa) = if a_t { (1, m as isize) } else { (k as isize, 1) };
    let (rsb, csb) = if b_t { (1, k as isize) } else { (n as isize, 1) };
    if k == 0 {
        c[..m * n].iter_mut().for_each(|x| *x *= beta);
        return;
    }
    if super::amx::enabled() {
        return super::amx::gemm(m, n, k, alpha, a, a_t, b, b_t, beta, c);
    }
    // SAFETY: the asserted buffer sizes cover every element addressed by these strides.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            beta != 0.0,
            a.as_ptr(),
            csa,
            rsa,
            b.as_ptr(),
            csb,
            rsb,
            beta,
            alpha,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Grow-only buffer resize: allocates on first use, then reuses the memory.
#[inline]
pub fn ensure(buf: &mut Vec<f32>, n: usize) {
    if buf.len() != n {
        buf.resize(n, 0.0);
    }
}

/// `grads[range] = sum of shard_grads[..][range]`: the gradients that the threads of a sharded
/// pass computed, each over its part of the batch, summed in parallel chunks on the current
/// rayon pool.
pub fn sum_shard_grads(grads: &mut [f32], shard_grads: &[Vec<f32>], range: std::ops::Range<usize>) {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 16;
    let start = range.start;
    grads[range].par_chunks_mut(CHUNK).enumerate().for_each(|(ci, g)| {
        let (off, len) = (start + ci * CHUNK, g.len());
        g.copy_from_slice(&shard_grads[0][off..off + len]);
        for sg in &shard_grads[1..] {
            g.iter_mut().zip(&sg[off..off + len]).for_each(|(a, b)| *a += b);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testdata::naive_product;

    #[test]
    fn sgemm_matches_naive_for_all_transposes() {
        let (m, n, k) = (7, 5, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        for a_t in [false, true] {
            for b_t in [false, true] {
                let want = naive_product(m, n, k, &a, a_t, &b, b_t, |x| x as f64);
                let mut c = vec![1.0; m * n];
                sgemm(m, n, k, 2.0, &a, a_t, &b, b_t, 0.5, &mut c);
                for (x, w) in c.iter().zip(&want) {
                    assert!((*x as f64 - (2.0 * w + 0.5)).abs() < 1e-5, "{a_t} {b_t}: {x} vs {}", 2.0 * w + 0.5);
                }
            }
        }
    }
}
