//! What the fits of one network on a trained model's frozen encoders share (`salt probe fit-policy`,
//! `salt probe fit-score`, `salt probe fit-proposal`): the schedule's checks, the checkpoint's own windows of
//! the dataset, the encoders' posteriors of those windows, read once, and the Adam loop itself.

use anyhow::{bail, Result};
use salt_shared::dataset::Dataset;
use salt_shared::nn::adam::Adam;
use salt_shared::nn::dist::gaussian_log_lik;
use salt_shared::nn::mlp::GaussianMlpCache;
use salt_shared::salt::diagnose::posterior_means_pass;
use salt_shared::salt::model::Net;
use salt_shared::salt::{Checkpoint, SaltModel, Windows};

/// The checks every fit's schedule passes: Adam steps, rows per step, learning rate,
/// validation windows and measurements along the way.
pub fn check_schedule(steps: usize, batch: usize, lr: f32, val_windows: usize, measurements: usize) -> Result<()> {
    if !(1..=10_000_000).contains(&steps) || !(1..=1 << 20).contains(&batch) {
        bail!("--steps must be 1 to 10000000 and --batch 1 to 1048576, got {steps} and {batch}");
    }
    if !(lr.is_finite() && lr > 0.0 && lr < 1.0) {
        bail!("--lr must be in (0, 1), got {lr}");
    }
    if !(1..=1_000_000).contains(&val_windows) || !(2..=1000).contains(&measurements) {
        bail!("--val-windows must be 1 to 1000000 and --measurements 2 to 1000");
    }
    Ok(())
}

/// The schedule of a fit that reads a bounded number of training windows (`salt probe fit-score`,
/// `salt probe fit-proposal`).
#[derive(Clone, Debug)]
pub struct FitSchedule {
    pub steps: usize,
    pub lr: f32,
    /// Rows (segments) per Adam step; the EM step's batch of 100 windows has 400.
    pub batch: usize,
    /// Training windows whose posteriors are read (at most; the first of the checkpoint's).
    pub windows: usize,
    /// Validation windows measured (at most).
    pub val_windows: usize,
    /// Measurements along the way (the first before any step, the last after all).
    pub measurements: usize,
    pub seed: u64,
}

impl FitSchedule {
    pub fn validate(&self) -> Result<()> {
        check_schedule(self.steps, self.batch, self.lr, self.val_windows, self.measurements)?;
        if !(1..=10_000_000).contains(&self.windows) {
            bail!("--windows must be 1 to 10000000, got {}", self.windows);
        }
        Ok(())
    }
}

/// The checkpoint's own training and validation windows of `ds` (its split, stride and seed),
/// after checking that the dataset fits its model.
pub fn checkpoint_windows(ck: &Checkpoint, ds: &Dataset, source: &str) -> Result<Windows> {
    let cfg = &ck.config.model;
    if ds.obs_dim != cfg.obs_dim || ds.act_dim != cfg.act_dim {
        bail!(
            "{source}: observations of {} and actions of {} dims, the checkpoint's model takes {} and {}",
            ds.obs_dim,
            ds.act_dim,
            cfg.obs_dim,
            cfg.act_dim
        );
    }
    let tc = &ck.config.train;
    let windows = Windows::cut(ds, cfg, tc.window_stride, tc.val_fraction, tc.seed, source)?;
    if windows.val.is_empty() || windows.train.is_empty() {
        bail!(
            "{source}: the checkpoint's split leaves {} training and {} validation windows; a fit needs both",
            windows.train.len(),
            windows.val.len()
        );
    }
    Ok(windows)
}

/// Windows and their encoders' posteriors: the boundary states' means
/// (`[window][segment 0..=K][state]`) and the skills' means and, where asked for, standard
/// deviations (`[window][segment][skill]`; empty otherwise).
pub struct Posteriors {
    pub starts: Vec<usize>,
    pub states: Vec<f32>,
    pub skill_means: Vec<f32>,
    pub skill_stds: Vec<f32>,
}

/// Which parts of the skills' posteriors a reader keeps: the standard deviations are as large
/// as the means (about 118 MB for the AntMaze run's 28,800 windows), and only a fit that draws
/// skills from the posteriors needs them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SkillParts {
    Means,
    MeansAndStds,
}

pub fn read_posteriors(model: &SaltModel, ck: &Checkpoint, ds: &Dataset, windows: &Windows, starts: &[usize], parts: SkillParts) -> Posteriors {
    let (k, zd, sd) = (model.cfg.segments, model.cfg.skill_dim, model.cfg.state_dim);
    let keep_stds = parts == SkillParts::MeansAndStds;
    let mut p = Posteriors {
        starts: starts.to_vec(),
        states: Vec::with_capacity(starts.len() * (k + 1) * sd),
        skill_means: Vec::with_capacity(starts.len() * k * zd),
        skill_stds: Vec::with_capacity(if keep_stds { starts.len() * k * zd } else { 0 }),
    };
    posterior_means_pass(model, &ck.params, &ck.norm, ds, windows, starts, |batch, w| {
        // The workspace lays both out `[segment][window][..]`.
        let (b, s, z, zs) = (batch.size, w.boundary_states(), w.skills(), w.skill_stds());
        for bi in 0..b {
            for ki in 0..=k {
                p.states.extend_from_slice(&s[(ki * b + bi) * sd..(ki * b + bi + 1) * sd]);
            }
            for ki in 0..k {
                let r = (ki * b + bi) * zd..(ki * b + bi + 1) * zd;
                p.skill_means.extend_from_slice(&z[r.clone()]);
                if keep_stds {
                    p.skill_stds.extend_from_slice(&zs[r]);
                }
            }
        }
    });
    p
}

/// The loop every fit runs: `steps` Adam steps (learning rate `lr`) that raise the Gaussian
/// log-likelihood under `net` of the targets `batch` writes (it fills the input rows and their
/// targets and returns the row count), only `net`'s block of `params` moving. `measure` runs
/// before the first step, every `steps / (measurements - 1)` steps and after the last; each
/// measurement goes to `on_measure` and into the returned curve. A non-finite log-likelihood
/// stops the fit with an error naming `what` was fitted.
#[allow(clippy::too_many_arguments)]
pub fn fit_by_log_lik<M>(
    net: &Net,
    params: &mut [f32],
    steps: usize,
    measurements: usize,
    lr: f32,
    what: &str,
    mut batch: impl FnMut(&mut Vec<f32>, &mut Vec<f32>) -> usize,
    measure: impl Fn(&[f32], usize) -> M,
    mut on_measure: impl FnMut(&M),
) -> Result<Vec<M>> {
    let block = net.block.clone();
    let every = steps.div_ceil(measurements - 1).max(1);
    let mut curve = vec![measure(params, 0)];
    on_measure(&curve[0]);
    let mut adam = Adam::new(block.len(), 1);
    let (mut grads, mut cache) = (vec![0.0f32; block.len()], GaussianMlpCache::default());
    let (mut input, mut target, mut dm, mut dstd) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for step in 1..=steps {
        let rows = batch(&mut input, &mut target);
        let p = &params[block.clone()];
        net.mlp.forward(p, &input, rows, &mut cache);
        dm.clear();
        dm.resize(target.len(), 0.0);
        dstd.clear();
        dstd.resize(target.len(), 0.0);
        let ll = gaussian_log_lik(&target, &cache.head.mean, &cache.head.std, -1.0 / rows as f32, &mut dm, &mut dstd);
        if !ll.is_finite() {
            bail!("fitting {what} diverged at step {step}; lower --lr");
        }
        grads.fill(0.0);
        net.mlp.backward(p, &mut grads, &mut cache, &dm, &mut dstd, None);
        adam.step(0, 0..block.len(), &mut params[block.clone()], &grads, lr);
        if step % every == 0 || step == steps {
            let m = measure(params, step);
            on_measure(&m);
            curve.push(m);
        }
    }
    Ok(curve)
}
