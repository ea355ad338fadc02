//! Fused elementwise kernels of the GRU time loop. Written as plain slice loops over a whole time
//! step so that LLVM vectorises them; compiled three times, for the baseline target, AVX2+FMA and
//! AVX-512, and picked at run time (binaries stay portable). `tanh` is a rational approximation (max abs
//! error ~1e-7 on f32, see the test), which unlike libm's `tanhf` vectorises.

/// Defines `pub fn $name(args)` that runs `$body(args)` compiled for the best instruction set the
/// CPU has (AVX-512, AVX2+FMA, or the baseline), detected once.
macro_rules! dispatch {
    ($(#[$doc:meta])* pub fn $name:ident($($arg:ident: $ty:ty),*) => $body:ident) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) {
                    $body($($arg),*)
                }
                match $crate::nn::kernels::simd_tier() {
                    // SAFETY: the CPU supports the features each variant was compiled for.
                    $crate::nn::kernels::SimdTier::Avx512 => return unsafe { avx512($($arg),*) },
                    $crate::nn::kernels::SimdTier::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::nn::kernels::SimdTier::Baseline => {}
                }
            }
            $body($($arg),*)
        }
    };
}

/// Ordered widest first, so `max` picks the narrower of two tiers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum SimdTier {
    Avx512,
    Avx2,
    Baseline,
}

/// The widest instruction set the kernels may use on this CPU (detected once). The environment
/// variable `SALT_SIMD` (`avx512`, `avx2` or `baseline`) caps it, for A/B measurements.
pub fn simd_tier() -> SimdTier {
    use std::sync::OnceLock;
    static TIER: OnceLock<SimdTier> = OnceLock::new();
    *TIER.get_or_init(|| {
        let cap = match std::env::var("SALT_SIMD").as_deref() {
            Ok("baseline") => SimdTier::Baseline,
            Ok("avx2") => SimdTier::Avx2,
            _ => SimdTier::Avx512,
        };
        detected_tier().max(cap)
    })
}

fn detected_tier() -> SimdTier {
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
        let avx512 = is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512vl")
            && is_x86_feature_detected!("avx512dq")
            && is_x86_feature_detected!("avx512bw");
        if avx2 && avx512 {
            return SimdTier::Avx512;
        }
        if avx2 {
            return SimdTier::Avx2;
        }
    }
    SimdTier::Baseline
}

// The coefficients are those of the fit, digits kept as printed.
#[allow(clippy::excessive_precision)]
#[inline(always)]
pub fn tanh_fast(x: f32) -> f32 {
    // Odd/even minimax polynomials p(x)/q(x) on [-7.9, 7.9]; tanh is +-1 to f32 precision beyond.
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let mut p = x2 * -2.760_768_5e-16 + 2.000_187_9e-13;
    p = p * x2 + -8.604_671_5e-11;
    p = p * x2 + 5.122_297e-8;
    p = p * x2 + 1.485_722_4e-5;
    p = p * x2 + 6.372_619_3e-4;
    p = p * x2 + 4.893_524_6e-3;
    p *= x;
    let mut q = x2 * 1.198_258_4e-6 + 1.185_347e-4;
    q = q * x2 + 2.268_434_6e-3;
    q = q * x2 + 4.893_525_2e-3;
    p / q
}

#[inline(always)]
pub fn sigmoid_fast(x: f32) -> f32 {
    0.5 + 0.5 * tanh_fast(0.5 * x)
}

/// e^x by range reduction (x = n ln2 + r, |r| <= ln2/2) and a degree-6 polynomial; relative error
/// ~1e-7; branch-free so that it vectorises. Inputs are clamped to [-87, 88].
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor(); // floor vectorises, round does not
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let mut p = 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    // 2^n without a float-to-int cast (Rust's saturating `as` does not vectorise): adding
    // 1.5 * 2^23 puts the integer n + 127 (in 2..=254 after the clamp) in the low mantissa bits,
    // and the shift moves it into the exponent field while dropping everything above.
    let biased = n + (12_582_912.0 + 127.0);
    p * f32::from_bits(biased.to_bits() << 23)
}

/// ln(x) for finite x > 0: exponent and mantissa split, mantissa centred on 1, then the atanh
/// series 2(s + s^3/3 + ...) with s = f / (2 + f); absolute error ~1e-7.
#[inline(always)]
pub fn ln_fast(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let big = m > std::f32::consts::SQRT_2;
    m = if big { m * 0.5 } else { m };
    e += big as i32;
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let s2 = s * s;
    let mut q = 1.0 / 9.0;
    q = q * s2 + 1.0 / 7.0;
    q = q * s2 + 1.0 / 5.0;
    q = q * s2 + 1.0 / 3.0;
    q = q * s2 + 1.0;
    2.0 * s * q + e as f32 * std::f32::consts::LN_2
}

/// softplus(x) = max(x, 0) + ln(1 + e^-|x|).
#[inline(always)]
pub fn softplus_fast(x: f32) -> f32 {
    x.max(0.0) + ln_fast(1.0 + exp_fast(-x.abs()))
}

#[inline(always)]
fn softplus_floor_impl(pre: &[f32], floor: f32, out: &mut [f32]) {
    for (o, &x) in out.iter_mut().zip(pre) {
        *o = softplus_fast(x) + floor;
    }
}

dispatch! {
    /// `out = softplus(pre) + floor`, elementwise (the standard deviations of every Gaussian head).
    pub fn softplus_floor(pre: &[f32], floor: f32, out: &mut [f32]) => softplus_floor_impl
}

/// sin and cos of `x` in [-pi, pi] by odd/even Taylor polynomials to degree 11/12 (error ~1e-6
/// at the ends of the range); branch-free.
#[inline(always)]
#[allow(clippy::excessive_precision)]
fn sincos_fast(x: f32) -> (f32, f32) {
    let x2 = x * x;
    let mut s = -2.505_210_8e-8; // -1/11!
    s = s * x2 + 2.755_731_9e-6;
    s = s * x2 - 1.984_127e-4;
    s = s * x2 + 8.333_333e-3;
    s = s * x2 - 1.666_666_7e-1;
    s = s * x2 + 1.0;
    let mut c = 2.087_675_7e-9; // 1/12!
    c = c * x2 - 2.755_731_9e-7;
    c = c * x2 + 2.480_158_7e-5;
    c = c * x2 - 1.388_888_9e-3;
    c = c * x2 + 4.166_666_7e-2;
    c = c * x2 - 0.5;
    c = c * x2 + 1.0;
    (s * x, c)
}

#[inline(always)]
fn box_muller_impl(bits: &[u32], out: &mut [f32]) {
    debug_assert!(out.len().is_multiple_of(2) && bits.len() == out.len());
    // Pairs of 24-bit uniforms: u1 in (0, 1], u2 in [0, 1) -> two independent N(0, 1) values.
    for (o, b) in out.chunks_exact_mut(2).zip(bits.chunks_exact(2)) {
        let u1 = ((b[0] >> 8) as f32 + 1.0) * (1.0 / 16_777_216.0);
        let u2 = (b[1] >> 8) as f32 * (1.0 / 16_777_216.0);
        let r = (-2.0 * ln_fast(u1)).sqrt();
        let (s, c) = sincos_fast(std::f32::consts::TAU * u2 - std::f32::consts::PI);
        o[0] = r * c;
        o[1] = r * s;
    }
}

dispatch! {
    /// Standard normal samples from uniform random bits (Box-Muller, vectorised): `out.len()` must
    /// be even and `bits.len() == out.len()`.
    pub fn box_muller(bits: &[u32], out: &mut [f32]) => box_muller_impl
}

/// Slices of one time step, `rows x hid` (gates `rows x 3 hid`).
pub struct StepForward<'a> {
    pub hid: usize,
    pub xp: &'a [f32],
    pub hp: &'a [f32],
    pub prev: &'a [f32],
    pub r: &'a mut [f32],
    pub z: &'a mut [f32],
    pub n: &'a mut [f32],
    pub hn: &'a mut [f32],
    pub out: &'a mut [f32],
}

#[inline(always)]
fn forward_impl(s: StepForward) {
    let h = s.hid;
    let rows = s.prev.len() / h;
    for b in 0..rows {
        let (xp, hp) = (&s.xp[b * 3 * h..(b + 1) * 3 * h], &s.hp[b * 3 * h..(b + 1) * 3 * h]);
        let (xr, xz, xn) = (&xp[..h], &xp[h..2 * h], &xp[2 * h..]);
        let (hr, hz, hnn) = (&hp[..h], &hp[h..2 * h], &hp[2 * h..]);
        let prev = &s.prev[b * h..(b + 1) * h];
        let r = &mut s.r[b * h..(b + 1) * h];
        let z = &mut s.z[b * h..(b + 1) * h];
        let n = &mut s.n[b * h..(b + 1) * h];
        let hn = &mut s.hn[b * h..(b + 1) * h];
        let out = &mut s.out[b * h..(b + 1) * h];
        for j in 0..h {
            let rj = sigmoid_fast(xr[j] + hr[j]);
            let zj = sigmoid_fast(xz[j] + hz[j]);
            let nj = tanh_fast(xn[j] + rj * hnn[j]);
            r[j] = rj;
            z[j] = zj;
            n[j] = nj;
            hn[j] = hnn[j];
            out[j] = nj + zj * (prev[j] - nj);
        }
    }
}

/// Backward slices of one time step. `dh` holds dL/dh_t on entry (carry + output gradient added
/// here from `dout`) and the direct part of dL/dh_{t-1} (`dh * z`) on exit.
pub struct StepBackward<'a> {
    pub hid: usize,
    pub dout: &'a [f32],
    pub prev: &'a [f32],
    pub r: &'a [f32],
    pub z: &'a [f32],
    pub n: &'a [f32],
    pub hn: &'a [f32],
    pub dh: &'a mut [f32],
    pub dxp: &'a mut [f32],
    pub dhp: &'a mut [f32],
}

#[inline(always)]
fn backward_impl(s: StepBackward) {
    let h = s.hid;
    let rows = s.prev.len() / h;
    for b in 0..rows {
        let o = b * h;
        let (dout, prev) = (&s.dout[o..o + h], &s.prev[o..o + h]);
        let (r, z, n, hn) = (&s.r[o..o + h], &s.z[o..o + h], &s.n[o..o + h], &s.hn[o..o + h]);
        let dh = &mut s.dh[o..o + h];
        let (dxr, rest) = s.dxp[b * 3 * h..(b + 1) * 3 * h].split_at_mut(h);
        let (dxz, dxn) = rest.split_at_mut(h);
        let (dhr, rest) = s.dhp[b * 3 * h..(b + 1) * 3 * h].split_at_mut(h);
        let (dhz, dhn) = rest.split_at_mut(h);
        for j in 0..h {
            let g = dh[j] + dout[j];
            let dnp = g * (1.0 - z[j]) * (1.0 - n[j] * n[j]);
            let drp = dnp * hn[j] * r[j] * (1.0 - r[j]);
            let dzp = g * (prev[j] - n[j]) * z[j] * (1.0 - z[j]);
            dxr[j] = drp;
            dxz[j] = dzp;
            dxn[j] = dnp;
            dhr[j] = drp;
            dhz[j] = dzp;
            dhn[j] = dnp * r[j];
            dh[j] = g * z[j];
        }
    }
}

#[inline(always)]
fn relu_backward_impl(grad: &mut [f32], act: &[f32]) {
    grad.iter_mut().zip(act).for_each(|(d, &a)| *d = if a <= 0.0 { 0.0 } else { *d });
}

dispatch! {
    /// Zero the gradient where the ReLU's output `act` is not positive.
    pub fn relu_backward(grad: &mut [f32], act: &[f32]) => relu_backward_impl
}

#[inline(always)]
fn add_colsum_impl(x: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    for r in 0..rows {
        for (o, v) in out[..cols].iter_mut().zip(&x[r * cols..(r + 1) * cols]) {
            *o += v;
        }
    }
}

dispatch! {
    /// Column sums of a row-major `rows x cols` matrix, added into `out` (bias gradients).
    pub fn add_colsum(x: &[f32], rows: usize, cols: usize, out: &mut [f32]) => add_colsum_impl
}

dispatch! {
    pub fn gru_step_forward(s: StepForward) => forward_impl
}

dispatch! {
    pub fn gru_step_backward(s: StepBackward) => backward_impl
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `.ci/run` runs the kernel tests again with `SALT_SIMD=avx2` and `SALT_SIMD=baseline`: the
    /// cap must really select those kernels there, or those runs would test the widest tier again.
    #[test]
    fn the_simd_cap_selects_the_tier() {
        let want = match std::env::var("SALT_SIMD").as_deref() {
            Ok("baseline") => SimdTier::Baseline,
            Ok("avx2") => SimdTier::Avx2.max(detected_tier()),
            _ => detected_tier(),
        };
        eprintln!("kernels: {:?} (detected {:?})", simd_tier(), detected_tier());
        assert_eq!(simd_tier(), want);
    }

    #[test]
    fn fast_tanh_and_sigmoid_match_libm() {
        let (mut et, mut es) = (0.0f32, 0.0f32);
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            et = et.max((tanh_fast(x) - x.tanh()).abs());
            es = es.max((sigmoid_fast(x) - 1.0 / (1.0 + (-x).exp())).abs());
        }
        assert!(et < 1e-6 && es < 1e-6, "max errors: tanh {et:e}, sigmoid {es:e}");
        assert_eq!(tanh_fast(100.0), tanh_fast(7.905_311));
        assert!((tanh_fast(-50.0) + 1.0).abs() < 1e-6);
    }

    #[test]
    fn box_muller_gives_standard_normals() {
        use rand::{RngCore, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let n = 200_000;
        let bits: Vec<u32> = (0..n).map(|_| rng.next_u32()).collect();
        let mut x = vec![0.0f32; n];
        box_muller(&bits, &mut x);
        let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        let kurt = x.iter().map(|&v| (v as f64 - mean).powi(4)).sum::<f64>() / n as f64 / (var * var);
        let within1 = x.iter().filter(|v| v.abs() < 1.0).count() as f64 / n as f64;
        assert!(mean.abs() < 0.01 && (var - 1.0).abs() < 0.01 && (kurt - 3.0).abs() < 0.05, "mean {mean} var {var} kurtosis {kurt}");
        assert!((within1 - 0.6827).abs() < 0.005, "P(|x| < 1) = {within1}");
        assert!(x.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn fast_exp_ln_and_softplus_match_libm() {
        let (mut ee, mut el, mut es) = (0.0f32, 0.0f32, 0.0f32);
        for i in -200_000..=200_000 {
            let x = i as f32 * 4e-4;
            ee = ee.max(((exp_fast(x) - x.exp()) / x.exp()).abs());
            let sp = x.max(0.0) + (-x.abs()).exp().ln_1p();
            es = es.max((softplus_fast(x) - sp).abs() / sp.max(1e-3));
        }
        for i in 1..=100_000 {
            let x = i as f32 * 1e-3;
            el = el.max((ln_fast(x) - x.ln()).abs());
        }
        // The clamp ends: 2^n for n = -125 and 127 must still be built correctly.
        for x in [-87.0f32, -86.5, 87.5, 88.0] {
            ee = ee.max(((exp_fast(x) - x.exp()) / x.exp()).abs());
        }
        assert_eq!(exp_fast(-1e4), exp_fast(-87.0));
        assert!(exp_fast(1e4).is_finite() && exp_fast(1e4) == exp_fast(88.0));
        assert!(ee < 1e-6, "exp rel err {ee:e}");
        assert!(el < 1e-6, "ln abs err {el:e}");
        assert!(es < 1e-4, "softplus err {es:e}");
        let mut out = [0.0f32; 3];
        softplus_floor(&[-30.0, 0.0, 30.0], 1e-3, &mut out);
        assert!((out[1] - (std::f32::consts::LN_2 + 1e-3)).abs() < 1e-6 && (out[2] - 30.001).abs() < 1e-4 && out[0] >= 1e-3);
    }
}
