//! OPOSM (Freed et al.), the raw-state skill-planning reference of the paper's table, as its
//! authors' code trains it: one 40-step skill per window, an abstract dynamics from s_0 and z to
//! the window's last state, alternating E- and M-steps. Planning with it is in
//! `salt_planner::oposm`; what differs from their code, and why, is in docs/oposm.md.

pub mod checkpoint;
pub mod config;
pub mod model;
pub mod trainer;
pub mod windows;

#[cfg(test)]
mod gradcheck;

pub use checkpoint::{OposmCheckpoint, OposmTrainState};
pub use config::OposmConfig;
pub use model::{OposmModel, OposmPass, OposmTerms, OposmWorkspace};
pub use trainer::{OposmStepStats, OposmTrainer};
pub use windows::{EpochOrder, OposmBatch, OposmWindows};
