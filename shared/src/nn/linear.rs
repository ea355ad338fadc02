//! Linear layer `y = x W^T + b` (PyTorch layout: W is out x in) and its backward pass.

use super::amx::{self, PackedB};
use super::kernels::add_colsum;
use super::ops::sgemm;
use super::packed::matmul_bias;
use super::params::ParamLayout;
use std::ops::Range;

#[derive(Clone, Debug)]
pub struct Linear {
    pub inp: usize,
    pub out: usize,
    /// Ranges relative to the owning network's block.
    pub w: Range<usize>,
    pub b: Range<usize>,
}

impl Linear {
    pub fn new(layout: &mut ParamLayout, name: &str, inp: usize, out: usize) -> Self {
        let bound = 1.0 / (inp as f32).sqrt();
        let w = layout.add(&format!("{name}.weight"), &[out, inp], bound);
        let b = layout.add(&format!("{name}.bias"), &[out], bound);
        Linear { inp, out, w, b }
    }

    pub fn flops(&self, rows: usize) -> f64 {
        2.0 * (rows * self.inp * self.out) as f64
    }

    /// `y[rows x out] = x[rows x inp] W^T + b`.
    pub fn forward(&self, p: &[f32], x: &[f32], rows: usize, y: &mut [f32]) {
        let b = &p[self.b.clone()];
        for r in 0..rows {
            y[r * self.out..(r + 1) * self.out].copy_from_slice(b);
        }
        sgemm(rows, self.out, self.inp, 1.0, x, false, &p[self.w.clone()], true, 1.0, y);
    }

    /// Inference: `y = act(x W^T + b)` on `packed`, a buffer of the same layout holding every
    /// weight packed (`params::packed_matrices`), with ReLU if `relu`; rows of `x` are `ldx`
    /// apart. Bias and ReLU are fused into the product; with 50 rows and the planner's
    /// shapes it ran 1.3-1.9x faster than `forward` in isolation (planning, filtering, acting).
    #[allow(clippy::too_many_arguments)]
    pub fn infer(&self, p: &[f32], packed: &[f32], x: &[f32], ldx: usize, rows: usize, relu: bool, y: &mut [f32]) {
        matmul_bias(rows, self.inp, self.out, x, ldx, &packed[self.w.clone()], &p[self.b.clone()], relu, y, self.out);
    }

    /// This layer's weight rounded into bf16 tiles for `infer_tiled` (bf16 products, f32 sums),
    /// or `None` where the tiles do not pay: measured at the planner's shapes on one Sapphire
    /// Rapids core (`examples/infer_shapes.rs`), 50 rows of k = 256 into n = 256 took 0.42x the
    /// f32 panels' time and n = 32 0.78x, but k = 32 took 1.6x and n = 1 1.3x.
    pub fn tiles(&self, p: &[f32]) -> Option<PackedB> {
        (self.inp >= 64 && self.out >= 32).then(|| {
            let mut b = PackedB::default();
            b.pack(self.inp, self.out, &p[self.w.clone()], true);
            b
        })
    }

    /// `infer`, with the product on `tiles` (from `tiles`, a bf16 engine found) where given.
    #[allow(clippy::too_many_arguments)]
    pub fn infer_tiled(&self, p: &[f32], packed: &[f32], tiles: Option<&PackedB>, x: &[f32], ldx: usize, rows: usize, relu: bool, y: &mut [f32]) {
        let Some(b) = tiles else {
            return self.infer(p, packed, x, ldx, rows, relu, y);
        };
        amx::matmul_rows(rows, x, ldx, b, Some(&p[self.b.clone()]), y, self.out);
        if relu {
            y[..rows * self.out].iter_mut().for_each(|v| *v = v.max(0.0));
        }
    }

    /// Accumulate dW, db into `g` (same block layout as `p`); write (or add) dx if requested.
    pub fn backward(&self, p: &[f32], g: &mut [f32], x: &[f32], rows: usize, dy: &[f32], dx: Option<(&mut [f32], bool)>) {
        sgemm(self.out, self.inp, rows, 1.0, dy, true, x, false, 1.0, &mut g[self.w.clone()]);
        add_colsum(dy, rows, self.out, &mut g[self.b.clone()]);
        if let Some((dx, accumulate)) = dx {
            self.backward_input(p, rows, dy, dx, accumulate);
        }
    }

    /// dx = dy W (written, or added if `accumulate`), without the weight gradients: for a
    /// gradient that must reach the input but not this layer's parameters.
    pub fn backward_input(&self, p: &[f32], rows: usize, dy: &[f32], dx: &mut [f32], accumulate: bool) {
        sgemm(rows, self.inp, self.out, 1.0, dy, false, &p[self.w.clone()], false, if accumulate { 1.0 } else { 0.0 }, dx);
    }
}
