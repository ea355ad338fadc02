//! The EM training step of section 2.1 on the flat parameter buffer, with the batch split across
//! threads (each shard has its own activations and gradient buffer; gradients are summed).
//!
//! Each step runs the M-step, then the E-step, on one forward pass of the encoders:
//! M-step: the forward pass, backward through the generative networks only (the encoders are
//! held fixed), then Adam (lr_M) on the generative group.
//! E-step: the generative networks rerun with their new parameters on the same posterior
//! samples (the encoders' forward depends on the encoder parameters only, which the M-step did
//! not change), a full backward, then Adam (lr_E) on the encoder group; the skill encoder follows
//! eq. (4) (`SkillEStep::Policy`) or the whole ELBO (`SkillEStep::Elbo`).
//! Over the steps this alternates E and M exactly as E-then-M does, and saves one encoder
//! forward pass per step.

use super::config::SkillEStep;
use super::model::{Batch, ElboTerms, Pass, SaltModel, Workspace};
use crate::nn::adam::{clip_grad_norm, grad_norm, Adam};
use crate::nn::ops::sum_shard_grads;
use anyhow::Result;
use rayon::prelude::*;
use std::ops::Range;

pub const GROUP_E: usize = 0;
pub const GROUP_M: usize = 1;

/// What one EM step measured (terms are per-window averages).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct EmStats {
    pub e_terms: ElboTerms,
    pub m_terms: ElboTerms,
    pub e_grad_norm: f32,
    pub m_grad_norm: f32,
}

impl EmStats {
    /// A step whose losses, gradient norms or resulting parameters are not finite: training
    /// must stop (the parameters are no longer usable).
    pub fn diverged(&self, params: &[f32]) -> bool {
        !self.e_terms.is_finite()
            || !self.m_terms.is_finite()
            || !self.e_grad_norm.is_finite()
            || !self.m_grad_norm.is_finite()
            || params.iter().any(|p| !p.is_finite())
    }

    /// The error that stops a diverged run: `at` says where (epoch and step, or the online step),
    /// `checkpoint` is named as the last good one only if it exists.
    pub fn divergence_error(&self, at: &str, checkpoint: &std::path::Path) -> anyhow::Error {
        let last_good = if checkpoint.exists() {
            format!("The last good checkpoint is {}.", checkpoint.display())
        } else {
            "No checkpoint had been written yet.".to_string()
        };
        anyhow::anyhow!(
            "training diverged at {at} (loss {:.4e}, gradient norms E {:.3e} / M {:.3e}); stopped without writing it. {last_good} Try a lower learning rate or tighter grad_clip.",
            self.m_terms.loss(),
            self.e_grad_norm,
            self.m_grad_norm
        )
    }
}

pub struct Trainer {
    pub model: SaltModel,
    pub params: Vec<f32>,
    pub adam: Adam,
    /// Adam steps taken and batches seen; seeds the reparameterisation noise.
    pub step: u64,
    pub seed: u64,
    grads: Vec<f32>,
    shard_grads: Vec<Vec<f32>>,
    workspaces: Vec<Workspace>,
    shards: Vec<Batch>,
    pool: rayon::ThreadPool,
}

impl Trainer {
    pub fn new(model: SaltModel, params: Vec<f32>, threads: usize, seed: u64) -> Result<Self> {
        let threads = crate::threads_or_all_cores(threads);
        let n = model.num_params();
        assert_eq!(params.len(), n, "parameter buffer does not match the model layout");
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        Ok(Trainer {
            adam: Adam::new(n, 2),
            params,
            step: 0,
            seed,
            grads: vec![0.0; n],
            shard_grads: (0..threads).map(|_| vec![0.0; n]).collect(),
            workspaces: (0..threads).map(|_| Workspace::default()).collect(),
            shards: Vec::new(),
            pool,
            model,
        })
    }

    /// A trainer that goes on from a checkpoint: its weights, step counter and Adam moments
    /// (fresh moments if it has none, as online snapshots).
    pub fn resume(ck: &super::Checkpoint, threads: usize, seed: u64) -> Result<Self> {
        let mut t = Trainer::new(SaltModel::new(&ck.config.model), ck.params.clone(), threads, seed)?;
        t.step = ck.state.step;
        if let Some(a) = &ck.adam {
            t.adam = a.clone();
        }
        Ok(t)
    }

    pub fn threads(&self) -> usize {
        self.workspaces.len()
    }

    /// One sharded pass; gradients (of the mean negative ELBO) summed into `self.grads[range]`.
    /// `encode`: run the encoders with this noise seed; None reuses the encoder forward that the
    /// previous pass left in the workspaces (same batch, encoder parameters unchanged since).
    fn pass(&mut self, batch: &Batch, pass: Pass, encode: Option<u64>, range: Range<usize>) -> ElboTerms {
        let mut shards = std::mem::take(&mut self.shards);
        if encode.is_some() {
            batch.split_into(self.threads(), &mut shards);
        }
        let scale = 1.0 / batch.size as f32;
        let model = &self.model;
        let params = &self.params;
        let terms: Vec<ElboTerms> = self.pool.install(|| {
            self.workspaces
                .par_iter_mut()
                .zip(self.shard_grads.par_iter_mut())
                .zip(shards.par_iter().enumerate())
                .map(|((w, g), (i, shard))| {
                    if shard.size == 0 {
                        return ElboTerms::default();
                    }
                    if !pass.forward_only() {
                        g[range.clone()].fill(0.0);
                    }
                    if let Some(seed) = encode {
                        model.encode(params, shard, seed.wrapping_mul(1_000_003).wrapping_add(i as u64), pass, w);
                    }
                    model.generative_shard(params, shard, pass, scale, g, w)
                })
                .collect()
        });
        if !pass.forward_only() {
            let (grads, shard_grads) = (&mut self.grads, &self.shard_grads);
            self.pool.install(|| sum_shard_grads(grads, shard_grads, range));
        }
        self.shards = shards;
        let mut total = ElboTerms::default();
        for t in &terms {
            total.add_scaled(t, 1.0 / batch.size as f64);
        }
        total
    }

    /// One M-step and one E-step on `batch` (see the module comment); `frozen` parameter ranges
    /// (e.g. the score model online) are not updated.
    pub fn em_step(&mut self, batch: &Batch, lr_e: f32, lr_m: f32, clip: f32, frozen: &[Range<usize>]) -> EmStats {
        let seed = self.seed.wrapping_add(self.step.wrapping_mul(2));
        let enc = self.model.encoder_params.clone();
        let gen = self.model.generative_params.clone();
        let all = 0..self.model.num_params();
        let m_terms = self.pass(batch, Pass::Generative, Some(seed), gen.clone());
        for r in frozen {
            self.grads[r.clone()].fill(0.0);
        }
        let saved: Vec<(Range<usize>, Vec<f32>)> = frozen.iter().map(|r| (r.clone(), self.params[r.clone()].to_vec())).collect();
        let m_grad_norm = self.adam_step(GROUP_M, gen, lr_m, clip);
        // Adam moves parameters with zero gradient through its momentum: restore frozen ones.
        for (r, v) in saved {
            self.params[r].copy_from_slice(&v);
        }
        let e_pass = match self.model.cfg.skill_e_step {
            SkillEStep::Policy => Pass::Expectation,
            SkillEStep::Elbo => Pass::Full,
        };
        let e_terms = self.pass(batch, e_pass, None, all);
        let e_grad_norm = self.adam_step(GROUP_E, enc, lr_e, clip);
        self.step += 1;
        EmStats { e_terms, m_terms, e_grad_norm, m_grad_norm }
    }

    /// Clip (if `clip > 0`) and apply Adam to one group's range; returns the gradient norm before
    /// clipping.
    fn adam_step(&mut self, group: usize, range: Range<usize>, lr: f32, clip: f32) -> f32 {
        let (grads, params, adam) = (&mut self.grads, &mut self.params, &mut self.adam);
        self.pool.install(|| {
            let n = if clip > 0.0 { clip_grad_norm(grads, range.clone(), clip) } else { grad_norm(grads, range.clone()) };
            adam.step(group, range, params, grads, lr);
            n
        })
    }

    /// ELBO terms without gradients (validation); fixed noise seed so epochs compare.
    pub fn evaluate(&mut self, batch: &Batch, seed: u64) -> ElboTerms {
        self.pass(batch, Pass::Evaluate, Some(seed), 0..0)
    }
}

impl Batch {
    /// Split into `n` contiguous shards (some may be empty when `size < n`), reusing the shards'
    /// buffers so that a training step does not allocate.
    pub fn split_into(&self, n: usize, shards: &mut Vec<Batch>) {
        let per = self.size.div_ceil(n.max(1));
        let width = |v: &Vec<f32>| v.len() / self.size.max(1);
        let (o, a, g, s) = (width(&self.obs), width(&self.act), width(&self.goal), width(&self.score));
        shards.resize_with(n, Batch::default);
        for (i, sh) in shards.iter_mut().enumerate() {
            let (lo, hi) = ((i * per).min(self.size), ((i + 1) * per).min(self.size));
            sh.size = hi - lo;
            for (dst, src, w) in
                [(&mut sh.obs, &self.obs, o), (&mut sh.act, &self.act, a), (&mut sh.goal, &self.goal, g), (&mut sh.score, &self.score, s)]
            {
                dst.clear();
                dst.extend_from_slice(&src[lo * w..hi * w]);
            }
        }
    }
}

impl Trainer {
    /// A joint step: one full forward/backward and Adam on every parameter at `lr` (what a plain
    /// framework training loop does; used to compare against PyTorch's step).
    pub fn joint_step(&mut self, batch: &Batch, lr: f32) -> ElboTerms {
        let all = 0..self.model.num_params();
        let seed = self.seed.wrapping_add(self.step.wrapping_mul(2));
        let terms = self.pass(batch, Pass::Full, Some(seed), all.clone());
        let (grads, params, adam) = (&self.grads, &mut self.params, &mut self.adam);
        self.pool.install(|| adam.step(GROUP_E, all, params, grads, lr));
        self.step += 1;
        terms
    }
}
