//! Evaluation harness: environments in lock-step batches driven by a `BatchPolicy` (SALT with MPC
//! in `salt_policy.rs`, behaviour cloning in `bc_policy.rs`), success within the radius,
//! per-trial records, Wilson intervals.

use crate::plan_check::{Decision, PlanCheck};
use anyhow::{bail, Result};
use salt_shared::nn::amx::MatmulPrecision;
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
    /// proposal q(z | S_k, g) (`salt probe fit-proposal`), fitted to the skills the encoder reads off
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
    /// OPOSM, the reference of the paper's table, planned as its authors' AntMaze evaluation
    /// does (`oposm.rs`): its own checkpoint (`salt train --config oposm`).
    Oposm,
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
            Method::Oposm => "oposm",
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

/// Run the trials in batches of `batch_envs`; `on_batch` gets each batch's records together, as
/// they finish together.
pub fn evaluate(policy: &mut dyn BatchPolicy, opts: &EvalOptions, mut on_batch: impl FnMut(&[TrialRecord])) -> Result<Vec<TrialRecord>> {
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
        let mut batch = Vec::with_capacity(n);
        for (i, e) in envs.iter().enumerate() {
            batch.push(TrialRecord {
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
            });
        }
        on_batch(&batch);
        out.extend(batch);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_print_as_trials_jsonl_names_them() {
        for m in [
            Method::Salt,
            Method::Lowlevel,
            Method::Bc,
            Method::Oracle,
            Method::Choice,
            Method::Proposal,
            Method::Library,
            Method::Subgoals,
            Method::Oposm,
        ] {
            assert_eq!(serde_json::to_value(m).unwrap(), serde_json::Value::String(m.to_string()));
        }
    }

    /// A method's summary over its trials: counts, means, the standard error, the pooled plan
    /// check, and the products its trials ran in.
    #[test]
    fn method_summaries_pool_their_trials() {
        let decided = Decision {
            t: 0,
            xy: [0.0, 0.0],
            predicted_distance: 4.0,
            realised_distance: Some(2.0),
            notes: crate::plan_check::DecisionNotes { skill_eps_rms: Some(2.0), ..Default::default() },
        };
        let b = PlanCheck::of(&vec![decided; 3]).unwrap();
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
    }
}
