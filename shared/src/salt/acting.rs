//! Acting with a SALT model at run time, shared by the evaluation harness and the sim workers:
//! the skill-conditioned low-level policy (`PolicyActor`) and the MPC loop around it
//! (`MpcActor`: normalise, filter S_k, decide every H steps, act), with the decision itself
//! behind `SkillSource` (local CEM in `salt eval`, the planner service in a sim worker).

use super::checkpoint::Checkpoint;
use super::data::Normalizer;
use super::filter::StateFilter;
use super::model::SaltModel;
use crate::nn::mlp::GaussianMlpCache;
use crate::nn::params::packed_matrices;

#[derive(Default)]
pub struct PolicyActor {
    input: Vec<f32>,
    cache: GaussianMlpCache,
}

impl PolicyActor {
    /// `obs_norm`: `[n][obs]`; `skills`: `[n][skill]`; writes `[n][act]` into `actions`.
    /// `packed`: the packed-matrix copy of `params` (`params::packed_matrices`).
    pub fn act(&mut self, model: &SaltModel, params: &[f32], packed: &[f32], obs_norm: &[f32], skills: &[f32], actions: &mut [f32]) {
        let c = &model.cfg;
        let (o, z, a) = (c.obs_dim, c.skill_dim, c.act_dim);
        let n = obs_norm.len() / o;
        assert_eq!(skills.len(), n * z, "one skill per observation");
        self.input.resize(n * (o + z), 0.0);
        for e in 0..n {
            self.input[e * (o + z)..e * (o + z) + o].copy_from_slice(&obs_norm[e * o..(e + 1) * o]);
            self.input[e * (o + z) + o..(e + 1) * (o + z)].copy_from_slice(&skills[e * z..(e + 1) * z]);
        }
        let block = model.policy.block.clone();
        model.policy.mlp.infer_mean(&params[block.clone()], &packed[block], &self.input, o + z, n, &mut self.cache);
        for (dst, m) in actions.iter_mut().zip(&self.cache.head.mean[..n * a]) {
            *dst = m.clamp(-1.0, 1.0);
        }
    }
}

/// Where the skills come from at a decision.
pub trait SkillSource {
    /// `t`: the step; `at.states`: S_k per environment, `[n][state]` (the filter's posterior
    /// mean, or the normalised observation in the raw-state variant); `at.obs`, `at.goals`:
    /// normalised, `[n][obs]`, `[n][goal]`. Writes `[n][skill]` into `skills`; returns false if
    /// there are none because the run is stopping.
    fn decide(&mut self, t: usize, at: &DecisionInputs, skills: &mut [f32]) -> anyhow::Result<bool>;
}

/// What a decision is made from, all per environment and normalised.
pub struct DecisionInputs<'a> {
    pub states: &'a [f32],
    pub obs: &'a [f32],
    pub goals: &'a [f32],
}

/// What one `MpcActor::step` did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stepped {
    /// Actions written with the current skills.
    Acted,
    /// A decision was made (new skills), then actions written.
    Decided,
    /// The skill source had nothing (the run is stopping): no actions.
    Stopped,
}

/// SALT's MPC over `n` environments stepped together: every step it normalises the
/// observations, advances the abstract-state filter with (o_t, a_{t-1}), asks its skill source
/// for new skills every H steps, and acts with the low-level policy. It holds its own copy of
/// the weights (replaced by `set_params` when new ones are published).
pub struct MpcActor {
    pub model: SaltModel,
    params: Vec<f32>,
    packed: Vec<f32>,
    norm: Normalizer,
    n: usize,
    /// None in the raw-state variant, which decides from the normalised observation itself.
    filter: Option<StateFilter>,
    prev: Vec<f32>,
    obs_norm: Vec<f32>,
    goals_norm: Vec<f32>,
    states: Vec<f32>,
    skills: Vec<f32>,
    policy: PolicyActor,
    /// Cut the filter's history every this many steps (None: the whole episode); a training
    /// window's K*H unless set otherwise.
    filter_window: Option<usize>,
}

impl MpcActor {
    pub fn new(ck: &Checkpoint, n: usize) -> Self {
        let model = SaltModel::new(&ck.config.model);
        let c = model.cfg.clone();
        let filter = model.state_encoder.is_some().then(|| StateFilter::new(&model, n));
        MpcActor {
            packed: packed_matrices(&model.layout, &ck.params),
            params: ck.params.clone(),
            norm: ck.norm.clone(),
            n,
            filter,
            prev: vec![0.0; n * c.act_dim],
            obs_norm: vec![0.0; n * c.obs_dim],
            goals_norm: vec![0.0; n * c.goal_dim],
            states: vec![0.0; n * c.state_dim],
            skills: vec![0.0; n * c.skill_dim],
            policy: PolicyActor::default(),
            filter_window: Some(c.window()),
            model,
        }
    }

    /// Forget the filter's history every `window` steps (None: never within an episode; the
    /// default is K*H). Why: training reads each boundary state from a window's start, after at
    /// most K*H + 1 observations, while an episode's filter would otherwise run its GRU over up
    /// to a thousand, states it was never trained on; cut every K*H steps, a decision's S_k is
    /// read from the history a training window would have. On AntMaze this moved the skill
    /// proposal from 0 goals to some (docs/behaviour-policy.md).
    pub fn cut_history_every(&mut self, window: Option<usize>) {
        self.filter_window = window;
    }

    /// New weights (same layout); taken between steps, so a skill and the policy acting on it
    /// come from one version when the caller swaps them at a decision step.
    pub fn set_params(&mut self, params: &[f32]) {
        assert_eq!(params.len(), self.params.len(), "weights of another layout");
        self.params.copy_from_slice(params);
        self.packed = packed_matrices(&self.model.layout, &self.params);
    }

    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// Environment `env` starts a new episode: its history is forgotten.
    pub fn reset(&mut self, env: usize) {
        if let Some(f) = self.filter.as_mut() {
            f.reset(env, self.model.cfg.hidden);
        }
        let a = self.model.cfg.act_dim;
        self.prev[env * a..(env + 1) * a].fill(0.0);
    }

    /// One step of every environment. `obs`: raw `[n][obs]`; `goals`: raw `[n][goal]`; writes
    /// `[n][act]` into `actions` unless the source stopped.
    pub fn step(&mut self, t: usize, obs: &[f32], goals: &[f32], source: &mut dyn SkillSource, actions: &mut [f32]) -> anyhow::Result<Stepped> {
        if self.filter_window.is_some_and(|w| t > 0 && t.is_multiple_of(w)) {
            (0..self.n).for_each(|env| self.reset(env));
        }
        let c = &self.model.cfg;
        let (o, g, sd) = (c.obs_dim, c.goal_dim, c.state_dim);
        for i in 0..self.n {
            self.norm.obs(&obs[i * o..(i + 1) * o], &mut self.obs_norm[i * o..(i + 1) * o]);
            self.norm.goal(&goals[i * g..(i + 1) * g], &mut self.goals_norm[i * g..(i + 1) * g]);
        }
        if let Some(f) = self.filter.as_mut() {
            f.observe(&self.model, &self.params, &self.packed, &self.obs_norm, &self.prev);
        }
        let decide = t.is_multiple_of(c.segment_len);
        if decide {
            match &self.filter {
                Some(f) => self.states.copy_from_slice(f.state().0),
                // The raw-state variant: S_k is the normalised observation.
                None => (0..self.n).for_each(|i| self.states[i * sd..(i + 1) * sd].copy_from_slice(&self.obs_norm[i * o..(i + 1) * o])),
            }
            let at = DecisionInputs { states: &self.states, obs: &self.obs_norm, goals: &self.goals_norm };
            if !source.decide(t, &at, &mut self.skills)? {
                return Ok(Stepped::Stopped);
            }
        }
        let m = self.prev.len();
        self.policy.act(&self.model, &self.params, &self.packed, &self.obs_norm, &self.skills, &mut actions[..m]);
        self.prev.copy_from_slice(&actions[..m]);
        Ok(if decide { Stepped::Decided } else { Stepped::Acted })
    }

    /// S_k per environment at the last decision, `[n][state]`.
    pub fn states(&self) -> &[f32] {
        &self.states
    }

    /// The skills in use, `[n][skill]`.
    pub fn skills(&self) -> &[f32] {
        &self.skills
    }

    /// The normalised goals of the last step, `[n][goal]`.
    pub fn goals_norm(&self) -> &[f32] {
        &self.goals_norm
    }
}
