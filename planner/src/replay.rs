//! Skill replay: does the low-level policy carry out the skills the model inferred?
//!
//! For held-out windows, the simulator is put in the window's recorded first state, the skill
//! encoder's posterior means z_0..z_{K-1} are computed from the recorded segment, and the
//! skill-conditioned policy then acts (closed loop, mean actions) for the K*H steps, skill k
//! during segment k. Where the policy executes its skills, the agent ends each segment where the
//! data did. The recorded actions replayed open loop from the same state give the floor (the
//! simulator's own sensitivity). Planning can only work as well as this replay does. The policy
//! is also run with skills drawn from the prior, as a planner proposes them: how far it walks
//! with those against how far it walks with the data's.

use crate::agent::Agent;
use anyhow::{bail, Result};
use rand::SeedableRng;
use salt_shared::dataset::Dataset;
use salt_shared::salt::diagnose::posterior_means_pass;
use salt_shared::salt::Windows;
use salt_sim::controller::Behaviour;
use salt_sim::env::{step_parallel, EnvModel, MazeEnv};
use serde::Serialize;
use std::sync::Arc;

#[derive(Clone, Debug, Serialize)]
pub struct SkillReplay {
    pub windows: usize,
    /// Mean distance (m) of the recorded position at the end of segment k (k = 1..K) from the
    /// window's first position: how far the data moved.
    pub data_displacement_m: Vec<f64>,
    /// Mean distance (m) between the policy's position and the recorded one at the end of segment k.
    pub policy_error_m: Vec<f64>,
    /// The same for the recorded actions replayed open loop (the simulator's floor).
    pub replay_error_m: Vec<f64>,
    /// The same for the behaviour policy that made the data, run without its action noise
    /// towards the recorded goals: how far a perfect imitator of its mean action ends from the
    /// noisy data (None: the dataset's behaviour is not known here).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub behaviour_error_m: Option<Vec<f64>>,
    /// What made the data, when known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub behaviour: Option<String>,
    /// Mean cosine between the policy's and the data's displacement over the whole window.
    pub direction_cosine: f64,
    /// Mean distance (m) the policy moved the agent from the window's first position by the end
    /// of segment k, with the posterior skills (compare `data_displacement_m`).
    pub policy_displacement_m: Vec<f64>,
    /// The same with skills drawn from the prior at the segments' posterior boundary states,
    /// z_k ~ p(z | S_k), as a planner searching the prior proposes them: where the policy walks
    /// with the data's skills but not with these, the prior proposes skills the policy never
    /// learnt to carry out.
    pub prior_draw_displacement_m: Vec<f64>,
    /// Mean absolute error (m) of the score model's distance to the goal at the end of the first
    /// segment, predicted from the posterior S_0 and the window's goal, against where the policy
    /// ended it: with the posterior skill z_0, and with the prior draw. The planner trusts this
    /// prediction for every skill it proposes.
    pub score_error_posterior_m: f64,
    pub score_error_prior_draw_m: f64,
}

/// Skills per segment and window, `[k][window]`, each in the layout `Agent::act` takes.
type SegmentSkills = Vec<Vec<Vec<f32>>>;

/// Which source of actions drives the simulator.
#[derive(Clone, Copy)]
enum Driver<'a> {
    Policy(&'a SegmentSkills),
    Recorded,
    Behaviour(&'a Behaviour),
}

/// Replay up to `max_windows` validation windows of `ds` in environments built from `env`.
/// `behaviour`, if given, is the policy that made the data (see `behaviour_error_m`).
pub fn replay_skills(
    agent: &mut Agent,
    env: &Arc<EnvModel>,
    ds: &Dataset,
    windows: &Windows,
    max_windows: usize,
    behaviour: Option<&Behaviour>,
) -> Result<SkillReplay> {
    let cfg = &agent.model.cfg;
    let (k, hh, o, a, zd, t) = (cfg.segments, cfg.segment_len, cfg.obs_dim, cfg.act_dim, cfg.skill_dim, cfg.window());
    let starts: Vec<usize> = windows.val.iter().copied().take(max_windows).collect();
    if starts.is_empty() {
        bail!("no validation windows to replay");
    }
    let (nq, nv) = (env.nq(), env.nv());
    // The first state of each window: the recorded qpos/qvel, or the observation where it is the
    // full state (D4RL's maze observations are qpos then qvel).
    let state = |s: usize| -> Result<(Vec<f64>, Vec<f64>)> {
        if ds.nq == nq && ds.nv == nv && !ds.qpos.is_empty() {
            Ok((ds.qpos[s * nq..(s + 1) * nq].iter().map(|&v| v as f64).collect(), ds.qvel[s * nv..(s + 1) * nv].iter().map(|&v| v as f64).collect()))
        } else if o == nq + nv {
            let ob = ds.observation(s);
            Ok((ob[..nq].iter().map(|&v| v as f64).collect(), ob[nq..].iter().map(|&v| v as f64).collect()))
        } else {
            bail!("the dataset holds neither the simulator state (qpos {nq}, qvel {nv}) nor observations that are it")
        }
    };
    // Posterior skill means per segment, and one draw from the prior at each segment's posterior
    // boundary state (seeded: the same draws every run).
    let mut skills: SegmentSkills = vec![Vec::with_capacity(starts.len()); k];
    let mut prior_draws: SegmentSkills = vec![Vec::with_capacity(starts.len()); k];
    // A copy: the runs below borrow the agent mutably.
    let (sd, gd, norm) = (cfg.state_dim, cfg.goal_dim, &agent.ck.norm.clone());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    // Per window: the window's goal (raw), and the score model's distance to it after the first
    // segment (metres) with the posterior skill and with the prior draw.
    let (mut goals, mut predicted_posterior, mut predicted_prior) = (vec![], vec![], vec![]);
    posterior_means_pass(&agent.model, &agent.ck.params, norm, ds, windows, &starts, |batch, w| {
        let (b, z, s) = (batch.size, w.skills(), w.boundary_states());
        for (ki, (seg, draws)) in skills.iter_mut().zip(prior_draws.iter_mut()).enumerate() {
            seg.extend((0..b).map(|bi| z[(ki * b + bi) * zd..(ki * b + bi + 1) * zd].to_vec()));
            draws.extend(agent.prior_skills(&s[ki * b * sd..(ki + 1) * b * sd], &mut rng));
        }
        // Segment 0's states, and this batch's skills for it, come first.
        let first = skills[0].len() - b;
        let (s0, goals_norm) = (&s[..b * sd], &batch.goal[..b * gd]);
        predicted_posterior.extend(agent.predicted_distances(s0, &skills[0][first..], goals_norm));
        predicted_prior.extend(agent.predicted_distances(s0, &prior_draws[0][first..], goals_norm));
        goals.extend((0..b).map(|bi| (0..gd).map(|j| batch.goal[bi * gd + j] * norm.goal_std[j] + norm.goal_mean[j]).collect::<Vec<f32>>()));
    });
    let xy = |s: usize| -> [f64; 2] {
        let ob = ds.observation(s);
        [ob[0] as f64, ob[1] as f64]
    };
    let run = |driver: Driver, agent: &mut Agent| -> Result<Vec<Vec<[f64; 2]>>> {
        let mut envs: Vec<MazeEnv> = starts.iter().map(|_| MazeEnv::new(env.clone())).collect();
        for (e, &s) in envs.iter_mut().zip(&starts) {
            let (q, v) = state(s)?;
            e.set_state(&q, &v)?;
        }
        let n = envs.len();
        let mut ends = vec![Vec::with_capacity(k); n];
        let (mut obs_norm, mut act) = (vec![0.0f32; n * o], vec![0.0f32; n * a]);
        let mut controllers = match driver {
            Driver::Behaviour(b) => envs.iter().map(|e| b.controller(e)).collect::<Result<Vec<_>>>()?,
            _ => Vec::new(),
        };
        for ti in 0..t {
            let actions: Vec<Vec<f32>> = match driver {
                Driver::Recorded => starts.iter().map(|&s| ds.actions[(s + ti) * a..(s + ti + 1) * a].to_vec()).collect(),
                Driver::Behaviour(_) => envs
                    .iter_mut()
                    .zip(controllers.iter_mut())
                    .zip(&starts)
                    .map(|((e, c), &s)| {
                        // The goal the data was steering for at this step (it changes on arrival).
                        if let Some(g) = ds.goal(s + ti) {
                            e.set_goal([g[0] as f64, g[1] as f64]);
                        }
                        let mut out = vec![0.0f32; a];
                        c.act(e, &mut out);
                        out
                    })
                    .collect(),
                Driver::Policy(skills) => {
                    for (i, e) in envs.iter().enumerate() {
                        agent.ck.norm.obs(&e.observation(), &mut obs_norm[i * o..(i + 1) * o]);
                    }
                    agent.act(&obs_norm, &skills[ti / hh], &mut act);
                    act.chunks(a).map(<[f32]>::to_vec).collect()
                }
            };
            step_parallel(&mut envs, &actions)?;
            if (ti + 1) % hh == 0 {
                for (i, e) in envs.iter().enumerate() {
                    ends[i].push(e.xy());
                }
            }
        }
        Ok(ends)
    };
    let policy = run(Driver::Policy(&skills), agent)?;
    let with_prior_draws = run(Driver::Policy(&prior_draws), agent)?;
    let recorded = run(Driver::Recorded, agent)?;
    let by_behaviour = behaviour.map(|b| run(Driver::Behaviour(b), agent)).transpose()?;
    let dist = |p: [f64; 2], q: [f64; 2]| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
    let n = starts.len() as f64;
    let mean_over = |f: &dyn Fn(usize, usize) -> f64| -> Vec<f64> { (0..k).map(|ki| (0..starts.len()).map(|i| f(i, ki)).sum::<f64>() / n).collect() };
    let data_displacement_m = mean_over(&|i, ki| dist(xy(starts[i] + (ki + 1) * hh), xy(starts[i])));
    let policy_error_m = mean_over(&|i, ki| dist(policy[i][ki], xy(starts[i] + (ki + 1) * hh)));
    let replay_error_m = mean_over(&|i, ki| dist(recorded[i][ki], xy(starts[i] + (ki + 1) * hh)));
    let policy_displacement_m = mean_over(&|i, ki| dist(policy[i][ki], xy(starts[i])));
    let prior_draw_displacement_m = mean_over(&|i, ki| dist(with_prior_draws[i][ki], xy(starts[i])));
    let score_error_m = |predicted: &[f64], ends: &[Vec<[f64; 2]>]| -> f64 {
        let error = |i: usize| (predicted[i] - norm.distance(&[ends[i][0][0] as f32, ends[i][0][1] as f32], &goals[i]) as f64).abs();
        (0..starts.len()).map(error).sum::<f64>() / n
    };
    let score_error_posterior_m = score_error_m(&predicted_posterior, &policy);
    let score_error_prior_draw_m = score_error_m(&predicted_prior, &with_prior_draws);
    let direction_cosine = (0..starts.len())
        .map(|i| {
            let (s0, d, p) = (xy(starts[i]), xy(starts[i] + t), policy[i][k - 1]);
            let (u, v) = ([d[0] - s0[0], d[1] - s0[1]], [p[0] - s0[0], p[1] - s0[1]]);
            let norms = (u[0].hypot(u[1]) * v[0].hypot(v[1])).max(1e-9);
            (u[0] * v[0] + u[1] * v[1]) / norms
        })
        .sum::<f64>()
        / n;
    let behaviour_error_m = by_behaviour.map(|b| mean_over(&|i, ki| dist(b[i][ki], xy(starts[i] + (ki + 1) * hh))));
    Ok(SkillReplay {
        windows: starts.len(),
        data_displacement_m,
        policy_error_m,
        replay_error_m,
        behaviour_error_m,
        behaviour: behaviour.map(|b| b.describe(env.config.robot)),
        direction_cosine,
        policy_displacement_m,
        prior_draw_displacement_m,
        score_error_posterior_m,
        score_error_prior_draw_m,
    })
}
