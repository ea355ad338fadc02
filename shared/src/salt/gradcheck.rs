//! Finite-difference check of the whole ELBO gradient on a tiny configuration, every tensor.

use super::config::SaltConfig;
use super::model::{Batch, Pass, SaltModel, Workspace};
use crate::nn::gradcheck::randn;

fn tiny() -> (SaltModel, Batch) {
    tiny_with(true)
}

fn tiny_with(state_abstraction: bool) -> (SaltModel, Batch) {
    let mut cfg = SaltConfig::preset("tiny").unwrap().model;
    cfg.obs_dim = 4;
    cfg.act_dim = 2;
    cfg.hidden = 5;
    cfg.policy_hidden = Some(7); // a policy wider than the rest, as `policy_hidden` allows
    cfg.state_dim = 3;
    cfg.skill_dim = 4;
    cfg.segment_len = 3;
    cfg.segments = 2;
    cfg.gru_layers = 2;
    cfg.min_std = 0.05;
    cfg.state_abstraction = state_abstraction;
    if !state_abstraction {
        cfg.state_dim = cfg.obs_dim;
    }
    let m = SaltModel::new(&cfg);
    let b = 3;
    let t = cfg.window();
    let batch = Batch {
        size: b,
        obs: randn(b * (t + 1) * 4, 11, 1.0),
        act: randn(b * t * 2, 12, 1.0),
        goal: randn(b * 2, 13, 1.0),
        score: randn(b * 2, 14, 1.0),
    };
    (m, batch)
}

#[test]
fn elbo_gradient_matches_finite_differences_for_every_tensor() {
    check_whole_model(true);
}

#[test]
fn raw_state_variant_gradient_matches_finite_differences() {
    let (m, _) = tiny_with(false);
    assert!(m.state_encoder.is_none() && m.layout.find("state_encoder.gru.weight_ih_l0").is_none());
    check_whole_model(false);
}

fn check_whole_model(state_abstraction: bool) {
    let (m, batch) = tiny_with(state_abstraction);
    let p = m.layout.init(5);
    let scale = 1.0 / batch.size as f32;
    let mut g = vec![0.0; p.len()];
    m.elbo_shard(&p, &batch, 77, Pass::Full, scale, &mut g, &mut Workspace::default());
    let loss = |q: &[f32]| evaluate(&m, &batch, q).loss() * scale as f64;
    // Without state abstraction the observation decoder is unused: its gradient is zero by construction.
    let worst = check_against_finite_differences(&m, &p, &g, loss, |name| state_abstraction || !name.starts_with("obs_decoder"));
    eprintln!("whole-model ELBO gradient: {} tensors, worst {worst}", m.layout.entries.len());
}

fn evaluate(m: &SaltModel, batch: &Batch, q: &[f32]) -> super::model::ElboTerms {
    let mut scratch = vec![0.0; q.len()];
    m.elbo_shard(q, batch, 77, Pass::Evaluate, 1.0, &mut scratch, &mut Workspace::default())
}

/// `nn::gradcheck::check_layout` on the model's layout.
fn check_against_finite_differences(m: &SaltModel, p: &[f32], g: &[f32], loss: impl Fn(&[f32]) -> f64, include: impl Fn(&str) -> bool) -> String {
    crate::nn::gradcheck::check_layout(&m.layout, p, g, loss, include)
}

/// The E-step of eq. (4): the skill encoder's gradient is that of -(policy log-likelihood - skill
/// KL) alone, the state encoder's and the generative networks' are the whole ELBO's.
#[test]
fn expectation_pass_moves_the_skill_encoder_by_eq4_only() {
    let (m, batch) = tiny();
    let p = m.layout.init(5);
    let scale = 1.0 / batch.size as f32;
    let (mut full, mut estep) = (vec![0.0; p.len()], vec![0.0; p.len()]);
    let t_full = m.elbo_shard(&p, &batch, 77, Pass::Full, scale, &mut full, &mut Workspace::default());
    let t_e = m.elbo_shard(&p, &batch, 77, Pass::Expectation, scale, &mut estep, &mut Workspace::default());
    assert_eq!(t_full, t_e, "the same forward pass");
    assert_eq!(&estep[m.generative_params.clone()], &full[m.generative_params.clone()]);
    let se = m.state_encoder.as_ref().unwrap().block.clone();
    for (i, (a, b)) in estep[se.clone()].iter().zip(&full[se]).enumerate() {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "state encoder [{i}]: {a} vs {b}");
    }
    let sk = m.skill_encoder.block.clone();
    let differs = estep[sk.clone()].iter().zip(&full[sk]).filter(|(a, b)| (*a - *b).abs() > 1e-6).count();
    assert!(differs > 0, "the skill encoder's gradient must lose the decoder, score and dynamics terms");
    let eq4_loss = |q: &[f32]| {
        let t = evaluate(&m, &batch, q);
        (t.kl_z - t.policy) * scale as f64
    };
    let worst = check_against_finite_differences(&m, &p, &estep, eq4_loss, |name| name.starts_with("skill_encoder"));
    eprintln!("eq. (4) skill-encoder gradient: worst {worst}");
}

#[test]
fn generative_pass_matches_full_pass_on_generative_params_and_skips_encoders() {
    let (m, batch) = tiny();
    let p = m.layout.init(6);
    let mut w = Workspace::default();
    let mut full = vec![0.0; p.len()];
    let t1 = m.elbo_shard(&p, &batch, 3, Pass::Full, 0.5, &mut full, &mut w);
    let mut gen = vec![0.0; p.len()];
    let t2 = m.elbo_shard(&p, &batch, 3, Pass::Generative, 0.5, &mut gen, &mut w);
    assert_eq!(t1, t2);
    assert!(gen[m.encoder_params.clone()].iter().all(|&x| x == 0.0));
    assert!(full[m.encoder_params.clone()].iter().any(|&x| x != 0.0));
    assert_eq!(&gen[m.generative_params.clone()], &full[m.generative_params.clone()]);
}

/// The EM step's E-pass reuses the M-pass's encoder forward after the M-step changed the
/// generative parameters: its terms and gradients must be those of a fresh pass, bit for bit,
/// for both E-steps.
#[test]
fn an_e_pass_on_the_reused_encoder_forward_equals_a_fresh_pass() {
    let (m, batch) = tiny();
    let p0 = m.layout.init(8);
    for e_pass in [Pass::Full, Pass::Expectation] {
        let mut w = Workspace::default();
        let mut gm = vec![0.0; p0.len()];
        m.encode(&p0, &batch, 21, Pass::Generative, &mut w);
        m.generative_shard(&p0, &batch, Pass::Generative, 0.5, &mut gm, &mut w);
        // An M-step: only the generative parameters move.
        let mut p1 = p0.clone();
        for (i, (x, g)) in p1[m.generative_params.clone()].iter_mut().zip(&gm[m.generative_params.clone()]).enumerate() {
            *x -= 0.05 * g + 1e-3 * (i as f32).sin();
        }
        let mut reused = vec![0.0; p0.len()];
        let t_reused = m.generative_shard(&p1, &batch, e_pass, 0.5, &mut reused, &mut w);
        let mut fresh = vec![0.0; p0.len()];
        let t_fresh = m.elbo_shard(&p1, &batch, 21, e_pass, 0.5, &mut fresh, &mut Workspace::default());
        assert_eq!(t_reused, t_fresh, "{e_pass:?}");
        assert!(reused == fresh, "{e_pass:?}: gradients differ");
        assert!(fresh[m.encoder_params.clone()].iter().any(|&x| x != 0.0));
    }
}

#[test]
fn parameter_names_follow_pytorch_conventions() {
    let (m, _) = tiny();
    for name in [
        "state_encoder.gru.weight_ih_l0",
        "state_encoder.gru.weight_hh_l1",
        "skill_encoder.gru.weight_ih_l1_reverse",
        "skill_encoder.gru.bias_hh_l0_reverse",
        "skill_encoder.state_embed.weight",
        "policy.net.head.mean.weight",
        "dynamics.net.trunk.0.bias",
    ] {
        assert!(m.layout.find(name).is_some(), "missing {name}");
    }
    let e = m.layout.find("state_encoder.gru.weight_ih_l0").unwrap();
    assert_eq!(e.shape, vec![3 * 5, 5 + 2]);
    assert_eq!(m.encoder_params.end, m.generative_params.start);
    assert_eq!(m.generative_params.end, m.num_params());
}

#[test]
fn state_kl_weight_scales_the_state_kl_gradients_only() {
    let (m1, batch) = tiny();
    let mut cfg = m1.cfg.clone();
    cfg.state_kl_weight = 0.0;
    let m0 = SaltModel::new(&cfg);
    let p = m1.layout.init(4);
    let (mut g1, mut g0) = (vec![0.0; p.len()], vec![0.0; p.len()]);
    let t1 = m1.elbo_shard(&p, &batch, 9, Pass::Full, 1.0, &mut g1, &mut Workspace::default());
    let t0 = m0.elbo_shard(&p, &batch, 9, Pass::Full, 1.0, &mut g0, &mut Workspace::default());
    assert_eq!(t1, t0, "reported terms are unweighted");
    // With weight 0 the dynamics network only learns through nothing but its KL term: zero grad.
    assert!(g0[m0.dynamics.block.clone()].iter().all(|&x| x == 0.0));
    assert!(g1[m1.dynamics.block.clone()].iter().any(|&x| x != 0.0));
    // Networks that never see the state KLs directly keep the same gradients.
    assert_eq!(&g0[m0.policy.block.clone()], &g1[m1.policy.block.clone()]);
}
