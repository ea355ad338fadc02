//! From a dataset to training batches: normalisation statistics, fixed-length windows cut from
//! episodes with a stride, a train/validation split by episode, and batch assembly.

use super::config::{ModelConfig, ScoreTarget};
use super::model::Batch;
use crate::dataset::{column_stats, Dataset};
use crate::geodesic::Geodesic;
use crate::maze::{CellFrame, Maze};
use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Normalisation applied to model inputs; stored with the model in checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub obs_mean: Vec<f32>,
    pub obs_std: Vec<f32>,
    /// Goals are positions: normalised with the x/y statistics of the observation (dims 0, 1).
    pub goal_mean: Vec<f32>,
    pub goal_std: Vec<f32>,
    /// Score targets (negative distances) are divided by this.
    pub score_scale: f32,
    /// The distance the score targets measure.
    #[serde(default)]
    pub score_metric: ScoreMetric,
}

/// The distance a score target is the negative of: straight, or through a maze's free space.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScoreMetric {
    #[default]
    Euclidean,
    Maze(Geodesic),
}

/// The part of a generated dataset's `env_config` attribute that describes its maze.
#[derive(Deserialize)]
struct EnvMaze {
    name: String,
    maze: Vec<String>,
    scale: f64,
    frame: CellFrame,
}

impl ScoreMetric {
    /// The metric `target` asks for on the dataset read from `source`; the maze distance needs
    /// the layout that `salt dataset generate` writes into the `env_config` attribute.
    pub fn for_dataset(target: ScoreTarget, ds: &Dataset, source: &str) -> Result<Self> {
        match target {
            ScoreTarget::Euclidean => Ok(ScoreMetric::Euclidean),
            ScoreTarget::Maze => {
                let Some(text) = ds.metadata("env_config") else {
                    bail!("{source}: score_target = \"maze\" needs the maze layout, and this file has no 'env_config' attribute (datasets from `salt dataset generate` have one)");
                };
                let env: EnvMaze =
                    serde_json::from_str(text).with_context(|| format!("{source}: the 'env_config' attribute does not describe a maze"))?;
                let rows: Vec<&str> = env.maze.iter().map(String::as_str).collect();
                let maze = Maze::from_rows(&env.name, &rows, env.scale, env.frame).with_context(|| format!("{source}: env_config"))?;
                Ok(ScoreMetric::Maze(Geodesic::new(maze, Geodesic::DEFAULT_SUBDIVISIONS)?))
            }
        }
    }

    pub fn target(&self) -> ScoreTarget {
        match self {
            ScoreMetric::Euclidean => ScoreTarget::Euclidean,
            ScoreMetric::Maze(_) => ScoreTarget::Maze,
        }
    }
}

impl Normalizer {
    /// The normalisation that changes nothing (zero means, unit deviations and score scale), the
    /// straight-line score: for data already on the model's scale.
    pub fn identity(obs_dim: usize, goal_dim: usize) -> Self {
        Normalizer {
            obs_mean: vec![0.0; obs_dim],
            obs_std: vec![1.0; obs_dim],
            goal_mean: vec![0.0; goal_dim],
            goal_std: vec![1.0; goal_dim],
            score_scale: 1.0,
            score_metric: ScoreMetric::Euclidean,
        }
    }

    pub fn fit(ds: &Dataset, goal_dim: usize) -> Self {
        let (obs_mean, obs_std) = column_stats(&ds.observations, ds.obs_dim);
        let obs_std: Vec<f32> = obs_std.iter().map(|s| s.max(1e-3)).collect();
        let g = goal_dim.min(ds.obs_dim);
        // A typical distance: the spread of positions.
        let score_scale = (obs_std[..g].iter().map(|s| s * s).sum::<f32>()).sqrt().max(1e-3);
        Normalizer {
            goal_mean: obs_mean[..g].to_vec(),
            goal_std: obs_std[..g].to_vec(),
            obs_mean,
            obs_std,
            score_scale,
            score_metric: ScoreMetric::Euclidean,
        }
    }
    /// The tensors a checkpoint stores the normalisation as (`norm.*`), with their values.
    pub fn tensors(&self) -> [(&'static str, &[f32]); 5] {
        [
            ("norm.obs_mean", &self.obs_mean),
            ("norm.obs_std", &self.obs_std),
            ("norm.goal_mean", &self.goal_mean),
            ("norm.goal_std", &self.goal_std),
            ("norm.score_scale", std::slice::from_ref(&self.score_scale)),
        ]
    }

    /// The normalisation read back from a checkpoint's tensors (`get(name, shape)`), checked:
    /// means finite, scales finite and positive. Errors name `src`.
    pub fn from_tensors(
        get: impl Fn(&str, &[usize]) -> Result<Vec<f32>>,
        obs_dim: usize,
        goal_dim: usize,
        score_metric: ScoreMetric,
        src: &str,
    ) -> Result<Self> {
        let norm = Normalizer {
            obs_mean: get("norm.obs_mean", &[obs_dim])?,
            obs_std: get("norm.obs_std", &[obs_dim])?,
            goal_mean: get("norm.goal_mean", &[goal_dim])?,
            goal_std: get("norm.goal_std", &[goal_dim])?,
            score_scale: get("norm.score_scale", &[1])?[0],
            score_metric,
        };
        for (what, v) in [("norm.obs_mean", &norm.obs_mean[..]), ("norm.goal_mean", &norm.goal_mean[..])] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                bail!("checkpoint {src}: {what}[{i}] is {} (NaN or infinite)", v[i]);
            }
        }
        for (what, v) in [("norm.obs_std", &norm.obs_std[..]), ("norm.goal_std", &norm.goal_std[..]), ("norm.score_scale", &[norm.score_scale][..])] {
            if let Some(i) = v.iter().position(|x| !(x.is_finite() && *x > 0.0)) {
                bail!("checkpoint {src}: {what}[{i}] is {}, a scale must be finite and positive", v[i]);
            }
        }
        Ok(norm)
    }

    pub fn obs(&self, raw: &[f32], out: &mut [f32]) {
        for (i, (o, r)) in out.iter_mut().zip(raw).enumerate() {
            *o = (r - self.obs_mean[i]) / self.obs_std[i];
        }
    }
    pub fn goal(&self, raw: &[f32], out: &mut [f32]) {
        for (i, (o, r)) in out.iter_mut().zip(raw).enumerate() {
            *o = (r - self.goal_mean[i]) / self.goal_std[i];
        }
    }
    /// Distance in metres from `xy` to the goal `g` under the score metric.
    pub fn distance(&self, xy: &[f32], g: &[f32]) -> f32 {
        match &self.score_metric {
            ScoreMetric::Euclidean => xy.iter().zip(g).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt(),
            ScoreMetric::Maze(geo) => geo.distance([xy[0] as f64, xy[1] as f64], [g[0] as f64, g[1] as f64]) as f32,
        }
    }
    /// Normalised score target for an agent at `xy` and a goal `g`: -distance / scale.
    pub fn score(&self, xy: &[f32], g: &[f32]) -> f32 {
        -self.distance(xy, g) / self.score_scale
    }
}

/// Start indices (into the dataset's flat arrays) of all windows, split by episode.
#[derive(Clone, Debug)]
pub struct Windows {
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    /// For each window start, the index where its episode ends (exclusive): hindsight goals.
    episode_end: Vec<(usize, usize)>,
}

impl Windows {
    pub fn cut(ds: &Dataset, cfg: &ModelConfig, stride: usize, val_fraction: f64, seed: u64, source: &str) -> Result<Self> {
        let need = cfg.window() + 1;
        let mut eps: Vec<std::ops::Range<usize>> = ds.episodes().into_iter().filter(|r| r.len() >= need).collect();
        if eps.is_empty() {
            bail!("{source}: no episode has the {need} steps one window needs (K*H + 1 with K = {}, H = {})", cfg.segments, cfg.segment_len);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        eps.shuffle(&mut rng);
        let n_val = if eps.len() > 1 { ((eps.len() as f64 * val_fraction).round() as usize).min(eps.len() - 1) } else { 0 };
        let (mut train, mut val, mut episode_end) = (vec![], vec![], vec![]);
        for (i, r) in eps.iter().enumerate() {
            let dst = if i < n_val { &mut val } else { &mut train };
            let mut s = r.start;
            while s + need <= r.end {
                dst.push(s);
                episode_end.push((s, r.end));
                s += stride;
            }
        }
        episode_end.sort_unstable();
        Ok(Windows { train, val, episode_end })
    }

    fn episode_end(&self, start: usize) -> usize {
        let i = self.episode_end.partition_point(|&(s, _)| s <= start) - 1;
        self.episode_end[i].1
    }

    /// Assemble the windows starting at `starts` into a normalised batch.
    pub fn batch(&self, ds: &Dataset, norm: &Normalizer, cfg: &ModelConfig, starts: &[usize]) -> Batch {
        let mut batch = Batch::zeros(cfg, starts.len());
        for (bi, &s) in starts.iter().enumerate() {
            self.fill_row(ds, norm, cfg, s, &mut batch, bi);
        }
        batch
    }

    /// The goal of the window starting at `s`: the one the data was collected for; without
    /// goals, the episode's final position (its first `g` entries).
    pub fn goal(&self, ds: &Dataset, s: usize, g: usize) -> Vec<f32> {
        match ds.goal(s) {
            Some(gv) => gv[..g].to_vec(),
            None => ds.observation(self.episode_end(s) - 1)[..g].to_vec(),
        }
    }

    /// Write the window starting at `s` into row `bi` of `batch`.
    pub fn fill_row(&self, ds: &Dataset, norm: &Normalizer, cfg: &ModelConfig, s: usize, batch: &mut Batch, bi: usize) {
        let (t, o, a) = (cfg.window(), cfg.obs_dim, cfg.act_dim);
        let goal = self.goal(ds, s, cfg.goal_dim);
        fill_window(norm, cfg, &ds.observations[s * o..(s + t + 1) * o], &ds.actions[s * a..(s + t) * a], &goal, batch, bi);
    }

    /// A random training batch.
    pub fn sample(&self, rng: &mut impl Rng, size: usize) -> Vec<usize> {
        (0..size).map(|_| self.train[rng.random_range(0..self.train.len())]).collect()
    }
}

/// Write one window (raw observations `[T+1][obs]`, actions `[T][act]`, raw goal) into row `bi`
/// of `batch`, normalised, with its score targets: offline windows and online replay chunks
/// become training rows through this one function.
pub fn fill_window(norm: &Normalizer, cfg: &ModelConfig, obs: &[f32], act: &[f32], goal: &[f32], batch: &mut Batch, bi: usize) {
    let (t, o, a, g, k, hh) = (cfg.window(), cfg.obs_dim, cfg.act_dim, cfg.goal_dim, cfg.segments, cfg.segment_len);
    assert!(obs.len() >= (t + 1) * o && act.len() >= t * a, "window shorter than K*H steps");
    for ti in 0..=t {
        let dst = (bi * (t + 1) + ti) * o;
        norm.obs(&obs[ti * o..(ti + 1) * o], &mut batch.obs[dst..dst + o]);
    }
    batch.act[bi * t * a..(bi + 1) * t * a].copy_from_slice(&act[..t * a]);
    norm.goal(&goal[..g], &mut batch.goal[bi * g..(bi + 1) * g]);
    for ki in 0..k {
        let xy = &obs[(ki + 1) * hh * o..(ki + 1) * hh * o + g];
        batch.score[bi * k + ki] = norm.score(xy, &goal[..g]);
    }
}
