//! Scripted behaviour policies, the way D4RL generated its data: a maze planner gives waypoints and a
//! low-level controller (PD for the point mass, a gait for the ant) follows them.

pub mod ant;
pub mod dagger;
pub mod neural;
pub mod point;
pub mod tune;
pub mod waypoints;

use crate::env::{EnvModel, MazeEnv, Robot};
use anyhow::Result;
use neural::{NeuralController, NeuralPolicy};
use std::path::Path;
use std::sync::Arc;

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

/// Which behaviour policy drives the robot: the scripted one, or a trained neural policy.
#[derive(Clone, Debug)]
pub enum Behaviour {
    Scripted,
    Neural(Arc<NeuralPolicy>),
}

/// Which kind of behaviour policy a command asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BehaviourKind {
    Scripted,
    Neural,
}

impl std::str::FromStr for BehaviourKind {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "scripted" => Ok(BehaviourKind::Scripted),
            "neural" => Ok(BehaviourKind::Neural),
            _ => anyhow::bail!("unknown behaviour '{s}' (known: scripted, neural)"),
        }
    }
}

/// The ant's behaviour when none is named: the one whose data measured better on the
/// learnability gates (docs/behaviour-policy.md).
pub const DEFAULT_ANT_BEHAVIOUR: BehaviourKind = BehaviourKind::Neural;

impl Behaviour {
    /// The behaviour a command asked for: `policy` is a neural policy file (the built-in one if
    /// neural is asked for without a file); with neither, the default for the robot.
    pub fn choose(kind: Option<BehaviourKind>, policy: Option<&Path>, model: &EnvModel) -> Result<Self> {
        let default = match model.config.robot {
            Robot::Ant => DEFAULT_ANT_BEHAVIOUR,
            Robot::Point => BehaviourKind::Scripted,
        };
        let kind = kind.unwrap_or(if policy.is_some() { BehaviourKind::Neural } else { default });
        let policy = match (kind, policy) {
            (BehaviourKind::Scripted, Some(p)) => {
                anyhow::bail!("--policy {} is a neural policy, but --behaviour scripted was asked for", p.display())
            }
            (BehaviourKind::Scripted, None) => return Ok(Behaviour::Scripted),
            (BehaviourKind::Neural, Some(path)) => {
                let p = NeuralPolicy::load(path)?;
                p.check_env(model, &path.display().to_string())?;
                p
            }
            (BehaviourKind::Neural, None) => {
                let p = NeuralPolicy::shipped()?;
                p.check_env(model, "the built-in behaviour policy")?;
                p
            }
        };
        Ok(Behaviour::Neural(Arc::new(policy)))
    }

    /// A controller for one environment.
    pub fn controller(&self, env: &MazeEnv) -> Result<Box<dyn Controller>> {
        match self {
            Behaviour::Scripted => scripted_for(env),
            Behaviour::Neural(p) => Ok(Box::new(NeuralController::new(p.clone(), env))),
        }
    }

    /// The behaviour that made a dataset, where its metadata names one this build has: the
    /// scripted controller, or the built-in neural policy (matched by the weights' hash).
    pub fn of_dataset(ds: &salt_shared::Dataset, model: &EnvModel) -> Option<Self> {
        let scripted = Behaviour::Scripted.describe(model.config.robot);
        match (ds.metadata("behaviour"), ds.metadata("behaviour_sha256")) {
            (_, Some(hash)) => {
                NeuralPolicy::shipped().ok().filter(|p| p.sha256 == hash && p.check_env(model, "").is_ok()).map(|p| Behaviour::Neural(Arc::new(p)))
            }
            (Some(b), None) if b == scripted => Some(Behaviour::Scripted),
            // Files from before the behaviour was recorded were made by the scripted controller.
            (None, None) if ds.metadata("generator").is_some_and(|g| g.contains("scripted waypoint controller")) => Some(Behaviour::Scripted),
            _ => None,
        }
    }

    /// What ran, for logs, `--json` output and dataset metadata.
    pub fn describe(&self, robot: Robot) -> String {
        match (self, robot) {
            (Behaviour::Scripted, Robot::Ant) => "scripted ant gait".into(),
            (Behaviour::Scripted, Robot::Point) => "scripted point-mass PD".into(),
            (Behaviour::Neural(p), _) => p.describe(),
        }
    }

    /// SHA-256 of the neural policy's file, if one runs.
    pub fn sha256(&self) -> Option<&str> {
        match self {
            Behaviour::Scripted => None,
            Behaviour::Neural(p) => Some(&p.sha256),
        }
    }
}

/// Result of running a behaviour policy from the configured start to the configured goal.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrialResult {
    pub seed: u64,
    pub success: bool,
    /// Env steps until the goal was first reached (None: not within the episode).
    pub steps_to_goal: Option<usize>,
    pub final_distance: f64,
}

/// Run `trials` seeded episodes of `behaviour` (seeds `seed0..seed0+trials`) in parallel, each
/// stopping at first success or the episode limit.
pub fn evaluate(model: &Arc<EnvModel>, behaviour: &Behaviour, trials: usize, seed0: u64) -> Result<Vec<TrialResult>> {
    use rayon::prelude::*;
    (0..trials as u64)
        .into_par_iter()
        .map(|k| {
            let mut env = MazeEnv::new(model.clone());
            let seed = seed0 + k;
            env.reset(seed);
            let mut ctl = behaviour.controller(&env)?;
            let mut action = vec![0.0f32; env.act_dim()];
            let mut steps_to_goal = None;
            loop {
                ctl.act(&env, &mut action);
                let out = match env.step(&action) {
                    Ok(o) => o,
                    // A diverged simulation is a failed trial, not a failed evaluation.
                    Err(_) => break,
                };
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
