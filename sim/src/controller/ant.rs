//! The scripted ant: a trotting gait whose stride direction is set in the body frame, feeding joint
//! PD control, steered along maze waypoints.
//!
//! The gait has no clock: its phase is read from the ankles' angles and velocities and advanced by
//! `phase_lead`, so the legs drive themselves round a limit cycle. The action is then a function of
//! the observation and the goal alone, as it is for the RL policies behind D4RL's data, and a
//! policy conditioned on the observation can imitate it. (A clock-driven gait's action depends on
//! the time step, which the observation shows only approximately; with these high PD gains a small
//! phase error changes the action a lot, and policies trained on such data drifted.)
//!
//! The ant is four-fold symmetric, so it need not turn to change course: each hip sweeps its leg
//! along the leg's tangent, and projecting the desired body-frame direction onto that tangent gives
//! each leg's signed stride amplitude. Diagonal legs trot in phase; the ankle lifts the leg during
//! the swing half of its cycle. A common-mode hip amplitude holds the heading at yaw 0 (where
//! every episode starts, up to the reset noise).

use super::waypoints::WaypointFollower;
use super::Controller;
use crate::env::MazeEnv;
use crate::maze::Maze;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Gait and PD parameters. The shipped values (`params/ant_gait.toml`) came from `salt controller tune-ant`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AntGait {
    /// Nominal stride frequency in cycles per environment step (scales the ankle velocities when
    /// the phase is read from them).
    pub cycles_per_step: f64,
    /// How far (rad) the commanded phase runs ahead of the phase the ankles are at.
    pub phase_lead: f64,
    /// Hip sweep amplitude (rad) for a leg whose tangent is aligned with the direction of travel.
    pub hip_amp: f64,
    /// Mean ankle bend magnitude (rad, inside the [30, 70] deg range).
    pub ankle_mean: f64,
    /// Ankle lift amplitude (rad).
    pub ankle_amp: f64,
    /// Phase of the ankle lift relative to the hip sweep (rad).
    pub ankle_phase: f64,
    /// PD gains on the joint targets (torque units of the actuators' ctrlrange).
    pub kp: f64,
    pub kd: f64,
    /// Common-mode hip amplitude per radian of heading error (holds yaw 0).
    pub yaw_gain: f64,
    /// Clearance kept between the waypoint line and the walls (m).
    pub clearance: f64,
}

const SHIPPED: &str = include_str!("../../params/ant_gait.toml");

impl AntGait {
    pub fn shipped() -> Result<Self> {
        toml::from_str(SHIPPED).context("sim/params/ant_gait.toml: invalid gait parameters")
    }
}

/// Leg angles (rad) of the four legs around the torso: legs 1..4 at 45, 135, 225, 315 degrees.
const LEG_ANGLE: [f64; 4] = [PI / 4.0, 3.0 * PI / 4.0, 5.0 * PI / 4.0, 7.0 * PI / 4.0];
/// Trot: diagonal pairs (1,3) and (2,4) in phase.
const LEG_PHASE: [f64; 4] = [0.0, PI, 0.0, PI];
/// Ankles 1 and 4 bend positive, 2 and 3 negative (their ranges are [30,70] and [-70,-30] deg).
const ANKLE_SIGN: [f64; 4] = [1.0, -1.0, -1.0, 1.0];
const HIP_LIMIT: f64 = 30.0 * PI / 180.0;
const ANKLE_MIN: f64 = 30.0 * PI / 180.0;
const ANKLE_MAX: f64 = 70.0 * PI / 180.0;

/// Joint targets for one gait phase, moving along `dir_body` (unit vector in the torso frame) with
/// a common-mode turning command `turn` (rad of hip amplitude). Returned in qpos joint order
/// (hip_1, ankle_1, ..., hip_4, ankle_4).
pub fn joint_targets(g: &AntGait, phase: f64, dir_body: [f64; 2], turn: f64) -> [f64; 8] {
    let mut out = [0.0; 8];
    for leg in 0..4 {
        let a = LEG_ANGLE[leg];
        let tangent = [-a.sin(), a.cos()];
        let along = dir_body[0] * tangent[0] + dir_body[1] * tangent[1];
        let theta = phase + LEG_PHASE[leg];
        let hip = (g.hip_amp * along + turn) * theta.sin();
        let ankle = g.ankle_mean + g.ankle_amp * (theta + g.ankle_phase).cos();
        out[2 * leg] = hip.clamp(-HIP_LIMIT, HIP_LIMIT);
        out[2 * leg + 1] = ANKLE_SIGN[leg] * ankle.clamp(ANKLE_MIN, ANKLE_MAX);
    }
    out
}

/// The gait phase the legs are at, read from the ankles: each ankle follows `ankle_mean + ankle_amp
/// cos(theta + LEG_PHASE + ankle_phase)`, so its angle and velocity (over the stride frequency)
/// give a phasor; rotated by the leg's phase offset the four agree, and their sum is robust to one
/// ankle held at its joint limit.
pub fn observed_phase(g: &AntGait, obs: &[f32]) -> f64 {
    let omega = 2.0 * PI * g.cycles_per_step;
    let (mut re, mut im) = (0.0, 0.0);
    for leg in 0..4 {
        let j = 2 * leg + 1;
        let u = ANKLE_SIGN[leg] * obs[7 + j] as f64 - g.ankle_mean;
        let v = -ANKLE_SIGN[leg] * obs[21 + j] as f64 / omega;
        let sign = LEG_PHASE[leg].cos();
        re += sign * u;
        im += sign * v;
    }
    im.atan2(re) - g.ankle_phase
}

/// Index into the 8-dim action (D4RL actuator order hip_4, ankle_4, hip_1, ...) of qpos joint j.
fn action_slot(joint: usize) -> usize {
    (joint + 2) % 8
}

pub struct AntController {
    pub gait: AntGait,
    follower: WaypointFollower,
}

impl AntController {
    pub fn new(gait: AntGait, maze: Maze) -> Self {
        let follower = WaypointFollower::new(maze, gait.clearance);
        AntController { gait, follower }
    }

    /// Action that walks along `dir_world` (unit vector) from the env's current state.
    pub fn walk(&self, env: &MazeEnv, dir_world: [f64; 2], action: &mut [f32]) {
        let yaw = env.yaw();
        let (c, s) = (yaw.cos(), yaw.sin());
        let dir_body = [c * dir_world[0] + s * dir_world[1], -s * dir_world[0] + c * dir_world[1]];
        let heading_err = wrap_angle(-yaw);
        let turn = (self.gait.yaw_gain * heading_err).clamp(-HIP_LIMIT, HIP_LIMIT);
        let obs = env.observation(); // qpos[7..15] = joints, qvel[6..14] = joint velocities
        let phase = observed_phase(&self.gait, &obs) + self.gait.phase_lead;
        let targets = joint_targets(&self.gait, phase, dir_body, turn);
        for j in 0..8 {
            let q = obs[7 + j] as f64;
            let qd = obs[15 + 6 + j] as f64;
            let torque = self.gait.kp * (targets[j] - q) - self.gait.kd * qd;
            action[action_slot(j)] = (torque / 30.0).clamp(-1.0, 1.0) as f32;
        }
    }
}

fn wrap_angle(a: f64) -> f64 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

impl Controller for AntController {
    fn act(&mut self, env: &MazeEnv, action: &mut [f32]) {
        let dir = self.follower.direction(env.xy(), env.goal());
        self.walk(env, dir, action);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_slots_follow_d4rl_actuator_order() {
        // qpos order hip_1 (0) -> actuator slot 2, ..., hip_4 (6) -> slot 0, ankle_4 (7) -> slot 1.
        assert_eq!(action_slot(0), 2);
        assert_eq!(action_slot(6), 0);
        assert_eq!(action_slot(7), 1);
        assert_eq!(action_slot(5), 7);
    }

    #[test]
    fn observed_phase_recovers_the_phase_of_tracking_ankles() {
        let g = AntGait::shipped().unwrap();
        let omega = 2.0 * PI * g.cycles_per_step;
        for k in 0..40 {
            let theta = -PI + k as f64 * 0.157;
            let mut obs = vec![0.0f32; 29];
            for leg in 0..4 {
                let a = theta + LEG_PHASE[leg] + g.ankle_phase;
                obs[7 + 2 * leg + 1] = (ANKLE_SIGN[leg] * (g.ankle_mean + g.ankle_amp * a.cos())) as f32;
                obs[21 + 2 * leg + 1] = (ANKLE_SIGN[leg] * -g.ankle_amp * omega * a.sin()) as f32;
            }
            let err = wrap_angle(observed_phase(&g, &obs) - theta);
            assert!(err.abs() < 1e-5, "theta {theta}: error {err}");
        }
    }

    /// The gait keeps no state: a controller that has walked for a while and a fresh one give the
    /// same action in the same state, so the action is a function of the observation and goal.
    #[test]
    fn actions_depend_only_on_the_state_and_goal() {
        let mut env = MazeEnv::from_config(crate::env::EnvConfig::preset("antmaze-umaze").unwrap()).unwrap();
        env.reset(3);
        let mut walked = super::super::scripted_for(&env).unwrap();
        let (mut a, mut b) = (vec![0.0f32; 8], vec![0.0f32; 8]);
        for step in 0..120 {
            walked.act(&env, &mut a);
            if step % 20 == 19 {
                let mut fresh = super::super::scripted_for(&env).unwrap();
                fresh.act(&env, &mut b);
                assert_eq!(a, b, "step {step}");
            }
            env.step(&a).unwrap();
        }
        assert!(env.xy()[0].abs() + env.xy()[1].abs() > 0.5, "the ant did not walk: {:?}", env.xy());
    }

    #[test]
    fn targets_respect_joint_ranges() {
        let g = AntGait::shipped().unwrap();
        for k in 0..64 {
            let t = joint_targets(&g, k as f64 * 0.3, [0.6, 0.8], 0.2);
            for leg in 0..4 {
                assert!(t[2 * leg].abs() <= HIP_LIMIT + 1e-12);
                let a = t[2 * leg + 1] * ANKLE_SIGN[leg];
                assert!((ANKLE_MIN - 1e-12..=ANKLE_MAX + 1e-12).contains(&a));
            }
        }
    }
}
