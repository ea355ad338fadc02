//! `salt fit-proposal`: a goal-conditioned skill proposal q(z | S, g) added to a trained
//! checkpoint, fitted to the skills its frozen encoders read off the data; every other tensor
//! is carried over unchanged.
//!
//! Why: the paper's planner searches the prior's whole whitened space, where the skills that
//! tell segments apart (the posterior means) are a small shift inside as much noise as the prior
//! holds (`salt inspect`'s `skill_prior_eps_rms` against `skill_prior_draw_eps_rms`), and on
//! AntMaze CEM finds the plans the score model overrates before it finds them. The proposal
//! maps a boundary state and the goal the data was heading for to the skill the encoder read
//! there: behaviour cloning in skill space, on SALT's abstract states, executed by SALT's
//! low-level policy (`salt eval --method proposal`). It is beyond the paper's protocol.
//!
//! The inputs are S_k at its posterior mean (as the planner's filter gives it) and the goal the
//! data was heading for at the segment's start, normalised as the score model's; the target is
//! z_k's posterior mean, the skill the oracle executes.

use crate::fit::{checkpoint_windows, fit_by_log_lik, read_posteriors, FitSchedule, Posteriors, SkillParts};
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use salt_shared::dataset::Dataset;
use salt_shared::nn::dist::gaussian_log_lik;
use salt_shared::nn::mlp::GaussianMlpCache;
use salt_shared::salt::{Checkpoint, ProposalInput, SaltModel};

#[derive(Clone, Debug)]
pub struct ProposalFitOptions {
    pub schedule: FitSchedule,
    /// Width of the proposal's two hidden layers.
    pub hidden: usize,
    /// What it reads besides the goal: the boundary state (what planning sees) or the
    /// observation there (what the state summarises: the control for the state abstraction).
    pub input: ProposalInput,
}

impl ProposalFitOptions {
    pub fn validate(&self) -> Result<()> {
        self.schedule.validate()?;
        if !(1..=salt_shared::salt::config::MAX_WIDTH).contains(&self.hidden) {
            bail!("--hidden must be 1 to {}, got {}", salt_shared::salt::config::MAX_WIDTH, self.hidden);
        }
        Ok(())
    }
}

/// The proposal on the validation segments after `step` Adam steps.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct ProposalMeasurement {
    pub step: usize,
    /// Log-likelihood per segment of the encoder's skill (its posterior mean) under the proposal.
    pub val_log_lik: f64,
    /// RMS of the proposal mean's error in the prior's whitened space, (mu_q - z) / sigma(S):
    /// how far from the data's skill a plan that starts there is, in the units CEM searches.
    pub whitened_error_rms: f64,
    /// The same for the prior's mean, the skill the proposal should improve on (the data's
    /// skills' own `skill_prior_eps_rms`).
    pub prior_mean_error_rms: f64,
}

/// Add a proposal of `opts.hidden` width to `ck` and fit it on `ds` (the dataset `ck` was
/// trained on); `on_measure` sees each measurement as it is made. Returns the checkpoint with
/// the proposal (without Adam moments) and the measurements. A proposal `ck` already has is
/// replaced by a new one.
pub fn fit_proposal(
    ck: &Checkpoint,
    ds: &Dataset,
    source: &str,
    opts: &ProposalFitOptions,
    on_measure: impl FnMut(&ProposalMeasurement),
) -> Result<(Checkpoint, Vec<ProposalMeasurement>)> {
    opts.validate()?;
    let windows = checkpoint_windows(ck, ds, source)?;
    let encoders = SaltModel::new(&ck.config.model);
    let cfg = &encoders.cfg;
    let (k, sd, zd, gd) = (cfg.segments, cfg.state_dim, cfg.skill_dim, cfg.goal_dim);
    let train_starts: Vec<usize> = windows.train.iter().copied().take(opts.schedule.windows).collect();
    let train = read_posteriors(&encoders, ck, ds, &windows, &train_starts, SkillParts::Means);
    let val_starts: Vec<usize> = windows.val.iter().copied().take(opts.schedule.val_windows).collect();
    let val = read_posteriors(&encoders, ck, ds, &windows, &val_starts, SkillParts::Means);
    // The new layout: every tensor but the proposal's carried over by name.
    let mut out = ck.clone();
    out.adam = None;
    out.config.model.skill_proposal_hidden = Some(opts.hidden);
    out.config.model.skill_proposal_input = opts.input;
    let model = SaltModel::new(&out.config.model);
    let mut params = model.layout.init(opts.schedule.seed);
    for e in model.layout.entries.iter().filter(|e| !e.name.starts_with("skill_proposal.")) {
        let old = encoders.layout.find(&e.name).expect("only the proposal's tensors are new");
        params[e.range()].copy_from_slice(&ck.params[old.range()]);
    }
    let proposal = model.proposal.as_ref().expect("the layout was built with a proposal");
    let (od, input_dim) = (cfg.obs_dim, out.config.model.proposal_input_dim());
    let width = input_dim + gd;
    // The goal the data was heading for when the segment began (a diverse episode re-targets on
    // arrival, within a window too).
    let hh = cfg.segment_len;
    let own_goal = |set: &Posteriors, w: usize, ki: usize| -> Vec<f32> { windows.goal(ds, set.starts[w] + ki * hh, gd) };
    // Row r: segment `(w, ki)`'s boundary state (or observation) and its goal; the target its
    // skill mean.
    let fill = |set: &Posteriors, rows: &[(usize, usize)], input: &mut Vec<f32>, target: &mut Vec<f32>| {
        input.resize(rows.len() * width, 0.0);
        target.resize(rows.len() * zd, 0.0);
        for (r, &(w, ki)) in rows.iter().enumerate() {
            let dst = &mut input[r * width..(r + 1) * width];
            match opts.input {
                ProposalInput::State => {
                    let s = (w * (k + 1) + ki) * sd;
                    dst[..sd].copy_from_slice(&set.states[s..s + sd]);
                }
                ProposalInput::Observation => ck.norm.obs(ds.observation(set.starts[w] + ki * hh), &mut dst[..od]),
            }
            ck.norm.goal(&own_goal(set, w, ki), &mut dst[input_dim..]);
            let z = (w * k + ki) * zd;
            target[r * zd..(r + 1) * zd].copy_from_slice(&set.skill_means[z..z + zd]);
        }
    };
    let val_rows: Vec<(usize, usize)> = (0..val.starts.len()).flat_map(|w| (0..k).map(move |ki| (w, ki))).collect();
    let (block, prior_block) = (proposal.block.clone(), model.prior.block.clone());
    let measure = |params: &[f32], step: usize| -> ProposalMeasurement {
        let (mut input, mut target) = (Vec::new(), Vec::new());
        let (mut c, mut prior_c) = (GaussianMlpCache::default(), GaussianMlpCache::default());
        let (mut ll, mut err_sq, mut prior_sq) = (0.0f64, 0.0f64, 0.0f64);
        for chunk in val_rows.chunks(4096) {
            fill(&val, chunk, &mut input, &mut target);
            proposal.mlp.forward(&params[block.clone()], &input, chunk.len(), &mut c);
            let states: Vec<f32> =
                chunk.iter().flat_map(|&(w, ki)| val.states[(w * (k + 1) + ki) * sd..(w * (k + 1) + ki + 1) * sd].iter().copied()).collect();
            model.prior.mlp.forward(&params[prior_block.clone()], &states, chunk.len(), &mut prior_c);
            let (mut g1, mut g2) = (vec![0.0f32; target.len()], vec![0.0f32; target.len()]);
            ll += gaussian_log_lik(&target, &c.head.mean, &c.head.std, 0.0, &mut g1, &mut g2);
            for (i, &z) in target.iter().enumerate() {
                let sigma = prior_c.head.std[i] as f64;
                err_sq += ((c.head.mean[i] - z) as f64 / sigma).powi(2);
                prior_sq += ((prior_c.head.mean[i] - z) as f64 / sigma).powi(2);
            }
        }
        let n = (val_rows.len() * zd) as f64;
        ProposalMeasurement {
            step,
            val_log_lik: ll / val_rows.len() as f64,
            whitened_error_rms: (err_sq / n).sqrt(),
            prior_mean_error_rms: (prior_sq / n).sqrt(),
        }
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.schedule.seed);
    let mut rows = vec![(0usize, 0usize); opts.schedule.batch];
    let batch = |input: &mut Vec<f32>, target: &mut Vec<f32>| {
        for r in rows.iter_mut() {
            *r = (rng.random_range(0..train.starts.len()), rng.random_range(0..k));
        }
        fill(&train, &rows, input, target);
        rows.len()
    };
    let curve = fit_by_log_lik(
        proposal,
        &mut params,
        opts.schedule.steps,
        opts.schedule.measurements,
        opts.schedule.lr,
        "the skill proposal",
        batch,
        measure,
        on_measure,
    )?;
    out.params = params;
    Ok((out, curve))
}
