//! The data's skills, chosen for the low-level policy: how well SALT's policy reaches goals when
//! a planner picks exactly the skills the behaviour policy's data would have.
//!
//! Every H steps, each environment's state is copied into a shadow environment, the behaviour
//! policy that made the data (without its action noise) is run there towards the trial's goal
//! for one training window (K*H steps), and the skill encoder's posterior mean z_0 of that window
//! is what SALT's policy executes for the next H steps in the real environment. With a perfect
//! model and planner, SALT can only do as well as this; with a perfect policy, this reaches the
//! goal as often as the behaviour policy does.

use crate::agent::Agent;
use anyhow::Result;
use salt_shared::salt::data::fill_window;
use salt_shared::salt::{Batch, Pass, Workspace};
use salt_sim::controller::Behaviour;
use salt_sim::env::{EnvModel, MazeEnv};
use std::sync::Arc;

pub struct OracleSkills {
    behaviour: Behaviour,
    env: Arc<EnvModel>,
    /// The skills for the next segment, `[n][skill]`.
    pub skills: Vec<f32>,
    work: Workspace,
}

impl OracleSkills {
    pub fn new(behaviour: Behaviour, env: Arc<EnvModel>) -> Self {
        OracleSkills { behaviour, env, skills: Vec::new(), work: Workspace::default() }
    }

    /// What the behaviour policy does from each environment's current state, as the skill
    /// encoder reads it: one z_0 per environment into `skills`.
    pub fn look_ahead(&mut self, agent: &Agent, envs: &[MazeEnv]) -> Result<()> {
        let cfg = &agent.model.cfg;
        let (t, o, a, zd) = (cfg.window(), cfg.obs_dim, cfg.act_dim, cfg.skill_dim);
        let n = envs.len();
        let mut batch = Batch::zeros(cfg, n);
        let (mut obs, mut act) = (vec![0.0f32; (t + 1) * o], vec![0.0f32; t * a]);
        for (i, real) in envs.iter().enumerate() {
            let mut shadow = MazeEnv::new(self.env.clone());
            shadow.set_state(real.qpos(), real.qvel())?;
            shadow.set_goal(real.goal());
            let mut controller = self.behaviour.controller(&shadow)?;
            for ti in 0..t {
                shadow.write_observation(&mut obs[ti * o..(ti + 1) * o]);
                controller.act(&shadow, &mut act[ti * a..(ti + 1) * a]);
                shadow.step(&act[ti * a..(ti + 1) * a])?;
            }
            shadow.write_observation(&mut obs[t * o..]);
            let g = real.goal();
            fill_window(&agent.ck.norm, cfg, &obs, &act, &[g[0] as f32, g[1] as f32], &mut batch, i);
        }
        agent.model.encode(&agent.ck.params, &batch, 0, Pass::PosteriorMeans, &mut self.work);
        // Skills are laid out `[segment][window][skill]`: the first segment's are the first n.
        self.skills.clear();
        self.skills.extend_from_slice(&self.work.skills()[..n * zd]);
        Ok(())
    }
}
