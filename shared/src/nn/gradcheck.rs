//! Finite-difference checks of every layer's backward pass. The scalar loss is a fixed random
//! weighting of the outputs, summed in f64; central differences in f32 with a relative bound.

use super::dist::{gaussian_kl, gaussian_log_lik};
use super::gru::{Gru, GruCache};
use super::linear::Linear;
use super::mlp::{GaussianMlp, GaussianMlpCache, Mlp, MlpCache};
use super::params::ParamLayout;

pub use super::testdata::randn;

/// Compare analytic `grad` with (extrapolated) central differences of `f` at every index (or a sample of 60).
pub fn check(name: &str, x: &[f32], grad: &[f32], f: &mut dyn FnMut(&[f32]) -> f64, eps: f32, tol: f64) {
    let n = x.len();
    let idx: Vec<usize> = if n <= 60 { (0..n).collect() } else { (0..60).map(|i| i * (n - 1) / 59).collect() };
    let mut xp = x.to_vec();
    let mut worst = 0.0f64;
    for &i in &idx {
        let orig = xp[i];
        let mut central = |h: f32| {
            xp[i] = orig + h;
            let lp = f(&xp);
            xp[i] = orig - h;
            let lm = f(&xp);
            xp[i] = orig;
            (lp - lm) / (2.0 * h as f64)
        };
        // Richardson extrapolation cancels the O(h^2) truncation error of central differences.
        let (d1, d2) = (central(eps), central(eps / 2.0));
        let num = (4.0 * d2 - d1) / 3.0;
        let ana = grad[i] as f64;
        let err = (num - ana).abs() / (num.abs().max(ana.abs()) + 1e-2);
        worst = worst.max(err);
        assert!(err < tol, "{name}[{i}]: analytic {ana:.6e} vs numeric {num:.6e} (rel err {err:.2e})");
    }
    eprintln!("{name}: {} entries, worst relative error {worst:.2e}", idx.len());
}

/// Compare `g` with central differences of `loss` at three entries of every tensor that
/// `include` names; returns the worst relative error found, with where.
pub fn check_layout(layout: &ParamLayout, p: &[f32], g: &[f32], loss: impl Fn(&[f32]) -> f64, include: impl Fn(&str) -> bool) -> String {
    let mut q = p.to_vec();
    let mut worst = (0.0f64, String::new());
    for e in layout.entries.iter().filter(|e| include(&e.name)) {
        let r = e.range();
        let picks = [r.start, r.start + r.len() / 2, r.end - 1];
        for &i in &picks {
            // ReLUs make the loss piecewise smooth and f32 rounding adds noise: a kink inside
            // [x-h, x+h] spoils large steps, cancellation noise spoils small ones. A correct
            // gradient agrees with the central difference at some step; a wrong one at none.
            let orig = q[i];
            let ana = g[i] as f64;
            let mut err = f64::INFINITY;
            let mut num = f64::NAN;
            for h in [1e-2f32, 5e-3, 2e-3, 1e-3, 5e-4, 2e-4, 1e-4] {
                q[i] = orig + h;
                let lp = loss(&q);
                q[i] = orig - h;
                let lm = loss(&q);
                q[i] = orig;
                let d = (lp - lm) / (2.0 * h as f64);
                let e = (d - ana).abs() / (d.abs().max(ana.abs()) + 1e-2);
                if e < err {
                    (err, num) = (e, d);
                }
            }
            if err > worst.0 {
                worst = (err, format!("{}[{}]: analytic {ana:.5e} numeric {num:.5e}", e.name, i - r.start));
            }
            assert!(err < 3e-2, "{}[{}]: analytic {ana:.6e} vs numeric {num:.6e} (rel err {err:.2e})", e.name, i - r.start);
        }
    }
    format!("{:.2e} at {}", worst.0, worst.1)
}

fn weighted(y: &[f32], w: &[f32]) -> f64 {
    y.iter().zip(w).map(|(a, b)| (*a as f64) * (*b as f64)).sum()
}

#[test]
fn linear_backward_matches_finite_differences() {
    let mut lay = ParamLayout::new();
    lay.begin_block("t");
    let l = Linear::new(&mut lay, "fc", 5, 4);
    lay.end_block();
    let p = lay.init(1);
    let rows = 3;
    let x = randn(rows * 5, 2, 1.0);
    let w = randn(rows * 4, 3, 1.0);
    let mut g = vec![0.0; p.len()];
    let mut dx = vec![0.0; x.len()];
    l.backward(&p, &mut g, &x, rows, &w, Some((&mut dx, false)));
    let run = |p: &[f32], x: &[f32]| {
        let mut y = vec![0.0; rows * 4];
        l.forward(p, x, rows, &mut y);
        weighted(&y, &w)
    };
    check("linear.params", &p, &g, &mut |q| run(q, &x), 1e-2, 1e-2);
    check("linear.input", &x, &dx, &mut |q| run(&p, q), 1e-2, 1e-2);
}

#[test]
fn mlp_and_gaussian_head_backward_match_finite_differences() {
    let mut lay = ParamLayout::new();
    lay.begin_block("t");
    let m = Mlp::new(&mut lay, "emb", &[6, 8, 7], false);
    let gm = GaussianMlp::new(&mut lay, "g", 7, &[9, 9], 3, 1e-3);
    lay.end_block();
    let p = lay.init(4);
    let rows = 4;
    let x = randn(rows * 6, 5, 1.0);
    let (wm, ws) = (randn(rows * 3, 6, 1.0), randn(rows * 3, 7, 1.0));
    let run = |p: &[f32], x: &[f32], mc: &mut MlpCache, gc: &mut GaussianMlpCache| {
        m.forward(p, x, rows, mc);
        gm.forward(p, mc.output(), rows, gc);
        weighted(&gc.head.mean, &wm) + weighted(&gc.head.std, &ws)
    };
    let (mut mc, mut gc) = (MlpCache::default(), GaussianMlpCache::default());
    run(&p, &x, &mut mc, &mut gc);
    let mut g = vec![0.0; p.len()];
    let mut dmid = vec![0.0; rows * 7];
    let mut dstd = ws.clone();
    gm.backward(&p, &mut g, &mut gc, &wm, &mut dstd, Some((&mut dmid, false)));
    let mut dx = vec![0.0; x.len()];
    m.backward(&p, &mut g, &mut mc, &dmid, Some((&mut dx, false)));
    check("mlp+head.params", &p, &g, &mut |q| run(q, &x, &mut MlpCache::default(), &mut GaussianMlpCache::default()), 1e-2, 2e-2);
    check("mlp+head.input", &x, &dx, &mut |q| run(&p, q, &mut MlpCache::default(), &mut GaussianMlpCache::default()), 1e-2, 2e-2);
}

fn gru_check(bidirectional: bool, with_h0: bool) {
    let (inp, hid, layers, steps, batch) = (3, 4, 2, 5, 2);
    let mut lay = ParamLayout::new();
    lay.begin_block("t");
    let gru = Gru::new(&mut lay, "gru", inp, hid, layers, bidirectional);
    lay.end_block();
    let p = lay.init(8);
    let x = randn(steps * batch * inp, 9, 1.0);
    let w = randn(steps * batch * gru.out_dim(), 10, 1.0);
    let h0: Option<Vec<Vec<f32>>> = with_h0.then(|| (0..layers * gru.dirs()).map(|k| randn(batch * hid, 20 + k as u64, 0.8)).collect());
    let run = |p: &[f32], x: &[f32], c: &mut GruCache| {
        gru.forward(p, x, steps, batch, h0.as_deref(), c);
        weighted(c.output(), &w)
    };
    let mut c = GruCache::default();
    run(&p, &x, &mut c);
    // Inference on pre-packed weights computes the same outputs.
    let packed = crate::nn::params::packed_matrices(&lay, &p);
    let mut ci = GruCache::default();
    gru.infer(&p, &packed, &x, steps, batch, h0.as_deref(), &mut ci);
    let diff = c.output().iter().zip(ci.output()).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(diff < 1e-5 && ci.output().len() == c.output().len(), "infer differs from forward by {diff}");
    let mut g = vec![0.0; p.len()];
    let mut dx = vec![0.0; x.len()];
    gru.backward(&p, &mut g, &w, &mut c, Some(&mut dx));
    let tag = format!("gru(bi={bidirectional},h0={with_h0})");
    check(&format!("{tag}.params"), &p, &g, &mut |q| run(q, &x, &mut GruCache::default()), 1e-2, 2e-2);
    check(&format!("{tag}.input"), &x, &dx, &mut |q| run(&p, q, &mut GruCache::default()), 1e-2, 2e-2);
    if let Some(h0) = &h0 {
        // The first layer's initial state.
        let dh0 = c.layers[0][0].dh0().to_vec();
        let mut hh = h0.clone();
        check(
            &format!("{tag}.h0"),
            &h0[0],
            &dh0,
            &mut |q| {
                hh[0] = q.to_vec();
                let mut c = GruCache::default();
                gru.forward(&p, &x, steps, batch, Some(&hh), &mut c);
                weighted(c.output(), &w)
            },
            1e-2,
            2e-2,
        );
    }
}

#[test]
fn causal_gru_backward_matches_finite_differences() {
    gru_check(false, false);
    gru_check(false, true);
}

#[test]
fn bidirectional_gru_backward_matches_finite_differences() {
    gru_check(true, false);
}

#[test]
fn gaussian_terms_have_the_right_gradients() {
    let n = 6;
    let x = randn(n, 1, 1.0);
    let m = randn(n, 2, 1.0);
    let s: Vec<f32> = randn(n, 3, 0.5).iter().map(|v| v.abs() + 0.3).collect();
    let (mut dm, mut ds) = (vec![0.0; n], vec![0.0; n]);
    gaussian_log_lik(&x, &m, &s, 1.0, &mut dm, &mut ds);
    let z = |a: &mut Vec<f32>| a.iter_mut().for_each(|v| *v = 0.0);
    check("loglik.mean", &m, &dm, &mut |q| gaussian_log_lik(&x, q, &s, 1.0, &mut vec![0.0; n], &mut vec![0.0; n]), 1e-3, 1e-2);
    check("loglik.std", &s, &ds, &mut |q| gaussian_log_lik(&x, &m, q, 1.0, &mut vec![0.0; n], &mut vec![0.0; n]), 1e-3, 1e-2);
    let mp = randn(n, 4, 1.0);
    let sp: Vec<f32> = randn(n, 5, 0.5).iter().map(|v| v.abs() + 0.4).collect();
    let (mut dmq, mut dsq, mut dmp, mut dsp) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let kl = gaussian_kl(&m, &s, &mp, &sp, 1.0, &mut dmq, &mut dsq, Some((&mut dmp, &mut dsp)));
    assert!(kl > 0.0);
    let mut scratch = (vec![0.0; n], vec![0.0; n]);
    let mut f = |a: &[f32], b: &[f32], c: &[f32], d: &[f32]| {
        z(&mut scratch.0);
        z(&mut scratch.1);
        gaussian_kl(a, b, c, d, 1.0, &mut scratch.0, &mut scratch.1, None)
    };
    check("kl.mq", &m, &dmq, &mut |q| f(q, &s, &mp, &sp), 1e-2, 1e-2);
    check("kl.sq", &s, &dsq, &mut |q| f(&m, q, &mp, &sp), 1e-2, 1e-2);
    check("kl.mp", &mp, &dmp, &mut |q| f(&m, &s, q, &sp), 1e-2, 1e-2);
    check("kl.sp", &sp, &dsp, &mut |q| f(&m, &s, &mp, q), 1e-2, 1e-2);
    // KL of a distribution with itself is zero.
    let self_kl = gaussian_kl(&m, &s, &m, &s, 1.0, &mut vec![0.0; n], &mut vec![0.0; n], None);
    assert!(self_kl.abs() < 1e-6);
}
