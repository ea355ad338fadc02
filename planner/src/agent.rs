//! A loaded SALT model for acting: checks against the environment, the batched planner and the
//! skill-conditioned policy.

use crate::cem::{optimise, shifted, CemConfig, CemWorkspace, Plan, SearchSpace, Start};
use crate::rollout::{first_skills, whiten, RolloutTiles, SaltObjective};
use anyhow::{bail, Result};
use salt_shared::nn::amx::MatmulPrecision;
use salt_shared::nn::mlp::GaussianMlpCache;
use salt_shared::nn::params::packed_matrices;
use salt_shared::salt::{Checkpoint, PolicyActor, ProposalInput, SaltModel};
use salt_sim::EnvConfig;

pub struct Agent {
    pub model: SaltModel,
    pub ck: Checkpoint,
    /// `ck.params` with every matrix transposed, for the few-row products of acting and planning.
    packed: Vec<f32>,
    /// The rollout networks in bf16 tiles where planning runs bf16 products (`use_matmul`).
    tiles: Option<RolloutTiles>,
    pool: rayon::ThreadPool,
    cem_ws: CemWorkspace,
    actor: PolicyActor,
    skills_flat: Vec<f32>,
    /// Where set, CEM searches this space's coordinates rather than the whole whitened skill
    /// space (`plan_in`).
    search_space: Option<Box<dyn SearchSpace>>,
}

impl Agent {
    pub fn new(ck: Checkpoint, threads: usize) -> Result<Self> {
        let threads = salt_shared::checked_threads(threads)?;
        let model = SaltModel::new(&ck.config.model);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        let packed = packed_matrices(&model.layout, &ck.params);
        Ok(Agent {
            model,
            ck,
            packed,
            tiles: None,
            pool,
            cem_ws: CemWorkspace::default(),
            actor: PolicyActor::default(),
            skills_flat: Vec::new(),
            search_space: None,
        })
    }

    /// The precision of the planner's products: f32 (the default), or bf16 inputs with f32 sums
    /// on AMX tiles or AVX512-BF16 (an error where the CPU has neither). Acting and the plan's first skill stay f32.
    pub fn use_matmul(&mut self, precision: MatmulPrecision) -> Result<()> {
        self.tiles = RolloutTiles::for_precision(&self.model, &self.ck.params, precision)?;
        Ok(())
    }

    pub fn matmul(&self) -> MatmulPrecision {
        if self.tiles.is_some() {
            MatmulPrecision::Bf16
        } else {
            MatmulPrecision::F32
        }
    }

    /// The checkpoint must have been trained for this environment's observation/action sizes.
    pub fn check_env(&self, env: &EnvConfig, checkpoint: &str) -> Result<()> {
        let m = &self.ck.config.model;
        env.check_model_dims(m.obs_dim, m.act_dim, checkpoint)
    }

    pub fn params(&self) -> &[f32] {
        &self.ck.params
    }

    /// The parameters with every matrix packed for inference (`params::packed_matrices`).
    pub fn packed(&self) -> &[f32] {
        &self.packed
    }

    /// Whether this checkpoint can plan with `cfg`: a search that starts from the skill
    /// proposal needs one, and a search in a skill basis has no whitened start (`source`
    /// names the checkpoint).
    pub fn check_planner(&self, cfg: &CemConfig, source: &str) -> Result<()> {
        if let Some(space) = &self.search_space {
            space.check(cfg).map_err(|e| anyhow::anyhow!("{source}: {e}"))?;
        }
        if cfg.start == Start::Proposal {
            self.require_rollable_proposal(source, "planning from the skill proposal")?;
        }
        Ok(())
    }

    /// Plan in the coordinates of `space` from now on (a skill basis: each skill of a
    /// candidate is the data's mean whitened skill plus a combination of the basis's axes).
    pub fn plan_in(&mut self, space: Box<dyn SearchSpace>) -> Result<()> {
        if space.skill_dim() != self.model.cfg.skill_dim {
            bail!("the search space makes {}-value skills; this checkpoint's have {}", space.skill_dim(), self.model.cfg.skill_dim);
        }
        self.search_space = Some(space);
        Ok(())
    }

    /// An error naming `source` and what needed it where the checkpoint has no skill proposal
    /// that can be rolled out through the dynamics: the later skills of a rollout come from
    /// imagined abstract states, which have no observation to read.
    pub fn require_rollable_proposal(&self, source: &str, what: &str) -> Result<()> {
        self.require_proposal(source, what)?;
        if self.model.cfg.skill_proposal_input != ProposalInput::State {
            bail!("{source}: {what} needs a skill proposal that reads the abstract state; this one reads the observation");
        }
        Ok(())
    }

    /// An error naming `source` and what needed it where the checkpoint has no skill proposal.
    pub fn require_proposal(&self, source: &str, what: &str) -> Result<()> {
        if self.model.proposal.is_none() {
            bail!("{source}: {what} needs a checkpoint with a skill proposal (`salt probe fit-proposal` adds one); this one has none");
        }
        Ok(())
    }

    /// Plan for several problems at once (one seed each); returns the first skill of each plan
    /// and the plans.
    pub fn plan(&mut self, cfg: &CemConfig, s0: &[f32], goals_norm: &[f32], seeds: &[u64], warm: Option<&[Vec<f32>]>) -> (Vec<Vec<f32>>, Vec<Plan>) {
        let mut obj = SaltObjective::new(
            &self.model,
            &self.ck.params,
            &self.packed,
            self.tiles.as_ref(),
            s0.to_vec(),
            goals_norm.to_vec(),
            cfg.horizon,
            &self.pool,
        )
        .with_plan_score(cfg.plan_score);
        let init: Option<Vec<Vec<f32>>> = match cfg.start {
            Start::Proposal => Some(self.proposal_plans(s0, goals_norm, cfg.horizon).expect("check_planner() found a proposal")),
            Start::Prior if cfg.warm_start => warm.map(|w| w.iter().map(|m| shifted(m, self.model.cfg.skill_dim)).collect()),
            Start::Prior => None,
        };
        // Sampling and refitting run on the same pool as the rollout: two pools on two cores
        // would leave one pool's spinning workers competing with the other's work.
        let ws = &mut self.cem_ws;
        let plans = match &self.search_space {
            Some(space) => self.pool.install(|| space.optimise(cfg, &mut obj, seeds, ws)),
            None => self.pool.install(|| optimise(cfg, &mut obj, seeds, init.as_deref(), ws)),
        };
        let zd = self.model.cfg.skill_dim;
        let eps0: Vec<Vec<f32>> = plans.iter().map(|p| p.executed(cfg.execute)[..zd].to_vec()).collect();
        (first_skills(&self.model, &self.ck.params, s0, &eps0), plans)
    }

    /// Policy means (clipped to the action box) for normalised observations and skills.
    pub fn act(&mut self, obs_norm: &[f32], skills: &[Vec<f32>], actions: &mut [f32]) {
        self.skills_flat.clear();
        skills.iter().for_each(|z| self.skills_flat.extend_from_slice(z));
        self.actor.act(&self.model, &self.ck.params, &self.packed, obs_norm, &self.skills_flat, actions);
    }

    /// Replace the weights (published by the learner online); same layout as the checkpoint's.
    pub fn set_params(&mut self, params: &[f32]) {
        assert_eq!(params.len(), self.ck.params.len(), "weights of another layout");
        self.ck.params.copy_from_slice(params);
        self.packed = packed_matrices(&self.model.layout, &self.ck.params);
        if self.tiles.is_some() {
            // The bf16 engine was found when the tiles were first made.
            self.tiles = Some(RolloutTiles::repack(&self.model, &self.ck.params));
        }
    }

    /// The score model's distance to the goal (metres) after one skill from each start state:
    /// `-score(S, z, g) * score_scale`, the prediction a plan's first segment can be checked by.
    pub fn predicted_distances(&self, s: &[f32], skills: &[Vec<f32>], goals_norm: &[f32]) -> Vec<f64> {
        let c = &self.model.cfg;
        let (sd, gd) = (c.state_dim, c.goal_dim);
        let rows: Vec<f32> = skills
            .iter()
            .enumerate()
            .flat_map(|(i, z)| s[i * sd..(i + 1) * sd].iter().chain(z).chain(&goals_norm[i * gd..(i + 1) * gd]).copied().collect::<Vec<f32>>())
            .collect();
        let mut cache = GaussianMlpCache::default();
        self.model.score.mlp.forward(&self.ck.params[self.model.score.block.clone()], &rows, skills.len(), &mut cache);
        cache.head.mean[..skills.len()].iter().map(|&u| -(u as f64) * self.ck.norm.score_scale as f64).collect()
    }

    /// The skill proposal's mean skills mu_q(x, g) for each input (the abstract state, or the
    /// normalised observation: `ModelConfig::skill_proposal_input`) and normalised goal
    /// (`Method::Proposal`); None where the checkpoint has no proposal.
    pub fn proposal_skills(&self, inputs: &[f32], goals_norm: &[f32]) -> Option<Vec<Vec<f32>>> {
        let proposal = self.model.proposal.as_ref()?;
        let c = &self.model.cfg;
        let (xd, gd, zd) = (c.proposal_input_dim(), c.goal_dim, c.skill_dim);
        let n = inputs.len() / xd;
        let rows: Vec<f32> = (0..n).flat_map(|i| inputs[i * xd..(i + 1) * xd].iter().chain(&goals_norm[i * gd..(i + 1) * gd]).copied()).collect();
        let mut cache = GaussianMlpCache::default();
        proposal.mlp.forward(&self.ck.params[proposal.block.clone()], &rows, n, &mut cache);
        Some(cache.head.mean[..n * zd].chunks(zd).map(<[f32]>::to_vec).collect())
    }

    /// For each problem, `horizon` skills of the proposal rolled out through the dynamics
    /// (means) from its start state, each whitened by the prior at its state,
    /// eps_l = (mu_q(S_l, g) - mu(S_l)) / sigma(S_l): `[problem][l * skill + d]`, a CEM start.
    pub fn proposal_plans(&self, s0: &[f32], goals_norm: &[f32], horizon: usize) -> Option<Vec<Vec<f32>>> {
        let zd = self.model.cfg.skill_dim;
        let n = s0.len() / self.model.cfg.state_dim;
        let mut plans = vec![Vec::with_capacity(horizon * zd); n];
        let mut prior_c = GaussianMlpCache::default();
        let pp = &self.ck.params[self.model.prior.block.clone()];
        self.proposal_rollout(s0, goals_norm, horizon, |s, z| {
            self.model.prior.mlp.forward(pp, s, n, &mut prior_c);
            for (i, (plan, zi)) in plans.iter_mut().zip(z).enumerate() {
                let (mu, sigma) = (&prior_c.head.mean[i * zd..(i + 1) * zd], &prior_c.head.std[i * zd..(i + 1) * zd]);
                plan.extend(whiten(zi, mu, sigma));
            }
        })?;
        Some(plans)
    }

    /// For each problem, `horizon` skills of the proposal rolled out through the dynamics
    /// (means) from its start state, as skills: `[problem][segment][skill]` laid end to end,
    /// the layout `rollout::sequence_scores` scores (`Method::Subgoals`).
    pub fn proposal_sequences(&self, s0: &[f32], goals_norm: &[f32], horizon: usize) -> Option<Vec<f32>> {
        let zd = self.model.cfg.skill_dim;
        let n = s0.len() / self.model.cfg.state_dim;
        let mut sequences = vec![0.0f32; n * horizon * zd];
        let mut l = 0;
        self.proposal_rollout(s0, goals_norm, horizon, |_, z| {
            for (i, zi) in z.iter().enumerate() {
                sequences[(i * horizon + l) * zd..(i * horizon + l + 1) * zd].copy_from_slice(zi);
            }
            l += 1;
        })?;
        Some(sequences)
    }

    /// The proposal's skill at each problem's state, then the dynamics' mean next state, for
    /// `horizon` segments; `each` sees every segment's states and skills. None where the
    /// checkpoint has no proposal.
    fn proposal_rollout(&self, s0: &[f32], goals_norm: &[f32], horizon: usize, mut each: impl FnMut(&[f32], &[Vec<f32>])) -> Option<()> {
        let sd = self.model.cfg.state_dim;
        let n = s0.len() / sd;
        let mut s = s0.to_vec();
        let mut dyn_c = GaussianMlpCache::default();
        let pd = &self.ck.params[self.model.dynamics.block.clone()];
        for _ in 0..horizon {
            let z = self.proposal_skills(&s, goals_norm)?;
            each(&s, &z);
            let sz: Vec<f32> = (0..n).flat_map(|i| s[i * sd..(i + 1) * sd].iter().chain(&z[i]).copied()).collect();
            self.model.dynamics.mlp.forward(pd, &sz, n, &mut dyn_c);
            s.copy_from_slice(&dyn_c.head.mean[..n * sd]);
        }
        Some(())
    }

    /// The skill prior's standard deviations sigma(S) at one abstract state `s`: the scale of
    /// the planner's whitened space there.
    pub fn prior_std(&self, s: &[f32]) -> Vec<f32> {
        self.prior_at(s).1
    }

    /// The skill prior's means mu(S) and standard deviations sigma(S) at one abstract state.
    pub fn prior_at(&self, s: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let mut cache = GaussianMlpCache::default();
        self.model.prior.mlp.forward(&self.ck.params[self.model.prior.block.clone()], s, 1, &mut cache);
        let zd = self.model.cfg.skill_dim;
        (cache.head.mean[..zd].to_vec(), cache.head.std[..zd].to_vec())
    }

    /// Skills sampled from the prior p(z | S) (the low-level-policy baseline).
    pub fn prior_skills(&self, s: &[f32], rng: &mut impl rand::Rng) -> Vec<Vec<f32>> {
        let zd = self.model.cfg.skill_dim;
        let n = s.len() / self.model.cfg.state_dim;
        let eps: Vec<Vec<f32>> = (0..n).map(|_| (0..zd).map(|_| rng.sample::<f32, _>(rand_distr::StandardNormal)).collect()).collect();
        first_skills(&self.model, &self.ck.params, s, &eps)
    }
}
