//! `salt probe fit-policy`: the low-level policy fitted to the skills a trained model's encoder reads
//! off the data, everything else of the checkpoint unchanged.
//!
//! The objective is the M-step's policy term, log pi(a_t | o_t, z_k), with z_k drawn from the
//! skill encoder's posterior for the window's segment k (at the posterior mean of the abstract
//! state), over the checkpoint's own training windows (its split, stride and seed); the
//! validation windows measure it at the posterior means, as `--method oracle` executes them. Why: in EM the policy moves
//! with the model's learning rate (the paper's 5e-5) and only as far as the epochs allow, while
//! `salt probe eval --method oracle` measures whether it can carry out the data's skills at all. With
//! the encoders frozen the skills are computed once, and the policy alone trains in seconds per
//! thousand steps.

use crate::fit::{check_schedule, checkpoint_windows, fit_by_log_lik, read_posteriors, Posteriors, SkillParts};
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use salt_shared::dataset::Dataset;
use salt_shared::nn::dist::gaussian_log_lik;
use salt_shared::nn::mlp::GaussianMlpCache;
use salt_shared::salt::{Checkpoint, SaltModel};

#[derive(Clone, Debug)]
pub struct PolicyFitOptions {
    pub steps: usize,
    pub lr: f32,
    /// Rows (time steps) per Adam step; the EM step's batch of 100 windows of 40 steps is 4,000.
    pub batch: usize,
    /// Validation windows measured (at most; the checkpoint's split has more).
    pub val_windows: usize,
    /// Measurements along the way (the first before any step, the last after all).
    pub measurements: usize,
    pub seed: u64,
    /// A new policy of this width (two hidden layers), trained from a fresh initialisation,
    /// instead of the checkpoint's own policy trained on.
    pub policy_hidden: Option<usize>,
}

impl PolicyFitOptions {
    pub fn validate(&self) -> Result<()> {
        check_schedule(self.steps, self.batch, self.lr, self.val_windows, self.measurements)?;
        if self.policy_hidden.is_some_and(|w| !(1..=salt_shared::salt::config::MAX_WIDTH).contains(&w)) {
            bail!("--policy-hidden must be 1 to {}", salt_shared::salt::config::MAX_WIDTH);
        }
        Ok(())
    }
}

/// The policy on the validation windows after `step` Adam steps.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct PolicyMeasurement {
    pub step: usize,
    /// Mean squared error of the mean action, per action entry (the training metrics'
    /// `val_action_mse`).
    pub val_action_mse: f64,
    /// Log-likelihood of the recorded action, per time step.
    pub val_log_lik: f64,
}

/// Fit `ck`'s policy on `ds` (the dataset it was trained on); `on_measure` sees each
/// measurement as it is made. Returns the checkpoint with the fitted policy (without Adam
/// moments: the rest of the model was not trained here) and the measurements.
pub fn fit_policy(
    ck: &Checkpoint,
    ds: &Dataset,
    source: &str,
    opts: &PolicyFitOptions,
    on_measure: impl FnMut(&PolicyMeasurement),
) -> Result<(Checkpoint, Vec<PolicyMeasurement>)> {
    opts.validate()?;
    let windows = checkpoint_windows(ck, ds, source)?;
    let cfg = &ck.config.model;
    let encoders = SaltModel::new(cfg);
    let train = read_posteriors(&encoders, ck, ds, &windows, &windows.train, SkillParts::MeansAndStds);
    let val_starts: Vec<usize> = windows.val.iter().copied().take(opts.val_windows).collect();
    let val = read_posteriors(&encoders, ck, ds, &windows, &val_starts, SkillParts::Means);
    // With a new width, every tensor but the policy's is carried over by name.
    let mut out = ck.clone();
    out.adam = None;
    if let Some(width) = opts.policy_hidden {
        out.config.model.policy_hidden = Some(width);
        let wider = SaltModel::new(&out.config.model);
        let mut params = wider.layout.init(opts.seed);
        for e in wider.layout.entries.iter().filter(|e| !e.name.starts_with("policy.")) {
            let old = encoders.layout.find(&e.name).expect("only the policy's tensors differ");
            params[e.range()].copy_from_slice(&ck.params[old.range()]);
        }
        out.params = params;
    }
    let model = SaltModel::new(&out.config.model);
    let cfg = &out.config.model;
    let (o, a, zd, hh, t) = (cfg.obs_dim, cfg.act_dim, cfg.skill_dim, cfg.segment_len, cfg.window());
    let (k, pw) = (cfg.segments, cfg.obs_dim + cfg.skill_dim);
    let block = model.policy.block.clone();
    let mut params = out.params.clone();
    // Row r of a batch: window `w`, step `ti` (skill of segment ti / H), the skill drawn with
    // `noise` (the M-step's reparameterised sample) or at its mean (None).
    let fill =
        |set: &Posteriors, rows: &[(usize, usize)], noise: Option<&mut rand_chacha::ChaCha8Rng>, input: &mut Vec<f32>, target: &mut Vec<f32>| {
            input.resize(rows.len() * pw, 0.0);
            target.resize(rows.len() * a, 0.0);
            let mut noise = noise;
            for (r, &(w, ti)) in rows.iter().enumerate() {
                let i = set.starts[w] + ti;
                ck.norm.obs(ds.observation(i), &mut input[r * pw..r * pw + o]);
                let z = (w * k + ti / hh) * zd;
                let dst = &mut input[r * pw + o..(r + 1) * pw];
                match noise.as_deref_mut() {
                    Some(rng) => {
                        for ((d, &m), &s) in dst.iter_mut().zip(&set.skill_means[z..z + zd]).zip(&set.skill_stds[z..z + zd]) {
                            *d = m + s * rng.sample::<f32, _>(StandardNormal);
                        }
                    }
                    None => dst.copy_from_slice(&set.skill_means[z..z + zd]),
                }
                target[r * a..(r + 1) * a].copy_from_slice(ds.action(i));
            }
        };
    let val_rows: Vec<(usize, usize)> = (0..val.starts.len()).flat_map(|w| (0..t).map(move |ti| (w, ti))).collect();
    let measure = |params: &[f32], step: usize| -> PolicyMeasurement {
        let (mut se, mut ll, mut n) = (0.0f64, 0.0f64, 0usize);
        let (mut vin, mut vt) = (Vec::new(), Vec::new());
        let mut c = GaussianMlpCache::default();
        for rows in val_rows.chunks(4096) {
            fill(&val, rows, None, &mut vin, &mut vt);
            model.policy.mlp.forward(&params[block.clone()], &vin, rows.len(), &mut c);
            let (mut g1, mut g2) = (vec![0.0f32; rows.len() * a], vec![0.0f32; rows.len() * a]);
            ll += gaussian_log_lik(&vt, &c.head.mean, &c.head.std, 0.0, &mut g1, &mut g2);
            se += vt.iter().zip(&c.head.mean).map(|(x, m)| ((x - m) as f64).powi(2)).sum::<f64>();
            n += rows.len();
        }
        PolicyMeasurement { step, val_action_mse: se / (n * a) as f64, val_log_lik: ll / n as f64 }
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    let mut noise = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5ca1e);
    let mut rows = vec![(0usize, 0usize); opts.batch];
    let batch = |input: &mut Vec<f32>, target: &mut Vec<f32>| {
        for r in rows.iter_mut() {
            *r = (rng.random_range(0..train.starts.len()), rng.random_range(0..t));
        }
        fill(&train, &rows, Some(&mut noise), input, target);
        rows.len()
    };
    let curve = fit_by_log_lik(&model.policy, &mut params, opts.steps, opts.measurements, opts.lr, "the policy", batch, measure, on_measure)?;
    out.params = params;
    Ok((out, curve))
}
