//! The skill-conditioned low-level policy at run time, shared by the evaluation harness and the sim
//! workers: policy means for a batch of (normalised observation, skill) pairs, clipped to the
//! action box, through preallocated buffers.

use super::model::SaltModel;
use crate::nn::mlp::GaussianMlpCache;

#[derive(Default)]
pub struct PolicyActor {
    input: Vec<f32>,
    cache: GaussianMlpCache,
}

impl PolicyActor {
    /// `obs_norm`: `[n][obs]`; `skills`: `[n][skill]`; writes `[n][act]` into `actions`.
    /// `packed`: the packed-matrix copy of `params` (`params::packed_matrices`).
    pub fn act(&mut self, model: &SaltModel, params: &[f32], packed: &[f32], obs_norm: &[f32], skills: &[f32], actions: &mut [f32]) {
        let c = &model.cfg;
        let (o, z, a) = (c.obs_dim, c.skill_dim, c.act_dim);
        let n = obs_norm.len() / o;
        assert_eq!(skills.len(), n * z, "one skill per observation");
        self.input.resize(n * (o + z), 0.0);
        for e in 0..n {
            self.input[e * (o + z)..e * (o + z) + o].copy_from_slice(&obs_norm[e * o..(e + 1) * o]);
            self.input[e * (o + z) + o..(e + 1) * (o + z)].copy_from_slice(&skills[e * z..(e + 1) * z]);
        }
        let block = model.policy.block.clone();
        model.policy.mlp.infer_mean(&params[block.clone()], &packed[block], &self.input, o + z, n, &mut self.cache);
        for (dst, m) in actions.iter_mut().zip(&self.cache.head.mean[..n * a]) {
            *dst = m.clamp(-1.0, 1.0);
        }
    }
}
