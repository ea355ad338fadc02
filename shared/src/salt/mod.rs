//! The SALT model: configuration, networks, ELBO, EM training step, data windows, checkpoints.

pub mod bc;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod em;
pub mod model;

#[cfg(test)]
mod gradcheck;

pub use checkpoint::Checkpoint;
pub use config::{ModelConfig, SaltConfig, TrainConfig};
pub use data::{Normalizer, Windows};
pub use em::{EmStats, Trainer};
pub use model::{Batch, ElboTerms, Pass, SaltModel, Workspace};
