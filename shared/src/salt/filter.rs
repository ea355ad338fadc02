//! Abstract-state filtering at run time: the causal state encoder keeps its GRU state per episode
//! and is advanced with each observed (o_t, a_{t-1}), so S_k is inferred from the whole history
//! h_k exactly as in training.

use super::model::SaltModel;
use crate::nn::gru::GruCache;
use crate::nn::mlp::{GaussianCache, MlpCache};

pub struct StateFilter {
    envs: usize,
    /// Hidden state per GRU layer, `[envs][hidden]`.
    hidden: Vec<Vec<f32>>,
    embed: MlpCache,
    gru: GruCache,
    head: GaussianCache,
    x: Vec<f32>,
}

impl StateFilter {
    pub fn new(model: &SaltModel, envs: usize) -> Self {
        let h = model.cfg.hidden;
        StateFilter {
            envs,
            hidden: vec![vec![0.0; envs * h]; model.cfg.gru_layers],
            embed: MlpCache::default(),
            gru: GruCache::default(),
            head: GaussianCache::default(),
            x: Vec::new(),
        }
    }

    /// Start a new episode for environment `env` (history forgotten).
    pub fn reset(&mut self, env: usize, hidden: usize) {
        for layer in &mut self.hidden {
            layer[env * hidden..(env + 1) * hidden].fill(0.0);
        }
    }

    /// Advance every environment by one step. `obs`: normalised o_t, `[envs][obs]`;
    /// `prev_action`: a_{t-1} (zeros at t = 0), `[envs][act]`. `packed`: the same parameters
    /// packed once per weight version (`params::packed_matrices`); this runs every env step, so
    /// nothing is packed here.
    pub fn observe(&mut self, model: &SaltModel, params: &[f32], packed: &[f32], obs: &[f32], prev_action: &[f32]) {
        let se = model.state_encoder.as_ref().expect("filtering needs a state encoder (not the raw-state variant)");
        let (p, w) = (&params[se.block.clone()], &packed[se.block.clone()]);
        let (h, a) = (model.cfg.hidden, model.cfg.act_dim);
        se.embed.infer(p, w, obs, model.cfg.obs_dim, self.envs, &mut self.embed);
        self.x.resize(self.envs * (h + a), 0.0);
        for e in 0..self.envs {
            self.x[e * (h + a)..e * (h + a) + h].copy_from_slice(&self.embed.output()[e * h..(e + 1) * h]);
            self.x[e * (h + a) + h..(e + 1) * (h + a)].copy_from_slice(&prev_action[e * a..(e + 1) * a]);
        }
        se.gru.infer(p, w, &self.x, 1, self.envs, Some(&self.hidden), &mut self.gru);
        for (l, layer) in self.hidden.iter_mut().enumerate() {
            layer.copy_from_slice(&self.gru.layers[l][0].out);
        }
        se.head.infer(p, w, self.hidden.last().unwrap(), self.envs, &mut self.head);
    }

    /// q_phi(S | h) after the last `observe`: means and standard deviations, `[envs][state]`.
    pub fn state(&self) -> (&[f32], &[f32]) {
        (&self.head.mean, &self.head.std)
    }
}
