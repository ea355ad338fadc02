//! MJCF generation for the maze environments: our own writer of the D4RL ant and the Maze2D point
//! mass, placed in a maze whose walls are static world geoms (no bodies: cheaper collision).

use crate::maze::Maze;
use std::fmt::Write;

/// Physical parameters of the ant model (D4RL `ant.xml` conventions by default).
#[derive(Clone, Debug)]
pub struct AntParams {
    pub timestep: f64,
    pub gear: f64,
    pub ctrl_limit: f64,
    pub wall_height: f64,
}

impl Default for AntParams {
    fn default() -> Self {
        AntParams { timestep: 0.02, gear: 1.0, ctrl_limit: 30.0, wall_height: 2.0 }
    }
}

/// Point-mass parameters (gymnasium-robotics PointMaze conventions).
#[derive(Clone, Debug)]
pub struct PointParams {
    pub timestep: f64,
    pub gear: f64,
    pub wall_height: f64,
}

impl Default for PointParams {
    fn default() -> Self {
        PointParams { timestep: 0.01, gear: 100.0, wall_height: 0.4 }
    }
}

/// The ant's joints in qpos order and its actuators in D4RL's actuator order.
pub const ANT_JOINTS: [&str; 8] = ["hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3", "hip_4", "ankle_4"];
pub const ANT_ACTUATOR_ORDER: [&str; 8] = ["hip_4", "ankle_4", "hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3"];
pub const POINT_JOINTS: [&str; 2] = ["ball_x", "ball_y"];

fn walls_xml(maze: &Maze, height: f64, out: &mut String) {
    let h = maze.scale / 2.0;
    for (i, cell) in maze.wall_cells().into_iter().enumerate() {
        let [x, y] = maze.cell_to_xy(cell);
        let _ = writeln!(
            out,
            r#"    <geom name="wall_{i}" type="box" pos="{x} {y} {z}" size="{h} {h} {z}" material="wall" conaffinity="1" contype="1"/>"#,
            z = height / 2.0
        );
    }
}

fn floor_xml(maze: &Maze, out: &mut String) {
    let [x0, x1, y0, y1] = maze.extent();
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (sx, sy) = ((x1 - x0) / 2.0 + 1.0, (y1 - y0) / 2.0 + 1.0);
    let _ = writeln!(
        out,
        r#"    <geom name="floor" type="plane" pos="{cx} {cy} 0" size="{sx} {sy} 0.1" material="floor" conaffinity="1" contype="1" condim="3"/>"#
    );
}

const ASSETS: &str = r#"  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".2 .3 .4" rgb2=".1 .15 .2" width="100" height="100"/>
    <material name="floor" texture="grid" texrepeat="10 10"/>
    <material name="wall" rgba=".7 .5 .3 1"/>
  </asset>
"#;

/// One ant leg: `dir` is the unit diagonal, `ankle_axis` and `ankle_range` per D4RL.
fn ant_leg(out: &mut String, n: usize, dir: [f64; 2], ankle_axis: [f64; 2], ankle_range: [f64; 2]) {
    let (a, b) = (dir[0], dir[1]);
    let _ = write!(
        out,
        r#"      <body name="leg_{n}" pos="0 0 0">
        <geom name="aux_{n}_geom" type="capsule" fromto="0 0 0 {ax} {ay} 0" size="0.08"/>
        <body name="aux_{n}" pos="{ax} {ay} 0">
          <joint name="hip_{n}" type="hinge" pos="0 0 0" axis="0 0 1" range="-30 30"/>
          <geom name="leg_{n}_geom" type="capsule" fromto="0 0 0 {ax} {ay} 0" size="0.08"/>
          <body name="foot_{n}" pos="{ax} {ay} 0">
            <joint name="ankle_{n}" type="hinge" pos="0 0 0" axis="{kx} {ky} 0" range="{r0} {r1}"/>
            <geom name="ankle_{n}_geom" type="capsule" fromto="0 0 0 {fx} {fy} 0" size="0.08"/>
          </body>
        </body>
      </body>
"#,
        ax = 0.2 * a,
        ay = 0.2 * b,
        fx = 0.4 * a,
        fy = 0.4 * b,
        kx = ankle_axis[0],
        ky = ankle_axis[1],
        r0 = ankle_range[0],
        r1 = ankle_range[1],
    );
}

/// The D4RL ant (torso sphere at z=0.75, four diagonal legs) in `maze`. The torso is built at the
/// world origin; the free joint's qpos places it at reset.
pub fn ant_maze_xml(maze: &Maze, p: &AntParams) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<mujoco model="antmaze_{name}">
  <compiler angle="degree" inertiafromgeom="true" autolimits="true"/>
  <option timestep="{ts}" integrator="RK4"/>
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom conaffinity="0" condim="3" density="5.0" friction="1 0.5 0.5" margin="0.01" solref="0.02 1" solimp="0.8 0.8 0.01" rgba="0.8 0.6 0.4 1"/>
  </default>
{ASSETS}  <worldbody>
    <light directional="true" pos="0 0 30" dir="0 0 -1"/>
"#,
        name = maze.name,
        ts = p.timestep
    );
    floor_xml(maze, &mut s);
    walls_xml(maze, p.wall_height, &mut s);
    let _ = write!(
        s,
        r#"    <body name="torso" pos="0 0 0.75">
      <geom name="torso_geom" type="sphere" pos="0 0 0" size="0.25"/>
      <joint name="root" type="free" pos="0 0 0" armature="0" damping="0" limited="false" margin="0.01"/>
"#
    );
    ant_leg(&mut s, 1, [1.0, 1.0], [-1.0, 1.0], [30.0, 70.0]);
    ant_leg(&mut s, 2, [-1.0, 1.0], [1.0, 1.0], [-70.0, -30.0]);
    ant_leg(&mut s, 3, [-1.0, -1.0], [-1.0, 1.0], [-70.0, -30.0]);
    ant_leg(&mut s, 4, [1.0, -1.0], [1.0, 1.0], [30.0, 70.0]);
    s.push_str("    </body>\n  </worldbody>\n  <actuator>\n");
    for j in ANT_ACTUATOR_ORDER {
        let _ =
            writeln!(s, r#"    <motor name="{j}" joint="{j}" gear="{g}" ctrllimited="true" ctrlrange="-{c} {c}"/>"#, g = p.gear, c = p.ctrl_limit);
    }
    s.push_str("  </actuator>\n</mujoco>\n");
    s
}

/// The Maze2D point mass: a ball on x/y slide joints, no gravity, Euler integration. The body sits at
/// the origin, mid-height of the walls and clear of the floor, so qpos of the slides is world x/y.
pub fn point_maze_xml(maze: &Maze, p: &PointParams) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<mujoco model="pointmaze_{name}">
  <compiler angle="degree" inertiafromgeom="true" autolimits="true"/>
  <option timestep="{ts}" integrator="Euler" gravity="0 0 0"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
{ASSETS}  <worldbody>
    <light directional="true" pos="0 0 10" dir="0 0 -1"/>
"#,
        name = maze.name,
        ts = p.timestep
    );
    floor_xml(maze, &mut s);
    walls_xml(maze, p.wall_height, &mut s);
    let _ = write!(
        s,
        r#"    <body name="ball" pos="0 0 {z}">
      <joint name="ball_x" type="slide" axis="1 0 0" pos="0 0 0"/>
      <joint name="ball_y" type="slide" axis="0 1 0" pos="0 0 0"/>
      <geom name="ball_geom" type="sphere" size="0.1" rgba="0.1 0.8 0.2 1" contype="2" conaffinity="1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="ball_x" joint="ball_x" gear="{g}" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="ball_y" joint="ball_y" gear="{g}" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"#,
        z = p.wall_height / 2.0,
        g = p.gear
    );
    s
}
