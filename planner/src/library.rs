//! The data's skills as a planner's candidates (`salt eval --method library`; beyond the
//! paper's protocol): the encoders read every training window of a dataset once, each window's
//! first boundary state S_0 and its K skills (posterior means) are kept, and at a decision the
//! windows whose S_0 lies nearest the agent's abstract state offer their skill sequences. The
//! model scores each as CEM scores a plan, and the policy executes the best one's first skill.
//!
//! Why: CEM searches skills made in the whitened space, where the score model can be exploited;
//! among the skills the behaviour policy really takes (`Method::Choice`, which looks ahead in
//! the simulator) the model ranks well. A library of the data's skills gives the planner such
//! candidates from the dataset alone, with no look-ahead in the environment.

use crate::agent::Agent;
use anyhow::Result;
use salt_learner::fit::{checkpoint_windows, read_posteriors};
use salt_shared::dataset::Dataset;

pub struct SkillLibrary {
    /// Each window's first boundary state, `[window][state]`.
    states: Vec<f32>,
    /// Each window's skills, `[window][segment][skill]`.
    sequences: Vec<f32>,
    state_dim: usize,
    /// Floats per window's sequence: K skills.
    width: usize,
}

impl SkillLibrary {
    /// At most `max_windows` of the checkpoint's training windows of `ds` (its own split and
    /// stride, evenly spread over them), read by the agent's encoders. `source` names the
    /// dataset in errors.
    pub fn build(agent: &Agent, ds: &Dataset, source: &str, max_windows: usize) -> Result<Self> {
        let windows = checkpoint_windows(&agent.ck, ds, source)?;
        let every = windows.train.len().div_ceil(max_windows.max(1)).max(1);
        let starts: Vec<usize> = windows.train.iter().step_by(every).copied().collect();
        let p = read_posteriors(&agent.model, &agent.ck, ds, &windows, &starts);
        let c = &agent.model.cfg;
        let (sd, k, zd) = (c.state_dim, c.segments, c.skill_dim);
        let states = p.states.chunks(sd * (k + 1)).flat_map(|w| w[..sd].to_vec()).collect();
        Ok(SkillLibrary { states, sequences: p.skill_means, state_dim: sd, width: k * zd })
    }

    pub fn len(&self) -> usize {
        self.states.len() / self.state_dim
    }

    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    /// The `n` windows whose first state lies nearest `s` (Euclidean), nearest first.
    pub fn nearest(&self, s: &[f32], n: usize) -> Vec<usize> {
        let sd = self.state_dim;
        let d2: Vec<f32> = self.states.chunks(sd).map(|w| w.iter().zip(s).map(|(a, b)| (a - b) * (a - b)).sum()).collect();
        let mut idx: Vec<usize> = (0..d2.len()).collect();
        let n = n.min(idx.len());
        if n == 0 {
            return vec![];
        }
        idx.select_nth_unstable_by(n - 1, |&a, &b| d2[a].total_cmp(&d2[b]));
        idx.truncate(n);
        idx.sort_by(|&a, &b| d2[a].total_cmp(&d2[b]));
        idx
    }

    /// The chosen windows' skill sequences laid end to end, `[candidate][segment][skill]`.
    pub fn sequences(&self, windows: &[usize]) -> Vec<f32> {
        windows.iter().flat_map(|&w| self.sequences[w * self.width..(w + 1) * self.width].iter().copied()).collect()
    }

    /// Window `w`'s first boundary state.
    pub fn state(&self, w: usize) -> &[f32] {
        &self.states[w * self.state_dim..(w + 1) * self.state_dim]
    }
}
