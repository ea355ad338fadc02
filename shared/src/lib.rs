//! What every SALT process shares: dataset formats, the neural engine and the SALT model, the
//! messages that cross process boundaries and the services they travel on, and the run file.

pub mod bench_stats;
pub mod dataset;
pub mod geodesic;
pub mod ipc;
pub mod maze;
pub mod nn;
pub mod run;
pub mod salt;

pub use dataset::{Dataset, Layout};

/// A thread count from the command line or a config: 0 means all cores.
pub fn threads_or_all_cores(threads: usize) -> usize {
    if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
    }
}
