//! Inter-process communication of the online pipeline over iceoryx2 shared memory: the message
//! types (defined once, here) and the services of a run.

pub mod messages;
pub mod services;

pub use messages::*;
pub use services::{RunServices, Svc};

/// Microseconds since the Unix epoch (for latencies measured across processes).
pub fn unix_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64)
}
