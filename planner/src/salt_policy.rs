//! SALT's policy for evaluation: the MPC actor with skills from the method's own source (CEM, the
//! prior, the oracle, the model's choice among the data's skills, the library, the subgoals or
//! the skill proposal), and what each decision measured about its pick.

use crate::agent::Agent;
use crate::cem::{rms, CemConfig, Plan};
use crate::eval::{BatchPolicy, Method};
use crate::library::SkillLibrary;
use crate::oracle::OracleSkills;
use crate::plan_check::{Decision, DecisionNotes};
use crate::rollout::sequence_scores;
use crate::skill_basis::{BasisPart, SkillBasis};
use crate::skill_geometry::{basis_coordinates, coordinate_distance, part_of_skill, perturbed, perturbed_in_basis, whitened_distance};
use anyhow::Result;
use rand::{Rng, SeedableRng};
use salt_learner::proposal_fit::VisitedSkills;
use salt_shared::nn::amx::MatmulPrecision;
use salt_shared::salt::{DecisionInputs, MpcActor, ProposalInput, SkillSource, Stepped};
use salt_sim::MazeEnv;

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
/// the oracle's skill there, where they are collected (`salt probe fit-proposal --dagger-rounds`).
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
