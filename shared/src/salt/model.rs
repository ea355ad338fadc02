//! The SALT world model: every network of the paper's appendix in one flat parameter buffer,
//! and the ELBO of eq. (3) with its exact gradient, over a shard of training windows.
//!
//! Parameter order: the encoders first (state encoder q_phi, skill encoder q_chi: the E-step
//! group), then the generative part (skill prior, dynamics, segment decoder, observation decoder,
//! score model, low-level policy: the M-step group), so each group is one contiguous range.
//!
//! Shapes inside a shard of B windows (T = K*H, boundaries t = kH):
//! - observations time-major `[T+1][B][obs]`, actions `[T][B][act]`;
//! - boundary states `[K+1][B][S]`, skills `[K][B][Z]` (row `k*B + b`);
//! - segment-decoder and policy rows `(k, j, b)`, which are time-major rows `t*B + b` with
//!   `t = kH + j` (policy) or `t = kH + j + 1` (decoded observation).

use super::config::ModelConfig;
use crate::nn::dist::{gaussian_kl, gaussian_log_lik, reparameterise, reparameterise_backward};
use crate::nn::gru::{Gru, GruCache};
use crate::nn::linear::Linear;
use crate::nn::mlp::{GaussianCache, GaussianHead, GaussianMlp, GaussianMlpCache, Mlp, MlpCache};
use crate::nn::ops::ensure;
use crate::nn::params::ParamLayout;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::ops::Range;

/// State encoder q_phi(S_k | h_k): obs embedding MLP, [emb, a_{t-1}] -> causal GRU -> Gaussian head.
#[derive(Clone, Debug)]
pub struct StateEncoder {
    pub block: Range<usize>,
    pub embed: Mlp,
    pub gru: Gru,
    pub head: GaussianHead,
}

/// Skill encoder q_chi(z_k | tau_k, S_k): obs embedding, [emb, a_t] -> bidirectional GRU summary,
/// concatenated with a linear embedding of S_k -> Gaussian head.
#[derive(Clone, Debug)]
pub struct SkillEncoder {
    pub block: Range<usize>,
    pub embed: Mlp,
    pub gru: Gru,
    pub state_embed: Linear,
    pub head: GaussianHead,
}

/// A generative network: MLP trunk and Gaussian head in its own block.
#[derive(Clone, Debug)]
pub struct Net {
    pub block: Range<usize>,
    pub mlp: GaussianMlp,
}

#[derive(Clone, Debug)]
pub struct SaltModel {
    pub cfg: ModelConfig,
    pub layout: ParamLayout,
    /// `None` in the raw-state variant (OPOSM-like baseline): S_k is the normalised o_{kH}.
    pub state_encoder: Option<StateEncoder>,
    pub skill_encoder: SkillEncoder,
    pub prior: Net,
    pub dynamics: Net,
    pub segment_decoder: Net,
    pub obs_decoder: Net,
    pub score: Net,
    pub policy: Net,
    /// The goal-conditioned skill proposal q(z | S, g) (`ModelConfig::skill_proposal_hidden`),
    /// outside both groups: EM does not train it.
    pub proposal: Option<Net>,
    /// E-step group (encoders) and M-step group (generative networks).
    pub encoder_params: Range<usize>,
    pub generative_params: Range<usize>,
}

fn net(layout: &mut ParamLayout, name: &str, inp: usize, hidden: usize, out: usize, min_std: f32) -> Net {
    layout.begin_block(name);
    let mlp = GaussianMlp::new(layout, "net", inp, &[hidden, hidden], out, min_std);
    Net { block: layout.end_block(), mlp }
}

/// The segment decoder's rows, shared by its forward and backward: for segment k, step j and
/// window b, `f(row, alpha, i0, i1)` with row `(k*H + j)*B + b` of the interpolated input
/// `(1 - alpha) S_k + alpha S_{k+1}`, alpha = (j+1)/H, and `i0`, `i1` the rows of S_k (also of
/// z_k) and S_{k+1} in the segment-major `[K+1][B]` state buffer.
fn for_each_interpolated_row(k: usize, hh: usize, b: usize, mut f: impl FnMut(usize, f32, usize, usize)) {
    for ki in 0..k {
        for j in 0..hh {
            let alpha = (j + 1) as f32 / hh as f32;
            for bi in 0..b {
                f((ki * hh + j) * b + bi, alpha, ki * b + bi, (ki + 1) * b + bi);
            }
        }
    }
}

impl SaltModel {
    pub fn new(cfg: &ModelConfig) -> Self {
        let c = cfg.clone();
        let (h, s, z, o, a, g) = (c.hidden, c.state_dim, c.skill_dim, c.obs_dim, c.act_dim, c.goal_dim);
        assert!(o > 0 && a > 0, "obs_dim and act_dim must be bound before building the model");
        let mut layout = ParamLayout::new();
        assert!(c.state_abstraction || s == o, "the raw-state variant needs state_dim == obs_dim");
        let state_encoder = c.state_abstraction.then(|| {
            layout.begin_block("state_encoder");
            let embed = Mlp::new(&mut layout, "embed", &[o, h, h], true);
            let gru = Gru::new(&mut layout, "gru", h + a, h, c.gru_layers, false);
            let head = GaussianHead::new(&mut layout, "head", h, s, c.min_std);
            StateEncoder { block: layout.end_block(), embed, gru, head }
        });
        layout.begin_block("skill_encoder");
        let sk_embed = Mlp::new(&mut layout, "embed", &[o, h, h], true);
        let sk_gru = Gru::new(&mut layout, "gru", h + a, h, c.gru_layers, true);
        let state_embed = Linear::new(&mut layout, "state_embed", s, h);
        let sk_head = GaussianHead::new(&mut layout, "head", 3 * h, z, c.min_std);
        let skill_encoder = SkillEncoder { block: layout.end_block(), embed: sk_embed, gru: sk_gru, state_embed, head: sk_head };
        let encoder_params = 0..layout.len();
        let prior = net(&mut layout, "skill_prior", s, h, z, c.min_std);
        let dynamics = net(&mut layout, "dynamics", s + z, h, s, c.min_std);
        let segment_decoder = net(&mut layout, "segment_decoder", s + z, h, o, c.min_std);
        let obs_decoder = net(&mut layout, "obs_decoder", s, h, o, c.min_std);
        let score = net(&mut layout, "score", s + z + g, h, 1, c.min_std);
        let policy = net(&mut layout, "policy", o + z, c.policy_width(), a, c.min_std);
        let generative_params = encoder_params.end..layout.len();
        let proposal = c.skill_proposal_hidden.map(|w| net(&mut layout, "skill_proposal", c.proposal_input_dim() + g, w, z, c.min_std));
        SaltModel {
            cfg: c,
            layout,
            state_encoder,
            skill_encoder,
            prior,
            dynamics,
            segment_decoder,
            obs_decoder,
            score,
            policy,
            proposal,
            encoder_params,
            generative_params,
        }
    }

    pub fn num_params(&self) -> usize {
        self.layout.len()
    }

    /// Multiply-add FLOPs of one forward pass over `b` windows (backward is about twice this).
    pub fn forward_flops(&self, b: usize) -> f64 {
        let c = &self.cfg;
        let (k, hh, t1) = (c.segments, c.segment_len, c.window() + 1);
        let sk = &self.skill_encoder;
        let se = self.state_encoder.as_ref().map_or(0.0, |se| se.embed.flops(t1 * b) + se.gru.flops(t1, b) + se.head.flops((k + 1) * b));
        se + sk.embed.flops(hh * k * b)
            + sk.gru.flops(hh, k * b)
            + sk.state_embed.flops(k * b)
            + sk.head.flops(k * b)
            + self.generative_forward_flops(b)
    }

    /// Forward FLOPs of the generative networks alone (their backward is about twice this).
    pub fn generative_forward_flops(&self, b: usize) -> f64 {
        let c = &self.cfg;
        let (k, hh) = (c.segments, c.segment_len);
        self.prior.mlp.flops(k * b)
            + self.dynamics.mlp.flops(k * b)
            + self.segment_decoder.mlp.flops(k * hh * b)
            + self.obs_decoder.mlp.flops(b)
            + self.score.mlp.flops(k * b)
            + self.policy.mlp.flops(k * hh * b)
    }
}

/// Training windows, batch-major and already normalised: observations `[B][T+1][obs]`, actions
/// `[B][T][act]`, goals `[B][goal]`, score targets `[B][K]` (u_k at the end of segment k).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub goal: Vec<f32>,
    pub score: Vec<f32>,
}

impl Batch {
    pub fn zeros(cfg: &ModelConfig, b: usize) -> Self {
        let t = cfg.window();
        Batch {
            size: b,
            obs: vec![0.0; b * (t + 1) * cfg.obs_dim],
            act: vec![0.0; b * t * cfg.act_dim],
            goal: vec![0.0; b * cfg.goal_dim],
            score: vec![0.0; b * cfg.segments],
        }
    }
}

/// Per-window ELBO terms (log-likelihoods and KLs), averaged over the batch.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ElboTerms {
    pub rec_o0: f64,
    pub rec_segment: f64,
    pub score: f64,
    pub policy: f64,
    pub kl_s0: f64,
    pub kl_s: f64,
    pub kl_z: f64,
    /// Not an ELBO term: mean squared error of the policy's mean action (per action entry).
    pub action_mse: f64,
}

impl ElboTerms {
    pub fn elbo(&self) -> f64 {
        self.rec_o0 + self.rec_segment + self.score + self.policy - self.kl_s0 - self.kl_s - self.kl_z
    }
    pub fn loss(&self) -> f64 {
        -self.elbo()
    }
    pub fn add_scaled(&mut self, o: &ElboTerms, w: f64) {
        self.rec_o0 += w * o.rec_o0;
        self.rec_segment += w * o.rec_segment;
        self.score += w * o.score;
        self.policy += w * o.policy;
        self.kl_s0 += w * o.kl_s0;
        self.kl_s += w * o.kl_s;
        self.kl_z += w * o.kl_z;
        self.action_mse += w * o.action_mse;
    }
    pub fn is_finite(&self) -> bool {
        self.elbo().is_finite()
    }
}

/// Which gradients a backward pass must produce.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pass {
    /// Forward only (evaluation).
    Evaluate,
    /// Forward only, with every posterior replaced by its mean (no sampling noise): diagnostics
    /// read the boundary states, skills and score predictions from the workspace afterwards.
    PosteriorMeans,
    /// Gradients of the generative networks only; the encoders are held fixed (M-step).
    Generative,
    /// Gradients of everything, of the whole ELBO (a joint step; the E-step with
    /// `SkillEStep::Elbo`).
    Full,
    /// `Full` with every posterior at its mean (no sampling noise): deterministic, so another
    /// implementation can reproduce the gradients (the PyTorch reference test).
    FullAtMeans,
    /// The E-step of eq. (4): like `Full`, except that the skill encoder's gradient is that of
    /// the policy term and the skill KL alone; the state encoder still gets the whole ELBO's.
    Expectation,
}

/// Activations and scratch of one shard; reused across steps.
#[derive(Clone, Debug, Default)]
pub struct Workspace {
    obs_tm: Vec<f32>,
    act_tm: Vec<f32>,
    se_embed: MlpCache,
    se_x: Vec<f32>,
    se_gru: GruCache,
    se_hb: Vec<f32>,
    se_head: GaussianCache,
    eps_s: Vec<f32>,
    s: Vec<f32>,
    sk_embed: MlpCache,
    sk_x: Vec<f32>,
    sk_gru: GruCache,
    sk_cat: Vec<f32>,
    sk_semb: Vec<f32>,
    sk_head: GaussianCache,
    eps_z: Vec<f32>,
    z: Vec<f32>,
    prior: GaussianMlpCache,
    dyn_in: Vec<f32>,
    dynamics: GaussianMlpCache,
    dec_in: Vec<f32>,
    decoder: GaussianMlpCache,
    obs_dec: GaussianMlpCache,
    score_in: Vec<f32>,
    score_target: Vec<f32>,
    score: GaussianMlpCache,
    pol_in: Vec<f32>,
    policy: GaussianMlpCache,
    // Gradient scratch.
    d_ms: Vec<f32>,
    d_ss: Vec<f32>,
    d_s: Vec<f32>,
    d_mz: Vec<f32>,
    d_sz: Vec<f32>,
    d_z: Vec<f32>,
    d_z_elbo: Vec<f32>,
    d_mean: Vec<f32>,
    d_std: Vec<f32>,
    d_prior_mean: Vec<f32>,
    d_prior_std: Vec<f32>,
    d_in: Vec<f32>,
    d_cat: Vec<f32>,
    d_hb: Vec<f32>,
    d_gru_out: Vec<f32>,
    d_gru_x: Vec<f32>,
    d_emb: Vec<f32>,
}

impl Pass {
    pub fn forward_only(self) -> bool {
        matches!(self, Pass::Evaluate | Pass::PosteriorMeans)
    }
}

/// Reparameterisation noise: standard normal, or zero at the posterior means.
fn sample_noise(eps: &mut [f32], pass: Pass, rng: &mut impl rand::Rng) {
    if matches!(pass, Pass::PosteriorMeans | Pass::FullAtMeans) {
        eps.fill(0.0);
    } else {
        eps.iter_mut().for_each(|e| *e = StandardNormal.sample(rng));
    }
}

impl Workspace {
    /// After a pass over a shard of B windows: the boundary states `[K+1][B][S]`.
    pub fn boundary_states(&self) -> &[f32] {
        &self.s
    }
    /// The skills `[K][B][Z]`.
    pub fn skills(&self) -> &[f32] {
        &self.z
    }
    /// The skill posterior's standard deviations, laid out as `skills`.
    pub fn skill_stds(&self) -> &[f32] {
        &self.sk_head.std
    }
    /// The segment decoder's predicted means of o_1..o_T, time-major rows `(t - 1) * B + b`.
    pub fn reconstructions(&self) -> &[f32] {
        &self.decoder.head.mean
    }
    /// The score model's predicted means and the targets, `[K][B]`.
    pub fn scores(&self) -> (&[f32], &[f32]) {
        (&self.score.head.mean, &self.score_target)
    }
}

fn zeroed(buf: &mut Vec<f32>, n: usize) {
    ensure(buf, n);
    buf.fill(0.0);
}

impl SaltModel {
    /// Forward pass (ELBO terms summed over the shard, not averaged) and, per `pass`, the backward
    /// pass into `grads` (same layout as `params`, accumulated). Gradients are of
    /// `loss_scale * (-ELBO sum)`; pass `1 / total_batch` to get the gradient of the mean loss.
    #[allow(clippy::too_many_arguments)]
    pub fn elbo_shard(
        &self,
        params: &[f32],
        batch: &Batch,
        seed: u64,
        pass: Pass,
        loss_scale: f32,
        grads: &mut [f32],
        w: &mut Workspace,
    ) -> ElboTerms {
        self.encode(params, batch, seed, pass, w);
        self.generative_shard(params, batch, pass, loss_scale, grads, w)
    }

    /// The encoders' forward pass: posterior samples S_0..S_K and z_0..z_{K-1} (and the caches
    /// their backward needs) in `w`. Depends on the encoder parameters only, so a later
    /// `generative_shard` on the same batch may reuse it after the generative networks change.
    pub fn encode(&self, params: &[f32], batch: &Batch, seed: u64, pass: Pass, w: &mut Workspace) {
        let c = &self.cfg;
        let (b, k, hh) = (batch.size, c.segments, c.segment_len);
        let (o, a, sd, zd, h) = (c.obs_dim, c.act_dim, c.state_dim, c.skill_dim, c.hidden);
        let t = c.window();
        let t1 = t + 1;
        let kb = k * b;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);

        // ---- inputs to time-major ----
        ensure(&mut w.obs_tm, t1 * b * o);
        ensure(&mut w.act_tm, t * b * a);
        for bi in 0..b {
            for ti in 0..t1 {
                w.obs_tm[(ti * b + bi) * o..(ti * b + bi + 1) * o].copy_from_slice(&batch.obs[(bi * t1 + ti) * o..(bi * t1 + ti + 1) * o]);
            }
            for ti in 0..t {
                w.act_tm[(ti * b + bi) * a..(ti * b + bi + 1) * a].copy_from_slice(&batch.act[(bi * t + ti) * a..(bi * t + ti + 1) * a]);
            }
        }

        // ---- state encoder: S_0..S_K (raw-state variant: the normalised boundary observations) ----
        let xw = h + a;
        let ns = (k + 1) * b * sd;
        ensure(&mut w.s, ns);
        if let Some(se) = &self.state_encoder {
            let pse = &params[se.block.clone()];
            se.embed.forward(pse, &w.obs_tm, t1 * b, &mut w.se_embed);
            zeroed(&mut w.se_x, t1 * b * xw);
            for r in 0..t1 * b {
                w.se_x[r * xw..r * xw + h].copy_from_slice(&w.se_embed.output()[r * h..(r + 1) * h]);
                if r >= b {
                    // a_{t-1} beside o_t; a_{-1} = 0.
                    w.se_x[r * xw + h..(r + 1) * xw].copy_from_slice(&w.act_tm[(r - b) * a..(r - b + 1) * a]);
                }
            }
            se.gru.forward(pse, &w.se_x, t1, b, None, &mut w.se_gru);
            ensure(&mut w.se_hb, (k + 1) * b * h);
            for ki in 0..=k {
                let src = ki * hh * b * h;
                w.se_hb[ki * b * h..(ki + 1) * b * h].copy_from_slice(&w.se_gru.output()[src..src + b * h]);
            }
            se.head.forward(pse, &w.se_hb, (k + 1) * b, &mut w.se_head);
            ensure(&mut w.eps_s, ns);
            sample_noise(&mut w.eps_s, pass, &mut rng);
            reparameterise(&w.se_head.mean, &w.se_head.std, &w.eps_s, &mut w.s);
        } else {
            for ki in 0..=k {
                let src = ki * hh * b * o;
                w.s[ki * b * sd..(ki + 1) * b * sd].copy_from_slice(&w.obs_tm[src..src + b * o]);
            }
        }

        // ---- skill encoder: z_0..z_{K-1} ----
        let sk = &self.skill_encoder;
        let psk = &params[sk.block.clone()];
        // Segment k, step j is time kH + j: time-major rows t*B + b map to [j][k*B + b].
        ensure(&mut w.sk_x, hh * kb * xw);
        {
            let mut seg_obs = std::mem::take(&mut w.d_in);
            ensure(&mut seg_obs, hh * kb * o);
            for j in 0..hh {
                for ki in 0..k {
                    let ti = ki * hh + j;
                    let dst = (j * kb + ki * b) * o;
                    seg_obs[dst..dst + b * o].copy_from_slice(&w.obs_tm[ti * b * o..(ti + 1) * b * o]);
                }
            }
            sk.embed.forward(psk, &seg_obs, hh * kb, &mut w.sk_embed);
            w.d_in = seg_obs;
        }
        for j in 0..hh {
            for ki in 0..k {
                let ti = ki * hh + j;
                for bi in 0..b {
                    let r = j * kb + ki * b + bi;
                    w.sk_x[r * xw..r * xw + h].copy_from_slice(&w.sk_embed.output()[r * h..(r + 1) * h]);
                    w.sk_x[r * xw + h..(r + 1) * xw].copy_from_slice(&w.act_tm[(ti * b + bi) * a..(ti * b + bi + 1) * a]);
                }
            }
        }
        sk.gru.forward(psk, &w.sk_x, hh, kb, None, &mut w.sk_gru);
        sk.state_embed.forward(psk, &w.s[..kb * sd], kb, ensure_ret(&mut w.sk_semb, kb * h));
        ensure(&mut w.sk_cat, kb * 3 * h);
        let go = sk.gru.out_dim();
        for q in 0..kb {
            let last = ((hh - 1) * kb + q) * go;
            let first = q * go;
            let row = &mut w.sk_cat[q * 3 * h..(q + 1) * 3 * h];
            row[..h].copy_from_slice(&w.sk_gru.output()[last..last + h]);
            row[h..2 * h].copy_from_slice(&w.sk_gru.output()[first + h..first + 2 * h]);
            row[2 * h..].copy_from_slice(&w.sk_semb[q * h..(q + 1) * h]);
        }
        sk.head.forward(psk, &w.sk_cat, kb, &mut w.sk_head);
        ensure(&mut w.eps_z, kb * zd);
        sample_noise(&mut w.eps_z, pass, &mut rng);
        ensure(&mut w.z, kb * zd);
        reparameterise(&w.sk_head.mean, &w.sk_head.std, &w.eps_z, &mut w.z);
    }

    /// Everything after `encode` (which must have run on `batch` with the current encoder
    /// parameters): the generative networks' forward pass, the ELBO terms (summed over the
    /// shard) and, per `pass`, the backward pass into `grads`.
    pub fn generative_shard(&self, params: &[f32], batch: &Batch, pass: Pass, loss_scale: f32, grads: &mut [f32], w: &mut Workspace) -> ElboTerms {
        let c = &self.cfg;
        let (b, k, hh) = (batch.size, c.segments, c.segment_len);
        let (o, a, sd, zd, gd, h) = (c.obs_dim, c.act_dim, c.state_dim, c.skill_dim, c.goal_dim, c.hidden);
        let t = c.window();
        let t1 = t + 1;
        let kb = k * b;
        let xw = h + a;
        let ns = (k + 1) * b * sd;
        let sk = &self.skill_encoder;
        let psk = &params[sk.block.clone()];
        let go = sk.gru.out_dim();
        let mut terms = ElboTerms::default();

        // ---- generative networks, forward ----
        let (pp, pd, pdec, pobs, psc, ppol) = (
            &params[self.prior.block.clone()],
            &params[self.dynamics.block.clone()],
            &params[self.segment_decoder.block.clone()],
            &params[self.obs_decoder.block.clone()],
            &params[self.score.block.clone()],
            &params[self.policy.block.clone()],
        );
        self.prior.mlp.forward(pp, &w.s[..kb * sd], kb, &mut w.prior);
        concat2(&mut w.dyn_in, &w.s[..kb * sd], sd, &w.z, zd, kb);
        self.dynamics.mlp.forward(pd, &w.dyn_in, kb, &mut w.dynamics);
        let nd = k * hh * b;
        let dw = sd + zd;
        ensure(&mut w.dec_in, nd * dw);
        for_each_interpolated_row(k, hh, b, |r, alpha, i0, i1| {
            let (s0, s1) = (i0 * sd, i1 * sd);
            for d in 0..sd {
                w.dec_in[r * dw + d] = w.s[s0 + d] + alpha * (w.s[s1 + d] - w.s[s0 + d]);
            }
            w.dec_in[r * dw + sd..(r + 1) * dw].copy_from_slice(&w.z[i0 * zd..(i0 + 1) * zd]);
        });
        self.segment_decoder.mlp.forward(pdec, &w.dec_in, nd, &mut w.decoder);
        self.obs_decoder.mlp.forward(pobs, &w.s[..b * sd], b, &mut w.obs_dec);
        let scw = sd + zd + gd;
        ensure(&mut w.score_in, kb * scw);
        ensure(&mut w.score_target, kb);
        for ki in 0..k {
            for bi in 0..b {
                let r = ki * b + bi;
                w.score_in[r * scw..r * scw + sd].copy_from_slice(&w.s[r * sd..(r + 1) * sd]);
                w.score_in[r * scw + sd..r * scw + dw].copy_from_slice(&w.z[r * zd..(r + 1) * zd]);
                w.score_in[r * scw + dw..(r + 1) * scw].copy_from_slice(&batch.goal[bi * gd..(bi + 1) * gd]);
                w.score_target[r] = batch.score[bi * k + ki];
            }
        }
        self.score.mlp.forward(psc, &w.score_in, kb, &mut w.score);
        let pw = o + zd;
        ensure(&mut w.pol_in, nd * pw);
        for ki in 0..k {
            for j in 0..hh {
                for bi in 0..b {
                    let r = (ki * hh + j) * b + bi;
                    w.pol_in[r * pw..r * pw + o].copy_from_slice(&w.obs_tm[r * o..(r + 1) * o]);
                    w.pol_in[r * pw + o..(r + 1) * pw].copy_from_slice(&w.z[(ki * b + bi) * zd..(ki * b + bi + 1) * zd]);
                }
            }
        }
        self.policy.mlp.forward(ppol, &w.pol_in, nd, &mut w.policy);

        // ---- ELBO terms and their gradients w.r.t. distribution parameters ----
        let ll = -loss_scale; // gradient scale of log-likelihood terms (we descend on -ELBO)
        let kl = loss_scale;
        // beta on the abstract-state KLs (1 = the ELBO of eq. 3); the reported terms stay unweighted.
        let kl_state = loss_scale * c.state_kl_weight;
        let want_grad = !pass.forward_only();
        // Encoder gradients are wanted (an E-step or a joint step).
        let full = matches!(pass, Pass::Full | Pass::FullAtMeans | Pass::Expectation);
        // Eq. (4): the z-gradients of the decoders, score and dynamics go to d_z_elbo, which
        // reaches S through the skill encoder's state embedding but not the skill encoder.
        let eq4 = pass == Pass::Expectation;
        zeroed(&mut w.d_z_elbo, if eq4 { kb * zd } else { 0 });
        zeroed(&mut w.d_s, ns);
        zeroed(&mut w.d_z, kb * zd);
        zeroed(&mut w.d_ms, ns);
        zeroed(&mut w.d_ss, ns);
        zeroed(&mut w.d_mz, kb * zd);
        zeroed(&mut w.d_sz, kb * zd);

        // Policy: log pi(a_t | o_t, z_k).
        let (mut dm, mut ds) = (std::mem::take(&mut w.d_mean), std::mem::take(&mut w.d_std));
        let mut din = std::mem::take(&mut w.d_in);
        zeroed(&mut dm, nd * a);
        zeroed(&mut ds, nd * a);
        terms.policy = gaussian_log_lik(&w.act_tm, &w.policy.head.mean, &w.policy.head.std, ll, &mut dm, &mut ds);
        // Summed over windows like the ELBO terms: per-window mean over its steps and entries.
        terms.action_mse = w.act_tm.iter().zip(&w.policy.head.mean).map(|(x, m)| ((x - m) as f64).powi(2)).sum::<f64>() / (t * a) as f64;
        if want_grad {
            ensure(&mut din, nd * pw);
            let gpol = &mut grads[self.policy.block.clone()];
            self.policy.mlp.backward(ppol, gpol, &mut w.policy, &dm, &mut ds, full.then_some((&mut din, false)));
            // The inputs' gradients feed the encoders: only the E-step needs them.
            if full {
                for r in 0..nd {
                    let (ki, bi) = (r / (hh * b), r % b);
                    add_to(&mut w.d_z[(ki * b + bi) * zd..(ki * b + bi + 1) * zd], &din[r * pw + o..(r + 1) * pw]);
                }
            }
        }
        // Segment decoder: log p(o_{kH+j+1} | interp(S_k, S_{k+1}), z_k).
        zeroed(&mut dm, nd * o);
        zeroed(&mut ds, nd * o);
        terms.rec_segment = gaussian_log_lik(&w.obs_tm[b * o..], &w.decoder.head.mean, &w.decoder.head.std, ll, &mut dm, &mut ds);
        if want_grad {
            ensure(&mut din, nd * dw);
            let gdec = &mut grads[self.segment_decoder.block.clone()];
            self.segment_decoder.mlp.backward(pdec, gdec, &mut w.decoder, &dm, &mut ds, full.then_some((&mut din, false)));
            // The inputs' gradients feed the encoders: only the E-step needs them.
            if full {
                for_each_interpolated_row(k, hh, b, |r, alpha, i0, i1| {
                    let (s0, s1) = (i0 * sd, i1 * sd);
                    for d in 0..sd {
                        let g = din[r * dw + d];
                        w.d_s[s0 + d] += (1.0 - alpha) * g;
                        w.d_s[s1 + d] += alpha * g;
                    }
                    let d_z = if eq4 { &mut w.d_z_elbo } else { &mut w.d_z };
                    add_to(&mut d_z[i0 * zd..(i0 + 1) * zd], &din[r * dw + sd..(r + 1) * dw]);
                });
            }
        }
        // Observation decoder: log p(o_0 | S_0).
        zeroed(&mut dm, b * o);
        zeroed(&mut ds, b * o);
        let abstraction = self.state_encoder.is_some();
        // Raw-state variant: S_0 is o_0, there is nothing to reconstruct.
        terms.rec_o0 =
            if abstraction { gaussian_log_lik(&w.obs_tm[..b * o], &w.obs_dec.head.mean, &w.obs_dec.head.std, ll, &mut dm, &mut ds) } else { 0.0 };
        if want_grad && abstraction {
            ensure(&mut din, b * sd);
            let gobs = &mut grads[self.obs_decoder.block.clone()];
            self.obs_decoder.mlp.backward(pobs, gobs, &mut w.obs_dec, &dm, &mut ds, full.then_some((&mut din, false)));
            // The inputs' gradients feed the encoders: only the E-step needs them.
            if full {
                add_to(&mut w.d_s[..b * sd], &din[..b * sd]);
            }
        }
        // Score model: log p(u_k | S_k, z_k, g).
        zeroed(&mut dm, kb);
        zeroed(&mut ds, kb);
        terms.score = gaussian_log_lik(&w.score_target, &w.score.head.mean, &w.score.head.std, ll, &mut dm, &mut ds);
        if want_grad {
            ensure(&mut din, kb * scw);
            let gsc = &mut grads[self.score.block.clone()];
            self.score.mlp.backward(psc, gsc, &mut w.score, &dm, &mut ds, full.then_some((&mut din, false)));
            // The inputs' gradients feed the encoders: only the E-step needs them.
            if full {
                scatter_state_skill(&din, scw, kb, sd, zd, &mut w.d_s, if eq4 { &mut w.d_z_elbo } else { &mut w.d_z });
            }
        }
        // Abstract-state KLs: KL(q(S_0) || N(0, I)) and KL(q(S_k) || p_psi(S_k | S_{k-1}, z_{k-1})).
        // Raw-state variant: no KL_S0, and the dynamics term is the log-likelihood of the observed
        // next boundary observation, reported as kl_s = -log p so that the ELBO formula holds.
        if abstraction {
            let ones = ensure_ret(&mut w.d_prior_std, b * sd);
            ones.fill(1.0);
            let zeros = ensure_ret(&mut w.d_prior_mean, b * sd);
            zeros.fill(0.0);
            let (m0, s0) = (&w.se_head.mean[..b * sd], &w.se_head.std[..b * sd]);
            terms.kl_s0 = gaussian_kl(m0, s0, &w.d_prior_mean, &w.d_prior_std, kl_state, &mut w.d_ms[..b * sd], &mut w.d_ss[..b * sd], None);
        }
        zeroed(&mut dm, kb * sd);
        zeroed(&mut ds, kb * sd);
        terms.kl_s = if abstraction {
            gaussian_kl(
                &w.se_head.mean[b * sd..],
                &w.se_head.std[b * sd..],
                &w.dynamics.head.mean,
                &w.dynamics.head.std,
                kl_state,
                &mut w.d_ms[b * sd..],
                &mut w.d_ss[b * sd..],
                Some((&mut dm, &mut ds)),
            )
        } else {
            -gaussian_log_lik(&w.s[b * sd..], &w.dynamics.head.mean, &w.dynamics.head.std, ll, &mut dm, &mut ds)
        };
        if want_grad {
            ensure(&mut din, kb * dw);
            let gd_ = &mut grads[self.dynamics.block.clone()];
            self.dynamics.mlp.backward(pd, gd_, &mut w.dynamics, &dm, &mut ds, full.then_some((&mut din, false)));
            // The inputs' gradients feed the encoders: only the E-step needs them.
            if full {
                scatter_state_skill(&din, dw, kb, sd, zd, &mut w.d_s, if eq4 { &mut w.d_z_elbo } else { &mut w.d_z });
            }
        }
        // Skill KL: KL(q_chi(z_k) || p_omega(z_k | S_k)).
        zeroed(&mut dm, kb * zd);
        zeroed(&mut ds, kb * zd);
        terms.kl_z = gaussian_kl(
            &w.sk_head.mean,
            &w.sk_head.std,
            &w.prior.head.mean,
            &w.prior.head.std,
            kl,
            &mut w.d_mz,
            &mut w.d_sz,
            Some((&mut dm, &mut ds)),
        );
        if want_grad {
            ensure(&mut din, kb * sd);
            let gp = &mut grads[self.prior.block.clone()];
            self.prior.mlp.backward(pp, gp, &mut w.prior, &dm, &mut ds, full.then_some((&mut din, false)));
            // The inputs' gradients feed the encoders: only the E-step needs them.
            if full {
                add_to(&mut w.d_s[..kb * sd], &din[..kb * sd]);
            }
        }

        if eq4 {
            // The whole ELBO's path into S through z = mu_chi(., S) + sigma_chi(., S) eps: input
            // gradients only, through the skill head and the state embedding.
            let (mut dmz, mut dsz) = (std::mem::take(&mut dm), std::mem::take(&mut ds));
            zeroed(&mut dmz, kb * zd);
            zeroed(&mut dsz, kb * zd);
            reparameterise_backward(&w.d_z_elbo, &w.eps_z, &mut dmz, &mut dsz);
            ensure(&mut w.d_cat, kb * 3 * h);
            sk.head.backward_input(psk, &w.sk_head, &dmz, &mut dsz, &mut w.d_cat, false);
            state_embedding_columns(&w.d_cat, h, kb, &mut din);
            sk.state_embed.backward_input(psk, kb, &din[..kb * h], &mut w.d_s[..kb * sd], true);
            (dm, ds) = (dmz, dsz);
        }
        if full {
            // ---- skill encoder backward ----
            reparameterise_backward(&w.d_z, &w.eps_z, &mut w.d_mz, &mut w.d_sz);
            let gsk = &mut grads[sk.block.clone()];
            zeroed(&mut w.d_cat, kb * 3 * h);
            let mut dsz = std::mem::take(&mut w.d_sz);
            sk.head.backward(psk, gsk, &w.sk_cat, &w.sk_head, &w.d_mz, &mut dsz, &mut w.d_cat, false);
            w.d_sz = dsz;
            // State embedding of S_k.
            state_embedding_columns(&w.d_cat, h, kb, &mut din);
            let mut dsemb = std::mem::take(&mut w.d_emb);
            ensure(&mut dsemb, kb * sd);
            sk.state_embed.backward(psk, gsk, &w.s[..kb * sd], kb, &din[..kb * h], Some((&mut dsemb, false)));
            add_to(&mut w.d_s[..kb * sd], &dsemb);
            w.d_emb = dsemb;
            // GRU summary: forward state after the last step, reverse state after the first.
            zeroed(&mut w.d_gru_out, hh * kb * go);
            for q in 0..kb {
                let last = ((hh - 1) * kb + q) * go;
                let first = q * go;
                w.d_gru_out[last..last + h].copy_from_slice(&w.d_cat[q * 3 * h..q * 3 * h + h]);
                w.d_gru_out[first + h..first + 2 * h].copy_from_slice(&w.d_cat[q * 3 * h + h..q * 3 * h + 2 * h]);
            }
            backward_embedded_gru(
                &sk.embed,
                &sk.gru,
                psk,
                gsk,
                &w.d_gru_out,
                &mut w.sk_gru,
                &mut w.sk_embed,
                &mut w.d_gru_x,
                &mut w.d_emb,
                hh * kb,
                xw,
            );
        }
        if let (true, Some(se)) = (full, &self.state_encoder) {
            // ---- state encoder backward ----
            let pse = &params[se.block.clone()];
            reparameterise_backward(&w.d_s, &w.eps_s, &mut w.d_ms, &mut w.d_ss);
            let gse = &mut grads[se.block.clone()];
            ensure(&mut w.d_hb, (k + 1) * b * h);
            let mut dss = std::mem::take(&mut w.d_ss);
            se.head.backward(pse, gse, &w.se_hb, &w.se_head, &w.d_ms, &mut dss, &mut w.d_hb, false);
            w.d_ss = dss;
            zeroed(&mut w.d_gru_out, t1 * b * h);
            for ki in 0..=k {
                let dst = ki * hh * b * h;
                w.d_gru_out[dst..dst + b * h].copy_from_slice(&w.d_hb[ki * b * h..(ki + 1) * b * h]);
            }
            backward_embedded_gru(
                &se.embed,
                &se.gru,
                pse,
                gse,
                &w.d_gru_out,
                &mut w.se_gru,
                &mut w.se_embed,
                &mut w.d_gru_x,
                &mut w.d_emb,
                t1 * b,
                xw,
            );
        }
        w.d_mean = dm;
        w.d_std = ds;
        w.d_in = din;
        terms
    }
}

fn ensure_ret(buf: &mut Vec<f32>, n: usize) -> &mut [f32] {
    ensure(buf, n);
    &mut buf[..]
}

/// Backward through `[embedding(o), action] -> GRU` (both encoders): the GRU's input gradient,
/// then the embedding MLP's columns of it (the action columns are data).
#[allow(clippy::too_many_arguments)]
fn backward_embedded_gru(
    embed: &Mlp,
    gru: &Gru,
    p: &[f32],
    g: &mut [f32],
    d_out: &[f32],
    gru_cache: &mut GruCache,
    embed_cache: &mut MlpCache,
    d_x: &mut Vec<f32>,
    d_emb: &mut Vec<f32>,
    rows: usize,
    xw: usize,
) {
    let h = embed.out_dim();
    ensure(d_x, rows * xw);
    gru.backward(p, g, d_out, gru_cache, Some(d_x));
    ensure(d_emb, rows * h);
    for r in 0..rows {
        d_emb[r * h..(r + 1) * h].copy_from_slice(&d_x[r * xw..r * xw + h]);
    }
    embed.backward(p, g, embed_cache, d_emb, None);
}

/// The state-embedding part of the skill head's input gradient: the last `h` of each row's
/// `[forward summary | reverse summary | embedding of S_k]` (`3h` wide), into `out` (`rows x h`).
fn state_embedding_columns(d_cat: &[f32], h: usize, rows: usize, out: &mut Vec<f32>) {
    ensure(out, rows * h);
    for q in 0..rows {
        out[q * h..(q + 1) * h].copy_from_slice(&d_cat[q * 3 * h + 2 * h..(q + 1) * 3 * h]);
    }
}

/// Add the `[S_k | z_k | ...]` input gradients of `rows` rows of width `width` into dS and dz.
fn scatter_state_skill(din: &[f32], width: usize, rows: usize, sd: usize, zd: usize, d_s: &mut [f32], d_z: &mut [f32]) {
    for r in 0..rows {
        add_to(&mut d_s[r * sd..(r + 1) * sd], &din[r * width..r * width + sd]);
        add_to(&mut d_z[r * zd..(r + 1) * zd], &din[r * width + sd..r * width + sd + zd]);
    }
}

fn add_to(dst: &mut [f32], src: &[f32]) {
    dst.iter_mut().zip(src).for_each(|(a, b)| *a += b);
}

/// Rows of `[x | y]`.
fn concat2(out: &mut Vec<f32>, x: &[f32], xw: usize, y: &[f32], yw: usize, rows: usize) {
    ensure(out, rows * (xw + yw));
    for r in 0..rows {
        out[r * (xw + yw)..r * (xw + yw) + xw].copy_from_slice(&x[r * xw..(r + 1) * xw]);
        out[r * (xw + yw) + xw..(r + 1) * (xw + yw)].copy_from_slice(&y[r * yw..(r + 1) * yw]);
    }
}
