//! Simulation side of SALT: maze environments on MuJoCo, scripted behaviour policies and the
//! generation of offline datasets in D4RL's layout.

pub mod env;
pub mod episode_log;
pub use salt_shared::maze;
pub mod mjcf;
pub mod outbox;
pub mod worker;

pub use env::{EnvConfig, EnvModel, MazeEnv, Robot, StepOutcome};
pub use maze::{Cell, Maze};
pub mod bench;
pub mod collect;
pub mod controller;
