//! Finite-difference checks of OPOSM's E-step and M-step gradients, every tensor of the group
//! each step moves.

use super::config::OposmConfig;
use super::model::{OposmModel, OposmPass, OposmWorkspace};
use super::windows::OposmBatch;
use crate::nn::gradcheck::{check_layout, randn};

fn tiny() -> (OposmModel, OposmBatch) {
    let mut cfg = OposmConfig::preset("oposm-tiny").unwrap().model;
    (cfg.obs_dim, cfg.act_dim, cfg.hidden, cfg.skill_dim, cfg.horizon, cfg.gru_layers, cfg.min_std) = (4, 2, 5, 3, 4, 2, 0.05);
    let b = 3;
    let batch = OposmBatch { size: b, obs: randn(b * 4 * 4, 11, 1.0), act: randn(b * 4 * 2, 12, 1.0) };
    (OposmModel::new(&cfg), batch)
}

const WEIGHTS: (f32, f32) = (1.3, 0.7);

/// The pass's loss at fixed noise: the terms of an `Evaluate` pass with the same seed are the
/// same sample, so the E- and M-losses are functions of the parameters alone.
fn loss(m: &OposmModel, batch: &OposmBatch, q: &[f32], pass: OposmPass) -> f64 {
    let mut scratch = vec![0.0; q.len()];
    let t = m.shard(q, batch, 77, OposmPass::Evaluate, WEIGHTS, 0.0, &mut scratch, &mut OposmWorkspace::default());
    let (a, b) = (WEIGHTS.0 as f64, WEIGHTS.1 as f64);
    let denom = (batch.size * m.cfg.horizon) as f64;
    match pass {
        OposmPass::Expectation => (-t.log_pi - b * t.log_prior + b * t.log_post) / denom,
        _ => (-a * t.log_st - t.log_pi - b * t.log_prior) / denom,
    }
}

fn check(pass: OposmPass, include: impl Fn(&str) -> bool) {
    let (m, batch) = tiny();
    let p = m.layout.init(5);
    let mut g = vec![0.0; p.len()];
    let scale = 1.0 / (batch.size * m.cfg.horizon) as f32;
    m.shard(&p, &batch, 77, pass, WEIGHTS, scale, &mut g, &mut OposmWorkspace::default());
    let worst = check_layout(&m.layout, &p, &g, |q| loss(&m, &batch, q, pass), include);
    eprintln!("{pass:?}: worst {worst}");
}

#[test]
fn e_step_gradient_matches_finite_differences_on_the_encoder() {
    check(OposmPass::Expectation, |n| n.starts_with("encoder."));
}

#[test]
fn m_step_gradient_matches_finite_differences_on_the_generative_networks() {
    check(OposmPass::Maximisation, |n| !n.starts_with("encoder."));
}

/// The tensors carry the names of the authors' PyTorch state dict.
#[test]
fn tensor_names_are_the_authors_module_names() {
    let (m, _) = tiny();
    for name in [
        "encoder.emb_layer.0.weight",
        "encoder.emb_layer.2.bias",
        "encoder.rnn.weight_ih_l0",
        "encoder.rnn.weight_hh_l1_reverse",
        "encoder.mean_layer.2.weight",
        "encoder.sig_layer.0.bias",
        "decoder.abstract_dynamics.layers.2.weight",
        "decoder.abstract_dynamics.sig_layer.2.bias",
        "decoder.ll_policy.mean_layer.0.weight",
        "prior.layers.0.weight",
        "prior.sig_layer.2.weight",
    ] {
        assert!(m.layout.find(name).is_some(), "{name} missing");
    }
    let first = m.layout.find("decoder.abstract_dynamics.layers.0.weight").unwrap();
    assert_eq!(first.shape, vec![5, 4 + 3], "[s_0, z] in");
    assert_eq!(m.layout.find("decoder.ll_policy.mean_layer.2.weight").unwrap().shape, vec![2, 5]);
}
