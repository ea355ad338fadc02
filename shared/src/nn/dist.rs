//! Diagonal-Gaussian terms of the ELBO with their gradients: log-likelihood, KL divergence and the
//! reparameterised sample. Sums accumulate in f64.

const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// `sum log N(x | mean, std)`; adds `scale * d/dmean` and `scale * d/dstd` of that sum into the
/// gradient buffers (pass `scale = -1/B` to descend on the negative average).
pub fn gaussian_log_lik(x: &[f32], mean: &[f32], std: &[f32], scale: f32, dmean: &mut [f32], dstd: &mut [f32]) -> f64 {
    let mut ll = 0.0f64;
    for i in 0..x.len() {
        let s = std[i];
        let d = (x[i] - mean[i]) / s;
        ll -= 0.5 * (d as f64) * (d as f64) + (s as f64).ln() + HALF_LN_2PI;
        dmean[i] += scale * d / s;
        dstd[i] += scale * (d * d - 1.0) / s;
    }
    ll
}

/// `sum KL(N(mq, sq) || N(mp, sp))` with gradients (times `scale`) for all four parameters.
/// Pass `None` for the prior's gradients when it is fixed (the standard normal).
#[allow(clippy::too_many_arguments)]
pub fn gaussian_kl(
    mq: &[f32],
    sq: &[f32],
    mp: &[f32],
    sp: &[f32],
    scale: f32,
    dmq: &mut [f32],
    dsq: &mut [f32],
    mut dprior: Option<(&mut [f32], &mut [f32])>,
) -> f64 {
    let mut kl = 0.0f64;
    for i in 0..mq.len() {
        let (a, b) = (sq[i], sp[i]);
        let diff = mq[i] - mp[i];
        let inv_b2 = 1.0 / (b * b);
        kl += ((b / a) as f64).ln() + ((a * a + diff * diff) * 0.5 * inv_b2) as f64 - 0.5;
        dmq[i] += scale * diff * inv_b2;
        dsq[i] += scale * (a * inv_b2 - 1.0 / a);
        if let Some((dmp, dsp)) = dprior.as_mut() {
            dmp[i] -= scale * diff * inv_b2;
            dsp[i] += scale * (1.0 / b - (a * a + diff * diff) * inv_b2 / b);
        }
    }
    kl
}

/// `out = mean + std * eps`.
pub fn reparameterise(mean: &[f32], std: &[f32], eps: &[f32], out: &mut [f32]) {
    for i in 0..mean.len() {
        out[i] = mean[i] + std[i] * eps[i];
    }
}

/// Backward of `reparameterise`: `dmean += dout`, `dstd += dout * eps`.
pub fn reparameterise_backward(dout: &[f32], eps: &[f32], dmean: &mut [f32], dstd: &mut [f32]) {
    for i in 0..dout.len() {
        dmean[i] += dout[i];
        dstd[i] += dout[i] * eps[i];
    }
}
