//! OPOSM's training step on the flat parameter buffer: for each batch an E-step (Adam on the
//! encoder) and then an M-step (Adam on the generative networks), each with a forward pass of
//! its own, as the authors' loop alternates them; the batch is split across threads.

use super::model::{OposmModel, OposmPass, OposmTerms, OposmWorkspace};
use super::windows::OposmBatch;
use crate::nn::adam::{grad_norm, Adam};
use crate::nn::ops::sum_shard_grads;
use anyhow::Result;
use rayon::prelude::*;
use std::ops::Range;

pub const GROUP_E: usize = 0;
pub const GROUP_M: usize = 1;

/// What one step measured: each loss per window-step (divided by B*T, as theirs), and the
/// gradient norms.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct OposmStepStats {
    pub e_loss: f64,
    pub m_loss: f64,
    pub e_grad_norm: f32,
    pub m_grad_norm: f32,
}

pub struct OposmTrainer {
    pub model: OposmModel,
    pub params: Vec<f32>,
    pub adam: Adam,
    /// Steps taken (each an E-step and an M-step); seeds the sampling noise.
    pub step: u64,
    pub seed: u64,
    pub alpha: f32,
    pub beta: f32,
    grads: Vec<f32>,
    shard_grads: Vec<Vec<f32>>,
    workspaces: Vec<OposmWorkspace>,
    shards: Vec<OposmBatch>,
    pool: rayon::ThreadPool,
}

impl OposmTrainer {
    pub fn new(model: OposmModel, params: Vec<f32>, threads: usize, seed: u64, (alpha, beta): (f32, f32)) -> Result<Self> {
        let threads = crate::threads_or_all_cores(threads);
        let n = model.num_params();
        anyhow::ensure!(params.len() == n, "{} parameters for an OPOSM model of {n}", params.len());
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        Ok(OposmTrainer {
            adam: Adam::new(n, 2),
            params,
            step: 0,
            seed,
            alpha,
            beta,
            grads: vec![0.0; n],
            shard_grads: (0..threads).map(|_| vec![0.0; n]).collect(),
            workspaces: (0..threads).map(|_| OposmWorkspace::default()).collect(),
            shards: Vec::new(),
            pool,
            model,
        })
    }

    /// One sharded pass: the terms summed over the batch, and the gradients of the pass's loss
    /// (per window-step) summed into `self.grads[range]`.
    fn pass(&mut self, batch: &OposmBatch, pass: OposmPass, seed: u64, range: Range<usize>) -> OposmTerms {
        let mut shards = std::mem::take(&mut self.shards);
        batch.split_into(self.workspaces.len(), &mut shards);
        let scale = 1.0 / (batch.size * self.model.cfg.horizon) as f32;
        let (model, params, weights) = (&self.model, &self.params, (self.alpha, self.beta));
        let grads_wanted = matches!(pass, OposmPass::Expectation | OposmPass::Maximisation);
        let terms: Vec<OposmTerms> = self.pool.install(|| {
            self.workspaces
                .par_iter_mut()
                .zip(self.shard_grads.par_iter_mut())
                .zip(shards.par_iter().enumerate())
                .map(|((w, g), (i, shard))| {
                    if shard.size == 0 {
                        return OposmTerms::default();
                    }
                    if grads_wanted {
                        g.fill(0.0);
                    }
                    model.shard(params, shard, seed.wrapping_mul(1_000_003).wrapping_add(i as u64), pass, weights, scale, g, w)
                })
                .collect()
        });
        if grads_wanted {
            let (grads, shard_grads) = (&mut self.grads, &self.shard_grads);
            self.pool.install(|| sum_shard_grads(grads, shard_grads, range));
        }
        self.shards = shards;
        let mut total = OposmTerms::default();
        terms.iter().for_each(|t| total.add(t));
        total
    }

    /// The E-step then the M-step on `batch`, at learning rate `lr` (no gradient clipping, as
    /// theirs).
    pub fn step(&mut self, batch: &OposmBatch, lr: f32) -> OposmStepStats {
        let seed = self.seed.wrapping_add(self.step.wrapping_mul(2));
        let denom = (batch.size * self.model.cfg.horizon) as f64;
        let (enc, gen) = (self.model.encoder_params.clone(), self.model.generative_params.clone());
        let (a, b) = (self.alpha as f64, self.beta as f64);
        let e = self.pass(batch, OposmPass::Expectation, seed, enc.clone());
        let e_grad_norm = self.adam_step(GROUP_E, enc, lr);
        let m = self.pass(batch, OposmPass::Maximisation, seed.wrapping_add(1), gen.clone());
        let m_grad_norm = self.adam_step(GROUP_M, gen, lr);
        self.step += 1;
        OposmStepStats {
            e_loss: (-e.log_pi - b * e.log_prior + b * e.log_post) / denom,
            m_loss: (-a * m.log_st - m.log_pi - b * m.log_prior) / denom,
            e_grad_norm,
            m_grad_norm,
        }
    }

    fn adam_step(&mut self, group: usize, range: Range<usize>, lr: f32) -> f32 {
        let (grads, params, adam) = (&mut self.grads, &mut self.params, &mut self.adam);
        self.pool.install(|| {
            let n = grad_norm(grads, range.clone());
            adam.step(group, range, params, grads, lr);
            n
        })
    }

    /// Every term on `batch` without gradients, with a fixed noise seed so validations compare.
    pub fn evaluate(&mut self, batch: &OposmBatch, seed: u64) -> OposmTerms {
        self.pass(batch, OposmPass::Evaluate, seed, 0..0)
    }

    /// A step whose losses or parameters are not finite.
    pub fn diverged(&self, s: &OposmStepStats) -> bool {
        !(s.e_loss.is_finite() && s.m_loss.is_finite() && s.e_grad_norm.is_finite() && s.m_grad_norm.is_finite())
            || self.params.iter().any(|p| !p.is_finite())
    }
}
