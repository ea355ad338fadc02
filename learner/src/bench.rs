//! `salt bench learner`: time of the EM step (one encoder forward; the M pass's generative forward,
//! backward and Adam; the E pass's generative forward, full backward and Adam) and of a single
//! full training pass, on synthetic windows of the AntMaze shapes.

use anyhow::Result;
use salt_shared::nn::testdata::randn;
use salt_shared::salt::{Batch, SaltConfig, SaltModel, Trainer};
use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct LearnerBench {
    pub preset: String,
    pub threads: usize,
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
    pub torch_ms_per_step: Option<f64>,
    pub torch_ms_per_full_pass: Option<f64>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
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

pub fn bench(preset: &str, obs_dim: usize, act_dim: usize, threads: usize, repeats: usize) -> Result<LearnerBench> {
    let mut cfg = SaltConfig::resolve(preset)?;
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
    let mut em = vec![];
    let mut full = vec![];
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        tr.em_step(&batch, lr_e, lr_m, cfg.train.grad_clip, &[]);
        em.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        tr.joint_step(&batch, lr_e);
        full.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (ms, msf) = (median(em), median(full));
    Ok(LearnerBench {
        preset: preset.to_string(),
        threads: tr.threads(),
        batch: b,
        window: cfg.model.window(),
        params: n,
        ms_per_step: ms,
        gflops: em_flops / ms / 1e6,
        ms_per_full_pass: msf,
        full_pass_gflops: full_flops / msf / 1e6,
        gflop_per_step: em_flops / 1e9,
        torch_ms_per_step: None,
        torch_ms_per_full_pass: None,
    })
}
