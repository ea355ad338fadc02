//! MPC evaluation: infer S_k by filtering, plan with CEM, execute the first skill with the
//! low-level policy for H steps, replan. Environments run in lock-step batches so that one CEM call
//! plans for all of them.

use crate::agent::Agent;
use crate::cem::{CemConfig, Plan};
use crate::filter::StateFilter;
use anyhow::{bail, Result};
use rand::SeedableRng;
use salt_sim::{env::step_parallel, EnvConfig, EnvModel, MazeEnv};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// CEM planning in the whitened skill space (SALT).
    Salt,
    /// No planning: every H steps a skill sampled from the prior p(z | S_k), held for the segment.
    Lowlevel,
}

#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub env: EnvConfig,
    pub method: Method,
    pub trials: usize,
    pub seed: u64,
    pub cem: CemConfig,
    /// Environments stepped (and planned for) together.
    pub batch_envs: usize,
    /// Override the goal (world x, y); must lie in a free cell.
    pub goal: Option<[f64; 2]>,
    /// Keep every position of each trial (for plots).
    pub keep_paths: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct TrialRecord {
    pub trial: usize,
    pub seed: u64,
    pub method: Method,
    pub success: bool,
    pub steps: usize,
    pub final_distance: f64,
    pub goal: [f64; 2],
    pub decisions: usize,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub path: Vec<[f32; 2]>,
}

/// Success rate with a 95% Wilson score interval.
pub fn wilson(successes: usize, n: usize) -> (f64, f64, f64) {
    if n == 0 {
        return (0.0, 0.0, 0.0);
    }
    let (k, n) = (successes as f64, n as f64);
    let p = k / n;
    let z = 1.959_964f64;
    let den = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / den;
    let half = z * ((p * (1.0 - p) / n) + z * z / (4.0 * n * n)).sqrt() / den;
    (p, (centre - half).max(0.0), (centre + half).min(1.0))
}

pub fn evaluate(agent: &mut Agent, opts: &EvalOptions, mut on_trial: impl FnMut(&TrialRecord)) -> Result<Vec<TrialRecord>> {
    let model = EnvModel::new(opts.env.clone())?;
    if let Some(g) = opts.goal {
        match model.maze.xy_to_cell(g) {
            Some(c) if model.maze.is_free(c) => {}
            _ => bail!("goal ({:.2}, {:.2}) is not inside a free cell of maze '{}' (extent {:?})", g[0], g[1], model.config.name, model.maze.extent()),
        }
    }
    let (hh, o, a) = (agent.model.cfg.segment_len, agent.model.cfg.obs_dim, agent.model.cfg.act_dim);
    let norm = agent.ck.norm.clone();
    let mut out = Vec::with_capacity(opts.trials);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed ^ 0x10_1e7);
    let batch = opts.batch_envs.max(1);
    for chunk_start in (0..opts.trials).step_by(batch) {
        let n = batch.min(opts.trials - chunk_start);
        let mut envs: Vec<MazeEnv> = (0..n).map(|_| MazeEnv::new(model.clone())).collect();
        for (i, e) in envs.iter_mut().enumerate() {
            e.reset(opts.seed + (chunk_start + i) as u64);
            if let Some(g) = opts.goal {
                e.set_goal(g);
            }
        }
        let mut filter = StateFilter::new(&agent.model, n);
        let mut prev = vec![0.0f32; n * a];
        let mut obs_norm = vec![0.0f32; n * o];
        let mut goals_norm = vec![0.0f32; n * 2];
        let mut skills: Vec<Vec<f32>> = vec![vec![0.0; agent.model.cfg.skill_dim]; n];
        let mut warm: Option<Vec<Vec<f32>>> = None;
        let mut done: Vec<Option<usize>> = vec![None; n];
        let mut decisions = 0;
        let mut paths: Vec<Vec<[f32; 2]>> = vec![Vec::new(); n];
        let mut actions = vec![0.0f32; n * a];
        let max_steps = model.config.max_episode_steps;
        for t in 0..max_steps {
            for (i, e) in envs.iter().enumerate() {
                norm.obs(&e.observation(), &mut obs_norm[i * o..(i + 1) * o]);
                let g = e.goal();
                norm.goal(&[g[0] as f32, g[1] as f32], &mut goals_norm[i * 2..(i + 1) * 2]);
                if opts.keep_paths && done[i].is_none() {
                    let xy = e.xy();
                    paths[i].push([xy[0] as f32, xy[1] as f32]);
                }
            }
            filter.observe(&agent.model, agent.params(), &obs_norm, &prev);
            if t % hh == 0 {
                let s0 = filter.state().0.to_vec();
                skills = match opts.method {
                    Method::Salt => {
                        // Per trial and time step: a trial's plans do not depend on its batch.
                        let seeds: Vec<u64> = (0..n).map(|i| (opts.seed + (chunk_start + i) as u64).wrapping_mul(1_000_003).wrapping_add(t as u64)).collect();
                        let (z, plans): (Vec<Vec<f32>>, Vec<Plan>) = agent.plan(&opts.cem, &s0, &goals_norm, &seeds, warm.as_deref());
                        warm = Some(plans.into_iter().map(|p| p.mean).collect());
                        z
                    }
                    Method::Lowlevel => agent.prior_skills(&s0, &mut rng),
                };
                decisions += 1;
            }
            agent.act(&obs_norm, &skills, &mut actions);
            let acts: Vec<Vec<f32>> = (0..n).map(|i| if done[i].is_some() { vec![0.0; a] } else { actions[i * a..(i + 1) * a].to_vec() }).collect();
            let outcomes = step_parallel(&mut envs, &acts)?;
            prev.copy_from_slice(&actions);
            for (i, r) in outcomes.iter().enumerate() {
                if done[i].is_none() && r.success {
                    done[i] = Some(t + 1);
                }
            }
            if done.iter().all(Option::is_some) {
                break;
            }
        }
        for (i, e) in envs.iter().enumerate() {
            let rec = TrialRecord {
                trial: chunk_start + i,
                seed: opts.seed + (chunk_start + i) as u64,
                method: opts.method,
                success: done[i].is_some(),
                steps: done[i].unwrap_or(max_steps),
                final_distance: e.distance_to_goal(),
                goal: e.goal(),
                decisions,
                path: std::mem::take(&mut paths[i]),
            };
            on_trial(&rec);
            out.push(rec);
        }
    }
    Ok(out)
}
