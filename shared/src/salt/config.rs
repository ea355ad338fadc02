//! Model and training configuration: presets (`paper`, `small`, `tiny`) and TOML files.

use crate::config_file;
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Network sizes. `obs_dim`/`act_dim` come from the dataset when a config leaves them out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    #[serde(default)]
    pub obs_dim: usize,
    #[serde(default)]
    pub act_dim: usize,
    #[serde(default = "two")]
    pub goal_dim: usize,
    /// GRU hidden size h and the width of every MLP layer (the policy's too, unless
    /// `policy_hidden` is set).
    pub hidden: usize,
    /// Width of the low-level policy's two hidden layers (absent: `hidden`). The policy is cheap
    /// next to the GRUs, so a small model can keep the paper's 256-wide policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_hidden: Option<usize>,
    /// Width of the goal-conditioned skill proposal q(z | S, g)'s two hidden layers, where the
    /// checkpoint has one (`salt probe fit-proposal`; absent: none). It is not part of the ELBO: EM
    /// neither trains nor needs it, and planning with `salt probe eval --method proposal` uses it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skill_proposal_hidden: Option<usize>,
    /// What the skill proposal reads besides the goal: the abstract state S (the default, what
    /// planning sees) or the observation (what the abstract state summarises).
    #[serde(default, skip_serializing_if = "ProposalInput::is_state")]
    pub skill_proposal_input: ProposalInput,
    /// |S|, abstract state size.
    pub state_dim: usize,
    /// |z|, skill size.
    pub skill_dim: usize,
    /// H, steps per skill segment.
    pub segment_len: usize,
    /// K, segments per training window (and the planning horizon).
    pub segments: usize,
    /// Layers of the state encoder's causal GRU and of the skill encoder's bidirectional GRU.
    pub gru_layers: usize,
    /// Floor added to every softplus standard deviation.
    pub min_std: f32,
    /// false: the raw-state variant (OPOSM-like baseline) with S_k = the normalised o_{kH}, no
    /// state encoder, and dynamics on observations; `state_dim` then equals `obs_dim`.
    #[serde(default = "yes")]
    pub state_abstraction: bool,
    /// Weight of the abstract-state KL terms in the training objective (1: the ELBO of eq. 3;
    /// < 1 lets S_k keep more of the observation). Reported ELBO terms are unweighted.
    #[serde(default = "one")]
    pub state_kl_weight: f32,
    /// What moves the skill encoder in the E-step (the state encoder always follows the ELBO).
    #[serde(default)]
    pub skill_e_step: SkillEStep,
}

/// The skill proposal's input besides the goal.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ProposalInput {
    #[default]
    State,
    Observation,
}

impl ProposalInput {
    fn is_state(&self) -> bool {
        *self == ProposalInput::State
    }
}

impl std::str::FromStr for ProposalInput {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "state" => Ok(ProposalInput::State),
            "observation" => Ok(ProposalInput::Observation),
            _ => Err(format!("'{s}': expected state or observation")),
        }
    }
}

/// The skill encoder's E-step target.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SkillEStep {
    /// Eq. (4): the action-conditioned posterior p*(z | S, tau) ~ p_omega(z | S) prod_t
    /// pi_theta(a_t | o_t, z): only the policy's likelihood and the skill KL reach the skill
    /// encoder, so skills explain behaviour and cannot carry what only the decoders want (such as
    /// the position, which then has to go into S).
    Policy,
    /// Every ELBO term that depends on z (the decoders, the score and the dynamics too). The
    /// default: the README's headline results were trained so, and on pointmaze eq. (4) got
    /// there faster but ended a 30,000-step run lower (README, Results).
    #[default]
    Elbo,
}

fn one() -> f32 {
    1.0
}

fn yes() -> bool {
    true
}

fn two() -> usize {
    2
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub batch_size: usize,
    /// E-step (encoders) and M-step (generative model) learning rates.
    pub lr_e: f32,
    pub lr_m: f32,
    pub epochs: usize,
    /// EM steps per epoch (0: one pass over the training windows).
    #[serde(default)]
    pub steps_per_epoch: usize,
    /// Offset between consecutive windows cut from an episode.
    pub window_stride: usize,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
    /// Global gradient-norm bound per parameter group (0: no clipping).
    pub grad_clip: f32,
    pub seed: u64,
    /// Threads that split each batch (0: all cores).
    #[serde(default)]
    pub threads: usize,
    /// Both learning rates decay along a cosine to this fraction of `lr_e` / `lr_m` by the last
    /// step of the last epoch (1: constant, as in the paper).
    #[serde(default = "one")]
    pub lr_final_scale: f32,
    /// Inputs of the matrix products: `f32`, or `bf16` with f32 sums on AMX tiles or
    /// AVX512-BF16 (about 1.7x faster EM steps where the CPU has tiles; see `nn::amx`).
    #[serde(default)]
    pub matmul: crate::nn::amx::MatmulPrecision,
    /// What the score targets measure: `euclidean` (the paper's straight distance to the goal) or
    /// `maze` (the shortest path through the dataset's maze). Unset: a resumed checkpoint keeps
    /// its own, a new model uses `euclidean`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_target: Option<ScoreTarget>,
}

/// The distance a score target is the negative of.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScoreTarget {
    Euclidean,
    Maze,
}

impl std::str::FromStr for ScoreTarget {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "euclidean" => Ok(ScoreTarget::Euclidean),
            "maze" => Ok(ScoreTarget::Maze),
            _ => bail!("unknown score target '{s}' (known: euclidean, maze)"),
        }
    }
}

impl TrainConfig {
    /// The learning-rate factor at `step` of `total` (cosine from 1 to `lr_final_scale`).
    pub fn lr_scale(&self, step: usize, total: usize) -> f32 {
        let f = self.lr_final_scale;
        let progress = (step as f64 / total.max(1) as f64).min(1.0);
        f + (1.0 - f) * (0.5 * (1.0 + (std::f64::consts::PI * progress).cos())) as f32
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaltConfig {
    pub model: ModelConfig,
    pub train: TrainConfig,
}

pub const PRESETS: [&str; 3] = ["paper", "small", "tiny"];

/// Widest layer a config may ask for.
pub const MAX_WIDTH: usize = 8192;

impl SaltConfig {
    /// `paper`: the appendix's hyper-parameters. `small`: CPU-friendly runs. `tiny`: tests.
    pub fn preset(name: &str) -> Result<Self> {
        let (hidden, state_dim, skill_dim, gru_layers, batch_size, lr, epochs) = match name {
            "paper" => (256, 32, 256, 4, 100, 5e-5, 50),
            "small" => (64, 16, 32, 2, 64, 1e-3, 20),
            "tiny" => (16, 4, 6, 1, 8, 3e-3, 3),
            _ => bail!("unknown preset '{name}' (known: {})", PRESETS.join(", ")),
        };
        Ok(SaltConfig {
            model: ModelConfig {
                obs_dim: 0,
                act_dim: 0,
                goal_dim: 2,
                hidden,
                state_dim,
                skill_dim,
                segment_len: 10,
                segments: 4,
                gru_layers,
                min_std: 1e-3,
                state_abstraction: true,
                state_kl_weight: 1.0,
                policy_hidden: None,
                skill_proposal_hidden: None,
                skill_proposal_input: ProposalInput::State,
                skill_e_step: SkillEStep::Elbo,
            },
            train: TrainConfig {
                batch_size,
                lr_e: lr,
                lr_m: lr,
                epochs,
                steps_per_epoch: 0,
                window_stride: 10,
                val_fraction: 0.1,
                grad_clip: 100.0,
                seed: 0,
                threads: 0,
                lr_final_scale: 1.0,
                matmul: Default::default(),
                score_target: None,
            },
        })
    }

    /// A TOML file; `preset = "..."` at the top level starts from a preset, then every table
    /// entry overrides it. Unknown keys and missing keys are errors naming the file.
    pub fn from_toml_file(path: &Path) -> Result<Self> {
        config_file::from_toml_file(path)
    }

    /// A preset name or a `.toml` path.
    pub fn resolve(name_or_path: &str) -> Result<Self> {
        config_file::resolve(name_or_path)
    }

    pub fn validate(&self) -> Result<()> {
        let m = &self.model;
        for (name, v) in [
            ("hidden", m.hidden),
            ("state_dim", m.state_dim),
            ("skill_dim", m.skill_dim),
            ("segment_len", m.segment_len),
            ("segments", m.segments),
            ("gru_layers", m.gru_layers),
            ("batch_size", self.train.batch_size),
            ("window_stride", self.train.window_stride),
        ] {
            if v == 0 {
                bail!("'{name}' must be positive");
            }
        }
        if m.policy_hidden == Some(0) || m.skill_proposal_hidden == Some(0) {
            bail!("'policy_hidden' and 'skill_proposal_hidden' must be positive");
        }
        // Upper bounds: a corrupt or mistyped size must be refused before anything is allocated.
        for (name, v, max) in [
            ("obs_dim", m.obs_dim, 1 << 16),
            ("act_dim", m.act_dim, 1 << 16),
            ("goal_dim", m.goal_dim, 1 << 16),
            ("hidden", m.hidden, MAX_WIDTH),
            ("state_dim", m.state_dim, 1 << 16),
            ("skill_dim", m.skill_dim, MAX_WIDTH),
            ("policy_hidden", m.policy_hidden.unwrap_or(1), MAX_WIDTH),
            ("skill_proposal_hidden", m.skill_proposal_hidden.unwrap_or(1), MAX_WIDTH),
            ("segment_len", m.segment_len, 10_000),
            ("segments", m.segments, 10_000),
            ("gru_layers", m.gru_layers, 64),
            ("batch_size", self.train.batch_size, 1 << 16),
        ] {
            if v > max {
                bail!("'{name}' = {v} is larger than {max}");
            }
        }
        if !(m.min_std.is_finite() && m.min_std > 0.0) {
            bail!("'min_std' must be positive");
        }
        if !(m.state_kl_weight.is_finite() && m.state_kl_weight >= 0.0) {
            bail!("'state_kl_weight' must be >= 0");
        }
        if !(0.0..1.0).contains(&self.train.val_fraction) {
            bail!("'val_fraction' must be in [0, 1)");
        }
        if !(self.train.lr_final_scale > 0.0 && self.train.lr_final_scale <= 1.0) {
            bail!("'lr_final_scale' must be in (0, 1]");
        }
        Ok(())
    }

    /// Fill in (or check) the data dimensions against a dataset's.
    pub fn bind_data_dims(&mut self, obs_dim: usize, act_dim: usize, source: &str) -> Result<()> {
        if !self.model.state_abstraction {
            self.model.state_dim = obs_dim;
        }
        for (name, have, want) in [("obs_dim", &mut self.model.obs_dim, obs_dim), ("act_dim", &mut self.model.act_dim, act_dim)] {
            if *have == 0 {
                *have = want;
            } else if *have != want {
                bail!("{source}: the dataset has {name} = {want} but the config says {name} = {have}");
            }
        }
        Ok(())
    }
}

impl ModelConfig {
    /// Width of the low-level policy's hidden layers.
    pub fn policy_width(&self) -> usize {
        self.policy_hidden.unwrap_or(self.hidden)
    }

    /// Floats of the skill proposal's input besides the goal.
    pub fn proposal_input_dim(&self) -> usize {
        self.input_dim(self.skill_proposal_input)
    }

    /// Width of what a skill proposal, or the skill library's key, reads.
    pub fn input_dim(&self, input: ProposalInput) -> usize {
        match input {
            ProposalInput::State => self.state_dim,
            ProposalInput::Observation => self.obs_dim,
        }
    }

    /// Steps per training window, T = K * H (the window holds T + 1 observations).
    pub fn window(&self) -> usize {
        self.segments * self.segment_len
    }

    /// Floats of one trajectory chunk: `window + 1` observations and `window` actions.
    pub fn chunk_floats(&self) -> usize {
        let t = self.window();
        (t + 1) * self.obs_dim + t * self.act_dim
    }
}

impl config_file::PresetConfig for SaltConfig {
    const WHAT: &'static str = "SALT config";
    fn preset(name: &str) -> Result<Self> {
        SaltConfig::preset(name)
    }
    fn validate(&self) -> Result<()> {
        SaltConfig::validate(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_runs_from_one_to_the_final_scale() {
        let mut tc = SaltConfig::preset("small").unwrap().train;
        assert_eq!(tc.lr_scale(500, 1000), 1.0, "constant by default (the paper)");
        tc.lr_final_scale = 0.01;
        let s: Vec<f32> = (0..=10).map(|i| tc.lr_scale(i * 100, 1000)).collect();
        assert!((s[0] - 1.0).abs() < 1e-6 && (s[10] - 0.01).abs() < 1e-6 && (s[5] - 0.505).abs() < 1e-4, "{s:?}");
        assert!(s.windows(2).all(|w| w[1] < w[0]), "decreasing: {s:?}");
        assert_eq!(tc.lr_scale(5000, 1000), tc.lr_scale(1000, 1000), "held at the end");
        let mut c = SaltConfig::preset("small").unwrap();
        c.train.lr_final_scale = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("lr_final_scale"));
    }

    #[test]
    fn policy_width_comes_from_toml_and_defaults_to_hidden() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "preset = \"small\"\n[model]\npolicy_hidden = 96\n").unwrap();
        let c = SaltConfig::from_toml_file(&path).unwrap();
        assert_eq!((c.model.policy_width(), c.model.hidden), (96, 64));
        assert_eq!(SaltConfig::preset("small").unwrap().model.policy_width(), 64);
        let mut m = c.model.clone();
        (m.obs_dim, m.act_dim) = (4, 2);
        let model = crate::salt::SaltModel::new(&m);
        let first = model.layout.entries.iter().find(|e| e.name.starts_with("policy.") && e.name.ends_with("weight")).unwrap();
        assert_eq!(first.shape[0], 96, "{}: {:?}", first.name, first.shape);
        std::fs::write(&path, "preset = \"small\"\n[model]\npolicy_hidden = 0\n").unwrap();
        let err = format!("{:#}", SaltConfig::from_toml_file(&path).unwrap_err());
        assert!(err.contains("c.toml") && err.contains("policy_hidden"), "{err}");
    }
}
