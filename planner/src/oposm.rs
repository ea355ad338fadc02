//! Planning with OPOSM's skill model as its authors' AntMaze evaluation does
//! (`plan_skills_cem_antmaze.py`, `b-freed/skill_learning` at `c225757`):
//! - CEM over whitened skill sequences eps_{0:L-1}, restarted at N(0, I) every decision, each
//!   eps_i mapped through the prior at the *predicted* state, z_i = mu(s_i) + sigma(s_i) eps_i,
//!   and s_{i+1} the abstract dynamics' mean at (s_i, z_i);
//! - a plan's cost is the minimum over s_0 and the L predicted states of the squared x-y
//!   distance to the goal (averaged over x and y), lower is better;
//! - the first skill of the final mean is executed with z taken from the prior at the *real*
//!   state, for `replan_every` steps, the low-level policy's action drawn from its Gaussian.

use crate::cem::{optimise, CemConfig, CemWorkspace, Objective};
use crate::eval::{BatchPolicy, Method};
use rand::{Rng, SeedableRng};
use salt_shared::nn::kernels::box_muller;
use salt_shared::nn::tower::TowerCache;
use salt_shared::oposm::{OposmCheckpoint, OposmModel};
use serde::{Deserialize, Serialize};

/// How the low-level policy's action is taken from its Gaussian.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionChoice {
    /// A draw (the authors' `numpy_policy`).
    #[default]
    Sample,
    /// The mean.
    Mean,
}

impl std::str::FromStr for ActionChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "sample" => Ok(ActionChoice::Sample),
            "mean" => Ok(ActionChoice::Mean),
            _ => Err(format!("'{s}': expected sample or mean")),
        }
    }
}

/// The authors' planner settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OposmPlanConfig {
    pub cem: CemConfig,
    /// Steps of the first skill executed before the next decision (their `H` at planning time).
    pub replan_every: usize,
    pub action: ActionChoice,
}

impl Default for OposmPlanConfig {
    /// Population 100, half kept, 100 iterations, plans of 10 skills, the elites' sample
    /// standard deviation without a floor (`torch.std`), 10 steps a decision, sampled actions.
    fn default() -> Self {
        OposmPlanConfig {
            cem: CemConfig {
                population: 100,
                elite_fraction: 0.5,
                iterations: 100,
                horizon: 10,
                min_std: 0.0,
                sample_std: true,
                ..CemConfig::default()
            },
            replan_every: 10,
            action: ActionChoice::Sample,
        }
    }
}

impl OposmPlanConfig {
    pub fn validate(&self, src: &str) -> anyhow::Result<()> {
        self.cem.validate(src)?;
        if !(1..=10_000).contains(&self.replan_every) {
            anyhow::bail!("{src}: replan_every must be 1 to 10000, got {}", self.replan_every);
        }
        if self.cem.warm_start || self.cem.max_skill_rms.is_some() || self.cem.start != crate::cem::Start::Prior {
            anyhow::bail!("{src}: OPOSM's planner restarts every decision at N(0, I), unconstrained");
        }
        Ok(())
    }
}

/// The model's networks on a flat buffer of states: the prior and the dynamics' mean.
pub struct OposmRollout<'a> {
    pub model: &'a OposmModel,
    pub params: &'a [f32],
    prior: TowerCache,
    dynamics: TowerCache,
    dyn_in: Vec<f32>,
    z: Vec<f32>,
}

impl<'a> OposmRollout<'a> {
    pub fn new(model: &'a OposmModel, params: &'a [f32]) -> Self {
        OposmRollout { model, params, prior: TowerCache::default(), dynamics: TowerCache::default(), dyn_in: vec![], z: vec![] }
    }

    /// z = mu(s) + sigma(s) * eps for `rows` states `[rows][obs]` and whitened skills
    /// `eps` (row `r` at `eps[r * stride..][..Z]`); the skills are left in `self.z`.
    pub fn skills(&mut self, s: &[f32], eps: &[f32], stride: usize, rows: usize) -> &[f32] {
        let zd = self.model.cfg.skill_dim;
        self.model.prior.forward(self.params, s, rows, &mut self.prior);
        self.z.resize(rows * zd, 0.0);
        let (mu, sig) = (self.prior.mean(), &self.prior.std);
        for r in 0..rows {
            for d in 0..zd {
                self.z[r * zd + d] = mu[r * zd + d] + sig[r * zd + d] * eps[r * stride + d];
            }
        }
        &self.z
    }

    /// One abstract step: the dynamics' mean at `(s, z)` for the skills `skills` just made,
    /// written over `s`.
    pub fn step(&mut self, s: &mut [f32], rows: usize) {
        let (o, zd) = (self.model.cfg.obs_dim, self.model.cfg.skill_dim);
        let w = o + zd;
        self.dyn_in.resize(rows * w, 0.0);
        for r in 0..rows {
            self.dyn_in[r * w..r * w + o].copy_from_slice(&s[r * o..(r + 1) * o]);
            self.dyn_in[r * w + o..(r + 1) * w].copy_from_slice(&self.z[r * zd..(r + 1) * zd]);
        }
        self.model.dynamics.forward_mean(self.params, &self.dyn_in, rows, &mut self.dynamics);
        s[..rows * o].copy_from_slice(&self.dynamics.mean()[..rows * o]);
    }
}

/// The authors' cost of a state: the squared x-y distance to the goal, averaged over x and y.
pub fn xy_cost(s: &[f32], goal: &[f32]) -> f32 {
    0.5 * ((s[0] - goal[0]).powi(2) + (s[1] - goal[1]).powi(2))
}

/// CEM's objective for several environments at once: the negative of the minimum cost over
/// the plan's states.
pub struct MinDistanceObjective<'a, 'b> {
    pub rollout: &'b mut OposmRollout<'a>,
    /// Real states `[problems][obs]` and goals `[problems][2]`.
    pub states: &'b [f32],
    pub goals: &'b [f32],
    pub horizon: usize,
    s: Vec<f32>,
}

impl<'a, 'b> MinDistanceObjective<'a, 'b> {
    pub fn new(rollout: &'b mut OposmRollout<'a>, states: &'b [f32], goals: &'b [f32], horizon: usize) -> Self {
        MinDistanceObjective { rollout, states, goals, horizon, s: vec![] }
    }
}

impl Objective for MinDistanceObjective<'_, '_> {
    fn evaluate(&mut self, eps: &[f32], population: usize, scores: &mut [f32]) {
        let (o, zd, l) = (self.rollout.model.cfg.obs_dim, self.rollout.model.cfg.skill_dim, self.horizon);
        let rows = self.problems() * population;
        self.s.resize(rows * o, 0.0);
        let mut cost = vec![0.0f32; rows];
        for (r, c) in cost.iter_mut().enumerate() {
            let p = r / population;
            self.s[r * o..(r + 1) * o].copy_from_slice(&self.states[p * o..(p + 1) * o]);
            *c = xy_cost(&self.s[r * o..], &self.goals[p * 2..]);
        }
        for i in 0..l {
            self.rollout.skills(&self.s, &eps[i * zd..], l * zd, rows);
            self.rollout.step(&mut self.s, rows);
            for (r, c) in cost.iter_mut().enumerate() {
                *c = c.min(xy_cost(&self.s[r * o..], &self.goals[(r / population) * 2..]));
            }
        }
        for (sc, c) in scores.iter_mut().zip(&cost) {
            *sc = -c;
        }
    }
    fn dim(&self) -> usize {
        self.rollout.model.cfg.skill_dim
    }
    fn problems(&self) -> usize {
        self.states.len() / self.rollout.model.cfg.obs_dim
    }
}

/// What one decision chose, for the trial's record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OposmDecision {
    pub t: usize,
    pub xy: [f32; 2],
    /// The best candidate's predicted closest approach to the goal (metres).
    pub predicted_min_distance: f32,
    /// RMS of the executed whitened skill.
    pub skill_eps_rms: f32,
}

/// OPOSM's MPC as a `BatchPolicy`.
pub struct OposmPolicy {
    pub ck: OposmCheckpoint,
    model: OposmModel,
    pub cfg: OposmPlanConfig,
    cem_ws: CemWorkspace,
    /// The skill each environment executes until the next decision, `[n][Z]`, and the
    /// whitened first skill of the plan it came from.
    z: Vec<f32>,
    eps0: Vec<f32>,
    policy_in: Vec<f32>,
    policy: TowerCache,
    /// Per-environment streams for the actions' noise.
    rngs: Vec<rand_chacha::ChaCha8Rng>,
    decisions: Vec<Vec<OposmDecision>>,
    decision_count: u64,
}

impl OposmPolicy {
    pub fn new(ck: OposmCheckpoint, cfg: OposmPlanConfig) -> anyhow::Result<Self> {
        cfg.validate("the OPOSM planner")?;
        let model = OposmModel::new(&ck.config.model);
        Ok(OposmPolicy {
            ck,
            model,
            cfg,
            cem_ws: CemWorkspace::default(),
            z: vec![],
            eps0: vec![],
            policy_in: vec![],
            policy: TowerCache::default(),
            rngs: vec![],
            decisions: vec![],
            decision_count: 0,
        })
    }

    /// Each environment's decisions so far.
    pub fn decision_log(&self, i: usize) -> &[OposmDecision] {
        &self.decisions[i]
    }

    /// Plan for every environment and set the skills they execute next.
    fn decide(&mut self, t: usize, obs: &[f32], goals: &[f32], trial_seeds: &[u64]) {
        let (n, o, zd) = (trial_seeds.len(), self.model.cfg.obs_dim, self.model.cfg.skill_dim);
        // A seed per (trial, decision): a trial's plans do not depend on its batch.
        let seeds: Vec<u64> = trial_seeds.iter().map(|s| s.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (t as u64 / self.cfg.replan_every as u64)).collect();
        let mut rollout = OposmRollout::new(&self.model, &self.ck.params);
        let plans = {
            let mut obj = MinDistanceObjective::new(&mut rollout, obs, goals, self.cfg.cem.horizon);
            optimise(&self.cfg.cem, &mut obj, &seeds, None, &mut self.cem_ws)
        };
        // The executed skill: the mean plan's first eps through the prior at the real state.
        let eps0: Vec<f32> = plans.iter().flat_map(|p| p.mean[..zd].iter().copied()).collect();
        let z = rollout.skills(obs, &eps0, zd, n).to_vec();
        self.z = z;
        self.eps0 = eps0;
        for (i, p) in plans.iter().enumerate() {
            self.decisions[i].push(OposmDecision {
                t,
                xy: [obs[i * o], obs[i * o + 1]],
                predicted_min_distance: (2.0 * (-p.best_score).max(0.0)).sqrt(),
                skill_eps_rms: crate::cem::rms(&p.mean[..zd]),
            });
        }
        self.decision_count += 1;
    }
}

impl BatchPolicy for OposmPolicy {
    fn method(&self) -> Method {
        Method::Oposm
    }
    fn obs_dim(&self) -> usize {
        self.model.cfg.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.model.cfg.act_dim
    }
    fn begin(&mut self, n: usize) {
        self.decisions = vec![Vec::new(); n];
        self.rngs.clear();
    }
    fn act(&mut self, t: usize, obs: &[f32], goals: &[f32], trial_seeds: &[u64], actions: &mut [f32]) -> bool {
        let (n, o, a, zd) = (trial_seeds.len(), self.model.cfg.obs_dim, self.model.cfg.act_dim, self.model.cfg.skill_dim);
        if self.rngs.len() != n {
            self.rngs = trial_seeds.iter().map(|&s| rand_chacha::ChaCha8Rng::seed_from_u64(s ^ 0xac71_0e5e)).collect();
        }
        let decided = t.is_multiple_of(self.cfg.replan_every);
        if decided {
            self.decide(t, obs, goals, trial_seeds);
        }
        let w = o + zd;
        self.policy_in.resize(n * w, 0.0);
        for i in 0..n {
            self.policy_in[i * w..i * w + o].copy_from_slice(&obs[i * o..(i + 1) * o]);
            self.policy_in[i * w + o..(i + 1) * w].copy_from_slice(&self.z[i * zd..(i + 1) * zd]);
        }
        self.model.policy.forward(&self.ck.params, &self.policy_in, n, &mut self.policy);
        let (mean, std) = (self.policy.mean(), &self.policy.std);
        let padded = a + a % 2;
        let (mut bits, mut normal) = (vec![0u32; padded], vec![0.0f32; padded]);
        for i in 0..n {
            if self.cfg.action == ActionChoice::Sample {
                self.rngs[i].fill(&mut bits[..]);
                box_muller(&bits, &mut normal);
            }
            for d in 0..a {
                let noise = if self.cfg.action == ActionChoice::Sample { std[i * a + d] * normal[d] } else { 0.0 };
                actions[i * a + d] = mean[i * a + d] + noise;
            }
        }
        decided
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use salt_shared::oposm::OposmConfig;

    fn tiny_model(o: usize) -> (OposmModel, Vec<f32>) {
        let mut cfg = OposmConfig::preset("oposm-tiny").unwrap().model;
        (cfg.obs_dim, cfg.act_dim) = (o, 2);
        let m = OposmModel::new(&cfg);
        let p = m.layout.init(3);
        (m, p)
    }

    /// Set a tower's output to `bias` whatever its input: zero the last layers' weights.
    fn constant_output(m: &OposmModel, p: &mut [f32], block: &str, part: &str, bias: &[f32]) {
        let w = m.layout.find(&format!("{block}.{part}.2.weight")).unwrap().range();
        p[w].fill(0.0);
        let b = m.layout.find(&format!("{block}.{part}.2.bias")).unwrap().range();
        p[b].copy_from_slice(bias);
    }

    /// A hand-built dynamics: the prior says mu = 0 and sigma = softplus(0.5413) = 1, the
    /// dynamics moves every state to the same point whatever the skill. The cost of a plan is
    /// then the minimum of the start's cost and that point's, whichever is nearer the goal.
    #[test]
    fn the_cost_is_the_minimum_over_the_start_and_the_predicted_states() {
        let o = 3;
        let (m, mut p) = tiny_model(o);
        let zd = m.cfg.skill_dim;
        constant_output(&m, &mut p, "prior", "mean_layer", &vec![0.0; zd]);
        constant_output(&m, &mut p, "prior", "sig_layer", &vec![0.5413; zd]);
        constant_output(&m, &mut p, "decoder.abstract_dynamics", "mean_layer", &[4.0, 0.0, 0.0]);
        let mut rollout = OposmRollout::new(&m, &p);
        let l = 3;
        let eps = vec![0.3; 2 * l * zd];
        // Problem 0 starts at (0, 0) with its goal at (5, 0): the predicted (4, 0) is nearer, cost 0.5.
        // Problem 1 starts at (10, 0) with its goal at (10, 1): the start is nearer, cost 0.5 * 1.
        let states = [0.0, 0.0, 0.0, 10.0, 0.0, 0.0];
        let goals = [5.0, 0.0, 10.0, 1.0];
        let mut obj = MinDistanceObjective::new(&mut rollout, &states, &goals, l);
        let mut scores = vec![0.0; 2];
        obj.evaluate(&eps, 1, &mut scores);
        assert!((scores[0] + 0.5).abs() < 1e-4, "{scores:?}");
        assert!((scores[1] + 0.5).abs() < 1e-4, "{scores:?}");
        // Moved so that the predicted point is on the goal: cost 0.
        constant_output(&m, &mut p, "decoder.abstract_dynamics", "mean_layer", &[5.0, 0.0, 0.0]);
        let mut rollout = OposmRollout::new(&m, &p);
        let mut obj = MinDistanceObjective::new(&mut rollout, &states[..3], &goals[..2], l);
        obj.evaluate(&eps[..l * zd], 1, &mut scores[..1]);
        assert!(scores[0].abs() < 1e-4, "{scores:?}");
    }

    /// The prior maps eps at each *predicted* state, and the executed z is taken at the real one:
    /// with a prior whose mean is the state's first entry (and unit sigma), the second skill of
    /// a plan starts from the dynamics' prediction, not from the real state.
    #[test]
    fn eps_map_through_the_prior_at_predicted_states_and_the_executed_z_at_the_real_state() {
        let o = 2;
        let (m, mut p) = tiny_model(o);
        let zd = m.cfg.skill_dim;
        // Prior mean = s[0] in every entry: a trunk that passes s[0] through ReLU (s[0] > 0) and a
        // mean tower that passes the trunk's first unit on.
        let h = m.cfg.hidden;
        for name in ["prior.layers.0.weight", "prior.layers.2.weight", "prior.mean_layer.0.weight"] {
            let r = m.layout.find(name).unwrap().range();
            p[r.clone()].fill(0.0);
            p[r.start] = 1.0; // entry [0][0]: unit 0 carries s[0]
        }
        for name in ["prior.layers.0.bias", "prior.layers.2.bias", "prior.mean_layer.0.bias", "prior.mean_layer.2.bias"] {
            let r = m.layout.find(name).unwrap().range();
            p[r].fill(0.0);
        }
        let w = m.layout.find("prior.mean_layer.2.weight").unwrap().range();
        p[w.clone()].fill(0.0);
        for d in 0..zd {
            p[w.start + d * h] = 1.0; // column 0 of every output row
        }
        constant_output(&m, &mut p, "prior", "sig_layer", &vec![0.5413; zd]);
        // Dynamics: every state goes to (7, 0).
        constant_output(&m, &mut p, "decoder.abstract_dynamics", "mean_layer", &[7.0, 0.0]);
        let mut r = OposmRollout::new(&m, &p);
        let mut s = vec![2.0, 0.0];
        let eps = vec![0.5; zd];
        let z0 = r.skills(&s, &eps, zd, 1).to_vec();
        assert!(z0.iter().all(|z| (z - 2.5).abs() < 1e-3), "z_0 = mu(s_real) + eps: {z0:?}");
        r.step(&mut s, 1);
        assert!((s[0] - 7.0).abs() < 1e-4, "predicted state {s:?}");
        let z1 = r.skills(&s, &eps, zd, 1).to_vec();
        assert!(z1.iter().all(|z| (z - 7.5).abs() < 1e-3), "z_1 = mu(s_predicted) + eps: {z1:?}");

        // The policy's executed skill comes from the prior at the real state (2, 0), whatever the
        // plan's later states: mu = 2, so z = 2 + eps_0.
        let ck = OposmCheckpoint {
            config: OposmConfig { model: m.cfg.clone(), train: OposmConfig::preset("oposm-tiny").unwrap().train },
            params: p.clone(),
            adam: None,
            state: Default::default(),
        };
        let cfg =
            OposmPlanConfig { cem: CemConfig { iterations: 2, population: 8, horizon: 2, ..OposmPlanConfig::default().cem }, ..Default::default() };
        let mut pol = OposmPolicy::new(ck, cfg).unwrap();
        pol.begin(1);
        let mut act = vec![0.0; 2];
        assert!(pol.act(0, &[2.0, 0.0], &[9.0, 0.0], &[4], &mut act), "decides at step 0");
        assert_eq!(pol.eps0.len(), zd);
        for (z, e) in pol.z.iter().zip(&pol.eps0) {
            assert!((z - (2.0 + e)).abs() < 1e-3, "z {z} vs 2 + eps {e}");
        }
        assert!(!pol.act(1, &[2.1, 0.0], &[9.0, 0.0], &[4], &mut act), "no decision until replan_every steps");
        assert_eq!(pol.decision_log(0).len(), 1);
    }
}
