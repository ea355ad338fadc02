//! `salt bench planner`: ms per CEM iteration and per full decision at the paper's settings.
//!
//! The comparison with PyTorch is paired: the caller's `after_round` (which times one PyTorch
//! decision in a process kept alive for the whole run) runs after each of our rounds, so both
//! sides of a ratio see the same state of a noisy machine, and the reported ratio is the median
//! of the per-round ratios.

use crate::cem::{optimise, CemConfig, CemWorkspace};
use crate::rollout::SaltObjective;
use anyhow::Result;
use salt_shared::bench_stats::{median, median_of_present, paired_ratio};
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
    /// Medians over the rounds.
    pub ms_per_iteration: f64,
    pub ms_per_decision: f64,
    pub gflops: f64,
    pub torch_ms_per_iteration: Option<f64>,
    /// Median over the rounds of ours / PyTorch's time in the same round.
    pub ratio: Option<f64>,
    /// Per round: our ms per iteration and PyTorch's right after it.
    pub rounds: Vec<(f64, Option<f64>)>,
}

/// Time `rounds` decisions; after each, `after_round` may time the other side (ms per iteration).
pub fn bench(preset: &str, threads: usize, iterations: usize, rounds: usize, mut after_round: impl FnMut() -> Option<f64>) -> Result<PlannerBench> {
    let mut cfg = SaltConfig::resolve(preset)?;
    cfg.model.obs_dim = 29;
    cfg.model.act_dim = 8;
    let model = SaltModel::new(&cfg.model);
    let params = model.layout.init(0);
    let threads = salt_shared::threads_or_all_cores(threads);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let cem = CemConfig { iterations, ..CemConfig::default() };
    let s0 = randn(cfg.model.state_dim, 1, 1.0);
    let goal = randn(2, 2, 1.0);
    let packed = salt_shared::nn::params::packed_matrices(&model.layout, &params);
    let mut obj = SaltObjective::new(&model, &params, &packed, s0, goal, cem.horizon, &pool);
    let flops = obj.flops(cem.population, 1);
    let mut ws = CemWorkspace::default();
    // As the agent does: sampling and refitting on the rollout's pool.
    pool.install(|| optimise(&CemConfig { iterations: 2, ..cem.clone() }, &mut obj, &[0], None, &mut ws)); // warm-up
    let mut timed = vec![];
    for r in 0..rounds.max(1) {
        let t = Instant::now();
        pool.install(|| optimise(&cem, &mut obj, &[r as u64], None, &mut ws));
        let ours = t.elapsed().as_secs_f64() * 1e3 / iterations as f64;
        timed.push((ours, after_round()));
    }
    let ms_iter = median(timed.iter().map(|r| r.0).collect());
    Ok(PlannerBench {
        preset: preset.into(),
        threads,
        population: cem.population,
        horizon: cem.horizon,
        iterations,
        ms_per_iteration: ms_iter,
        ms_per_decision: ms_iter * iterations as f64,
        gflops: flops / ms_iter / 1e6,
        torch_ms_per_iteration: median_of_present(timed.iter().map(|r| r.1)),
        ratio: paired_ratio(timed.iter().copied()),
        rounds: timed,
    })
}
