//! Time one step of the run-time state filter (the causal state encoder advanced by one
//! observation for 2 environments, antmaze sizes): the GRU on weights packed per call
//! (`Gru::forward`, as training runs it) against pre-packed weights (`Gru::infer`, what the
//! filter uses), and the whole filter step. Best of 5 rounds of 2,000 steps.
//!   cargo run --release -p salt-shared --example state_filter_timing
use salt_shared::nn::gru::GruCache;
use salt_shared::salt::{SaltConfig, SaltModel, StateFilter};
use std::time::Instant;
fn main() {
    for preset in ["small", "paper"] {
        let mut cfg = SaltConfig::preset(preset).unwrap().model;
        cfg.obs_dim = 29;
        cfg.act_dim = 8;
        let model = SaltModel::new(&cfg);
        let p = model.layout.init(1);
        let packed = salt_shared::nn::params::packed_matrices(&model.layout, &p);
        let envs = 2;
        let se = model.state_encoder.as_ref().unwrap();
        let pb = &p[se.block.clone()];
        let wb = &packed[se.block.clone()];
        let x = vec![0.1f32; envs * (cfg.hidden + 8)];
        let h0: Vec<Vec<f32>> = vec![vec![0.0; envs * cfg.hidden]; cfg.gru_layers];
        let mut c = GruCache::default();
        let n = 2000;
        let mut best = (f64::MAX, f64::MAX);
        for _ in 0..5 {
            let t = Instant::now();
            for _ in 0..n {
                se.gru.forward(pb, &x, 1, envs, Some(&h0), &mut c);
            }
            let a = t.elapsed().as_secs_f64() * 1e6 / n as f64;
            let t = Instant::now();
            for _ in 0..n {
                se.gru.infer(pb, wb, &x, 1, envs, Some(&h0), &mut c);
            }
            let b = t.elapsed().as_secs_f64() * 1e6 / n as f64;
            best = (best.0.min(a), best.1.min(b));
        }
        let mut f = StateFilter::new(&model, envs);
        let obs = vec![0.2f32; envs * 29];
        let prev = vec![0.0f32; envs * 8];
        let t = Instant::now();
        for _ in 0..n {
            f.observe(&model, &p, &packed, &obs, &prev);
        }
        let whole = t.elapsed().as_secs_f64() * 1e6 / n as f64;
        println!(
            "{preset}: hidden {} layers {}: gru forward (packs W_hh) {:.1} us, infer (pre-packed) {:.1} us; whole filter step now {:.1} us",
            cfg.hidden, cfg.gru_layers, best.0, best.1, whole
        );
    }
}
