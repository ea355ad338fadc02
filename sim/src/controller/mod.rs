//! Scripted behaviour policies, the way D4RL generated its data: a maze planner gives waypoints and a
//! low-level controller (PD for the point mass, a gait for the ant) follows them.

pub mod ant;
pub mod point;
pub mod tune;
pub mod waypoints;

use crate::env::{MazeEnv, Robot};
use anyhow::Result;

/// A closed-loop policy over a running environment.
pub trait Controller: Send {
    /// Write the next action (in [-1, 1]^act_dim) for the environment's current state and goal.
    fn act(&mut self, env: &MazeEnv, action: &mut [f32]);
}

/// The scripted controller for an environment's robot, with the parameters shipped in the repo.
pub fn scripted_for(env: &MazeEnv) -> Result<Box<dyn Controller>> {
    Ok(match env.config().robot {
        Robot::Ant => Box::new(ant::AntController::new(ant::AntGait::shipped()?, env.maze().clone())),
        Robot::Point => Box::new(point::PointController::new(point::PointGains::default(), env.maze().clone())),
    })
}

/// Result of running the scripted controller from the configured start to the configured goal.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrialResult {
    pub seed: u64,
    pub success: bool,
    /// Env steps until the goal was first reached (None: not within the episode).
    pub steps_to_goal: Option<usize>,
    pub final_distance: f64,
}

/// Run `trials` seeded episodes of the scripted controller (seeds `seed0..seed0+trials`) in
/// parallel, each stopping at first success or the episode limit.
pub fn evaluate_scripted(model: &std::sync::Arc<crate::env::EnvModel>, trials: usize, seed0: u64) -> Result<Vec<TrialResult>> {
    use rayon::prelude::*;
    (0..trials as u64)
        .into_par_iter()
        .map(|k| {
            let mut env = MazeEnv::new(model.clone());
            let seed = seed0 + k;
            env.reset(seed);
            let mut ctl = scripted_for(&env)?;
            let mut action = vec![0.0f32; env.act_dim()];
            let mut steps_to_goal = None;
            loop {
                ctl.act(&env, &mut action);
                let out = env.step(&action)?;
                if out.success {
                    steps_to_goal = Some(env.steps());
                    break;
                }
                if out.truncated {
                    break;
                }
            }
            Ok(TrialResult { seed, success: steps_to_goal.is_some(), steps_to_goal, final_distance: env.distance_to_goal() })
        })
        .collect()
}
