//! A run's iceoryx2 services carried between hosts over Zenoh: the bridge itself (`bridge`), the
//! bridge role of a run (`process`), joining a run from another host (`attach`), the run file's
//! section and authenticated Zenoh configuration (`config`), what they all speak in (`link`),
//! refused peers logged (`refusals`),
//! the weights' crossing on a thread of its own (`weights`), and the bytes its messages travel as
//! (`wire`).

pub mod attach;
pub mod bridge;
pub mod config;
pub mod link;
pub mod process;
pub mod refusals;
mod weights;
pub mod wire;

pub use config::BridgeSection;
pub use link::{BridgeOptions, Dims, Side};
pub use salt_shared::ipc::BridgeCounters;
