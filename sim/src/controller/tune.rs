//! Gait tuning by the cross-entropy method: walk an open arena in several body-frame directions and
//! maximise the mean displacement along the commanded direction, penalising drift and falls.

use super::ant::{AntController, AntGait};
use crate::env::{EnvConfig, MazeEnv};
use crate::maze::CellFrame;
use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;

/// A 7x7 arena with only border walls (25 open cells, 20 m across), ant at the centre.
pub fn open_arena() -> EnvConfig {
    let mut cfg = EnvConfig::preset("antmaze-medium").expect("preset exists");
    cfg.name = "antmaze-open".into();
    cfg.maze = ["1111111", "1000001", "1000001", "1000001", "1000001", "1000001", "1111111"].iter().map(|s| s.to_string()).collect();
    cfg.frame = CellFrame::OriginAtCell { origin: (3, 3) };
    cfg.start_cell = (3, 3);
    cfg.goal_cell = (3, 3);
    cfg
}

/// Mean speed (m per env step) along the commanded directions, minus drift/fall penalties.
pub fn score(env: &mut MazeEnv, gait: &AntGait, steps: usize, seed: u64) -> f64 {
    let dirs = [0.0f64, 30.0, 45.0, 90.0, 160.0, 225.0, 290.0];
    let mut total = 0.0;
    for (k, deg) in dirs.iter().enumerate() {
        let d = [deg.to_radians().cos(), deg.to_radians().sin()];
        env.reset(seed + k as u64);
        let start = env.xy();
        let ctl = AntController::new(gait.clone(), env.maze().clone());
        let mut action = vec![0.0f32; 8];
        let mut fallen = false;
        for _ in 0..steps {
            ctl.walk(env, d, &mut action);
            if env.step(&action).is_err() {
                fallen = true;
                break;
            }
            let (z, up) = env.torso_up();
            if up < 0.2 || z < 0.3 {
                fallen = true;
                break;
            }
        }
        let xy = env.xy();
        let disp = [xy[0] - start[0], xy[1] - start[1]];
        let along = disp[0] * d[0] + disp[1] * d[1];
        let across = (-disp[0] * d[1] + disp[1] * d[0]).abs();
        total += along - 0.5 * across - if fallen { 10.0 } else { 0.0 };
    }
    total / (dirs.len() * steps) as f64
}

const PARAMS: usize = 9;

fn to_vec(g: &AntGait) -> [f64; PARAMS] {
    [g.cycles_per_step, g.phase_lead, g.hip_amp, g.ankle_mean, g.ankle_amp, g.ankle_phase, g.kp, g.kd, g.yaw_gain]
}

fn from_vec(v: &[f64; PARAMS], clearance: f64) -> AntGait {
    AntGait {
        cycles_per_step: v[0].clamp(0.05, 0.45),
        phase_lead: v[1].clamp(0.0, 3.0),
        hip_amp: v[2].clamp(0.05, 1.2),
        ankle_mean: v[3].clamp(0.52, 1.22),
        ankle_amp: v[4].clamp(0.0, 0.7),
        ankle_phase: v[5],
        kp: v[6].clamp(5.0, 300.0),
        kd: v[7].clamp(0.0, 20.0),
        yaw_gain: v[8].clamp(0.0, 3.0),
        clearance,
    }
}

/// CEM over the gait parameters; `progress` is called after each iteration with (iter, best score).
pub fn tune(
    start: &AntGait,
    iterations: usize,
    population: usize,
    steps: usize,
    seed: u64,
    mut progress: impl FnMut(usize, f64, &AntGait),
) -> Result<(AntGait, f64)> {
    let cfg = open_arena();
    let model = crate::env::EnvModel::new(cfg)?;
    let mut mean = to_vec(start);
    let mut std = [0.08, 0.3, 0.25, 0.2, 0.15, 0.8, 30.0, 2.0, 0.4];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut best = (start.clone(), f64::NEG_INFINITY);
    for it in 0..iterations {
        let candidates: Vec<AntGait> = (0..population)
            .map(|i| {
                if i == 0 {
                    return from_vec(&mean, start.clearance);
                }
                let mut v = mean;
                for (x, s) in v.iter_mut().zip(std.iter()) {
                    *x += s * rng.sample::<f64, _>(StandardNormal);
                }
                from_vec(&v, start.clearance)
            })
            .collect();
        let mut scored: Vec<(f64, AntGait)> =
            candidates.into_par_iter().map_init(|| MazeEnv::new(model.clone()), |env, g| (score(env, &g, steps, seed), g)).collect();
        scored.sort_by(|a, b| b.0.total_cmp(&a.0));
        if scored[0].0 > best.1 {
            best = (scored[0].1.clone(), scored[0].0);
        }
        let elites = &scored[..(population / 4).max(2)];
        for p in 0..PARAMS {
            let vals: Vec<f64> = elites.iter().map(|(_, g)| to_vec(g)[p]).collect();
            let m = vals.iter().sum::<f64>() / vals.len() as f64;
            let var = vals.iter().map(|x| (x - m).powi(2)).sum::<f64>() / vals.len() as f64;
            mean[p] = m;
            std[p] = 0.5 * std[p] + 0.5 * var.sqrt().max(1e-3 * m.abs().max(1e-2));
        }
        progress(it, best.1, &best.0);
    }
    Ok(best)
}
