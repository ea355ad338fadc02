//! `salt bench sim`: environment steps per second against raw `mj_step` of the same model, and
//! (paired round by round, where the caller supplies them) against Gymnasium-Robotics' maze
//! environments.

use crate::env::{EnvModel, MazeEnv};
use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use salt_shared::bench_stats::{median, median_of_present, paired_ratio};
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
    /// The other side's env steps/s (median of its rounds), where one was paired.
    pub gymnasium_env_steps_per_s: Option<f64>,
    /// Our time per env step over Gymnasium's, median of the per-round ratios (below 1: faster).
    pub gymnasium_ratio: Option<f64>,
}

fn random_actions(n: usize, act_dim: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n * act_dim).map(|_| rng.random_range(-1.0..1.0)).collect()
}

/// Seconds spent by the environment wrapper and by raw `mj_step` calls doing the same work: `steps`
/// env steps against `steps * frame_skip` raw steps with the same controls and resets. The two run
/// interleaved in short chunks on the same thread so that outside load hits both alike.
fn time_pair(model: &Arc<EnvModel>, actions: &[f32], steps: usize, seed: u64) -> Result<(f64, f64)> {
    const CHUNK: usize = 100;
    let mut env = MazeEnv::new(model.clone());
    let mut raw = MazeEnv::new(model.clone());
    env.reset(seed);
    raw.reset(seed);
    let ad = env.act_dim();
    let skip = model.config.frame_skip;
    let episode = model.config.max_episode_steps;
    let mut obs = vec![0.0f32; env.obs_dim()];
    let (mut t_env, mut t_raw) = (0.0, 0.0);
    let action = |i: usize| &actions[(i * ad) % actions.len()..][..ad];
    for c0 in (0..steps).step_by(CHUNK) {
        let c1 = (c0 + CHUNK).min(steps);
        let t = Instant::now();
        for i in c0..c1 {
            if env.step(action(i))?.truncated {
                env.reset(seed + i as u64);
            }
            env.write_observation(&mut obs);
            std::hint::black_box(&obs);
        }
        t_env += t.elapsed().as_secs_f64();
        let t = Instant::now();
        for i in c0..c1 {
            let data = raw.mj_data_mut();
            model.action_to_ctrl(action(i), data.ctrl_mut())?;
            for _ in 0..skip {
                data.step();
            }
            // Reset exactly where the environment does, so both simulate the same states.
            if (i + 1) % episode == 0 {
                raw.reset(seed + i as u64);
            }
        }
        t_raw += t.elapsed().as_secs_f64();
    }
    Ok((t_env, t_raw))
}

/// Medians over `repeats` of `threads` envs stepping `steps` each (env and raw interleaved).
/// `after_round` runs once after each of our rounds and returns the other side's env steps/s for
/// one round of its own (None: nothing to pair with).
pub fn bench(model: &Arc<EnvModel>, threads: usize, steps: usize, repeats: usize, mut after_round: impl FnMut() -> Option<f64>) -> Result<SimBench> {
    let actions = random_actions(4096, model.act_dim(), 1);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let (mut env_t, mut raw_t, mut paired) = (vec![], vec![], vec![]);
    for r in 0..repeats.max(1) {
        let seed = 100 * r as u64;
        let times: Vec<(f64, f64)> =
            pool.install(|| (0..threads).into_par_iter().map(|k| time_pair(model, &actions, steps, seed + k as u64)).collect::<Result<_>>())?;
        env_t.push(times.iter().map(|t| t.0).fold(0.0, f64::max));
        raw_t.push(times.iter().map(|t| t.1).fold(0.0, f64::max));
        let ours = env_t[r] / (threads * steps) as f64;
        paired.push((ours, after_round().map(|rate| 1.0 / rate)));
    }
    let ratio = median(env_t.iter().zip(&raw_t).map(|(e, r)| e / r).collect());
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
        overhead_fraction: ratio - 1.0,
        gymnasium_env_steps_per_s: median_of_present(paired.iter().map(|p| p.1.map(|t| 1.0 / t))),
        gymnasium_ratio: paired_ratio(paired),
    })
}
