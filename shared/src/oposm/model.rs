//! OPOSM's skill model (`SkillModelStateDependentPrior` of `b-freed/skill_learning`, with the
//! settings its AntMaze runs used: a state-action sequence encoder, an MLP abstract dynamics
//! that reads s_0, per-element standard deviations and a Gaussian MLP policy), on raw
//! observations, with the gradients of its E-step and M-step losses.
//!
//! Networks (h = `hidden`, every tower `Linear-ReLU-Linear`):
//! - encoder q(z | s_0..s_{T-1}, a_0..a_{T-1}): an embedding MLP of each state (two ReLU layers),
//!   `[embedding, a_t]` through a bidirectional GRU, and the GRU's output at the last step (the
//!   forward direction's final state beside the backward direction's first) into a mean and a
//!   softplus standard-deviation tower;
//! - abstract dynamics p(s_{T-1} | s_0, z), low-level policy pi(a_t | s_t, z) and skill prior
//!   p(z | s_0): a two-layer ReLU trunk, then a mean and a standard-deviation tower.
//!
//! The tensors carry the names of the authors' PyTorch modules (`encoder.rnn.weight_ih_l0`,
//! `decoder.ll_policy.mean_layer.2.bias`, ...), so a state dict crosses either way.
//!
//! Losses over a batch of B windows of T steps, both divided by B*T as theirs are:
//! - E-step (encoder only): -log pi(a | s, z) - beta log p(z | s_0) + beta log q(z), at one
//!   reparameterised sample z ~ q (no s_T term);
//! - M-step (dynamics, policy, prior): -alpha log p(s_T | s_0, z) - log pi(a | s, z)
//!   - beta log p(z | s_0), at a fresh sample from the updated encoder.

use super::config::OposmModelConfig;
use super::windows::OposmBatch;
use crate::nn::dist::{gaussian_kl, gaussian_log_lik, reparameterise, reparameterise_backward};
use crate::nn::gru::{Gru, GruCache};
use crate::nn::mlp::{Mlp, MlpCache};
use crate::nn::ops::ensure;
use crate::nn::params::ParamLayout;
use crate::nn::tower::{TowerCache, TowerGaussian};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::ops::Range;

#[derive(Clone, Debug)]
pub struct Encoder {
    pub block: Range<usize>,
    pub emb: Mlp,
    pub rnn: Gru,
    pub head: TowerGaussian,
}

/// A generative network in its own block of the parameter buffer.
#[derive(Clone, Debug)]
pub struct Net {
    pub block: Range<usize>,
    pub net: TowerGaussian,
}

impl Net {
    /// Forward over `rows` inputs with the whole parameter buffer `params`.
    pub fn forward(&self, params: &[f32], x: &[f32], rows: usize, c: &mut TowerCache) {
        self.net.forward(&params[self.block.clone()], x, rows, c);
    }
    /// The mean alone.
    pub fn forward_mean(&self, params: &[f32], x: &[f32], rows: usize, c: &mut TowerCache) {
        self.net.forward_mean(&params[self.block.clone()], x, rows, c);
    }
    fn backward(&self, params: &[f32], grads: &mut [f32], c: &mut TowerCache, dmean: &[f32], dstd: &mut [f32], dx: Option<(&mut [f32], bool)>) {
        let b = self.block.clone();
        self.net.backward(&params[b.clone()], &mut grads[b], c, dmean, dstd, dx);
    }
}

#[derive(Clone, Debug)]
pub struct OposmModel {
    pub cfg: OposmModelConfig,
    pub layout: ParamLayout,
    pub encoder: Encoder,
    pub dynamics: Net,
    pub policy: Net,
    pub prior: Net,
    /// The E-step's parameters (the encoder) and the M-step's (everything else).
    pub encoder_params: Range<usize>,
    pub generative_params: Range<usize>,
}

fn net(layout: &mut ParamLayout, block: &str, inp: usize, h: usize, out: usize, min_std: f32) -> Net {
    layout.begin_block(block);
    let net = TowerGaussian::new(layout, "", inp, &[h, h], h, out, min_std);
    Net { block: layout.end_block(), net }
}

impl OposmModel {
    pub fn new(cfg: &OposmModelConfig) -> Self {
        let (o, a, h, z) = (cfg.obs_dim, cfg.act_dim, cfg.hidden, cfg.skill_dim);
        assert!(o > 0 && a > 0, "obs_dim and act_dim must be bound before building the model");
        let mut layout = ParamLayout::new();
        layout.begin_block("encoder");
        let emb = Mlp::new(&mut layout, "emb_layer", &[o, h, h], true);
        let rnn = Gru::new(&mut layout, "rnn", h + a, h, cfg.gru_layers, true);
        let head = TowerGaussian::new(&mut layout, "", 2 * h, &[], h, z, cfg.min_std);
        let encoder = Encoder { block: layout.end_block(), emb, rnn, head };
        let encoder_params = encoder.block.clone();
        let dynamics = net(&mut layout, "decoder.abstract_dynamics", o + z, h, o, cfg.min_std);
        let policy = net(&mut layout, "decoder.ll_policy", o + z, h, a, cfg.min_std);
        let prior = net(&mut layout, "prior", o, h, z, cfg.min_std);
        let generative_params = encoder_params.end..layout.len();
        OposmModel { cfg: cfg.clone(), layout, encoder, dynamics, policy, prior, encoder_params, generative_params }
    }

    pub fn num_params(&self) -> usize {
        self.layout.len()
    }

    /// FLOPs of one forward pass of every network over `b` windows.
    pub fn forward_flops(&self, b: usize) -> f64 {
        let t = self.cfg.horizon;
        let e = &self.encoder;
        e.emb.flops(t * b) + e.rnn.flops(t, b) + e.head.flops(b) + self.policy.net.flops(t * b) + self.prior.net.flops(b) + self.dynamics.net.flops(b)
    }
}

/// What a pass measured, summed over its windows (not averaged).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OposmTerms {
    /// sum log pi(a_t | s_t, z) over steps and action entries.
    pub log_pi: f64,
    /// sum log p(z | s_0) and sum log q(z) at the sampled z.
    pub log_prior: f64,
    pub log_post: f64,
    /// sum log p(s_T | s_0, z) over state entries (M-step and evaluation only).
    pub log_st: f64,
    /// sum KL(q || p) in closed form (evaluation only).
    pub kl: f64,
    /// sum of the x-y distance between the predicted mean s_T and the real one (metres).
    pub st_xy_error: f64,
    /// sum of squared errors of the policy's mean action.
    pub action_se: f64,
}

impl OposmTerms {
    pub fn add(&mut self, o: &OposmTerms) {
        self.log_pi += o.log_pi;
        self.log_prior += o.log_prior;
        self.log_post += o.log_post;
        self.log_st += o.log_st;
        self.kl += o.kl;
        self.st_xy_error += o.st_xy_error;
        self.action_se += o.action_se;
    }
    pub fn is_finite(&self) -> bool {
        [self.log_pi, self.log_prior, self.log_post, self.log_st, self.kl].iter().all(|v| v.is_finite())
    }
}

/// Which losses a pass computes, and which gradients.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OposmPass {
    /// The E-step loss; gradients of the encoder.
    Expectation,
    /// The M-step loss; gradients of the dynamics, policy and prior.
    Maximisation,
    /// Every term, no gradients (validation).
    Evaluate,
    /// `Evaluate` at the posterior means (no sampling noise).
    EvaluateAtMeans,
}

/// Activations and gradient scratch of one shard, reused across steps.
#[derive(Clone, Debug, Default)]
pub struct OposmWorkspace {
    obs_tm: Vec<f32>,
    act_tm: Vec<f32>,
    emb: MlpCache,
    x: Vec<f32>,
    gru: GruCache,
    hn: Vec<f32>,
    head: TowerCache,
    eps: Vec<f32>,
    z: Vec<f32>,
    pol_in: Vec<f32>,
    policy: TowerCache,
    prior: TowerCache,
    dyn_in: Vec<f32>,
    dynamics: TowerCache,
    d_mean: Vec<f32>,
    d_std: Vec<f32>,
    d_in: Vec<f32>,
    dz: Vec<f32>,
    d_qmean: Vec<f32>,
    d_qstd: Vec<f32>,
    d_hn: Vec<f32>,
    d_gru: Vec<f32>,
    d_x: Vec<f32>,
    d_emb: Vec<f32>,
}

impl OposmWorkspace {
    /// The sampled skills `[B][Z]` of the last pass.
    pub fn skills(&self) -> &[f32] {
        &self.z
    }
}

fn zeroed(buf: &mut Vec<f32>, n: usize) {
    ensure(buf, n);
    buf.fill(0.0);
}

impl OposmModel {
    /// One pass over a shard: the losses' terms (summed over its windows) and, for the E- and
    /// M-step passes, the gradients of `scale` times that step's loss sum, accumulated into
    /// `grads` (pass `scale = 1 / (B * T)` for the whole batch's B to get their loss).
    #[allow(clippy::too_many_arguments)]
    pub fn shard(
        &self,
        params: &[f32],
        batch: &OposmBatch,
        seed: u64,
        pass: OposmPass,
        (alpha, beta): (f32, f32),
        scale: f32,
        grads: &mut [f32],
        w: &mut OposmWorkspace,
    ) -> OposmTerms {
        let c = &self.cfg;
        let (b, t, o, a, z) = (batch.size, c.horizon, c.obs_dim, c.act_dim, c.skill_dim);
        self.encode(params, batch, seed, pass == OposmPass::EvaluateAtMeans, w);
        let mut terms = OposmTerms::default();

        // Policy on every step, [s_t, z] with rows t*B + b.
        let pw = o + z;
        ensure(&mut w.pol_in, t * b * pw);
        for r in 0..t * b {
            w.pol_in[r * pw..r * pw + o].copy_from_slice(&w.obs_tm[r * o..(r + 1) * o]);
            w.pol_in[r * pw + o..(r + 1) * pw].copy_from_slice(&w.z[(r % b) * z..(r % b + 1) * z]);
        }
        self.policy.forward(params, &w.pol_in, t * b, &mut w.policy);
        self.prior.forward(params, &w.obs_tm[..b * o], b, &mut w.prior);

        zeroed(&mut w.d_mean, t * b * a);
        zeroed(&mut w.d_std, t * b * a);
        let pi_scale = if pass == OposmPass::Evaluate || pass == OposmPass::EvaluateAtMeans { 0.0 } else { -scale };
        terms.log_pi = gaussian_log_lik(&w.act_tm, w.policy.mean(), &w.policy.std, pi_scale, &mut w.d_mean, &mut w.d_std);
        terms.action_se = w.policy.mean().iter().zip(&w.act_tm).map(|(m, x)| ((m - x) as f64).powi(2)).sum();

        match pass {
            OposmPass::Expectation => {
                // d(loss)/dz from the policy, through its input.
                zeroed(&mut w.d_in, t * b * pw);
                self.policy.backward(params, grads, &mut w.policy, &w.d_mean, &mut w.d_std, Some((&mut w.d_in, false)));
                zeroed(&mut w.dz, b * z);
                for r in 0..t * b {
                    let bi = r % b;
                    for (d, g) in w.dz[bi * z..(bi + 1) * z].iter_mut().zip(&w.d_in[r * pw + o..(r + 1) * pw]) {
                        *d += g;
                    }
                }
                // -beta log p(z | s_0): through z only (the prior is not the E-step's).
                zeroed(&mut w.d_mean, b * z);
                zeroed(&mut w.d_std, b * z);
                terms.log_prior = gaussian_log_lik(&w.z, w.prior.mean(), &w.prior.std, -beta * scale, &mut w.d_mean, &mut w.d_std);
                for (d, g) in w.dz.iter_mut().zip(&w.d_mean) {
                    *d -= g;
                }
                // +beta log q(z): through z and through q's own mean and deviation.
                zeroed(&mut w.d_qmean, b * z);
                zeroed(&mut w.d_qstd, b * z);
                terms.log_post = gaussian_log_lik(&w.z, w.head.mean(), &w.head.std, beta * scale, &mut w.d_qmean, &mut w.d_qstd);
                for (d, g) in w.dz.iter_mut().zip(&w.d_qmean) {
                    *d -= g;
                }
                reparameterise_backward(&w.dz, &w.eps, &mut w.d_qmean, &mut w.d_qstd);
                self.encoder_backward(params, batch.size, grads, w);
            }
            OposmPass::Maximisation => {
                self.policy.backward(params, grads, &mut w.policy, &w.d_mean, &mut w.d_std, None);
                zeroed(&mut w.d_mean, b * z);
                zeroed(&mut w.d_std, b * z);
                terms.log_prior = gaussian_log_lik(&w.z, w.prior.mean(), &w.prior.std, -beta * scale, &mut w.d_mean, &mut w.d_std);
                self.prior.backward(params, grads, &mut w.prior, &w.d_mean, &mut w.d_std, None);
                self.dynamics_forward(params, b, w);
                zeroed(&mut w.d_mean, b * o);
                zeroed(&mut w.d_std, b * o);
                let st = &w.obs_tm[(t - 1) * b * o..t * b * o];
                terms.log_st = gaussian_log_lik(st, w.dynamics.mean(), &w.dynamics.std, -alpha * scale, &mut w.d_mean, &mut w.d_std);
                terms.st_xy_error = xy_error(w.dynamics.mean(), st, b, o);
                self.dynamics.backward(params, grads, &mut w.dynamics, &w.d_mean, &mut w.d_std, None);
            }
            OposmPass::Evaluate | OposmPass::EvaluateAtMeans => {
                let mut scratch = (vec![0.0; b * z], vec![0.0; b * z]);
                terms.log_prior = gaussian_log_lik(&w.z, w.prior.mean(), &w.prior.std, 0.0, &mut scratch.0, &mut scratch.1);
                terms.log_post = gaussian_log_lik(&w.z, w.head.mean(), &w.head.std, 0.0, &mut scratch.0, &mut scratch.1);
                let mut s2 = (vec![0.0; b * z], vec![0.0; b * z]);
                terms.kl = gaussian_kl(w.head.mean(), &w.head.std, w.prior.mean(), &w.prior.std, 0.0, &mut s2.0, &mut s2.1, None);
                self.dynamics_forward(params, b, w);
                let st = &w.obs_tm[(t - 1) * b * o..t * b * o];
                let mut s3 = (vec![0.0; b * o], vec![0.0; b * o]);
                terms.log_st = gaussian_log_lik(st, w.dynamics.mean(), &w.dynamics.std, 0.0, &mut s3.0, &mut s3.1);
                terms.st_xy_error = xy_error(w.dynamics.mean(), st, b, o);
            }
        }
        terms
    }

    /// The encoder's forward pass: time-major inputs, the GRU summary and a sample z (the
    /// posterior mean if `at_means`) in `w`.
    fn encode(&self, params: &[f32], batch: &OposmBatch, seed: u64, at_means: bool, w: &mut OposmWorkspace) {
        let c = &self.cfg;
        let (b, t, o, a, h, z) = (batch.size, c.horizon, c.obs_dim, c.act_dim, c.hidden, c.skill_dim);
        ensure(&mut w.obs_tm, t * b * o);
        ensure(&mut w.act_tm, t * b * a);
        for bi in 0..b {
            for ti in 0..t {
                let (src, dst) = (bi * t + ti, ti * b + bi);
                w.obs_tm[dst * o..(dst + 1) * o].copy_from_slice(&batch.obs[src * o..(src + 1) * o]);
                w.act_tm[dst * a..(dst + 1) * a].copy_from_slice(&batch.act[src * a..(src + 1) * a]);
            }
        }
        let e = &self.encoder;
        let pe = &params[e.block.clone()];
        e.emb.forward(pe, &w.obs_tm, t * b, &mut w.emb);
        let xw = h + a;
        ensure(&mut w.x, t * b * xw);
        for r in 0..t * b {
            w.x[r * xw..r * xw + h].copy_from_slice(&w.emb.output()[r * h..(r + 1) * h]);
            w.x[r * xw + h..(r + 1) * xw].copy_from_slice(&w.act_tm[r * a..(r + 1) * a]);
        }
        e.rnn.forward(pe, &w.x, t, b, None, &mut w.gru);
        // `feats[:, -1]`: the output at the last step, both directions.
        let go = e.rnn.out_dim();
        ensure(&mut w.hn, b * go);
        w.hn.copy_from_slice(&w.gru.output()[(t - 1) * b * go..t * b * go]);
        e.head.forward(pe, &w.hn, b, &mut w.head);
        ensure(&mut w.eps, b * z);
        if at_means {
            w.eps.fill(0.0);
        } else {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            w.eps.iter_mut().for_each(|e| *e = StandardNormal.sample(&mut rng));
        }
        ensure(&mut w.z, b * z);
        reparameterise(w.head.mean(), &w.head.std, &w.eps, &mut w.z);
    }

    /// The abstract dynamics on `[s_0, z]`.
    fn dynamics_forward(&self, params: &[f32], b: usize, w: &mut OposmWorkspace) {
        let (o, z) = (self.cfg.obs_dim, self.cfg.skill_dim);
        let dw = o + z;
        ensure(&mut w.dyn_in, b * dw);
        for bi in 0..b {
            w.dyn_in[bi * dw..bi * dw + o].copy_from_slice(&w.obs_tm[bi * o..(bi + 1) * o]);
            w.dyn_in[bi * dw + o..(bi + 1) * dw].copy_from_slice(&w.z[bi * z..(bi + 1) * z]);
        }
        self.dynamics.forward(params, &w.dyn_in, b, &mut w.dynamics);
    }

    /// From `w.d_qmean`, `w.d_qstd` (the loss's gradient w.r.t. q's mean and deviation) back
    /// through the head, the GRU and the embedding into the encoder's gradients.
    fn encoder_backward(&self, params: &[f32], b: usize, grads: &mut [f32], w: &mut OposmWorkspace) {
        let c = &self.cfg;
        let (t, h) = (c.horizon, c.hidden);
        let e = &self.encoder;
        let blk = e.block.clone();
        let (pe, ge) = (&params[blk.clone()], &mut grads[blk]);
        let go = e.rnn.out_dim();
        ensure(&mut w.d_hn, b * go);
        e.head.backward(pe, ge, &mut w.head, &w.d_qmean, &mut w.d_qstd, Some((&mut w.d_hn, false)));
        zeroed(&mut w.d_gru, t * b * go);
        w.d_gru[(t - 1) * b * go..].copy_from_slice(&w.d_hn);
        let xw = e.rnn.inp;
        ensure(&mut w.d_x, t * b * xw);
        e.rnn.backward(pe, ge, &w.d_gru, &mut w.gru, Some(&mut w.d_x));
        ensure(&mut w.d_emb, t * b * h);
        for r in 0..t * b {
            w.d_emb[r * h..(r + 1) * h].copy_from_slice(&w.d_x[r * xw..r * xw + h]);
        }
        e.emb.backward(pe, ge, &mut w.emb, &w.d_emb, None);
    }
}

/// Sum over `b` rows of the x-y distance between predicted and real states.
fn xy_error(pred: &[f32], real: &[f32], b: usize, o: usize) -> f64 {
    (0..b).map(|i| (((pred[i * o] - real[i * o]).powi(2) + (pred[i * o + 1] - real[i * o + 1]).powi(2)) as f64).sqrt()).sum()
}
