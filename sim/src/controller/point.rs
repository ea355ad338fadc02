//! The point mass follows waypoints with a velocity-tracking PD controller (Maze2D style).

use super::waypoints::WaypointFollower;
use super::Controller;
use crate::env::MazeEnv;
use crate::maze::Maze;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PointGains {
    /// Cruise speed toward the waypoint (m/s).
    pub speed: f64,
    /// Distance at which the speed ramps down near the final goal.
    pub slow_radius: f64,
    /// Action per m/s of velocity error.
    pub kv: f64,
    pub clearance: f64,
}

impl Default for PointGains {
    fn default() -> Self {
        PointGains { speed: 2.0, slow_radius: 0.5, kv: 1.0, clearance: 0.2 }
    }
}

pub struct PointController {
    gains: PointGains,
    follower: WaypointFollower,
}

impl PointController {
    pub fn new(gains: PointGains, maze: Maze) -> Self {
        let follower = WaypointFollower::new(maze, gains.clearance);
        PointController { gains, follower }
    }
}

impl Controller for PointController {
    fn act(&mut self, env: &MazeEnv, action: &mut [f32]) {
        let xy = env.xy();
        let goal = env.goal();
        let target = self.follower.target(xy, goal);
        let (dx, dy) = (target[0] - xy[0], target[1] - xy[1]);
        let dist = (dx * dx + dy * dy).sqrt().max(1e-9);
        let to_goal = ((goal[0] - xy[0]).powi(2) + (goal[1] - xy[1]).powi(2)).sqrt();
        let speed = self.gains.speed * (to_goal / self.gains.slow_radius).min(1.0);
        let obs = env.observation(); // [x, y, vx, vy]
        let v = [obs[2] as f64, obs[3] as f64];
        let g = &self.gains;
        action[0] = (g.kv * (speed * dx / dist - v[0])).clamp(-1.0, 1.0) as f32;
        action[1] = (g.kv * (speed * dy / dist - v[1])).clamp(-1.0, 1.0) as f32;
    }
}
