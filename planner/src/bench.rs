//! `salt bench planner`: ms per CEM iteration and per full decision at the paper's settings,
//! for one environment's decision or several planned together in one batched call (as `salt
//! eval --batch-envs` and the planner process do).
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
use salt_shared::salt::{Checkpoint, SaltConfig, SaltModel};
use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct PlannerBench {
    pub preset: String,
    pub threads: usize,
    pub population: usize,
    pub horizon: usize,
    pub iterations: usize,
    /// Environments planned together in each timed decision (each with its own S_0 and goal).
    pub envs: usize,
    /// Precision of our products (PyTorch's runs at the same).
    pub matmul: MatmulPrecision,
    /// Medians over the rounds, for the whole batch of `envs`.
    pub ms_per_iteration: f64,
    pub ms_per_decision: f64,
    /// `ms_per_decision / envs`: what one environment's decision costs in such a batch.
    pub ms_per_env_decision: f64,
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
    /// The precision with the engine that multiplied (`nn::amx::describe`).
    pub products: String,
}

/// What the benchmark plans with: a preset's model at its initial weights (the ant's sizes), or a
/// trained checkpoint's.
pub enum BenchModel<'a> {
    /// `config` is the preset named `name`, resolved by the caller before it starts the other side.
    Preset {
        name: &'a str,
        config: &'a SaltConfig,
    },
    Trained {
        name: &'a str,
        checkpoint: &'a Checkpoint,
    },
}

/// Time `rounds` decisions, each for `envs` environments together; after each, `after_round` may
/// time the other side (ms per iteration).
#[allow(clippy::too_many_arguments)]
pub fn bench(
    what: BenchModel,
    threads: usize,
    iterations: usize,
    envs: usize,
    rounds: usize,
    matmul: MatmulPrecision,
    mut after_round: impl FnMut() -> Option<f64>,
) -> Result<PlannerBench> {
    anyhow::ensure!(envs >= 1, "the planner benchmark needs at least one environment, got {envs}");
    let (preset, model, params) = match what {
        BenchModel::Preset { name, config } => {
            let mut cfg = config.model.clone();
            cfg.obs_dim = 29;
            cfg.act_dim = 8;
            let model = SaltModel::new(&cfg);
            let params = model.layout.init(0);
            (name, model, params)
        }
        BenchModel::Trained { name, checkpoint } => (name, SaltModel::new(&checkpoint.config.model), checkpoint.params.clone()),
    };
    let cfg = &model.cfg;
    let threads = salt_shared::threads_or_all_cores(threads);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let cem = CemConfig { iterations, ..CemConfig::default() };
    let s0 = randn(cfg.state_dim * envs, 1, 1.0);
    let goal = randn(2 * envs, 2, 1.0);
    let packed = salt_shared::nn::params::packed_matrices(&model.layout, &params);
    let tiles = RolloutTiles::for_precision(&model, &params, matmul)?;
    let mut obj = SaltObjective::new(&model, &params, &packed, tiles.as_ref(), s0.clone(), goal.clone(), cem.horizon, &pool);
    let mut obj_f32 = tiles.as_ref().map(|_| SaltObjective::new(&model, &params, &packed, None, s0, goal, cem.horizon, &pool));
    let flops = obj.flops(cem.population * envs, envs);
    let mut ws = CemWorkspace::default();
    // As the agent does: sampling and refitting on the rollout's pool.
    let mut decision_ms = |obj: &mut SaltObjective, cem: &CemConfig, round: u64| {
        let seeds: Vec<u64> = (0..envs as u64).map(|p| round * envs as u64 + p).collect();
        let t = Instant::now();
        pool.install(|| optimise(cem, obj, &seeds, None, &mut ws));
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
        envs,
        matmul,
        ms_per_iteration: ms_iter,
        ms_per_decision: ms_iter * iterations as f64,
        ms_per_env_decision: ms_iter * iterations as f64 / envs as f64,
        gflops: flops / ms_iter / 1e6,
        torch_ms_per_iteration: median_of_present(timed.iter().map(|r| r.1)),
        ratio: paired_ratio(timed.iter().copied()),
        rounds: timed,
        f32_ms_per_iteration: median_of_present(f32_rounds.iter().map(|r| r.1)),
        products: salt_shared::nn::amx::describe(matmul),
        bf16_over_f32: paired_ratio(f32_rounds),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batched_decision_is_timed_for_all_its_environments() {
        let tiny = SaltConfig::preset("tiny").unwrap();
        let preset = || BenchModel::Preset { name: "tiny", config: &tiny };
        let r = bench(preset(), 1, 2, 3, 1, MatmulPrecision::F32, || None).unwrap();
        assert_eq!(r.envs, 3);
        assert!(r.ms_per_decision > 0.0 && r.gflops > 0.0, "{r:?}");
        assert!((r.ms_per_env_decision * 3.0 - r.ms_per_decision).abs() < 1e-9, "{r:?}");
        let one = bench(preset(), 1, 2, 1, 1, MatmulPrecision::F32, || None).unwrap();
        // Three environments' rollouts are three times the work of one.
        assert!((r.gflops * r.ms_per_iteration / (one.gflops * one.ms_per_iteration) - 3.0).abs() < 1e-6, "{r:?} {one:?}");
        assert!(bench(preset(), 1, 2, 0, 1, MatmulPrecision::F32, || None).unwrap_err().to_string().contains("at least one environment"));
    }

    /// A trained checkpoint is planned with its own sizes and weights, not the preset's.
    #[test]
    fn a_checkpoint_is_benchmarked_with_its_own_model() {
        let mut config = SaltConfig::preset("tiny").unwrap();
        (config.model.obs_dim, config.model.act_dim, config.model.state_dim) = (5, 3, 2 * config.model.state_dim);
        let model = SaltModel::new(&config.model);
        let checkpoint = Checkpoint {
            params: model.layout.init(9),
            norm: salt_shared::salt::Normalizer::identity(5, 3),
            config,
            adam: None,
            state: Default::default(),
        };
        let trained = bench(BenchModel::Trained { name: "mine", checkpoint: &checkpoint }, 1, 2, 1, 1, MatmulPrecision::F32, || None).unwrap();
        let tiny = SaltConfig::preset("tiny").unwrap();
        let preset = bench(BenchModel::Preset { name: "tiny", config: &tiny }, 1, 2, 1, 1, MatmulPrecision::F32, || None).unwrap();
        assert_eq!(trained.preset, "mine");
        let work = |r: &PlannerBench| r.gflops * r.ms_per_iteration;
        assert!(work(&trained) > work(&preset) * 1.05, "twice the abstract state is more work: {trained:?} {preset:?}");
    }
}
