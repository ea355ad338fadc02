//! One `salt eval` run, apart from its command line: the checkpoints loaded and checked against
//! the environment, each method's trials run (a resumed run skips the trials its
//! `trials.jsonl` holds, with the same seeds), every trial appended to the log as it finishes,
//! one summary per method, and `summary.json` written.

use crate::agent::Agent;
use crate::bc_policy::BcPolicy;
use crate::cem::CemConfig;
use crate::eval::{evaluate, BatchPolicy, EvalOptions, Method, MethodSummary, TrialRecord};
use crate::library::SkillLibrary;
use crate::oposm::{OposmPlanConfig, OposmPolicy};
use crate::oracle::OracleSkills;
use crate::salt_policy::SaltPolicy;
use crate::skill_basis::{BasisPart, SkillBasis};
use crate::trial_log::{self, BasisSettings, EvalSettings, TrialLog};
use anyhow::{anyhow, Context, Result};
use salt_shared::dataset::Dataset;
use salt_shared::nn::amx::MatmulPrecision;
use salt_shared::salt::bc::BcCheckpoint;
use salt_shared::salt::{Checkpoint, ProposalInput};
use salt_sim::controller::Behaviour;
use salt_sim::{EnvConfig, EnvModel};
use std::path::{Path, PathBuf};

/// What to evaluate, and where its records go.
#[derive(Clone, Debug)]
pub struct EvalRun {
    pub env: EnvConfig,
    pub methods: Vec<Method>,
    /// The SALT checkpoint (methods `salt`, `lowlevel`, `oracle`, `choice` and `proposal`).
    pub checkpoint: Option<PathBuf>,
    /// The behaviour-cloning checkpoint (method `bc`).
    pub bc_checkpoint: Option<PathBuf>,
    pub cem: CemConfig,
    /// `Method::Oposm`'s planner (its checkpoint is `checkpoint`).
    pub oposm: OposmPlanConfig,
    /// The episode length where it is not the environment's own (recorded with the settings;
    /// `env` already has it).
    pub max_steps: Option<usize>,
    /// Look-aheads per decision for `Method::Choice` (the goal's and random cells'), or the
    /// nearest windows scored per decision for `Method::Library`.
    pub candidates: usize,
    /// The dataset whose windows' skills `Method::Library` chooses among, and how many of its
    /// training windows are read (at most).
    pub library: Option<PathBuf>,
    pub library_windows: usize,
    /// What the library's windows are matched by: S_0 or the first observation.
    pub library_match: ProposalInput,
    /// The planner's products: f32, or bf16 on AMX tiles or AVX512-BF16.
    pub matmul: MatmulPrecision,
    pub trials: usize,
    pub seed: u64,
    pub batch_envs: usize,
    pub goal: Option<[f64; 2]>,
    /// Keep each trial's planning decisions in its record.
    pub log_decisions: bool,
    /// Cut the abstract-state filter's history every this many steps: None for the checkpoint's
    /// training window (K*H), 0 for never within an episode.
    pub filter_window: Option<usize>,
    /// `Method::Oracle`'s skills moved by this many prior standard deviations each decision
    /// (with `skill_basis`: this many of the data's standard deviations along each of its axes).
    pub skill_noise: Option<f32>,
    /// Look the oracle's skills up beside `Method::Proposal`'s, to measure their distance.
    pub compare_oracle: bool,
    /// `Method::Salt` searches the leading directions of this dataset's whitened skills (or the
    /// oracle's skills are cut by them, or the proposal's distance is measured along them):
    /// the dataset, the training windows read from it (at most), and the directions kept.
    pub skill_basis: Option<(PathBuf, usize, usize)>,
    /// `Method::Oracle`'s skills cut to this part of them about the basis (with `skill_basis`).
    pub oracle_part: Option<BasisPart>,
    /// CEM threads (0: all cores).
    pub threads: usize,
    /// The run folder: `eval.json` (settings), `trials.jsonl`, `summary.json`.
    pub out: PathBuf,
    /// Go on from the folder's `trials.jsonl` instead of refusing a folder that has one.
    pub resume: bool,
}

/// What a caller sees while the run goes on (a progress bar, a table row per method).
pub trait EvalObserver {
    fn resumed(&mut self, _log: &Path, _earlier_trials: usize) {}
    fn method_started(&mut self, _method: Method, _pending_trials: usize) {}
    /// The records of a batch of trials (`--batch-envs`), which finish together.
    fn trials_finished(&mut self, _records: &[TrialRecord]) {}
    fn method_finished(&mut self, _summary: &MethodSummary) {}
}

/// A run's results: every method's records (earlier and new, by trial) and where they lie.
pub struct EvalOutcome {
    pub summaries: Vec<MethodSummary>,
    pub records: Vec<TrialRecord>,
    pub trials_path: PathBuf,
    pub summary_path: PathBuf,
}

impl EvalRun {
    /// Whether CEM searches the skill basis's coordinates: compared with the oracle, the basis
    /// measures the search and does not shape it.
    fn searches_in_basis(&self) -> bool {
        self.skill_basis.is_some() && self.methods.contains(&Method::Salt) && !self.compare_oracle
    }

    /// Whether a method of this run reads the skill basis: the planner searching in it, the
    /// oracle cut or moved by it, or the executed skills measured along it.
    fn uses_basis(&self) -> bool {
        self.skill_basis.is_some()
            && (self.methods.contains(&Method::Salt)
                || ((self.oracle_part.is_some() || self.skill_noise.is_some()) && self.methods.contains(&Method::Oracle))
                || self.compare_oracle)
    }

    pub fn run(&self, observer: &mut dyn EvalObserver) -> Result<EvalOutcome> {
        // Before anything is read: the comparison is the skill source's, which only these methods have.
        if let Some(m) = self.methods.iter().find(|m| self.compare_oracle && !m.compares_with_oracle()) {
            anyhow::bail!(
                "--compare-oracle measures the executed skills against the oracle's: it goes with --method proposal, salt or lowlevel, not {m}"
            );
        }
        let oposm = self.methods.contains(&Method::Oposm);
        let oposm_ck = match (&self.checkpoint, oposm) {
            (Some(path), true) => Some(salt_shared::oposm::OposmCheckpoint::load(path)?),
            (None, true) => anyhow::bail!("method oposm needs --checkpoint (an OPOSM checkpoint, `salt train --config oposm`)"),
            _ => None,
        };
        // OPOSM's products for the whole run (a SALT agent sets its own).
        let _products = oposm
            .then(|| salt_shared::nn::amx::PrecisionGuard::set(self.matmul))
            .transpose()
            .map_err(|e| anyhow!("--matmul {}: {e}", self.matmul))?;
        let mut agent = match &self.checkpoint {
            Some(_) if oposm => None,
            Some(path) => {
                let mut agent = Agent::new(Checkpoint::load(path)?, self.threads)?;
                agent.check_env(&self.env, &path.display().to_string())?;
                agent.use_matmul(self.matmul).map_err(|e| anyhow!("--matmul {}: {e:#}", self.matmul))?;
                if self.methods.contains(&Method::Salt) {
                    agent.check_planner(&self.cem, &path.display().to_string())?;
                    if self.searches_in_basis() {
                        self.cem.check_searchable_in_basis().map_err(|e| anyhow!("--skill-basis: {e}"))?;
                    }
                }
                if self.methods.contains(&Method::Proposal) {
                    agent.require_proposal(&path.display().to_string(), "method proposal")?;
                }
                if self.methods.contains(&Method::Subgoals) {
                    agent.require_rollable_proposal(&path.display().to_string(), "method subgoals")?;
                }
                Some(agent)
            }
            None => None,
        };
        let bc = self.bc_checkpoint.as_deref().map(BcCheckpoint::load).transpose()?;
        // The filter's window as it runs (None: the whole episode), recorded with the settings.
        let filter_window = match (self.filter_window, &agent) {
            (Some(0), _) | (None, None) => None,
            (Some(w), _) => Some(w),
            (None, Some(agent)) => Some(agent.model.cfg.window()),
        };
        let settings = EvalSettings {
            env: self.env.name.clone(),
            success_radius: self.env.success_radius,
            seed: self.seed,
            batch_envs: self.batch_envs,
            goal: self.goal,
            methods: self.methods.clone(),
            cem: if oposm { self.oposm.cem.clone() } else { self.cem.clone() },
            oposm: oposm.then(|| self.oposm.clone()),
            max_episode_steps: self.max_steps,
            candidates: self.methods.iter().any(|m| matches!(m, Method::Choice | Method::Library | Method::Subgoals)).then_some(self.candidates),
            library_sha256: match (&self.library, self.methods.contains(&Method::Library)) {
                (Some(path), true) => Some(salt_shared::file_sha256(path)?),
                _ => None,
            },
            library_windows: self.methods.contains(&Method::Library).then_some(self.library_windows),
            library_match: self.methods.contains(&Method::Library).then_some(self.library_match),
            matmul: self.matmul,
            filter_window,
            skill_noise: self.skill_noise.filter(|_| self.methods.contains(&Method::Oracle)),
            compare_oracle: self.compare_oracle.then_some(true),
            skill_basis: match (&self.skill_basis, self.uses_basis()) {
                (Some((data, windows, dims)), true) => Some(BasisSettings {
                    dataset_sha256: salt_shared::file_sha256(data)?,
                    windows: *windows,
                    dims: *dims,
                    oracle_part: self.oracle_part.filter(|_| self.methods.contains(&Method::Oracle)),
                }),
                _ => None,
            },
            checkpoint_sha256: self.checkpoint.as_deref().map(salt_shared::file_sha256).transpose()?,
            bc_checkpoint_sha256: self.bc_checkpoint.as_deref().map(salt_shared::file_sha256).transpose()?,
        };
        let (mut log, earlier) = TrialLog::open(&self.out, &settings, self.resume)?;
        if self.resume {
            observer.resumed(log.path(), earlier.len());
        }
        // The basis is read after the log opens, so that settings a resumed folder refuses cost
        // no reading, and not at all where a resumed run has no trial left.
        let mut skill_basis = None;
        // Each method's trials already recorded, skipped below.
        let finished: Vec<_> = self.methods.iter().map(|&m| trial_log::finished(&earlier, m)).collect();
        let pending = finished.iter().any(|done| (0..self.trials).any(|i| !done.contains(&i)));
        if let (Some(agent), Some((data, windows, dims)), true) = (agent.as_mut(), &self.skill_basis, self.uses_basis() && pending) {
            let source = data.display().to_string();
            let (ds, _) = Dataset::read(data).with_context(|| format!("cannot read the skill basis's dataset {source}"))?;
            eprintln!("reading the skills of up to {windows} training windows of {source} with the checkpoint's encoders");
            let basis = SkillBasis::build(agent, &ds, &source, *windows, *dims)?;
            let shares: Vec<String> =
                basis.variances.iter().take(4).map(|v| format!("{:.1}%", 100.0 * v / basis.variances.iter().sum::<f64>())).collect();
            eprintln!(
                "skill basis: the leading {dims} of {} whitened directions hold {:.1}% of the data's skill variance (the first four: {}); \
                 {}",
                basis.variances.len(),
                100.0 * basis.explained(),
                shares.join(", "),
                if self.compare_oracle {
                    "the executed skills' distance from the oracle's is measured along them"
                } else if self.searches_in_basis() {
                    "CEM searches their coordinates"
                } else if self.skill_noise.is_some() {
                    "the oracle's skills are moved along them"
                } else {
                    "the oracle's skills are cut by them"
                }
            );
            if self.searches_in_basis() {
                agent.plan_in(Box::new(basis.clone()))?;
            }
            skill_basis = Some(basis);
        }
        let (mut summaries, mut records) = (Vec::new(), Vec::new());
        for (&method, skip) in self.methods.iter().zip(finished) {
            let opts = EvalOptions {
                env: self.env.clone(),
                trials: self.trials,
                seed: self.seed,
                batch_envs: self.batch_envs,
                goal: self.goal,
                keep_paths: true,
                keep_decisions: self.log_decisions,
                skip,
            };
            // The behaviour policy that made the shipped datasets, run ahead in copies of the
            // environment: the oracle's, the choice's and the proposal's comparison.
            let look_ahead = |candidates: usize| -> Result<OracleSkills> {
                let env = EnvModel::new(self.env.clone())?;
                Ok(OracleSkills::with_candidates(Behaviour::choose(None, None, &env)?, env, candidates))
            };
            let mut policy: Box<dyn BatchPolicy + '_> = match method {
                Method::Oposm => {
                    let ck = oposm_ck.clone().ok_or_else(|| anyhow!("method oposm needs --checkpoint"))?;
                    if ck.config.model.obs_dim != EnvModel::new(self.env.clone())?.obs_dim() {
                        anyhow::bail!(
                            "{}: an OPOSM model of {}-dimensional observations cannot plan in '{}'",
                            self.checkpoint.as_ref().map_or(String::new(), |p| p.display().to_string()),
                            ck.config.model.obs_dim,
                            self.env.name
                        );
                    }
                    Box::new(OposmPolicy::new(ck, self.oposm.clone())?)
                }
                Method::Bc => Box::new(BcPolicy::new(bc.clone().ok_or_else(|| anyhow!("method bc needs --bc-checkpoint"))?)),
                Method::Oracle | Method::Choice => {
                    let look_ahead = look_ahead(if method == Method::Choice { self.candidates } else { 1 })?;
                    let agent = agent.as_mut().ok_or_else(|| anyhow!("method {method} needs --checkpoint"))?;
                    let policy = SaltPolicy::data_skills(agent, method, look_ahead).with_filter_window(filter_window);
                    Box::new(match (method, self.skill_noise, self.oracle_part, &skill_basis) {
                        (Method::Oracle, Some(r), _, Some(basis)) => policy.with_skill_noise_in_basis(basis.clone(), r),
                        (Method::Oracle, Some(r), _, None) => policy.with_skill_noise(r),
                        (Method::Oracle, None, Some(part), Some(basis)) => policy.with_oracle_part(basis.clone(), part),
                        _ => policy,
                    })
                }
                Method::Library => {
                    let path = self.library.as_deref().ok_or_else(|| anyhow!("method library needs --library (a dataset of this environment)"))?;
                    let agent = agent.as_mut().ok_or_else(|| anyhow!("method library needs --checkpoint"))?;
                    let source = path.display().to_string();
                    let (ds, _) = Dataset::read(path).with_context(|| format!("cannot read the skill library's dataset {source}"))?;
                    eprintln!("reading the skills of up to {} training windows of {source} with the checkpoint's encoders", self.library_windows);
                    let library = SkillLibrary::build(agent, &ds, &source, self.library_windows, self.library_match)?;
                    eprintln!("skill library: {} windows, {} nearest scored per decision", library.len(), self.candidates);
                    Box::new(SaltPolicy::library(agent, library, self.candidates).with_filter_window(filter_window))
                }
                Method::Subgoals => {
                    let maze = self.env.maze_grid()?;
                    let cells = maze.free_cells().into_iter().map(|c| maze.cell_to_xy(c).map(|v| v as f32)).collect();
                    let agent = agent.as_mut().ok_or_else(|| anyhow!("method subgoals needs --checkpoint"))?;
                    Box::new(SaltPolicy::subgoals(agent, cells, self.candidates).with_filter_window(filter_window))
                }
                m => {
                    let policy = SaltPolicy::new(agent.as_mut().ok_or_else(|| anyhow!("method {m} needs --checkpoint"))?, m, self.cem.clone())
                        .with_filter_window(filter_window);
                    Box::new(if self.compare_oracle { policy.compared_with_oracle(look_ahead(1)?, skill_basis.clone()) } else { policy })
                }
            };
            observer.method_started(method, (0..self.trials).filter(|i| !opts.skip.contains(i)).count());
            // A failed append stops nothing mid-batch; it is the run's error once the batch is in.
            let mut write_error = None;
            let fresh = evaluate(policy.as_mut(), &opts, |batch| {
                for r in batch {
                    if let Err(e) = log.append(r) {
                        write_error.get_or_insert(e);
                    }
                }
                observer.trials_finished(batch);
            })?;
            if let Some(e) = write_error {
                return Err(e);
            }
            let mut recs: Vec<TrialRecord> = earlier.iter().filter(|r| r.method == method && r.trial < self.trials).cloned().chain(fresh).collect();
            recs.sort_by_key(|r| r.trial);
            let summary = MethodSummary::of(method, &recs);
            observer.method_finished(&summary);
            summaries.push(summary);
            records.extend(recs);
        }
        let summary_path = self.out.join("summary.json");
        std::fs::write(&summary_path, serde_json::to_string_pretty(&summaries)?)
            .with_context(|| format!("cannot write {}", summary_path.display()))?;
        Ok(EvalOutcome { summaries, records, trials_path: log.path().to_path_buf(), summary_path })
    }
}
