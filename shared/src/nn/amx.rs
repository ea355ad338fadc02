//! Optional bf16 matrix products on Intel AMX tiles, accumulating in f32 (the CPU counterpart of
//! TF32 on GPUs, and of PyTorch's `torch.backends.mkldnn.matmul.fp32_precision = "bf16"`).
//!
//! Why: on CPUs with AMX-BF16 (Sapphire Rapids and later) one core multiplies bf16 tiles about
//! four times faster than its AVX-512 FMA units multiply f32. Inputs are rounded to bf16 (8
//! mantissa bits) on the way into the tiles; sums, activations, gradients, Adam state and the
//! weights themselves stay f32. Off by default: `set_matmul_precision(MatmulPrecision::Bf16)`
//! switches every training-time product (`ops::sgemm` and the GRU's per-step products) for the
//! whole process. Inference on pre-packed weights (planner, filter) always runs in f32.
//!
//! Layouts (`op(A)`: m x k, `op(B)`: k x n):
//! - A is rounded into row-major bf16 with k padded to a multiple of 32 and m to a multiple of
//!   32 (zero rows), so that a 16 x 32 tile is one strided load.
//! - B is rounded into panels of 16 columns; panel `j` holds `kp / 2` rows of 16 (k, k+1) pairs
//!   ("VNNI" layout), 64 bytes per row, panels one after another.
//! - The kernel keeps a 32 x 32 block of C in four tiles and multiplies 32 values of k at a time.

use std::sync::atomic::{AtomicBool, Ordering};

/// Precision of the inputs of training-time matrix products.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatmulPrecision {
    /// f32 inputs and sums (the reference; gradient checks run in it).
    #[default]
    F32,
    /// Inputs rounded to bf16, f32 sums, on AMX tiles.
    Bf16,
}

impl std::str::FromStr for MatmulPrecision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(MatmulPrecision::F32),
            "bf16" => Ok(MatmulPrecision::Bf16),
            _ => Err(format!("unknown matmul precision {s:?} (expected f32 or bf16)")),
        }
    }
}

impl std::fmt::Display for MatmulPrecision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            MatmulPrecision::F32 => "f32",
            MatmulPrecision::Bf16 => "bf16",
        })
    }
}

static BF16: AtomicBool = AtomicBool::new(false);

/// Whether training-time products run in bf16 on AMX tiles.
#[inline]
pub fn enabled() -> bool {
    BF16.load(Ordering::Relaxed)
}

/// Switch the precision of training-time products for the whole process. Asking for bf16 on a
/// CPU (or kernel) without AMX-BF16 is an error, not a silent fallback.
pub fn set_matmul_precision(p: MatmulPrecision) -> Result<(), String> {
    if p == MatmulPrecision::Bf16 {
        imp::request_permission()?;
    }
    BF16.store(p == MatmulPrecision::Bf16, Ordering::Relaxed);
    Ok(())
}

/// The current precision.
pub fn matmul_precision() -> MatmulPrecision {
    if enabled() {
        MatmulPrecision::Bf16
    } else {
        MatmulPrecision::F32
    }
}

/// Round to the nearest bf16 (ties to even); NaN stays NaN so that the trainer's NaN guard
/// still sees it.
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    if x.is_nan() {
        0x7fc0
    } else {
        rounded
    }
}

#[inline(always)]
pub fn from_bf16(x: u16) -> f32 {
    f32::from_bits((x as u32) << 16)
}

const TILE_K: usize = 32;
const BLOCK: usize = 32;
/// Values of k per pass over C: keeps a 32-row block of A (32 KiB) in L1 and the matching rows
/// of B in L2.
const K_CHUNK: usize = 512;

fn round_up(x: usize, to: usize) -> usize {
    x.div_ceil(to) * to
}

/// B rounded and laid out for the tiles once, for products that reuse it (the GRU's per-step
/// recurrent product).
#[derive(Clone, Debug, Default)]
pub struct PackedB {
    k: usize,
    n: usize,
    kp: usize,
    np: usize,
    /// `np / 16` panels of `kp / 2` rows of 16 bf16 pairs.
    data: Vec<u32>,
}

impl PackedB {
    /// Pack `op(b)` (`k x n`; `b_t`: `b` is stored `n x k`).
    pub fn pack(&mut self, k: usize, n: usize, b: &[f32], b_t: bool) {
        self.k = k;
        self.n = n;
        self.kp = round_up(k.max(1), TILE_K);
        self.np = round_up(n.max(1), BLOCK);
        pack_b(k, n, b, b_t, self.kp, self.np, &mut self.data);
    }
}

/// `out[i] = bf16(lo[i]) | bf16(hi[i]) << 16`: a (k, k + 1) pair as the tiles read it.
#[inline(always)]
fn pairs(lo: &[f32], hi: &[f32], out: &mut [u32]) {
    for ((o, &l), &h) in out.iter_mut().zip(lo).zip(hi) {
        *o = to_bf16(l) as u32 | (to_bf16(h) as u32) << 16;
    }
}

#[inline(always)]
fn round_row(src: &[f32], dst: &mut [u16]) {
    dst.iter_mut().zip(src).for_each(|(d, &s)| *d = to_bf16(s));
}

/// Grow-only resize without zeroing what the caller overwrites anyway.
fn ensure_len<T: Copy + Default>(buf: &mut Vec<T>, n: usize) {
    if buf.len() < n {
        buf.resize(n, T::default());
    }
}

/// The packed buffers hold u32 (k, k + 1) pairs; this is the same memory as single bf16 values.
fn as_bf16(buf: &mut [u32]) -> &mut [u16] {
    // SAFETY: u16 is less aligned than u32 and has no invalid bit patterns.
    unsafe { std::slice::from_raw_parts_mut(buf.as_mut_ptr() as *mut u16, buf.len() * 2) }
}

/// Row-major A: `op(a)` rounded into `mp x kp` bf16 (rows `lda` apart in `a`); the k padding is
/// zero (the padded rows of m only reach rows of the result that are dropped).
fn pack_a(m: usize, k: usize, a: &[f32], lda: usize, a_t: bool, mp: usize, kp: usize, dst: &mut Vec<u32>) {
    ensure_len(dst, mp * kp / 2);
    // SAFETY: AMX CPUs have AVX-512 (checked with the tile permission).
    unsafe { pack_a_avx512(m, k, a, lda, a_t, kp, dst) }
}

#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma"))]
unsafe fn pack_a_avx512(m: usize, k: usize, a: &[f32], lda: usize, a_t: bool, kp: usize, dst: &mut [u32]) {
    if !a_t {
        for (i, row) in as_bf16(dst).chunks_exact_mut(kp).take(m).enumerate() {
            round_row(&a[i * lda..i * lda + k], &mut row[..k]);
            row[k..].fill(0);
        }
        return;
    }
    // `a` is stored k x m: rows 2r and 2r + 1 give the pairs of all m rows of A at once
    // (vectorised), which then scatter to their rows, 16 pairs (one tile width) at a time.
    let (kh, zeros) = (kp / 2, vec![0.0f32; m]);
    let mut block = vec![0u32; 16 * m];
    for r0 in (0..kh).step_by(16) {
        for rr in 0..16 {
            let p = 2 * (r0 + rr);
            let lo = if p < k { &a[p * lda..p * lda + m] } else { &zeros[..] };
            let hi = if p + 1 < k { &a[(p + 1) * lda..(p + 1) * lda + m] } else { &zeros[..] };
            pairs(lo, hi, &mut block[rr * m..(rr + 1) * m]);
        }
        for i in 0..m {
            let row = &mut dst[i * kh + r0..i * kh + r0 + 16];
            for (rr, d) in row.iter_mut().enumerate() {
                *d = block[rr * m + i];
            }
        }
    }
}

/// VNNI panels of `op(b)` (see the module comment), zero-padded to `kp x np`.
fn pack_b(k: usize, n: usize, b: &[f32], b_t: bool, kp: usize, np: usize, dst: &mut Vec<u32>) {
    ensure_len(dst, kp * np / 2);
    // SAFETY: as for `pack_a`.
    unsafe { pack_b_avx512(k, n, b, b_t, kp, np, dst) }
}

#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma"))]
unsafe fn pack_b_avx512(k: usize, n: usize, b: &[f32], b_t: bool, kp: usize, np: usize, dst: &mut [u32]) {
    let kh = kp / 2;
    let panel = kh * 16; // u32 pairs per panel of 16 columns
    let dst = &mut dst[..kp * np / 2];
    if !b_t {
        // Stored k x n: rows 2r and 2r + 1 interleave into pair row r of every panel.
        let zeros = [0.0f32; 16];
        for r in 0..kh {
            let (p, q) = (2 * r, 2 * r + 1);
            for j in 0..np / 16 {
                let (c0, c1) = (16 * j, (16 * j + 16).min(n));
                let out = &mut dst[j * panel + r * 16..j * panel + r * 16 + 16];
                if p >= k || c0 >= n {
                    out.fill(0);
                    continue;
                }
                let lo = &b[p * n + c0..p * n + c1];
                let hi = if q < k { &b[q * n + c0..q * n + c1] } else { &zeros[..c1 - c0] };
                pairs(lo, hi, &mut out[..c1 - c0]);
                out[c1 - c0..].fill(0);
            }
        }
        return;
    }
    // Stored n x k: row q of `b` is column q of op(b), its (k, k + 1) pairs already adjacent:
    // round it, then scatter its pairs down the column of its panel.
    dst.fill(0);
    let mut row = vec![0u32; kh];
    for q in 0..n {
        let half = as_bf16(&mut row);
        round_row(&b[q * k..q * k + k], &mut half[..k]);
        half[k..].fill(0);
        let (j, c) = (q / 16, q % 16);
        let col = &mut dst[j * panel..(j + 1) * panel];
        for (r, &v) in row.iter().enumerate() {
            col[r * 16 + c] = v;
        }
    }
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// Per-thread buffers of one product (grow-only, so the hot loops do not allocate).
#[derive(Default)]
struct Scratch {
    a: Vec<u32>,
    b: PackedB,
    acc: Vec<f32>,
}

/// `c = alpha * op(a) * op(b) + beta * c`, the contract of `ops::sgemm`, in bf16 on AMX tiles.
#[allow(clippy::too_many_arguments)]
pub fn gemm(m: usize, n: usize, k: usize, alpha: f32, a: &[f32], a_t: bool, b: &[f32], b_t: bool, beta: f32, c: &mut [f32]) {
    // A is the operand that may need a transposing pack. C^T = op(B)^T op(A)^T moves that work
    // to B's side where it is cheaper (B's pack only interleaves rows) or smaller.
    let swap = a_t && (b_t || n < m);
    SCRATCH.with(|s| {
        let s = &mut *s.borrow_mut();
        let (mm, nn) = if swap { (n, m) } else { (m, n) };
        let (mp, kp) = (round_up(mm, BLOCK), round_up(k, TILE_K));
        if swap {
            // op(B)^T is `b` with the opposite flag; rows of `b` are k (b_t) or n long.
            pack_a(n, k, b, if b_t { k } else { n }, !b_t, mp, kp, &mut s.a);
            s.b.pack(k, m, a, !a_t);
        } else {
            pack_a(m, k, a, if a_t { m } else { k }, a_t, mp, kp, &mut s.a);
            s.b.pack(k, n, b, b_t);
        }
        let np = s.b.np;
        ensure_len(&mut s.acc, mp * np);
        imp::product(&s.a, mp, kp, &s.b, &mut s.acc);
        let acc = &s.acc;
        if swap {
            for i in 0..m {
                for j in 0..n {
                    let v = alpha * acc[j * np + i];
                    let d = &mut c[i * n + j];
                    *d = if beta == 0.0 { v } else { v + beta * *d };
                }
            }
        } else {
            for i in 0..mm {
                let (src, dst) = (&acc[i * np..i * np + nn], &mut c[i * nn..(i + 1) * nn]);
                if beta == 0.0 {
                    dst.iter_mut().zip(src).for_each(|(d, &v)| *d = alpha * v);
                } else {
                    dst.iter_mut().zip(src).for_each(|(d, &v)| *d = alpha * v + beta * *d);
                }
            }
        }
    });
}

/// `y[r][..n] = x[r][..k] . B + bias` (`bias` given) or `+= x[r][..k] . B` for `rows` rows
/// (`x` rows `ldx` apart, `y` rows `ldy` apart), B packed once by `PackedB::pack`.
#[allow(clippy::too_many_arguments)]
pub fn matmul_rows(rows: usize, x: &[f32], ldx: usize, b: &PackedB, bias: Option<&[f32]>, y: &mut [f32], ldy: usize) {
    let (k, n, np) = (b.k, b.n, b.np);
    SCRATCH.with(|s| {
        let s = &mut *s.borrow_mut();
        let mp = round_up(rows, BLOCK);
        pack_a(rows, k, x, ldx, false, mp, b.kp, &mut s.a);
        ensure_len(&mut s.acc, mp * np);
        imp::product(&s.a, mp, b.kp, b, &mut s.acc);
        for r in 0..rows {
            let (src, dst) = (&s.acc[r * np..r * np + n], &mut y[r * ldy..r * ldy + n]);
            match bias {
                Some(bias) => dst.iter_mut().zip(src).zip(bias).for_each(|((d, &v), &b)| *d = v + b),
                None => dst.iter_mut().zip(src).for_each(|(d, &v)| *d += v),
            }
        }
    });
}

#[cfg(target_arch = "x86_64")]
mod imp {
    use super::{PackedB, BLOCK, K_CHUNK, TILE_K};
    use std::arch::asm;
    use std::cell::Cell;
    use std::sync::OnceLock;

    /// CPUID leaf 7: EDX bit 22 is AMX-BF16, bit 24 AMX-TILE; then ask Linux for the tile state
    /// (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`), which it grants per process.
    pub fn request_permission() -> Result<(), String> {
        static GRANTED: OnceLock<Result<(), String>> = OnceLock::new();
        GRANTED
            .get_or_init(|| {
                let leaf = std::arch::x86_64::__cpuid_count(7, 0);
                // The packing loops are compiled for AVX-512, which every AMX CPU has.
                let avx512 = is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") && is_x86_feature_detected!("avx512vl") && is_x86_feature_detected!("avx512dq");
                if leaf.edx & (1 << 22) == 0 || leaf.edx & (1 << 24) == 0 || !avx512 {
                    return Err("this CPU has no AMX-BF16 tiles; use matmul precision f32".into());
                }
                const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
                const XFEATURE_XTILEDATA: libc::c_long = 18;
                // SAFETY: a plain syscall with integer arguments.
                let r = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) };
                if r != 0 {
                    return Err(format!("the kernel refused AMX tile state ({}); use matmul precision f32", std::io::Error::last_os_error()));
                }
                Ok(())
            })
            .clone()
    }

    thread_local! {
        static CONFIGURED: Cell<bool> = const { Cell::new(false) };
    }

    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    /// Eight tiles of 16 rows x 64 bytes, set once per thread (the tile configuration is
    /// per-thread state, saved across context switches).
    fn configure_thread() {
        if CONFIGURED.with(|c| c.replace(true)) {
            return;
        }
        let mut cfg = TileConfig([0; 64]);
        cfg.0[0] = 1; // palette 1
        for t in 0..8 {
            cfg.0[16 + 2 * t] = 64; // bytes per row
            cfg.0[48 + t] = 16; // rows
        }
        // SAFETY: permission was granted by `set_matmul_precision`; the config is valid.
        unsafe { asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
    }

    /// `acc = A B` over all of k: `a` is `mp x kp` bf16 row-major (as pairs), `acc` is
    /// `mp x b.np` f32 (its previous contents are ignored).
    pub fn product(a: &[u32], mp: usize, kp: usize, b: &PackedB, acc: &mut [f32]) {
        assert!(a.len() >= mp * kp / 2 && acc.len() >= mp * b.np && b.data.len() >= kp * b.np / 2 && kp == b.kp);
        // Without the kernel's permission the first tile instruction would kill the process.
        if let Err(e) = request_permission() {
            panic!("bf16 product without AMX: {e}");
        }
        configure_thread();
        let panel = kp * 8; // u32 pairs per panel of 16 columns
        for k0 in (0..kp).step_by(K_CHUNK) {
            let steps = ((kp - k0).min(K_CHUNK)) / TILE_K;
            for m0 in (0..mp).step_by(BLOCK) {
                for n0 in (0..b.np).step_by(BLOCK) {
                    let j = n0 / 16;
                    // SAFETY: every tile load reads 16 rows inside the packed buffers (their
                    // sizes are asserted above) and every store writes inside `acc`.
                    unsafe {
                        block_32x32(
                            a.as_ptr().add((m0 * kp + k0) / 2),
                            kp * 2,
                            b.data.as_ptr().add(j * panel + (k0 / 2) * 16),
                            b.data.as_ptr().add((j + 1) * panel + (k0 / 2) * 16),
                            steps,
                            acc.as_mut_ptr().add(m0 * b.np + n0),
                            b.np * 4,
                            k0 == 0,
                        )
                    };
                }
            }
        }
    }

    /// C (32 x 32 f32 at `c`, rows `ldc` bytes apart) = (`zero`) or += A (32 rows `lda` bytes
    /// apart) times two B panels, over `steps` x 32 values of k.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn block_32x32(a: *const u32, lda: usize, b0: *const u32, b1: *const u32, steps: usize, c: *mut f32, ldc: usize, zero: bool) {
        if zero {
            asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
        } else {
            asm!(
                "tileloadd tmm0, [{c0} + {ldc}*1]",
                "tileloadd tmm1, [{c1} + {ldc}*1]",
                "tileloadd tmm2, [{c2} + {ldc}*1]",
                "tileloadd tmm3, [{c3} + {ldc}*1]",
                c0 = in(reg) c,
                c1 = in(reg) c.add(16),
                c2 = in(reg) c.byte_add(16 * ldc),
                c3 = in(reg) c.byte_add(16 * ldc).add(16),
                ldc = in(reg) ldc,
                options(nostack, readonly),
            );
        }
        // The tile registers are not the compiler's: they keep C between the two asm blocks.
        asm!(
            "2:",
            "tileloadd tmm4, [{a0} + {lda}*1]",
            "tileloadd tmm5, [{a1} + {lda}*1]",
            "tileloadd tmm6, [{b0} + {row}*1]",
            "tileloadd tmm7, [{b1} + {row}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "add {a0}, 64",
            "add {a1}, 64",
            "add {b0}, 1024",
            "add {b1}, 1024",
            "dec {steps}",
            "jnz 2b",
            "tilestored [{c0} + {ldc}*1], tmm0",
            "tilestored [{c1} + {ldc}*1], tmm1",
            "tilestored [{c2} + {ldc}*1], tmm2",
            "tilestored [{c3} + {ldc}*1], tmm3",
            a0 = inout(reg) a => _,
            a1 = inout(reg) a.byte_add(16 * lda) => _,
            b0 = inout(reg) b0 => _,
            b1 = inout(reg) b1 => _,
            lda = in(reg) lda,
            row = in(reg) 64usize,
            steps = inout(reg) steps => _,
            c0 = in(reg) c,
            c1 = in(reg) c.add(16),
            c2 = in(reg) c.byte_add(16 * ldc),
            c3 = in(reg) c.byte_add(16 * ldc).add(16),
            ldc = in(reg) ldc,
            options(nostack),
        );
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    use super::PackedB;
    pub fn request_permission() -> Result<(), String> {
        Err("bf16 matmuls need AMX (x86_64); use matmul precision f32".into())
    }
    pub fn product(_: &[u32], _: usize, _: usize, _: &PackedB, _: &mut [f32]) {
        unreachable!("bf16 products are never enabled off x86_64")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testdata::randn;

    fn reference(m: usize, n: usize, k: usize, a: &[f32], a_t: bool, b: &[f32], b_t: bool) -> Vec<f64> {
        // Products of the bf16-rounded inputs in f64: what the tiles compute, up to f32 sums.
        let r = |x: f32| from_bf16(to_bf16(x)) as f64;
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    let av = if a_t { a[p * m + i] } else { a[i * k + p] };
                    let bv = if b_t { b[j * k + p] } else { b[p * n + j] };
                    c[i * n + j] += r(av) * r(bv);
                }
            }
        }
        c
    }

    #[test]
    fn rounding_is_to_nearest_even_and_keeps_nan() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        assert_eq!(from_bf16(to_bf16(1.0 + 1.0 / 256.0)), 1.0); // tie, rounds to even
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    }

    /// Every transpose combination, shapes that are not multiples of the tiles, k longer than
    /// one chunk, alpha and beta: against the f64 product of the rounded inputs.
    #[test]
    fn tile_products_match_the_rounded_reference() {
        // The products are called directly: the process-wide switch stays f32 for the tests
        // running beside this one.
        if imp::request_permission().is_err() {
            eprintln!("no AMX-BF16 on this machine: skipped");
            return;
        }
        for &(m, n, k) in &[(37, 45, 19), (70, 33, 600), (5, 96, 64), (64, 20, 1100)] {
            let a = randn(m * k, 1, 1.0);
            let b = randn(k * n, 2, 1.0);
            for a_t in [false, true] {
                for b_t in [false, true] {
                    let want = reference(m, n, k, &a, a_t, &b, b_t);
                    let mut c = randn(m * n, 3, 1.0);
                    let c0 = c.clone();
                    gemm(m, n, k, 0.5, &a, a_t, &b, b_t, 2.0, &mut c);
                    for i in 0..m * n {
                        let w = 0.5 * want[i] + 2.0 * c0[i] as f64;
                        assert!((c[i] as f64 - w).abs() < 1e-4 * (k as f64).sqrt(), "{m}x{n}x{k} {a_t} {b_t} [{i}]: {} vs {w}", c[i]);
                    }
                }
            }
            // The per-step form: bias and accumulate, rows apart by a stride.
            let mut packed = PackedB::default();
            packed.pack(k, n, &b, false);
            let want = reference(m, n, k, &a, false, &b, false);
            let bias = randn(n, 4, 1.0);
            let mut y = vec![0.0; m * (n + 3)];
            matmul_rows(m, &a, k, &packed, Some(&bias), &mut y, n + 3);
            matmul_rows(m, &a, k, &packed, None, &mut y, n + 3);
            for i in 0..m {
                for j in 0..n {
                    let w = 2.0 * want[i * n + j] + bias[j] as f64;
                    assert!((y[i * (n + 3) + j] as f64 - w).abs() < 2e-4 * (k as f64).sqrt());
                }
            }
        }
    }
}
