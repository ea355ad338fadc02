//! The SALT model: configuration, networks, ELBO, EM training step, data windows, checkpoints.

pub mod acting;
pub mod bc;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod diagnose;
pub mod em;
pub mod filter;
pub mod model;

#[cfg(test)]
mod gradcheck;

pub use acting::{DecisionInputs, MpcActor, PolicyActor, SkillSource, Stepped};
pub use checkpoint::Checkpoint;
pub use config::{ModelConfig, ProposalInput, SaltConfig, ScoreTarget, SkillEStep, TrainConfig};
pub use data::{Normalizer, ScoreMetric, Windows};
pub use em::{EmStats, Trainer};
pub use filter::StateFilter;
pub use model::{Batch, ElboTerms, Pass, SaltModel, Workspace};
