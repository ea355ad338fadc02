//! `salt bench learner`: time of the EM step (one encoder forward; the M pass's generative forward,
//! backward and Adam; the E pass's generative forward, full backward and Adam) and of a single
//! full training pass, on synthetic windows of the AntMaze shapes. As `salt bench planner`, the
//! comparison is paired: after each of our rounds the caller times one round of the other side.

use anyhow::Result;
use salt_shared::bench_stats::{median, median_of_present, paired_ratio};
use salt_shared::nn::amx::{set_matmul_precision, MatmulPrecision};
use salt_shared::nn::testdata::randn;
use salt_shared::salt::{Batch, SaltConfig, SaltModel, Trainer};
use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct LearnerBench {
    pub preset: String,
    pub threads: usize,
    /// Precision of the matrix products' inputs (f32, or bf16 with f32 sums).
    pub matmul: MatmulPrecision,
    /// The precision with the engine that multiplied (`nn::amx::describe`).
    pub products: String,
    pub batch: usize,
    pub window: usize,
    pub params: usize,
    /// Median ms of one EM step (M: forward + generative backward + Adam on the generative
    /// networks; E on the same encoder forward: generative forward + full backward + Adam on the
    /// encoders).
    pub ms_per_step: f64,
    /// Achieved GFLOP/s of the EM step.
    pub gflops: f64,
    /// Median ms of one full forward + backward + Adam over all parameters (a joint step).
    pub ms_per_full_pass: f64,
    pub full_pass_gflops: f64,
    pub gflop_per_step: f64,
    /// Medians of PyTorch's rounds.
    pub torch_ms_per_step: Option<f64>,
    pub torch_ms_per_full_pass: Option<f64>,
    /// Medians of the per-round ratios ours / PyTorch's.
    pub ratio_step: Option<f64>,
    pub ratio_full_pass: Option<f64>,
    /// Per round: our EM step and joint pass (ms), and PyTorch's right after them.
    pub rounds: Vec<BenchRound>,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct BenchRound {
    pub ms_per_step: f64,
    pub ms_per_full_pass: f64,
    pub torch_ms_per_step: Option<f64>,
    pub torch_ms_per_full_pass: Option<f64>,
}

/// Synthetic normalised windows (N(0,1)-ish observations, actions in [-1, 1]).
pub fn synthetic_batch(cfg: &SaltConfig, seed: u64) -> Batch {
    let m = &cfg.model;
    let (b, t) = (cfg.train.batch_size, m.window());
    Batch {
        size: b,
        obs: randn(b * (t + 1) * m.obs_dim, seed, 1.7),
        act: randn(b * t * m.act_dim, seed + 1, 1.0),
        goal: randn(b * m.goal_dim, seed + 2, 1.7),
        score: randn(b * m.segments, seed + 3, 1.0).iter().map(|x| -x.abs()).collect(),
    }
}

/// `after_round` times the other side's EM step and joint pass (ms) after each of our rounds.
/// `config` is the preset named `preset`, resolved by the caller before it starts the other side.
#[allow(clippy::too_many_arguments)]
pub fn bench(
    preset: &str,
    config: &SaltConfig,
    obs_dim: usize,
    act_dim: usize,
    threads: usize,
    repeats: usize,
    matmul: MatmulPrecision,
    mut after_round: impl FnMut() -> Option<(f64, f64)>,
) -> Result<LearnerBench> {
    set_matmul_precision(matmul).map_err(anyhow::Error::msg)?;
    let mut cfg = config.clone();
    cfg.model.obs_dim = obs_dim;
    cfg.model.act_dim = act_dim;
    let model = SaltModel::new(&cfg.model);
    let params = model.layout.init(0);
    let b = cfg.train.batch_size;
    let f = model.forward_flops(b);
    let fg = model.generative_forward_flops(b);
    // M: forward f, generative backward 2 fg; E: generative forward fg, full backward 2 f.
    let em_flops = 3.0 * f + 3.0 * fg;
    let full_flops = 3.0 * f;
    let n = model.num_params();
    let mut tr = Trainer::new(model, params, threads, 0)?;
    let batch = synthetic_batch(&cfg, 1);
    let (lr_e, lr_m) = (cfg.train.lr_e, cfg.train.lr_m);
    tr.em_step(&batch, lr_e, lr_m, cfg.train.grad_clip, &[]); // warm-up: buffers sized once
    let mut rounds = vec![];
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        tr.em_step(&batch, lr_e, lr_m, cfg.train.grad_clip, &[]);
        let ms_per_step = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        tr.joint_step(&batch, lr_e);
        let ms_per_full_pass = t.elapsed().as_secs_f64() * 1e3;
        let torch = after_round();
        rounds.push(BenchRound { ms_per_step, ms_per_full_pass, torch_ms_per_step: torch.map(|t| t.0), torch_ms_per_full_pass: torch.map(|t| t.1) });
    }
    let ms = median(rounds.iter().map(|r| r.ms_per_step).collect());
    let msf = median(rounds.iter().map(|r| r.ms_per_full_pass).collect());
    Ok(LearnerBench {
        preset: preset.to_string(),
        threads: tr.threads(),
        matmul,
        products: salt_shared::nn::amx::describe(matmul),
        batch: b,
        window: cfg.model.window(),
        params: n,
        ms_per_step: ms,
        gflops: em_flops / ms / 1e6,
        ms_per_full_pass: msf,
        full_pass_gflops: full_flops / msf / 1e6,
        gflop_per_step: em_flops / 1e9,
        torch_ms_per_step: median_of_present(rounds.iter().map(|r| r.torch_ms_per_step)),
        torch_ms_per_full_pass: median_of_present(rounds.iter().map(|r| r.torch_ms_per_full_pass)),
        ratio_step: paired_ratio(rounds.iter().map(|r| (r.ms_per_step, r.torch_ms_per_step))),
        ratio_full_pass: paired_ratio(rounds.iter().map(|r| (r.ms_per_full_pass, r.torch_ms_per_full_pass))),
        rounds,
    })
}
