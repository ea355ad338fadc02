//! A run's iceoryx2 services carried between hosts over Zenoh: the bridge role (`bridge`) and
//! the bytes its messages travel as (`wire`).

pub mod bridge;
pub mod wire;

pub use bridge::{BridgeCounters, BridgeOptions, Dims, Side};
