//! Helpers of the training tests: generated datasets and the tiny configuration.

use salt_shared::salt::SaltConfig;
use salt_sim::collect::{generate, DatasetKind, GenerateOptions};
use salt_sim::{EnvConfig, EnvModel};
use std::path::{Path, PathBuf};

pub fn dataset(env: &str, episodes: usize, steps: usize, dir: &Path) -> PathBuf {
    let mut cfg = EnvConfig::preset(env).unwrap();
    cfg.max_episode_steps = steps;
    let model = EnvModel::new(cfg).unwrap();
    let opts = GenerateOptions {
        kind: DatasetKind::Diverse,
        episodes,
        workers: 2,
        seed: 1,
        action_noise: 0.1,
        behaviour: salt_sim::controller::Behaviour::Scripted,
    };
    let (ds, _) = generate(&model, &opts, |_| {}).unwrap();
    let path = dir.join(format!("{env}.hdf5"));
    ds.write_d4rl(&path).unwrap();
    path
}

pub fn tiny(epochs: usize, steps: usize) -> SaltConfig {
    let mut c = SaltConfig::preset("tiny").unwrap();
    c.train.epochs = epochs;
    c.train.steps_per_epoch = steps;
    c.train.batch_size = 16;
    c.train.threads = 2;
    c
}
