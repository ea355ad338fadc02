//! The SALT planning objective: candidate normalised skill sequences are mapped through the skill
//! prior, rolled out through the abstract dynamics (means) and scored by the goal-conditioned
//! segment score model, summed over the horizon. Rows are split across threads; every buffer is
//! allocated once. With `RolloutTiles` the large products run in bf16 (f32 sums) on AMX tiles
//! or AVX512-BF16 (`nn::amx::Engine`).

use crate::cem::{Objective, PlanScore};
use anyhow::{anyhow, Result};
use rayon::prelude::*;
use salt_shared::nn::amx::{self, MatmulPrecision};
use salt_shared::nn::mlp::{GaussianMlpCache, GaussianMlpTiles};
use salt_shared::salt::SaltModel;

/// The three rollout networks' weights rounded into bf16 tiles (both engines' layout), once per weights version: the
/// planner's products then take bf16 inputs with f32 sums, as training's `--matmul bf16` does.
#[derive(Clone, Debug)]
pub struct RolloutTiles {
    prior: GaussianMlpTiles,
    dynamics: GaussianMlpTiles,
    score: GaussianMlpTiles,
}

impl RolloutTiles {
    /// Fails, naming what is missing, on a CPU (or kernel) with neither AMX-BF16 nor AVX512-BF16.
    pub fn new(model: &SaltModel, params: &[f32]) -> Result<Self> {
        amx::check_available().map_err(|e| anyhow!("bf16 planning: {e}"))?;
        Ok(Self::repack(model, params))
    }

    /// The tiles a planner of this precision needs: none for f32 (an error where bf16 is asked
    /// for and the CPU has no bf16 engine).
    pub fn for_precision(model: &SaltModel, params: &[f32], precision: MatmulPrecision) -> Result<Option<Self>> {
        match precision {
            MatmulPrecision::F32 => Ok(None),
            MatmulPrecision::Bf16 => Self::new(model, params).map(Some),
        }
    }

    /// New weights into tiles, where `new` has already found a bf16 engine in this process.
    pub(crate) fn repack(model: &SaltModel, params: &[f32]) -> Self {
        let tiles = |n: &salt_shared::salt::model::Net| n.mlp.tiles(&params[n.block.clone()]);
        RolloutTiles { prior: tiles(&model.prior), dynamics: tiles(&model.dynamics), score: tiles(&model.score) }
    }
}

#[derive(Default)]
struct ChunkWs {
    s: Vec<f32>,
    prior: GaussianMlpCache,
    /// Rows `[S | z | goal]`: the score model's input, whose first `S + z` columns the dynamics
    /// reads in place (stride `S + z + goal`).
    szg: Vec<f32>,
    dynamics: GaussianMlpCache,
    score: GaussianMlpCache,
}

pub struct SaltObjective<'a> {
    pub model: &'a SaltModel,
    pub params: &'a [f32],
    /// The same parameters with every matrix packed (`params::packed_matrices`).
    pub packed: &'a [f32],
    /// The same in bf16 tiles, for bf16 products (`None`: f32).
    pub tiles: Option<&'a RolloutTiles>,
    /// Start states `[problems][state]` and normalised goals `[problems][goal]`.
    pub s0: Vec<f32>,
    pub goals: Vec<f32>,
    pub horizon: usize,
    /// How the segments' scores make a plan's (the paper: their sum).
    pub plan_score: PlanScore,
    chunks: Vec<ChunkWs>,
    pool: &'a rayon::ThreadPool,
}

impl<'a> SaltObjective<'a> {
    /// The same objective, scoring plans by `plan_score`.
    pub fn with_plan_score(mut self, plan_score: PlanScore) -> Self {
        self.plan_score = plan_score;
        self
    }

    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: &'a SaltModel,
        params: &'a [f32],
        packed: &'a [f32],
        tiles: Option<&'a RolloutTiles>,
        s0: Vec<f32>,
        goals: Vec<f32>,
        horizon: usize,
        pool: &'a rayon::ThreadPool,
    ) -> Self {
        let chunks = (0..pool.current_num_threads()).map(|_| ChunkWs::default()).collect();
        SaltObjective { model, params, packed, tiles, s0, goals, horizon, chunks, pool, plan_score: PlanScore::Sum }
    }

    /// Multiply-add FLOPs of evaluating `rows` candidates of `problems` problems (one CEM
    /// iteration's model work, as `rollout` does it).
    pub fn flops(&self, rows: usize, problems: usize) -> f64 {
        let m = self.model;
        let h = self.horizon as f64;
        let prior = m.prior.mlp.flops(rows) * (h - 1.0) + m.prior.mlp.flops(problems);
        let dynamics = (m.dynamics.mlp.trunk.flops(rows) + m.dynamics.mlp.head.mean.flops(rows)) * (h - 1.0);
        let score = (m.score.mlp.trunk.flops(rows) + m.score.mlp.head.mean.flops(rows)) * h;
        prior + dynamics + score
    }
}

#[allow(clippy::too_many_arguments)]
fn rollout(
    model: &SaltModel,
    params: &[f32],
    packed: &[f32],
    tiles: Option<&RolloutTiles>,
    s0: &[f32],
    goals: &[f32],
    (horizon, plan_score): (usize, PlanScore),
    first_row: usize,
    pop: usize,
    eps: &[f32],
    scores: &mut [f32],
    w: &mut ChunkWs,
) {
    let c = &model.cfg;
    let (sd, zd, gd) = (c.state_dim, c.skill_dim, c.goal_dim);
    let rows = scores.len();
    w.s.resize(rows * sd, 0.0);
    for r in 0..rows {
        let p = (first_row + r) / pop;
        w.s[r * sd..(r + 1) * sd].copy_from_slice(&s0[p * sd..(p + 1) * sd]);
    }
    scores.fill(0.0);
    let width = sd + zd + gd;
    w.szg.resize(rows * width, 0.0);
    for r in 0..rows {
        let p = (first_row + r) / pop;
        w.szg[r * width + sd + zd..(r + 1) * width].copy_from_slice(&goals[p * gd..(p + 1) * gd]);
    }
    let (pp, pd, ps) = (&params[model.prior.block.clone()], &params[model.dynamics.block.clone()], &params[model.score.block.clone()]);
    let (tp, td, ts) = (&packed[model.prior.block.clone()], &packed[model.dynamics.block.clone()], &packed[model.score.block.clone()]);
    let (bp, bd, bs) = (tiles.map(|t| &t.prior), tiles.map(|t| &t.dynamics), tiles.map(|t| &t.score));
    // At the first step every candidate of a problem starts from the same S_0: the prior runs
    // once per problem of this chunk, not once per row.
    let first_problem = first_row / pop;
    let chunk_problems = if rows == 0 { 0 } else { (first_row + rows - 1) / pop - first_problem + 1 };
    for l in 0..horizon {
        let prior_row = |r: usize| {
            if l == 0 {
                (first_row + r) / pop - first_problem
            } else {
                r
            }
        };
        if l == 0 {
            model.prior.mlp.infer_tiled(pp, tp, bp, &s0[first_problem * sd..(first_problem + chunk_problems) * sd], sd, chunk_problems, &mut w.prior);
        } else {
            model.prior.mlp.infer_tiled(pp, tp, bp, &w.s, sd, rows, &mut w.prior);
        }
        for r in 0..rows {
            let e = &eps[(r * horizon + l) * zd..(r * horizon + l + 1) * zd];
            let q = prior_row(r);
            let (m, sdv) = (&w.prior.head.mean[q * zd..(q + 1) * zd], &w.prior.head.std[q * zd..(q + 1) * zd]);
            let row = &mut w.szg[r * width..(r + 1) * width];
            row[..sd].copy_from_slice(&w.s[r * sd..(r + 1) * sd]);
            for (((z, m), s), e) in row[sd..sd + zd].iter_mut().zip(m).zip(sdv).zip(e) {
                *z = m + s * e;
            }
        }
        model.score.mlp.infer_mean_tiled(ps, ts, bs, &w.szg, width, rows, &mut w.score);
        match plan_score {
            PlanScore::Sum => scores.iter_mut().zip(&w.score.head.mean).for_each(|(s, u)| *s += u),
            PlanScore::Best if l == 0 => scores.copy_from_slice(&w.score.head.mean[..rows]),
            PlanScore::Best => scores.iter_mut().zip(&w.score.head.mean).for_each(|(s, u)| *s = s.max(*u)),
        }
        // The state after the last skill is never scored.
        if l + 1 < horizon {
            model.dynamics.mlp.infer_mean_tiled(pd, td, bd, &w.szg, width, rows, &mut w.dynamics);
            w.s.copy_from_slice(&w.dynamics.head.mean[..rows * sd]);
        }
    }
}

impl Objective for SaltObjective<'_> {
    fn evaluate(&mut self, eps: &[f32], population: usize, scores: &mut [f32]) {
        let rows = scores.len();
        let per = rows.div_ceil(self.chunks.len());
        let width = self.horizon * self.model.cfg.skill_dim;
        let (model, params, packed, tiles, s0, goals, horizon, plan_score) =
            (self.model, self.params, self.packed, self.tiles, &self.s0, &self.goals, self.horizon, self.plan_score);
        self.pool.install(|| {
            scores.par_chunks_mut(per).zip(self.chunks.par_iter_mut()).enumerate().for_each(|(i, (sc, w))| {
                rollout(
                    model,
                    params,
                    packed,
                    tiles,
                    s0,
                    goals,
                    (horizon, plan_score),
                    i * per,
                    population,
                    &eps[i * per * width..(i * per + sc.len()) * width],
                    sc,
                    w,
                )
            });
        });
    }
    fn dim(&self) -> usize {
        self.model.cfg.skill_dim
    }
    fn problems(&self) -> usize {
        self.s0.len() / self.model.cfg.state_dim
    }
}

/// Skills in the prior's whitened space, the space CEM searches: (z - mu) / sigma elementwise,
/// for one skill or several laid end to end with their states' prior means and deviations.
pub fn whiten(z: &[f32], mu: &[f32], sigma: &[f32]) -> Vec<f32> {
    debug_assert!(z.len() == mu.len() && z.len() == sigma.len());
    z.iter().zip(mu).zip(sigma).map(|((z, m), sd)| (z - m) / sd).collect()
}

/// The inverse of `whiten`: mu + sigma * eps.
pub fn unwhiten(eps: &[f32], mu: &[f32], sigma: &[f32]) -> Vec<f32> {
    debug_assert!(eps.len() == mu.len() && eps.len() == sigma.len());
    eps.iter().zip(mu).zip(sigma).map(|((e, m), sd)| m + sd * e).collect()
}

/// The skill to execute: z_0 = mu(S_0) + sigma(S_0) * eps_0 for each problem.
pub fn first_skills(model: &SaltModel, params: &[f32], s0: &[f32], eps0: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let (sd, zd) = (model.cfg.state_dim, model.cfg.skill_dim);
    let n = s0.len() / sd;
    let mut cache = GaussianMlpCache::default();
    model.prior.mlp.forward(&params[model.prior.block.clone()], s0, n, &mut cache);
    (0..n).map(|p| unwhiten(&eps0[p], &cache.head.mean[p * zd..(p + 1) * zd], &cache.head.std[p * zd..(p + 1) * zd])).collect()
}

/// The planner's objective for skill sequences given as skills (not whitened): from one start
/// state `s0` and normalised goal, the score model summed over the `horizon` skills of each
/// `[sequence][segment][skill]` row, the dynamics (means) carrying S forward, as `rollout` does.
pub fn sequence_scores(model: &SaltModel, params: &[f32], s0: &[f32], goal: &[f32], sequences: &[f32], horizon: usize) -> Vec<f32> {
    let (sd, zd, gd) = (model.cfg.state_dim, model.cfg.skill_dim, model.cfg.goal_dim);
    let rows = sequences.len() / (horizon * zd);
    let width = sd + zd + gd;
    let mut szg = vec![0.0f32; rows * width];
    let mut s: Vec<f32> = s0.repeat(rows);
    let mut scores = vec![0.0f32; rows];
    let (mut score_c, mut dyn_c) = (GaussianMlpCache::default(), GaussianMlpCache::default());
    let (pd, ps) = (&params[model.dynamics.block.clone()], &params[model.score.block.clone()]);
    for l in 0..horizon {
        for r in 0..rows {
            let row = &mut szg[r * width..(r + 1) * width];
            row[..sd].copy_from_slice(&s[r * sd..(r + 1) * sd]);
            row[sd..sd + zd].copy_from_slice(&sequences[(r * horizon + l) * zd..(r * horizon + l + 1) * zd]);
            row[sd + zd..].copy_from_slice(&goal[..gd]);
        }
        model.score.mlp.forward(ps, &szg, rows, &mut score_c);
        scores.iter_mut().zip(&score_c.head.mean).for_each(|(total, u)| *total += u);
        if l + 1 < horizon {
            let sz: Vec<f32> = szg.chunks(width).flat_map(|row| row[..sd + zd].iter().copied()).collect();
            model.dynamics.mlp.forward(pd, &sz, rows, &mut dyn_c);
            s.copy_from_slice(&dyn_c.head.mean[..rows * sd]);
        }
    }
    scores
}

#[cfg(test)]
mod tests {
    use super::*;
    use salt_shared::nn::params::packed_matrices;
    use salt_shared::salt::SaltConfig;

    /// The batched, threaded rollout gives the scores of the networks run row by row on [S, z, g].
    #[test]
    fn rollout_scores_match_the_networks_run_row_by_row() {
        let mut cfg = SaltConfig::preset("tiny").unwrap().model;
        cfg.obs_dim = 5;
        cfg.act_dim = 2;
        let model = SaltModel::new(&cfg);
        let params = model.layout.init(3);
        let packed = packed_matrices(&model.layout, &params);
        // 10 rows over 3 threads: chunks of 4 rows, one of them spanning both problems.
        let (sd, zd, gd, horizon, pop, problems) = (cfg.state_dim, cfg.skill_dim, cfg.goal_dim, 3, 5, 2);
        let s0: Vec<f32> = (0..problems * sd).map(|i| (i as f32 * 0.37).sin()).collect();
        let goals: Vec<f32> = (0..problems * gd).map(|i| 1.0 - i as f32 * 0.6).collect();
        let eps: Vec<f32> = (0..problems * pop * horizon * zd).map(|i| (i as f32 * 0.71).cos()).collect();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        let mut obj = SaltObjective::new(&model, &params, &packed, None, s0.clone(), goals.clone(), horizon, &pool);
        let mut scores = vec![0.0; problems * pop];
        obj.evaluate(&eps, pop, &mut scores);
        let block = |n: &salt_shared::salt::model::Net| &params[n.block.clone()];
        for r in 0..problems * pop {
            let p = r / pop;
            let mut s = s0[p * sd..(p + 1) * sd].to_vec();
            let mut total = 0.0;
            let mut sequence = vec![];
            for l in 0..horizon {
                let mut c = GaussianMlpCache::default();
                model.prior.mlp.forward(block(&model.prior), &s, 1, &mut c);
                let e = &eps[(r * horizon + l) * zd..(r * horizon + l + 1) * zd];
                let z: Vec<f32> = (0..zd).map(|d| c.head.mean[d] + c.head.std[d] * e[d]).collect();
                sequence.extend_from_slice(&z);
                let szg: Vec<f32> = s.iter().chain(&z).chain(&goals[p * gd..(p + 1) * gd]).copied().collect();
                model.score.mlp.forward(block(&model.score), &szg, 1, &mut c);
                total += c.head.mean[0];
                model.dynamics.mlp.forward(block(&model.dynamics), &szg[..sd + zd], 1, &mut c);
                s = c.head.mean[..sd].to_vec();
            }
            assert!((scores[r] - total).abs() < 1e-4 * (1.0 + total.abs()), "row {r}: {} vs {total}", scores[r]);
            // The same sequence given as skills, with a second, different one beside it.
            let other: Vec<f32> = sequence.iter().map(|z| -z).collect();
            let both =
                sequence_scores(&model, &params, &s0[p * sd..(p + 1) * sd], &goals[p * gd..(p + 1) * gd], &[sequence, other].concat(), horizon);
            assert!((both[0] - total).abs() < 1e-4 * (1.0 + total.abs()), "row {r} as skills: {} vs {total}", both[0]);
            assert!((both[1] - both[0]).abs() > 1e-6, "row {r}: another sequence, the same score");
        }
    }
}
