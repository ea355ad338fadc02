//! What a trained model knows, measured on held-out windows (`salt inspect`): how much of the
//! agent's position the abstract states carry (a linear probe), how well the score model predicts
//! its target from posterior states, and whether that survives when the states are imagined by
//! the abstract dynamics instead, as in planning. Planning can only work where all three hold.

use super::data::{Normalizer, Windows};
use super::model::{Batch, Pass, SaltModel, Workspace};
use crate::dataset::Dataset;
use crate::nn::mlp::GaussianMlpCache;
use anyhow::{bail, Result};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct Diagnosis {
    /// Held-out windows measured (half fit the probe, half score it).
    pub windows: usize,
    /// R^2 of a linear probe from the boundary state (posterior mean) to the normalised (x, y)
    /// position at that boundary, on the scoring half; one value per boundary k = 0..K.
    pub position_r2: Vec<f64>,
    /// The same probe applied to states imagined by the dynamics from S_0 with the posterior
    /// skills, k = 0..K (k = 0 is the posterior itself).
    pub imagined_position_r2: Vec<f64>,
    /// R^2 of a linear probe from the posterior skill z_k (mean) to the position at the start of
    /// its segment, k = 0..K-1 pooled. High where the states' is low: the position reaches the
    /// decoders through the skills (the skill encoder sees the segment's observations), so the
    /// states, the prior and the dynamics need not carry it, and planning cannot use it.
    pub skill_position_r2: f64,
    /// How much a skill sample says about its segment: over the skill's dimensions, the mean of
    /// the variance of the posterior means across segments over the mean posterior variance.
    /// Below 1, the low-level policy (which trains on samples) sees more posterior noise than
    /// difference between segments in an average dimension.
    pub skill_signal_to_noise: f64,
    /// R^2 of the segment decoder's reconstruction of the (normalised) position, o_1..o_T: whether
    /// the model knows the position at all, in whatever form its latents hold it.
    pub decoded_position_r2: f64,
    /// R^2 of the score model's mean against the target, with posterior states and skills.
    pub score_r2_posterior: f64,
    /// The same with imagined states (posterior skills), as a plan would be scored.
    pub score_r2_imagined: f64,
    /// Mean absolute error of the imagined scores, in metres of distance to the goal.
    pub score_mae_imagined_m: f64,
    /// The posterior skills in the prior's whitened coordinates, eps = (z_k - mu(S_k)) /
    /// sigma(S_k) at the posterior boundary state, as the planner searches them: their RMS over
    /// segments and dimensions. Draws from the prior have 1.
    pub skill_prior_eps_rms: f64,
    /// The same for skills drawn from the posteriors (mean + sigma * noise), as the ELBO's
    /// decoders, score model and policy see them in training: near 1 where the prior matches
    /// the encoder's skills at the planner's boundary states. Where this is near 1 and the
    /// means' RMS well below it, each posterior is nearly as wide as the prior, and a unit
    /// Gaussian in the whitened space is the skills the model was trained on, noise included.
    pub skill_prior_draw_eps_rms: f64,
    /// How many of the skill's dimensions hold 90% of those whitened squares, summed over the
    /// segments: near the skill dimension where the data's skills differ from the prior's mean
    /// in every direction alike, a few where they differ in a few (the rest sit at the mean).
    pub skill_prior_eps_dims_90: usize,
    /// How much closer to the goal the score model predicts a skill drawn from the prior at S_k
    /// to end than the data's own skill z_k from the same state (metres, mean over segments).
    /// Near zero where the prior's draws are skills like the data's; large and positive where the
    /// score model rates skills the data never had above those it had: there a planner that
    /// searches the prior finds predicted progress that the policy does not make.
    pub score_gain_prior_draw_m: f64,
    /// The same for the prior's mean skill mu(S_k) (eps = 0).
    pub score_gain_prior_mean_m: f64,
}

/// How many of the largest entries of `squares` it takes to reach `share` of their sum.
fn dims_holding(squares: &[f64], share: f64) -> usize {
    let mut sorted = squares.to_vec();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let (total, mut sum) = (sorted.iter().sum::<f64>(), 0.0);
    for (i, v) in sorted.iter().enumerate() {
        sum += v;
        if sum >= share * total {
            return i + 1;
        }
    }
    sorted.len()
}

/// A draw from the diagonal Gaussian (`mu`, `sigma`): a skill as the prior proposes it.
fn gaussian_draw(mu: &[f32], sigma: &[f32], rng: &mut impl Rng) -> Vec<f32> {
    mu.iter().zip(sigma).map(|(&m, &sg)| m + sg * rng.sample::<f32, _>(StandardNormal)).collect()
}

/// R^2 of predictions `pred` for targets `y` (1 - SSE / SST).
fn r2(pred: &[f64], y: &[f64]) -> f64 {
    let mean = y.iter().sum::<f64>() / y.len().max(1) as f64;
    let sst: f64 = y.iter().map(|v| (v - mean).powi(2)).sum();
    let sse: f64 = pred.iter().zip(y).map(|(p, v)| (p - v).powi(2)).sum();
    if sst > 0.0 {
        1.0 - sse / sst
    } else {
        f64::NAN
    }
}

/// Least-squares linear map (with bias) from `x` rows to `y` rows, ridge-regularised a little so
/// that collapsed (constant) state dimensions do not make it singular.
struct Probe {
    w: DMatrix<f64>,
}

impl Probe {
    fn fit(x: &[Vec<f64>], y: &[Vec<f64>]) -> Self {
        let (n, d, m) = (x.len(), x[0].len() + 1, y[0].len());
        let xm = DMatrix::from_fn(n, d, |i, j| if j + 1 == d { 1.0 } else { x[i][j] });
        let ym = DMatrix::from_fn(n, m, |i, j| y[i][j]);
        let gram = xm.transpose() * &xm + DMatrix::identity(d, d) * 1e-6 * n as f64;
        let w = gram.lu().solve(&(xm.transpose() * ym)).unwrap_or_else(|| DMatrix::zeros(d, m));
        Probe { w }
    }
    fn predict(&self, x: &[f64]) -> Vec<f64> {
        let v = DVector::from_iterator(x.len() + 1, x.iter().copied().chain([1.0]));
        (self.w.transpose() * v).iter().copied().collect()
    }
    /// Mean R^2 over the output dimensions.
    fn r2(&self, x: &[Vec<f64>], y: &[Vec<f64>]) -> f64 {
        let preds: Vec<Vec<f64>> = x.iter().map(|r| self.predict(r)).collect();
        let m = y[0].len();
        (0..m).map(|j| r2(&preds.iter().map(|p| p[j]).collect::<Vec<_>>(), &y.iter().map(|r| r[j]).collect::<Vec<_>>())).sum::<f64>() / m as f64
    }
}

/// The pass with every posterior replaced by its mean over the windows starting at `starts`, in
/// batches of 64; `f` sees each batch and the workspace that holds its pass.
pub fn posterior_means_pass(
    model: &SaltModel,
    params: &[f32],
    norm: &Normalizer,
    ds: &Dataset,
    windows: &Windows,
    starts: &[usize],
    mut f: impl FnMut(&Batch, &Workspace),
) {
    let mut w = Workspace::default();
    let mut grads = vec![];
    for chunk in starts.chunks(64) {
        let batch = windows.batch(ds, norm, &model.cfg, chunk);
        model.elbo_shard(params, &batch, 0, Pass::PosteriorMeans, 1.0, &mut grads, &mut w);
        f(&batch, &w);
    }
}

/// Measure `params` on up to `max_windows` validation windows of `ds`.
pub fn diagnose(model: &SaltModel, params: &[f32], norm: &Normalizer, ds: &Dataset, windows: &Windows, max_windows: usize) -> Result<Diagnosis> {
    let c = &model.cfg;
    let (k, hh, sd, zd, gd, o) = (c.segments, c.segment_len, c.state_dim, c.skill_dim, c.goal_dim, c.obs_dim);
    let starts: Vec<usize> = windows.val.iter().copied().take(max_windows).collect();
    if starts.len() < 8 {
        bail!("only {} validation windows: too few to measure (need 8)", starts.len());
    }
    // Per window: boundary states (posterior means), imagined states, positions, score data.
    let (mut post, mut imag, mut pos) = (vec![vec![]; k + 1], vec![vec![]; k + 1], vec![vec![]; k + 1]);
    let mut skills: Vec<Vec<f64>> = vec![];
    let (mut dec_xy, mut true_xy): (Vec<[f64; 2]>, Vec<[f64; 2]>) = (vec![], vec![]);
    let (mut sc_post, mut sc_imag, mut sc_target) = (vec![], vec![], vec![]);
    let (mut dyn_c, mut score_c, mut prior_c) = (GaussianMlpCache::default(), GaussianMlpCache::default(), GaussianMlpCache::default());
    let (pd, ps, pp) = (&params[model.dynamics.block.clone()], &params[model.score.block.clone()], &params[model.prior.block.clone()]);
    // The posterior skills against the prior at their own boundary states: whitened squares,
    // and the score of a prior draw and of the prior's mean less the data skill's (normalised).
    let (mut gain_draw, mut gain_mean, mut prior_n) = (0.0f64, 0.0f64, 0usize);
    // Per skill dimension, summed over segments.
    let mut eps_sq = vec![0.0f64; zd];
    let mut draw_sq = 0.0f64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    // Its own stream, so that the prior's draws above stay those of earlier measurements.
    let mut posterior_noise = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut score_of = |state: &[f32], skill: &[f32], goal: &[f32]| -> f64 {
        let szg: Vec<f32> = state.iter().chain(skill).chain(goal).copied().collect();
        model.score.mlp.forward(ps, &szg, 1, &mut score_c);
        score_c.head.mean[0] as f64
    };
    // Per skill dimension: sum and sum of squares of the posterior means, sum of the variances.
    let (mut z_sum, mut z_sq, mut z_var, mut z_n) = (vec![0.0f64; zd], vec![0.0f64; zd], vec![0.0f64; zd], 0usize);
    posterior_means_pass(model, params, norm, ds, windows, &starts, |batch, w| {
        let b = batch.size;
        let (s, z) = (w.boundary_states(), w.skills());
        for (m, sd) in z.chunks(zd).zip(w.skill_stds().chunks(zd)).take(k * b) {
            for d in 0..zd {
                z_sum[d] += m[d] as f64;
                z_sq[d] += (m[d] as f64).powi(2);
                z_var[d] += (sd[d] as f64).powi(2);
            }
            z_n += 1;
        }
        let (pred, target) = w.scores();
        let rec = w.reconstructions();
        for t in 1..=c.window() {
            for bi in 0..b {
                let r = ((t - 1) * b + bi) * o;
                let q = (bi * (c.window() + 1) + t) * o;
                dec_xy.push([rec[r] as f64, rec[r + 1] as f64]);
                true_xy.push([batch.obs[q] as f64, batch.obs[q + 1] as f64]);
            }
        }
        for bi in 0..b {
            for ki in 0..=k {
                post[ki].push(s[(ki * b + bi) * sd..(ki * b + bi + 1) * sd].iter().map(|&v| v as f64).collect::<Vec<_>>());
                let t = bi * (c.window() + 1) + ki * hh;
                pos[ki].push(batch.obs[t * o..t * o + 2].iter().map(|&v| v as f64).collect::<Vec<_>>());
            }
            let goal = &batch.goal[bi * gd..(bi + 1) * gd];
            for ki in 0..k {
                let (sk, zk) = (&s[(ki * b + bi) * sd..(ki * b + bi + 1) * sd], &z[(ki * b + bi) * zd..(ki * b + bi + 1) * zd]);
                model.prior.mlp.forward(pp, sk, 1, &mut prior_c);
                let (mu, sigma) = (&prior_c.head.mean, &prior_c.head.std);
                for (sum, ((&z, &m), &sg)) in eps_sq.iter_mut().zip(zk.iter().zip(mu).zip(sigma)) {
                    *sum += ((z - m) as f64 / sg as f64).powi(2);
                }
                let zs = &w.skill_stds()[(ki * b + bi) * zd..(ki * b + bi + 1) * zd];
                for (((&z, &q), &m), &sg) in zk.iter().zip(zs).zip(mu).zip(sigma) {
                    let draw = z + q * posterior_noise.sample::<f32, _>(StandardNormal);
                    draw_sq += ((draw - m) as f64 / sg as f64).powi(2);
                }
                let draw = gaussian_draw(mu, sigma, &mut rng);
                // The data skill's own score, as the pass computed it.
                let data = pred[ki * b + bi] as f64;
                gain_draw += score_of(sk, &draw, goal) - data;
                gain_mean += score_of(sk, mu, goal) - data;
                prior_n += 1;
            }
            // Imagine S_1..S_K from S_0 with the posterior skills, scoring each step on the way.
            let mut cur: Vec<f32> = s[bi * sd..(bi + 1) * sd].to_vec();
            imag[0].push(cur.iter().map(|&v| v as f64).collect());
            for ki in 0..k {
                let zk = &z[(ki * b + bi) * zd..(ki * b + bi + 1) * zd];
                skills.push(zk.iter().map(|&v| v as f64).collect());
                sc_imag.push(score_of(&cur, zk, goal));
                sc_post.push(pred[ki * b + bi] as f64);
                sc_target.push(target[ki * b + bi] as f64);
                let sz: Vec<f32> = cur.iter().chain(zk).copied().collect();
                model.dynamics.mlp.forward(pd, &sz, 1, &mut dyn_c);
                cur.copy_from_slice(&dyn_c.head.mean[..sd]);
                imag[ki + 1].push(cur.iter().map(|&v| v as f64).collect());
            }
        }
    });
    // One probe for all boundaries, fit on the first half of the windows.
    let half = starts.len() / 2;
    let fit_x: Vec<Vec<f64>> = post.iter().flat_map(|p| p[..half].iter().cloned()).collect();
    let fit_y: Vec<Vec<f64>> = pos.iter().flat_map(|p| p[..half].iter().cloned()).collect();
    let probe = Probe::fit(&fit_x, &fit_y);
    let position_r2 = (0..=k).map(|ki| probe.r2(&post[ki][half..], &pos[ki][half..])).collect();
    let imagined_position_r2 = (0..=k).map(|ki| probe.r2(&imag[ki][half..], &pos[ki][half..])).collect();
    // Skills in window-major order, k fastest; their segments' start positions likewise.
    let skill_pos: Vec<Vec<f64>> = (0..starts.len()).flat_map(|wi| (0..k).map(|ki| pos[ki][wi].clone()).collect::<Vec<_>>()).collect();
    let skill_probe = Probe::fit(&skills[..half * k], &skill_pos[..half * k]);
    let skill_position_r2 = skill_probe.r2(&skills[half * k..], &skill_pos[half * k..]);
    let decoded_position_r2 =
        (0..2).map(|d| r2(&dec_xy.iter().map(|p| p[d]).collect::<Vec<_>>(), &true_xy.iter().map(|p| p[d]).collect::<Vec<_>>())).sum::<f64>() / 2.0;
    let mae = sc_imag.iter().zip(&sc_target).map(|(p, t)| (p - t).abs()).sum::<f64>() / sc_target.len() as f64;
    let n = z_n.max(1) as f64;
    let skill_signal_to_noise = (0..zd).map(|d| (z_sq[d] / n - (z_sum[d] / n).powi(2)) / (z_var[d] / n).max(1e-12)).sum::<f64>() / zd as f64;
    Ok(Diagnosis {
        windows: starts.len(),
        skill_signal_to_noise,
        position_r2,
        imagined_position_r2,
        skill_position_r2,
        decoded_position_r2,
        score_r2_posterior: r2(&sc_post, &sc_target),
        score_r2_imagined: r2(&sc_imag, &sc_target),
        score_mae_imagined_m: mae * norm.score_scale as f64,
        skill_prior_eps_rms: (eps_sq.iter().sum::<f64>() / (prior_n.max(1) * zd) as f64).sqrt(),
        skill_prior_draw_eps_rms: (draw_sq / (prior_n.max(1) * zd) as f64).sqrt(),
        skill_prior_eps_dims_90: dims_holding(&eps_sq, 0.9),
        score_gain_prior_draw_m: gain_draw / prior_n.max(1) as f64 * norm.score_scale as f64,
        score_gain_prior_mean_m: gain_mean / prior_n.max(1) as f64 * norm.score_scale as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::salt::SaltConfig;

    /// Random-walk episodes with observations (x, y, vx, vy) and the walk's steps as actions.
    fn walks(episodes: usize, len: usize) -> Dataset {
        let mut ds = Dataset::new(4, 2, 0, 0);
        let mut seed = 12345u64;
        let mut next = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        for _ in 0..episodes {
            let (mut x, mut y) = (next() * 3.0, next() * 3.0);
            let goal = [next() * 3.0, next() * 3.0];
            for t in 0..len {
                let (ax, ay) = (next(), next());
                ds.observations.extend_from_slice(&[x, y, ax, ay]);
                ds.actions.extend_from_slice(&[ax, ay]);
                ds.rewards.push(0.0);
                ds.terminals.push(false);
                ds.timeouts.push(t + 1 == len);
                ds.goals.extend_from_slice(&goal);
                x += 0.1 * ax;
                y += 0.1 * ay;
            }
        }
        ds
    }

    #[test]
    fn probe_recovers_a_linear_map_and_not_noise() {
        let x: Vec<Vec<f64>> = (0..200).map(|i| vec![(i as f64 * 0.37).sin(), (i as f64 * 0.11).cos(), (i as f64 * 0.07).sin()]).collect();
        let y: Vec<Vec<f64>> = x.iter().map(|r| vec![2.0 * r[0] - r[2] + 0.5, r[1]]).collect();
        let probe = Probe::fit(&x[..100], &y[..100]);
        assert!(probe.r2(&x[100..], &y[100..]) > 0.9999);
        let noise: Vec<Vec<f64>> = (0..200).map(|i| vec![((i * 7919) % 101) as f64 / 101.0]).collect();
        let probe = Probe::fit(&x[..100], &noise[..100]);
        assert!(probe.r2(&x[100..], &noise[100..]) < 0.3);
    }

    /// In the raw-state variant the boundary state is the normalised observation, so the probe
    /// must read the position exactly at every boundary: this pins the window and boundary
    /// indexing of the diagnosis.
    #[test]
    fn raw_state_boundaries_carry_the_position_exactly() {
        let ds = walks(40, 60);
        let mut cfg = SaltConfig::preset("tiny").unwrap();
        cfg.model.state_abstraction = false;
        cfg.bind_data_dims(4, 2, "walks").unwrap();
        let model = SaltModel::new(&cfg.model);
        let params = model.layout.init(1);
        let norm = Normalizer::fit(&ds, 2);
        let windows = Windows::cut(&ds, &cfg.model, 5, 0.5, 0, "walks").unwrap();
        let d = diagnose(&model, &params, &norm, &ds, &windows, 256).unwrap();
        assert_eq!(d.position_r2.len(), cfg.model.segments + 1);
        assert!(d.position_r2.iter().all(|&r| r > 0.9999), "{:?}", d.position_r2);
        // An untrained score model knows nothing about the distance to the goal.
        assert!(d.score_r2_posterior < 0.5, "{}", d.score_r2_posterior);
        // Its skill posteriors differ between windows, by less than their own noise.
        assert!(d.skill_signal_to_noise > 0.0 && d.skill_signal_to_noise < 1.0, "{}", d.skill_signal_to_noise);
    }

    #[test]
    fn dims_holding_counts_the_largest_entries_up_to_the_share() {
        assert_eq!(dims_holding(&[0.0, 9.0, 0.5, 0.5], 0.9), 1);
        assert_eq!(dims_holding(&[1.0; 10], 0.9), 9);
        assert_eq!(dims_holding(&[0.0, 0.0], 0.9), 1);
    }

    /// The prior measures move with the networks they read: a wider prior puts the data's skills
    /// nearer its centre in whitened terms, and a score model blind to the skill rates every
    /// skill alike.
    #[test]
    fn prior_measures_follow_the_prior_and_the_score_model() {
        let ds = walks(40, 60);
        let mut cfg = SaltConfig::preset("tiny").unwrap();
        cfg.bind_data_dims(4, 2, "walks").unwrap();
        let model = SaltModel::new(&cfg.model);
        let params = model.layout.init(1);
        let norm = Normalizer::fit(&ds, 2);
        let windows = Windows::cut(&ds, &cfg.model, 5, 0.5, 0, "walks").unwrap();
        let measure = |p: &[f32]| diagnose(&model, p, &norm, &ds, &windows, 256).unwrap();
        let d = measure(&params);
        assert!(d.skill_prior_eps_rms.is_finite() && d.skill_prior_eps_rms > 0.0, "{}", d.skill_prior_eps_rms);
        assert!((2..=cfg.model.skill_dim).contains(&d.skill_prior_eps_dims_90), "{}", d.skill_prior_eps_dims_90);
        // A prior whose mean is far off in one direction puts nearly all the squares there.
        let mut off = params.clone();
        let mean_bias = &model.prior.mlp.head.mean.b;
        off[model.prior.block.start + mean_bias.start] += 100.0;
        assert_eq!(measure(&off).skill_prior_eps_dims_90, 1);
        assert!(d.score_gain_prior_draw_m.is_finite() && d.score_gain_prior_draw_m != 0.0, "{}", d.score_gain_prior_draw_m);

        let mut wide = params.clone();
        let std_bias = &model.prior.mlp.head.std.b;
        wide[model.prior.block.start + std_bias.start..model.prior.block.start + std_bias.end].iter_mut().for_each(|b| *b += 3.0);
        let w = measure(&wide);
        assert!(w.skill_prior_eps_rms < 0.5 * d.skill_prior_eps_rms, "{} then {}", d.skill_prior_eps_rms, w.skill_prior_eps_rms);
        // Posterior draws lie farther out than their means, and nearer the centre of a wider prior.
        assert!(d.skill_prior_draw_eps_rms > d.skill_prior_eps_rms, "{} vs {}", d.skill_prior_draw_eps_rms, d.skill_prior_eps_rms);
        assert!(w.skill_prior_draw_eps_rms < 0.5 * d.skill_prior_draw_eps_rms, "{} then {}", d.skill_prior_draw_eps_rms, w.skill_prior_draw_eps_rms);

        let mut blind = params.clone();
        let first = &model.score.mlp.trunk.layers[0];
        let (sd, zd) = (cfg.model.state_dim, cfg.model.skill_dim);
        for row in 0..first.out {
            let at = model.score.block.start + first.w.start + row * first.inp;
            blind[at + sd..at + sd + zd].iter_mut().for_each(|x| *x = 0.0);
        }
        let b = measure(&blind);
        assert!(
            b.score_gain_prior_draw_m.abs() < 1e-6 && b.score_gain_prior_mean_m.abs() < 1e-6,
            "{} {}",
            b.score_gain_prior_draw_m,
            b.score_gain_prior_mean_m
        );
    }
}
