//! Evaluation harness: environments in lock-step batches driven by a `BatchPolicy` (SALT with MPC,
//! the low-level policy without planning, behaviour cloning), success within the radius, per-trial
//! records, Wilson intervals.

use crate::agent::Agent;
use crate::cem::{rms, CemConfig, Plan};
use crate::library::SkillLibrary;
use crate::oracle::OracleSkills;
use crate::rollout::{sequence_scores, unwhiten, whiten};
use crate::skill_basis::{BasisPart, SkillBasis};
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use salt_learner::proposal_fit::VisitedSkills;
use salt_shared::nn::amx::MatmulPrecision;
use salt_shared::nn::mlp::GaussianMlpCache;
use salt_shared::salt::bc::{BcCheckpoint, BcModel};
use salt_shared::salt::{DecisionInputs, MpcActor, ProposalInput, SkillSource, Stepped};
use salt_sim::{env::step_parallel, EnvConfig, EnvModel, MazeEnv};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// CEM planning in the whitened skill space, MPC over skills (SALT).
    Salt,
    /// No planning: every H steps a skill sampled from the prior p(z | S_k), held for the segment.
    Lowlevel,
    /// Behaviour cloning: an MLP policy pi(a | o, g).
    Bc,
    /// No planning: every H steps the skill the data would have taken (the behaviour policy
    /// run ahead without noise, read by the skill encoder; `oracle.rs`), executed by SALT's
    /// low-level policy. What a perfect planner could get from this policy.
    Oracle,
    /// No generative search: every H steps the behaviour policy is run ahead towards the goal
    /// and towards random free cells, and SALT's model (dynamics and score) picks the skill
    /// sequence it scores highest among those the data would have; the low-level policy executes
    /// its first skill. Between a random pick and the oracle: how well the model ranks the
    /// data's skills, apart from the skills a search proposes.
    Choice,
    /// No search: every H steps the mean skill of the checkpoint's goal-conditioned skill
    /// proposal q(z | S_k, g) (`salt fit-proposal`), fitted to the skills the encoder reads off
    /// the data with the goals the data was heading for: behaviour cloning in skill space, on
    /// SALT's abstract states and low-level policy. Beyond the paper's protocol.
    Proposal,
    /// No generative search: every H steps the skill sequences of the dataset's windows whose
    /// first abstract state (or observation) lies nearest the agent's (`library.rs`) are scored
    /// by the model as CEM scores a plan, and the low-level policy executes the best one's first
    /// skill. The choice's ranking with candidates from the data instead of the simulator.
    /// Beyond the paper's protocol.
    Library,
    /// No generative search: every H steps the checkpoint's skill proposal is asked for the
    /// skill sequence towards the goal and towards candidates - 1 random free cells, each rolled
    /// out through the abstract dynamics; the model scores each towards the goal as CEM scores a
    /// plan, and the low-level policy executes the best one's first skill. The choice's
    /// candidates made by the model instead of the simulator. Beyond the paper's protocol.
    Subgoals,
}

impl Method {
    /// Whether the oracle's skill can be looked up beside this method's (`--compare-oracle`):
    /// the methods whose skills come from the model's prior, its search or its proposal. The
    /// oracle and the choice look the data's skills up themselves; BC has no skills.
    pub fn compares_with_oracle(self) -> bool {
        matches!(self, Method::Salt | Method::Lowlevel | Method::Proposal)
    }
}

/// The method as `salt eval --method` and `trials.jsonl` name it.
impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Method::Salt => "salt",
            Method::Lowlevel => "lowlevel",
            Method::Bc => "bc",
            Method::Oracle => "oracle",
            Method::Choice => "choice",
            Method::Proposal => "proposal",
            Method::Library => "library",
            Method::Subgoals => "subgoals",
        })
    }
}

/// Acts for a batch of environments that step together.
pub trait BatchPolicy {
    fn method(&self) -> Method;
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// A new batch of `n` episodes starts.
    fn begin(&mut self, n: usize);
    /// Actions for step `t` from raw observations `[n][obs]` and goals `[n][2]`; `trial_seeds`
    /// seed any randomness per trial. Returns true if the policy made a (re)planning decision.
    fn act(&mut self, t: usize, obs: &[f32], goals: &[f32], trial_seeds: &[u64], actions: &mut [f32]) -> bool;
    /// Before `act` at step `t`: the environments themselves, for a policy that looks ahead in
    /// copies of them (`Method::Oracle`, `Method::Choice`).
    fn look_ahead(&mut self, _t: usize, _envs: &[MazeEnv], _trial_seeds: &[u64]) -> Result<()> {
        Ok(())
    }
    /// Episode `i` of the batch has ended (reached the goal); its later steps are not its own.
    fn finished(&mut self, _i: usize) {}
    /// How the model's predictions for episode `i`'s executed skills turned out (model-based
    /// policies only).
    fn plan_check(&self, i: usize) -> Option<PlanCheck> {
        PlanCheck::of(self.decisions(i))
    }
    /// Episode `i`'s decisions so far (model-based policies only).
    fn decisions(&self, _i: usize) -> &[Decision] {
        &[]
    }
    /// The products the SALT model's rollouts run in (None: a policy without the SALT model).
    fn matmul(&self) -> Option<MatmulPrecision> {
        None
    }
}

/// One planning decision and how its skill turned out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub t: usize,
    /// Where the agent was (world x, y).
    pub xy: [f32; 2],
    /// The score model's distance to the goal after the skill (metres).
    pub predicted_distance: f64,
    /// The distance at the next decision; None for the episode's last decision.
    pub realised_distance: Option<f64>,
    /// What the skill source measured about its pick (flattened: the same JSON keys as before).
    #[serde(flatten)]
    pub notes: DecisionNotes,
}

/// What a decision's skill source measured about the skill it picked, each only where the
/// method measures it (None elsewhere).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DecisionNotes {
    /// RMS of the executed normalised skill eps_0 (planned skills only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skill_eps_rms: Option<f64>,
    /// Whether the model's choice among the data's skills was the goal's look-ahead
    /// (`Method::Choice` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub chose_goal_skills: Option<bool>,
    /// How the model's scores of the look-aheads ranked them against where they took the robot
    /// (Spearman's rho; 1: the model orders them as their outcomes do; `Method::Choice` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub choice_rank_correlation: Option<f64>,
    /// Whether the goal's look-ahead was the best by where the look-aheads took the robot,
    /// measured as the score model's target (`Method::Choice` only): how often a perfect score
    /// model would have picked it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal_best_by_outcome: Option<bool>,
    /// How far the executed skill lay from the oracle's for the same state: the RMS of their
    /// difference over the prior's standard deviations (`Method::Proposal` with the oracle
    /// looked up beside it only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub oracle_distance: Option<f64>,
    /// The same within a skill basis: the RMS of the difference of the two skills'
    /// coordinates, in the data's standard deviations along the basis's axes (with
    /// `--skill-basis` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_basis_distance: Option<f64>,
    /// The executed skill's and the oracle's coordinates in the skill basis, in the data's
    /// standard deviations along its axes (the proposal compared with the oracle, or the
    /// oracle's skills moved along the basis): how the executed skill errs, not only how far.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub basis_coordinates: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_basis_coordinates: Option<Vec<f32>>,
}

/// How the executed skills' coordinates in the skill basis err from the oracle's, over an
/// episode's decisions (`DecisionNotes::basis_coordinates`): a generator that misses by as much
/// as random noise can still fail where its error is shrunk towards the data's mean, or points
/// the same way decision after decision.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BasisError {
    /// The RMS of the executed skills' coordinates and of the oracle's (the data's own: about 1).
    pub executed_rms: f64,
    pub oracle_rms: f64,
    /// The mean cosine between the executed and the oracle's coordinates (1: the same direction).
    pub cosine: f64,
    /// The mean cosine between the errors (executed less oracle) of successive decisions: about 0
    /// for errors drawn afresh each decision, near 1 for one that persists.
    pub successive_error_cosine: f64,
}

impl BasisError {
    fn of(pairs: &[(&[f32], &[f32])]) -> Option<BasisError> {
        if pairs.is_empty() {
            return None;
        }
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum::<f64>();
        let cos = |a: &[f32], b: &[f32]| dot(a, b) / (dot(a, a) * dot(b, b)).sqrt().max(1e-12);
        let mean = |v: &mut dyn Iterator<Item = f64>| {
            let (sum, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
            if n > 0 {
                sum / n as f64
            } else {
                0.0
            }
        };
        let errors: Vec<Vec<f32>> = pairs.iter().map(|(e, o)| e.iter().zip(*o).map(|(x, y)| x - y).collect()).collect();
        Some(BasisError {
            executed_rms: rms_f64(&pairs.iter().flat_map(|(e, _)| e.iter().copied()).collect::<Vec<_>>()),
            oracle_rms: rms_f64(&pairs.iter().flat_map(|(_, o)| o.iter().copied()).collect::<Vec<_>>()),
            cosine: mean(&mut pairs.iter().map(|(e, o)| cos(e, o))),
            successive_error_cosine: mean(&mut errors.windows(2).map(|w| cos(&w[0], &w[1]))),
        })
    }
}

/// The score model's prediction for each executed skill against the outcome: the distance to the
/// goal it predicted after the skill's H steps and the distance the agent was at when the next
/// decision came (metres, means over the episode's checked decisions). A planner that exploits
/// model errors shows `realised - predicted` well above the prior-skill baseline's.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PlanCheck {
    pub decisions: usize,
    pub predicted_distance: f64,
    pub realised_distance: f64,
    pub abs_error: f64,
    /// RMS of the executed normalised skills eps_0 (planned skills only; about 1 for prior draws).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skill_eps_rms: Option<f64>,
    /// The fraction of choices that took the goal's look-ahead (`Method::Choice` only; a
    /// random pick among C candidates takes it 1/C of the time).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_skills_rate: Option<f64>,
    /// The mean rank correlation between the model's scores of the look-aheads and their
    /// outcomes (`Method::Choice` only; 0 for a model that cannot tell them apart).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub choice_rank_correlation: Option<f64>,
    /// The fraction of choices where the goal's look-ahead was the best by its outcome, as the
    /// score's target measures it (`Method::Choice` only): what a perfect score model's
    /// `goal_skills_rate` would be.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_best_by_outcome_rate: Option<f64>,
    /// The mean whitened RMS distance of the executed skills from the oracle's for the same
    /// states (`Method::Proposal` compared with the oracle only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_distance: Option<f64>,
    /// The same within the skill basis, in the data's standard deviations along its axes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_basis_distance: Option<f64>,
    /// How the executed skills err from the oracle's within the basis (where the decisions carry
    /// both skills' coordinates).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub basis_error: Option<BasisError>,
}

impl PlanCheck {
    /// The means over the decisions whose outcome is known.
    pub fn of(decisions: &[Decision]) -> Option<PlanCheck> {
        let checked: Vec<(&Decision, f64)> = decisions.iter().filter_map(|d| d.realised_distance.map(|r| (d, r))).collect();
        let n = checked.len();
        let mean = |f: &dyn Fn(&Decision, f64) -> f64| checked.iter().map(|&(d, r)| f(d, r)).sum::<f64>() / n as f64;
        // The mean of a note over the decisions that carry it.
        let average = |f: &dyn Fn(&DecisionNotes) -> Option<f64>| {
            let v: Vec<f64> = checked.iter().filter_map(|(d, _)| f(&d.notes)).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let rate = |b: Option<bool>| b.map(|b| b as u8 as f64);
        (n > 0).then(|| PlanCheck {
            decisions: n,
            predicted_distance: mean(&|d, _| d.predicted_distance),
            realised_distance: mean(&|_, r| r),
            abs_error: mean(&|d, r| (r - d.predicted_distance).abs()),
            skill_eps_rms: average(&|n| n.skill_eps_rms),
            goal_skills_rate: average(&|n| rate(n.chose_goal_skills)),
            choice_rank_correlation: average(&|n| n.choice_rank_correlation),
            goal_best_by_outcome_rate: average(&|n| rate(n.goal_best_by_outcome)),
            oracle_distance: average(&|n| n.oracle_distance),
            oracle_basis_distance: average(&|n| n.oracle_basis_distance),
            basis_error: BasisError::of(
                &checked
                    .iter()
                    .filter_map(|(d, _)| Some((d.notes.basis_coordinates.as_deref()?, d.notes.oracle_basis_coordinates.as_deref()?)))
                    .collect::<Vec<_>>(),
            ),
        })
    }

    /// Decision-weighted mean over episodes.
    pub fn pooled(checks: impl IntoIterator<Item = PlanCheck>) -> Option<PlanCheck> {
        let cs: Vec<PlanCheck> = checks.into_iter().filter(|c| c.decisions > 0).collect();
        let n: usize = cs.iter().map(|c| c.decisions).sum();
        let weighted = |f: &dyn Fn(&PlanCheck) -> Option<f64>| {
            let (sum, w) =
                cs.iter().filter_map(|c| f(c).map(|x| (x * c.decisions as f64, c.decisions as f64))).fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
            (w > 0.0).then(|| sum / w)
        };
        (n > 0).then(|| PlanCheck {
            decisions: n,
            predicted_distance: weighted(&|c| Some(c.predicted_distance)).unwrap_or(0.0),
            realised_distance: weighted(&|c| Some(c.realised_distance)).unwrap_or(0.0),
            abs_error: weighted(&|c| Some(c.abs_error)).unwrap_or(0.0),
            skill_eps_rms: weighted(&|c| c.skill_eps_rms),
            goal_skills_rate: weighted(&|c| c.goal_skills_rate),
            choice_rank_correlation: weighted(&|c| c.choice_rank_correlation),
            goal_best_by_outcome_rate: weighted(&|c| c.goal_best_by_outcome_rate),
            oracle_distance: weighted(&|c| c.oracle_distance),
            oracle_basis_distance: weighted(&|c| c.oracle_basis_distance),
            basis_error: {
                let part = |f: fn(&BasisError) -> f64| weighted(&|c| c.basis_error.as_ref().map(f));
                part(|b| b.cosine).map(|cosine| BasisError {
                    // RMS pooled as the root of the weighted mean square.
                    executed_rms: part(|b| b.executed_rms.powi(2)).unwrap_or(0.0).sqrt(),
                    oracle_rms: part(|b| b.oracle_rms.powi(2)).unwrap_or(0.0).sqrt(),
                    cosine,
                    successive_error_cosine: part(|b| b.successive_error_cosine).unwrap_or(0.0),
                })
            },
        })
    }
}

/// SALT's MPC (or its low-level policy without planning) on a loaded checkpoint.
pub struct SaltPolicy<'a> {
    skills: LocalSkills<'a>,
    actor: Option<MpcActor>,
    /// Per episode: its decisions, the last one's outcome filled in at the next.
    log: Vec<Vec<Decision>>,
    done: Vec<bool>,
    /// Where set, the abstract-state filter's history is cut every this many steps
    /// (`MpcActor::cut_history_every`); otherwise the actor's own default.
    filter_window: Option<Option<usize>>,
}

/// Skills decided in this process, by the method's own source (`Source`), and what each
/// decision measured about its pick.
struct LocalSkills<'a> {
    agent: &'a mut Agent,
    source: Source,
    /// The trials' seeds this step.
    seeds: Vec<u64>,
    /// Per environment, what this step's decision measured about its pick.
    notes: Vec<DecisionNotes>,
    /// Per environment, whether its trial has ended (its decisions are not collected).
    done: Vec<bool>,
    /// The oracle looked up beside each decision, where the executed skills are measured
    /// against it.
    compare: Option<OracleComparison>,
}

/// The oracle looked up beside a method's decisions: the behaviour policy's look-ahead, the
/// skill basis to measure the distance in, and (the proposal's only) the states visited with
/// the oracle's skill there, where they are collected (`salt fit-proposal --dagger-rounds`).
struct OracleComparison {
    look_ahead: OracleSkills,
    basis: Option<SkillBasis>,
    visited: Option<VisitedSkills>,
}

/// Where a method's skills come from, with what only that method needs.
enum Source {
    /// `Method::Salt`: CEM on the agent's model, warm-started from the last plans if `cem` says so.
    Planned { cem: CemConfig, warm: Option<Vec<Vec<f32>>> },
    /// `Method::Lowlevel`: a draw from the skill prior.
    Prior,
    /// `Method::Oracle`: the behaviour policy's skill towards the goal, looked up ahead of the
    /// decision, changed by `edit` where set.
    Oracle { look_ahead: OracleSkills, edit: Option<OracleEdit> },
    /// `Method::Choice`: the model's pick among the look-aheads towards the goal and random cells.
    Choice { look_ahead: OracleSkills },
    /// `Method::Library`: the model's pick among the skills of the `candidates` windows nearest.
    Library { library: SkillLibrary, candidates: usize },
    /// `Method::Subgoals`: the model's pick among the proposal's sequences towards several cells.
    Subgoals(SubgoalCells),
    /// `Method::Proposal`: the proposal's skill.
    Proposal,
}

impl Source {
    fn method(&self) -> Method {
        match self {
            Source::Planned { .. } => Method::Salt,
            Source::Prior => Method::Lowlevel,
            Source::Oracle { .. } => Method::Oracle,
            Source::Choice { .. } => Method::Choice,
            Source::Library { .. } => Method::Library,
            Source::Subgoals(_) => Method::Subgoals,
            Source::Proposal => Method::Proposal,
        }
    }

    /// The behaviour policy's look-ahead, where this source reads one.
    fn look_ahead(&mut self) -> Option<&mut OracleSkills> {
        match self {
            Source::Oracle { look_ahead, .. } | Source::Choice { look_ahead } => Some(look_ahead),
            _ => None,
        }
    }
}

impl SkillSource for LocalSkills<'_> {
    fn decide(&mut self, t: usize, at: &DecisionInputs, skills: &mut [f32]) -> Result<bool> {
        // Per trial and time step, so a trial's plans do not depend on its batch.
        let seeds: Vec<u64> = self.seeds.iter().map(|s| s.wrapping_mul(1_000_003).wrapping_add(t as u64)).collect();
        let n = seeds.len();
        self.notes = vec![DecisionNotes::default(); n];
        let (agent, notes) = (&mut *self.agent, &mut self.notes);
        // A copy, so that the closures below may read it while the agent plans.
        let c = &agent.model.cfg.clone();
        let (zd, sd, gd, k) = (c.skill_dim, c.state_dim, c.goal_dim, c.segments);
        let proposal_input = c.skill_proposal_input;
        let state = |i: usize| &at.states[i * sd..(i + 1) * sd];
        // Row `i` of what a proposal or the library reads.
        let input_row = |input: ProposalInput, i: usize| {
            let w = c.input_dim(input);
            &proposal_inputs(at, input)[i * w..(i + 1) * w]
        };
        let goal = |i: usize| &at.goals[i * gd..(i + 1) * gd];
        let chosen: Vec<Vec<f32>> = match &mut self.source {
            Source::Planned { cem, warm } => {
                let (z, plans): (Vec<Vec<f32>>, Vec<Plan>) = agent.plan(cem, at.states, at.goals, &seeds, warm.as_deref());
                for (note, p) in notes.iter_mut().zip(&plans) {
                    note.skill_eps_rms = Some(rms(&p.executed(cem.execute)[..zd]) as f64);
                }
                *warm = Some(plans.into_iter().map(|p| p.mean).collect());
                z
            }
            Source::Prior => (0..n)
                .map(|i| {
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seeds[i] ^ 0x10_1e7);
                    agent.prior_skills(state(i), &mut rng).remove(0)
                })
                .collect(),
            Source::Oracle { look_ahead, edit } => (0..n)
                .map(|i| {
                    let z = &look_ahead.sequences(i, k, zd)[..zd];
                    match edit {
                        Some(OracleEdit::Noise(r)) => {
                            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seeds[i] ^ 0x0a_c1e);
                            perturbed(agent, state(i), z, *r, &mut rng)
                        }
                        Some(OracleEdit::BasisNoise(basis, r)) => {
                            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seeds[i] ^ 0x0a_c1e);
                            let moved = perturbed_in_basis(agent, state(i), z, basis, *r, &mut rng);
                            // The control for the proposal's error: noise drawn afresh each decision.
                            note_in_basis(&mut notes[i], agent, state(i), &moved, z, basis);
                            moved
                        }
                        Some(OracleEdit::Part(basis, part)) => part_of_skill(agent, state(i), z, basis, *part),
                        None => z.to_vec(),
                    }
                })
                .collect(),
            Source::Choice { look_ahead } => (0..n)
                .map(|i| {
                    let pick = pick_sequence(agent, state(i), goal(i), look_ahead.sequences(i, k, zd));
                    // The realised counterpart of a sequence's score: minus its distances to
                    // the goal summed over the segments.
                    let realised: Vec<f32> = look_ahead.outcomes(i, k).chunks(k).map(|d| -d.iter().sum::<f32>()).collect();
                    notes[i].chose_goal_skills = Some(pick.goal_only);
                    notes[i].choice_rank_correlation = rank_correlation(&pick.scores, &realised);
                    notes[i].goal_best_by_outcome = Some(best_candidate(&realised).1);
                    pick.first_skill
                })
                .collect(),
            Source::Library { library, candidates } => (0..n)
                .map(|i| {
                    let nearest = library.nearest(input_row(library.key, i), *candidates);
                    pick_sequence(agent, state(i), goal(i), &library.sequences(&nearest)).first_skill
                })
                .collect(),
            Source::Subgoals(sub) => {
                let mut cell = vec![0.0f32; gd];
                (0..n)
                    .map(|i| {
                        // The goal first, then random free cells, drawn per trial and time step.
                        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seeds[i] ^ 0x5b_9a1);
                        let mut targets = goal(i).to_vec();
                        for _ in 1..sub.candidates {
                            agent.ck.norm.goal(&sub.cells[rng.random_range(0..sub.cells.len())], &mut cell);
                            targets.extend_from_slice(&cell);
                        }
                        let sequences = agent
                            .proposal_sequences(&state(i).repeat(sub.candidates), &targets, k)
                            .expect("the subgoals method is built only on a checkpoint with a proposal");
                        let pick = pick_sequence(agent, state(i), goal(i), &sequences);
                        notes[i].chose_goal_skills = Some(pick.goal_only);
                        pick.first_skill
                    })
                    .collect()
            }
            Source::Proposal => agent
                .proposal_skills(proposal_inputs(at, proposal_input), at.goals)
                .expect("a proposal method is built only on a checkpoint with a proposal"),
        };
        if let Some(OracleComparison { look_ahead, basis, visited }) = &mut self.compare {
            for (i, zi) in chosen.iter().enumerate() {
                let oracle = &look_ahead.sequences(i, k, zd)[..zd];
                notes[i].oracle_distance = Some(whitened_distance(agent, state(i), zi, oracle));
                if let Some(b) = basis {
                    note_in_basis(&mut notes[i], agent, state(i), zi, oracle, b);
                }
                if let Some(v) = visited.as_mut().filter(|_| !self.done[i]) {
                    v.push(input_row(proposal_input, i), goal(i), oracle);
                }
            }
        }
        for (i, z) in chosen.iter().enumerate() {
            skills[i * zd..(i + 1) * zd].copy_from_slice(z);
        }
        Ok(true)
    }
}

/// What the skill proposal reads at a decision: the abstract states or the observations.
fn proposal_inputs<'x>(at: &DecisionInputs<'x>, input: ProposalInput) -> &'x [f32] {
    match input {
        ProposalInput::State => at.states,
        ProposalInput::Observation => at.obs,
    }
}

/// The maze's free cells (world x, y), where `Method::Subgoals` sends the proposal besides the
/// goal, and how many candidates a decision scores (the goal's among them).
struct SubgoalCells {
    cells: Vec<[f32; 2]>,
    candidates: usize,
}

/// A change made to the oracle's skills, to measure what in them the policy needs.
enum OracleEdit {
    /// Moved by this many prior standard deviations along a random direction (`perturbed`).
    Noise(f32),
    /// Moved by this many of the data's standard deviations along each of the basis's axes, at
    /// random (`perturbed_in_basis`): its part across them kept.
    BasisNoise(SkillBasis, f32),
    /// Cut to one part about the data's mean (`part_of_skill`).
    Part(SkillBasis, BasisPart),
}

/// `z`'s part in the whitened space at state `s`, along `basis`'s axes or across them
/// (`SkillBasis::part_of`), as a skill again.
pub fn part_of_skill(agent: &Agent, s: &[f32], z: &[f32], basis: &SkillBasis, part: BasisPart) -> Vec<f32> {
    let (mu, sigma) = agent.prior_at(s);
    unwhiten(&basis.part_of(&whiten(z, &mu, &sigma), part), &mu, &sigma)
}

/// `z` moved by `r` prior standard deviations at state `s` along a standard normal draw, so
/// that its whitened distance from `z` has an RMS of about `r` per dimension.
pub fn perturbed(agent: &Agent, s: &[f32], z: &[f32], r: f32, rng: &mut impl Rng) -> Vec<f32> {
    let sigma = agent.prior_std(s);
    z.iter().zip(&sigma).map(|(z, sd)| z + r * sd * rng.sample::<f32, _>(rand_distr::StandardNormal)).collect()
}

/// `z` moved at state `s` by `r` times a standard normal draw along each of `basis`'s axes, in
/// the data's standard deviations along them: its coordinates move by an RMS of about `r`, and
/// its whitened part across the axes stays.
pub fn perturbed_in_basis(agent: &Agent, s: &[f32], z: &[f32], basis: &SkillBasis, r: f32, rng: &mut impl Rng) -> Vec<f32> {
    let (mu, sigma) = agent.prior_at(s);
    let mut eps = whiten(z, &mu, &sigma);
    let dc: Vec<f32> = (0..basis.dims()).map(|_| r * rng.sample::<f32, _>(rand_distr::StandardNormal)).collect();
    basis.shift(&dc, &mut eps);
    unwhiten(&eps, &mu, &sigma)
}

/// The RMS over dimensions of `(a - b) / sigma(s)`, sigma the prior's standard deviations at
/// state `s`: how far apart two skills lie in the planner's whitened space.
pub fn whitened_distance(agent: &Agent, s: &[f32], a: &[f32], b: &[f32]) -> f64 {
    rms_f64(&whiten(a, b, &agent.prior_std(s)))
}

/// The RMS of `e`, summed in f64 (the distances are recorded in the trial log).
fn rms_f64(e: &[f32]) -> f64 {
    (e.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / e.len() as f64).sqrt()
}

/// The coordinates of skill `z` in `basis`, whitened at state `s` (`SkillBasis::coordinates`).
pub fn basis_coordinates(agent: &Agent, s: &[f32], z: &[f32], basis: &SkillBasis) -> Vec<f32> {
    let (mu, sigma) = agent.prior_at(s);
    basis.coordinates(&whiten(z, &mu, &sigma))
}

/// The RMS of the difference of two skills' coordinates in a basis: how far apart they lie
/// along the directions the data's skills vary in, in the data's standard deviations.
fn coordinate_distance(a: &[f32], b: &[f32]) -> f64 {
    rms_f64(&a.iter().zip(b).map(|(x, y)| x - y).collect::<Vec<_>>())
}

/// Note the executed skill `z` against the oracle's within `basis` at state `s`: their
/// distance and both skills' coordinates.
fn note_in_basis(note: &mut DecisionNotes, agent: &Agent, s: &[f32], z: &[f32], oracle: &[f32], basis: &SkillBasis) {
    let (executed, looked_up) = (basis_coordinates(agent, s, z, basis), basis_coordinates(agent, s, oracle, basis));
    note.oracle_basis_distance = Some(coordinate_distance(&executed, &looked_up));
    note.basis_coordinates = Some(executed);
    note.oracle_basis_coordinates = Some(looked_up);
}

/// The model's pick among candidate skill sequences (`[candidate][segment][skill]`, the first
/// the goal's where the candidates have one).
struct SequencePick {
    /// Each candidate's score, as CEM scores a plan.
    scores: Vec<f32>,
    /// Whether the pick is the first candidate alone (`best_candidate`).
    goal_only: bool,
    /// The picked sequence's first skill, the one executed.
    first_skill: Vec<f32>,
}

/// Score `sequences` from abstract state `s` towards goal `g` with the agent's model and take
/// the best.
fn pick_sequence(agent: &Agent, s: &[f32], g: &[f32], sequences: &[f32]) -> SequencePick {
    let (k, zd) = (agent.model.cfg.segments, agent.model.cfg.skill_dim);
    let scores = sequence_scores(&agent.model, agent.params(), s, g, sequences, k);
    let (best, goal_only) = best_candidate(&scores);
    let first_skill = sequences[best * k * zd..best * k * zd + zd].to_vec();
    SequencePick { scores, goal_only, first_skill }
}

/// Spearman's rank correlation of `a` and `b` (ties share their mean rank); None where either
/// is constant, as then no order is there to agree with.
pub fn rank_correlation(a: &[f32], b: &[f32]) -> Option<f64> {
    assert_eq!(a.len(), b.len(), "paired values");
    let ranks = |v: &[f32]| {
        let mut order: Vec<usize> = (0..v.len()).collect();
        order.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
        let mut r = vec![0.0f64; v.len()];
        let mut start = 0;
        while start < order.len() {
            let end = (start..order.len()).find(|&e| v[order[e]] != v[order[start]]).unwrap_or(order.len());
            let mean = (start + end - 1) as f64 / 2.0;
            order[start..end].iter().for_each(|&i| r[i] = mean);
            start = end;
        }
        r
    };
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let centred = |r: &[f64]| -> Vec<f64> {
        let m = r.iter().sum::<f64>() / n;
        r.iter().map(|x| x - m).collect()
    };
    let (ca, cb) = (centred(&ra), centred(&rb));
    let (saa, sbb) = (ca.iter().map(|x| x * x).sum::<f64>(), cb.iter().map(|x| x * x).sum::<f64>());
    (saa > 0.0 && sbb > 0.0).then(|| ca.iter().zip(&cb).map(|(x, y)| x * y).sum::<f64>() / (saa * sbb).sqrt())
}

/// The highest-scoring candidate (the first of equal ones), and whether it is the goal's (the
/// first) alone: a model that cannot tell the candidates apart is not credited with the goal's.
fn best_candidate(scores: &[f32]) -> (usize, bool) {
    let best = (0..scores.len()).fold(0, |b, j| if scores[j] > scores[b] { j } else { b });
    (best, best == 0 && scores.iter().skip(1).all(|&s| s < scores[0]))
}

impl<'a> SaltPolicy<'a> {
    /// CEM planning (`Method::Salt`), prior draws (`Method::Lowlevel`) or the skill proposal
    /// (`Method::Proposal`); the other methods have their own constructors.
    pub fn new(agent: &'a mut Agent, method: Method, cem: CemConfig) -> Self {
        let source = match method {
            Method::Salt => Source::Planned { cem, warm: None },
            Method::Lowlevel => Source::Prior,
            Method::Proposal => Source::Proposal,
            m => panic!("{m} is not planned: behaviour cloning is BcPolicy, the oracle and the choice SaltPolicy::data_skills, the library SaltPolicy::library, the subgoals SaltPolicy::subgoals"),
        };
        Self::with(agent, source)
    }

    /// The policy executes skills `look_ahead` reads off the behaviour policy: the goal's
    /// (`Method::Oracle`), or the model's pick among its candidates (`Method::Choice`).
    pub fn data_skills(agent: &'a mut Agent, method: Method, look_ahead: OracleSkills) -> Self {
        let source = match method {
            Method::Oracle => Source::Oracle { look_ahead, edit: None },
            Method::Choice => Source::Choice { look_ahead },
            m => panic!("{m} does not execute the data's skills"),
        };
        Self::with(agent, source)
    }

    /// The policy executes the best-scored of the skill sequences of the `candidates` windows of
    /// `library` nearest the agent's abstract state (`Method::Library`).
    pub fn library(agent: &'a mut Agent, library: SkillLibrary, candidates: usize) -> Self {
        Self::with(agent, Source::Library { library, candidates: candidates.max(1) })
    }

    /// The policy executes the best-scored of the skill proposal's sequences towards the goal
    /// and towards `candidates - 1` of the maze's free `cells` (world x, y; `Method::Subgoals`).
    /// The checkpoint's proposal must read the abstract state (`Agent::require_rollable_proposal`).
    pub fn subgoals(agent: &'a mut Agent, cells: Vec<[f32; 2]>, candidates: usize) -> Self {
        assert!(!cells.is_empty(), "a maze has free cells");
        Self::with(agent, Source::Subgoals(SubgoalCells { cells, candidates: candidates.max(1) }))
    }

    fn with(agent: &'a mut Agent, source: Source) -> Self {
        SaltPolicy {
            skills: LocalSkills { agent, source, seeds: vec![], notes: vec![], done: vec![], compare: None },
            actor: None,
            log: vec![],
            done: vec![],
            filter_window: None,
        }
    }

    /// Look the oracle's skills up beside the executed ones (the proposal's, CEM's or the
    /// prior's), to measure how far they lie from them (`DecisionNotes::oracle_distance`); the
    /// look-ahead does not move the agent, so the trials are the same.
    /// With `basis`, the distance is also measured within it (`DecisionNotes::oracle_basis_distance`).
    pub fn compared_with_oracle(mut self, look_ahead: OracleSkills, basis: Option<SkillBasis>) -> Self {
        let method = self.skills.source.method();
        assert!(method.compares_with_oracle(), "{method} is not compared with the oracle (Method::compares_with_oracle)");
        self.skills.compare = Some(OracleComparison { look_ahead, basis, visited: None });
        self
    }

    /// Keep every state the proposal decides at, with the oracle's skill there, until
    /// `take_visited` (`compared_with_oracle` first): the rows of a DAgger round.
    pub fn collecting_visited(mut self) -> Self {
        match (&self.skills.source, &mut self.skills.compare) {
            (Source::Proposal, Some(c)) => c.visited = Some(VisitedSkills::default()),
            _ => panic!("only the proposal compared with the oracle collects its visited states"),
        }
        self
    }

    /// The states collected since `collecting_visited` (or the last take), and empty from then on.
    pub fn take_visited(&mut self) -> VisitedSkills {
        match &mut self.skills.compare {
            Some(OracleComparison { visited: Some(v), .. }) => std::mem::take(v),
            _ => VisitedSkills::default(),
        }
    }

    /// Move each of the oracle's skills by `r` prior standard deviations along a random
    /// direction (`Method::Oracle` only): how far from the data's skills the policy still works.
    pub fn with_skill_noise(self, r: f32) -> Self {
        self.with_oracle_edit(OracleEdit::Noise(r))
    }

    /// Move each of the oracle's skills by `r` of the data's standard deviations along each of
    /// `basis`'s axes, at random (`Method::Oracle` only): how near the data's skill, in the
    /// directions the policy reads, a generator of skills must come.
    pub fn with_skill_noise_in_basis(self, basis: SkillBasis, r: f32) -> Self {
        self.with_oracle_edit(OracleEdit::BasisNoise(basis, r))
    }

    /// Keep only one part of each of the oracle's skills in the whitened space, about the
    /// data's mean: along `basis`'s axes or across them (`Method::Oracle` only): whether the
    /// directions a search in the basis can reach hold what the policy needs.
    pub fn with_oracle_part(self, basis: SkillBasis, part: BasisPart) -> Self {
        self.with_oracle_edit(OracleEdit::Part(basis, part))
    }

    fn with_oracle_edit(mut self, change: OracleEdit) -> Self {
        match &mut self.skills.source {
            Source::Oracle { edit, .. } => *edit = Some(change),
            _ => panic!("only the oracle's skills are changed"),
        }
        self
    }

    /// Cut the abstract-state filter's history every `window` steps (None: the whole episode).
    pub fn with_filter_window(mut self, window: Option<usize>) -> Self {
        self.filter_window = Some(window);
        self
    }
}

impl BatchPolicy for SaltPolicy<'_> {
    fn method(&self) -> Method {
        self.skills.source.method()
    }
    fn matmul(&self) -> Option<MatmulPrecision> {
        Some(self.skills.agent.matmul())
    }
    fn obs_dim(&self) -> usize {
        self.skills.agent.model.cfg.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.skills.agent.model.cfg.act_dim
    }
    fn begin(&mut self, n: usize) {
        let mut actor = MpcActor::new(&self.skills.agent.ck, n);
        if let Some(window) = self.filter_window {
            actor.cut_history_every(window);
        }
        self.actor = Some(actor);
        if let Source::Planned { warm, .. } = &mut self.skills.source {
            *warm = None;
        }
        self.log = vec![Vec::new(); n];
        self.done = vec![false; n];
    }
    fn look_ahead(&mut self, t: usize, envs: &[MazeEnv], trial_seeds: &[u64]) -> Result<()> {
        let s = &mut self.skills;
        if !t.is_multiple_of(s.agent.model.cfg.segment_len) {
            return Ok(());
        }
        // The source's own look-ahead, or the comparison's beside it.
        let look_ahead = match &mut s.compare {
            Some(c) => Some(&mut c.look_ahead),
            None => s.source.look_ahead(),
        };
        look_ahead.map_or(Ok(()), |o| o.look_ahead(s.agent, envs, trial_seeds, t))
    }
    fn finished(&mut self, i: usize) {
        self.done[i] = true;
    }
    fn decisions(&self, i: usize) -> &[Decision] {
        &self.log[i]
    }
    fn act(&mut self, t: usize, obs: &[f32], goals: &[f32], trial_seeds: &[u64], actions: &mut [f32]) -> bool {
        let actor = self.actor.as_mut().expect("begin() before act()");
        let c = &actor.model.cfg;
        let (o, g, sd, zd, n) = (c.obs_dim, c.goal_dim, c.state_dim, c.skill_dim, trial_seeds.len());
        if t.is_multiple_of(c.segment_len) {
            // The skill that ends here: compare its predicted distance with where the agent is,
            // measured as the score model was taught to (straight or through the maze).
            let norm = &self.skills.agent.ck.norm;
            for i in (0..n).filter(|&i| !self.done[i]) {
                if let Some(last) = self.log[i].last_mut() {
                    last.realised_distance = Some(norm.distance(&obs[i * o..i * o + 2], &goals[i * g..i * g + 2]) as f64);
                }
            }
        }
        self.skills.seeds.clear();
        self.skills.seeds.extend_from_slice(trial_seeds);
        self.skills.done.clone_from(&self.done);
        let stepped = actor.step(t, obs, goals, &mut self.skills, actions).expect("local skill sources do not fail");
        if stepped != Stepped::Decided {
            return false;
        }
        let skills: Vec<Vec<f32>> = actor.skills().chunks(zd).map(<[f32]>::to_vec).collect();
        let predicted = self.skills.agent.predicted_distances(&actor.states()[..n * sd], &skills, actor.goals_norm());
        for i in (0..n).filter(|&i| !self.done[i]) {
            let xy = [obs[i * o], obs[i * o + 1]];
            self.log[i].push(Decision { t, xy, predicted_distance: predicted[i], realised_distance: None, notes: self.skills.notes[i].clone() });
        }
        true
    }
}

/// Behaviour cloning baseline.
pub struct BcPolicy {
    pub ck: BcCheckpoint,
    model: BcModel,
    cache: GaussianMlpCache,
    input: Vec<f32>,
}

impl BcPolicy {
    pub fn new(ck: BcCheckpoint) -> Self {
        let model = BcModel::new(&ck.cfg);
        BcPolicy { ck, model, cache: GaussianMlpCache::default(), input: vec![] }
    }
}

impl BatchPolicy for BcPolicy {
    fn method(&self) -> Method {
        Method::Bc
    }
    fn obs_dim(&self) -> usize {
        self.ck.cfg.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.ck.cfg.act_dim
    }
    fn begin(&mut self, _n: usize) {}
    fn act(&mut self, _t: usize, obs: &[f32], goals: &[f32], trial_seeds: &[u64], actions: &mut [f32]) -> bool {
        let (o, n) = (self.obs_dim(), trial_seeds.len());
        self.input.resize(n * (o + 2), 0.0);
        for i in 0..n {
            self.ck.norm.obs(&obs[i * o..(i + 1) * o], &mut self.input[i * (o + 2)..i * (o + 2) + o]);
            self.ck.norm.goal(&goals[i * 2..(i + 1) * 2], &mut self.input[i * (o + 2) + o..(i + 1) * (o + 2)]);
        }
        self.model.act(&self.ck.params, &self.input, n, &mut self.cache, actions);
        false
    }
}

#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub env: EnvConfig,
    pub trials: usize,
    pub seed: u64,
    /// Environments stepped (and planned for) together.
    pub batch_envs: usize,
    /// Override the goal (world x, y); must lie in a free cell.
    pub goal: Option<[f64; 2]>,
    /// Keep every position of each trial (for plots).
    pub keep_paths: bool,
    /// Keep each trial's planning decisions (`TrialRecord::decision_log`).
    pub keep_decisions: bool,
    /// Trial indices already recorded (a resumed evaluation): they are not run again. Batches
    /// keep their boundaries (`batch_envs` consecutive trials), so a resumed trial runs in the
    /// same company as it would have.
    pub skip: std::collections::BTreeSet<usize>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrialRecord {
    pub trial: usize,
    pub seed: u64,
    pub method: Method,
    pub success: bool,
    pub steps: usize,
    pub final_distance: f64,
    pub goal: [f64; 2],
    pub decisions: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plan_check: Option<PlanCheck>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub decision_log: Vec<Decision>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub path: Vec<[f32; 2]>,
    /// The products this trial's model rollouts ran in: one evaluation may be resumed on
    /// machines with and without bf16 engines. Absent in a log: the folder's `eval.json`
    /// `matmul` (read so by `trial_log`), or a method without the SALT model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub matmul: Option<MatmulPrecision>,
}

/// One method's results over its trials (`salt eval` prints it and writes `summary.json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodSummary {
    pub method: Method,
    pub trials: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// 95% Wilson interval of the success rate.
    pub ci_low: f64,
    pub ci_high: f64,
    pub mean_steps: f64,
    pub mean_final_distance: f64,
    /// Standard error of the mean final distance.
    pub final_distance_se: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plan_check: Option<PlanCheck>,
    /// Trials by the products their model ran in (empty for a method without the SALT model).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub trials_by_matmul: BTreeMap<MatmulPrecision, usize>,
}

impl MethodSummary {
    pub fn of(method: Method, recs: &[TrialRecord]) -> Self {
        let n = recs.len();
        let successes = recs.iter().filter(|r| r.success).count();
        let (success_rate, ci_low, ci_high) = wilson(successes, n);
        let mean = |f: &dyn Fn(&TrialRecord) -> f64| recs.iter().map(f).sum::<f64>() / n.max(1) as f64;
        let mean_final_distance = mean(&|r| r.final_distance);
        let var = if n > 1 { recs.iter().map(|r| (r.final_distance - mean_final_distance).powi(2)).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
        MethodSummary {
            method,
            trials: n,
            successes,
            success_rate,
            ci_low,
            ci_high,
            mean_steps: mean(&|r| r.steps as f64),
            mean_final_distance,
            final_distance_se: (var / n.max(1) as f64).sqrt(),
            plan_check: PlanCheck::pooled(recs.iter().filter_map(|r| r.plan_check)),
            trials_by_matmul: recs.iter().filter_map(|r| r.matmul).fold(BTreeMap::new(), |mut by, m| {
                *by.entry(m).or_insert(0) += 1;
                by
            }),
        }
    }

    /// The products its trials' model rollouts ran in: "f32", "bf16", or the count of each
    /// where resumed runs mixed them ("120 f32, 180 bf16"); None for a method without the model.
    pub fn products(&self) -> Option<String> {
        match self.trials_by_matmul.len() {
            0 => None,
            1 => self.trials_by_matmul.keys().next().map(|p| p.to_string()),
            _ => Some(self.trials_by_matmul.iter().map(|(p, n)| format!("{n} {p}")).collect::<Vec<_>>().join(", ")),
        }
    }
}

/// Success rate with a 95% Wilson score interval.
pub fn wilson(successes: usize, n: usize) -> (f64, f64, f64) {
    if n == 0 {
        return (0.0, 0.0, 0.0);
    }
    let (k, n) = (successes as f64, n as f64);
    let p = k / n;
    let z = 1.959_964f64;
    let den = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / den;
    let half = z * ((p * (1.0 - p) / n) + z * z / (4.0 * n * n)).sqrt() / den;
    (p, (centre - half).max(0.0), (centre + half).min(1.0))
}

pub fn evaluate(policy: &mut dyn BatchPolicy, opts: &EvalOptions, mut on_trial: impl FnMut(&TrialRecord)) -> Result<Vec<TrialRecord>> {
    let model = EnvModel::new(opts.env.clone())?;
    if policy.obs_dim() != model.obs_dim() || policy.act_dim() != model.act_dim() {
        bail!(
            "the policy takes observations of {} and gives actions of {} dims, but '{}' has {} and {}",
            policy.obs_dim(),
            policy.act_dim(),
            model.config.name,
            model.obs_dim(),
            model.act_dim()
        );
    }
    if let Some(g) = opts.goal {
        match model.maze.xy_to_cell(g) {
            Some(c) if model.maze.is_free(c) => {}
            _ => {
                bail!("goal ({:.2}, {:.2}) is not inside a free cell of maze '{}' (extent {:?})", g[0], g[1], model.config.name, model.maze.extent())
            }
        }
    }
    let (o, a) = (model.obs_dim(), model.act_dim());
    let mut out = Vec::with_capacity(opts.trials);
    let max_steps = model.config.max_episode_steps;
    for chunk_start in (0..opts.trials).step_by(opts.batch_envs.max(1)) {
        let chunk_end = (chunk_start + opts.batch_envs.max(1)).min(opts.trials);
        let trials: Vec<usize> = (chunk_start..chunk_end).filter(|i| !opts.skip.contains(i)).collect();
        if trials.is_empty() {
            continue;
        }
        let n = trials.len();
        let seeds: Vec<u64> = trials.iter().map(|&i| opts.seed + i as u64).collect();
        let mut envs: Vec<MazeEnv> = (0..n).map(|_| MazeEnv::new(model.clone())).collect();
        for (e, &s) in envs.iter_mut().zip(&seeds) {
            e.reset(s);
            if let Some(g) = opts.goal {
                e.set_goal(g);
            }
        }
        policy.begin(n);
        let (mut obs, mut goals, mut actions) = (vec![0.0f32; n * o], vec![0.0f32; n * 2], vec![0.0f32; n * a]);
        let mut done: Vec<Option<usize>> = vec![None; n];
        let mut paths: Vec<Vec<[f32; 2]>> = vec![Vec::new(); n];
        let mut decisions = 0;
        for t in 0..max_steps {
            for (i, e) in envs.iter().enumerate() {
                e.write_observation(&mut obs[i * o..(i + 1) * o]);
                let g = e.goal();
                goals[i * 2..(i + 1) * 2].copy_from_slice(&[g[0] as f32, g[1] as f32]);
                if opts.keep_paths && done[i].is_none() {
                    let xy = e.xy();
                    paths[i].push([xy[0] as f32, xy[1] as f32]);
                }
            }
            policy.look_ahead(t, &envs, &seeds)?;
            decisions += policy.act(t, &obs, &goals, &seeds, &mut actions) as usize;
            let acts: Vec<Vec<f32>> = (0..n).map(|i| if done[i].is_some() { vec![0.0; a] } else { actions[i * a..(i + 1) * a].to_vec() }).collect();
            let outcomes = step_parallel(&mut envs, &acts)?;
            for (i, r) in outcomes.iter().enumerate() {
                if done[i].is_none() && r.success {
                    done[i] = Some(t + 1);
                    policy.finished(i);
                }
            }
            if done.iter().all(Option::is_some) {
                break;
            }
        }
        for (i, e) in envs.iter().enumerate() {
            let rec = TrialRecord {
                trial: trials[i],
                seed: seeds[i],
                method: policy.method(),
                success: done[i].is_some(),
                steps: done[i].unwrap_or(max_steps),
                final_distance: e.distance_to_goal(),
                goal: e.goal(),
                decisions,
                plan_check: policy.plan_check(i),
                decision_log: if opts.keep_decisions { policy.decisions(i).to_vec() } else { Vec::new() },
                path: std::mem::take(&mut paths[i]),
                matmul: policy.matmul(),
            };
            on_trial(&rec);
            out.push(rec);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decision(predicted: f64, realised: Option<f64>, eps: Option<f64>) -> Decision {
        Decision {
            t: 0,
            xy: [0.0, 0.0],
            predicted_distance: predicted,
            realised_distance: realised,
            notes: DecisionNotes { skill_eps_rms: eps, ..DecisionNotes::default() },
        }
    }

    /// A decision's notes sit beside its other keys in `trials.jsonl`, as they did before they
    /// were grouped, so logs written earlier still resume; absent notes are left out.
    #[test]
    fn decision_notes_keep_their_json_keys() {
        let d = Decision {
            notes: DecisionNotes {
                skill_eps_rms: Some(1.25),
                chose_goal_skills: Some(true),
                choice_rank_correlation: Some(0.5),
                goal_best_by_outcome: None,
                oracle_distance: None,
                oracle_basis_distance: None,
                basis_coordinates: None,
                oracle_basis_coordinates: None,
            },
            ..decision(2.0, Some(3.0), None)
        };
        let v = serde_json::to_value(&d).unwrap();
        assert_eq!(v["skill_eps_rms"], 1.25);
        assert_eq!(v["chose_goal_skills"], true);
        assert_eq!(v["choice_rank_correlation"], 0.5);
        assert!(v.get("goal_best_by_outcome").is_none() && v.get("notes").is_none(), "{v}");
        let earlier = r#"{"t":10,"xy":[1.0,2.0],"predicted_distance":4.0,"realised_distance":null,"skill_eps_rms":0.5}"#;
        let back: Decision = serde_json::from_str(earlier).unwrap();
        assert_eq!(back.notes, DecisionNotes { skill_eps_rms: Some(0.5), ..DecisionNotes::default() });
        assert_eq!(serde_json::from_value::<Decision>(v).unwrap(), d);
    }

    #[test]
    fn methods_print_as_trials_jsonl_names_them() {
        for m in [Method::Salt, Method::Lowlevel, Method::Bc, Method::Oracle, Method::Choice, Method::Proposal, Method::Library, Method::Subgoals] {
            assert_eq!(serde_json::to_value(m).unwrap(), serde_json::Value::String(m.to_string()));
        }
    }

    #[test]
    fn rank_correlation_follows_the_order_alone() {
        let close = |r: Option<f64>, want: f64| assert!(r.is_some_and(|r| (r - want).abs() < 1e-12), "{r:?} against {want}");
        close(rank_correlation(&[1.0, 2.0, 3.0], &[10.0, 40.0, 90.0]), 1.0);
        close(rank_correlation(&[1.0, 2.0, 3.0], &[-1.0, -5.0, -7.0]), -1.0);
        // Ties share their mean rank: (1.5, 1.5, 3) against (1, 2, 3), rho = 1.5 / sqrt(1.5 * 2).
        close(rank_correlation(&[0.0, 0.0, 1.0], &[1.0, 2.0, 3.0]), 1.5 / 3f64.sqrt());
        assert_eq!(rank_correlation(&[2.0, 2.0, 2.0], &[1.0, 2.0, 3.0]), None, "a model that scores all alike orders nothing");
    }

    #[test]
    fn the_choice_takes_the_best_candidate_and_credits_the_goals_only_when_it_alone_is_best() {
        assert_eq!(best_candidate(&[-3.0, -1.0, -2.0]), (1, false));
        assert_eq!(best_candidate(&[-1.0, -3.0, -2.0]), (0, true));
        assert_eq!(best_candidate(&[-1.0, -2.0, -1.0]), (0, false), "a tie with the goal's is no pick of it");
        assert_eq!(best_candidate(&[-2.0, -1.0, -1.0]), (1, false));
    }

    /// The basis error's measures on known coordinates: an error that persists has successive
    /// cosines of 1, one that flips each decision -1; a shrunk skill shows a smaller RMS at a
    /// cosine of 1; episodes pool their mean squares, not their RMS.
    #[test]
    fn basis_errors_tell_a_shrunk_or_persistent_error_from_fresh_noise() {
        let oracle = [[1.0f32, 0.0], [-1.0, 0.0], [0.0, 1.0]];
        let shrunk: Vec<Vec<f32>> = oracle.iter().map(|o| o.iter().map(|x| 0.5 * x).collect()).collect();
        let pairs: Vec<(&[f32], &[f32])> = shrunk.iter().map(|e| e.as_slice()).zip(oracle.iter().map(|o| o.as_slice())).collect();
        let b = BasisError::of(&pairs).unwrap();
        let near = |x: f64, want: f64| assert!((x - want).abs() < 1e-6, "{x} against {want}");
        near(b.executed_rms, 0.5 / 2f64.sqrt());
        near(b.oracle_rms, 1.0 / 2f64.sqrt());
        near(b.cosine, 1.0);
        // Errors -0.5 * oracle: (-0.5, 0), (0.5, 0), (0, -0.5), successive cosines -1 and 0.
        near(b.successive_error_cosine, -0.5);
        let biased: Vec<Vec<f32>> = oracle.iter().map(|o| vec![o[0] + 0.3, o[1] - 0.4]).collect();
        let pairs: Vec<(&[f32], &[f32])> = biased.iter().map(|e| e.as_slice()).zip(oracle.iter().map(|o| o.as_slice())).collect();
        near(BasisError::of(&pairs).unwrap().successive_error_cosine, 1.0);
        assert_eq!(BasisError::of(&[]), None);

        let with = |e: &[f32], o: &[f32]| Decision {
            realised_distance: Some(1.0),
            notes: DecisionNotes { basis_coordinates: Some(e.to_vec()), oracle_basis_coordinates: Some(o.to_vec()), ..DecisionNotes::default() },
            ..decision(1.0, Some(1.0), None)
        };
        let one = PlanCheck::of(&[with(&[2.0, 0.0], &[1.0, 0.0])]).unwrap();
        let three = PlanCheck::of(&[with(&[0.0, 0.0], &[1.0, 0.0]), with(&[0.0, 0.0], &[1.0, 0.0]), with(&[0.0, 0.0], &[1.0, 0.0])]).unwrap();
        let pooled = PlanCheck::pooled([one, three]).unwrap().basis_error.unwrap();
        // Mean squares per coordinate 2 and 0 over 1 and 3 decisions: sqrt(0.5).
        near(pooled.executed_rms, 0.5f64.sqrt());
        near(pooled.oracle_rms, 0.5f64.sqrt());
        assert!(PlanCheck::of(&[decision(1.0, Some(1.0), None)]).unwrap().basis_error.is_none());
    }

    /// Decisions without an outcome do not count; episodes are pooled by their decision counts.
    #[test]
    fn plan_checks_average_over_checked_decisions() {
        let a = PlanCheck::of(&[decision(2.0, Some(3.0), Some(1.0)), decision(1.0, None, Some(9.0))]).unwrap();
        assert_eq!(
            a,
            PlanCheck {
                decisions: 1,
                predicted_distance: 2.0,
                realised_distance: 3.0,
                abs_error: 1.0,
                skill_eps_rms: Some(1.0),
                goal_skills_rate: None,
                choice_rank_correlation: None,
                goal_best_by_outcome_rate: None,
                oracle_distance: None,
                oracle_basis_distance: None,
                basis_error: None
            }
        );
        let b = PlanCheck::of(&vec![decision(4.0, Some(2.0), Some(2.0)); 3]).unwrap();
        let p = PlanCheck::pooled([a, b]).unwrap();
        assert_eq!(p.decisions, 4);
        assert!((p.predicted_distance - 3.5).abs() < 1e-12 && (p.realised_distance - 2.25).abs() < 1e-12 && (p.abs_error - 1.75).abs() < 1e-12);
        assert!((p.skill_eps_rms.unwrap() - 1.75).abs() < 1e-12);
        assert_eq!(PlanCheck::of(&[decision(1.0, None, None)]), None);
        let rec = |success, d| TrialRecord {
            trial: 0,
            seed: 0,
            method: Method::Salt,
            success,
            steps: if success { 100 } else { 300 },
            final_distance: d,
            goal: [0.0; 2],
            decisions: 1,
            plan_check: Some(b),
            decision_log: vec![],
            path: vec![],
            matmul: Some(if success { MatmulPrecision::Bf16 } else { MatmulPrecision::F32 }),
        };
        let s = MethodSummary::of(Method::Salt, &[rec(true, 0.5), rec(false, 2.5), rec(false, 3.5)]);
        assert_eq!((s.trials, s.successes, s.mean_steps), (3, 1, 700.0 / 3.0));
        assert_eq!(s.trials_by_matmul, BTreeMap::from([(MatmulPrecision::F32, 2), (MatmulPrecision::Bf16, 1)]));
        assert_eq!(s.products().as_deref(), Some("2 f32, 1 bf16"));
        assert_eq!(MethodSummary::of(Method::Salt, &[rec(false, 1.0)]).products().as_deref(), Some("f32"));
        assert_eq!(MethodSummary::of(Method::Salt, &[TrialRecord { matmul: None, ..rec(false, 1.0) }]).products(), None);
        assert!((s.mean_final_distance - 6.5 / 3.0).abs() < 1e-12);
        // Sample sd of (0.5, 2.5, 3.5) is sqrt(7/3); SE = sd / sqrt(3).
        assert!((s.final_distance_se - (7.0f64 / 9.0).sqrt()).abs() < 1e-12);
        assert!(s.ci_low < 1.0 / 3.0 && s.ci_high > 1.0 / 3.0 && s.plan_check.unwrap().decisions == 9);
        // The choice's goal picks: a rate over the checked decisions, pooled by decision counts.
        let pick = |b: bool| Decision {
            notes: DecisionNotes {
                chose_goal_skills: Some(b),
                choice_rank_correlation: Some(b as u8 as f64),
                goal_best_by_outcome: Some(!b),
                ..DecisionNotes::default()
            },
            ..decision(1.0, Some(1.0), None)
        };
        let c = PlanCheck::of(&[pick(true), pick(false), pick(false), Decision { realised_distance: None, ..pick(true) }]).unwrap();
        assert!((c.goal_skills_rate.unwrap() - 1.0 / 3.0).abs() < 1e-12, "{c:?}");
        let one = PlanCheck::of(&[pick(true)]).unwrap();
        assert!((PlanCheck::pooled([c, one]).unwrap().goal_skills_rate.unwrap() - 0.5).abs() < 1e-12);
        assert!((c.choice_rank_correlation.unwrap() - 1.0 / 3.0).abs() < 1e-12, "{c:?}");
        assert!((PlanCheck::pooled([c, one]).unwrap().choice_rank_correlation.unwrap() - 0.5).abs() < 1e-12);
        assert!((c.goal_best_by_outcome_rate.unwrap() - 2.0 / 3.0).abs() < 1e-12, "{c:?}");
        assert_eq!(a.goal_skills_rate, None, "CEM's decisions make no choice among the data's skills");
        // Prior-skill decisions carry no eps RMS.
        assert_eq!(PlanCheck::of(&[decision(1.0, Some(1.5), None)]).unwrap().skill_eps_rms, None);
    }
}
