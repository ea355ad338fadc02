//! What every SALT process shares: dataset formats and (in later modules) the neural engine and the
//! messages that cross process boundaries.

pub mod dataset;
pub mod ipc;
pub mod nn;
pub mod run;
pub mod salt;

pub use dataset::{Dataset, Layout};
