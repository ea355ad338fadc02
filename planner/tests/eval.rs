//! Run-time filtering agrees with the training encoder; MPC evaluation runs end to end on a small
//! trained checkpoint; mismatched checkpoints and goals outside the maze are clear errors.

use salt_learner::{train, TrainOptions};
use salt_planner::{evaluate, Agent, BcPolicy, CemConfig, EvalOptions, Method, SaltPolicy};
use salt_shared::nn::testdata::randn;
use salt_shared::salt::StateFilter;
use salt_shared::salt::{Checkpoint, SaltConfig, SaltModel};
use salt_sim::collect::{generate, DatasetKind, GenerateOptions};
use salt_sim::{EnvConfig, EnvModel};

/// Two trials from seed 3 in one batch, their decisions kept, and their paths where `keep_paths`.
fn two_trials(env: EnvConfig, keep_paths: bool) -> EvalOptions {
    EvalOptions { env, trials: 2, seed: 3, batch_envs: 2, goal: None, keep_paths, keep_decisions: true, skip: Default::default() }
}

#[test]
fn filtering_step_by_step_equals_the_training_encoder() {
    let mut cfg = SaltConfig::preset("tiny").unwrap().model;
    cfg.obs_dim = 4;
    cfg.act_dim = 2;
    cfg.gru_layers = 2;
    let model = SaltModel::new(&cfg);
    let p = model.layout.init(9);
    let (t1, envs) = (cfg.window() + 1, 3);
    let obs = randn(t1 * envs * 4, 1, 1.0); // time-major [t][env][obs]
    let act = randn(t1 * envs * 2, 2, 1.0);
    // Whole-sequence encoder, as in training: input [emb(o_t), a_{t-1}].
    let se = model.state_encoder.as_ref().unwrap();
    let pse = &p[se.block.clone()];
    let mut emb = Default::default();
    se.embed.forward(pse, &obs, t1 * envs, &mut emb);
    let (h, a) = (cfg.hidden, cfg.act_dim);
    let mut x = vec![0.0f32; t1 * envs * (h + a)];
    for r in 0..t1 * envs {
        x[r * (h + a)..r * (h + a) + h].copy_from_slice(&emb.output()[r * h..(r + 1) * h]);
        if r >= envs {
            x[r * (h + a) + h..(r + 1) * (h + a)].copy_from_slice(&act[(r - envs) * a..(r - envs + 1) * a]);
        }
    }
    let mut gc = Default::default();
    se.gru.forward(pse, &x, t1, envs, None, &mut gc);
    let mut head = Default::default();
    se.head.forward(pse, gc.output(), t1 * envs, &mut head);
    // Step by step, on pre-packed weights.
    let packed = salt_shared::nn::params::packed_matrices(&model.layout, &p);
    let mut f = StateFilter::new(&model, envs);
    let zeros = vec![0.0f32; envs * a];
    for t in 0..t1 {
        let prev = if t == 0 { &zeros[..] } else { &act[(t - 1) * envs * a..t * envs * a] };
        f.observe(&model, &p, &packed, &obs[t * envs * 4..(t + 1) * envs * 4], prev);
        let (m, _) = f.state();
        let want = &head.mean[t * envs * cfg.state_dim..(t + 1) * envs * cfg.state_dim];
        let diff = m.iter().zip(want).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(diff < 1e-5, "t = {t}: filtered state differs by {diff}");
    }
}

fn small_checkpoint(dir: &std::path::Path) -> std::path::PathBuf {
    small_checkpoint_with(dir, true)
}

/// 12 episodes of 150 steps of the scripted controller in pointmaze-umaze, written into `dir`.
fn pointmaze_data(dir: &std::path::Path) -> std::path::PathBuf {
    let mut env = EnvConfig::preset("pointmaze-umaze").unwrap();
    env.max_episode_steps = 150;
    let model = EnvModel::new(env).unwrap();
    let opts = GenerateOptions {
        kind: DatasetKind::Diverse,
        episodes: 12,
        workers: 2,
        seed: 3,
        action_noise: 0.1,
        behaviour: salt_sim::controller::Behaviour::Scripted,
    };
    let (ds, _) = generate(&model, &opts, |_| {}).unwrap();
    let data = dir.join("pm.hdf5");
    ds.write_d4rl(&data).unwrap();
    data
}

fn small_checkpoint_with(dir: &std::path::Path, state_abstraction: bool) -> std::path::PathBuf {
    let data = pointmaze_data(dir);
    let mut cfg = SaltConfig::preset("tiny").unwrap();
    cfg.train.epochs = 1;
    cfg.train.steps_per_epoch = 10;
    cfg.train.threads = 2;
    cfg.model.state_abstraction = state_abstraction;
    let out = dir.join(if state_abstraction { "run" } else { "run-raw" });
    train(&TrainOptions { val_batches: 1, ..TrainOptions::new(cfg, data, out) }).unwrap().checkpoint
}

#[test]
fn mpc_evaluation_runs_and_is_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let mut env = EnvConfig::preset("pointmaze-umaze").unwrap();
    env.max_episode_steps = 60;
    let cem = CemConfig { population: 16, iterations: 3, horizon: 3, ..CemConfig::default() };
    let run = |method, batch_envs| {
        let mut agent = Agent::new(ck.clone(), 2).unwrap();
        let opts = EvalOptions {
            env: env.clone(),
            trials: 4,
            seed: 5,
            batch_envs,
            goal: None,
            keep_paths: true,
            keep_decisions: true,
            skip: Default::default(),
        };
        let mut policy = SaltPolicy::new(&mut agent, method, cem.clone());
        evaluate(&mut policy, &opts, |_| {}).unwrap()
    };
    for method in [Method::Salt, Method::Lowlevel] {
        let a = run(method, 2);
        assert_eq!(a.len(), 4);
        assert!(a.iter().all(|r| r.steps <= 60 && r.final_distance.is_finite() && !r.path.is_empty()));
        assert!(a.iter().all(|r| r.decisions >= 1));
        // Every decision of an episode that ran to the end is checked at the next one (6
        // decisions in 60 steps, the last unchecked); planned skills report their eps RMS.
        for r in a.iter().filter(|r| !r.success) {
            let c = r.plan_check.expect("model-based methods check their predictions");
            assert_eq!(c.decisions, 5, "{c:?}");
            assert!(c.predicted_distance.is_finite() && c.realised_distance > 0.0 && c.abs_error >= 0.0, "{c:?}");
            assert_eq!(c.skill_eps_rms.is_some(), method == Method::Salt, "{c:?}");
            let log = &r.decision_log;
            assert_eq!(log.iter().map(|d| d.t).collect::<Vec<_>>(), vec![0, 10, 20, 30, 40, 50]);
            assert!(log[..5].iter().all(|d| d.realised_distance.is_some()) && log[5].realised_distance.is_none());
            // Each realised distance is where the agent stood at the next decision.
            for w in log.windows(2) {
                let d = ((w[1].xy[0] - r.goal[0] as f32) as f64).hypot((w[1].xy[1] - r.goal[1] as f32) as f64);
                assert!((w[0].realised_distance.unwrap() - d).abs() < 1e-4, "{w:?}");
            }
        }
        let b = run(method, 2);
        assert_eq!(
            a.iter().map(|r| r.final_distance).collect::<Vec<_>>(),
            b.iter().map(|r| r.final_distance).collect::<Vec<_>>(),
            "{method:?}: same seed, same outcome"
        );
    }
    // A trial's result does not depend on which batch it ran in (per-trial planning seeds).
    let solo = run(Method::Salt, 1);
    let batched = run(Method::Salt, 4);
    for (x, y) in solo.iter().zip(&batched) {
        assert!((x.final_distance - y.final_distance).abs() < 1e-3, "trial {}: {} vs {}", x.trial, x.final_distance, y.final_distance);
    }
}

/// A resumed evaluation (the finished trials skipped) gives the trials it runs exactly the
/// records a single uninterrupted run gives them, when the parts end on batch boundaries (a
/// trial planned in another batch can differ in the last bits of its floating-point sums).
#[test]
fn a_resumed_evaluation_matches_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let mut env = EnvConfig::preset("pointmaze-umaze").unwrap();
    env.max_episode_steps = 40;
    let cem = CemConfig { population: 16, iterations: 2, horizon: 3, ..CemConfig::default() };
    let run = |trials, skip: std::collections::BTreeSet<usize>| {
        let mut agent = Agent::new(ck.clone(), 2).unwrap();
        let opts = EvalOptions { env: env.clone(), trials, seed: 7, batch_envs: 2, goal: None, keep_paths: false, keep_decisions: true, skip };
        let mut policy = SaltPolicy::new(&mut agent, Method::Salt, cem.clone());
        evaluate(&mut policy, &opts, |_| {}).unwrap()
    };
    let whole = run(6, Default::default());
    let part = run(4, Default::default());
    let rest = run(6, part.iter().map(|r| r.trial).collect());
    assert_eq!(rest.iter().map(|r| r.trial).collect::<Vec<_>>(), vec![4, 5]);
    let resumed: Vec<_> = part.into_iter().chain(rest).collect();
    assert_eq!(resumed, whole);
}

#[test]
fn mismatched_checkpoints_and_goals_outside_the_maze_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = small_checkpoint(dir.path());
    let agent = Agent::new(Checkpoint::load(&path).unwrap(), 1).unwrap();
    let ant = EnvConfig::preset("antmaze-umaze").unwrap();
    let err = agent.check_env(&ant, &path.display().to_string()).unwrap_err().to_string();
    assert!(
        err.contains("checkpoint.safetensors") && err.contains("observations of 4") && err.contains("antmaze-umaze") && err.contains("29"),
        "{err}"
    );
    let mut agent = agent;
    let opts = EvalOptions {
        env: EnvConfig::preset("pointmaze-umaze").unwrap(),
        trials: 1,
        seed: 0,
        batch_envs: 1,
        goal: Some([40.0, 0.0]),
        keep_paths: false,
        keep_decisions: false,
        skip: Default::default(),
    };
    let mut policy = SaltPolicy::new(&mut agent, Method::Salt, CemConfig::default());
    let err = evaluate(&mut policy, &opts, |_| {}).unwrap_err().to_string();
    assert!(err.contains("goal (40.00, 0.00)") && err.contains("not inside a free cell"), "{err}");
}

#[test]
fn behaviour_cloning_trains_saves_and_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    let mut env = EnvConfig::preset("pointmaze-umaze").unwrap();
    env.max_episode_steps = 150;
    let data = pointmaze_data(dir.path());
    let opts = salt_learner::bc::BcOptions { hidden: 32, steps: 300, batch: 64, lr: 3e-3, seed: 0, goals: Default::default() };
    let (ck, first, last) = salt_learner::bc::train_bc(&data, &opts).unwrap();
    assert!(last > first + 0.5, "action log-likelihood should rise: {first} -> {last}");
    // Hindsight goals (later positions of the same episode) train too, and differ from the
    // commanded ones.
    let hindsight = salt_learner::bc::BcOptions { goals: salt_learner::bc::BcGoals::Hindsight, ..opts.clone() };
    let (hk, hf, hl) = salt_learner::bc::train_bc(&data, &hindsight).unwrap();
    assert!(hl > hf + 0.5 && hk.params != ck.params, "hindsight: {hf} -> {hl}");
    for bad in [salt_learner::bc::BcOptions { hidden: 0, ..opts.clone() }, salt_learner::bc::BcOptions { lr: f32::NAN, ..opts.clone() }] {
        let e = salt_learner::bc::train_bc(&data, &bad).unwrap_err().to_string();
        assert!(e.contains("--hidden") || e.contains("--lr"), "{e}");
    }
    let path = dir.path().join("bc.safetensors");
    ck.save(&path).unwrap();
    let back = salt_shared::salt::bc::BcCheckpoint::load(&path).unwrap();
    assert_eq!(back, ck);
    // A SALT checkpoint is not a BC checkpoint.
    let salt_ck = small_checkpoint(dir.path());
    let err = format!("{:#}", salt_shared::salt::bc::BcCheckpoint::load(&salt_ck).unwrap_err());
    assert!(err.contains("not a behaviour-cloning checkpoint"), "{err}");
    let mut policy = BcPolicy::new(back);
    let recs = evaluate(
        &mut policy,
        &EvalOptions { env, trials: 3, seed: 1, batch_envs: 3, goal: None, keep_paths: false, keep_decisions: false, skip: Default::default() },
        |_| {},
    )
    .unwrap();
    assert_eq!(recs.len(), 3);
    assert!(recs.iter().all(|r| r.method == Method::Bc && r.decisions == 0 && r.final_distance.is_finite()));
}

#[test]
fn raw_state_variant_trains_and_plans_from_observations() {
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint_with(dir.path(), false)).unwrap();
    assert!(!ck.config.model.state_abstraction);
    assert_eq!(ck.config.model.state_dim, 4, "S_k is the 4-dim pointmaze observation");
    let mut agent = Agent::new(ck, 2).unwrap();
    assert!(agent.model.state_encoder.is_none());
    let mut env = EnvConfig::preset("pointmaze-umaze").unwrap();
    env.max_episode_steps = 30;
    let cem = CemConfig { population: 16, iterations: 2, horizon: 3, ..CemConfig::default() };
    let mut policy = SaltPolicy::new(&mut agent, Method::Salt, cem);
    let recs = evaluate(
        &mut policy,
        &EvalOptions { env, trials: 2, seed: 0, batch_envs: 2, goal: None, keep_paths: false, keep_decisions: false, skip: Default::default() },
        |_| {},
    )
    .unwrap();
    assert!(recs.iter().all(|r| r.decisions == 3 && r.final_distance.is_finite()));
}

/// The oracle's skill for an environment is the encoder's reading of the behaviour policy's
/// window from that environment's state: the same alone as in a batch, different for another
/// state, and read without moving the agent. Evaluated, it acts like the other model-based
/// methods (decisions checked against what happened, no planned eps).
#[test]
fn the_oracle_reads_the_behaviour_policys_skills_without_moving_the_agent() {
    use rand::SeedableRng;
    use salt_planner::oracle::OracleSkills;
    use salt_sim::controller::Behaviour;
    use salt_sim::MazeEnv;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let mut agent = Agent::new(ck, 1).unwrap();
    let mut config = EnvConfig::preset("pointmaze-umaze").unwrap();
    config.max_episode_steps = 60;
    let env = EnvModel::new(config.clone()).unwrap();
    let mut envs: Vec<MazeEnv> = (0..2).map(|_| MazeEnv::new(env.clone())).collect();
    envs[0].reset(1);
    envs[1].reset(2);
    let before: Vec<Vec<f64>> = envs.iter().map(|e| e.qpos().to_vec()).collect();
    let mut oracle = OracleSkills::new(Behaviour::Scripted, env.clone());
    oracle.look_ahead(&agent, &envs, &[7, 8], 0).unwrap();
    let (zd, k) = (agent.model.cfg.skill_dim, agent.model.cfg.segments);
    let both: Vec<f32> = (0..2).flat_map(|i| oracle.sequences(i, k, zd).to_vec()).collect();
    assert_eq!(both.len(), 2 * k * zd);
    assert_eq!(envs.iter().map(|e| e.qpos().to_vec()).collect::<Vec<_>>(), before, "looking ahead moved the agent");
    for i in 0..2 {
        oracle.look_ahead(&agent, &envs[i..i + 1], &[7 + i as u64], 0).unwrap();
        let diff = max_diff(oracle.sequences(0, k, zd), &both[i * k * zd..(i + 1) * k * zd]);
        assert!(diff < 1e-4, "environment {i}: alone and batched differ by {diff}");
    }
    assert_ne!(both[..zd], both[k * zd..k * zd + zd], "two states, one skill");
    let opts = two_trials(config.clone(), true);
    // A perturbed skill lies about r prior standard deviations from the skill, per dimension.
    let s = randn(agent.model.cfg.state_dim, 9, 1.0);
    let z = &both[..zd];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    assert_eq!(salt_planner::skill_geometry::perturbed(&agent, &s, z, 0.0, &mut rng), z, "no noise, no move");
    // The prior's standard deviations at s, as the skill at eps = 1 less the one at eps = 0.
    let m = salt_planner::rollout::first_skills(&agent.model, agent.params(), &s.repeat(2), &[vec![0.0; zd], vec![1.0; zd]]);
    let sigma: Vec<f32> = m[1].iter().zip(&m[0]).map(|(a, b)| a - b).collect();
    assert!(agent.prior_std(&s).iter().zip(&sigma).all(|(a, b)| (a - b).abs() < 1e-4 * b.abs().max(1.0)));
    let whitened: Vec<f32> = (0..200)
        .flat_map(|_| {
            salt_planner::skill_geometry::perturbed(&agent, &s, z, 0.5, &mut rng)
                .iter()
                .zip(z)
                .zip(&sigma)
                .map(|((p, z), s)| (p - z) / s)
                .collect::<Vec<_>>()
        })
        .collect();
    let rms = (whitened.iter().map(|x| x * x).sum::<f32>() / whitened.len() as f32).sqrt();
    assert!((rms - 0.5).abs() < 0.05, "whitened RMS {rms} for r = 0.5");

    let evaluate_oracle = |agent: &mut Agent, noise: Option<f32>| {
        let policy = SaltPolicy::data_skills(agent, Method::Oracle, OracleSkills::new(Behaviour::Scripted, env.clone()));
        let mut policy = match noise {
            Some(r) => policy.with_skill_noise(r),
            None => policy,
        };
        evaluate(&mut policy, &opts, |_| {}).unwrap()
    };
    let records = evaluate_oracle(&mut agent, None);
    for r in &records {
        assert_eq!(r.method, Method::Oracle);
        assert!(r.decision_log.len() >= 2 && r.final_distance.is_finite(), "{r:?}");
        let c = r.plan_check.expect("the oracle's skills are checked as planned ones are");
        assert!(c.skill_eps_rms.is_none() && c.goal_skills_rate.is_none() && c.realised_distance >= 0.0, "{c:?}");
    }
    let paths = |rs: &[salt_planner::TrialRecord]| rs.iter().map(|r| r.path.clone()).collect::<Vec<_>>();
    assert_eq!(paths(&evaluate_oracle(&mut agent, Some(0.0))), paths(&records), "zero noise is the oracle");
    assert_ne!(paths(&evaluate_oracle(&mut agent, Some(2.0))), paths(&records), "noise moves the skills the policy executes");
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max)
}

/// The choice's first look-ahead is the oracle's (towards the goal); the others head for random
/// cells, the same ones for the same trial seed and step, and lead elsewhere, as their outcomes
/// say. Evaluated, every decision records whether the model picked the goal's and how it ranked
/// them; a trial's rate and rank correlation lie in their ranges.
#[test]
fn the_choice_looks_ahead_towards_the_goal_and_random_cells() {
    use salt_planner::oracle::OracleSkills;
    use salt_sim::controller::Behaviour;
    use salt_sim::MazeEnv;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let mut agent = Agent::new(ck, 1).unwrap();
    let mut config = EnvConfig::preset("pointmaze-umaze").unwrap();
    config.max_episode_steps = 40;
    let env = EnvModel::new(config.clone()).unwrap();
    let mut envs: Vec<MazeEnv> = (0..2).map(|_| MazeEnv::new(env.clone())).collect();
    envs[0].reset(1);
    envs[1].reset(2);
    let (zd, k, c) = (agent.model.cfg.skill_dim, agent.model.cfg.segments, 6);
    let mut oracle = OracleSkills::new(Behaviour::Scripted, env.clone());
    oracle.look_ahead(&agent, &envs, &[7, 8], 10).unwrap();
    let mut choice = OracleSkills::with_candidates(Behaviour::Scripted, env.clone(), c);
    choice.look_ahead(&agent, &envs, &[7, 8], 10).unwrap();
    let first: Vec<Vec<f32>> = (0..2).map(|i| choice.sequences(i, k, zd).to_vec()).collect();
    for (i, seqs) in first.iter().enumerate() {
        assert_eq!(seqs.len(), c * k * zd);
        let diff = max_diff(&seqs[..k * zd], oracle.sequences(i, k, zd));
        assert!(diff < 1e-4, "environment {i}: the first candidate is not the oracle's ({diff})");
        let elsewhere = (1..c).filter(|j| max_diff(&seqs[j * k * zd..(j + 1) * k * zd], &seqs[..k * zd]) > 1e-3).count();
        assert!(elsewhere >= 1, "environment {i}: every random cell's look-ahead is the goal's");
    }
    choice.look_ahead(&agent, &envs, &[7, 8], 10).unwrap();
    assert_eq!((0..2).map(|i| choice.sequences(i, k, zd).to_vec()).collect::<Vec<_>>(), first, "the same seeds and step, other cells");
    // The look-aheads' outcomes are where they took the robot: the goal's, walked again here,
    // is that far from the goal after each segment.
    let h = agent.model.cfg.segment_len;
    for (i, real) in envs.iter().enumerate() {
        let d = choice.outcomes(i, k);
        assert_eq!(d.len(), c * k);
        assert!(d.iter().all(|x| x.is_finite() && *x >= 0.0), "{d:?}");
        let mut shadow = MazeEnv::new(env.clone());
        shadow.set_state(real.qpos(), real.qvel()).unwrap();
        shadow.set_goal(real.goal());
        let mut controller = Behaviour::Scripted.controller(&shadow).unwrap();
        let mut a = vec![0.0f32; agent.model.cfg.act_dim];
        for (s, recorded) in d[..k].iter().enumerate() {
            for _ in 0..h {
                controller.act(&shadow, &mut a);
                shadow.step(&a).unwrap();
            }
            let (xy, g) = (shadow.xy(), real.goal());
            let walked = ((xy[0] - g[0]).powi(2) + (xy[1] - g[1]).powi(2)).sqrt() as f32;
            assert!((recorded - walked).abs() < 1e-4, "environment {i}, segment {s}: {recorded} recorded, {walked} walked");
        }
    }
    let opts = two_trials(config, false);
    let mut policy = SaltPolicy::data_skills(&mut agent, Method::Choice, choice);
    let records = evaluate(&mut policy, &opts, |_| {}).unwrap();
    for r in &records {
        assert_eq!(r.method, Method::Choice);
        assert!(r.decision_log.iter().all(|d| d.notes.chose_goal_skills.is_some()), "{r:?}");
        let rate = r.plan_check.and_then(|c| c.goal_skills_rate).expect("the choice's decisions are checked");
        assert!((0.0..=1.0).contains(&rate));
        let rho = r.plan_check.and_then(|c| c.choice_rank_correlation).expect("the choice's ranking is measured");
        assert!((-1.0..=1.0).contains(&rho), "{rho}");
        assert!(r.decision_log.iter().all(|d| d.notes.goal_best_by_outcome.is_some()), "{r:?}");
    }
}

/// The skill library keeps each training window's skills as the encoders read them, keyed by
/// its first abstract state or observation: a window's own key finds that window first, at most
/// the windows asked for are read, and the library method runs trials from it and records its
/// decisions.
#[test]
fn the_skill_library_finds_a_windows_own_skills_and_plans_with_them() {
    use salt_planner::library::SkillLibrary;
    use salt_shared::salt::ProposalInput;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let (ds, _) = salt_shared::Dataset::read(&dir.path().join("pm.hdf5")).unwrap();
    let mut agent = Agent::new(ck, 1).unwrap();
    let (k, zd) = (agent.model.cfg.segments, agent.model.cfg.skill_dim);
    let (sd, o) = (agent.model.cfg.state_dim, agent.model.cfg.obs_dim);
    for (key, dim) in [(ProposalInput::State, sd), (ProposalInput::Observation, o)] {
        let library = SkillLibrary::build(&agent, &ds, "pm.hdf5", 30, key).unwrap();
        assert!((15..=30).contains(&library.len()), "{} windows for at most 30", library.len());
        for w in [0, library.len() / 2, library.len() - 1] {
            assert_eq!(library.key_of(w).len(), dim);
            let near = library.nearest(library.key_of(w), 3);
            assert_eq!(near.len(), 3);
            assert_eq!(library.key_of(near[0]), library.key_of(w), "{key:?}: window {w}'s own key comes first");
            assert_eq!(library.sequences(&near).len(), 3 * k * zd);
        }
    }
    let library = SkillLibrary::build(&agent, &ds, "pm.hdf5", 30, ProposalInput::Observation).unwrap();
    let mut env = EnvConfig::preset("pointmaze-umaze").unwrap();
    env.max_episode_steps = 40;
    let opts = EvalOptions { env, trials: 2, seed: 3, batch_envs: 2, goal: None, keep_paths: false, keep_decisions: true, skip: Default::default() };
    let mut policy = SaltPolicy::library(&mut agent, library, 4);
    let records = evaluate(&mut policy, &opts, |_| {}).unwrap();
    for r in &records {
        assert_eq!(r.method, Method::Library);
        assert_eq!(r.decision_log.len(), 4, "a decision every H steps: {r:?}");
        assert!(r.final_distance.is_finite());
    }
}

/// A search in the data's skill basis plans whole whitened skills that lie in the basis's span
/// (the data's mean plus its leading axes), executes the first of them, and is refused with
/// the settings it cannot honour.
#[test]
fn a_search_in_the_skill_basis_plans_within_the_datas_directions() {
    use salt_planner::cem::Start;
    use salt_planner::skill_basis::SkillBasis;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let (ds, _) = salt_shared::Dataset::read(&dir.path().join("pm.hdf5")).unwrap();
    let mut agent = Agent::new(ck, 1).unwrap();
    let (sd, zd, h) = (agent.model.cfg.state_dim, agent.model.cfg.skill_dim, 3);
    let basis = SkillBasis::build(&agent, &ds, "pm.hdf5", 30, 2).unwrap();
    assert_eq!((basis.dims(), basis.variances.len()), (2, zd));
    assert!(basis.variances.windows(2).all(|v| v[0] >= v[1]) && basis.explained() > 0.0 && basis.explained() <= 1.0 + 1e-9);
    let e = SkillBasis::build(&agent, &ds, "pm.hdf5", 30, zd + 1).unwrap_err().to_string();
    assert!(e.contains("pm.hdf5") && e.contains(&format!("1 to {zd}")), "{e}");

    let cem = CemConfig { population: 8, iterations: 3, horizon: h, ..CemConfig::default() };
    let (s0, goals) = (randn(2 * sd, 4, 1.0), randn(4, 5, 1.0));
    let (_, whole) = agent.plan(&cem, &s0, &goals, &[1, 2], None);
    agent.plan_in(Box::new(basis.clone())).unwrap();
    agent.check_planner(&cem, "ck").unwrap();
    let (z, plans) = agent.plan(&cem, &s0, &goals, &[1, 2], None);
    assert_ne!(plans[0].mean, whole[0].mean, "the basis changes the search");
    // Each planned skill lies in the span of the data's mean and the two axes: what its
    // coordinates rebuild is the skill itself.
    for p in &plans {
        assert_eq!((p.mean.len(), p.std.len()), (h * zd, h * 2), "skills for callers, spreads per coordinate");
        for skill in p.mean.chunks(zd) {
            let mut rebuilt = vec![0.0f32; zd];
            basis.expand(&basis.coordinates(skill), &mut rebuilt);
            let residual = skill.iter().zip(&rebuilt).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
            assert!(residual < 1e-4 * (1.0 + salt_planner::cem::rms(skill) * zd as f32), "a planned skill leaves the basis by {residual}");
        }
    }
    // The executed skill is the plan's first, mapped through the prior as ever.
    let eps0: Vec<Vec<f32>> = plans.iter().map(|p| p.mean[..zd].to_vec()).collect();
    assert_eq!(z, salt_planner::rollout::first_skills(&agent.model, agent.params(), &s0, &eps0));
    for bad in [CemConfig { warm_start: true, ..cem.clone() }, CemConfig { start: Start::Proposal, ..cem.clone() }] {
        let e = agent.check_planner(&bad, "ck").unwrap_err().to_string();
        assert!(e.contains("skill basis"), "{e}");
    }
    // A trust region bounds each planned skill's coordinates, in the data's standard deviations.
    let bounded = CemConfig { max_skill_rms: Some(0.3), start_std: 3.0, ..cem.clone() };
    agent.check_planner(&bounded, "ck").unwrap();
    let (_, plans) = agent.plan(&bounded, &s0, &goals, &[1, 2], None);
    for p in &plans {
        for skill in p.mean.chunks(zd).chain(p.best.chunks(zd)) {
            let c = salt_planner::cem::rms(&basis.coordinates(skill));
            assert!(c <= 0.3 + 1e-4, "coordinates at RMS {c} for a bound of 0.3");
        }
    }
}

/// The oracle's skills cut to a part about a basis: with every direction kept, the part within
/// is the skill itself and the part outside is the data's mean skill; with fewer, the trials
/// run and differ from the oracle's.
#[test]
fn the_oracles_skills_cut_by_the_skill_basis() {
    use salt_planner::oracle::OracleSkills;
    use salt_planner::skill_basis::{BasisPart, SkillBasis};
    use salt_planner::skill_geometry::part_of_skill;
    use salt_sim::controller::Behaviour;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let (ds, _) = salt_shared::Dataset::read(&dir.path().join("pm.hdf5")).unwrap();
    let mut agent = Agent::new(ck, 1).unwrap();
    let (sd, zd) = (agent.model.cfg.state_dim, agent.model.cfg.skill_dim);
    let whole = SkillBasis::build(&agent, &ds, "pm.hdf5", 30, zd).unwrap();
    let (s, z) = (randn(sd, 8, 1.0), randn(zd, 9, 1.0));
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-3 * (1.0 + b.abs()));
    let within = part_of_skill(&agent, &s, &z, &whole, BasisPart::Within);
    assert!(close(&within, &z), "{within:?} against {z:?}");
    let mean = whole.expand_sequence(&vec![0.0; zd]);
    let mean_skill = salt_planner::rollout::first_skills(&agent.model, agent.params(), &s, &[mean]).remove(0);
    let outside = part_of_skill(&agent, &s, &z, &whole, BasisPart::Outside);
    assert!(close(&outside, &mean_skill), "{outside:?} against {mean_skill:?}");

    let mut env = EnvConfig::preset("pointmaze-umaze").unwrap();
    env.max_episode_steps = 40;
    let opts = EvalOptions {
        env: env.clone(),
        trials: 2,
        seed: 3,
        batch_envs: 2,
        goal: None,
        keep_paths: true,
        keep_decisions: false,
        skip: Default::default(),
    };
    let model = EnvModel::new(env).unwrap();
    let paths = |rs: Vec<salt_planner::TrialRecord>| rs.into_iter().map(|r| r.path).collect::<Vec<_>>();
    let plain = paths(
        evaluate(&mut SaltPolicy::data_skills(&mut agent, Method::Oracle, OracleSkills::new(Behaviour::Scripted, model.clone())), &opts, |_| {})
            .unwrap(),
    );
    let one = SkillBasis::build(&agent, &ds, "pm.hdf5", 30, 1).unwrap();
    let mut cut_policy = SaltPolicy::data_skills(&mut agent, Method::Oracle, OracleSkills::new(Behaviour::Scripted, model.clone()))
        .with_oracle_part(one, BasisPart::Outside);
    let cut = paths(evaluate(&mut cut_policy, &opts, |_| {}).unwrap());
    assert_ne!(cut, plain, "the cut skills move the agent otherwise");
}

/// The oracle's skills moved along a basis: no noise leaves a skill as it is; noise moves its
/// coordinates by about r of the data's standard deviations (RMS) and leaves its part across the
/// basis as it was; evaluated, the moved skills take the agent elsewhere.
#[test]
fn the_oracles_skills_moved_along_the_skill_basis() {
    use rand::SeedableRng;
    use salt_planner::oracle::OracleSkills;
    use salt_planner::rollout::whiten;
    use salt_planner::skill_basis::{BasisPart, SkillBasis};
    use salt_planner::skill_geometry::{part_of_skill, perturbed_in_basis};
    use salt_sim::controller::Behaviour;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let (ds, _) = salt_shared::Dataset::read(&dir.path().join("pm.hdf5")).unwrap();
    let mut agent = Agent::new(ck, 1).unwrap();
    let (sd, zd) = (agent.model.cfg.state_dim, agent.model.cfg.skill_dim);
    let basis = SkillBasis::build(&agent, &ds, "pm.hdf5", 30, 2).unwrap();
    let (s, z) = (randn(sd, 8, 1.0), randn(zd, 9, 1.0));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    // Exact but for the rounding of whitening and back.
    assert!(max_diff(&perturbed_in_basis(&agent, &s, &z, &basis, 0.0, &mut rng), &z) < 1e-5, "no noise, no move");
    let (mu, sigma) = agent.prior_at(&s);
    let (c, across) = (basis.coordinates(&whiten(&z, &mu, &sigma)), part_of_skill(&agent, &s, &z, &basis, BasisPart::Outside));
    let mut moves = vec![];
    for _ in 0..200 {
        let moved = perturbed_in_basis(&agent, &s, &z, &basis, 0.5, &mut rng);
        let cm = basis.coordinates(&whiten(&moved, &mu, &sigma));
        moves.extend(cm.iter().zip(&c).map(|(a, b)| a - b));
        let moved_across = part_of_skill(&agent, &s, &moved, &basis, BasisPart::Outside);
        assert!(
            max_diff(&moved_across, &across) < 1e-3 * (1.0 + across.iter().fold(0.0f32, |m, x| m.max(x.abs()))),
            "the part across the basis moved"
        );
    }
    let rms = (moves.iter().map(|x| x * x).sum::<f32>() / moves.len() as f32).sqrt();
    assert!((rms - 0.5).abs() < 0.06, "coordinates moved at RMS {rms} for r = 0.5");

    let mut env = EnvConfig::preset("pointmaze-umaze").unwrap();
    env.max_episode_steps = 40;
    let opts = two_trials(env.clone(), true);
    let model = EnvModel::new(env).unwrap();
    let mut evaluated = |r: Option<f32>| {
        let policy = SaltPolicy::data_skills(&mut agent, Method::Oracle, OracleSkills::new(Behaviour::Scripted, model.clone()));
        let mut policy = match r {
            Some(r) => policy.with_skill_noise_in_basis(basis.clone(), r),
            None => policy,
        };
        evaluate(&mut policy, &opts, |_| {}).unwrap()
    };
    // The moved skills are noted against the oracle's, as the proposal's are.
    for rec in evaluated(Some(0.5)) {
        assert!(rec.decision_log.iter().all(|d| d.notes.basis_coordinates.as_ref().is_some_and(|c| c.len() == 2)), "{rec:?}");
        assert!(rec.plan_check.and_then(|c| c.basis_error).is_some_and(|b| b.oracle_rms > 0.0), "{rec:?}");
    }
    let mut run = |r: Option<f32>| evaluated(r).into_iter().map(|rec| rec.path).collect::<Vec<_>>();
    let plain = run(None);
    let close = |a: &[Vec<[f32; 2]>], b: &[Vec<[f32; 2]>]| {
        a.iter().flatten().zip(b.iter().flatten()).all(|(p, q)| (p[0] - q[0]).abs() + (p[1] - q[1]).abs() < 1e-3)
    };
    assert!(close(&run(Some(0.0)), &plain), "zero noise is the oracle");
    assert!(!close(&run(Some(3.0)), &plain), "noise along the basis moves the agent otherwise");
}

/// `ck` with a small skill proposal reading `input` fitted on the dataset `small_checkpoint`
/// left in `dir` (`salt probe fit-proposal`).
fn with_small_proposal(dir: &std::path::Path, ck: &Checkpoint, input: salt_shared::salt::ProposalInput) -> Checkpoint {
    use salt_learner::fit::FitSchedule;
    use salt_learner::proposal_fit::{fit_proposal, ProposalFitOptions};
    let (ds, _) = salt_shared::Dataset::read(&dir.join("pm.hdf5")).unwrap();
    let schedule = FitSchedule { steps: 50, lr: 1e-3, batch: 64, windows: 100, val_windows: 8, measurements: 2, seed: 0 };
    fit_proposal(ck, &ds, "pm.hdf5", &ProposalFitOptions { schedule, hidden: 16, input }, |_| {}).unwrap().0
}

/// A search that starts from the skill proposal starts at its skills: the plan's first whitened
/// skill maps back through the prior onto the proposal's skill at S_0, and later ones follow the
/// dynamics. A checkpoint without a proposal is refused before any planning.
#[test]
fn a_search_from_the_proposal_starts_at_its_skills() {
    use salt_planner::rollout::first_skills;
    use salt_planner::Start;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let with_proposal = with_small_proposal(dir.path(), &ck, salt_shared::salt::ProposalInput::State);
    let cem = CemConfig { population: 8, iterations: 2, horizon: 3, start: Start::Proposal, start_std: 0.2, ..CemConfig::default() };
    let without = Agent::new(ck.clone(), 1).unwrap();
    let e = without.check_planner(&cem, "plain.safetensors").unwrap_err().to_string();
    assert!(e.contains("plain.safetensors") && e.contains("fit-proposal"), "{e}");
    assert!(without.check_planner(&CemConfig::default(), "plain.safetensors").is_ok());

    let mut agent = Agent::new(with_proposal, 1).unwrap();
    agent.check_planner(&cem, "proposal.safetensors").unwrap();
    let (sd, zd) = (agent.model.cfg.state_dim, agent.model.cfg.skill_dim);
    let s0 = randn(2 * sd, 4, 1.0);
    let goals = randn(4, 5, 1.0);
    let plans = agent.proposal_plans(&s0, &goals, 3).unwrap();
    assert!(plans.iter().all(|p| p.len() == 3 * zd));
    let eps0: Vec<Vec<f32>> = plans.iter().map(|p| p[..zd].to_vec()).collect();
    let back = first_skills(&agent.model, agent.params(), &s0, &eps0);
    let want = agent.proposal_skills(&s0, &goals).unwrap();
    for (b, w) in back.iter().flatten().zip(want.iter().flatten()) {
        assert!((b - w).abs() < 1e-4, "{b} vs {w}");
    }
    assert_ne!(plans[0][..zd], plans[0][zd..2 * zd], "the later skills follow the imagined states");
    // Planning from there runs, and with one problem per call gives the same plan as in a batch.
    let (z, _) = agent.plan(&cem, &s0, &goals, &[1, 2], None);
    let (z1, _) = agent.plan(&cem, &s0[..sd], &goals[..2], &[1], None);
    assert_eq!(z[0], z1[0]);
}

/// The subgoals method's candidates are the skill proposal's rollouts towards several targets:
/// each sequence starts with the proposal's skill at S_0 for its target and goes on from the
/// imagined states, laid out as the score reads them; trials run and record whether the goal's
/// sequence was the pick. A proposal that reads the observation cannot be rolled out, and is
/// refused.
#[test]
fn the_subgoals_method_scores_the_proposals_rollouts_towards_several_targets() {
    use salt_shared::salt::ProposalInput;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let fit = |input| with_small_proposal(dir.path(), &ck, input);
    let reads_obs = Agent::new(fit(ProposalInput::Observation), 1).unwrap();
    let e = reads_obs.require_rollable_proposal("obs.safetensors", "method subgoals").unwrap_err().to_string();
    assert!(e.contains("obs.safetensors") && e.contains("reads the observation"), "{e}");

    let mut agent = Agent::new(fit(ProposalInput::State), 1).unwrap();
    agent.require_rollable_proposal("proposal.safetensors", "method subgoals").unwrap();
    let (sd, zd) = (agent.model.cfg.state_dim, agent.model.cfg.skill_dim);
    let s0 = randn(sd, 4, 1.0).repeat(2);
    let targets = randn(4, 5, 1.0);
    let sequences = agent.proposal_sequences(&s0, &targets, 3).unwrap();
    assert_eq!(sequences.len(), 2 * 3 * zd);
    let first = agent.proposal_skills(&s0, &targets).unwrap();
    assert_eq!(sequences[..zd], first[0][..]);
    assert_eq!(sequences[3 * zd..4 * zd], first[1][..]);
    assert_ne!(sequences[..zd], sequences[zd..2 * zd], "the later skills follow the imagined states");
    assert_ne!(sequences[..zd], sequences[3 * zd..4 * zd], "each target has its own skills");

    let mut env = EnvConfig::preset("pointmaze-umaze").unwrap();
    env.max_episode_steps = 40;
    let maze = env.maze_grid().unwrap();
    let cells = maze.free_cells().into_iter().map(|c| maze.cell_to_xy(c).map(|v| v as f32)).collect();
    let opts = EvalOptions { env, trials: 2, seed: 3, batch_envs: 2, goal: None, keep_paths: false, keep_decisions: true, skip: Default::default() };
    let mut policy = SaltPolicy::subgoals(&mut agent, cells, 4);
    let records = evaluate(&mut policy, &opts, |_| {}).unwrap();
    for r in &records {
        assert_eq!(r.method, Method::Subgoals);
        assert_eq!(r.decision_log.len(), 4, "a decision every H steps: {r:?}");
        assert!(r.decision_log.iter().all(|d| d.notes.chose_goal_skills.is_some()), "{r:?}");
        let rate = r.plan_check.and_then(|c| c.goal_skills_rate).expect("the picks are checked");
        assert!((0.0..=1.0).contains(&rate) && r.final_distance.is_finite());
    }
}

/// The proposal (and CEM) compared with the oracle runs the same trials as alone (the
/// look-ahead does not move the agent) and records, for every decision, how far its skill lay
/// from the oracle's in the whitened space: 0 for the same skill, r for one moved by r prior
/// standard deviations in every dimension; and, with a skill basis, both skills' coordinates in
/// it (a skill built at coordinates c reads back as c) and their distance.
#[test]
fn skills_compared_with_the_oracle_run_the_same_trials() {
    use salt_planner::oracle::OracleSkills;
    use salt_planner::skill_basis::SkillBasis;
    use salt_planner::skill_geometry::{basis_coordinates, whitened_distance};
    use salt_sim::controller::Behaviour;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let mut agent = Agent::new(with_small_proposal(dir.path(), &ck, salt_shared::salt::ProposalInput::State), 1).unwrap();
    let (sd, zd) = (agent.model.cfg.state_dim, agent.model.cfg.skill_dim);
    let s = randn(sd, 3, 1.0);
    let a = randn(zd, 4, 1.0);
    assert_eq!(whitened_distance(&agent, &s, &a, &a), 0.0);
    let m = salt_planner::rollout::first_skills(&agent.model, agent.params(), &s.repeat(2), &[vec![0.0; zd], vec![1.0; zd]]);
    let b: Vec<f32> = a.iter().zip(m[1].iter().zip(&m[0])).map(|(a, (hi, lo))| a + 0.7 * (hi - lo)).collect();
    assert!((whitened_distance(&agent, &s, &a, &b) - 0.7).abs() < 1e-4);
    let (ds, _) = salt_shared::Dataset::read(&dir.path().join("pm.hdf5")).unwrap();
    let basis = SkillBasis::build(&agent, &ds, "pm.hdf5", 30, 3).unwrap();
    // The skill at coordinates c reads back as c.
    let (mu, sigma) = agent.prior_at(&s);
    let skill = |c: &[f32]| {
        let mut eps = vec![0.0f32; zd];
        basis.expand(c, &mut eps);
        eps.iter().zip(&mu).zip(&sigma).map(|((e, m), sd)| m + sd * e).collect::<Vec<f32>>()
    };
    for c in [[0.1f32, -0.2, 0.3], [0.6, 0.3, 0.8]] {
        let back = basis_coordinates(&agent, &s, &skill(&c), &basis);
        assert!(back.iter().zip(&c).all(|(b, c)| (b - c).abs() < 1e-3), "{back:?} for {c:?}");
    }

    let mut config = EnvConfig::preset("pointmaze-umaze").unwrap();
    config.max_episode_steps = 40;
    let opts = two_trials(config.clone(), true);
    // The proposal's skills, and CEM's, measured the same way.
    let cem = CemConfig { population: 16, iterations: 2, horizon: 3, ..CemConfig::default() };
    for method in [Method::Proposal, Method::Salt] {
        let alone = evaluate(&mut SaltPolicy::new(&mut agent, method, cem.clone()), &opts, |_| {}).unwrap();
        let mut compared = SaltPolicy::new(&mut agent, method, cem.clone())
            .compared_with_oracle(OracleSkills::new(Behaviour::Scripted, EnvModel::new(config.clone()).unwrap()), Some(basis.clone()));
        let records = evaluate(&mut compared, &opts, |_| {}).unwrap();
        for (r, a) in records.iter().zip(&alone) {
            assert_eq!(r.path, a.path, "{method}: looking ahead moved the agent");
            assert!(r.decision_log.iter().all(|d| d.notes.oracle_distance.is_some_and(|x| x.is_finite() && x > 0.0)), "{r:?}");
            assert!(a.decision_log.iter().all(|d| d.notes.oracle_distance.is_none()));
            assert!(r.decision_log.iter().all(|d| d.notes.oracle_basis_distance.is_some_and(|x| x.is_finite() && x > 0.0)), "{r:?}");
            assert!(r.plan_check.and_then(|c| c.oracle_distance).is_some() && r.plan_check.and_then(|c| c.oracle_basis_distance).is_some());
            // Both skills' coordinates, one per direction kept, and how they err.
            for d in &r.decision_log {
                let (e, o) = (d.notes.basis_coordinates.as_ref().unwrap(), d.notes.oracle_basis_coordinates.as_ref().unwrap());
                assert!(e.len() == 3 && o.len() == 3, "{d:?}");
                let d_from_coords = (e.iter().zip(o).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>() / 3.0).sqrt();
                assert!((d_from_coords - d.notes.oracle_basis_distance.unwrap()).abs() < 1e-6);
            }
            let b = r.plan_check.and_then(|c| c.basis_error).expect("the basis error is summed up");
            assert!(b.executed_rms > 0.0 && b.oracle_rms > 0.0 && b.cosine.abs() <= 1.0 && b.successive_error_cosine.abs() <= 1.0, "{b:?}");
        }
    }
}

/// With the filter's history cut every `w` steps, a decision's abstract state is the one a
/// filter started at the cut reads: the same as a fresh actor fed the observations from there.
/// By default the cut comes every training window. A decision is handed the normalised
/// observations beside the states.
#[test]
fn a_cut_history_reads_the_state_a_fresh_window_would() {
    use salt_shared::salt::{DecisionInputs, MpcActor, SkillSource};
    /// Decides zero skills, keeping the observations it was handed.
    #[derive(Default)]
    struct Zeros(Vec<f32>);
    impl SkillSource for Zeros {
        fn decide(&mut self, _t: usize, at: &DecisionInputs, skills: &mut [f32]) -> anyhow::Result<bool> {
            self.0 = at.obs.to_vec();
            skills.fill(0.0);
            Ok(true)
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let (o, a, n) = (ck.config.model.obs_dim, ck.config.model.act_dim, 2);
    let obs = randn(50 * n * o, 3, 1.0);
    let goals = vec![1.0f32; n * 2];
    let mut actions = vec![0.0f32; n * a];
    assert_eq!(ck.config.model.window(), 40);
    let (mut cut, mut whole, mut fresh, mut default) = (MpcActor::new(&ck, n), MpcActor::new(&ck, n), MpcActor::new(&ck, n), MpcActor::new(&ck, n));
    cut.cut_history_every(Some(20));
    whole.cut_history_every(None);
    for t in 0..50 {
        let ob = &obs[t * n * o..(t + 1) * n * o];
        cut.step(t, ob, &goals, &mut Zeros::default(), &mut actions).unwrap();
        whole.step(t, ob, &goals, &mut Zeros::default(), &mut actions).unwrap();
        let mut seen = Zeros::default();
        default.step(t, ob, &goals, &mut seen, &mut actions).unwrap();
        if t % 10 == 0 {
            let mut want = vec![0.0f32; n * o];
            (0..n).for_each(|i| ck.norm.obs(&ob[i * o..(i + 1) * o], &mut want[i * o..(i + 1) * o]));
            assert_eq!(seen.0, want, "a decision reads this step's normalised observations");
        }
        if (20..40).contains(&t) {
            fresh.step(t - 20, ob, &goals, &mut Zeros::default(), &mut actions).unwrap();
        }
        if t == 10 {
            assert_eq!(cut.states(), whole.states(), "before the cut both read the whole history");
        }
        if t == 30 {
            assert_eq!(cut.states(), fresh.states(), "after the cut, the history from the cut only");
            assert_ne!(cut.states(), whole.states(), "the whole history reads another state");
            assert_eq!(default.states(), whole.states(), "the default cuts first at K*H = 40");
        }
        if t == 40 {
            assert_ne!(default.states(), whole.states(), "the default cut at K*H = 40");
        }
    }
}

/// The proposal compared with the oracle collects every state it decides at while its trial
/// runs, labelled with the oracle's skill there; DAgger rounds drive it, collect those states
/// and fit it further on them.
#[test]
fn dagger_collects_the_proposals_states_with_the_oracles_skills_and_fits_on_them() {
    use salt_learner::fit::FitSchedule;
    use salt_learner::proposal_fit::{ProposalFitOptions, ProposalFitter};
    use salt_planner::oracle::OracleSkills;
    use salt_planner::proposal_dagger::{dagger, DaggerOptions, DaggerState};
    use salt_sim::controller::Behaviour;
    let dir = tempfile::tempdir().unwrap();
    let ck = Checkpoint::load(&small_checkpoint(dir.path())).unwrap();
    let with_proposal = with_small_proposal(dir.path(), &ck, salt_shared::salt::ProposalInput::State);
    let c = &ck.config.model;
    let (sd, gd, zd) = (c.state_dim, c.goal_dim, c.skill_dim);
    let mut config = EnvConfig::preset("pointmaze-umaze").unwrap();
    config.max_episode_steps = 40;
    let env = EnvModel::new(config.clone()).unwrap();
    let opts = two_trials(config.clone(), false);
    let mut agent = Agent::new(with_proposal, 1).unwrap();
    let mut policy = SaltPolicy::new(&mut agent, Method::Proposal, CemConfig::default())
        .compared_with_oracle(OracleSkills::new(Behaviour::Scripted, env), None)
        .collecting_visited();
    let records = evaluate(&mut policy, &opts, |_| {}).unwrap();
    let visited = policy.take_visited();
    let decisions: usize = records.iter().map(|r| r.decision_log.len()).sum();
    assert!(decisions > 0);
    assert_eq!(visited.rows(zd), decisions, "one row per decision of a running trial");
    assert_eq!(visited.inputs.len(), decisions * (sd + gd));
    assert!(visited.skills.iter().all(|x| x.is_finite()));
    assert!(policy.take_visited().inputs.is_empty(), "taken once");

    let (ds, _) = salt_shared::Dataset::read(&dir.path().join("pm.hdf5")).unwrap();
    let schedule = FitSchedule { steps: 20, lr: 1e-3, batch: 64, windows: 100, val_windows: 8, measurements: 2, seed: 0 };
    let fitter =
        ProposalFitter::new(&ck, &ds, "pm.hdf5", &ProposalFitOptions { schedule, hidden: 16, input: salt_shared::salt::ProposalInput::State })
            .unwrap();
    let (start, _) = fitter.fit(None, |_| {}).unwrap();
    let d = DaggerOptions { env: config, rounds: 2, trials: 2, seed: 100, batch_envs: 2, steps: 20, fraction: 0.5, filter_window: None, threads: 1 };
    let (mut rounds_measured, mut kept) = (vec![], vec![]);
    let fresh = DaggerState { proposal: start.clone(), visited: Default::default(), rounds_done: 0 };
    let (last, reports) = dagger(
        &fitter,
        fresh,
        &d,
        |_| {},
        |m| rounds_measured.push(m.round),
        |s| {
            kept.push(s.clone());
            Ok(())
        },
    )
    .unwrap();
    assert_eq!(reports.len(), 2);
    assert!(reports.iter().all(|r| r.new_rows > 0 && r.rollouts.trials == 2), "{reports:?}");
    assert_eq!((reports[0].rows, reports[1].rows), (reports[0].new_rows, reports[0].new_rows + reports[1].new_rows));
    assert_eq!(rounds_measured, vec![1, 1, 2, 2], "each round's fit measured before and after");
    assert_ne!(last.proposal.params, start.params, "the rounds fitted the proposal further");
    assert_eq!(last.rounds_done, 2);
    assert_eq!(kept.iter().map(|s| s.rounds_done).collect::<Vec<_>>(), vec![1, 2], "the state is handed out after every round");
    // Going on from the state after round 1 runs round 2 as the uninterrupted run did: the same
    // seeds from the same proposal give the same rollouts and labels.
    let (again, more) = dagger(&fitter, kept[0].clone(), &d, |_| {}, |_| {}, |_| Ok(())).unwrap();
    assert_eq!((more.len(), more[0].round, more[0].new_rows), (1, 2, reports[1].new_rows));
    assert_eq!(again.visited, last.visited);
    // A run whose rounds are all done does none.
    let (done, none) = dagger(&fitter, last.clone(), &d, |_| {}, |_| {}, |_| Ok(())).unwrap();
    assert!(none.is_empty() && done.proposal.params == last.proposal.params);
    let e = DaggerOptions { fraction: 0.0, ..d.clone() }.validate().unwrap_err().to_string();
    assert!(e.contains("--dagger-fraction"), "{e}");
    let e = DaggerOptions { filter_window: Some(0), ..d }.validate().unwrap_err().to_string();
    assert!(e.contains("--filter-window"), "{e}");
}
