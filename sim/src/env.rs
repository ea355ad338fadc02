//! The maze environments: an explicit reset/step API over one MuJoCo model and data.
//!
//! Conventions follow D4RL AntMaze (ant) and gymnasium-robotics PointMaze (point mass); see
//! `EnvConfig::preset` for the exact numbers of each named environment.

use crate::maze::{Cell, CellFrame, Maze, LARGE, MEDIUM, UMAZE};
use crate::mjcf::{self, AntParams, PointParams, ANT_ACTUATOR_ORDER, ANT_JOINTS, POINT_JOINTS};
use anyhow::{anyhow, bail, Result};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtObjBase;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use salt_shared::config_file;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Robot {
    Ant,
    Point,
}

/// Everything that defines one environment. Presets give the benchmark values; every field can be
/// overridden from TOML.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    pub name: String,
    pub robot: Robot,
    /// Grid rows, top to bottom, `1` = wall.
    pub maze: Vec<String>,
    pub scale: f64,
    pub frame: CellFrame,
    pub start_cell: Cell,
    pub goal_cell: Cell,
    /// Noise added to the goal per axis: a sum of `U(lo, hi)` terms (D4RL: U(0,1) + U(0,0.5)).
    pub goal_noise: Vec<[f64; 2]>,
    /// Start-position noise per axis, `U(-w, w)` around the start cell centre (PointMaze: 0.25*scale).
    pub start_xy_noise: f64,
    /// `U(-w, w)` added to every qpos entry at reset (D4RL ant: 0.1).
    pub qpos_noise: f64,
    /// `w * N(0,1)` added to every qvel entry at reset (D4RL ant: 0.1).
    pub qvel_noise: f64,
    pub frame_skip: usize,
    pub max_episode_steps: usize,
    pub success_radius: f64,
    /// PointMaze clips qvel to +-this before each step.
    pub velocity_clip: Option<f64>,
    /// Simulation timestep of the generated model.
    pub timestep: f64,
    /// A user MJCF file replacing the generated model (must carry the expected joints/actuators).
    #[serde(default)]
    pub model_file: Option<PathBuf>,
}

pub const PRESETS: [&str; 6] = ["antmaze-umaze", "antmaze-medium", "antmaze-large", "pointmaze-umaze", "pointmaze-medium", "pointmaze-large"];

impl EnvConfig {
    /// A named benchmark environment.
    pub fn preset(name: &str) -> Result<Self> {
        let (robot, size) = name.split_once('-').ok_or_else(|| anyhow!("unknown environment '{name}' (known: {})", PRESETS.join(", ")))?;
        let (rows, goal): (&[&str], Cell) = match size {
            "umaze" => (UMAZE, (3, 1)),
            "medium" => (MEDIUM, (6, 6)),
            "large" => (LARGE, (7, 9)),
            _ => bail!("unknown environment '{name}' (known: {})", PRESETS.join(", ")),
        };
        let maze: Vec<String> = rows.iter().map(|r| r.to_string()).collect();
        match robot {
            "antmaze" => Ok(EnvConfig {
                name: name.to_string(),
                robot: Robot::Ant,
                maze,
                scale: 4.0,
                frame: CellFrame::OriginAtCell { origin: (1, 1) },
                start_cell: (1, 1),
                goal_cell: goal,
                goal_noise: vec![[0.0, 1.0], [0.0, 0.5]],
                start_xy_noise: 0.0,
                qpos_noise: 0.1,
                qvel_noise: 0.1,
                frame_skip: 5,
                max_episode_steps: 1000,
                success_radius: 0.5,
                velocity_clip: None,
                timestep: 0.02,
                model_file: None,
            }),
            "pointmaze" => Ok(EnvConfig {
                name: name.to_string(),
                robot: Robot::Point,
                maze,
                scale: 1.0,
                frame: CellFrame::Centered,
                start_cell: (1, 1),
                goal_cell: goal,
                goal_noise: vec![[-0.25, 0.25]],
                start_xy_noise: 0.25,
                qpos_noise: 0.0,
                qvel_noise: 0.0,
                frame_skip: 1,
                max_episode_steps: if size == "large" { 800 } else { 600 },
                success_radius: 0.45,
                velocity_clip: Some(5.0),
                timestep: 0.01,
                model_file: None,
            }),
            _ => bail!("unknown environment '{name}' (known: {})", PRESETS.join(", ")),
        }
    }

    /// Load a TOML environment file; it may name a `preset` and override any field.
    pub fn from_toml_file(path: &Path) -> Result<Self> {
        config_file::from_toml_file(path)
    }

    /// A preset name or a path to a TOML file.
    pub fn resolve(name_or_path: &str) -> Result<Self> {
        config_file::resolve(name_or_path)
    }

    /// `resolve`, with the success radius a command line asked for (`--success-radius`, which
    /// must be a positive distance) in place of the environment's own where one is given.
    pub fn resolve_with_radius(name_or_path: &str, radius: Option<f64>) -> Result<Self> {
        let mut env = Self::resolve(name_or_path)?;
        if let Some(r) = radius {
            if !(r.is_finite() && r > 0.0) {
                bail!("--success-radius must be a positive distance, got {r}");
            }
            env.success_radius = r;
        }
        Ok(env)
    }

    /// The numbers in range: a negative time step or radius, or no frames per step, would give
    /// a simulation that diverges or an episode that never succeeds.
    pub fn validate(&self) -> Result<()> {
        let n = &self.name;
        if !(self.timestep.is_finite() && self.timestep > 0.0 && self.timestep <= 1.0) {
            bail!("environment '{n}': timestep must be in (0, 1] seconds, got {}", self.timestep);
        }
        if !(1..=1000).contains(&self.frame_skip) || !(1..=1_000_000).contains(&self.max_episode_steps) {
            bail!("environment '{n}': frame_skip must be 1 to 1000 and max_episode_steps 1 to 1000000");
        }
        for (what, v) in [("success_radius", self.success_radius), ("scale", self.scale)] {
            if !(v.is_finite() && v > 0.0) {
                bail!("environment '{n}': {what} must be positive, got {v}");
            }
        }
        for (what, v) in [("start_xy_noise", self.start_xy_noise), ("qpos_noise", self.qpos_noise), ("qvel_noise", self.qvel_noise)] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("environment '{n}': {what} must be finite and >= 0, got {v}");
            }
        }
        if self.velocity_clip.is_some_and(|c| !(c.is_finite() && c > 0.0)) || self.goal_noise.iter().flatten().any(|x| !x.is_finite()) {
            bail!("environment '{n}': velocity_clip must be positive and goal_noise finite");
        }
        self.maze_grid().map(|_| ())
    }

    pub fn maze_grid(&self) -> Result<Maze> {
        let rows: Vec<&str> = self.maze.iter().map(String::as_str).collect();
        let maze = Maze::from_rows(&self.name, &rows, self.scale, self.frame)?;
        for (what, cell) in [("start_cell", self.start_cell), ("goal_cell", self.goal_cell)] {
            if !maze.is_free(cell) {
                bail!("environment '{}': {what} {cell:?} is a wall or outside the maze", self.name);
            }
        }
        Ok(maze)
    }

    pub fn obs_dim(&self) -> usize {
        match self.robot {
            Robot::Ant => 29,
            Robot::Point => 4,
        }
    }

    pub fn act_dim(&self) -> usize {
        match self.robot {
            Robot::Ant => 8,
            Robot::Point => 2,
        }
    }

    /// A model trained for `obs_dim`/`act_dim` (from `checkpoint`) must fit this environment.
    pub fn check_model_dims(&self, obs_dim: usize, act_dim: usize, checkpoint: &str) -> Result<()> {
        if obs_dim != self.obs_dim() || act_dim != self.act_dim() {
            bail!(
                "checkpoint {checkpoint}: trained for observations of {obs_dim} and actions of {act_dim} dims, but '{}' has {} and {}",
                self.name,
                self.obs_dim(),
                self.act_dim()
            );
        }
        Ok(())
    }
}

impl config_file::PresetConfig for EnvConfig {
    const WHAT: &'static str = "environment config";
    fn preset(name: &str) -> Result<Self> {
        EnvConfig::preset(name)
    }
    fn validate(&self) -> Result<()> {
        EnvConfig::validate(self)
    }
}

/// Where each part of the observation and action lives in the MuJoCo arrays (resolved by name,
/// so a user MJCF with extra joints or another actuator order still maps correctly).
#[derive(Clone, Debug)]
struct Layout {
    obs_qpos: Vec<usize>,
    obs_qvel: Vec<usize>,
    /// `ctrl[act_to_ctrl[i]] = action[i] * ctrl_scale[i]`.
    act_to_ctrl: Vec<usize>,
    ctrl_scale: Vec<f64>,
    /// qpos indices of the agent's planar position.
    xy_qpos: [usize; 2],
}

fn resolve_layout(model: &MjModel, robot: Robot, source: &str) -> Result<Layout> {
    let joint = |name: &str| -> Result<usize> {
        model.name_to_id(MjtObjBase::mjOBJ_JOINT, name).ok_or_else(|| anyhow!("{source}: model has no joint named '{name}'"))
    };
    let qposadr = model.jnt_qposadr();
    let dofadr = model.jnt_dofadr();
    let trnid = model.actuator_trnid();
    let ctrlrange = model.actuator_ctrlrange();
    let actuator_for = |jid: usize, jname: &str| -> Result<usize> {
        (0..trnid.len()).find(|&a| trnid[a][0] as usize == jid).ok_or_else(|| anyhow!("{source}: no actuator drives joint '{jname}'"))
    };
    let (mut obs_qpos, mut obs_qvel, mut act_to_ctrl, mut ctrl_scale) = (vec![], vec![], vec![], vec![]);
    let xy_qpos;
    match robot {
        Robot::Ant => {
            let root = joint("root")?;
            if model.jnt_type()[root] != MjtJoint::mjJNT_FREE {
                bail!("{source}: joint 'root' must be a free joint");
            }
            let (qa, da) = (qposadr[root] as usize, dofadr[root] as usize);
            obs_qpos.extend(qa..qa + 7);
            obs_qvel.extend(da..da + 6);
            xy_qpos = [qa, qa + 1];
            for name in ANT_JOINTS {
                let j = joint(name)?;
                obs_qpos.push(qposadr[j] as usize);
                obs_qvel.push(dofadr[j] as usize);
            }
            for name in ANT_ACTUATOR_ORDER {
                let a = actuator_for(joint(name)?, name)?;
                act_to_ctrl.push(a);
                ctrl_scale.push(ctrlrange[a][1]);
            }
        }
        Robot::Point => {
            let mut q = [0usize; 2];
            for (i, name) in POINT_JOINTS.iter().enumerate() {
                let j = joint(name)?;
                if model.jnt_type()[j] != MjtJoint::mjJNT_SLIDE {
                    bail!("{source}: joint '{name}' must be a slide joint");
                }
                q[i] = qposadr[j] as usize;
                obs_qpos.push(q[i]);
                obs_qvel.push(dofadr[j] as usize);
            }
            xy_qpos = q;
            for name in POINT_JOINTS {
                let a = actuator_for(joint(name)?, name)?;
                act_to_ctrl.push(a);
                ctrl_scale.push(ctrlrange[a][1]);
            }
        }
    }
    if ctrl_scale.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        bail!("{source}: actuators must have a positive ctrlrange upper bound");
    }
    Ok(Layout { obs_qpos, obs_qvel, act_to_ctrl, ctrl_scale, xy_qpos })
}

/// A compiled environment: shared, read-only model plus layout. Cheap to instantiate many envs from.
pub struct EnvModel {
    pub config: EnvConfig,
    pub maze: Maze,
    model: Arc<MjModel>,
    layout: Layout,
}

impl EnvModel {
    pub fn new(config: EnvConfig) -> Result<Arc<Self>> {
        config.validate()?;
        let maze = config.maze_grid()?;
        let (model, source) = match &config.model_file {
            Some(path) => {
                if !path.exists() {
                    bail!("model file {} does not exist", path.display());
                }
                let m = MjModel::from_xml(path).map_err(|e| anyhow!("model file {}: MuJoCo could not load it: {e}", path.display()))?;
                (m, path.display().to_string())
            }
            None => {
                let xml = match config.robot {
                    Robot::Ant => mjcf::ant_maze_xml(&maze, &AntParams { timestep: config.timestep, ..Default::default() }),
                    Robot::Point => mjcf::point_maze_xml(&maze, &PointParams { timestep: config.timestep, ..Default::default() }),
                };
                let m = MjModel::from_xml_string(&xml).map_err(|e| anyhow!("generated model for '{}' failed to compile: {e}", config.name))?;
                (m, format!("generated model '{}'", config.name))
            }
        };
        let layout = resolve_layout(&model, config.robot, &source)?;
        Ok(Arc::new(EnvModel { config, maze, model: Arc::new(model), layout }))
    }

    pub fn mj_model(&self) -> &Arc<MjModel> {
        &self.model
    }
    pub fn obs_dim(&self) -> usize {
        self.layout.obs_qpos.len() + self.layout.obs_qvel.len()
    }
    pub fn act_dim(&self) -> usize {
        self.layout.act_to_ctrl.len()
    }
    /// Map an action in [-1, 1]^act_dim (clipped) to MuJoCo controls; rejects wrong sizes and NaN.
    pub fn action_to_ctrl(&self, action: &[f32], ctrl: &mut [f64]) -> Result<()> {
        let l = &self.layout;
        if action.len() != l.act_to_ctrl.len() {
            bail!("{}: action has {} entries, the environment takes {}", self.config.name, action.len(), l.act_to_ctrl.len());
        }
        for (i, &a) in action.iter().enumerate() {
            if !a.is_finite() {
                bail!("{}: action[{i}] is {a}", self.config.name);
            }
            ctrl[l.act_to_ctrl[i]] = (a as f64).clamp(-1.0, 1.0) * l.ctrl_scale[i];
        }
        Ok(())
    }
    pub fn nq(&self) -> usize {
        self.model.ffi().nq as usize
    }
    pub fn nv(&self) -> usize {
        self.model.ffi().nv as usize
    }
}

/// What one `step` returns. The observation is read with `MazeEnv::observation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    /// Sparse reward: 1 within the success radius of the goal, else 0 (D4RL).
    pub reward: f32,
    pub success: bool,
    /// The environment never terminates by itself (D4RL AntMaze is continuing).
    pub terminated: bool,
    /// The episode reached `max_episode_steps`.
    pub truncated: bool,
}

pub struct MazeEnv {
    pub model: Arc<EnvModel>,
    data: MjData<Arc<MjModel>>,
    goal: [f64; 2],
    t: usize,
    rng: ChaCha8Rng,
}

impl MazeEnv {
    pub fn new(model: Arc<EnvModel>) -> Self {
        let data = MjData::new(model.model.clone());
        MazeEnv { model, data, goal: [0.0; 2], t: 0, rng: ChaCha8Rng::seed_from_u64(0) }
    }

    pub fn from_config(config: EnvConfig) -> Result<Self> {
        Ok(Self::new(EnvModel::new(config)?))
    }

    pub fn config(&self) -> &EnvConfig {
        &self.model.config
    }
    pub fn maze(&self) -> &Maze {
        &self.model.maze
    }
    pub fn obs_dim(&self) -> usize {
        self.model.obs_dim()
    }
    pub fn act_dim(&self) -> usize {
        self.model.act_dim()
    }

    /// Reset with the configured start and goal cells.
    pub fn reset(&mut self, seed: u64) -> Vec<f32> {
        let (s, g) = (self.config().start_cell, self.config().goal_cell);
        self.reset_to(seed, s, g).expect("configured cells were validated")
    }

    /// Reset at `start` with a goal in `goal` (both free cells), noise as configured, seeded.
    pub fn reset_to(&mut self, seed: u64, start: Cell, goal: Cell) -> Result<Vec<f32>> {
        for (what, c) in [("start", start), ("goal", goal)] {
            if !self.maze().is_free(c) {
                bail!("{}: {what} cell {c:?} is a wall or outside the maze", self.config().name);
            }
        }
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.data.reset();
        let cfg = self.model.config.clone();
        let start_xy = self.maze().cell_to_xy(start);
        let rng = &mut self.rng;
        {
            let qpos = self.data.qpos_mut();
            for q in qpos.iter_mut() {
                *q += cfg.qpos_noise * rng.random_range(-1.0..=1.0);
            }
            let [ix, iy] = self.model.layout.xy_qpos;
            qpos[ix] += start_xy[0] + cfg.start_xy_noise * cfg.scale * rng.random_range(-1.0..=1.0);
            qpos[iy] += start_xy[1] + cfg.start_xy_noise * cfg.scale * rng.random_range(-1.0..=1.0);
        }
        for v in self.data.qvel_mut().iter_mut() {
            *v = cfg.qvel_noise * rng.sample::<f64, _>(StandardNormal);
        }
        self.goal = self.goal_point(goal);
        self.t = 0;
        self.data.forward();
        Ok(self.observation())
    }

    /// A goal point in `cell`: its centre plus the configured goal noise, from the episode's rng.
    pub fn goal_point(&mut self, cell: Cell) -> [f64; 2] {
        let mut g = self.model.maze.cell_to_xy(cell);
        for axis in g.iter_mut() {
            for &[lo, hi] in &self.model.config.goal_noise {
                if hi > lo {
                    *axis += self.rng.random_range(lo..hi);
                }
            }
        }
        g
    }

    /// Teleport the agent to `xy` at rest (evaluation set-ups, tests).
    pub fn set_xy(&mut self, xy: [f64; 2]) {
        let [ix, iy] = self.model.layout.xy_qpos;
        let q = self.data.qpos_mut();
        q[ix] = xy[0];
        q[iy] = xy[1];
        self.data.qvel_mut().fill(0.0);
        self.data.forward();
    }

    /// Put the simulation in a recorded state (full qpos and qvel, as a dataset's infos hold).
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<()> {
        let (nq, nv) = (self.data.qpos().len(), self.data.qvel().len());
        if qpos.len() != nq || qvel.len() != nv {
            bail!("{}: a state needs {nq} qpos and {nv} qvel entries, got {} and {}", self.model.config.name, qpos.len(), qvel.len());
        }
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        Ok(())
    }

    /// Move the goal (diverse data collection re-targets the agent mid-episode, as D4RL did).
    pub fn set_goal(&mut self, goal: [f64; 2]) {
        self.goal = goal;
    }

    /// Apply `action` (in [-1, 1]^act_dim; clipped) for `frame_skip` simulation steps.
    pub fn step(&mut self, action: &[f32]) -> Result<StepOutcome> {
        self.model.action_to_ctrl(action, self.data.ctrl_mut())?;
        let clip = self.model.config.velocity_clip;
        for _ in 0..self.model.config.frame_skip {
            if let Some(c) = clip {
                for v in self.data.qvel_mut() {
                    *v = v.clamp(-c, c);
                }
            }
            self.data.step();
        }
        self.t += 1;
        if self.data.qpos().iter().any(|q| !q.is_finite()) {
            bail!("{}: simulation diverged (non-finite qpos) at step {}", self.model.config.name, self.t);
        }
        let success = self.is_success();
        Ok(StepOutcome { reward: success as u8 as f32, success, terminated: false, truncated: self.t >= self.model.config.max_episode_steps })
    }

    /// The observation: selected qpos entries then selected qvel entries (ant: 15 + 14 = 29).
    pub fn observation(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.obs_dim()];
        self.write_observation(&mut out);
        out
    }

    pub fn write_observation(&self, out: &mut [f32]) {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let l = &self.model.layout;
        for (o, &i) in out.iter_mut().zip(l.obs_qpos.iter()) {
            *o = qpos[i] as f32;
        }
        for (o, &i) in out[l.obs_qpos.len()..].iter_mut().zip(l.obs_qvel.iter()) {
            *o = qvel[i] as f32;
        }
    }

    pub fn xy(&self) -> [f64; 2] {
        let [ix, iy] = self.model.layout.xy_qpos;
        let q = self.data.qpos();
        [q[ix], q[iy]]
    }
    pub fn goal(&self) -> [f64; 2] {
        self.goal
    }
    pub fn distance_to_goal(&self) -> f64 {
        let [x, y] = self.xy();
        ((x - self.goal[0]).powi(2) + (y - self.goal[1]).powi(2)).sqrt()
    }
    pub fn is_success(&self) -> bool {
        self.distance_to_goal() <= self.model.config.success_radius
    }
    pub fn steps(&self) -> usize {
        self.t
    }
    /// Full generalised positions and velocities (stored as `infos/qpos`, `infos/qvel`).
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }
    /// Raw MuJoCo access for controllers and benchmarks.
    pub fn mj_data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }
    pub fn mj_data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }
    /// Torso yaw (ant) from the free joint's quaternion; 0 for the point mass.
    pub fn yaw(&self) -> f64 {
        match self.model.config.robot {
            Robot::Point => 0.0,
            Robot::Ant => {
                let qa = self.model.layout.xy_qpos[0];
                let q = &self.data.qpos()[qa + 3..qa + 7];
                let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
                (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
            }
        }
    }
    /// Torso height and "up" component of the torso z-axis (1 upright, < 0 flipped).
    pub fn torso_up(&self) -> (f64, f64) {
        match self.model.config.robot {
            Robot::Point => (0.0, 1.0),
            Robot::Ant => {
                let qa = self.model.layout.xy_qpos[0];
                let q = &self.data.qpos()[qa..qa + 7];
                let (x, y) = (q[4], q[5]);
                (q[2], 1.0 - 2.0 * (x * x + y * y))
            }
        }
    }
}

/// Step many environments in parallel on the rayon pool; one action slice per environment.
pub fn step_parallel(envs: &mut [MazeEnv], actions: &[Vec<f32>]) -> Result<Vec<StepOutcome>> {
    use rayon::prelude::*;
    if envs.len() != actions.len() {
        bail!("step_parallel: {} environments but {} actions", envs.len(), actions.len());
    }
    envs.par_iter_mut().zip(actions.par_iter()).map(|(e, a)| e.step(a)).collect()
}
