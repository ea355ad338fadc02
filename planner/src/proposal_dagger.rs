//! DAgger in skill space (`salt probe fit-proposal --dagger-rounds`, beyond the paper): the skill
//! proposal drives the ant, the behaviour policy's look-ahead labels every state it decides at
//! with the skill the oracle would have executed there, and the proposal is fitted further on
//! the data's windows and every round's visited states together.
//!
//! Why: the proposal fitted on the data alone misses the oracle's skills by no more than random
//! noise the policy absorbs, but the same way decision after decision, so the ant drifts off the
//! states the data covers (docs/behaviour-policy.md). Labelling the states it drifts to is how
//! DAgger trained the behaviour policy itself. The label needs the behaviour policy, which a
//! user of D4RL's data does not have: this measures whether the drift is all that is lost.

use crate::agent::Agent;
use crate::eval::{evaluate, EvalOptions, Method, MethodSummary};
use crate::oracle::OracleSkills;
use crate::salt_policy::SaltPolicy;
use crate::CemConfig;
use anyhow::{bail, Result};
use salt_learner::proposal_fit::{is_batch_share, DaggerRound, ProposalFitter, ProposalMeasurement, VisitedSkills};
use salt_shared::salt::Checkpoint;
use salt_sim::controller::Behaviour;
use salt_sim::{EnvConfig, EnvModel};

#[derive(Clone, Debug)]
pub struct DaggerOptions {
    pub env: EnvConfig,
    /// Rounds in all, those a resumed run has done included.
    pub rounds: usize,
    /// Trials the proposal drives each round.
    pub trials: usize,
    /// The first round's first trial seed; each round takes the next `trials` seeds, so that
    /// `salt eval`'s seeds (from 0) stay unseen when this starts far from them.
    pub seed: u64,
    pub batch_envs: usize,
    /// Adam steps per round, from the last round's proposal.
    pub steps: usize,
    /// The share of each batch drawn from the visited states.
    pub fraction: f32,
    /// Cut the filter's history every this many steps (None: the checkpoint's training window).
    pub filter_window: Option<usize>,
    /// Threads the rollouts' agent uses (0: all cores).
    pub threads: usize,
}

impl DaggerOptions {
    pub fn validate(&self) -> Result<()> {
        if !(1..=1000).contains(&self.rounds) || !(1..=100_000).contains(&self.trials) {
            bail!("--dagger-rounds must be 1 to 1000 and --dagger-trials 1 to 100000, got {} and {}", self.rounds, self.trials);
        }
        if !(1..=10_000_000).contains(&self.steps) {
            bail!("--dagger-steps must be 1 to 10000000, got {}", self.steps);
        }
        if !is_batch_share(self.fraction) {
            bail!("--dagger-fraction must be in (0, 1], got {}", self.fraction);
        }
        if !(1..=1024).contains(&self.batch_envs) {
            bail!("--batch-envs must be 1 to 1024, got {}", self.batch_envs);
        }
        if self.filter_window == Some(0) {
            bail!("--filter-window must be at least 1 here: the proposal reads S as a training window's start gives it");
        }
        Ok(())
    }
}

/// What one round's rollouts showed, before its fit.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RoundReport {
    pub round: usize,
    /// The rollouts of the proposal that entered this round (trials, success, distances).
    pub rollouts: MethodSummary,
    /// Visited states collected this round, and in all so far.
    pub new_rows: usize,
    pub rows: usize,
}

/// Where a DAgger run stands: the proposal, every state labelled so far, and the rounds done
/// (the next round takes the next block of seeds).
#[derive(Clone, Debug)]
pub struct DaggerState {
    pub proposal: Checkpoint,
    pub visited: VisitedSkills,
    pub rounds_done: usize,
}

/// Run the rounds from `state` (its proposal a fit of `fitter`) up to `opts.rounds`: each drives the
/// proposal, labels the states it decided at, and fits it further on everything labelled so
/// far. `on_round` sees each round's rollouts, `on_measure` each fit's measurements, and
/// `after_round` the state after each round's fit (to keep it: a stop then loses at most one
/// round). Returns the last state and this run's reports.
pub fn dagger(
    fitter: &ProposalFitter,
    mut state: DaggerState,
    opts: &DaggerOptions,
    mut on_round: impl FnMut(&RoundReport),
    mut on_measure: impl FnMut(&ProposalMeasurement),
    mut after_round: impl FnMut(&DaggerState) -> Result<()>,
) -> Result<(DaggerState, Vec<RoundReport>)> {
    opts.validate()?;
    let env = EnvModel::new(opts.env.clone())?;
    let behaviour = Behaviour::choose(None, None, &env)?;
    let mut reports = Vec::new();
    let zd = state.proposal.config.model.skill_dim;
    for round in state.rounds_done + 1..=opts.rounds {
        let mut agent = Agent::new(state.proposal.clone(), opts.threads)?;
        agent.check_env(&opts.env, "the proposal being fitted")?;
        let look_ahead = OracleSkills::new(behaviour.clone(), env.clone());
        let window = opts.filter_window.unwrap_or(agent.model.cfg.window());
        let mut policy = SaltPolicy::new(&mut agent, Method::Proposal, CemConfig::default())
            .with_filter_window(Some(window))
            .compared_with_oracle(look_ahead, None)
            .collecting_visited();
        let eval = EvalOptions {
            env: opts.env.clone(),
            trials: opts.trials,
            seed: opts.seed + ((round - 1) * opts.trials) as u64,
            batch_envs: opts.batch_envs,
            goal: None,
            keep_paths: false,
            keep_decisions: false,
            skip: Default::default(),
        };
        let records = evaluate(&mut policy, &eval, |_| {})?;
        let new = policy.take_visited();
        state.visited.extend(&new);
        let report =
            RoundReport { round, rollouts: MethodSummary::of(Method::Proposal, &records), new_rows: new.rows(zd), rows: state.visited.rows(zd) };
        on_round(&report);
        reports.push(report);
        let step = DaggerRound { number: round, start: &state.proposal, visited: &state.visited, fraction: opts.fraction, steps: opts.steps };
        state.proposal = fitter.fit(Some(&step), &mut on_measure)?.0;
        state.rounds_done = round;
        after_round(&state)?;
    }
    Ok((state, reports))
}
