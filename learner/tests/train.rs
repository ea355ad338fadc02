//! Offline training on generated data: the loss falls, the trained policy imitates held-out
//! actions better than an untrained one, checkpoints round-trip and resume, bad inputs fail clearly.

use salt_learner::{train, TrainOptions};
use salt_shared::salt::{Checkpoint, Normalizer, SaltConfig, SaltModel, Trainer, Windows};
use salt_shared::Dataset;
use std::path::Path;

mod common;
use common::{dataset, tiny};

/// Validation policy log-likelihood and action MSE of a parameter vector on held-out windows.
fn policy_fit(ck: &Checkpoint, params: &[f32], data: &Path) -> (f64, f64) {
    let (ds, _) = Dataset::read(data).unwrap();
    let t = &ck.config.train;
    let w = Windows::cut(&ds, &ck.config.model, t.window_stride, t.val_fraction, t.seed, "test").unwrap();
    let mut tr = Trainer::new(SaltModel::new(&ck.config.model), params.to_vec(), 1, 0).unwrap();
    let batch = w.batch(&ds, &ck.norm, &ck.config.model, &w.val[..w.val.len().min(64)]);
    let e = tr.evaluate(&batch, 5);
    (e.policy, e.action_mse)
}

fn learns_on(env: &str, episodes: usize, steps: usize) {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(env, episodes, steps, dir.path());
    let out = dir.path().join("run");
    let s = train(&TrainOptions { val_batches: 2, ..TrainOptions::new(tiny(4, 40), data.clone(), out.clone()) }).unwrap();
    let first = &s.epochs[0];
    let last = s.epochs.last().unwrap();
    assert!(last.val_loss < first.val_loss, "{env}: validation loss did not fall: {} -> {}", first.val_loss, last.val_loss);
    assert!(last.train_loss < first.train_loss, "{env}: training loss did not fall");
    let ck = Checkpoint::load(&s.checkpoint).unwrap();
    let untrained = SaltModel::new(&ck.config.model).layout.init(ck.config.train.seed);
    let (ll0, mse0) = policy_fit(&ck, &untrained, &data);
    let (ll1, mse1) = policy_fit(&ck, &ck.params, &data);
    assert!(
        ll1 > ll0 && mse1 < mse0,
        "{env}: trained policy should fit held-out actions better: ll {ll0:.2} -> {ll1:.2}, mse {mse0:.4} -> {mse1:.4}"
    );
    eprintln!(
        "{env}: val loss {:.2} -> {:.2}; held-out policy ll {ll0:.2} -> {ll1:.2}, action mse {mse0:.4} -> {mse1:.4}",
        first.val_loss, last.val_loss
    );
    // Metrics files have one row per epoch (plus the CSV header).
    assert_eq!(std::fs::read_to_string(&s.metrics_jsonl).unwrap().lines().count(), 4);
    assert_eq!(std::fs::read_to_string(&s.metrics_csv).unwrap().lines().count(), 5);
}

#[test]
fn loss_falls_and_policy_improves_on_pointmaze() {
    learns_on("pointmaze-medium", 24, 200);
}

#[test]
fn loss_falls_and_policy_improves_on_antmaze() {
    learns_on("antmaze-umaze", 8, 300);
}

#[test]
fn checkpoints_round_trip_and_training_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset("pointmaze-umaze", 8, 120, dir.path());
    let out = dir.path().join("run");
    let s = train(&TrainOptions { val_batches: 1, ..TrainOptions::new(tiny(2, 5), data.clone(), out.clone()) }).unwrap();
    let ck = Checkpoint::load(&s.checkpoint).unwrap();
    assert_eq!(ck.state.epoch, 2);
    assert_eq!(ck.state.step, 10);
    assert_eq!(ck.config.model.obs_dim, 4);
    let adam = ck.adam.as_ref().expect("Adam state saved");
    assert_eq!(adam.steps, vec![10, 10]);
    let again = dir.path().join("copy.safetensors");
    ck.save(&again).unwrap();
    assert_eq!(Checkpoint::load(&again).unwrap(), ck);
    // Resume for two more epochs: counters continue, metrics are appended.
    let s2 = train(&TrainOptions { resume: Some(s.checkpoint.clone()), val_batches: 1, ..TrainOptions::new(tiny(4, 5), data, out) }).unwrap();
    assert_eq!(s2.epochs.iter().map(|e| e.epoch).collect::<Vec<_>>(), vec![3, 4]);
    let ck2 = Checkpoint::load(&s2.checkpoint).unwrap();
    assert_eq!((ck2.state.epoch, ck2.state.step), (4, 20));
    assert_ne!(ck2.params, ck.params);
    assert_eq!(std::fs::read_to_string(&s2.metrics_jsonl).unwrap().lines().count(), 4);
}

/// A run stopped by a signal within an epoch checkpoints where it stopped, and resuming
/// gives bit for bit the weights of the run that was never stopped (the same batches and the
/// same noise follow). Checkpoints written every step on the way change nothing either.
#[test]
fn a_run_stopped_mid_epoch_resumes_to_the_same_weights() {
    use std::sync::{atomic::AtomicBool, Arc};
    let dir = tempfile::tempdir().unwrap();
    let data = dataset("pointmaze-umaze", 8, 120, dir.path());
    let opts = |out: &str, resume: Option<std::path::PathBuf>, every: Option<std::time::Duration>, stop: Option<Arc<AtomicBool>>| TrainOptions {
        config: tiny(2, 6),
        dataset: data.clone(),
        out_dir: dir.path().join(out),
        resume,
        val_batches: 1,
        progress: false,
        checkpoint_every: every,
        stop,
    };
    let whole = train(&opts("whole", None, None, None)).unwrap();
    let reference = Checkpoint::load(&whole.checkpoint).unwrap();

    let stopped = train(&opts("parts", None, None, Some(Arc::new(AtomicBool::new(true))))).unwrap();
    assert_eq!(stopped.interrupted.as_deref(), Some("epoch 1, step 1 of 6"));
    assert!(stopped.epochs.is_empty());
    let mid = Checkpoint::load(&stopped.checkpoint).unwrap();
    assert_eq!((mid.state.epoch, mid.state.step), (0, 1));
    assert!(mid.state.info["epoch_progress"].contains("\"steps_done\":1"), "{:?}", mid.state.info);
    // A damaged progress record is an error naming it, not a panic.
    let mut bad = mid.clone();
    bad.state.info.insert("epoch_progress".into(), bad.state.info["epoch_progress"].replace("\"seconds\":", "\"seconds\":-1e30,\"x\":"));
    let bad_path = dir.path().join("bad.safetensors");
    bad.save(&bad_path).unwrap();
    let e = train(&opts("bad", Some(bad_path), None, None)).expect_err("a negative epoch time is refused").to_string();
    assert!(e.contains("epoch_progress") && e.contains("seconds"), "{e}");
    let resumed = train(&opts("parts", Some(stopped.checkpoint.clone()), Some(std::time::Duration::ZERO), None)).unwrap();
    assert!(resumed.interrupted.is_none());
    assert_eq!(resumed.epochs.iter().map(|e| e.epoch).collect::<Vec<_>>(), vec![1, 2]);
    let done = Checkpoint::load(&resumed.checkpoint).unwrap();
    assert_eq!((done.state.epoch, done.state.step), (2, 12));
    assert!(!done.state.info.contains_key("epoch_progress"), "an epoch-end checkpoint carries no progress");
    assert!(done.params == reference.params, "resumed weights differ from the uninterrupted run's");
    // The resumed epoch's metrics cover its steps before the stop too.
    let (a, b) = (&whole.epochs[0], &resumed.epochs[0]);
    assert!((a.train_loss - b.train_loss).abs() <= 1e-9 * a.train_loss.abs(), "{} vs {}", a.train_loss, b.train_loss);
}

#[test]
fn divergence_stops_training_and_keeps_the_last_good_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset("pointmaze-umaze", 8, 120, dir.path());
    let out = dir.path().join("run");
    let mut cfg = tiny(1, 3);
    train(&TrainOptions { val_batches: 1, ..TrainOptions::new(cfg.clone(), data.clone(), out.clone()) }).unwrap();
    let good = Checkpoint::load(&out.join("checkpoint.safetensors")).unwrap();
    cfg.train.epochs = 3;
    cfg.train.lr_e = 1e30;
    cfg.train.lr_m = 1e30;
    cfg.train.grad_clip = 0.0;
    let err = train(&TrainOptions { resume: Some(out.join("checkpoint.safetensors")), val_batches: 1, ..TrainOptions::new(cfg, data, out.clone()) })
        .unwrap_err()
        .to_string();
    assert!(err.contains("diverged") && err.contains("last good checkpoint"), "{err}");
    let after = Checkpoint::load(&out.join("checkpoint.safetensors")).unwrap();
    assert!(after.params.iter().all(|p| p.is_finite()));
    assert!(after.state.epoch >= good.state.epoch);
}

#[test]
fn bad_inputs_name_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset("pointmaze-umaze", 4, 120, dir.path());
    // Dataset dimensions that do not fit the config.
    let mut cfg = tiny(1, 1);
    cfg.model.obs_dim = 29;
    let err = train(&TrainOptions { val_batches: 1, ..TrainOptions::new(cfg, data.clone(), dir.path().join("x")) }).unwrap_err().to_string();
    assert!(err.contains("pointmaze-umaze.hdf5") && err.contains("obs_dim = 4") && err.contains("obs_dim = 29"), "{err}");
    // Episodes too short for a window.
    let short = dataset("antmaze-umaze", 2, 30, dir.path());
    let err = train(&TrainOptions { val_batches: 1, ..TrainOptions::new(tiny(1, 1), short, dir.path().join("y")) }).unwrap_err().to_string();
    assert!(err.contains("antmaze-umaze.hdf5") && err.contains("41 steps"), "{err}");
    // Foreign and truncated checkpoints.
    let foreign = dir.path().join("foreign.safetensors");
    std::fs::write(&foreign, b"definitely not safetensors").unwrap();
    let err = format!("{:#}", Checkpoint::load(&foreign).unwrap_err());
    assert!(err.contains("foreign.safetensors") && err.contains("not a safetensors file"), "{err}");
    let s = train(&TrainOptions { val_batches: 1, ..TrainOptions::new(tiny(1, 1), data, dir.path().join("z")) }).unwrap();
    let bytes = std::fs::read(&s.checkpoint).unwrap();
    let cut = dir.path().join("truncated.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = format!("{:#}", Checkpoint::load(&cut).unwrap_err());
    assert!(err.contains("truncated.safetensors") && (err.contains("truncated") || err.contains("corrupt")), "{err}");
    let missing = dir.path().join("none.safetensors");
    let err = format!("{:#}", Checkpoint::load(&missing).unwrap_err());
    assert!(err.contains("none.safetensors") && err.contains("does not exist"), "{err}");
}

#[test]
fn config_files_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let ok = dir.path().join("ok.toml");
    std::fs::write(&ok, "preset = \"paper\"\n[train]\nepochs = 7\n").unwrap();
    let c = SaltConfig::from_toml_file(&ok).unwrap();
    assert_eq!((c.train.epochs, c.model.hidden, c.model.skill_dim), (7, 256, 256));
    let missing = dir.path().join("missing.toml");
    std::fs::write(&missing, "[model]\nhidden = 8\n[train]\nepochs = 1\n").unwrap();
    let err = format!("{:#}", SaltConfig::from_toml_file(&missing).unwrap_err());
    assert!(err.contains("missing.toml") && err.contains("missing field"), "{err}");
    let typo = dir.path().join("typo.toml");
    std::fs::write(&typo, "preset = \"small\"\n[model]\nhiden = 8\n").unwrap();
    let err = format!("{:#}", SaltConfig::from_toml_file(&typo).unwrap_err());
    assert!(err.contains("typo.toml") && err.contains("hiden"), "{err}");
}

#[test]
fn maze_score_targets_follow_the_corridors_and_persist_in_checkpoints() {
    use salt_shared::salt::{ScoreMetric, ScoreTarget};
    let dir = tempfile::tempdir().unwrap();
    let data = dataset("pointmaze-umaze", 8, 120, dir.path());
    let out = dir.path().join("run");
    let mut cfg = tiny(1, 3);
    cfg.train.score_target = Some(ScoreTarget::Maze);
    let s = train(&TrainOptions { val_batches: 1, ..TrainOptions::new(cfg, data.clone(), out.clone()) }).unwrap();
    let ck = Checkpoint::load(&s.checkpoint).unwrap();
    let ScoreMetric::Maze(geo) = &ck.norm.score_metric else { panic!("checkpoint lost the maze metric: {:?}", ck.norm.score_metric) };
    // pointmaze-umaze: cells (1,1) and (3,1) are 2 m apart across the U's wall, about 4.5 m round it.
    let m = geo.maze();
    let (a, b) = (m.cell_to_xy((1, 1)), m.cell_to_xy((3, 1)));
    let (a32, b32) = ([a[0] as f32, a[1] as f32], [b[0] as f32, b[1] as f32]);
    assert!(ck.norm.distance(&a32, &b32) > 4.0, "{}", ck.norm.distance(&a32, &b32));
    let straight = Normalizer { score_metric: ScoreMetric::Euclidean, ..ck.norm.clone() };
    assert!((straight.distance(&a32, &b32) - 2.0).abs() < 1e-5);
    // Training batches carry the maze targets.
    let (ds, _) = Dataset::read(&data).unwrap();
    let w = Windows::cut(&ds, &ck.config.model, 10, 0.1, 0, "test").unwrap();
    let batch = w.batch(&ds, &ck.norm, &ck.config.model, &w.train[..8]);
    let plain = w.batch(&ds, &straight, &ck.config.model, &w.train[..8]);
    assert!(batch.score.iter().zip(&plain.score).all(|(m, e)| m <= &(e + 1e-6)), "a maze distance is never shorter than the straight one");
    // Resuming without naming a target keeps the checkpoint's.
    let s2 = train(&TrainOptions { resume: Some(s.checkpoint), val_batches: 1, ..TrainOptions::new(tiny(2, 3), data, out) }).unwrap();
    assert_eq!(Checkpoint::load(&s2.checkpoint).unwrap().norm.score_metric, ck.norm.score_metric);
    // A dataset without its maze layout cannot give maze targets.
    let mut bare = ds.clone();
    bare.metadata.remove("env_config");
    let err = ScoreMetric::for_dataset(ScoreTarget::Maze, &bare, "bare.hdf5").unwrap_err().to_string();
    assert!(err.contains("bare.hdf5") && err.contains("env_config"), "{err}");
}

/// What every fit test starts from: a tiny model trained 40 steps on 24 pointmaze episodes (in
/// the returned folder), its dataset's path, the checkpoint and the dataset.
fn fitted_model_and_data() -> (tempfile::TempDir, std::path::PathBuf, Checkpoint, Dataset) {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset("pointmaze-medium", 24, 200, dir.path());
    let s = train(&TrainOptions { val_batches: 1, ..TrainOptions::new(tiny(2, 40), data.clone(), dir.path().join("run")) }).unwrap();
    let ck = Checkpoint::load(&s.checkpoint).unwrap();
    let (ds, _) = Dataset::read(&data).unwrap();
    (dir, data, ck, ds)
}

/// `salt probe fit-policy`: the policy explains the held-out actions better after fitting (by its own
/// measurements and by the trainer's evaluation), and no other tensor moves.
#[test]
fn fitting_the_policy_improves_it_and_changes_nothing_else() {
    use salt_learner::policy_fit::{fit_policy, PolicyFitOptions};
    let (dir, data, ck, ds) = fitted_model_and_data();
    let opts = PolicyFitOptions { steps: 300, lr: 1e-3, batch: 512, val_windows: 64, measurements: 4, seed: 0, policy_hidden: None };
    let mut seen = vec![];
    let (fitted, curve) = fit_policy(&ck, &ds, "pm.hdf5", &opts, |m| seen.push(m.step)).unwrap();
    assert_eq!(seen, curve.iter().map(|m| m.step).collect::<Vec<_>>());
    assert_eq!((curve.len(), curve[0].step, curve[3].step), (4, 0, 300));
    let (first, last) = (curve[0], curve[3]);
    // The objective is the log-likelihood (the tiny model's mean action is near the data's
    // noise floor already, so its MSE barely moves).
    assert!(last.val_log_lik > first.val_log_lik + 0.1, "{curve:?}");
    let (ll_before, _) = policy_fit(&ck, &ck.params, &data);
    let (ll_after, _) = policy_fit(&ck, &fitted.params, &data);
    assert!(ll_after > ll_before, "the trainer's evaluation: policy log-likelihood {ll_before:.3} -> {ll_after:.3}");
    let policy = SaltModel::new(&ck.config.model).policy.block;
    let moved: Vec<usize> = (0..ck.params.len()).filter(|&i| ck.params[i] != fitted.params[i]).collect();
    assert!(!moved.is_empty() && moved.iter().all(|i| policy.contains(i)), "tensors outside the policy moved");
    assert!(fitted.adam.is_none() && fitted.norm == ck.norm && fitted.config == ck.config);
    // Another robot's data, and options out of range, are refused by name.
    let (ant, _) = Dataset::read(&dataset("antmaze-umaze", 2, 60, dir.path())).unwrap();
    let e = fit_policy(&ck, &ant, "am.hdf5", &opts, |_| {}).unwrap_err().to_string();
    assert!(e.contains("am.hdf5") && e.contains("dims"), "{e}");
    let e = fit_policy(&ck, &ds, "pm.hdf5", &PolicyFitOptions { lr: f32::NAN, ..opts.clone() }, |_| {}).unwrap_err().to_string();
    assert!(e.contains("--lr"), "{e}");
    // A new, wider policy: every other tensor carried over, the config says the width, and the
    // file loads as a model of that layout.
    let (wide, curve) = fit_policy(&ck, &ds, "pm.hdf5", &PolicyFitOptions { policy_hidden: Some(48), ..opts.clone() }, |_| {}).unwrap();
    assert_eq!(wide.config.model.policy_hidden, Some(48));
    let (narrow, wider) = (SaltModel::new(&ck.config.model).layout, SaltModel::new(&wide.config.model).layout);
    assert_eq!(wide.params.len(), wider.len());
    for e in narrow.entries.iter().filter(|e| !e.name.starts_with("policy.")) {
        assert_eq!(&wide.params[wider.find(&e.name).unwrap().range()], &ck.params[e.range()], "{}", e.name);
    }
    assert!(curve[3].val_log_lik > curve[0].val_log_lik, "{curve:?}");
    let path = dir.path().join("wide.safetensors");
    wide.save(&path).unwrap();
    assert_eq!(Checkpoint::load(&path).unwrap().config.model.policy_hidden, Some(48));
}

/// `salt probe fit-score`: with goals drawn from the data, the score model's distance error on held-out
/// segments falls, and no other tensor moves.
#[test]
fn fitting_the_score_with_relabelled_goals_improves_it_and_changes_nothing_else() {
    use salt_learner::fit::FitSchedule;
    use salt_learner::score_fit::{fit_score, FitGoals, ScoreFitOptions};
    use salt_shared::salt::ScoreTarget;
    let (dir, _, ck, ds) = fitted_model_and_data();
    let schedule = FitSchedule { steps: 400, lr: 3e-3, batch: 256, windows: 1000, val_windows: 64, measurements: 3, seed: 0 };
    let opts = ScoreFitOptions { schedule: schedule.clone(), score_target: None, goals: FitGoals::Drawn };
    let mut seen = vec![];
    let (fitted, curve) = fit_score(&ck, &ds, "pm.hdf5", &opts, |m| seen.push(m.step)).unwrap();
    assert_eq!(seen, vec![0, 200, 400]);
    let (first, last) = (curve[0], curve[2]);
    assert!(last.relabelled_mae_m < 0.8 * first.relabelled_mae_m, "{curve:?}");
    assert!(last.relabelled_log_lik > first.relabelled_log_lik, "{curve:?}");
    assert!(first.own_goal_mae_m.is_finite() && last.own_goal_mae_m.is_finite());
    let score = SaltModel::new(&ck.config.model).score.block;
    let moved: Vec<usize> = (0..ck.params.len()).filter(|&i| ck.params[i] != fitted.params[i]).collect();
    assert!(!moved.is_empty() && moved.iter().all(|i| score.contains(i)), "tensors outside the score model moved");
    assert!(fitted.adam.is_none() && fitted.norm == ck.norm && fitted.config == ck.config);
    // Another robot's data, and options out of range, are refused by name.
    let (ant, _) = Dataset::read(&dataset("antmaze-umaze", 2, 60, dir.path())).unwrap();
    let e = fit_score(&ck, &ant, "am.hdf5", &opts, |_| {}).unwrap_err().to_string();
    assert!(e.contains("am.hdf5") && e.contains("dims"), "{e}");
    let e = fit_score(&ck, &ds, "pm.hdf5", &ScoreFitOptions { schedule: FitSchedule { windows: 0, ..schedule.clone() }, ..opts.clone() }, |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("--windows"), "{e}");
    let e = fit_score(&ck, &ds, "pm.hdf5", &ScoreFitOptions { schedule: FitSchedule { lr: -1.0, ..schedule.clone() }, ..opts.clone() }, |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("--lr"), "{e}");
    // The control with the windows' own goals does not learn the drawn goals as the relabelled
    // fit does.
    let (_, own) = fit_score(&ck, &ds, "pm.hdf5", &ScoreFitOptions { goals: FitGoals::Own, ..opts.clone() }, |_| {}).unwrap();
    assert!(own[2].relabelled_mae_m > last.relabelled_mae_m, "own goals fitted drawn ones as well: {own:?} vs {curve:?}");
    // Targets through the maze: the refitted checkpoint measures distances that way.
    let maze = ScoreFitOptions { score_target: Some(ScoreTarget::Maze), schedule: FitSchedule { steps: 1, ..schedule.clone() }, ..opts.clone() };
    let (through, _) = fit_score(&ck, &ds, "pm.hdf5", &maze, |_| {}).unwrap();
    assert_eq!((ck.norm.score_metric.target(), through.norm.score_metric.target()), (ScoreTarget::Euclidean, ScoreTarget::Maze));
}

/// A DAgger round fits the proposal further from its start towards the visited states' labels:
/// on a visited input it ends nearer its label than the start was; a round without rows, with
/// rows of another width or with a share out of range is refused.
#[test]
fn a_dagger_round_fits_the_proposal_towards_the_visited_states() {
    use salt_learner::fit::FitSchedule;
    use salt_learner::proposal_fit::{DaggerRound, ProposalFitOptions, ProposalFitter, VisitedSkills};
    use salt_shared::nn::mlp::GaussianMlpCache;
    use salt_shared::salt::ProposalInput;
    let (_dir, _, ck, ds) = fitted_model_and_data();
    let schedule = FitSchedule { steps: 100, lr: 3e-3, batch: 128, windows: 500, val_windows: 32, measurements: 2, seed: 0 };
    let fitter = ProposalFitter::new(&ck, &ds, "pm.hdf5", &ProposalFitOptions { schedule, hidden: 32, input: ProposalInput::State }).unwrap();
    let (start, curve) = fitter.fit(None, |_| {}).unwrap();
    assert!(curve.iter().all(|m| m.round == 0));
    let c = &start.config.model;
    let (sd, gd, zd) = (c.state_dim, c.goal_dim, c.skill_dim);
    assert_eq!(fitter.input_width(), sd + gd);
    // One visited state, labelled with a skill far from what the proposal gives there.
    let (s, g) = (vec![0.3f32; sd], vec![-0.5f32; gd]);
    let label = vec![2.0f32; zd];
    let mut visited = VisitedSkills::default();
    visited.push(&s, &g, &label);
    assert_eq!(visited.rows(zd), 1);
    let net = SaltModel::new(c).proposal.unwrap();
    let off = |ck: &Checkpoint| {
        let mut cache = GaussianMlpCache::default();
        net.mlp.forward(&ck.params[net.block.clone()], &[s.clone(), g.clone()].concat(), 1, &mut cache);
        cache.head.mean[..zd].iter().zip(&label).map(|(m, l)| (m - l).powi(2)).sum::<f32>().sqrt()
    };
    let round = DaggerRound { number: 1, start: &start, visited: &visited, fraction: 0.5, steps: 300 };
    let (next, curve) = fitter.fit(Some(&round), |_| {}).unwrap();
    assert!(curve.iter().all(|m| m.round == 1) && curve.last().unwrap().step == 300, "{curve:?}");
    assert!(off(&next) < 0.75 * off(&start), "{} against {}", off(&next), off(&start));
    // Only the proposal moved.
    let model = SaltModel::new(c);
    for e in model.layout.entries.iter().filter(|e| !e.name.starts_with("skill_proposal.")) {
        assert_eq!(&next.params[e.range()], &start.params[e.range()], "{}", e.name);
    }
    let refused = |round: DaggerRound| fitter.fit(Some(&round), |_| {}).unwrap_err().to_string();
    let none = VisitedSkills::default();
    assert!(refused(DaggerRound { visited: &none, ..DaggerRound { number: 1, start: &start, visited: &visited, fraction: 0.25, steps: 10 } })
        .contains("no"));
    let e = refused(DaggerRound { number: 1, start: &start, visited: &visited, fraction: 0.0, steps: 10 });
    assert!(e.contains("share"), "{e}");
    let mut narrow = VisitedSkills::default();
    narrow.push(&s[..sd - 1], &g, &label);
    let e = refused(DaggerRound { number: 1, start: &start, visited: &narrow, fraction: 0.5, steps: 10 });
    assert!(e.contains("wide"), "{e}");
    let e = refused(DaggerRound { number: 1, start: &ck, visited: &visited, fraction: 0.5, steps: 10 });
    assert!(e.contains("layout"), "{e}");
    // The visited states survive a save and a load with their round count; a file of other
    // widths, another kind of file, or none, is refused by name.
    let path = _dir.path().join("visited.safetensors");
    visited.save(&path, sd + gd, zd, 3).unwrap();
    assert_eq!(VisitedSkills::load(&path, sd + gd, zd).unwrap(), (visited.clone(), 3));
    let e = VisitedSkills::load(&path, sd + gd + 1, zd).unwrap_err().to_string();
    assert!(e.contains("visited.safetensors") && e.contains("shape"), "{e}");
    let ck_path = _dir.path().join("next.safetensors");
    next.save(&ck_path).unwrap();
    let e = VisitedSkills::load(&ck_path, sd + gd, zd).unwrap_err().to_string();
    assert!(e.contains("next.safetensors") && e.contains("visited states"), "{e}");
    let e = VisitedSkills::load(&_dir.path().join("none.safetensors"), sd + gd, zd).unwrap_err().to_string();
    assert!(e.contains("visited-states file") && e.contains("none.safetensors") && e.contains("does not exist"), "{e}");
    // A saved fit of the same checkpoint starts rounds; the checkpoint itself, or a proposal on
    // other weights, does not.
    assert_eq!(fitter.proposal_of(next.clone(), "next.safetensors").unwrap().params, next.params);
    let e = fitter.proposal_of(ck.clone(), "plain.safetensors").unwrap_err().to_string();
    assert!(e.contains("plain.safetensors") && e.contains("layout"), "{e}");
    let mut other = next.clone();
    let prior = model.layout.entries.iter().find(|e| e.name.starts_with("skill_prior.")).unwrap().range();
    other.params[prior.start] += 1.0;
    let e = fitter.proposal_of(other, "other.safetensors").unwrap_err().to_string();
    assert!(e.contains("other.safetensors") && e.contains("another model"), "{e}");
}

/// `salt probe fit-proposal`: a proposal network is added (every other tensor carried over as it
/// was), and on held-out segments it lies nearer the encoder's skills than the prior's mean.
#[test]
fn fitting_a_proposal_adds_it_and_beats_the_prior_mean() {
    use salt_learner::fit::FitSchedule;
    use salt_learner::proposal_fit::{fit_proposal, ProposalFitOptions};
    use salt_shared::salt::ProposalInput;
    let (dir, _, ck, ds) = fitted_model_and_data();
    let schedule = FitSchedule { steps: 400, lr: 3e-3, batch: 256, windows: 1000, val_windows: 64, measurements: 3, seed: 0 };
    let opts = ProposalFitOptions { schedule: schedule.clone(), hidden: 32, input: ProposalInput::State };
    let mut seen = vec![];
    let (fitted, curve) = fit_proposal(&ck, &ds, "pm.hdf5", &opts, |m| seen.push(m.step)).unwrap();
    assert_eq!(seen, vec![0, 200, 400]);
    let (first, last) = (curve[0], curve[2]);
    assert!(last.val_log_lik > first.val_log_lik, "{curve:?}");
    assert!(last.whitened_error_rms < first.whitened_error_rms, "{curve:?}");
    assert!(last.whitened_error_rms < last.prior_mean_error_rms, "{curve:?}");
    assert_eq!(first.prior_mean_error_rms, last.prior_mean_error_rms, "the prior does not move");
    // The layout gains the proposal's tensors; every other one is carried over by name.
    assert_eq!(fitted.config.model.skill_proposal_hidden, Some(32));
    let (before, after) = (SaltModel::new(&ck.config.model), SaltModel::new(&fitted.config.model));
    assert!(before.proposal.is_none() && after.proposal.is_some());
    assert_eq!(fitted.params.len(), after.layout.len());
    for e in &before.layout.entries {
        assert_eq!(&fitted.params[after.layout.find(&e.name).unwrap().range()], &ck.params[e.range()], "{}", e.name);
    }
    assert!(fitted.adam.is_none() && fitted.norm == ck.norm);
    let path = dir.path().join("proposal.safetensors");
    fitted.save(&path).unwrap();
    assert_eq!(Checkpoint::load(&path).unwrap().config.model.skill_proposal_hidden, Some(32));
    // Another robot's data, and options out of range, are refused by name.
    let (ant, _) = Dataset::read(&dataset("antmaze-umaze", 2, 60, dir.path())).unwrap();
    let e = fit_proposal(&ck, &ant, "am.hdf5", &opts, |_| {}).unwrap_err().to_string();
    assert!(e.contains("am.hdf5") && e.contains("dims"), "{e}");
    let e = fit_proposal(&ck, &ds, "pm.hdf5", &ProposalFitOptions { hidden: 0, ..opts.clone() }, |_| {}).unwrap_err().to_string();
    assert!(e.contains("--hidden"), "{e}");
    let e =
        fit_proposal(&ck, &ds, "pm.hdf5", &ProposalFitOptions { schedule: FitSchedule { windows: 0, ..schedule.clone() }, ..opts.clone() }, |_| {})
            .unwrap_err()
            .to_string();
    assert!(e.contains("--windows"), "{e}");
    // Reading the observation instead: its input layer is the observation's width, and it
    // learns too.
    let (on_obs, curve) =
        fit_proposal(&ck, &ds, "pm.hdf5", &ProposalFitOptions { input: ProposalInput::Observation, ..opts.clone() }, |_| {}).unwrap();
    assert_eq!(on_obs.config.model.skill_proposal_input, ProposalInput::Observation);
    let net = SaltModel::new(&on_obs.config.model).proposal.unwrap();
    assert_eq!(net.mlp.trunk.layers[0].inp, ck.config.model.obs_dim + ck.config.model.goal_dim);
    assert!(curve[2].val_log_lik > curve[0].val_log_lik && curve[2].whitened_error_rms < curve[0].whitened_error_rms, "{curve:?}");
}
