//! The SALT learner: offline EM training of the world model from a dataset.

pub mod bc;
pub mod bench;
pub mod fit;
pub mod online;
pub mod oposm_train;
pub mod policy_fit;
pub mod proposal_fit;
pub mod replay;
pub mod score_fit;
pub mod train;

pub use train::{train, EpochMetrics, TrainOptions, TrainSummary};
