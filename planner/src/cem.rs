//! The cross-entropy method over normalised skill sequences eps_{0:L-1} (section 2.2): each eps_k
//! maps to a skill through the state-conditioned prior, z_k = mu(S_k) + sigma(S_k) * eps_k, so
//! likely skills are near a unit Gaussian. The optimiser is generic over the objective; the SALT
//! rollout (prior, dynamics, score model) is one objective, test functions are others.

use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use salt_shared::nn::kernels::box_muller;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CemConfig {
    pub population: usize,
    /// Fraction of the population kept as elites.
    pub elite_fraction: f64,
    pub iterations: usize,
    /// Skills per planned sequence.
    pub horizon: usize,
    /// Floor on the sampling standard deviation.
    pub min_std: f32,
    /// Start from the previous decision's mean shifted by one skill (off by default).
    pub warm_start: bool,
    /// Trust region in the whitened space: each candidate skill eps_k whose RMS exceeds this is
    /// scaled back onto that sphere (None: unconstrained, as the paper). In a skill basis it
    /// bounds the RMS of each skill's coordinates instead, counted in the data's standard
    /// deviations along the basis's axes. Prior draws have RMS
    /// about 1 (+- 1/sqrt(2 dim)); skills far outside that are ones the model never saw, where a
    /// planner finds predicted progress that the policy does not deliver.
    #[serde(default)]
    pub max_skill_rms: Option<f32>,
    /// Which sequence's first skill MPC executes (the paper: the final mean).
    #[serde(default)]
    pub execute: Execute,
    /// Where each decision's search starts (the paper: the prior, N(0, I) in the whitened space).
    #[serde(default)]
    pub start: Start,
    /// The sampling standard deviation of the first iteration (the paper: 1, the prior's own).
    #[serde(default = "unit")]
    pub start_std: f32,
    /// Refit the standard deviation with the elites' sample estimator (divided by n - 1, as
    /// `torch.std`, OPOSM's) instead of the population one (divided by n).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub sample_std: bool,
    /// How SALT's rollout scores a plan from its segments' scores (the paper: their sum).
    #[serde(default, skip_serializing_if = "PlanScore::is_sum")]
    pub plan_score: PlanScore,
}

/// A plan's score from the score model's predictions after each of its segments.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlanScore {
    /// Their sum (the paper's eq. 6).
    #[default]
    Sum,
    /// The best of them: the nearest the plan is predicted to come to the goal, as OPOSM's
    /// cost is its minimum distance over the plan. Beyond the paper.
    Best,
}

impl PlanScore {
    fn is_sum(&self) -> bool {
        *self == PlanScore::Sum
    }
}

impl std::str::FromStr for PlanScore {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "sum" => Ok(PlanScore::Sum),
            "best" => Ok(PlanScore::Best),
            _ => Err(format!("'{s}': expected sum or best")),
        }
    }
}

fn unit() -> f32 {
    1.0
}

/// The first iteration's mean.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Start {
    /// eps = 0: the prior's mean skill at every step (or the last plan, with `warm_start`).
    #[default]
    Prior,
    /// The checkpoint's skill proposal q(z | S, g) rolled out through the dynamics, whitened
    /// by the prior (`salt probe fit-proposal`; beyond the paper): the search starts among the skills
    /// the data would take towards this goal instead of the prior's whole space.
    Proposal,
}

impl std::str::FromStr for Start {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "prior" => Ok(Start::Prior),
            "proposal" => Ok(Start::Proposal),
            _ => Err(format!("'{s}': expected prior or proposal")),
        }
    }
}

/// The sequence a plan hands to MPC.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Execute {
    /// The sampling distribution's mean after the last refit (the paper's CEM).
    #[default]
    Mean,
    /// The highest-scoring candidate of the last iteration. With one iteration this is random
    /// shooting: the best of `population` sequences drawn from the skill prior, every one a
    /// typical skill, where a refitted mean of few iterations shrinks toward the prior's mean skill.
    Best,
}

impl std::str::FromStr for Execute {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mean" => Ok(Execute::Mean),
            "best" => Ok(Execute::Best),
            _ => Err(format!("'{s}': expected mean or best")),
        }
    }
}

impl Default for CemConfig {
    /// The paper's planning hyper-parameters (Table 4).
    fn default() -> Self {
        CemConfig {
            population: 100,
            elite_fraction: 0.5,
            iterations: 100,
            horizon: 10,
            min_std: 0.05,
            warm_start: false,
            max_skill_rms: None,
            execute: Execute::Mean,
            start: Start::Prior,
            start_std: 1.0,
            sample_std: false,
            plan_score: PlanScore::Sum,
        }
    }
}

/// Largest population, iteration count and plan length accepted: beyond these one decision
/// would take hours or allocate more memory than a machine has.
pub const MAX_POPULATION: usize = 100_000;
pub const MAX_ITERATIONS: usize = 10_000;
pub const MAX_HORIZON: usize = 1_000;

impl CemConfig {
    /// Every field in its range; `src` names where the values came from.
    pub fn validate(&self, src: &str) -> anyhow::Result<()> {
        let bad = |what: String| anyhow::anyhow!("{src}: {what}");
        if !(2..=MAX_POPULATION).contains(&self.population) {
            return Err(bad(format!("population must be 2 to {MAX_POPULATION}, got {}", self.population)));
        }
        if !(1..=MAX_ITERATIONS).contains(&self.iterations) {
            return Err(bad(format!("iterations must be 1 to {MAX_ITERATIONS}, got {}", self.iterations)));
        }
        if !(1..=MAX_HORIZON).contains(&self.horizon) {
            return Err(bad(format!("horizon must be 1 to {MAX_HORIZON}, got {}", self.horizon)));
        }
        if !(self.elite_fraction.is_finite() && self.elite_fraction > 0.0 && self.elite_fraction <= 1.0) {
            return Err(bad(format!("elite_fraction must be in (0, 1], got {}", self.elite_fraction)));
        }
        if !(self.min_std.is_finite() && self.min_std >= 0.0) {
            return Err(bad(format!("min_std must be finite and >= 0, got {}", self.min_std)));
        }
        if !(self.start_std.is_finite() && self.start_std > 0.0 && self.start_std <= 100.0) {
            return Err(bad(format!("start_std must be in (0, 100], got {}", self.start_std)));
        }
        if self.max_skill_rms.is_some_and(|r| !(r.is_finite() && r > 0.0)) {
            return Err(bad(format!("max_skill_rms must be finite and > 0, got {:?}", self.max_skill_rms)));
        }
        Ok(())
    }

    /// A search in a skill basis (`skill_basis::InBasis`) starts from the data's mean skill in
    /// the basis's coordinates: a start given in whitened skills has no meaning there. (There
    /// `max_skill_rms` bounds each skill's coordinates, in the data's standard deviations.)
    pub fn check_searchable_in_basis(&self) -> anyhow::Result<()> {
        if self.start != Start::Prior || self.warm_start {
            anyhow::bail!("a search in the skill basis starts from the data's mean skill: it goes without --start proposal and --warm-start");
        }
        Ok(())
    }

    pub fn elites(&self) -> usize {
        ((self.population as f64 * self.elite_fraction).round() as usize).clamp(1, self.population)
    }
}

/// A space CEM may search instead of the whitened skills themselves (a few directions of them,
/// `skill_basis::SkillBasis`): it runs the search in its own coordinates and hands back plans
/// in whitened skills, as callers read them.
pub trait SearchSpace: Send + Sync {
    /// The size of the whitened skills its coordinates expand into.
    fn skill_dim(&self) -> usize;
    /// Whether `cfg` can search here.
    fn check(&self, cfg: &CemConfig) -> anyhow::Result<()>;
    /// `optimise` over its coordinates, with `obj` scoring the whitened skills they make.
    fn optimise(&self, cfg: &CemConfig, obj: &mut dyn Objective, seeds: &[u64], ws: &mut CemWorkspace) -> Vec<Plan>;
}

/// Scores candidate sequences for several problems at once.
pub trait Objective {
    /// `eps`: `[problems][population][horizon][dim]`; write `[problems][population]` scores
    /// (higher is better).
    fn evaluate(&mut self, eps: &[f32], population: usize, scores: &mut [f32]);
    fn dim(&self) -> usize;
    fn problems(&self) -> usize;
}

/// The sampling distribution of one problem and the best sequence found.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// The highest-scoring candidate of the last iteration and its score.
    pub best: Vec<f32>,
    pub best_score: f32,
}

impl Plan {
    /// The normalised sequence MPC executes the first skill of.
    pub fn executed(&self, execute: Execute) -> &[f32] {
        match execute {
            Execute::Mean => &self.mean,
            Execute::Best => &self.best,
        }
    }
}

/// Indices of the `k` largest scores (ties broken by index, so results are deterministic).
pub fn top_k(scores: &[f32], k: usize, idx: &mut Vec<usize>) {
    idx.clear();
    idx.extend(0..scores.len());
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    idx.truncate(k);
}

/// Refit mean and std (per coordinate) to the elites; std floored at `min_std`, and divided by
/// n - 1 instead of n where `sample_std` (and n > 1). Reads contiguous pieces of the elite rows
/// (a per-coordinate loop strides across rows), in parallel over coordinate chunks.
pub fn refit(cands: &[f32], width: usize, elites: &[usize], (min_std, sample_std): (f32, bool), mean: &mut [f32], std: &mut [f32]) {
    const CHUNK: usize = 512;
    let n = elites.len() as f32;
    let dof = if sample_std && elites.len() > 1 { n - 1.0 } else { n };
    mean[..width].par_chunks_mut(CHUNK).zip(std[..width].par_chunks_mut(CHUNK)).enumerate().for_each(|(ci, (m, s))| {
        let d0 = ci * CHUNK;
        m.fill(0.0);
        for &e in elites {
            m.iter_mut().zip(&cands[e * width + d0..]).for_each(|(a, x)| *a += x);
        }
        m.iter_mut().for_each(|a| *a /= n);
        s.fill(0.0);
        for &e in elites {
            s.iter_mut().zip(m.iter()).zip(&cands[e * width + d0..]).for_each(|((v, mu), x)| *v += (x - mu) * (x - mu));
        }
        s.iter_mut().for_each(|v| *v = (*v / dof).sqrt().max(min_std));
    });
}

/// Preallocated buffers of the optimiser.
#[derive(Default)]
pub struct CemWorkspace {
    eps: Vec<f32>,
    scores: Vec<f32>,
    idx: Vec<usize>,
}

/// Run CEM for all problems of `obj` together. Problem `p` draws its candidates from random
/// streams seeded by `seeds[p]`, so a problem planned alone or in a batch gets the same plan.
/// `init` optionally gives each problem's starting mean (a warm start, or the proposal's plan);
/// otherwise 0. The first iteration samples with standard deviation `cfg.start_std`.
pub fn optimise(cfg: &CemConfig, obj: &mut dyn Objective, seeds: &[u64], init: Option<&[Vec<f32>]>, ws: &mut CemWorkspace) -> Vec<Plan> {
    let (np, pop, dim) = (obj.problems(), cfg.population, obj.dim());
    let width = cfg.horizon * dim;
    assert_eq!(seeds.len(), np, "one seed per problem");

    let mut plans: Vec<Plan> = (0..np)
        .map(|p| Plan {
            mean: init.map(|m| m[p].clone()).unwrap_or_else(|| vec![0.0; width]),
            std: vec![cfg.start_std; width],
            best: vec![0.0; width],
            best_score: f32::NEG_INFINITY,
        })
        .collect();
    ws.eps.resize(np * pop * width, 0.0);
    ws.scores.resize(np * pop, 0.0);
    let elites = cfg.elites();
    for it in 0..cfg.iterations {
        // Every (problem, iteration, candidate) has its own ChaCha stream, so candidates are drawn
        // in parallel and a problem's draws do not depend on the other problems in the batch.
        let padded = width + width % 2;
        ws.eps.par_chunks_mut(width).enumerate().for_each_init(
            || (vec![0u32; padded], vec![0.0f32; padded]),
            |(bits, normal), (row_i, row)| {
                let (p, c) = (row_i / pop, row_i % pop);
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seeds[p]);
                rng.set_stream((it * pop + c) as u64);
                rng.fill(&mut bits[..]);
                box_muller(bits, normal);
                let plan = &plans[p];
                for d in 0..width {
                    row[d] = plan.mean[d] + plan.std[d] * normal[d];
                }
                if let Some(r) = cfg.max_skill_rms {
                    row.chunks_mut(dim).for_each(|e| project_rms(e, r));
                }
            },
        );
        obj.evaluate(&ws.eps, pop, &mut ws.scores);
        for (p, plan) in plans.iter_mut().enumerate() {
            let cands = &ws.eps[p * pop * width..(p + 1) * pop * width];
            top_k(&ws.scores[p * pop..(p + 1) * pop], elites, &mut ws.idx);
            plan.best.copy_from_slice(&cands[ws.idx[0] * width..(ws.idx[0] + 1) * width]);
            plan.best_score = ws.scores[p * pop + ws.idx[0]];
            refit(cands, width, &ws.idx, (cfg.min_std, cfg.sample_std), &mut plan.mean, &mut plan.std);
        }
    }
    plans
}

/// Root mean square of a normalised skill (about 1 for a prior draw).
pub fn rms(e: &[f32]) -> f32 {
    (e.iter().map(|x| x * x).sum::<f32>() / e.len() as f32).sqrt()
}

/// Scale `e` onto the sphere of RMS `max_rms` if it lies outside.
pub fn project_rms(e: &mut [f32], max_rms: f32) {
    let rms = rms(e);
    if rms > max_rms {
        let k = max_rms / rms;
        e.iter_mut().for_each(|x| *x *= k);
    }
}

/// The warm-start mean for the next decision: drop the executed skill, repeat zeros at the end.
pub fn shifted(mean: &[f32], dim: usize) -> Vec<f32> {
    let mut m = mean[dim..].to_vec();
    m.extend(std::iter::repeat_n(0.0, dim));
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_range_settings_are_refused_by_name() {
        assert!(CemConfig::default().validate("x").is_ok());
        let cases = [
            (CemConfig { population: 1, ..CemConfig::default() }, "population"),
            (CemConfig { population: 100_000_000, ..CemConfig::default() }, "population"),
            (CemConfig { horizon: 0, ..CemConfig::default() }, "horizon"),
            (CemConfig { horizon: 1_000_000_000, ..CemConfig::default() }, "horizon"),
            (CemConfig { iterations: 0, ..CemConfig::default() }, "iterations"),
            (CemConfig { elite_fraction: 2.0, ..CemConfig::default() }, "elite_fraction"),
            (CemConfig { elite_fraction: f64::NAN, ..CemConfig::default() }, "elite_fraction"),
            (CemConfig { max_skill_rms: Some(f32::NAN), ..CemConfig::default() }, "max_skill_rms"),
            (CemConfig { start_std: 0.0, ..CemConfig::default() }, "start_std"),
            (CemConfig { start_std: f32::INFINITY, ..CemConfig::default() }, "start_std"),
        ];
        for (cfg, field) in cases {
            let e = cfg.validate("run.toml [planner]").unwrap_err().to_string();
            assert!(e.starts_with("run.toml [planner]: ") && e.contains(field), "{e}");
        }
    }
}
