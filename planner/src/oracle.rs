//! The data's skills, chosen for the low-level policy: how well SALT's policy reaches goals when
//! a planner picks exactly the skills the behaviour policy's data would have, and how well SALT's
//! model picks among such skills.
//!
//! Every H steps, each environment's state is copied into shadow environments, the behaviour
//! policy that made the data (without its action noise) is run there for one training window
//! (K*H steps), and the skill encoder reads that window's skills (posterior means). The first
//! look-ahead heads for the trial's goal: its z_0 is the oracle's skill. With a perfect model and
//! planner, SALT can only do as well as that; with a perfect policy, it reaches the goal as often
//! as the behaviour policy does. Further look-aheads head for random free cells, as the data's
//! re-targeted episodes do: they are the candidates among which the model's choice is measured.

use crate::agent::Agent;
use anyhow::Result;
use rand::{Rng, SeedableRng};
use salt_shared::salt::data::fill_window;
use salt_shared::salt::{Batch, Pass, Workspace};
use salt_sim::controller::Behaviour;
use salt_sim::env::{EnvModel, MazeEnv};
use std::sync::Arc;

pub struct OracleSkills {
    behaviour: Behaviour,
    env: Arc<EnvModel>,
    /// Look-aheads per environment: the first towards the goal, the others towards random cells.
    candidates: usize,
    /// The maze's free cells, where the random look-aheads head.
    free: Vec<salt_shared::maze::Cell>,
    /// The skills read off each look-ahead, `[env][candidate][segment][skill]`.
    sequences: Vec<f32>,
    /// Where each look-ahead took the robot: its distance to the trial's goal at each
    /// segment's end, measured as the score model was taught to, `[env][candidate][segment]`.
    outcomes: Vec<f32>,
    work: Workspace,
}

impl OracleSkills {
    /// One look-ahead per environment, towards its goal (the oracle).
    pub fn new(behaviour: Behaviour, env: Arc<EnvModel>) -> Self {
        Self::with_candidates(behaviour, env, 1)
    }

    /// `candidates` look-aheads per environment (at least 1): the goal's, then random cells'.
    pub fn with_candidates(behaviour: Behaviour, env: Arc<EnvModel>, candidates: usize) -> Self {
        let free = env.maze.free_cells();
        OracleSkills { behaviour, env, candidates: candidates.max(1), free, sequences: Vec::new(), outcomes: Vec::new(), work: Workspace::default() }
    }

    pub fn candidates(&self) -> usize {
        self.candidates
    }

    /// What the behaviour policy does from each environment's current state, as the skill
    /// encoder reads it. `seeds` (one per environment) and `t` choose the random cells, so an
    /// environment's candidates do not depend on its batch.
    pub fn look_ahead(&mut self, agent: &Agent, envs: &[MazeEnv], seeds: &[u64], t: usize) -> Result<()> {
        let cfg = &agent.model.cfg;
        let (window, o, a, zd, k, c) = (cfg.window(), cfg.obs_dim, cfg.act_dim, cfg.skill_dim, cfg.segments, self.candidates);
        let (h, n) = (cfg.segment_len, envs.len());
        self.outcomes.clear();
        let mut batch = Batch::zeros(cfg, n * c);
        let (mut obs, mut act) = (vec![0.0f32; (window + 1) * o], vec![0.0f32; window * a]);
        for (i, real) in envs.iter().enumerate() {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seeds[i].wrapping_mul(1_000_003).wrapping_add(t as u64) ^ 0xca9d);
            for j in 0..c {
                let target = if j == 0 { real.goal() } else { self.env.maze.cell_to_xy(self.free[rng.random_range(0..self.free.len())]) };
                let mut shadow = MazeEnv::new(self.env.clone());
                shadow.set_state(real.qpos(), real.qvel())?;
                shadow.set_goal(target);
                let mut controller = self.behaviour.controller(&shadow)?;
                for ti in 0..window {
                    shadow.write_observation(&mut obs[ti * o..(ti + 1) * o]);
                    controller.act(&shadow, &mut act[ti * a..(ti + 1) * a]);
                    shadow.step(&act[ti * a..(ti + 1) * a])?;
                }
                shadow.write_observation(&mut obs[window * o..]);
                let g = real.goal();
                let goal = [g[0] as f32, g[1] as f32];
                self.outcomes.extend((1..=k).map(|s| agent.ck.norm.distance(&obs[s * h * o..s * h * o + 2], &goal)));
                fill_window(&agent.ck.norm, cfg, &obs, &act, &goal, &mut batch, i * c + j);
            }
        }
        agent.model.encode(&agent.ck.params, &batch, 0, Pass::PosteriorMeans, &mut self.work);
        // The encoder lays skills out `[segment][window][skill]`.
        let skills = self.work.skills();
        self.sequences.clear();
        for w in 0..n * c {
            for s in 0..k {
                self.sequences.extend_from_slice(&skills[(s * n * c + w) * zd..(s * n * c + w + 1) * zd]);
            }
        }
        Ok(())
    }

    /// Environment `i`'s candidate skill sequences, `[candidate][segment][skill]`; the first is
    /// the goal's.
    pub fn sequences(&self, i: usize, segments: usize, skill_dim: usize) -> &[f32] {
        let per = self.candidates * segments * skill_dim;
        &self.sequences[i * per..(i + 1) * per]
    }

    /// Environment `i`'s look-aheads' distances to the goal at each segment's end,
    /// `[candidate][segment]`, in the order of `sequences`.
    pub fn outcomes(&self, i: usize, segments: usize) -> &[f32] {
        let per = self.candidates * segments;
        &self.outcomes[i * per..(i + 1) * per]
    }
}
