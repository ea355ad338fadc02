//! Training of the behaviour-cloning baseline: maximise log pi(a_t | o_t, g_t) over random
//! transitions of the dataset with Adam, using the same normalisation as SALT.

use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use salt_shared::nn::adam::Adam;
use salt_shared::nn::dist::gaussian_log_lik;
use salt_shared::nn::mlp::GaussianMlpCache;
use salt_shared::salt::bc::{BcCheckpoint, BcConfig, BcModel};
use salt_shared::salt::Normalizer;
use salt_shared::Dataset;
use std::path::Path;

/// Which goal a transition is trained towards.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BcGoals {
    /// The goal the behaviour policy was steering for (`infos/goal`; the episode's last
    /// position where the file has none).
    #[default]
    Commanded,
    /// Hindsight relabelling (GCSL, RvS-G): the position of a uniformly drawn later state of the
    /// same episode, a goal the recorded actions did reach.
    Hindsight,
}

impl std::str::FromStr for BcGoals {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "commanded" => Ok(BcGoals::Commanded),
            "hindsight" => Ok(BcGoals::Hindsight),
            _ => bail!("unknown goal source '{s}' (known: commanded, hindsight)"),
        }
    }
}

#[derive(Clone, Debug)]
pub struct BcOptions {
    pub hidden: usize,
    pub steps: usize,
    pub batch: usize,
    pub lr: f32,
    pub seed: u64,
    pub goals: BcGoals,
}

impl BcOptions {
    fn validate(&self) -> Result<()> {
        if !(1..=8192).contains(&self.hidden) {
            bail!("--hidden must be 1 to 8192, got {}", self.hidden);
        }
        if !(1..=65536).contains(&self.batch) {
            bail!("--batch must be 1 to 65536, got {}", self.batch);
        }
        if self.steps == 0 {
            bail!("--steps must be at least 1");
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr < 1.0) {
            bail!("--lr must be in (0, 1), got {}", self.lr);
        }
        Ok(())
    }
}

/// Returns the checkpoint and the mean action log-likelihood of the first and last 10% of steps.
pub fn train_bc(dataset: &Path, opts: &BcOptions) -> Result<(BcCheckpoint, f64, f64)> {
    opts.validate()?;
    let (ds, _) = Dataset::read(dataset)?;
    if ds.is_empty() {
        bail!("{}: the dataset holds no transitions", dataset.display());
    }
    if ds.obs_dim < 2 {
        bail!("{}: observations need at least x, y", dataset.display());
    }
    let cfg = BcConfig { obs_dim: ds.obs_dim, act_dim: ds.act_dim, goal_dim: 2, hidden: opts.hidden, min_std: 1e-3 };
    let model = BcModel::new(&cfg);
    let norm = Normalizer::fit(&ds, 2);
    let mut params = model.layout.init(opts.seed);
    let mut adam = Adam::new(params.len(), 1);
    let mut grads = vec![0.0f32; params.len()];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    let episodes = ds.episodes();
    let end_of: Vec<usize> = {
        let mut v = vec![0; ds.len()];
        for r in &episodes {
            v[r.clone()].iter_mut().for_each(|e| *e = r.end);
        }
        v
    };
    let (o, a, b) = (cfg.obs_dim, cfg.act_dim, opts.batch);
    let mut input = vec![0.0f32; b * (o + 2)];
    let mut target = vec![0.0f32; b * a];
    let mut cache = GaussianMlpCache::default();
    let (mut dm, mut ds_) = (vec![0.0f32; b * a], vec![0.0f32; b * a]);
    let (mut first, mut last) = (0.0, 0.0);
    let tenth = (opts.steps / 10).max(1);
    for step in 0..opts.steps {
        for r in 0..b {
            let i = rng.random_range(0..ds.len());
            norm.obs(ds.observation(i), &mut input[r * (o + 2)..r * (o + 2) + o]);
            let g = match (opts.goals, ds.goal(i)) {
                (BcGoals::Commanded, Some(g)) => g,
                (BcGoals::Hindsight, _) => {
                    let j = rng.random_range(i..end_of[i]);
                    let f = ds.observation(j);
                    [f[0], f[1]]
                }
                (BcGoals::Commanded, None) => {
                    let f = ds.observation(end_of[i] - 1);
                    [f[0], f[1]]
                }
            };
            norm.goal(&g, &mut input[r * (o + 2) + o..(r + 1) * (o + 2)]);
            target[r * a..(r + 1) * a].copy_from_slice(ds.action(i));
        }
        model.net.forward(&params, &input, b, &mut cache);
        dm.fill(0.0);
        ds_.fill(0.0);
        let ll = gaussian_log_lik(&target, &cache.head.mean, &cache.head.std, -1.0 / b as f32, &mut dm, &mut ds_) / b as f64;
        if !ll.is_finite() {
            bail!("behaviour cloning diverged at step {step}; lower --lr");
        }
        grads.fill(0.0);
        model.net.backward(&params, &mut grads, &mut cache, &dm, &mut ds_, None);
        adam.step(0, 0..params.len(), &mut params, &grads, opts.lr);
        if step < tenth {
            first += ll / tenth as f64;
        }
        if step >= opts.steps - tenth {
            last += ll / tenth as f64;
        }
    }
    Ok((BcCheckpoint { cfg, norm, params }, first, last))
}
