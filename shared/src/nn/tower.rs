//! A Gaussian network whose mean and standard deviation come from two towers of their own on a
//! shared trunk: `trunk -> (mean MLP, std MLP -> softplus + floor)`. This is the shape of every
//! network in OPOSM's skill model (`Linear-ReLU-Linear-ReLU`, then `Linear-ReLU-Linear` per
//! output), where SALT's networks end in one linear layer per output (`mlp::GaussianHead`).

use super::kernels::{sigmoid_fast, softplus_floor};
use super::mlp::{Mlp, MlpCache};
use super::ops::ensure;
use super::params::ParamLayout;

#[derive(Clone, Debug)]
pub struct TowerGaussian {
    /// Shared layers, ReLU after each; `None` where the towers read the input directly.
    pub trunk: Option<Mlp>,
    pub mean: Mlp,
    pub std: Mlp,
    pub min_std: f32,
}

/// Activations of one forward pass, kept for the backward pass.
#[derive(Clone, Debug, Default)]
pub struct TowerCache {
    trunk: MlpCache,
    mean: MlpCache,
    std_pre: MlpCache,
    /// The standard deviations (after softplus and floor).
    pub std: Vec<f32>,
    d_feat: Vec<f32>,
}

impl TowerCache {
    pub fn mean(&self) -> &[f32] {
        self.mean.output()
    }
}

impl TowerGaussian {
    /// `trunk`: the widths of the shared layers (empty: none); each tower is
    /// `[features, tower_hidden, out]`. The tensors are named as PyTorch names the modules
    /// `layers`, `mean_layer` and `sig_layer` (`nn.Sequential` indices 0 and 2) under `prefix`
    /// (empty: directly in the current block), so weights cross to and from OPOSM's code.
    pub fn new(layout: &mut ParamLayout, prefix: &str, inp: usize, trunk: &[usize], tower_hidden: usize, out: usize, min_std: f32) -> Self {
        let name = |part: &str| if prefix.is_empty() { part.to_string() } else { format!("{prefix}.{part}") };
        let trunk_net = (!trunk.is_empty()).then(|| {
            let dims: Vec<usize> = std::iter::once(inp).chain(trunk.iter().copied()).collect();
            Mlp::new(layout, &name("layers"), &dims, true)
        });
        let feat = trunk.last().copied().unwrap_or(inp);
        let mean = Mlp::new(layout, &name("mean_layer"), &[feat, tower_hidden, out], false);
        let std = Mlp::new(layout, &name("sig_layer"), &[feat, tower_hidden, out], false);
        TowerGaussian { trunk: trunk_net, mean, std, min_std }
    }

    pub fn in_dim(&self) -> usize {
        self.trunk.as_ref().map_or(self.mean.in_dim(), Mlp::in_dim)
    }
    pub fn out_dim(&self) -> usize {
        self.mean.out_dim()
    }
    /// Multiply-adds of one forward pass over `rows` inputs.
    pub fn flops(&self, rows: usize) -> f64 {
        self.trunk.as_ref().map_or(0.0, |t| t.flops(rows)) + self.mean.flops(rows) + self.std.flops(rows)
    }

    pub fn forward(&self, p: &[f32], x: &[f32], rows: usize, c: &mut TowerCache) {
        let feat = self.features(p, x, rows, &mut c.trunk);
        self.mean.forward(p, feat, rows, &mut c.mean);
        self.std.forward(p, feat, rows, &mut c.std_pre);
        ensure(&mut c.std, rows * self.out_dim());
        softplus_floor(c.std_pre.output(), self.min_std, &mut c.std);
    }

    /// The mean alone (planning reads no standard deviation).
    pub fn forward_mean(&self, p: &[f32], x: &[f32], rows: usize, c: &mut TowerCache) {
        let feat = self.features(p, x, rows, &mut c.trunk);
        self.mean.forward(p, feat, rows, &mut c.mean);
    }

    /// What the towers read: the trunk's output, or the input where there is no trunk.
    fn features<'a>(&self, p: &[f32], x: &'a [f32], rows: usize, trunk: &'a mut MlpCache) -> &'a [f32] {
        match &self.trunk {
            Some(t) => {
                t.forward(p, x, rows, trunk);
                trunk.output()
            }
            None => x,
        }
    }

    /// Backward from the gradients w.r.t. the mean and the standard deviation (`dstd` is
    /// overwritten); parameter gradients accumulate into `g`, the input gradient goes into `dx`
    /// (added to it if the flag is set).
    pub fn backward(&self, p: &[f32], g: &mut [f32], c: &mut TowerCache, dmean: &[f32], dstd: &mut [f32], dx: Option<(&mut [f32], bool)>) {
        for (d, &pre) in dstd.iter_mut().zip(c.std_pre.output()) {
            *d *= sigmoid_fast(pre);
        }
        match &self.trunk {
            Some(t) => {
                let mut d_feat = std::mem::take(&mut c.d_feat);
                ensure(&mut d_feat, c.trunk.rows * t.out_dim());
                self.mean.backward(p, g, &mut c.mean, dmean, Some((&mut d_feat, false)));
                self.std.backward(p, g, &mut c.std_pre, dstd, Some((&mut d_feat, true)));
                t.backward(p, g, &mut c.trunk, &d_feat, dx);
                c.d_feat = d_feat;
            }
            None => match dx {
                Some((dx, acc)) => {
                    self.mean.backward(p, g, &mut c.mean, dmean, Some((&mut *dx, acc)));
                    self.std.backward(p, g, &mut c.std_pre, dstd, Some((dx, true)));
                }
                None => {
                    self.mean.backward(p, g, &mut c.mean, dmean, None);
                    self.std.backward(p, g, &mut c.std_pre, dstd, None);
                }
            },
        }
    }
}
