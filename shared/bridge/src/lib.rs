//! A run's iceoryx2 services carried between hosts over Zenoh: the bridge role (`bridge`), its
//! run-file section and authenticated Zenoh configuration (`config`), and the bytes its messages
//! travel as (`wire`).

pub mod bridge;
pub mod config;
pub mod wire;

pub use bridge::{BridgeCounters, BridgeOptions, Dims, Side};
pub use config::BridgeSection;
