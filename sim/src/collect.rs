//! Offline dataset generation with a behaviour policy (scripted or neural), in D4RL's layout, parallel over
//! episodes and reproducible: episode `i` is seeded with `seed + i` whatever the worker count.

use crate::controller::Behaviour;
use crate::env::{EnvModel, MazeEnv};
use crate::maze::Cell;
use anyhow::{bail, Result};
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use salt_shared::Dataset;
use serde::{Deserialize, Serialize};
use std::str::FromStr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum DatasetKind {
    /// D4RL "diverse": random start cell and random goal cells, re-targeted on arrival.
    Diverse,
    /// D4RL "play"-like: the configured start cell, random goal cells.
    Play,
}

impl FromStr for DatasetKind {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "diverse" => Ok(DatasetKind::Diverse),
            "play" => Ok(DatasetKind::Play),
            _ => bail!("unknown dataset kind '{s}' (known: diverse, play)"),
        }
    }
}

#[derive(Clone, Debug)]
pub struct GenerateOptions {
    pub kind: DatasetKind,
    pub episodes: usize,
    pub workers: usize,
    pub seed: u64,
    /// Gaussian noise added to the controller's actions (then clipped), for coverage.
    pub action_noise: f32,
    pub behaviour: Behaviour,
}

/// Transitions needed for D4RL-sized data (1e6) at a given episode length.
pub fn default_episodes(max_episode_steps: usize) -> usize {
    1_000_000usize.div_ceil(max_episode_steps)
}

pub(crate) fn random_cell(rng: &mut ChaCha8Rng, cells: &[Cell], not: Option<Cell>) -> Cell {
    loop {
        let c = *cells.choose(rng).expect("maze has free cells");
        if Some(c) != not || cells.len() == 1 {
            return c;
        }
    }
}

/// One episode of `max_episode_steps` transitions.
fn episode(model: &Arc<EnvModel>, opts: &GenerateOptions, index: usize, done: &AtomicUsize) -> Result<(Dataset, usize)> {
    let seed = opts.seed.wrapping_add(index as u64);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5A17_DA7A);
    let mut env = MazeEnv::new(model.clone());
    let cells = env.maze().free_cells();
    let start = match opts.kind {
        DatasetKind::Diverse => random_cell(&mut rng, &cells, None),
        DatasetKind::Play => env.config().start_cell,
    };
    let goal = random_cell(&mut rng, &cells, Some(start));
    env.reset_to(seed, start, goal)?;
    let mut ctl = opts.behaviour.controller(&env)?;
    let (od, ad) = (env.obs_dim(), env.act_dim());
    let mut ds = Dataset::new(od, ad, model.nq(), model.nv());
    let mut action = vec![0.0f32; ad];
    let mut goals_reached = 0;
    let t_max = env.config().max_episode_steps;
    for t in 0..t_max {
        ds.observations.extend(env.observation());
        ds.qpos.extend(env.qpos().iter().map(|&q| q as f32));
        ds.qvel.extend(env.qvel().iter().map(|&v| v as f32));
        let g = env.goal();
        ds.goals.extend([g[0] as f32, g[1] as f32]);
        ctl.act(&env, &mut action);
        for a in action.iter_mut() {
            *a = (*a + opts.action_noise * rng.sample::<f32, _>(StandardNormal)).clamp(-1.0, 1.0);
        }
        ds.actions.extend_from_slice(&action);
        let out = match env.step(&action) {
            Ok(o) => o,
            // A diverged simulation ends the episode here; what was recorded stays valid.
            Err(_) => {
                *ds.timeouts.last_mut().unwrap_or(&mut false) = true;
                break;
            }
        };
        ds.rewards.push(out.reward);
        ds.terminals.push(false);
        ds.timeouts.push(out.truncated || t + 1 == t_max);
        if out.success {
            // D4RL's diverse data keeps walking: pick a new goal cell on arrival.
            goals_reached += 1;
            let here = env.maze().xy_to_cell(env.xy());
            let next = random_cell(&mut rng, &cells, here);
            let gxy = env.goal_point(next);
            env.set_goal(gxy);
        }
        done.fetch_add(1, Ordering::Relaxed);
        if out.truncated {
            break;
        }
    }
    // A diverged step recorded its observation and action but no outcome: drop that row everywhere.
    let n = ds.rewards.len();
    ds.observations.truncate(n * od);
    ds.actions.truncate(n * ad);
    ds.qpos.truncate(n * ds.nq);
    ds.qvel.truncate(n * ds.nv);
    ds.goals.truncate(n * 2);
    Ok((ds, goals_reached))
}

/// Statistics of a generation run.
#[derive(Clone, Debug, Serialize)]
pub struct GenerateReport {
    pub transitions: usize,
    pub episodes: usize,
    pub goals_reached: usize,
    pub seconds: f64,
}

/// Generate a dataset; `progress` receives the number of transitions done so far (from any thread).
pub fn generate(model: &Arc<EnvModel>, opts: &GenerateOptions, progress: impl Fn(usize) + Sync) -> Result<(Dataset, GenerateReport)> {
    if opts.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let t0 = std::time::Instant::now();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(opts.workers.max(1)).build()?;
    let done = AtomicUsize::new(0);
    let parts: Vec<Result<(Dataset, usize)>> = pool.install(|| {
        (0..opts.episodes)
            .into_par_iter()
            .map(|i| {
                let r = episode(model, opts, i, &done);
                progress(done.load(Ordering::Relaxed));
                r
            })
            .collect()
    });
    let cfg = &model.config;
    let mut ds = Dataset::new(model.obs_dim(), model.act_dim(), model.nq(), model.nv());
    let mut goals_reached = 0;
    for p in parts {
        let (part, g) = p?;
        ds.extend(&part);
        goals_reached += g;
    }
    ds.metadata = [
        ("env".into(), cfg.name.clone()),
        ("kind".into(), format!("{:?}", opts.kind).to_lowercase()),
        ("seed".into(), opts.seed.to_string()),
        ("action_noise".into(), opts.action_noise.to_string()),
        ("generator".into(), format!("salt dataset generate ({} on maze waypoints)", opts.behaviour.describe(cfg.robot))),
        ("behaviour".into(), opts.behaviour.describe(cfg.robot)),
        ("env_config".into(), serde_json::to_string(cfg)?),
    ]
    .into();
    if let Some(hash) = opts.behaviour.sha256() {
        ds.metadata.insert("behaviour_sha256".into(), hash.to_string());
    }
    let report = GenerateReport { transitions: ds.len(), episodes: ds.episodes().len(), goals_reached, seconds: t0.elapsed().as_secs_f64() };
    Ok((ds, report))
}
