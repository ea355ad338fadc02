//! `salt bench planner`: ms per CEM iteration and per full decision at the paper's settings.

use crate::cem::{optimise, CemConfig, CemWorkspace};
use crate::rollout::SaltObjective;
use anyhow::Result;
use salt_shared::nn::testdata::randn;
use salt_shared::salt::{SaltConfig, SaltModel};
use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct PlannerBench {
    pub preset: String,
    pub threads: usize,
    pub population: usize,
    pub horizon: usize,
    pub iterations: usize,
    pub ms_per_iteration: f64,
    pub ms_per_decision: f64,
    pub gflops: f64,
    pub torch_ms_per_iteration: Option<f64>,
}

pub fn bench(preset: &str, threads: usize, iterations: usize, repeats: usize) -> Result<PlannerBench> {
    let mut cfg = SaltConfig::resolve(preset)?;
    cfg.model.obs_dim = 29;
    cfg.model.act_dim = 8;
    let model = SaltModel::new(&cfg.model);
    let params = model.layout.init(0);
    let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let cem = CemConfig { iterations, ..CemConfig::default() };
    let s0 = randn(cfg.model.state_dim, 1, 1.0);
    let goal = randn(2, 2, 1.0);
    let packed = salt_shared::nn::params::packed_matrices(&model.layout, &params);
    let mut obj = SaltObjective::new(&model, &params, &packed, s0, goal, cem.horizon, &pool);
    let flops = obj.flops(cem.population, 1);
    let mut ws = CemWorkspace::default();
    optimise(&CemConfig { iterations: 2, ..cem.clone() }, &mut obj, &[0], None, &mut ws); // warm-up
    let mut times = vec![];
    for r in 0..repeats.max(1) {
        let t = Instant::now();
        optimise(&cem, &mut obj, &[r as u64], None, &mut ws);
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let ms_decision = times[times.len() / 2];
    let ms_iter = ms_decision / iterations as f64;
    Ok(PlannerBench {
        preset: preset.into(),
        threads,
        population: cem.population,
        horizon: cem.horizon,
        iterations,
        ms_per_iteration: ms_iter,
        ms_per_decision: ms_decision,
        gflops: flops / ms_iter / 1e6,
        torch_ms_per_iteration: None,
    })
}
