//! Optional bf16 matrix products on Intel AMX tiles or AVX512-BF16 dot products, accumulating in
//! f32 (the CPU counterpart of TF32 on GPUs, and of PyTorch's
//! `torch.backends.mkldnn.matmul.fp32_precision = "bf16"`).
//!
//! Why: on CPUs with AMX-BF16 (Sapphire Rapids and later) one core multiplies bf16 tiles about four
//! times faster than its AVX-512 FMA units multiply f32. Without tiles, AVX512-BF16 (Zen 4, Cooper
//! Lake) does twice the f32 FMA's products per instruction: measured on 2 Zen 4 cores, 0.63x the
//! f32 EM step's time and 0.69x the planner's (`Engine`, docs/benchmarks.md). Inputs are rounded to
//! bf16 (8 mantissa bits) on the way into the tiles; sums, activations, gradients, Adam state and
//! the weights themselves stay f32. Off by default: `set_matmul_precision(MatmulPrecision::Bf16)`
//! switches every training-time product (`ops::sgemm` and the GRU's per-step products) for the
//! whole process. Inference is switched per caller instead: the planner's rollout can hold its
//! networks' weights in tiles (`Linear::tiles`, `salt eval --matmul bf16`); the state filter and
//! the policy always run in f32.
//!
//! Layouts (`op(A)`: m x k, `op(B)`: k x n):
//! - A is rounded into bf16 tiles of 16 rows x 32 values of k (1 KiB each, rows 64 bytes apart),
//!   m padded to a multiple of 32 and k to a multiple of 32 (zeros); the tiles of one band of 16
//!   rows follow each other along k. Contiguous tiles keep the loads free of the cache-set
//!   conflicts that rows a power of two apart cause.
//! - B is rounded into panels of 16 columns; panel `j` holds `kp / 2` rows of 16 (k, k+1) pairs
//!   ("VNNI" layout), 64 bytes per row, panels one after another.
//! - The tile kernel keeps a 32 x 32 block of C in four tiles and multiplies 32 values of k at a
//!   time (the dot-product kernel computes the same block from the same layouts);
//!   it runs over 64 x 64 groups of C, so that each band of A and each panel pair of B is read
//!   twice in a row. Full blocks of a plain product load and store C in place.

use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};

/// Precision of the inputs of training-time matrix products.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatmulPrecision {
    /// f32 inputs and sums (the reference; gradient checks run in it).
    #[default]
    F32,
    /// Inputs rounded to bf16, f32 sums, on AMX tiles or AVX512-BF16 dot products (`engine`).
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

/// What multiplies the bf16 inputs: both read the same packed layouts and sum in f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Engine {
    /// AMX tiles (Sapphire Rapids and later), 32 x 32 blocks of C per tile instruction group.
    Tiles,
    /// AVX512-BF16 dot products (`vdpbf16ps`, Zen 4 and Cooper Lake, or an AMX CPU whose
    /// kernel refuses tile state): a pair of products in each of 16 lanes per instruction,
    /// twice the f32 FMA's work.
    DotProducts,
}

impl std::fmt::Display for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Engine::Tiles => "AMX tiles",
            Engine::DotProducts => "AVX512-BF16 dot products",
        })
    }
}

/// The engine bf16 products run on here: AMX tiles where the CPU has them and the kernel grants
/// their state, else AVX512-BF16, else an error that names what is missing.
pub fn engine() -> Result<Engine, String> {
    imp::engine()
}

/// What a report says ran: `f32`, or `bf16` with the engine that multiplied.
pub fn describe(p: MatmulPrecision) -> String {
    match (p, engine()) {
        (MatmulPrecision::Bf16, Ok(e)) => format!("bf16 ({e})"),
        _ => p.to_string(),
    }
}

/// Switch the precision of training-time products for the whole process. Asking for bf16 on a
/// CPU (or kernel) with neither engine is an error, not a silent fallback.
pub fn set_matmul_precision(p: MatmulPrecision) -> Result<(), String> {
    if p == MatmulPrecision::Bf16 {
        engine()?;
    }
    BF16.store(p == MatmulPrecision::Bf16, Ordering::Relaxed);
    Ok(())
}

/// Sets a precision and restores the previous one when dropped, so that a command that trains
/// in bf16 leaves later work in the same process (evaluation, inspection) as it found it.
pub struct PrecisionGuard(MatmulPrecision);

impl PrecisionGuard {
    pub fn set(p: MatmulPrecision) -> Result<Self, String> {
        let previous = matmul_precision();
        set_matmul_precision(p)?;
        Ok(PrecisionGuard(previous))
    }
}

impl Drop for PrecisionGuard {
    fn drop(&mut self) {
        // The previous precision was in effect before, so switching back cannot fail.
        let _ = set_matmul_precision(self.0);
    }
}

/// Whether bf16 products can run here (either engine), without switching.
pub fn check_available() -> Result<(), String> {
    engine().map(|_| ())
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
/// Rows and columns of C per group of 2 x 2 kernel blocks (each band of A and panel pair of B
/// is read twice in a row).
const GROUP: usize = 64;
/// Values of k per pass over C when B is too large for L2 (weight gradients, k = batch x time):
/// the rows of B of one pass stay in L2 (1024 measured 5% faster than 256 or 512 on the model's
/// weight-gradient shapes, `examples/gemm_shapes.rs`).
const K_CHUNK: usize = 1024;
/// Packed B up to this size (weights) is used whole in one pass over C.
const B_IN_L2: usize = 1 << 20;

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
        SCRATCH.with(|s| self.pack_with(k, n, b, b_t, &mut s.borrow_mut().row));
    }

    fn pack_with(&mut self, k: usize, n: usize, b: &[f32], b_t: bool, row: &mut Vec<u32>) {
        self.k = k;
        self.n = n;
        self.kp = round_up(k.max(1), TILE_K);
        self.np = round_up(n.max(1), BLOCK);
        ensure_len(&mut self.data, self.kp * self.np / 2);
        ensure_len(row, self.kp / 2);
        // SAFETY: both engines' CPUs have AVX-512 (checked with the engine).
        unsafe { pack_b(k, n, b, b_t, self.kp, self.np, &mut self.data, row) }
    }

    fn bytes(&self) -> usize {
        self.kp * self.np * 2
    }
}

/// `out[i] = bf16(lo[i]) | bf16(hi[i]) << 16`: a (k, k + 1) pair as the tiles read it.
#[inline(always)]
fn pairs(lo: &[f32], hi: &[f32], out: &mut [u32]) {
    for ((o, &l), &h) in out.iter_mut().zip(lo).zip(hi) {
        *o = to_bf16(l) as u32 | (to_bf16(h) as u32) << 16;
    }
}

/// A pair whose second value lies in the k padding.
#[inline(always)]
fn singles(lo: &[f32], out: &mut [u32]) {
    out.iter_mut().zip(lo).for_each(|(o, &l)| *o = to_bf16(l) as u32);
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

/// Row-major A: `op(a)` (`m x k`, rows `lda` apart in `a`) rounded into `mp x kp` bf16 in `dst`
/// (`mp * kp / 2` pairs). The k padding is zero; the padded rows of m only reach rows of the
/// result that are dropped. `block`: scratch for the transposing pack.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma"))]
#[allow(clippy::too_many_arguments)]
unsafe fn pack_a(m: usize, k: usize, a: &[f32], lda: usize, a_t: bool, kp: usize, dst: &mut [u32], block: &mut Vec<u32>) {
    let tiles_k = kp / TILE_K;
    // Offset (in pairs) of row i's 16 pairs in k-tile `kt`.
    let at = |i: usize, kt: usize| (((i / 16) * tiles_k + kt) * 16 + i % 16) * 16;
    if !a_t {
        let half = as_bf16(dst);
        for i in 0..m {
            let src = &a[i * lda..i * lda + k];
            // kp < k + 32, so every k-tile starts inside the row; only the last one is padded.
            for (kt, chunk) in src.chunks(TILE_K).enumerate() {
                let o = 2 * at(i, kt);
                let row = &mut half[o..o + TILE_K];
                round_row(chunk, &mut row[..chunk.len()]);
                row[chunk.len()..].fill(0);
            }
        }
        return;
    }
    // `a` is stored k x m: rows 2r and 2r + 1 give the pairs of all m rows of A at once
    // (vectorised), which then scatter to their rows, 16 pairs (one tile width) at a time.
    let kh = kp / 2;
    ensure_len(block, 16 * m);
    debug_assert_eq!(kh % 16, 0);
    for r0 in (0..kh).step_by(16) {
        for rr in 0..16 {
            let (p, out) = (2 * (r0 + rr), &mut block[rr * m..(rr + 1) * m]);
            match (p < k, p + 1 < k) {
                (true, true) => pairs(&a[p * lda..p * lda + m], &a[(p + 1) * lda..(p + 1) * lda + m], out),
                (true, false) => singles(&a[p * lda..p * lda + m], out),
                _ => out.fill(0),
            }
        }
        for i in 0..m {
            let o = at(i, r0 / 16);
            let row = &mut dst[o..o + 16];
            for (rr, d) in row.iter_mut().enumerate() {
                *d = block[rr * m + i];
            }
        }
    }
}

/// VNNI panels of `op(b)` (see the module comment), zero-padded to `kp x np`; `row`: scratch of
/// `kp / 2` pairs.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma"))]
#[allow(clippy::too_many_arguments)]
unsafe fn pack_b(k: usize, n: usize, b: &[f32], b_t: bool, kp: usize, np: usize, dst: &mut [u32], row: &mut [u32]) {
    let kh = kp / 2;
    let panel = kh * 16; // pairs per panel of 16 columns
    let dst = &mut dst[..kp * np / 2];
    if !b_t {
        // Stored k x n: rows 2r and 2r + 1 interleave into pair row r of every panel.
        for r in 0..kh {
            let p = 2 * r;
            for j in 0..np / 16 {
                let (c0, c1) = (16 * j, (16 * j + 16).min(n));
                let out = &mut dst[j * panel + r * 16..j * panel + r * 16 + 16];
                if p >= k || c0 >= n {
                    out.fill(0);
                    continue;
                }
                let w = c1 - c0;
                if p + 1 < k {
                    pairs(&b[p * n + c0..p * n + c1], &b[(p + 1) * n + c0..(p + 1) * n + c1], &mut out[..w]);
                } else {
                    singles(&b[p * n + c0..p * n + c1], &mut out[..w]);
                }
                out[w..].fill(0);
            }
        }
        return;
    }
    // Stored n x k: row q of `b` is column q of op(b), its (k, k + 1) pairs already adjacent:
    // round it, then scatter its pairs down the column of its panel.
    if !n.is_multiple_of(16) {
        dst[(n / 16) * panel..].fill(0);
    }
    for q in 0..n {
        let half = as_bf16(&mut row[..kh]);
        round_row(&b[q * k..q * k + k], &mut half[..k]);
        half[k..].fill(0);
        let (j, c) = (q / 16, q % 16);
        let col = &mut dst[j * panel..(j + 1) * panel];
        for (r, &v) in row[..kh].iter().enumerate() {
            col[r * 16 + c] = v;
        }
    }
}

/// How a finished block of the f32 result lands in the caller's matrix.
#[derive(Clone, Copy)]
enum Finish {
    /// `c = alpha * acc + beta * c`, `transposed`: the block holds rows of C^T.
    Scale { alpha: f32, beta: f32, transposed: bool },
    /// `y += acc`.
    Add,
}

/// Write the part `rows x cols` of the result, held in `acc` (`lda` apart, indexed like the
/// result), into `c` (`ldc` apart; for `transposed`, result row `i` is column `i` of `c`).
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma"))]
unsafe fn finish(f: Finish, acc: &[f32], lda: usize, rows: Range<usize>, cols: Range<usize>, c: &mut [f32], ldc: usize) {
    if cols.is_empty() {
        return;
    }
    if let Finish::Scale { alpha, beta, transposed: true } = f {
        // Column writes in 16 x 16 blocks, so that each line of `c` is written whole.
        for i0 in rows.clone().step_by(16) {
            let i1 = (i0 + 16).min(rows.end);
            for j in cols.clone() {
                let dst = &mut c[j * ldc + i0..j * ldc + i1];
                for (d, i) in dst.iter_mut().zip(i0..i1) {
                    let v = alpha * acc[i * lda + j];
                    *d = if beta == 0.0 { v } else { v + beta * *d };
                }
            }
        }
        return;
    }
    for i in rows {
        let src = &acc[i * lda + cols.start..i * lda + cols.end];
        let dst = &mut c[i * ldc + cols.start..i * ldc + cols.end];
        match f {
            Finish::Scale { alpha, beta, .. } => {
                if beta == 0.0 {
                    dst.iter_mut().zip(src).for_each(|(d, &v)| *d = alpha * v);
                } else {
                    dst.iter_mut().zip(src).for_each(|(d, &v)| *d = alpha * v + beta * *d);
                }
            }
            Finish::Add => dst.iter_mut().zip(src).for_each(|(d, &v)| *d += v),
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
    block: Vec<u32>,
    row: Vec<u32>,
}

/// Where the tile kernel puts the full 32 x 32 blocks of a result: `rows x cols` of `c` (`ldc`
/// apart), whose values start the sums if `starts_sum`.
#[derive(Clone, Copy)]
struct Direct {
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    starts_sum: bool,
}

/// `result (m x b.n) = op(a) B` on `engine`, finished into `c` by `f`: A packed here, B already
/// packed.
#[allow(clippy::too_many_arguments)]
fn product(s: &mut Scratch, engine: Engine, m: usize, a: &[f32], lda: usize, a_t: bool, b: &PackedB, f: Finish, c: &mut [f32], ldc: usize) {
    let (k, n, kp, np) = (b.k, b.n, b.kp, b.np);
    if m == 0 || n == 0 {
        return;
    }
    let (rows, cols) = if matches!(f, Finish::Scale { transposed: true, .. }) { (n, m) } else { (m, n) };
    assert!(c.len() >= (rows - 1) * ldc + cols && ldc >= cols, "bf16 product: result buffer too small");
    let mp = round_up(m, BLOCK);
    ensure_len(&mut s.a, mp * kp / 2);
    // SAFETY: both engines' CPUs have AVX-512 (checked with the engine).
    unsafe { pack_a(m, k, a, lda, a_t, kp, &mut s.a, &mut s.block) };
    // Full 32 x 32 blocks of a plain product go straight between the tiles and `c`; only the
    // ragged edges (and scaled or transposed results) pass through `acc`.
    let (direct, c_starts_sum) = match f {
        Finish::Scale { alpha, beta, transposed: false } if alpha == 1.0 && (beta == 0.0 || beta == 1.0) => (true, beta == 1.0),
        Finish::Add => (true, true),
        Finish::Scale { .. } => (false, false),
    };
    let full = direct.then(|| Direct { c: c.as_mut_ptr(), ldc, rows: m / BLOCK * BLOCK, cols: n / BLOCK * BLOCK, starts_sum: c_starts_sum });
    ensure_len(&mut s.acc, mp * np);
    let chunk = if b.bytes() <= B_IN_L2 { kp } else { K_CHUNK };
    for k0 in (0..kp).step_by(chunk) {
        imp::product(engine, &s.a, m, mp, kp, b, k0..(k0 + chunk).min(kp), &mut s.acc, full);
    }
    // SAFETY: as above.
    unsafe {
        match full {
            Some(d) => {
                finish(f, &s.acc, np, 0..d.rows, d.cols..n, c, ldc);
                finish(f, &s.acc, np, d.rows..m, 0..n, c, ldc);
            }
            None => finish(f, &s.acc, np, 0..m, 0..n, c, ldc),
        }
    }
}

/// `c = alpha * op(a) * op(b) + beta * c`, the contract of `ops::sgemm`, in bf16 on this CPU's
/// engine.
#[allow(clippy::too_many_arguments)]
pub fn gemm(m: usize, n: usize, k: usize, alpha: f32, a: &[f32], a_t: bool, b: &[f32], b_t: bool, beta: f32, c: &mut [f32]) {
    gemm_on(running_engine(), m, n, k, alpha, a, a_t, b, b_t, beta, c)
}

/// The engine of a product that was switched on (or asked for) after `engine()` succeeded.
fn running_engine() -> Engine {
    // Without the engine the first bf16 instruction would kill the process.
    engine().unwrap_or_else(|e| panic!("a bf16 product with no engine for it: {e}"))
}

#[allow(clippy::too_many_arguments)]
fn gemm_on(engine: Engine, m: usize, n: usize, k: usize, alpha: f32, a: &[f32], a_t: bool, b: &[f32], b_t: bool, beta: f32, c: &mut [f32]) {
    // A is the operand that may need a transposing pack. C^T = op(B)^T op(A)^T moves that work
    // to B's side where it is cheaper (B's pack only interleaves rows) or smaller.
    let swap = a_t && (b_t || n < m);
    SCRATCH.with(|s| {
        let s = &mut *s.borrow_mut();
        let mut packed = std::mem::take(&mut s.b);
        let f = Finish::Scale { alpha, beta, transposed: swap };
        if swap {
            // op(B)^T is `b` with the opposite flag; op(A)^T likewise.
            packed.pack_with(k, m, a, !a_t, &mut s.row);
            product(s, engine, n, b, if b_t { k } else { n }, !b_t, &packed, f, c, n);
        } else {
            packed.pack_with(k, n, b, b_t, &mut s.row);
            product(s, engine, m, a, if a_t { m } else { k }, a_t, &packed, f, c, n);
        }
        s.b = packed;
    });
}

/// `y[r][..n] = x[r][..k] . B + bias` (`bias` given) or `+= x[r][..k] . B` for `rows` rows
/// (`x` rows `ldx` apart, `y` rows `ldy` apart), B packed once by `PackedB::pack`.
pub fn matmul_rows(rows: usize, x: &[f32], ldx: usize, b: &PackedB, bias: Option<&[f32]>, y: &mut [f32], ldy: usize) {
    matmul_rows_on(running_engine(), rows, x, ldx, b, bias, y, ldy)
}

#[allow(clippy::too_many_arguments)]
fn matmul_rows_on(engine: Engine, rows: usize, x: &[f32], ldx: usize, b: &PackedB, bias: Option<&[f32]>, y: &mut [f32], ldy: usize) {
    // With a bias the rows start from it, and the product adds to them in place.
    if let Some(bias) = bias {
        for r in 0..rows {
            y[r * ldy..r * ldy + b.n].copy_from_slice(&bias[..b.n]);
        }
    }
    SCRATCH.with(|s| product(&mut s.borrow_mut(), engine, rows, x, ldx, false, b, Finish::Add, y, ldy));
}

#[cfg(target_arch = "x86_64")]
mod imp {
    use super::{Direct, Engine, PackedB, BLOCK, GROUP, TILE_K};
    use std::arch::asm;
    use std::arch::x86_64::*;
    use std::cell::Cell;
    use std::ops::Range;
    use std::sync::OnceLock;

    /// CPUID leaf 7: EDX bit 22 is AMX-BF16, bit 24 AMX-TILE; then ask Linux for the tile state
    /// (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`), which it grants per process.
    /// Without tiles, AVX512-BF16 (leaf 7 subleaf 1, EAX bit 5).
    pub fn engine() -> Result<Engine, String> {
        static FOUND: OnceLock<Result<Engine, String>> = OnceLock::new();
        FOUND
            .get_or_init(|| {
                // The packing loops are compiled for AVX-512, which every CPU of either engine has.
                let avx512 = is_x86_feature_detected!("avx512f")
                    && is_x86_feature_detected!("avx512bw")
                    && is_x86_feature_detected!("avx512vl")
                    && is_x86_feature_detected!("avx512dq");
                if !avx512 {
                    return Err("this CPU has no AVX-512, so neither AMX-BF16 tiles nor AVX512-BF16; use matmul precision f32".into());
                }
                let leaf = std::arch::x86_64::__cpuid_count(7, 0);
                let refused = if leaf.edx & (1 << 22) != 0 && leaf.edx & (1 << 24) != 0 {
                    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
                    const XFEATURE_XTILEDATA: libc::c_long = 18;
                    // SAFETY: a plain syscall with integer arguments.
                    let r = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) };
                    if r == 0 {
                        return Ok(Engine::Tiles);
                    }
                    Some(std::io::Error::last_os_error())
                } else {
                    None
                };
                if is_x86_feature_detected!("avx512bf16") {
                    return Ok(Engine::DotProducts);
                }
                Err(match refused {
                    Some(e) => format!("the kernel refused AMX tile state ({e}) and this CPU has no AVX512-BF16; use matmul precision f32"),
                    None => "this CPU has neither AMX-BF16 tiles nor AVX512-BF16; use matmul precision f32".into(),
                })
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

    /// `acc (mp x b.np) = A B` over the values `ks` of k (`+=` unless `ks` starts at 0), except
    /// the blocks that `direct` sends to the caller's matrix: `a` is `mp x kp` bf16 in tiles, of
    /// which the first `m` rows are the product's (the dot products skip the padding's rows).
    #[allow(clippy::too_many_arguments)]
    pub fn product(
        engine: Engine,
        a: &[u32],
        m: usize,
        mp: usize,
        kp: usize,
        b: &PackedB,
        ks: Range<usize>,
        acc: &mut [f32],
        direct: Option<Direct>,
    ) {
        assert!(a.len() >= mp * kp / 2 && acc.len() >= mp * b.np && b.data.len() >= kp * b.np / 2 && kp == b.kp && ks.end <= kp);
        // The caller's engine came from `engine()`, which found it here; a dot-product engine
        // asked for on a CPU with tiles (the tests) also has AVX512-BF16 there.
        let found = self::engine();
        assert!(
            found == Ok(engine) || (engine == Engine::DotProducts && is_x86_feature_detected!("avx512bf16")),
            "bf16 product on {engine} where the CPU gives {found:?}"
        );
        if engine == Engine::Tiles {
            configure_thread();
        }
        let panel = kp * 8; // pairs per panel of 16 columns (and per band of 16 rows of A)
        let steps = ks.len() / TILE_K;
        for g0 in (0..mp).step_by(GROUP) {
            for h0 in (0..b.np).step_by(GROUP) {
                for m0 in (g0..(g0 + GROUP).min(mp)).step_by(BLOCK) {
                    for n0 in (h0..(h0 + GROUP).min(b.np)).step_by(BLOCK) {
                        let (c, ldc, zero) = match direct {
                            // SAFETY: the block lies inside the caller's `rows x cols` of `c`.
                            Some(d) if m0 + BLOCK <= d.rows && n0 + BLOCK <= d.cols => {
                                (unsafe { d.c.add(m0 * d.ldc + n0) }, d.ldc * 4, ks.start == 0 && !d.starts_sum)
                            }
                            _ => (acc[m0 * b.np + n0..].as_mut_ptr(), b.np * 4, ks.start == 0),
                        };
                        // SAFETY: every tile load reads 1 KiB inside the packed buffers (sizes
                        // asserted above); the C block is inside `acc` or the caller's matrix.
                        unsafe {
                            let (a, b0, b1) = (
                                a.as_ptr().add((m0 / 16) * panel + (ks.start / 2) * 16),
                                b.data.as_ptr().add((n0 / 16) * panel + (ks.start / 2) * 16),
                                b.data.as_ptr().add((n0 / 16 + 1) * panel + (ks.start / 2) * 16),
                            );
                            match engine {
                                Engine::Tiles => block_32x32(a, panel * 4, b0, b1, steps, c, ldc, zero),
                                Engine::DotProducts => dot_block_32x32(a, panel * 4, b0, b1, steps, c, ldc, zero, m - m0),
                            }
                        };
                    }
                }
            }
        }
    }

    /// C (32 x 32 f32 at `c`, rows `ldc` bytes apart) = (`zero`) or += two bands of A (the
    /// second `band` bytes after the first) times two B panels, over `steps` x 32 values of k.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn block_32x32(a: *const u32, band: usize, b0: *const u32, b1: *const u32, steps: usize, c: *mut f32, ldc: usize, zero: bool) {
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
            "tileloadd tmm4, [{a0} + {row}*1]",
            "tileloadd tmm5, [{a1} + {row}*1]",
            "tileloadd tmm6, [{b0} + {row}*1]",
            "tileloadd tmm7, [{b1} + {row}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "add {a0}, 1024",
            "add {a1}, 1024",
            "add {b0}, 1024",
            "add {b1}, 1024",
            "dec {steps}",
            "jnz 2b",
            "tilestored [{c0} + {ldc}*1], tmm0",
            "tilestored [{c1} + {ldc}*1], tmm1",
            "tilestored [{c2} + {ldc}*1], tmm2",
            "tilestored [{c3} + {ldc}*1], tmm3",
            a0 = inout(reg) a => _,
            a1 = inout(reg) a.byte_add(band) => _,
            b0 = inout(reg) b0 => _,
            b1 = inout(reg) b1 => _,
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

    /// `block_32x32`'s contract with AVX512-BF16 dot products instead of tiles. The tile layouts
    /// serve as they are: row i of an A tile holds its 16 (k, k + 1) pairs, one 32-bit broadcast
    /// each, and a row of a B panel is one vector of 16 columns' pairs. Eight rows of C by two
    /// panels at a time keep 16 sums in registers; the other rows re-read B from L1. Groups of
    /// rows past `rows` (the padding of m, whose results are dropped) are skipped.
    #[target_feature(enable = "avx512f,avx512bf16")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn dot_block_32x32(
        a: *const u32,
        band: usize,
        b0: *const u32,
        b1: *const u32,
        steps: usize,
        c: *mut f32,
        ldc: usize,
        zero: bool,
        rows: usize,
    ) {
        const ROWS: usize = 8;
        for g in 0..rows.div_ceil(ROWS).min(BLOCK / ROWS) {
            let a_band = if g < 2 { a } else { a.byte_add(band) };
            let r0 = (g % 2) * ROWS;
            let row = |i: usize| c.byte_add((g * ROWS + i) * ldc);
            let mut acc = [[_mm512_setzero_ps(); 2]; ROWS];
            if !zero {
                for (i, sums) in acc.iter_mut().enumerate() {
                    *sums = [_mm512_loadu_ps(row(i)), _mm512_loadu_ps(row(i).add(16))];
                }
            }
            for step in 0..steps {
                // One k-step of 32 values: 1 KiB of each band and panel (`block_32x32`'s stride).
                let (at, p0, p1) = (a_band.add(step * 256), b0.add(step * 256), b1.add(step * 256));
                for pair in 0..16 {
                    let v0: __m512bh = std::mem::transmute(_mm512_loadu_si512(p0.add(pair * 16) as *const _));
                    let v1: __m512bh = std::mem::transmute(_mm512_loadu_si512(p1.add(pair * 16) as *const _));
                    for (i, sums) in acc.iter_mut().enumerate() {
                        let x: __m512bh = std::mem::transmute(_mm512_set1_epi32(*at.add((r0 + i) * 16 + pair) as i32));
                        sums[0] = _mm512_dpbf16_ps(sums[0], v0, x);
                        sums[1] = _mm512_dpbf16_ps(sums[1], v1, x);
                    }
                }
            }
            for (i, sums) in acc.iter().enumerate() {
                _mm512_storeu_ps(row(i), sums[0]);
                _mm512_storeu_ps(row(i).add(16), sums[1]);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    use super::{Direct, Engine, PackedB};
    pub fn engine() -> Result<Engine, String> {
        Err("bf16 matmuls need AMX or AVX512-BF16 (x86_64); use matmul precision f32".into())
    }
    #[allow(clippy::too_many_arguments)]
    pub fn product(_: Engine, _: &[u32], _: usize, _: usize, _: usize, _: &PackedB, _: std::ops::Range<usize>, _: &mut [f32], _: Option<Direct>) {
        unreachable!("bf16 products are never enabled off x86_64")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testdata::{naive_product, randn};

    /// Products of the bf16-rounded inputs in f64: what the tiles compute, up to f32 sums.
    fn reference(m: usize, n: usize, k: usize, a: &[f32], a_t: bool, b: &[f32], b_t: bool) -> Vec<f64> {
        naive_product(m, n, k, a, a_t, b, b_t, |x| from_bf16(to_bf16(x)) as f64)
    }

    #[test]
    fn rounding_is_to_nearest_even_and_keeps_nan() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        assert_eq!(from_bf16(to_bf16(1.0 + 1.0 / 256.0)), 1.0); // tie, rounds to even
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    }

    #[test]
    #[ignore = "needs AMX-BF16 tiles: .ci/run runs the amx_ tests where /proc/cpuinfo lists amx_bf16"]
    fn amx_tile_products_match_the_rounded_reference() {
        assert_eq!(engine(), Ok(Engine::Tiles), "this test needs AMX-BF16 tiles");
        products_match_the_rounded_reference(Engine::Tiles);
    }

    #[test]
    #[ignore = "needs AVX512-BF16: .ci/run runs the avx512bf16_ tests where /proc/cpuinfo lists avx512_bf16"]
    fn avx512bf16_dot_products_match_the_rounded_reference() {
        assert!(engine().is_ok() && is_x86_feature_detected!("avx512bf16"), "this test needs AVX512-BF16");
        products_match_the_rounded_reference(Engine::DotProducts);
    }

    /// Where neither engine is there, bf16 is refused by name, never run.
    #[test]
    fn bf16_is_refused_by_name_without_an_engine() {
        let cpu = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let listed = |flag: &str| cpu.split_whitespace().any(|w| w == flag);
        assert_eq!(describe(MatmulPrecision::F32), "f32");
        if let Ok(e) = engine() {
            assert_eq!(describe(MatmulPrecision::Bf16), format!("bf16 ({e})"));
        }
        match engine() {
            Ok(Engine::Tiles) => assert!(listed("amx_bf16"), "tiles on a CPU whose /proc/cpuinfo lists no amx_bf16"),
            Ok(Engine::DotProducts) => assert!(listed("avx512_bf16"), "dot products on a CPU whose /proc/cpuinfo lists no avx512_bf16"),
            Err(e) => {
                assert!(!listed("avx512_bf16"), "/proc/cpuinfo lists avx512_bf16, yet: {e}");
                assert!(e.contains("f32") && set_matmul_precision(MatmulPrecision::Bf16).is_err(), "{e}");
            }
        }
    }

    /// Every transpose combination, shapes that are not multiples of the tiles, k longer than
    /// one chunk, alpha and beta: against the f64 product of the rounded inputs. The products
    /// are called directly on `engine`: the process-wide switch stays f32 for the tests running
    /// beside this one.
    fn products_match_the_rounded_reference(engine: Engine) {
        for &(m, n, k) in &[(37, 45, 19), (70, 33, 600), (5, 96, 64), (64, 20, 1100), (40, 520, 1100)] {
            let a = randn(m * k, 1, 1.0);
            let b = randn(k * n, 2, 1.0);
            for a_t in [false, true] {
                for b_t in [false, true] {
                    let want = reference(m, n, k, &a, a_t, &b, b_t);
                    // Scaled (through the accumulator) and plain (tiles straight to C).
                    for (alpha, beta) in [(0.5f32, 2.0f32), (1.0, 0.0), (1.0, 1.0)] {
                        let mut c = randn(m * n, 3, 1.0);
                        let c0 = c.clone();
                        gemm_on(engine, m, n, k, alpha, &a, a_t, &b, b_t, beta, &mut c);
                        for i in 0..m * n {
                            let w = alpha as f64 * want[i] + beta as f64 * c0[i] as f64;
                            assert!(
                                (c[i] as f64 - w).abs() < 1e-4 * (k as f64).sqrt(),
                                "{m}x{n}x{k} {a_t} {b_t} {alpha} {beta} [{i}]: {} vs {w}",
                                c[i]
                            );
                        }
                    }
                }
            }
            // The per-step form: bias and accumulate, rows apart by a stride.
            let mut packed = PackedB::default();
            packed.pack(k, n, &b, false);
            let want = reference(m, n, k, &a, false, &b, false);
            let bias = randn(n, 4, 1.0);
            let mut y = vec![0.0; m * (n + 3)];
            matmul_rows_on(engine, m, &a, k, &packed, Some(&bias), &mut y, n + 3);
            matmul_rows_on(engine, m, &a, k, &packed, None, &mut y, n + 3);
            for i in 0..m {
                for j in 0..n {
                    let w = 2.0 * want[i * n + j] + bias[j] as f64;
                    assert!((y[i * (n + 3) + j] as f64 - w).abs() < 2e-4 * (k as f64).sqrt());
                }
            }
        }
    }
}
