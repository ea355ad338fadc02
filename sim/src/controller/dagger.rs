//! DAgger (Ross et al., 2011) for the neural ant policy: roll out the current policy (mixed with
//! the scripted gait, whose share `beta` halves every iteration), label every visited state with
//! the scripted gait's action there, add the states to the aggregate, and refit the policy.
//!
//! Plain behaviour cloning of the gait learns its actions but drifts away from the states the gait
//! visits, where it has never been shown what to do; DAgger trains on the policy's own states.
//! Each iteration keeps a held-out share of its new states, so the report separates imitation
//! error (action error on held-out states) from closed-loop success.

use super::ant::{AntController, AntGait};
use super::neural::{NeuralPolicy, PolicyConfig};
use super::waypoints::WaypointFollower;
use super::{evaluate, Behaviour, Controller};
use crate::collect::random_cell;
use crate::env::{EnvModel, MazeEnv, Robot};
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use salt_shared::nn::adam::Adam;
use salt_shared::nn::mlp::MlpCache;
use serde::Serialize;
use std::sync::Arc;

#[derive(Clone, Debug)]
pub struct DaggerOptions {
    pub iterations: usize,
    pub episodes_per_iteration: usize,
    pub episode_steps: usize,
    /// Adam steps after each iteration's collection.
    pub train_steps: usize,
    pub batch: usize,
    pub lr: f32,
    pub hidden: Vec<usize>,
    /// Gaussian noise on the executed action (not the label), so the states cover what noisy
    /// data collection will visit.
    pub action_noise: f32,
    /// Start-to-goal trials on the first environment after each iteration.
    pub eval_trials: usize,
    pub seed: u64,
}

impl DaggerOptions {
    fn validate(&self) -> Result<()> {
        let counts = [
            ("--iterations", self.iterations),
            ("--episodes", self.episodes_per_iteration),
            ("--episode-steps", self.episode_steps),
            ("--train-steps", self.train_steps),
            ("--batch", self.batch),
        ];
        for (name, v) in counts {
            if v == 0 {
                bail!("{name} must be at least 1");
            }
        }
        if self.batch > 1 << 16 || self.episode_steps > 100_000 || self.episodes_per_iteration > 100_000 {
            bail!("--batch (at most 65536), --episode-steps and --episodes (at most 100000) are out of range");
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr < 1.0) {
            bail!("--lr must be in (0, 1), got {}", self.lr);
        }
        if !(self.action_noise.is_finite() && (0.0..=2.0).contains(&self.action_noise)) {
            bail!("--action-noise must be in [0, 2], got {}", self.action_noise);
        }
        Ok(())
    }
}

/// What one iteration did; the training command prints these and stores them in the file.
#[derive(Clone, Debug, Serialize)]
pub struct IterationReport {
    pub iteration: usize,
    /// Share of steps on which the scripted gait's action was executed.
    pub beta: f64,
    pub new_states: usize,
    pub aggregate_states: usize,
    /// Mean squared action error per action entry on the training batches of the last 10% of steps.
    pub train_mse: f64,
    /// The same on held-out states of all iterations so far (never trained on).
    pub heldout_mse: f64,
    /// Start-to-goal success of the policy alone, and its mean final distance (m).
    pub success_rate: f64,
    pub mean_final_distance: f64,
    pub seconds: f64,
}

/// Labelled states: raw policy inputs and the scripted gait's actions, row by row.
#[derive(Default)]
struct Labelled {
    inputs: Vec<f32>,
    labels: Vec<f32>,
}

impl Labelled {
    fn rows(&self, act_dim: usize) -> usize {
        self.labels.len() / act_dim
    }
    fn extend(&mut self, other: &Labelled) {
        self.inputs.extend_from_slice(&other.inputs);
        self.labels.extend_from_slice(&other.labels);
    }
}

/// One diverse episode (random start and goal cells, a new goal on arrival) in `model`, acting
/// with the gait on a `beta` share of steps and the policy on the rest, labelled by the gait.
fn rollout(model: &Arc<EnvModel>, policy: Option<&NeuralPolicy>, beta: f64, opts: &DaggerOptions, seed: u64) -> Result<Labelled> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xDA66_E000);
    let mut env = MazeEnv::new(model.clone());
    let cells = env.maze().free_cells();
    let start = random_cell(&mut rng, &cells, None);
    let goal = random_cell(&mut rng, &cells, Some(start));
    env.reset_to(seed, start, goal)?;
    let gait = AntGait::shipped()?;
    let follower = WaypointFollower::new(env.maze().clone(), gait.clearance);
    let mut expert = AntController::new(gait, env.maze().clone());
    let ad = env.act_dim();
    let (mut label, mut action) = (vec![0.0f32; ad], vec![0.0f32; ad]);
    let mut input = policy.map(|p| vec![0.0f32; p.cfg.input_dim()]).unwrap_or_default();
    let mut cache = MlpCache::default();
    let mut out = Labelled::default();
    for _ in 0..opts.episode_steps {
        let obs = env.observation();
        let dir = follower.direction(env.xy(), env.goal());
        expert.act(&env, &mut label);
        out.inputs.extend(NeuralPolicy::raw_input(&obs, dir));
        out.labels.extend_from_slice(&label);
        match policy {
            Some(p) if rng.random::<f64>() >= beta => {
                p.write_input(&obs, dir, &mut input);
                p.act_rows(&input, 1, &mut cache, &mut action);
            }
            _ => action.copy_from_slice(&label),
        }
        for a in action.iter_mut() {
            *a = (*a + opts.action_noise * rng.sample::<f32, _>(StandardNormal)).clamp(-1.0, 1.0);
        }
        let Ok(step) = env.step(&action) else { break };
        if step.success {
            let here = env.maze().xy_to_cell(env.xy());
            let next = random_cell(&mut rng, &cells, here);
            let g = env.goal_point(next);
            env.set_goal(g);
        }
        // A flipped ant cannot right itself; the gait's labels there teach nothing.
        if env.torso_up().1 < 0.0 {
            break;
        }
    }
    Ok(out)
}

/// Mean and standard deviation (floored) of each input column.
fn fit_normalisation(data: &Labelled, dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (data.inputs.len() / dim).max(1) as f64;
    let mut mean = vec![0.0f64; dim];
    let mut sq = vec![0.0f64; dim];
    for row in data.inputs.chunks_exact(dim) {
        for (j, &x) in row.iter().enumerate() {
            mean[j] += x as f64 / n;
            sq[j] += (x as f64).powi(2) / n;
        }
    }
    let std = mean.iter().zip(&sq).map(|(m, s)| ((s - m * m).max(0.0).sqrt().max(1e-3)) as f32).collect();
    (mean.into_iter().map(|m| m as f32).collect(), std)
}

/// Squared error of clipped actions; where the label sits on a bound and the output is beyond
/// it, the clipped action is already right and no gradient flows. Returns the summed error and
/// writes d(error)/d(output) scaled by `scale`.
fn clipped_mse(out: &[f32], labels: &[f32], scale: f32, grad: &mut [f32]) -> f64 {
    let mut sum = 0.0f64;
    for ((g, &y), &t) in grad.iter_mut().zip(out).zip(labels) {
        let e = y.clamp(-1.0, 1.0) - t;
        sum += (e as f64).powi(2);
        let saturated = (y >= 1.0 && t >= 1.0) || (y <= -1.0 && t <= -1.0);
        *g = if saturated { 0.0 } else { 2.0 * (y - t) * scale };
    }
    sum
}

/// Mean squared action error of `policy` over labelled rows (normalising inputs on the way).
fn mse(policy: &NeuralPolicy, data: &Labelled) -> f64 {
    let (d, a) = (policy.cfg.input_dim(), policy.cfg.act_dim);
    let rows = data.rows(a);
    if rows == 0 {
        return f64::NAN;
    }
    let chunk = 4096;
    let sums: Vec<f64> = (0..rows.div_ceil(chunk))
        .into_par_iter()
        .map(|c| {
            let (r0, r1) = (c * chunk, ((c + 1) * chunk).min(rows));
            let mut input = vec![0.0f32; (r1 - r0) * d];
            normalise_rows(policy, &data.inputs[r0 * d..r1 * d], &mut input);
            let mut out = vec![0.0f32; (r1 - r0) * a];
            policy.act_rows(&input, r1 - r0, &mut MlpCache::default(), &mut out);
            out.iter().zip(&data.labels[r0 * a..r1 * a]).map(|(y, t)| ((y - t) as f64).powi(2)).sum()
        })
        .collect();
    sums.iter().sum::<f64>() / (rows * a) as f64
}

fn normalise_rows(policy: &NeuralPolicy, raw: &[f32], out: &mut [f32]) {
    let d = policy.cfg.input_dim();
    for (o, r) in out.chunks_exact_mut(d).zip(raw.chunks_exact(d)) {
        for j in 0..d {
            o[j] = (r[j] - policy.in_mean[j]) / policy.in_std[j];
        }
    }
}

/// Adam steps on uniformly drawn rows of `data`; returns the mean error of the last 10% of steps.
fn fit(policy: &mut NeuralPolicy, adam: &mut Adam, data: &Labelled, opts: &DaggerOptions, rng: &mut ChaCha8Rng) -> Result<f64> {
    let (d, a, b) = (policy.cfg.input_dim(), policy.cfg.act_dim, opts.batch);
    let rows = data.rows(a);
    let mut raw = vec![0.0f32; b * d];
    let mut input = vec![0.0f32; b * d];
    let mut labels = vec![0.0f32; b * a];
    let mut dy = vec![0.0f32; b * a];
    let mut grads = vec![0.0f32; policy.params.len()];
    let mut cache = MlpCache::default();
    let tail = (opts.train_steps / 10).max(1);
    let mut tail_err = 0.0;
    for step in 0..opts.train_steps {
        for r in 0..b {
            let i = rng.random_range(0..rows);
            raw[r * d..(r + 1) * d].copy_from_slice(&data.inputs[i * d..(i + 1) * d]);
            labels[r * a..(r + 1) * a].copy_from_slice(&data.labels[i * a..(i + 1) * a]);
        }
        normalise_rows(policy, &raw, &mut input);
        policy.net.forward(&policy.params, &input, b, &mut cache);
        let err = clipped_mse(cache.output(), &labels, 1.0 / (b * a) as f32, &mut dy) / (b * a) as f64;
        if !err.is_finite() {
            bail!("DAgger training diverged at step {step}; lower --lr");
        }
        grads.fill(0.0);
        policy.net.backward(&policy.params, &mut grads, &mut cache, &dy, None);
        // A cosine decay within each iteration's fit settles the weights before the next rollout.
        let lr = opts.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f32::consts::PI * step as f32 / opts.train_steps as f32).cos()));
        adam.step(0, 0..policy.params.len(), &mut policy.params, &grads, lr);
        if step + tail >= opts.train_steps {
            tail_err += err / tail as f64;
        }
    }
    Ok(tail_err)
}

/// Train a neural ant policy by DAgger in the given mazes (episodes cycle through them); success
/// is measured in the first. `report` sees each iteration as it ends.
pub fn train(
    models: &[Arc<EnvModel>],
    opts: &DaggerOptions,
    mut report: impl FnMut(&IterationReport),
) -> Result<(NeuralPolicy, Vec<IterationReport>)> {
    opts.validate()?;
    let Some(first) = models.first() else { bail!("DAgger needs at least one environment") };
    for m in models {
        if m.config.robot != Robot::Ant {
            bail!("{}: DAgger trains the ant's policy; this is a {:?} maze", m.config.name, m.config.robot);
        }
        if (m.obs_dim(), m.act_dim()) != (first.obs_dim(), first.act_dim()) {
            bail!("{} and {} have different observation or action sizes", first.config.name, m.config.name);
        }
    }
    let cfg =
        PolicyConfig { obs_dim: first.obs_dim(), act_dim: first.act_dim(), hidden: opts.hidden.clone(), clearance: AntGait::shipped()?.clearance };
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut policy: Option<NeuralPolicy> = None;
    let mut adam: Option<Adam> = None;
    let (mut train, mut heldout) = (Labelled::default(), Labelled::default());
    let mut reports = Vec::new();
    for it in 0..opts.iterations {
        let t0 = std::time::Instant::now();
        let beta = if policy.is_none() { 1.0 } else { 0.5f64.powi(it as i32) };
        let base = opts.seed.wrapping_mul(1_000_003).wrapping_add((it * opts.episodes_per_iteration) as u64);
        let episodes: Vec<Labelled> = (0..opts.episodes_per_iteration)
            .into_par_iter()
            .map(|e| rollout(&models[e % models.len()], policy.as_ref(), beta, opts, base + e as u64))
            .collect::<Result<_>>()?;
        let mut new_states = 0;
        // Every 20th episode is held out: its states are never trained on.
        for (e, ep) in episodes.iter().enumerate() {
            new_states += ep.rows(cfg.act_dim);
            if e % 20 == 19 {
                heldout.extend(ep)
            } else {
                train.extend(ep)
            }
        }
        if train.rows(cfg.act_dim) == 0 {
            bail!("DAgger iteration {it} collected no states");
        }
        let p = policy.get_or_insert_with(|| {
            let (mean, std) = fit_normalisation(&train, cfg.input_dim());
            NeuralPolicy::new(cfg.clone(), mean, std, opts.seed).expect("a validated config")
        });
        let adam = adam.get_or_insert_with(|| Adam::new(p.params.len(), 1));
        let train_mse = fit(p, adam, &train, opts, &mut rng)?;
        let heldout_mse = mse(p, &heldout);
        let trials = evaluate(first, &Behaviour::Neural(Arc::new(p.clone())), opts.eval_trials, 1000)?;
        let n = trials.len().max(1) as f64;
        let r = IterationReport {
            iteration: it,
            beta,
            new_states,
            aggregate_states: train.rows(cfg.act_dim),
            train_mse,
            heldout_mse,
            success_rate: trials.iter().filter(|t| t.success).count() as f64 / n,
            mean_final_distance: trials.iter().map(|t| t.final_distance).sum::<f64>() / n,
            seconds: t0.elapsed().as_secs_f64(),
        };
        report(&r);
        reports.push(r);
    }
    let mut p = policy.expect("at least one iteration ran");
    p.info.insert("trainer".into(), "DAgger against the scripted ant gait".into());
    p.info.insert("envs".into(), models.iter().map(|m| m.config.name.clone()).collect::<Vec<_>>().join(","));
    p.info.insert("iterations".into(), serde_json::to_string(&reports)?);
    Ok((p, reports))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clipped_error_ignores_outputs_beyond_a_saturated_label() {
        let mut g = [0.0f32; 4];
        let e = clipped_mse(&[1.5, -2.0, 0.5, 1.5], &[1.0, -1.0, 0.0, 0.5], 1.0, &mut g);
        assert_eq!(&g[..2], &[0.0, 0.0]);
        assert!((g[2] - 1.0).abs() < 1e-6 && (g[3] - 2.0).abs() < 1e-6, "{g:?}");
        assert!((e - (0.25 + 0.25)).abs() < 1e-9, "{e}");
    }

    #[test]
    fn bad_options_are_refused() {
        let ok = DaggerOptions {
            iterations: 1,
            episodes_per_iteration: 2,
            episode_steps: 10,
            train_steps: 5,
            batch: 8,
            lr: 1e-3,
            hidden: vec![8],
            action_noise: 0.1,
            eval_trials: 1,
            seed: 0,
        };
        assert!(ok.validate().is_ok());
        assert!(DaggerOptions { lr: f32::NAN, ..ok.clone() }.validate().is_err());
        assert!(DaggerOptions { batch: 0, ..ok.clone() }.validate().is_err());
        assert!(DaggerOptions { action_noise: -1.0, ..ok.clone() }.validate().is_err());
        assert!(DaggerOptions { episode_steps: 1 << 40, ..ok }.validate().is_err());
    }
}
