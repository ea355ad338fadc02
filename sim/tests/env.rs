//! Environment behaviour: layouts, walls, success radius, reset noise and seeding, bad models.

use salt_sim::controller::{evaluate, Behaviour};
use salt_sim::mjcf::{ANT_ACTUATOR_ORDER, ANT_JOINTS};
use salt_sim::{EnvConfig, EnvModel, MazeEnv};
use std::io::Write;

fn env(name: &str) -> MazeEnv {
    MazeEnv::from_config(EnvConfig::preset(name).unwrap()).unwrap()
}

#[test]
fn ant_observation_is_qpos15_then_qvel14_and_action_is_8() {
    let mut e = env("antmaze-medium");
    let obs = e.reset(3);
    assert_eq!((e.obs_dim(), e.act_dim()), (29, 8));
    assert_eq!(obs.len(), 29);
    assert_eq!((e.qpos().len(), e.qvel().len()), (15, 14));
    let qpos: Vec<f32> = e.qpos().iter().map(|&q| q as f32).collect();
    let qvel: Vec<f32> = e.qvel().iter().map(|&v| v as f32).collect();
    assert_eq!((&obs[..15], &obs[15..]), (&qpos[..], &qvel[..]));
    assert_eq!([obs[0], obs[1]], [e.xy()[0] as f32, e.xy()[1] as f32]);
    // Torso starts near z = 0.75 with noise of at most 0.1 on every qpos entry.
    assert!((obs[2] - 0.75).abs() <= 0.1 + 1e-6);
}

#[test]
fn ant_action_slots_drive_the_d4rl_actuator_order() {
    // Against a zero-action run from the same state, action slot i must move joint
    // ANT_ACTUATOR_ORDER[i] more than any other joint.
    let run = |slot: Option<usize>| {
        let mut e = env("antmaze-medium");
        e.reset(0);
        let mut a = vec![0.0f32; 8];
        if let Some(s) = slot {
            a[s] = 1.0;
        }
        for _ in 0..2 {
            e.step(&a).unwrap();
        }
        e.qpos()[7..15].to_vec()
    };
    let base = run(None);
    for (slot, joint) in ANT_ACTUATOR_ORDER.iter().enumerate() {
        let q = run(Some(slot));
        let moved: Vec<f64> = q.iter().zip(&base).map(|(a, b)| (a - b).abs()).collect();
        let biggest = moved.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
        let expected = ANT_JOINTS.iter().position(|j| j == joint).unwrap();
        assert_eq!(biggest, expected, "slot {slot} should drive {joint}; joint displacements {moved:?}");
    }
}

#[test]
fn point_observation_is_xy_then_velocity() {
    let mut e = env("pointmaze-medium");
    let obs = e.reset(1);
    assert_eq!((e.obs_dim(), e.act_dim()), (4, 2));
    assert_eq!([obs[0], obs[1]], [e.xy()[0] as f32, e.xy()[1] as f32]);
    // Pushing +x for a while gives positive x velocity, clipped at 5.
    for _ in 0..20 {
        e.step(&[1.0, 0.0]).unwrap();
    }
    let o = e.observation();
    assert!(o[2] > 0.0 && o[2] <= 5.0 + 1e-4, "vx = {}", o[2]);
}

#[test]
fn walls_stop_the_point_mass() {
    let mut e = env("pointmaze-medium");
    e.reset(0);
    // Start cell (1,1) has walls above (row 0) and to the left (col 0): push up-left hard.
    let cell = e.maze().cell_to_xy((1, 1));
    e.set_xy(cell);
    for _ in 0..500 {
        e.step(&[-1.0, 1.0]).unwrap();
    }
    let xy = e.xy();
    assert_eq!(e.maze().xy_to_cell(xy), Some((1, 1)), "ball left its cell through a wall: {xy:?}");
    // Ball radius 0.1 against walls at cell edge +-0.5.
    assert!(xy[0] > cell[0] - 0.5 && xy[1] < cell[1] + 0.5);
    assert!(xy[0] < cell[0] - 0.3 && xy[1] > cell[1] + 0.3, "ball should rest against the corner: {xy:?}");
}

#[test]
fn walls_stop_the_ant() {
    let mut e = env("antmaze-medium");
    e.reset(0);
    let ctl = salt_sim::controller::ant::AntController::new(salt_sim::controller::ant::AntGait::shipped().unwrap(), e.maze().clone());
    let mut a = vec![0.0f32; 8];
    // Walk west into the wall of cell (1,0), whose face is at x = -2, for 10 s.
    let mut min_x = f64::INFINITY;
    for _ in 0..100 {
        ctl.walk(&e, [-1.0, 0.0], &mut a);
        e.step(&a).unwrap();
        min_x = min_x.min(e.xy()[0]);
    }
    // The torso (radius 0.25) never gets past the wall face; it did walk up to it (legs ~1 m).
    assert!(min_x > -2.0 + 0.2, "torso passed into the wall: min x {min_x}");
    assert!(min_x < -0.8, "ant should have walked up to the wall: min x {min_x}");
}

#[test]
fn success_is_detected_at_the_radius() {
    for (name, radius) in [("antmaze-medium", 0.5), ("pointmaze-medium", 0.45)] {
        let mut cfg = EnvConfig::preset(name).unwrap();
        assert_eq!(cfg.success_radius, radius);
        cfg.success_radius = 1.0; // the SALT paper's radius
        for r in [0.5, 1.0] {
            cfg.success_radius = r;
            let mut e = MazeEnv::from_config(cfg.clone()).unwrap();
            e.reset(0);
            let g = e.goal();
            e.set_xy([g[0] + r - 0.01, g[1]]);
            assert!(e.is_success(), "{name}: inside radius {r}");
            e.set_xy([g[0], g[1] - r - 0.01]);
            assert!(!e.is_success(), "{name}: outside radius {r}");
            let out = e.step(&vec![0.0; e.act_dim()]).unwrap();
            assert_eq!(out.reward, out.success as u8 as f32);
        }
    }
}

#[test]
fn same_seed_same_trajectory_other_seed_other_start() {
    let run = |seed: u64| {
        let mut e = env("antmaze-medium");
        let mut traj = e.reset(seed);
        for k in 0..50 {
            let a: Vec<f32> = (0..8).map(|i| ((k * 8 + i) as f32 * 0.37).sin()).collect();
            e.step(&a).unwrap();
            traj.extend(e.observation());
        }
        traj
    };
    assert_eq!(run(11), run(11));
    assert_ne!(run(11)[..29], run(12)[..29]);
}

#[test]
fn reset_noise_matches_the_d4rl_convention() {
    let mut e = env("antmaze-medium");
    let mut max_dev = 0.0f64;
    let mut max_xy = 0.0f64;
    for seed in 0..40 {
        e.reset(seed);
        let q = e.qpos();
        // qpos0: torso at (0,0,0.75), unit quaternion, joints 0.
        let q0 = [0.0, 0.0, 0.75, 1.0, 0.0, 0.0, 0.0];
        for i in 0..15 {
            let base = if i < 7 { q0[i] } else { 0.0 };
            max_dev = max_dev.max((q[i] - base).abs());
        }
        max_xy = max_xy.max(q[0].abs()).max(q[1].abs());
        let g = e.goal();
        // Goal cell (6,6) = (20,20) plus U(0,1)+U(0,0.5) per axis.
        assert!((20.0..21.5).contains(&g[0]) && (20.0..21.5).contains(&g[1]), "{g:?}");
    }
    assert!(max_dev <= 0.1 + 1e-9, "qpos noise exceeds 0.1: {max_dev}");
    assert!(max_xy > 0.05, "reset noise seems absent");
    let mut p = env("pointmaze-medium");
    for seed in 0..20 {
        p.reset(seed);
        let c = p.maze().cell_to_xy((1, 1));
        let xy = p.xy();
        assert!((xy[0] - c[0]).abs() <= 0.25 && (xy[1] - c[1]).abs() <= 0.25);
    }
}

#[test]
fn wrong_action_sizes_and_nan_are_errors() {
    let mut e = env("antmaze-medium");
    e.reset(0);
    let err = e.step(&[0.0; 3]).unwrap_err().to_string();
    assert!(err.contains("action has 3 entries") && err.contains("takes 8"), "{err}");
    let mut a = vec![0.0f32; 8];
    a[4] = f32::NAN;
    let err = e.step(&a).unwrap_err().to_string();
    assert!(err.contains("action[4] is NaN"), "{err}");
}

#[test]
fn user_model_files_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = EnvConfig::preset("antmaze-umaze").unwrap();

    cfg.model_file = Some(dir.path().join("missing.xml"));
    let err = format!("{:#}", EnvModel::new(cfg.clone()).err().unwrap());
    assert!(err.contains("missing.xml") && err.contains("does not exist"), "{err}");

    let bad = dir.path().join("bad.xml");
    std::fs::File::create(&bad).unwrap().write_all(b"<mujoco><worldbody><geom type='sphere'").unwrap();
    cfg.model_file = Some(bad);
    let err = format!("{:#}", EnvModel::new(cfg.clone()).err().unwrap());
    assert!(err.contains("bad.xml") && err.contains("could not load"), "{err}");

    let no_legs = dir.path().join("ball.xml");
    std::fs::write(&no_legs, "<mujoco><worldbody><body><joint name='root' type='free'/><geom size='0.1'/></body></worldbody></mujoco>").unwrap();
    cfg.model_file = Some(no_legs);
    let err = format!("{:#}", EnvModel::new(cfg.clone()).err().unwrap());
    assert!(err.contains("ball.xml") && err.contains("no joint named 'hip_1'"), "{err}");

    // A valid user file (our own generated XML written out) loads and behaves like the preset.
    let maze = cfg.maze_grid().unwrap();
    let good = dir.path().join("ant.xml");
    std::fs::write(&good, salt_sim::mjcf::ant_maze_xml(&maze, &Default::default())).unwrap();
    cfg.model_file = Some(good);
    let mut a = MazeEnv::from_config(cfg).unwrap();
    let mut b = env("antmaze-umaze");
    assert_eq!(a.reset(5), b.reset(5));
}

#[test]
fn configs_from_toml_override_presets_and_reject_mistakes() {
    let dir = tempfile::tempdir().unwrap();
    let ok = dir.path().join("env.toml");
    std::fs::write(&ok, "preset = \"antmaze-medium\"\nsuccess_radius = 1.0\nmax_episode_steps = 700\n").unwrap();
    let cfg = EnvConfig::from_toml_file(&ok).unwrap();
    assert_eq!((cfg.success_radius, cfg.max_episode_steps, cfg.obs_dim()), (1.0, 700, 29));

    let typo = dir.path().join("typo.toml");
    std::fs::write(&typo, "preset = \"antmaze-medium\"\nsucess_radius = 1.0\n").unwrap();
    let err = format!("{:#}", EnvConfig::from_toml_file(&typo).unwrap_err());
    assert!(err.contains("typo.toml") && err.contains("sucess_radius"), "{err}");

    let wall = dir.path().join("wall.toml");
    std::fs::write(&wall, "preset = \"antmaze-medium\"\nstart_cell = [0, 0]\n").unwrap();
    let err = format!("{:#}", EnvConfig::from_toml_file(&wall).unwrap_err());
    assert!(err.contains("wall.toml") && err.contains("start_cell"), "{err}");

    // Numbers out of range are refused by name: they would diverge or never end an episode.
    for (line, field) in [
        ("timestep = -0.01", "timestep"),
        ("frame_skip = 0", "frame_skip"),
        ("success_radius = -1.0", "success_radius"),
        ("qvel_noise = nan", "qvel_noise"),
    ] {
        let bad = dir.path().join("range.toml");
        std::fs::write(&bad, format!("preset = \"antmaze-medium\"\n{line}\n")).unwrap();
        let err = format!("{:#}", EnvConfig::from_toml_file(&bad).unwrap_err());
        assert!(err.contains("range.toml") && err.contains(field), "{line}: {err}");
    }

    let broken = dir.path().join("broken.toml");
    std::fs::write(&broken, "preset = \"antmaze-medium\n").unwrap();
    let err = format!("{:#}", EnvConfig::from_toml_file(&broken).unwrap_err());
    assert!(err.contains("broken.toml") && err.contains("not valid TOML"), "{err}");

    let err = EnvConfig::preset("antmaze-huge").unwrap_err().to_string();
    assert!(err.contains("unknown environment 'antmaze-huge'"), "{err}");
}

#[test]
fn scripted_controllers_reach_the_goal() {
    // 20 seeded trials each; the README reports the 50-trial figures.
    for (name, min) in [("antmaze-medium", 16), ("pointmaze-medium", 20)] {
        let model = EnvModel::new(EnvConfig::preset(name).unwrap()).unwrap();
        let r = evaluate(&model, &Behaviour::Scripted, 20, 1000).unwrap();
        let ok = r.iter().filter(|t| t.success).count();
        assert!(ok >= min, "{name}: {ok}/20 successes");
        assert!(r.iter().filter_map(|t| t.steps_to_goal).all(|s| s <= model.config.max_episode_steps));
    }
}

#[test]
fn parallel_stepping_matches_sequential() {
    let model = EnvModel::new(EnvConfig::preset("antmaze-umaze").unwrap()).unwrap();
    let mut par: Vec<MazeEnv> = (0..4).map(|_| MazeEnv::new(model.clone())).collect();
    let mut seq: Vec<MazeEnv> = (0..4).map(|_| MazeEnv::new(model.clone())).collect();
    for (k, (a, b)) in par.iter_mut().zip(seq.iter_mut()).enumerate() {
        a.reset(k as u64);
        b.reset(k as u64);
    }
    for t in 0..20 {
        let acts: Vec<Vec<f32>> = (0..4).map(|k| (0..8).map(|i| ((t * 31 + k * 7 + i) as f32).cos()).collect()).collect();
        salt_sim::env::step_parallel(&mut par, &acts).unwrap();
        for (b, a) in seq.iter_mut().zip(&acts) {
            b.step(a).unwrap();
        }
    }
    for (a, b) in par.iter().zip(&seq) {
        assert_eq!(a.observation(), b.observation());
    }
}
