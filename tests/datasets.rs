//! Dataset files: our D4RL-layout round trip, files written exactly as D4RL and Minari lay them out
//! (h5py-style types: bool flags, float64 infos), and clear errors for bad files.

use ndarray::{Array1, Array2};
use salt_shared::{Dataset, Layout};
use salt_sim::collect::{generate, DatasetKind, GenerateOptions};
use salt_sim::{EnvConfig, EnvModel};

fn small_generated(name: &str, episodes: usize) -> Dataset {
    let mut cfg = EnvConfig::preset(name).unwrap();
    cfg.max_episode_steps = 60;
    let model = EnvModel::new(cfg).unwrap();
    let opts = GenerateOptions {
        kind: DatasetKind::Diverse,
        episodes,
        workers: 2,
        seed: 9,
        action_noise: 0.1,
        behaviour: salt_sim::controller::Behaviour::Scripted,
    };
    generate(&model, &opts, |_| {}).unwrap().0
}

#[test]
fn generated_dataset_round_trips_through_hdf5() {
    let dir = tempfile::tempdir().unwrap();
    let ds = small_generated("antmaze-umaze", 3);
    assert_eq!(ds.len(), 180);
    assert_eq!(ds.episodes().len(), 3);
    assert!(ds.episodes().iter().all(|r| r.len() == 60));
    assert_eq!((ds.obs_dim, ds.act_dim, ds.nq, ds.nv), (29, 8, 15, 14));
    let path = dir.path().join("ant.hdf5");
    ds.write_d4rl(&path).unwrap();
    assert!(!dir.path().join("ant.hdf5.partial").exists());
    let (back, layout) = Dataset::read(&path).unwrap();
    assert_eq!(layout, Layout::D4rl);
    assert_eq!(back, ds);
    assert_eq!(back.metadata("env"), Some("antmaze-umaze"));
    // The observation's x/y equal infos/qpos[:, :2] (D4RL's convention).
    for i in 0..back.len() {
        assert_eq!(back.observation(i)[..2], back.qpos[i * 15..i * 15 + 2]);
    }
}

#[test]
fn generation_is_reproducible_and_independent_of_worker_count() {
    let mut cfg = EnvConfig::preset("pointmaze-medium").unwrap();
    cfg.max_episode_steps = 50;
    let model = EnvModel::new(cfg).unwrap();
    let run = |workers, seed| {
        let o = GenerateOptions {
            kind: DatasetKind::Diverse,
            episodes: 4,
            workers,
            seed,
            action_noise: 0.1,
            behaviour: salt_sim::controller::Behaviour::Scripted,
        };
        generate(&model, &o, |_| {}).unwrap().0
    };
    let a = run(1, 3);
    assert_eq!(a, run(2, 3));
    assert_ne!(a.observations, run(2, 4).observations);
}

#[test]
fn play_data_starts_in_the_start_cell_and_diverse_data_anywhere() {
    let mut cfg = EnvConfig::preset("pointmaze-medium").unwrap();
    cfg.max_episode_steps = 20;
    let model = EnvModel::new(cfg.clone()).unwrap();
    let maze = cfg.maze_grid().unwrap();
    let starts = |kind| {
        let o = GenerateOptions { kind, episodes: 16, workers: 2, seed: 0, action_noise: 0.0, behaviour: salt_sim::controller::Behaviour::Scripted };
        let ds = generate(&model, &o, |_| {}).unwrap().0;
        ds.episodes()
            .iter()
            .map(|r| maze.xy_to_cell([ds.observation(r.start)[0] as f64, ds.observation(r.start)[1] as f64]).unwrap())
            .collect::<std::collections::HashSet<_>>()
    };
    assert_eq!(starts(DatasetKind::Play), [(1, 1)].into_iter().collect());
    assert!(starts(DatasetKind::Diverse).len() >= 6);
}

/// A file laid out exactly as D4RL's `antmaze-*-v2.hdf5` (as h5py writes it).
fn write_d4rl_like(path: &std::path::Path, n: usize) {
    let f = hdf5::File::create(path).unwrap();
    let obs = Array2::from_shape_fn((n, 29), |(i, j)| (i * 29 + j) as f32 * 0.01);
    let act = Array2::from_shape_fn((n, 8), |(i, j)| ((i + j) as f32 * 0.1).sin());
    f.new_dataset_builder().with_data(&obs).create("observations").unwrap();
    f.new_dataset_builder().with_data(&act).create("actions").unwrap();
    f.new_dataset_builder().with_data(&Array1::from_shape_fn(n, |i| (i % 7 == 0) as u8 as f32)).create("rewards").unwrap();
    f.new_dataset_builder().with_data(&Array1::from_shape_fn(n, |_| false)).create("terminals").unwrap();
    f.new_dataset_builder().with_data(&Array1::from_shape_fn(n, |i| i % 10 == 9)).create("timeouts").unwrap();
    let infos = f.create_group("infos").unwrap();
    infos.new_dataset_builder().with_data(&Array2::from_shape_fn((n, 2), |(i, j)| 20.0 + (i + j) as f64)).create("goal").unwrap();
    infos.new_dataset_builder().with_data(&Array2::from_shape_fn((n, 15), |(i, j)| (i * 15 + j) as f64)).create("qpos").unwrap();
    infos.new_dataset_builder().with_data(&Array2::from_shape_fn((n, 14), |(i, j)| -((i * 14 + j) as f64))).create("qvel").unwrap();
}

#[test]
fn reads_a_d4rl_layout_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("antmaze-medium-diverse-v2.hdf5");
    write_d4rl_like(&path, 30);
    let (ds, layout) = Dataset::read(&path).unwrap();
    assert_eq!(layout, Layout::D4rl);
    assert_eq!((ds.len(), ds.obs_dim, ds.act_dim, ds.nq, ds.nv), (30, 29, 8, 15, 14));
    assert_eq!(ds.episodes().len(), 3);
    assert_eq!(ds.observation(2)[3], (2 * 29 + 3) as f32 * 0.01);
    assert_eq!(ds.goal(4), Some([24.0, 25.0]));
    assert_eq!(ds.qvel[14], -14.0);
    assert_eq!(ds.rewards.iter().sum::<f32>(), 5.0);
}

#[test]
fn reads_a_minari_layout_file_and_restores_xy() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("main_data.hdf5");
    let f = hdf5::File::create(&path).unwrap();
    // Two gymnasium-robotics AntMaze episodes: observation (T+1, 27) without x/y, achieved_goal = x/y.
    for (e, t) in [(0usize, 5usize), (1, 3)] {
        let g = f.create_group(&format!("episode_{e}")).unwrap();
        let o = g.create_group("observations").unwrap();
        o.new_dataset_builder().with_data(&Array2::from_shape_fn((t + 1, 27), |(i, j)| (100 * e + 10 * i + j) as f64)).create("observation").unwrap();
        o.new_dataset_builder()
            .with_data(&Array2::from_shape_fn((t + 1, 2), |(i, j)| -((100 * e + i) as f64) - j as f64 * 0.5))
            .create("achieved_goal")
            .unwrap();
        o.new_dataset_builder().with_data(&Array2::from_shape_fn((t + 1, 2), |_| 7.0f64)).create("desired_goal").unwrap();
        g.new_dataset_builder().with_data(&Array2::from_shape_fn((t, 8), |(i, j)| (i * 8 + j) as f32 / 100.0)).create("actions").unwrap();
        g.new_dataset_builder().with_data(&Array1::from_shape_fn(t, |_| 0.0f64)).create("rewards").unwrap();
        g.new_dataset_builder().with_data(&Array1::from_shape_fn(t, |i| e == 0 && i == t - 1)).create("terminations").unwrap();
        g.new_dataset_builder().with_data(&Array1::from_shape_fn(t, |_| false)).create("truncations").unwrap();
    }
    drop(f);
    let (ds, layout) = Dataset::read(&path).unwrap();
    assert_eq!(layout, Layout::Minari);
    assert_eq!((ds.len(), ds.obs_dim, ds.act_dim), (8, 29, 8));
    assert_eq!(ds.episodes(), vec![0..5, 5..8]);
    assert!(ds.terminals[4] && ds.timeouts[7], "episode ends are kept");
    // x/y put back in front: [achieved_goal, observation] = D4RL's qpos+qvel order.
    assert_eq!(&ds.observation(6)[..3], &[-101.0, -101.5, 110.0]);
    assert_eq!(ds.goal(0), Some([7.0, 7.0]));
}

#[test]
fn bad_dataset_files_get_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.hdf5");
    let e = format!("{:#}", Dataset::read(&missing).unwrap_err());
    assert!(e.contains("nope.hdf5") && e.contains("does not exist"), "{e}");

    let text = dir.path().join("text.hdf5");
    std::fs::write(&text, "this is not hdf5").unwrap();
    let e = format!("{:#}", Dataset::read(&text).unwrap_err());
    assert!(e.contains("text.hdf5") && e.contains("not a readable HDF5"), "{e}");

    let partial = dir.path().join("partial.hdf5");
    {
        let f = hdf5::File::create(&partial).unwrap();
        f.new_dataset_builder().with_data(&Array2::<f32>::zeros((4, 29))).create("observations").unwrap();
    }
    let e = format!("{:#}", Dataset::read(&partial).unwrap_err());
    assert!(e.contains("partial.hdf5") && e.contains("missing 'actions'"), "{e}");

    let ragged = dir.path().join("ragged.hdf5");
    write_d4rl_like(&ragged, 10);
    {
        let f = hdf5::File::open_rw(&ragged).unwrap();
        f.unlink("actions").unwrap();
        f.new_dataset_builder().with_data(&Array2::<f32>::zeros((9, 8))).create("actions").unwrap();
    }
    let e = format!("{:#}", Dataset::read(&ragged).unwrap_err());
    assert!(e.contains("ragged.hdf5") && e.contains("'actions' has 72 values, expected 10 x 8"), "{e}");

    let nan = dir.path().join("nan.hdf5");
    write_d4rl_like(&nan, 10);
    {
        let f = hdf5::File::open_rw(&nan).unwrap();
        f.unlink("observations").unwrap();
        let mut o = Array2::<f32>::zeros((10, 29));
        o[[3, 4]] = f32::NAN;
        f.new_dataset_builder().with_data(&o).create("observations").unwrap();
    }
    let e = format!("{:#}", Dataset::read(&nan).unwrap_err());
    assert!(e.contains("nan.hdf5") && e.contains("non-finite"), "{e}");
}

/// Written arrays carry HDF5's Fletcher-32 checksums: one flipped byte of the data is an error
/// naming the file, not a silently different value.
#[test]
fn a_flipped_data_byte_is_detected_on_read() {
    let dir = tempfile::tempdir().unwrap();
    let mut ds = small_generated("pointmaze-umaze", 2);
    let marker = 12345.678f32;
    ds.observations[7] = marker;
    let path = dir.path().join("pm.hdf5");
    ds.write_d4rl(&path).unwrap();
    assert_eq!(Dataset::read(&path).unwrap().0.observations[7], marker);
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes.windows(4).position(|w| w == marker.to_le_bytes()).expect("the marker is stored as written");
    bytes[at] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();
    let e = format!("{:#}", Dataset::read(&path).unwrap_err());
    assert!(e.contains("pm.hdf5"), "{e}");
}
