//! `salt probe fit-score`: the segment score model refitted with relabelled goals, every other tensor
//! of the checkpoint unchanged.
//!
//! Why: in EM the score model learns at the model's rate (the paper's 5e-5), and ranking skills
//! is all a planner asks of it (`salt probe eval --method choice` measures that ranking). The ELBO's
//! score term also sees each window only with the goal its data was collected for, which the
//! behaviour policy always heads for; here each row's goal is by default a position drawn from
//! the dataset (`--goals own` keeps the ELBO's), and its target the negative distance (the
//! checkpoint's score metric) from where the segment ended to that goal, so that every skill is
//! seen leading towards some goals and away from others. Measured on the AntMaze paper run, the
//! fitting is what mattered: the refit on the windows' own goals ranked the data's skills as
//! well (docs/behaviour-policy.md). The inputs are the ELBO's: the boundary state S_k (its
//! posterior mean, as the planner's filter gives it), the skill z_k drawn from its posterior,
//! and the goal. With the encoders frozen their posteriors are read once. The distance may also
//! change, from the straight one to the one through the maze's free space (`--score-target
//! maze`), which a skill that walks round a wall towards the goal shortens.

use crate::fit::{checkpoint_windows, fit_by_log_lik, read_posteriors, FitSchedule, Posteriors, SkillParts};
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use salt_shared::dataset::Dataset;
use salt_shared::nn::dist::gaussian_log_lik;
use salt_shared::nn::mlp::GaussianMlpCache;
use salt_shared::salt::{Checkpoint, SaltModel, ScoreMetric, ScoreTarget};

#[derive(Clone, Debug)]
pub struct ScoreFitOptions {
    pub schedule: FitSchedule,
    /// The distance the new targets measure (None: the checkpoint's own); the refitted
    /// checkpoint records it, so the planner's checks measure the same.
    pub score_target: Option<ScoreTarget>,
    /// The training rows' goals: drawn from the data's positions (the refit's point), or each
    /// window's own (the ELBO's rows: the control that refits without relabelling).
    pub goals: FitGoals,
}

/// Where a refit's training goals come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum FitGoals {
    /// A position drawn from the dataset for every row.
    #[default]
    Drawn,
    /// The goal the window's data was collected for, as in the ELBO.
    Own,
}

impl std::str::FromStr for FitGoals {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "drawn" => Ok(FitGoals::Drawn),
            "own" => Ok(FitGoals::Own),
            _ => Err(format!("'{s}': expected drawn or own")),
        }
    }
}

impl ScoreFitOptions {
    pub fn validate(&self) -> Result<()> {
        self.schedule.validate()
    }
}

/// The score model on the validation segments after `step` Adam steps.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct ScoreMeasurement {
    pub step: usize,
    /// Mean absolute error of the predicted distance (metres) with goals drawn from the data,
    /// the same draw at every measurement.
    pub relabelled_mae_m: f64,
    /// Log-likelihood of the target per segment, with those goals.
    pub relabelled_log_lik: f64,
    /// Mean absolute error with each window's own goal (the ELBO's rows).
    pub own_goal_mae_m: f64,
}

/// One row: window, segment, raw goal.
type Row = (usize, usize, [f32; 2]);

/// Refit `ck`'s score model on `ds` (the dataset it was trained on); `on_measure` sees each
/// measurement as it is made. Returns the checkpoint with the refitted score model (without
/// Adam moments) and the measurements.
pub fn fit_score(
    ck: &Checkpoint,
    ds: &Dataset,
    source: &str,
    opts: &ScoreFitOptions,
    on_measure: impl FnMut(&ScoreMeasurement),
) -> Result<(Checkpoint, Vec<ScoreMeasurement>)> {
    opts.validate()?;
    let windows = checkpoint_windows(ck, ds, source)?;
    let model = SaltModel::new(&ck.config.model);
    let cfg = &model.cfg;
    if cfg.goal_dim != 2 {
        bail!("{source}: goals drawn from the data's positions are 2-D (x, y); the checkpoint's model has goal_dim {}", cfg.goal_dim);
    }
    let train_starts: Vec<usize> = windows.train.iter().copied().take(opts.schedule.windows).collect();
    let train = read_posteriors(&model, ck, ds, &windows, &train_starts, SkillParts::MeansAndStds);
    let val_starts: Vec<usize> = windows.val.iter().copied().take(opts.schedule.val_windows).collect();
    let val = read_posteriors(&model, ck, ds, &windows, &val_starts, SkillParts::MeansAndStds);
    let (k, sd, zd) = (cfg.segments, cfg.state_dim, cfg.skill_dim);
    let width = sd + zd + 2;
    let mut norm = ck.norm.clone();
    if let Some(target) = opts.score_target {
        norm.score_metric = ScoreMetric::for_dataset(target, ds, source)?;
    }
    let norm = &norm;
    let position = |i: usize| -> [f32; 2] {
        let o = ds.observation(i);
        [o[0], o[1]]
    };
    let drawn_goal = |rng: &mut rand_chacha::ChaCha8Rng| position(rng.random_range(0..ds.len()));
    // Row r: the segment's boundary state, its skill (drawn with `noise`, or at its mean), the
    // goal; the target is the normalised score at the segment's end.
    let fill = |set: &Posteriors, rows: &[Row], noise: Option<&mut rand_chacha::ChaCha8Rng>, input: &mut Vec<f32>, target: &mut Vec<f32>| {
        input.resize(rows.len() * width, 0.0);
        target.resize(rows.len(), 0.0);
        let mut noise = noise;
        for (r, &(w, ki, goal)) in rows.iter().enumerate() {
            let dst = &mut input[r * width..(r + 1) * width];
            dst[..sd].copy_from_slice(&set.states[(w * (k + 1) + ki) * sd..(w * (k + 1) + ki + 1) * sd]);
            let z = (w * k + ki) * zd;
            let (means, stds) = (&set.skill_means[z..z + zd], &set.skill_stds[z..z + zd]);
            match noise.as_deref_mut() {
                Some(rng) => {
                    for ((d, &m), &s) in dst[sd..sd + zd].iter_mut().zip(means).zip(stds) {
                        *d = m + s * rng.sample::<f32, _>(StandardNormal);
                    }
                }
                None => dst[sd..sd + zd].copy_from_slice(means),
            }
            norm.goal(&goal, &mut dst[sd + zd..]);
            target[r] = norm.score(&position(set.starts[w] + (ki + 1) * cfg.segment_len), &goal);
        }
    };
    let mut val_rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.schedule.seed ^ 0x9a1);
    let val_segments: Vec<(usize, usize)> = (0..val.starts.len()).flat_map(|w| (0..k).map(move |ki| (w, ki))).collect();
    let val_relabelled: Vec<Row> = val_segments.iter().map(|&(w, ki)| (w, ki, drawn_goal(&mut val_rng))).collect();
    let own_goal = |start: usize| -> [f32; 2] {
        let g = windows.goal(ds, start, 2);
        [g[0], g[1]]
    };
    let val_own: Vec<Row> = val_segments.iter().map(|&(w, ki)| (w, ki, own_goal(val.starts[w]))).collect();
    let block = model.score.block.clone();
    let scale = norm.score_scale as f64;
    // Mean absolute error (metres) and log-likelihood per row of the score model on `rows`.
    let errors = |params: &[f32], rows: &[Row]| -> (f64, f64) {
        let (mut input, mut target, mut c) = (Vec::new(), Vec::new(), GaussianMlpCache::default());
        let (mut abs, mut ll) = (0.0f64, 0.0f64);
        for chunk in rows.chunks(4096) {
            fill(&val, chunk, None, &mut input, &mut target);
            model.score.mlp.forward(&params[block.clone()], &input, chunk.len(), &mut c);
            abs += target.iter().zip(&c.head.mean).map(|(t, m)| ((t - m) as f64).abs()).sum::<f64>();
            let (mut g1, mut g2) = (vec![0.0f32; chunk.len()], vec![0.0f32; chunk.len()]);
            ll += gaussian_log_lik(&target, &c.head.mean, &c.head.std, 0.0, &mut g1, &mut g2);
        }
        (abs * scale / rows.len() as f64, ll / rows.len() as f64)
    };
    let measure = |params: &[f32], step: usize| -> ScoreMeasurement {
        let (relabelled_mae_m, relabelled_log_lik) = errors(params, &val_relabelled);
        ScoreMeasurement { step, relabelled_mae_m, relabelled_log_lik, own_goal_mae_m: errors(params, &val_own).0 }
    };
    let mut params = ck.params.clone();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.schedule.seed);
    let mut noise = rand_chacha::ChaCha8Rng::seed_from_u64(opts.schedule.seed ^ 0x5ca1e);
    let mut rows: Vec<Row> = vec![(0, 0, [0.0; 2]); opts.schedule.batch];
    let batch = |input: &mut Vec<f32>, target: &mut Vec<f32>| {
        for r in rows.iter_mut() {
            let w = rng.random_range(0..train.starts.len());
            let goal = match opts.goals {
                FitGoals::Drawn => drawn_goal(&mut rng),
                FitGoals::Own => own_goal(train.starts[w]),
            };
            *r = (w, rng.random_range(0..k), goal);
        }
        fill(&train, &rows, Some(&mut noise), input, target);
        rows.len()
    };
    let curve = fit_by_log_lik(
        &model.score,
        &mut params,
        opts.schedule.steps,
        opts.schedule.measurements,
        opts.schedule.lr,
        "the score model",
        batch,
        measure,
        on_measure,
    )?;
    let mut out = ck.clone();
    out.adam = None;
    out.params = params;
    out.norm = norm.clone();
    Ok((out, curve))
}
