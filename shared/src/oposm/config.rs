//! OPOSM's hyper-parameters as its authors trained AntMaze (`train_skills_EM.py` of
//! `b-freed/skill_learning`): one 40-step skill a window, 256-wide networks, a 256-dimensional
//! skill, batches of 100 at a learning rate of 5e-5 for both steps.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OposmModelConfig {
    /// Taken from the dataset where a config leaves it at 0.
    #[serde(default)]
    pub obs_dim: usize,
    #[serde(default)]
    pub act_dim: usize,
    /// Width of every layer (their `h_dim`).
    pub hidden: usize,
    /// |z| (their `z_dim`).
    pub skill_dim: usize,
    /// Steps a skill spans in training (their `H`): the window holds this many states and
    /// actions, and the abstract dynamics predicts the last state from the first.
    pub horizon: usize,
    /// Layers of the encoder's bidirectional GRU.
    pub gru_layers: usize,
    /// Floor under every softplus standard deviation (theirs has none; see docs/oposm.md).
    pub min_std: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OposmTrainConfig {
    pub batch_size: usize,
    /// Adam's step size, the same for the E-step (encoder) and the M-step (everything else).
    pub lr: f32,
    /// Weight of the s_T term in the M-step (their `alpha`).
    pub alpha: f32,
    /// Weight of the skill prior and posterior terms (their `beta`).
    pub beta: f32,
    /// Pairs of steps (one E-step and one M-step, each on the same batch) in the whole run.
    pub steps: u64,
    /// Held-out fraction: the last episodes of the file, as theirs holds out its last 20%.
    pub val_fraction: f64,
    /// Held-out windows scored at each validation (a fixed, evenly spread subset).
    pub val_windows: usize,
    /// Steps between validations; the checkpoint with the best held-out s_T loss is kept.
    pub val_every: u64,
    pub seed: u64,
    /// Threads that split each batch (0: all cores).
    #[serde(default)]
    pub threads: usize,
    #[serde(default)]
    pub matmul: crate::nn::amx::MatmulPrecision,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OposmConfig {
    pub model: OposmModelConfig,
    pub train: OposmTrainConfig,
}

pub const PRESETS: [&str; 2] = ["oposm", "oposm-tiny"];

impl OposmConfig {
    /// `oposm`: the authors' AntMaze settings. `oposm-tiny`: tests.
    pub fn preset(name: &str) -> Result<Self> {
        let (hidden, skill_dim, horizon, gru_layers, batch_size, lr, steps, val_every, val_windows) = match name {
            "oposm" => (256, 256, 40, 4, 100, 5e-5, 43_200, 1_000, 2_000),
            "oposm-tiny" => (16, 6, 8, 1, 8, 3e-3, 40, 20, 32),
            _ => bail!("unknown OPOSM preset '{name}' (known: {})", PRESETS.join(", ")),
        };
        Ok(OposmConfig {
            model: OposmModelConfig { obs_dim: 0, act_dim: 0, hidden, skill_dim, horizon, gru_layers, min_std: 1e-4 },
            train: OposmTrainConfig {
                batch_size,
                lr,
                alpha: 1.0,
                beta: 1.0,
                steps,
                val_fraction: 0.2,
                val_windows,
                val_every,
                seed: 0,
                threads: 0,
                matmul: Default::default(),
            },
        })
    }

    pub fn validate(&self) -> Result<()> {
        let (m, t) = (&self.model, &self.train);
        for (name, v, max) in [
            ("hidden", m.hidden, crate::salt::config::MAX_WIDTH),
            ("skill_dim", m.skill_dim, crate::salt::config::MAX_WIDTH),
            ("horizon", m.horizon, 10_000),
            ("gru_layers", m.gru_layers, 64),
            ("batch_size", t.batch_size, 1 << 14),
            ("val_windows", t.val_windows, 1 << 20),
            ("obs_dim", m.obs_dim.max(1), 1 << 16),
            ("act_dim", m.act_dim.max(1), 1 << 16),
        ] {
            if v == 0 || v > max {
                bail!("'{name}' = {v} must be in 1..={max}");
            }
        }
        if m.horizon < 2 {
            bail!("'horizon' = {} must be at least 2 (a skill runs from s_0 to s_T)", m.horizon);
        }
        if t.steps == 0 || t.val_every == 0 {
            bail!("'steps' and 'val_every' must be positive");
        }
        if !(m.min_std.is_finite() && m.min_std > 0.0) {
            bail!("'min_std' must be positive");
        }
        for (name, v) in [("lr", t.lr), ("alpha", t.alpha), ("beta", t.beta)] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("'{name}' = {v} must be finite and non-negative");
            }
        }
        if !(t.lr > 0.0 && t.lr < 1.0) {
            bail!("'lr' = {} must be in (0, 1)", t.lr);
        }
        if !(t.val_fraction > 0.0 && t.val_fraction < 1.0) {
            bail!("'val_fraction' = {} must be in (0, 1)", t.val_fraction);
        }
        Ok(())
    }

    /// Fill in (or check) the data dimensions against a dataset's.
    pub fn bind_data_dims(&mut self, obs_dim: usize, act_dim: usize, source: &str) -> Result<()> {
        for (name, have, want) in [("obs_dim", &mut self.model.obs_dim, obs_dim), ("act_dim", &mut self.model.act_dim, act_dim)] {
            if *have == 0 {
                *have = want;
            } else if *have != want {
                bail!("{source}: the dataset has {name} = {want} but the OPOSM config says {name} = {have}");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_bad_values_are_named() {
        for p in PRESETS {
            OposmConfig::preset(p).unwrap().validate().unwrap();
        }
        assert!(OposmConfig::preset("paper").unwrap_err().to_string().contains("oposm"));
        let mut c = OposmConfig::preset("oposm").unwrap();
        c.train.lr = f32::NAN;
        assert!(c.validate().unwrap_err().to_string().contains("'lr'"));
        let mut c = OposmConfig::preset("oposm").unwrap();
        c.model.horizon = 1;
        assert!(c.validate().unwrap_err().to_string().contains("horizon"));
        let mut c = OposmConfig::preset("oposm").unwrap();
        c.bind_data_dims(29, 8, "d.hdf5").unwrap();
        assert!(c.bind_data_dims(30, 8, "d.hdf5").unwrap_err().to_string().contains("obs_dim = 30"));
    }
}
