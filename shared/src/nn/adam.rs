//! Adam with bias correction over a range of the flat parameter buffer, and global-norm clipping.

use rayon::prelude::*;
use std::ops::Range;

#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// First and second moments, same layout as the parameters.
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    /// Update count per parameter group (E-step and M-step groups advance separately).
    pub steps: Vec<u64>,
}

impl Adam {
    pub fn new(n_params: usize, groups: usize) -> Self {
        Adam { beta1: 0.9, beta2: 0.999, eps: 1e-8, m: vec![0.0; n_params], v: vec![0.0; n_params], steps: vec![0; groups] }
    }

    /// One bias-corrected Adam update of `params[range]` from `grads[range]`.
    pub fn step(&mut self, group: usize, range: Range<usize>, params: &mut [f32], grads: &[f32], lr: f32) {
        self.steps[group] += 1;
        let t = self.steps[group] as i32;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(t);
        let c2 = 1.0 - b2.powi(t);
        let step = lr / c1;
        let inv_sqrt_c2 = 1.0 / c2.sqrt();
        let (p, g) = (&mut params[range.clone()], &grads[range.clone()]);
        let (m, v) = (&mut self.m[range.clone()], &mut self.v[range]);
        let eps = self.eps;
        // Memory-bound over millions of entries: chunks run on the current rayon pool.
        p.par_chunks_mut(CHUNK).zip(m.par_chunks_mut(CHUNK)).zip(v.par_chunks_mut(CHUNK)).zip(g.par_chunks(CHUNK)).for_each(|(((p, m), v), g)| {
            for i in 0..p.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                p[i] -= step * m[i] / (v[i].sqrt() * inv_sqrt_c2 + eps);
            }
        });
    }
}

const CHUNK: usize = 1 << 16;

/// L2 norm of `grads[range]`.
pub fn grad_norm(grads: &[f32], range: Range<usize>) -> f32 {
    grads[range].par_chunks(CHUNK).map(|c| c.iter().map(|&g| (g as f64) * (g as f64)).sum::<f64>()).sum::<f64>().sqrt() as f32
}

/// Scale `grads[range]` so that its norm is at most `max_norm`; returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut [f32], range: Range<usize>, max_norm: f32) -> f32 {
    let n = grad_norm(grads, range.clone());
    if n > max_norm && n.is_finite() {
        let s = max_norm / n;
        grads[range].par_chunks_mut(CHUNK).for_each(|c| c.iter_mut().for_each(|g| *g *= s));
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_adam_step_moves_each_parameter_by_lr_against_its_gradient_sign() {
        let mut p = vec![1.0f32, -2.0, 0.5];
        let g = vec![0.3f32, -4.0, 0.0];
        let mut a = Adam::new(3, 1);
        a.step(0, 0..3, &mut p, &g, 0.01);
        assert!((p[0] - 0.99).abs() < 1e-6 && (p[1] + 1.99).abs() < 1e-6 && p[2] == 0.5, "{p:?}");
    }

    #[test]
    fn adam_minimises_a_quadratic() {
        let mut p = vec![3.0f32, -2.0];
        let mut a = Adam::new(2, 1);
        for _ in 0..2000 {
            let g: Vec<f32> = p.iter().map(|x| 2.0 * (x - 1.0)).collect();
            a.step(0, 0..2, &mut p, &g, 0.01);
        }
        assert!(p.iter().all(|x| (x - 1.0).abs() < 1e-2), "{p:?}");
    }

    #[test]
    fn clipping_bounds_the_norm() {
        let mut g = vec![3.0f32, 4.0, 100.0];
        let n = clip_grad_norm(&mut g, 0..2, 1.0);
        assert!((n - 5.0).abs() < 1e-6);
        assert!((grad_norm(&g, 0..2) - 1.0).abs() < 1e-6 && g[2] == 100.0);
    }
}
