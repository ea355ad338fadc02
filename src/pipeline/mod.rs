//! The online pipeline's supervision (above the roles it launches: sim, learner, planner and the
//! bridge), apart from the command line: the supervisor of a run (it
//! checks the run file before anything starts, launches the learner, the planner and the sim
//! workers as child processes, restarts them within a budget, notices stalls, serves attach
//! requests, and stops them in order), the run's progress log, the clients of a running run
//! (attach, stats), and the benchmarks of the whole pipeline (`salt bench pipeline`, and with
//! `--remote` local workers against bridged ones).

pub mod bench;
pub mod bench_remote;
pub mod client;
pub mod progress;
pub mod supervisor;

pub use progress::ProgressLog;
pub use supervisor::{Event, Finished, Supervisor, Until, SECTIONS};
