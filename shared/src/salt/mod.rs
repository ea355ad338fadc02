//! The SALT model: configuration, networks, ELBO, EM training step, checkpoints.

pub mod config;
pub mod model;

#[cfg(test)]
mod gradcheck;

pub use config::{ModelConfig, SaltConfig, TrainConfig};
pub use model::{Batch, ElboTerms, Pass, SaltModel, Workspace};
