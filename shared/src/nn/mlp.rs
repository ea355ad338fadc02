//! Multi-layer perceptrons with ReLU between layers, and the Gaussian head (linear mean, softplus
//! standard deviation with a floor) that most SALT networks end in.

use super::amx::PackedB;
use super::kernels::{relu_backward, sigmoid_fast, softplus_floor};
use super::linear::Linear;
use super::ops::ensure;
use super::params::ParamLayout;

/// `Linear -> ReLU -> ... -> Linear`, with ReLU after the last layer too if `relu_last`.
#[derive(Clone, Debug)]
pub struct Mlp {
    pub layers: Vec<Linear>,
    pub relu_last: bool,
}

/// Activations kept for the backward pass; reused across steps (no allocation after the first).
#[derive(Clone, Debug, Default)]
pub struct MlpCache {
    pub rows: usize,
    /// `acts[0]` is the input, `acts[i+1]` the output of layer i (after its ReLU, if any).
    pub acts: Vec<Vec<f32>>,
    grad_a: Vec<f32>,
    grad_b: Vec<f32>,
}

impl Mlp {
    pub fn new(layout: &mut ParamLayout, name: &str, dims: &[usize], relu_last: bool) -> Self {
        let layers = dims.windows(2).enumerate().map(|(i, d)| Linear::new(layout, &format!("{name}.{}", 2 * i), d[0], d[1])).collect();
        Mlp { layers, relu_last }
    }

    pub fn in_dim(&self) -> usize {
        self.layers[0].inp
    }
    pub fn out_dim(&self) -> usize {
        self.layers.last().unwrap().out
    }
    pub fn flops(&self, rows: usize) -> f64 {
        self.layers.iter().map(|l| l.flops(rows)).sum()
    }

    /// Forward pass; the input is copied into the cache, the output is `cache.output()`.
    pub fn forward(&self, p: &[f32], x: &[f32], rows: usize, c: &mut MlpCache) {
        c.rows = rows;
        c.acts.resize_with(self.layers.len() + 1, Vec::new);
        ensure(&mut c.acts[0], rows * self.in_dim());
        c.acts[0].copy_from_slice(&x[..rows * self.in_dim()]);
        for (i, l) in self.layers.iter().enumerate() {
            let (done, rest) = c.acts.split_at_mut(i + 1);
            let y = &mut rest[0];
            ensure(y, rows * l.out);
            l.forward(p, &done[i], rows, y);
            if self.relu_after(i) {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        }
    }

    /// Inference on packed weights (see `Linear::infer`): the input (rows `ldx` apart) is read in
    /// place, not cached, so `backward` cannot follow; the output is `cache.output()`.
    pub fn infer(&self, p: &[f32], packed: &[f32], x: &[f32], ldx: usize, rows: usize, c: &mut MlpCache) {
        self.infer_tiled(p, packed, None, x, ldx, rows, c)
    }

    /// Each layer's weight in bf16 tiles where they pay (`Linear::tiles`), for `infer_tiled`.
    pub fn tiles(&self, p: &[f32]) -> Vec<Option<PackedB>> {
        self.layers.iter().map(|l| l.tiles(p)).collect()
    }

    /// `infer`, with the products of the layers that `tiles` (from `tiles`) holds in bf16.
    #[allow(clippy::too_many_arguments)]
    pub fn infer_tiled(&self, p: &[f32], packed: &[f32], tiles: Option<&[Option<PackedB>]>, x: &[f32], ldx: usize, rows: usize, c: &mut MlpCache) {
        c.rows = rows;
        c.acts.resize_with(self.layers.len() + 1, Vec::new);
        c.acts[0].clear();
        for (i, l) in self.layers.iter().enumerate() {
            let (done, rest) = c.acts.split_at_mut(i + 1);
            let y = &mut rest[0];
            ensure(y, rows * l.out);
            let (input, ld) = if i == 0 { (x, ldx) } else { (&done[i][..], l.inp) };
            l.infer_tiled(p, packed, layer_tiles(tiles, i), input, ld, rows, self.relu_after(i), y);
        }
    }

    fn relu_after(&self, layer: usize) -> bool {
        layer + 1 < self.layers.len() || self.relu_last
    }

    /// Backward from `dy` (gradient of the output); gradient w.r.t. the input into `dx` if given.
    pub fn backward(&self, p: &[f32], g: &mut [f32], c: &mut MlpCache, dy: &[f32], dx: Option<(&mut [f32], bool)>) {
        let rows = c.rows;
        let n = self.layers.len();
        let mut cur = std::mem::take(&mut c.grad_a);
        let mut nxt = std::mem::take(&mut c.grad_b);
        ensure(&mut cur, rows * self.out_dim());
        cur.copy_from_slice(&dy[..rows * self.out_dim()]);
        let mut dx = dx;
        for i in (0..n).rev() {
            let l = &self.layers[i];
            if self.relu_after(i) {
                relu_backward(&mut cur, &c.acts[i + 1]);
            }
            if i == 0 {
                l.backward(p, g, &c.acts[0], rows, &cur, dx.take());
            } else {
                ensure(&mut nxt, rows * l.inp);
                l.backward(p, g, &c.acts[i], rows, &cur, Some((&mut nxt, false)));
                std::mem::swap(&mut cur, &mut nxt);
            }
        }
        c.grad_a = cur;
        c.grad_b = nxt;
    }
}

impl MlpCache {
    pub fn output(&self) -> &[f32] {
        self.acts.last().expect("forward ran")
    }
}

/// Gaussian head: `mean = Linear(x)`, `std = softplus(Linear(x)) + min_std`.
#[derive(Clone, Debug)]
pub struct GaussianHead {
    pub mean: Linear,
    pub std: Linear,
    pub min_std: f32,
}

#[derive(Clone, Debug, Default)]
pub struct GaussianCache {
    pub rows: usize,
    pub mean: Vec<f32>,
    pub std_pre: Vec<f32>,
    pub std: Vec<f32>,
}

impl GaussianHead {
    pub fn new(layout: &mut ParamLayout, name: &str, inp: usize, out: usize, min_std: f32) -> Self {
        GaussianHead {
            mean: Linear::new(layout, &format!("{name}.mean"), inp, out),
            std: Linear::new(layout, &format!("{name}.std"), inp, out),
            min_std,
        }
    }
    pub fn out_dim(&self) -> usize {
        self.mean.out
    }
    pub fn flops(&self, rows: usize) -> f64 {
        self.mean.flops(rows) + self.std.flops(rows)
    }

    pub fn forward(&self, p: &[f32], x: &[f32], rows: usize, c: &mut GaussianCache) {
        self.resize(rows, c);
        self.mean.forward(p, x, rows, &mut c.mean);
        self.std.forward(p, x, rows, &mut c.std_pre);
        softplus_floor(&c.std_pre, self.min_std, &mut c.std);
    }

    /// Inference on packed weights (see `Linear::infer`).
    pub fn infer(&self, p: &[f32], packed: &[f32], x: &[f32], rows: usize, c: &mut GaussianCache) {
        self.infer_tiled(p, packed, None, x, rows, c)
    }

    /// `infer`, with the mean's and the standard deviation's products in bf16 where
    /// `tiles` holds them.
    pub fn infer_tiled(&self, p: &[f32], packed: &[f32], tiles: Option<&GaussianMlpTiles>, x: &[f32], rows: usize, c: &mut GaussianCache) {
        self.resize(rows, c);
        self.mean.infer_tiled(p, packed, tiles.and_then(|t| t.mean.as_ref()), x, self.mean.inp, rows, false, &mut c.mean);
        self.std.infer_tiled(p, packed, tiles.and_then(|t| t.std.as_ref()), x, self.std.inp, rows, false, &mut c.std_pre);
        softplus_floor(&c.std_pre, self.min_std, &mut c.std);
    }

    fn resize(&self, rows: usize, c: &mut GaussianCache) {
        let n = rows * self.out_dim();
        c.rows = rows;
        ensure(&mut c.mean, n);
        ensure(&mut c.std_pre, n);
        ensure(&mut c.std, n);
    }

    /// `dmean`, `dstd`: gradients w.r.t. the head's outputs. `dstd` is overwritten (scratch).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        x: &[f32],
        c: &GaussianCache,
        dmean: &[f32],
        dstd: &mut [f32],
        dx: &mut [f32],
        accumulate: bool,
    ) {
        softplus_backward(c, dstd);
        self.mean.backward(p, g, x, c.rows, dmean, Some((dx, accumulate)));
        self.std.backward(p, g, x, c.rows, dstd, Some((dx, true)));
    }

    /// The input gradient of `backward` alone (no parameter gradients); `dstd` is overwritten.
    pub fn backward_input(&self, p: &[f32], c: &GaussianCache, dmean: &[f32], dstd: &mut [f32], dx: &mut [f32], accumulate: bool) {
        softplus_backward(c, dstd);
        self.mean.backward_input(p, c.rows, dmean, dx, accumulate);
        self.std.backward_input(p, c.rows, dstd, dx, true);
    }
}

/// dstd (w.r.t. sigma = softplus(pre) + floor) into the gradient w.r.t. the pre-activation, in place.
fn softplus_backward(c: &GaussianCache, dstd: &mut [f32]) {
    for (d, &pre) in dstd.iter_mut().zip(&c.std_pre) {
        *d *= sigmoid_fast(pre);
    }
}

/// An MLP trunk followed by a Gaussian head: the shape of the prior, dynamics, decoders, score
/// model and policy.
#[derive(Clone, Debug)]
pub struct GaussianMlp {
    pub trunk: Mlp,
    pub head: GaussianHead,
}

/// A `GaussianMlp`'s weights rounded once per weights version into bf16 tiles (`None`: that
/// layer stays f32; see `Linear::tiles`).
#[derive(Clone, Debug, Default)]
pub struct GaussianMlpTiles {
    pub trunk: Vec<Option<PackedB>>,
    pub mean: Option<PackedB>,
    pub std: Option<PackedB>,
}

/// Layer `i`'s tiles, if there are tiles and that layer has them.
fn layer_tiles(tiles: Option<&[Option<PackedB>]>, i: usize) -> Option<&PackedB> {
    tiles.and_then(|t| t.get(i)).and_then(Option::as_ref)
}

#[derive(Clone, Debug, Default)]
pub struct GaussianMlpCache {
    pub trunk: MlpCache,
    pub head: GaussianCache,
    dh: Vec<f32>,
}

impl GaussianMlp {
    /// `hidden.len()` hidden layers with ReLU, then the head.
    pub fn new(layout: &mut ParamLayout, name: &str, inp: usize, hidden: &[usize], out: usize, min_std: f32) -> Self {
        let mut dims = vec![inp];
        dims.extend_from_slice(hidden);
        let trunk = Mlp::new(layout, &format!("{name}.trunk"), &dims, true);
        let head = GaussianHead::new(layout, &format!("{name}.head"), *hidden.last().unwrap(), out, min_std);
        GaussianMlp { trunk, head }
    }
    pub fn in_dim(&self) -> usize {
        self.trunk.in_dim()
    }
    pub fn out_dim(&self) -> usize {
        self.head.out_dim()
    }
    pub fn flops(&self, rows: usize) -> f64 {
        self.trunk.flops(rows) + self.head.flops(rows)
    }

    pub fn forward(&self, p: &[f32], x: &[f32], rows: usize, c: &mut GaussianMlpCache) {
        self.trunk.forward(p, x, rows, &mut c.trunk);
        self.head.forward(p, c.trunk.output(), rows, &mut c.head);
    }

    /// Inference on packed weights (see `Linear::infer`); input rows `ldx` apart.
    pub fn infer(&self, p: &[f32], packed: &[f32], x: &[f32], ldx: usize, rows: usize, c: &mut GaussianMlpCache) {
        self.infer_tiled(p, packed, None, x, ldx, rows, c)
    }

    /// Inference of the mean head only (planning rolls out means), into `c.head.mean`.
    pub fn infer_mean(&self, p: &[f32], packed: &[f32], x: &[f32], ldx: usize, rows: usize, c: &mut GaussianMlpCache) {
        self.infer_mean_tiled(p, packed, None, x, ldx, rows, c)
    }

    /// Every weight in bf16 tiles where they pay, for the `_tiled` inference (bf16 products).
    pub fn tiles(&self, p: &[f32]) -> GaussianMlpTiles {
        GaussianMlpTiles { trunk: self.trunk.tiles(p), mean: self.head.mean.tiles(p), std: self.head.std.tiles(p) }
    }

    /// `infer`, with the products `tiles` holds in bf16.
    #[allow(clippy::too_many_arguments)]
    pub fn infer_tiled(
        &self,
        p: &[f32],
        packed: &[f32],
        tiles: Option<&GaussianMlpTiles>,
        x: &[f32],
        ldx: usize,
        rows: usize,
        c: &mut GaussianMlpCache,
    ) {
        self.trunk.infer_tiled(p, packed, tiles.map(|t| &t.trunk[..]), x, ldx, rows, &mut c.trunk);
        self.head.infer_tiled(p, packed, tiles, c.trunk.output(), rows, &mut c.head);
    }

    /// `infer_mean`, with the products `tiles` holds in bf16.
    #[allow(clippy::too_many_arguments)]
    pub fn infer_mean_tiled(
        &self,
        p: &[f32],
        packed: &[f32],
        tiles: Option<&GaussianMlpTiles>,
        x: &[f32],
        ldx: usize,
        rows: usize,
        c: &mut GaussianMlpCache,
    ) {
        self.trunk.infer_tiled(p, packed, tiles.map(|t| &t.trunk[..]), x, ldx, rows, &mut c.trunk);
        ensure(&mut c.head.mean, rows * self.out_dim());
        c.head.rows = rows;
        let h = self.trunk.out_dim();
        self.head.mean.infer_tiled(p, packed, tiles.and_then(|t| t.mean.as_ref()), c.trunk.output(), h, rows, false, &mut c.head.mean);
    }

    /// Gradients of the distribution parameters in; `dstd` is used as scratch.
    pub fn backward(&self, p: &[f32], g: &mut [f32], c: &mut GaussianMlpCache, dmean: &[f32], dstd: &mut [f32], dx: Option<(&mut [f32], bool)>) {
        let rows = c.head.rows;
        let mut dh = std::mem::take(&mut c.dh);
        ensure(&mut dh, rows * self.trunk.out_dim());
        self.head.backward(p, g, c.trunk.output(), &c.head, dmean, dstd, &mut dh, false);
        self.trunk.backward(p, g, &mut c.trunk, &dh, dx);
        c.dh = dh;
    }
}
