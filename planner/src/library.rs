//! The data's skills as a planner's candidates (`salt probe eval --method library`; beyond the
//! paper's protocol): the encoders read every training window of a dataset once, each window's
//! K skills (posterior means) are kept with its key, its first boundary state S_0 or its first
//! normalised observation, and at a decision the windows whose key lies nearest the agent's
//! offer their skill sequences. The model scores each as CEM scores a plan, and the policy
//! executes the best one's first skill.
//!
//! Why: CEM searches skills made in the whitened space, where the score model can be exploited;
//! among the skills the behaviour policy really takes (`Method::Choice`, which looks ahead in
//! the simulator) the model ranks well. A library of the data's skills gives the planner such
//! candidates from the dataset alone, with no look-ahead in the environment.

use crate::agent::Agent;
use anyhow::Result;
use salt_learner::fit::{checkpoint_windows, read_posteriors, Posteriors, SkillParts};
use salt_shared::dataset::Dataset;
use salt_shared::salt::ProposalInput;

/// The posterior skill means and boundary states of at most `max_windows` of the checkpoint's
/// training windows of `ds` (its own split and stride, evenly spread over them), as the agent's
/// encoders read them. `source` names the dataset in errors.
pub fn training_window_skills(agent: &Agent, ds: &Dataset, source: &str, max_windows: usize) -> Result<Posteriors> {
    let windows = checkpoint_windows(&agent.ck, ds, source)?;
    let every = windows.train.len().div_ceil(max_windows.max(1)).max(1);
    let starts: Vec<usize> = windows.train.iter().step_by(every).copied().collect();
    Ok(read_posteriors(&agent.model, &agent.ck, ds, &windows, &starts, SkillParts::Means))
}

pub struct SkillLibrary {
    /// What the windows are matched by: their first abstract state S_0, or their first
    /// normalised observation (the same choice as a skill proposal's input).
    pub key: ProposalInput,
    /// Each window's key, `[window][key]`.
    keys: Vec<f32>,
    /// Each window's skills, `[window][segment][skill]`.
    sequences: Vec<f32>,
    key_dim: usize,
    /// Floats per window's sequence: K skills.
    width: usize,
}

impl SkillLibrary {
    /// At most `max_windows` of the checkpoint's training windows of `ds` (its own split and
    /// stride, evenly spread over them), read by the agent's encoders and keyed by `key`.
    /// `source` names the dataset in errors.
    pub fn build(agent: &Agent, ds: &Dataset, source: &str, max_windows: usize, key: ProposalInput) -> Result<Self> {
        let p = training_window_skills(agent, ds, source, max_windows)?;
        let starts = &p.starts;
        let c = &agent.model.cfg;
        let (sd, k, zd, o) = (c.state_dim, c.segments, c.skill_dim, c.obs_dim);
        let (keys, key_dim) = match key {
            ProposalInput::State => (p.states.chunks(sd * (k + 1)).flat_map(|w| w[..sd].to_vec()).collect(), sd),
            ProposalInput::Observation => {
                let mut keys = vec![0.0f32; starts.len() * o];
                for (dst, &t) in keys.chunks_mut(o).zip(starts) {
                    agent.ck.norm.obs(&ds.observations[t * o..(t + 1) * o], dst);
                }
                (keys, o)
            }
        };
        Ok(SkillLibrary { key, keys, sequences: p.skill_means, key_dim, width: k * zd })
    }

    pub fn len(&self) -> usize {
        self.keys.len() / self.key_dim
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The `n` windows whose key lies nearest `x` (Euclidean), nearest first.
    pub fn nearest(&self, x: &[f32], n: usize) -> Vec<usize> {
        let d2: Vec<f32> = self.keys.chunks(self.key_dim).map(|w| w.iter().zip(x).map(|(a, b)| (a - b) * (a - b)).sum()).collect();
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

    /// Window `w`'s key.
    pub fn key_of(&self, w: usize) -> &[f32] {
        &self.keys[w * self.key_dim..(w + 1) * self.key_dim]
    }
}
