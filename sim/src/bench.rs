//! `salt bench sim`: environment steps per second against raw `mj_step` of the same model.

use crate::env::{EnvModel, MazeEnv};
use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct SimBench {
    pub env: String,
    pub threads: usize,
    /// Environment steps per second over all threads.
    pub env_steps_per_s: f64,
    pub env_steps_per_s_per_thread: f64,
    /// Raw `mj_step` calls per second over all threads (the same model and controls).
    pub raw_mj_steps_per_s: f64,
    pub frame_skip: usize,
    /// Extra time of the environment wrapper relative to the raw stepping it performs.
    pub overhead_fraction: f64,
}

fn random_actions(n: usize, act_dim: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n * act_dim).map(|_| rng.random_range(-1.0..1.0)).collect()
}

/// Seconds for `steps` environment steps on one env.
fn time_env(model: &Arc<EnvModel>, actions: &[f32], steps: usize, seed: u64) -> Result<f64> {
    let mut env = MazeEnv::new(model.clone());
    env.reset(seed);
    let ad = env.act_dim();
    let mut obs = vec![0.0f32; env.obs_dim()];
    let t = Instant::now();
    for i in 0..steps {
        let a = &actions[(i * ad) % actions.len()..][..ad];
        if env.step(a)?.truncated {
            env.reset(seed + i as u64);
        }
        env.write_observation(&mut obs);
        std::hint::black_box(&obs);
    }
    Ok(t.elapsed().as_secs_f64())
}

/// Seconds for the same controls applied by hand with `steps * frame_skip` raw `mj_step` calls.
fn time_raw(model: &Arc<EnvModel>, actions: &[f32], steps: usize, seed: u64) -> Result<f64> {
    let mut env = MazeEnv::new(model.clone());
    env.reset(seed);
    let ad = env.act_dim();
    let skip = model.config.frame_skip;
    let episode = model.config.max_episode_steps;
    let t = Instant::now();
    for i in 0..steps {
        let a = &actions[(i * ad) % actions.len()..][..ad];
        let data = env.mj_data_mut();
        model.action_to_ctrl(a, data.ctrl_mut())?;
        for _ in 0..skip {
            data.step();
        }
        // Reset exactly where the environment does, so both runs simulate the same states.
        if (i + 1) % episode == 0 {
            env.reset(seed + i as u64);
        }
    }
    Ok(t.elapsed().as_secs_f64())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median over `repeats` of `threads` envs stepping `steps` each, env and raw runs alternated.
pub fn bench(model: &Arc<EnvModel>, threads: usize, steps: usize, repeats: usize) -> Result<SimBench> {
    let actions = random_actions(4096, model.act_dim(), 1);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let (mut env_t, mut raw_t) = (vec![], vec![]);
    for r in 0..repeats.max(1) {
        let seed = 100 * r as u64;
        let e: Vec<f64> = pool.install(|| {
            (0..threads).into_par_iter().map(|k| time_env(model, &actions, steps, seed + k as u64)).collect::<Result<_>>()
        })?;
        let w: Vec<f64> = pool.install(|| {
            (0..threads).into_par_iter().map(|k| time_raw(model, &actions, steps, seed + k as u64)).collect::<Result<_>>()
        })?;
        env_t.push(e.iter().cloned().fold(0.0, f64::max));
        raw_t.push(w.iter().cloned().fold(0.0, f64::max));
    }
    let (te, tr) = (median(env_t), median(raw_t));
    let skip = model.config.frame_skip;
    let total = (threads * steps) as f64;
    Ok(SimBench {
        env: model.config.name.clone(),
        threads,
        env_steps_per_s: total / te,
        env_steps_per_s_per_thread: steps as f64 / te,
        raw_mj_steps_per_s: total * skip as f64 / tr,
        frame_skip: skip,
        overhead_fraction: te / tr - 1.0,
    })
}
