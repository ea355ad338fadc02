//! The behaviour-cloning baseline as a `BatchPolicy`: an MLP pi(a | o, g) on normalised inputs.

use crate::eval::{BatchPolicy, Method};
use salt_shared::nn::mlp::GaussianMlpCache;
use salt_shared::salt::bc::{BcCheckpoint, BcModel};

/// Behaviour cloning baseline.
pub struct BcPolicy {
    pub ck: BcCheckpoint,
    model: BcModel,
    cache: GaussianMlpCache,
    input: Vec<f32>,
}

impl BcPolicy {
    pub fn new(ck: BcCheckpoint) -> Self {
        let model = BcModel::new(&ck.cfg);
        BcPolicy { ck, model, cache: GaussianMlpCache::default(), input: vec![] }
    }
}

impl BatchPolicy for BcPolicy {
    fn method(&self) -> Method {
        Method::Bc
    }
    fn obs_dim(&self) -> usize {
        self.ck.cfg.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.ck.cfg.act_dim
    }
    fn begin(&mut self, _n: usize) {}
    fn act(&mut self, _t: usize, obs: &[f32], goals: &[f32], trial_seeds: &[u64], actions: &mut [f32]) -> bool {
        let (o, n) = (self.obs_dim(), trial_seeds.len());
        self.input.resize(n * (o + 2), 0.0);
        for i in 0..n {
            self.ck.norm.obs(&obs[i * o..(i + 1) * o], &mut self.input[i * (o + 2)..i * (o + 2) + o]);
            self.ck.norm.goal(&goals[i * 2..(i + 1) * 2], &mut self.input[i * (o + 2) + o..(i + 1) * (o + 2)]);
        }
        self.model.act(&self.ck.params, &self.input, n, &mut self.cache, actions);
        false
    }
}
