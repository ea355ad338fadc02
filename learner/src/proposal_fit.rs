//! `salt probe fit-proposal`: a goal-conditioned skill proposal q(z | S, g) added to a trained
//! checkpoint, fitted to the skills its frozen encoders read off the data; every other tensor
//! is carried over unchanged.
//!
//! Why: the paper's planner searches the prior's whole whitened space, where the skills that
//! tell segments apart (the posterior means) are a small shift inside as much noise as the prior
//! holds (`salt inspect`'s `skill_prior_eps_rms` against `skill_prior_draw_eps_rms`), and on
//! AntMaze CEM finds the plans the score model overrates before it finds them. The proposal
//! maps a boundary state and the goal the data was heading for to the skill the encoder read
//! there: behaviour cloning in skill space, on SALT's abstract states, executed by SALT's
//! low-level policy (`salt probe eval --method proposal`). It is beyond the paper's protocol.
//!
//! The inputs are S_k at its posterior mean (as the planner's filter gives it) and the goal the
//! data was heading for at the segment's start, normalised as the score model's; the target is
//! z_k's posterior mean, the skill the oracle executes.
//!
//! A deterministic map from (S, g) to a skill errs the same way at the nearby states it leads
//! to, and the error adds up over an episode (docs/behaviour-policy.md). `ProposalFitter::fit`
//! with a `DaggerRound` therefore also fits the proposal on states it visited itself, labelled
//! with the oracle's skill there (`VisitedSkills`, collected by the planner's evaluation):
//! DAgger in skill space.

use crate::fit::{checkpoint_windows, fit_by_log_lik, read_posteriors, FitSchedule, Posteriors, SkillParts};
use anyhow::{anyhow, bail, Result};
use rand::{Rng, SeedableRng};
use salt_shared::dataset::Dataset;
use salt_shared::nn::dist::gaussian_log_lik;
use salt_shared::nn::mlp::GaussianMlpCache;
use salt_shared::salt::checkpoint::{read_safetensors, tensor_of_shape, write_safetensors};
use salt_shared::salt::{Checkpoint, ProposalInput, SaltModel, Windows};
use std::collections::HashMap;
use std::path::Path;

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

/// The proposal on the validation segments after `step` Adam steps of DAgger round `round`
/// (0: the fit on the data's windows alone).
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct ProposalMeasurement {
    pub round: usize,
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

/// States the proposal visited, each labelled with the oracle's skill there: row i of `inputs`
/// is what the proposal read (its input, then the normalised goal), row i of `skills` the label.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VisitedSkills {
    pub inputs: Vec<f32>,
    pub skills: Vec<f32>,
}

impl VisitedSkills {
    pub fn push(&mut self, input: &[f32], goal_norm: &[f32], skill: &[f32]) {
        self.inputs.extend_from_slice(input);
        self.inputs.extend_from_slice(goal_norm);
        self.skills.extend_from_slice(skill);
    }

    pub fn extend(&mut self, other: &VisitedSkills) {
        self.inputs.extend_from_slice(&other.inputs);
        self.skills.extend_from_slice(&other.skills);
    }

    /// Rows, for a skill of `skill_dim` values.
    pub fn rows(&self, skill_dim: usize) -> usize {
        self.skills.len() / skill_dim.max(1)
    }

    /// Write the rows (inputs `width` wide, skills `skill_dim`) and the DAgger rounds they came
    /// from to `path` (safetensors, via a temporary file), so that a stopped run goes on.
    pub fn save(&self, path: &Path, width: usize, skill_dim: usize, rounds: usize) -> Result<()> {
        let n = self.rows(skill_dim);
        let meta = HashMap::from([("format".to_string(), VISITED_FORMAT.to_string()), ("rounds".to_string(), rounds.to_string())]);
        write_safetensors(path, &[("inputs".into(), vec![n, width], &self.inputs), ("skills".into(), vec![n, skill_dim], &self.skills)], meta)
    }

    /// The rows `save` wrote to `path` and the rounds they came from, checked against the
    /// widths this fit reads; errors name the file.
    pub fn load(path: &Path, width: usize, skill_dim: usize) -> Result<(VisitedSkills, usize)> {
        let src = path.display().to_string();
        let (meta, tensors) = read_safetensors(path, "visited-states file")?;
        if meta.get("format").map(String::as_str) != Some(VISITED_FORMAT) {
            bail!("{src}: not a file of visited states (`salt probe fit-proposal --dagger-visited`)");
        }
        let rounds: usize = meta.get("rounds").and_then(|r| r.parse().ok()).ok_or_else(|| anyhow!("{src}: no round count in its metadata"))?;
        let n = tensors.get("skills").map_or(0, |(shape, _)| shape.first().copied().unwrap_or(0));
        let visited = VisitedSkills {
            inputs: tensor_of_shape(&tensors, "inputs", &[n, width], &src)?,
            skills: tensor_of_shape(&tensors, "skills", &[n, skill_dim], &src)?,
        };
        if visited.inputs.iter().chain(&visited.skills).any(|x| !x.is_finite()) {
            bail!("{src}: non-finite values among the visited states");
        }
        Ok((visited, rounds))
    }
}

/// The `format` a file of visited states carries in its metadata.
const VISITED_FORMAT: &str = "salt-visited-skills-1";

/// One round of DAgger in skill space: the proposal fitted further from `start` (a fit of the
/// same fitter) for `steps` Adam steps, `fraction` of every batch drawn from `visited`.
pub struct DaggerRound<'a> {
    pub number: usize,
    pub start: &'a Checkpoint,
    pub visited: &'a VisitedSkills,
    pub fraction: f32,
    pub steps: usize,
}

impl DaggerRound<'_> {
    pub fn validate(&self) -> Result<()> {
        if !is_batch_share(self.fraction) {
            bail!("the share of each batch drawn from the visited states must be in (0, 1], got {}", self.fraction);
        }
        if self.visited.inputs.is_empty() {
            bail!("a DAgger round needs visited states, and none were collected");
        }
        Ok(())
    }
}

/// Whether `f` is a share of a batch a round can draw from the visited states: in (0, 1].
pub fn is_batch_share(f: f32) -> bool {
    f.is_finite() && f > 0.0 && f <= 1.0
}

/// A checkpoint's encoders' reading of a dataset's windows, held for one or more fits of a skill
/// proposal on it: the data's windows are read once however many DAgger rounds follow.
pub struct ProposalFitter<'a> {
    ck: &'a Checkpoint,
    ds: &'a Dataset,
    opts: ProposalFitOptions,
    windows: Windows,
    train: Posteriors,
    val: Posteriors,
    /// The validation segments measured, `(window, segment)`.
    val_rows: Vec<(usize, usize)>,
    /// The layout with the proposal, and where its tensors lie in it.
    model: SaltModel,
    /// Every tensor but the proposal's: its name, its range in `model`'s layout and in `ck`'s.
    carried: Vec<(String, std::ops::Range<usize>, std::ops::Range<usize>)>,
}

impl<'a> ProposalFitter<'a> {
    /// Read the checkpoint's own training and validation windows of `ds` (the dataset `ck` was
    /// trained on; `source` names it in errors) with its encoders.
    pub fn new(ck: &'a Checkpoint, ds: &'a Dataset, source: &str, opts: &ProposalFitOptions) -> Result<Self> {
        opts.validate()?;
        let windows = checkpoint_windows(ck, ds, source)?;
        let encoders = SaltModel::new(&ck.config.model);
        let train_starts: Vec<usize> = windows.train.iter().copied().take(opts.schedule.windows).collect();
        let train = read_posteriors(&encoders, ck, ds, &windows, &train_starts, SkillParts::Means);
        let val_starts: Vec<usize> = windows.val.iter().copied().take(opts.schedule.val_windows).collect();
        let val = read_posteriors(&encoders, ck, ds, &windows, &val_starts, SkillParts::Means);
        let mut cfg = ck.config.model.clone();
        cfg.skill_proposal_hidden = Some(opts.hidden);
        cfg.skill_proposal_input = opts.input;
        let model = SaltModel::new(&cfg);
        let carried = model
            .layout
            .entries
            .iter()
            .filter(|e| !e.name.starts_with("skill_proposal."))
            .map(|e| (e.name.clone(), e.range(), encoders.layout.find(&e.name).expect("only the proposal's tensors are new").range()))
            .collect();
        let val_rows = (0..val.starts.len()).flat_map(|w| (0..cfg.segments).map(move |ki| (w, ki))).collect();
        Ok(ProposalFitter { ck, ds, opts: opts.clone(), windows, train, val, val_rows, model, carried })
    }

    /// `other` as a start for this fitter's rounds: a checkpoint with a proposal of this fit's
    /// width and input, every other tensor the fitted checkpoint's (an earlier fit of it);
    /// `source` names it in errors.
    pub fn proposal_of(&self, other: Checkpoint, source: &str) -> Result<Checkpoint> {
        if other.config.model != self.model.cfg || other.params.len() != self.model.layout.len() {
            bail!(
                "{source}: not a skill proposal of this fit's layout (width {}, reading the {:?}) on this checkpoint's model",
                self.opts.hidden,
                self.opts.input
            );
        }
        for (name, new, old) in &self.carried {
            if other.params[new.clone()] != self.ck.params[old.clone()] {
                bail!("{source}: its {name} differs from the checkpoint's: a proposal fitted on another model");
            }
        }
        Ok(Checkpoint { adam: None, ..other })
    }

    /// The width of a proposal's input row: what it reads, then the goal.
    pub fn input_width(&self) -> usize {
        self.model.cfg.proposal_input_dim() + self.model.cfg.goal_dim
    }

    /// Row r: segment `(w, ki)` of `set`'s windows: its boundary state (or observation) and the
    /// goal the data was heading for when the segment began (a diverse episode re-targets on
    /// arrival, within a window too); the target its skill mean.
    fn fill(&self, set: &Posteriors, rows: &[(usize, usize)], input: &mut Vec<f32>, target: &mut Vec<f32>) {
        let c = &self.model.cfg;
        let (k, sd, zd, gd, od) = (c.segments, c.state_dim, c.skill_dim, c.goal_dim, c.obs_dim);
        let (input_dim, width) = (c.proposal_input_dim(), self.input_width());
        input.resize(rows.len() * width, 0.0);
        target.resize(rows.len() * zd, 0.0);
        for (r, &(w, ki)) in rows.iter().enumerate() {
            let dst = &mut input[r * width..(r + 1) * width];
            let t = set.starts[w] + ki * c.segment_len;
            match self.opts.input {
                ProposalInput::State => {
                    let s = (w * (k + 1) + ki) * sd;
                    dst[..sd].copy_from_slice(&set.states[s..s + sd]);
                }
                ProposalInput::Observation => self.ck.norm.obs(self.ds.observation(t), &mut dst[..od]),
            }
            self.ck.norm.goal(&self.windows.goal(self.ds, t, gd), &mut dst[input_dim..]);
            let z = (w * k + ki) * zd;
            target[r * zd..(r + 1) * zd].copy_from_slice(&set.skill_means[z..z + zd]);
        }
    }

    fn measure(&self, params: &[f32], round: usize, step: usize) -> ProposalMeasurement {
        let c = &self.model.cfg;
        let (k, sd, zd) = (c.segments, c.state_dim, c.skill_dim);
        let proposal = self.model.proposal.as_ref().expect("the layout was built with a proposal");
        let val_rows = &self.val_rows;
        let (mut input, mut target) = (Vec::new(), Vec::new());
        let (mut q, mut prior_c) = (GaussianMlpCache::default(), GaussianMlpCache::default());
        let (mut ll, mut err_sq, mut prior_sq) = (0.0f64, 0.0f64, 0.0f64);
        for chunk in val_rows.chunks(4096) {
            self.fill(&self.val, chunk, &mut input, &mut target);
            proposal.mlp.forward(&params[proposal.block.clone()], &input, chunk.len(), &mut q);
            let states: Vec<f32> =
                chunk.iter().flat_map(|&(w, ki)| self.val.states[(w * (k + 1) + ki) * sd..(w * (k + 1) + ki + 1) * sd].iter().copied()).collect();
            self.model.prior.mlp.forward(&params[self.model.prior.block.clone()], &states, chunk.len(), &mut prior_c);
            let (mut g1, mut g2) = (vec![0.0f32; target.len()], vec![0.0f32; target.len()]);
            ll += gaussian_log_lik(&target, &q.head.mean, &q.head.std, 0.0, &mut g1, &mut g2);
            for (i, &z) in target.iter().enumerate() {
                let sigma = prior_c.head.std[i] as f64;
                err_sq += ((q.head.mean[i] - z) as f64 / sigma).powi(2);
                prior_sq += ((prior_c.head.mean[i] - z) as f64 / sigma).powi(2);
            }
        }
        let n = (val_rows.len() * zd) as f64;
        ProposalMeasurement {
            round,
            step,
            val_log_lik: ll / val_rows.len() as f64,
            whitened_error_rms: (err_sq / n).sqrt(),
            prior_mean_error_rms: (prior_sq / n).sqrt(),
        }
    }

    /// Fit a proposal of `opts.hidden` width: afresh on the data's windows, or with `round`
    /// further from its start on the data's windows and the visited states together.
    /// `on_measure` sees each measurement as it is made. Returns the checkpoint with the
    /// proposal (without Adam moments; a proposal `ck` already has is replaced) and the
    /// measurements.
    pub fn fit(&self, round: Option<&DaggerRound>, on_measure: impl FnMut(&ProposalMeasurement)) -> Result<(Checkpoint, Vec<ProposalMeasurement>)> {
        let c = &self.model.cfg;
        let (k, zd, width) = (c.segments, c.skill_dim, self.input_width());
        let mut out = self.ck.clone();
        out.adam = None;
        out.config.model = c.clone();
        let mut params = match round {
            Some(r) => {
                r.validate()?;
                if r.start.params.len() != self.model.layout.len() || r.start.config.model != *c {
                    bail!("a DAgger round starts from a proposal of this fit's layout");
                }
                if r.visited.inputs.len() != r.visited.rows(zd) * width {
                    bail!(
                        "the visited states' rows are {} values wide with a skill of {zd}, the proposal reads {width}",
                        r.visited.inputs.len() / r.visited.rows(zd).max(1)
                    );
                }
                r.start.params.clone()
            }
            None => {
                // The new layout: every tensor but the proposal's carried over by name.
                let mut params = self.model.layout.init(self.opts.schedule.seed);
                for (_, new, old) in &self.carried {
                    params[new.clone()].copy_from_slice(&self.ck.params[old.clone()]);
                }
                params
            }
        };
        let number = round.map_or(0, |r| r.number);
        let steps = round.map_or(self.opts.schedule.steps, |r| r.steps);
        let proposal = self.model.proposal.as_ref().expect("the layout was built with a proposal");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.opts.schedule.seed ^ number as u64);
        let batch_rows = self.opts.schedule.batch;
        // The visited states' share of each batch, at least one row where there is a round.
        let from_visited = round.map_or(0, |r| ((r.fraction * batch_rows as f32).round() as usize).clamp(1, batch_rows));
        let mut rows = vec![(0usize, 0usize); batch_rows - from_visited];
        let batch = |input: &mut Vec<f32>, target: &mut Vec<f32>| {
            for r in rows.iter_mut() {
                *r = (rng.random_range(0..self.train.starts.len()), rng.random_range(0..k));
            }
            self.fill(&self.train, &rows, input, target);
            if let Some(r) = round {
                for _ in 0..from_visited {
                    let i = rng.random_range(0..r.visited.rows(zd));
                    input.extend_from_slice(&r.visited.inputs[i * width..(i + 1) * width]);
                    target.extend_from_slice(&r.visited.skills[i * zd..(i + 1) * zd]);
                }
            }
            batch_rows
        };
        let curve = fit_by_log_lik(
            proposal,
            &mut params,
            steps,
            self.opts.schedule.measurements,
            self.opts.schedule.lr,
            "the skill proposal",
            batch,
            |params: &[f32], step| self.measure(params, number, step),
            on_measure,
        )?;
        out.params = params;
        Ok((out, curve))
    }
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
    ProposalFitter::new(ck, ds, source, opts)?.fit(None, on_measure)
}
