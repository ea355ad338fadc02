//! CEM: finds a known optimum in the whitened space, elite selection and refit are exact, seeded,
//! and batched planning equals one-by-one planning.

use salt_planner::cem::{optimise, project_rms, refit, rms, top_k, CemConfig, CemWorkspace, Execute, Objective, PlanScore};
use salt_planner::rollout::SaltObjective;
use salt_shared::nn::testdata::randn;
use salt_shared::salt::{SaltConfig, SaltModel};

/// score = -|eps - target_p|^2 per problem p.
struct Quadratic {
    targets: Vec<Vec<f32>>,
    dim: usize,
}

impl Objective for Quadratic {
    fn evaluate(&mut self, eps: &[f32], population: usize, scores: &mut [f32]) {
        let w = self.targets[0].len();
        for (r, s) in scores.iter_mut().enumerate() {
            let t = &self.targets[r / population];
            *s = -eps[r * w..(r + 1) * w].iter().zip(t).map(|(e, t)| (e - t).powi(2)).sum::<f32>();
        }
    }
    fn dim(&self) -> usize {
        self.dim
    }
    fn problems(&self) -> usize {
        self.targets.len()
    }
}

#[test]
fn cem_finds_the_optimum_of_a_quadratic() {
    let cfg = CemConfig { population: 64, elite_fraction: 0.25, iterations: 40, horizon: 3, min_std: 1e-3, ..CemConfig::default() };
    let target: Vec<f32> = (0..6).map(|i| 0.5 * i as f32 - 1.2).collect();
    let mut obj = Quadratic { targets: vec![target.clone()], dim: 2 };
    let plans = optimise(&cfg, &mut obj, &[7], None, &mut CemWorkspace::default());
    for (m, t) in plans[0].mean.iter().zip(&target) {
        assert!((m - t).abs() < 0.02, "mean {:?} vs target {target:?}", plans[0].mean);
    }
    assert!(plans[0].best_score > -1e-2);
}

/// Records the candidates it scored, to check which one a plan picked.
struct Recording {
    inner: Quadratic,
    seen: Vec<(Vec<f32>, f32)>,
}

impl Objective for Recording {
    fn evaluate(&mut self, eps: &[f32], population: usize, scores: &mut [f32]) {
        self.inner.evaluate(eps, population, scores);
        let w = eps.len() / scores.len();
        self.seen = scores.iter().enumerate().map(|(r, &s)| (eps[r * w..(r + 1) * w].to_vec(), s)).collect();
    }
    fn dim(&self) -> usize {
        self.inner.dim
    }
    fn problems(&self) -> usize {
        1
    }
}

/// One iteration executing the best candidate is random shooting: the executed sequence is the
/// highest-scoring of the prior draws (a typical draw, RMS about 1), whereas the refitted mean of
/// the elites shrinks toward zero.
#[test]
fn executing_the_best_candidate_is_random_shooting() {
    let (dim, horizon) = (32, 4);
    let cfg = CemConfig { population: 50, iterations: 1, horizon, execute: Execute::Best, ..CemConfig::default() };
    let mut obj = Recording { inner: Quadratic { targets: vec![vec![0.3; dim * horizon]], dim }, seen: vec![] };
    let plan = &optimise(&cfg, &mut obj, &[5], None, &mut CemWorkspace::default())[0];
    let (best, score) = obj.seen.iter().max_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
    assert_eq!(plan.executed(Execute::Best), &best[..]);
    assert_eq!(plan.best_score, *score);
    assert_eq!(plan.executed(Execute::Mean), &plan.mean[..]);
    let (r_best, r_mean) = (rms(plan.executed(Execute::Best)), rms(&plan.mean));
    assert!((0.8..1.2).contains(&r_best) && r_mean < 0.4, "RMS of the best draw {r_best}, of the elites' mean {r_mean}");
    assert_eq!("best".parse::<Execute>(), Ok(Execute::Best));
    assert!("median".parse::<Execute>().is_err());
}

/// With the trust region, a target outside the sphere is approached along its direction and the
/// plan stops on the sphere; skills inside it are left alone.
#[test]
fn the_skill_trust_region_keeps_plans_on_the_sphere() {
    let mut e = vec![3.0f32, -3.0, 3.0, -3.0];
    project_rms(&mut e, 1.5);
    assert_eq!(e, vec![1.5, -1.5, 1.5, -1.5]);
    let mut inside = vec![0.5f32, -1.0, 0.2, 0.0];
    project_rms(&mut inside, 1.5);
    assert_eq!(inside, vec![0.5, -1.0, 0.2, 0.0]);

    // Skill 0's target has RMS 2 (outside), skill 1's RMS 0.5 (inside).
    let target = vec![2.0f32, -2.0, 0.5, -0.5];
    let cfg = CemConfig {
        population: 64,
        elite_fraction: 0.25,
        iterations: 60,
        horizon: 2,
        min_std: 1e-3,
        max_skill_rms: Some(1.0),
        ..CemConfig::default()
    };
    let mut obj = Quadratic { targets: vec![target], dim: 2 };
    let plan = &optimise(&cfg, &mut obj, &[3], None, &mut CemWorkspace::default())[0];
    let want = [1.0f32, -1.0, 0.5, -0.5];
    for (m, w) in plan.mean.iter().zip(&want) {
        assert!((m - w).abs() < 0.03, "mean {:?}, want {want:?}", plan.mean);
    }
    for skill in plan.best.chunks(2) {
        let rms = (skill.iter().map(|x| x * x).sum::<f32>() / 2.0).sqrt();
        assert!(rms <= 1.0 + 1e-5, "best candidate's skill {skill:?} lies outside the sphere");
    }
}

#[test]
fn elite_selection_and_refit_are_exact() {
    let scores = [0.1f32, 3.0, -2.0, 3.0, 1.0];
    let mut idx = vec![];
    top_k(&scores, 3, &mut idx);
    assert_eq!(idx, vec![1, 3, 4]);
    // Candidates of width 2; elites 1, 3, 4.
    let cands = [0.0f32, 0.0, 1.0, 2.0, 9.0, 9.0, 3.0, 2.0, 2.0, 5.0];
    let (mut mean, mut std) = (vec![0.0; 2], vec![0.0; 2]);
    refit(&cands, 2, &idx, (1e-3, false), &mut mean, &mut std);
    assert_eq!(mean, vec![2.0, 3.0]);
    let sd0 = ((1.0f32 + 1.0 + 0.0) / 3.0).sqrt();
    let sd1 = ((1.0f32 + 1.0 + 4.0) / 3.0).sqrt();
    assert!((std[0] - sd0).abs() < 1e-6 && (std[1] - sd1).abs() < 1e-6);
    // The sample estimator (OPOSM's torch.std) divides by n - 1.
    refit(&cands, 2, &idx, (0.0, true), &mut mean, &mut std);
    assert!((std[0] - (2.0f32 / 2.0).sqrt()).abs() < 1e-6 && (std[1] - (6.0f32 / 2.0).sqrt()).abs() < 1e-6, "{std:?}");
    // The floor applies when elites coincide.
    refit(&cands, 2, &[1, 1], (0.05, false), &mut mean, &mut std);
    assert_eq!(std, vec![0.05, 0.05]);
}

fn salt_setup() -> (SaltModel, Vec<f32>, Vec<f32>, rayon::ThreadPool) {
    let mut cfg = SaltConfig::preset("tiny").unwrap().model;
    cfg.obs_dim = 4;
    cfg.act_dim = 2;
    let model = SaltModel::new(&cfg);
    let params = model.layout.init(3);
    let packed = salt_shared::nn::params::packed_matrices(&model.layout, &params);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    (model, params, packed, pool)
}

#[test]
fn same_seed_same_plan_and_batched_equals_one_by_one() {
    let (model, params, packed, pool) = salt_setup();
    let cfg = CemConfig { population: 20, iterations: 5, horizon: 4, ..CemConfig::default() };
    let sd = model.cfg.state_dim;
    let s0 = randn(3 * sd, 1, 1.0);
    let goals = randn(3 * 2, 2, 1.0);
    let seeds = [11u64, 12, 13];
    let run = |s: Vec<f32>, g: Vec<f32>, seeds: &[u64]| {
        let mut obj = SaltObjective::new(&model, &params, &packed, None, s, g, cfg.horizon, &pool);
        optimise(&cfg, &mut obj, seeds, None, &mut CemWorkspace::default())
    };
    let batched = run(s0.clone(), goals.clone(), &seeds);
    assert_eq!(batched, run(s0.clone(), goals.clone(), &seeds), "same seeds, same plans");
    assert_ne!(batched[0], run(s0.clone(), goals.clone(), &[99, 12, 13])[0]);
    for p in 0..3 {
        let alone = run(s0[p * sd..(p + 1) * sd].to_vec(), goals[p * 2..(p + 1) * 2].to_vec(), &seeds[p..p + 1]);
        let (a, b) = (&alone[0], &batched[p]);
        let diff = a.mean.iter().zip(&b.mean).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(diff < 1e-4, "problem {p}: plan alone differs from the batched plan by {diff}");
        assert!((a.best_score - b.best_score).abs() < 1e-4);
    }
}

/// The first iteration samples with the configured spread around its start: with every
/// candidate an elite, the refitted spread after one iteration is that of the draws.
#[test]
fn the_first_iteration_samples_with_the_start_spread() {
    for start_std in [0.2f32, 1.0] {
        let cfg = CemConfig { population: 4000, elite_fraction: 1.0, iterations: 1, horizon: 2, min_std: 1e-6, start_std, ..CemConfig::default() };
        let mut obj = Quadratic { targets: vec![vec![0.0; 4]], dim: 2 };
        let plan = &optimise(&cfg, &mut obj, &[7], Some(&[vec![0.5, -0.5, 1.0, 0.0]]), &mut CemWorkspace::default())[0];
        for (s, m) in plan.std.iter().zip(&plan.mean) {
            assert!((s - start_std).abs() < 0.05 * start_std, "spread {s}, asked {start_std}");
            assert!(m.is_finite());
        }
        assert!((plan.mean[0] - 0.5).abs() < 0.05 * start_std.max(0.2), "mean {:?}", plan.mean);
    }
}

/// CEM improves its objective: on SALT's rollout objective (sum or best segment score), the
/// final plan's mean scores higher than the first iteration's mean, the prior's (eps = 0), for
/// every problem.
#[test]
fn the_final_plan_scores_better_than_the_first_iterations_mean() {
    let (model, params, packed, pool) = salt_setup();
    let sd = model.cfg.state_dim;
    let (s0, goals) = (randn(4 * sd, 5, 1.0), randn(4 * 2, 6, 1.0));
    for plan_score in [PlanScore::Sum, PlanScore::Best] {
        let cfg = CemConfig { population: 64, iterations: 10, horizon: 3, plan_score, ..CemConfig::default() };
        let mut obj = SaltObjective::new(&model, &params, &packed, None, s0.clone(), goals.clone(), cfg.horizon, &pool).with_plan_score(plan_score);
        let plans = optimise(&cfg, &mut obj, &[1, 2, 3, 4], None, &mut CemWorkspace::default());
        let width = cfg.horizon * model.cfg.skill_dim;
        // Each problem's mean, and the first iteration's (zeros), scored as one candidate each.
        let mut score = |means: &[f32]| {
            let mut s = vec![0.0; 4];
            obj.evaluate(means, 1, &mut s);
            s
        };
        let finals = score(&plans.iter().flat_map(|p| p.mean.clone()).collect::<Vec<_>>());
        let starts = score(&vec![0.0; 4 * width]);
        for p in 0..4 {
            assert!(finals[p] > starts[p], "{plan_score:?} problem {p}: final mean scores {} against the start's {}", finals[p], starts[p]);
        }
    }
}
