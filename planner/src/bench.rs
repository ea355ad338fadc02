//! `salt bench planner`: ms per CEM iteration and per full decision at the paper's settings.
//!
//! The comparison with PyTorch is paired: the caller's `after_round` (which times one PyTorch
//! decision in a process kept alive for the whole run) runs after each of our rounds, so both
//! sides of a ratio see the same state of a noisy machine, and the reported ratio is the median
//! of the per-round ratios.

use crate::cem::{optimise, CemConfig, CemWorkspace};
use crate::rollout::{RolloutTiles, SaltObjective};
use anyhow::Result;
use salt_shared::bench_stats::{median, median_of_present, paired_ratio};
use salt_shared::nn::amx::MatmulPrecision;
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
    /// Precision of our products (PyTorch's runs at the same).
    pub matmul: MatmulPrecision,
    /// Medians over the rounds.
    pub ms_per_iteration: f64,
    pub ms_per_decision: f64,
    pub gflops: f64,
    pub torch_ms_per_iteration: Option<f64>,
    /// Median over the rounds of ours / PyTorch's time in the same round.
    pub ratio: Option<f64>,
    /// Per round: our ms per iteration and PyTorch's right after it.
    pub rounds: Vec<(f64, Option<f64>)>,
    /// With bf16: our f32 decision timed in each round too (median ms per iteration), and the
    /// median of the per-round ratios bf16 / f32.
    pub f32_ms_per_iteration: Option<f64>,
    pub bf16_over_f32: Option<f64>,
}

/// Time `rounds` decisions; after each, `after_round` may time the other side (ms per iteration).
pub fn bench(
    preset: &str,
    threads: usize,
    iterations: usize,
    rounds: usize,
    matmul: MatmulPrecision,
    mut after_round: impl FnMut() -> Option<f64>,
) -> Result<PlannerBench> {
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
    let tiles = RolloutTiles::for_precision(&model, &params, matmul)?;
    let mut obj = SaltObjective::new(&model, &params, &packed, tiles.as_ref(), s0.clone(), goal.clone(), cem.horizon, &pool);
    let mut obj_f32 = tiles.as_ref().map(|_| SaltObjective::new(&model, &params, &packed, None, s0, goal, cem.horizon, &pool));
    let flops = obj.flops(cem.population, 1);
    let mut ws = CemWorkspace::default();
    // As the agent does: sampling and refitting on the rollout's pool.
    let mut decision_ms = |obj: &mut SaltObjective, cem: &CemConfig, seed: u64| {
        let t = Instant::now();
        pool.install(|| optimise(cem, obj, &[seed], None, &mut ws));
        t.elapsed().as_secs_f64() * 1e3 / cem.iterations as f64
    };
    let warm_up = CemConfig { iterations: 2, ..cem.clone() };
    decision_ms(&mut obj, &warm_up, 0);
    if let Some(o) = obj_f32.as_mut() {
        decision_ms(o, &warm_up, 0);
    }
    let (mut timed, mut f32_rounds) = (vec![], vec![]);
    for r in 0..rounds.max(1) {
        let ours = decision_ms(&mut obj, &cem, r as u64);
        if let Some(o) = obj_f32.as_mut() {
            f32_rounds.push((ours, Some(decision_ms(o, &cem, r as u64))));
        }
        timed.push((ours, after_round()));
    }
    let ms_iter = median(timed.iter().map(|r| r.0).collect());
    Ok(PlannerBench {
        preset: preset.into(),
        threads,
        population: cem.population,
        horizon: cem.horizon,
        iterations,
        matmul,
        ms_per_iteration: ms_iter,
        ms_per_decision: ms_iter * iterations as f64,
        gflops: flops / ms_iter / 1e6,
        torch_ms_per_iteration: median_of_present(timed.iter().map(|r| r.1)),
        ratio: paired_ratio(timed.iter().copied()),
        rounds: timed,
        f32_ms_per_iteration: median_of_present(f32_rounds.iter().map(|r| r.1)),
        bf16_over_f32: paired_ratio(f32_rounds),
    })
}
