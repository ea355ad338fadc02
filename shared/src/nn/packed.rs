//! Few-row products on pre-packed weights: `y = act(x B + bias)` where B (`k x n`) was laid out
//! once in column panels, so the product streams each panel from L1 and never re-packs it.
//!
//! Why: planning, filtering and the GRU time loops multiply a handful of rows (50 per thread)
//! by the same weights thousands of times; a general GEMM packs B on every call and leaves the
//! bias and ReLU to separate passes. With the weights packed once per weights version and bias
//! and ReLU fused into the kernel's store, these products run close to the FMA peak.
//!
//! Layout: panel `j` holds columns `Pj .. Pj + w_j` of B (`w_j = min(P, n - Pj)`), row by row
//! (`w_j` floats per row of B), starting at offset `P j k`, where the panel width P is two vector
//! registers: 32 columns on AVX-512 CPUs, 16 on AVX2 ones. A packed matrix therefore has exactly
//! `k * n` floats and can replace the plain matrix in a buffer of the same layout. CPUs without
//! AVX2 keep B row-major and multiply with gemm.

/// How B is laid out, and so which kernel multiplies by it.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Layout {
    /// 32-column panels, the AVX-512 kernel.
    Avx512Panels,
    /// 16-column panels, the AVX2 kernel. On an AVX2-only Zen 3 it multiplies the planner's and
    /// the GRU's shapes at 84-91 GFLOP/s a thread where gemm made 69-76 (`examples/packed_kernel`),
    /// and a CEM iteration at the paper's sizes takes 0.88x gemm's time (docs/benchmarks.md).
    Avx2Panels,
    /// Row-major, multiplied by gemm.
    Plain,
}

impl Layout {
    /// This CPU's layout (the `SALT_SIMD` cap applies, as it does to the other kernels).
    fn detected() -> Self {
        match super::kernels::simd_tier() {
            super::kernels::SimdTier::Avx512 => Layout::Avx512Panels,
            super::kernels::SimdTier::Avx2 => Layout::Avx2Panels,
            super::kernels::SimdTier::Baseline => Layout::Plain,
        }
    }

    /// Columns per panel; a plain matrix is one panel of all `n`.
    fn panel_width(self, n: usize) -> usize {
        match self {
            Layout::Avx512Panels => 32,
            Layout::Avx2Panels => 16,
            Layout::Plain => n.max(1),
        }
    }
}

/// Deepest slice of B per pass over the row blocks: a 256-deep panel (32 KB on AVX-512, 16 KB on
/// AVX2) stays in L1 beside its block of x.
const K_SLICE: usize = 256;

/// Pack the PyTorch-layout weight `w` (`n x k`, i.e. `out x in`) as B = W^T.
pub fn pack_transposed(w: &[f32], n: usize, k: usize, dst: &mut [f32]) {
    pack_with(Layout::detected(), n, k, dst, |row, col| w[col * k + row]);
}

/// Pack a row-major `k x n` matrix as B.
pub fn pack(b: &[f32], k: usize, n: usize, dst: &mut [f32]) {
    pack_with(Layout::detected(), n, k, dst, |row, col| b[row * n + col]);
}

fn pack_with(layout: Layout, n: usize, k: usize, dst: &mut [f32], at: impl Fn(usize, usize) -> f32) {
    assert!(dst.len() >= k * n, "packed buffer too small");
    let panel_width = layout.panel_width(n);
    for c0 in (0..n).step_by(panel_width) {
        let w = (n - c0).min(panel_width);
        let panel = &mut dst[k * c0..k * (c0 + w)];
        for row in 0..k {
            for c in 0..w {
                panel[row * w + c] = at(row, c0 + c);
            }
        }
    }
}

/// `y[r][..n] = act(x[r][..k] . B + bias)` for `rows` rows, B packed by `pack`/`pack_transposed`;
/// `x` rows are `ldx` apart and `y` rows `ldy` apart; `relu` applies max(0, .) on the way out.
#[allow(clippy::too_many_arguments)]
pub fn matmul_bias(rows: usize, k: usize, n: usize, x: &[f32], ldx: usize, packed: &[f32], bias: &[f32], relu: bool, y: &mut [f32], ldy: usize) {
    assert!(bias.len() >= n, "matmul_bias: bias too small");
    matmul_with(Layout::detected(), rows, k, n, x, ldx, packed, Some(bias), relu, y, ldy)
}

/// `y[r][..n] += x[r][..k] . B` (B packed as for `matmul_bias`).
#[allow(clippy::too_many_arguments)]
pub fn matmul_add(rows: usize, k: usize, n: usize, x: &[f32], ldx: usize, packed: &[f32], y: &mut [f32], ldy: usize) {
    matmul_with(Layout::detected(), rows, k, n, x, ldx, packed, None, false, y, ldy)
}

/// The product starting from `bias` (`Some`) or from the current `y` (`None`).
#[allow(clippy::too_many_arguments)]
fn matmul_with(
    layout: Layout,
    rows: usize,
    k: usize,
    n: usize,
    x: &[f32],
    ldx: usize,
    packed: &[f32],
    bias: Option<&[f32]>,
    relu: bool,
    y: &mut [f32],
    ldy: usize,
) {
    if rows == 0 || n == 0 {
        return;
    }
    assert!(x.len() >= (rows - 1) * ldx + k && ldx >= k, "matmul: x too small");
    assert!(y.len() >= (rows - 1) * ldy + n && ldy >= n, "matmul: y too small");
    assert!(packed.len() >= k * n, "matmul: weights too small");
    #[cfg(target_arch = "x86_64")]
    {
        let (xp, pp, bp, yp) = (x.as_ptr(), packed.as_ptr(), bias.map(<[f32]>::as_ptr), y.as_mut_ptr());
        // SAFETY: each panel layout is only chosen where its instruction set was detected; the
        // asserts above (and the callers' on `bias`) bound every access.
        match layout {
            Layout::Avx512Panels => return unsafe { panel_walk(avx512::KERNEL, rows, k, n, xp, ldx, pp, bp, relu, yp, ldy) },
            Layout::Avx2Panels => return unsafe { panel_walk(avx2::KERNEL, rows, k, n, xp, ldx, pp, bp, relu, yp, ldy) },
            Layout::Plain => {}
        }
    }
    if let Some(bias) = bias {
        for r in 0..rows {
            y[r * ldy..r * ldy + n].copy_from_slice(&bias[..n]);
        }
    }
    // SAFETY: the asserts above cover every element addressed by these strides.
    unsafe {
        gemm::gemm(
            rows,
            n,
            k,
            y.as_mut_ptr(),
            1,
            ldy as isize,
            true,
            x.as_ptr(),
            1,
            ldx as isize,
            packed.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    if relu {
        for r in 0..rows {
            y[r * ldy..r * ldy + n].iter_mut().for_each(|v| *v = v.max(0.0));
        }
    }
}

/// Split `rows` into blocks of at most `max_rows`, as even as possible (50 rows in blocks of at
/// most 8: 8,7,7,7,7,7,7), so that every kernel call keeps enough accumulators in flight.
fn row_blocks(rows: usize, max_rows: usize) -> impl Iterator<Item = (usize, usize)> {
    let blocks = rows.div_ceil(max_rows);
    let (base, extra) = (rows / blocks, rows % blocks);
    (0..blocks).scan(0, move |start, i| {
        let len = base + usize::from(i < extra);
        let s = *start;
        *start += len;
        Some((s, len))
    })
}

/// One block of rows times one slice of one panel: `(rows, k, x, ldx, panel, w, bias, relu, y,
/// ldy)`, with `x` and `y` at the block's first row and `k` the slice's depth.
#[cfg(target_arch = "x86_64")]
type Block = unsafe fn(usize, usize, *const f32, usize, *const f32, usize, Option<*const f32>, bool, *mut f32, usize);

/// The walk both panel kernels share: over B's panels of `panel_width` columns, each in slices of
/// at most K_SLICE rows, and over x's rows in blocks of at most `max_rows`. The panel is reused by
/// every row block, so it must stay in L1 beside a block of x: a 288-deep AVX-512 panel (36 KB)
/// and its x block (9 KB) do not fit a 48 KB L1, so deep products run in equal slices,
/// accumulating through y. Accumulators start from `bias` if given, else from `y`.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn panel_walk(
    (panel_width, max_rows, block): (usize, usize, Block),
    rows: usize,
    k: usize,
    n: usize,
    x: *const f32,
    ldx: usize,
    packed: *const f32,
    bias: Option<*const f32>,
    relu: bool,
    y: *mut f32,
    ldy: usize,
) {
    let slices = k.div_ceil(K_SLICE);
    let slice = k.div_ceil(slices);
    for c0 in (0..n).step_by(panel_width) {
        let w = (n - c0).min(panel_width);
        let panel = packed.add(k * c0);
        for k0 in (0..k).step_by(slice) {
            let kc = (k - k0).min(slice);
            let last = k0 + kc == k;
            let (p, act) = (panel.add(k0 * w), relu && last);
            for (r0, len) in row_blocks(rows, max_rows) {
                let (xr, yr) = (x.add(r0 * ldx + k0), y.add(r0 * ldy + c0));
                let b = if k0 == 0 { bias.map(|b| b.add(c0)) } else { None };
                block(len, kc, xr, ldx, p, w, b, act, yr, ldy);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;
    /// Columns per panel: two registers.
    const PANEL: usize = 32;
    /// Most rows one kernel call keeps in registers (2 accumulators each).
    const MAX_ROWS: usize = 8;
    /// The panel width, the most rows a block holds, and the kernel of one block.
    pub const KERNEL: (usize, usize, super::Block) = (PANEL, MAX_ROWS, block_of);

    /// `block` for a block of `len` rows and a panel of width `w` (compiled for AVX-512, so
    /// that `block` inlines into it).
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn block_of(
        len: usize,
        k: usize,
        x: *const f32,
        ldx: usize,
        p: *const f32,
        w: usize,
        b: Option<*const f32>,
        relu: bool,
        y: *mut f32,
        ldy: usize,
    ) {
        macro_rules! call {
            ($($m:literal)*) => {
                match (len, w > 16) {
                    $(($m, true) => block::<$m, true>(k, x, ldx, p, w, b, relu, y, ldy),
                      ($m, false) => block::<$m, false>(k, x, ldx, p, w, b, relu, y, ldy),)*
                    _ => unreachable!("row block of {len}"),
                }
            };
        }
        call!(1 2 3 4 5 6 7 8)
    }

    /// `M` rows times one panel of width `w` (`TWO`: w > 16, two registers per row).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn block<const M: usize, const TWO: bool>(
        k: usize,
        x: *const f32,
        ldx: usize,
        panel: *const f32,
        w: usize,
        bias: Option<*const f32>,
        relu: bool,
        y: *mut f32,
        ldy: usize,
    ) {
        let mask = |width: usize| -> __mmask16 {
            if width >= 16 {
                0xffff
            } else {
                ((1u32 << width) - 1) as __mmask16
            }
        };
        let (m0, m1) = (mask(w), mask(w.saturating_sub(16)));
        let zero = _mm512_setzero_ps();
        let (mut acc0, mut acc1) = ([zero; M], [zero; M]);
        for r in 0..M {
            let init = bias.unwrap_or(y.add(r * ldy));
            acc0[r] = _mm512_maskz_loadu_ps(m0, init);
            if TWO {
                acc1[r] = _mm512_maskz_loadu_ps(m1, init.add(16));
            }
        }
        for kk in 0..k {
            let p = panel.add(kk * w);
            let v0 = _mm512_maskz_loadu_ps(m0, p);
            let v1 = if TWO { _mm512_maskz_loadu_ps(m1, p.add(16)) } else { v0 };
            for r in 0..M {
                let a = _mm512_set1_ps(*x.add(r * ldx + kk));
                acc0[r] = _mm512_fmadd_ps(a, v0, acc0[r]);
                if TWO {
                    acc1[r] = _mm512_fmadd_ps(a, v1, acc1[r]);
                }
            }
        }
        for r in 0..M {
            let (mut a0, mut a1) = (acc0[r], acc1[r]);
            if relu {
                a0 = _mm512_max_ps(a0, zero);
                a1 = _mm512_max_ps(a1, zero);
            }
            _mm512_mask_storeu_ps(y.add(r * ldy), m0, a0);
            if TWO {
                _mm512_mask_storeu_ps(y.add(r * ldy + 16), m1, a1);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    /// Columns per panel: two registers.
    const PANEL: usize = 16;
    /// Most rows one kernel call keeps in registers: 12 accumulators, 2 panel registers and the
    /// broadcast x of the 16 there are.
    const MAX_ROWS: usize = 6;
    /// The panel width, the most rows a block holds, and the kernel of one block.
    pub const KERNEL: (usize, usize, super::Block) = (PANEL, MAX_ROWS, block_of);

    /// `block` for a block of `len` rows and a panel of width `w` (compiled for AVX2, so that
    /// `block` inlines into it).
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block_of(
        len: usize,
        k: usize,
        x: *const f32,
        ldx: usize,
        p: *const f32,
        w: usize,
        b: Option<*const f32>,
        relu: bool,
        y: *mut f32,
        ldy: usize,
    ) {
        macro_rules! call {
            ($($m:literal)*) => {
                match (len, w) {
                    $(($m, 16) => block::<$m, true, true>(k, x, ldx, p, w, b, relu, y, ldy),
                      ($m, 9..=15) => block::<$m, true, false>(k, x, ldx, p, w, b, relu, y, ldy),
                      ($m, _) => block::<$m, false, false>(k, x, ldx, p, w, b, relu, y, ldy),)*
                    _ => unreachable!("row block of {len}"),
                }
            };
        }
        call!(1 2 3 4 5 6)
    }

    /// Lanes `0..width` (at most 8) set, for masked loads and stores.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn lanes(width: usize) -> __m256i {
        _mm256_cmpgt_epi32(_mm256_set1_epi32(width.min(8) as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
    }

    /// 8 floats from `p`, only the lanes of `m` unless the panel is `FULL`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn load<const FULL: bool>(p: *const f32, m: __m256i) -> __m256 {
        if FULL {
            _mm256_loadu_ps(p)
        } else {
            _mm256_maskload_ps(p, m)
        }
    }

    /// `M` rows times one panel of width `w` (`TWO`: w > 8, two registers per row; `FULL`: w =
    /// 16, so that no load or store needs a mask).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block<const M: usize, const TWO: bool, const FULL: bool>(
        k: usize,
        x: *const f32,
        ldx: usize,
        panel: *const f32,
        w: usize,
        bias: Option<*const f32>,
        relu: bool,
        y: *mut f32,
        ldy: usize,
    ) {
        let (m0, m1) = (lanes(w), lanes(w.saturating_sub(8)));
        let zero = _mm256_setzero_ps();
        let (mut acc0, mut acc1) = ([zero; M], [zero; M]);
        for r in 0..M {
            let init = bias.unwrap_or(y.add(r * ldy));
            acc0[r] = load::<FULL>(init, m0);
            if TWO {
                acc1[r] = load::<FULL>(init.add(8), m1);
            }
        }
        for kk in 0..k {
            let p = panel.add(kk * w);
            let v0 = load::<FULL>(p, m0);
            let v1 = if TWO { load::<FULL>(p.add(8), m1) } else { v0 };
            for r in 0..M {
                let a = _mm256_broadcast_ss(&*x.add(r * ldx + kk));
                acc0[r] = _mm256_fmadd_ps(a, v0, acc0[r]);
                if TWO {
                    acc1[r] = _mm256_fmadd_ps(a, v1, acc1[r]);
                }
            }
        }
        for r in 0..M {
            let (mut a0, mut a1) = (acc0[r], acc1[r]);
            if relu {
                a0 = _mm256_max_ps(a0, zero);
                a1 = _mm256_max_ps(a1, zero);
            }
            let out = y.add(r * ldy);
            if FULL {
                _mm256_storeu_ps(out, a0);
                _mm256_storeu_ps(out.add(8), a1);
            } else {
                _mm256_maskstore_ps(out, m0, a0);
                if TWO {
                    _mm256_maskstore_ps(out.add(8), m1, a1);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The layouts this CPU can multiply by (`SALT_SIMD` caps them, as it caps the detected one).
    fn layouts() -> Vec<Layout> {
        let all = [Layout::Avx512Panels, Layout::Avx2Panels, Layout::Plain];
        let from = all.iter().position(|&l| l == Layout::detected()).unwrap();
        all[from..].to_vec()
    }

    fn naive(rows: usize, k: usize, n: usize, x: &[f32], b: &[f32], bias: &[f32], relu: bool) -> Vec<f32> {
        let mut y = vec![0.0; rows * n];
        for r in 0..rows {
            for c in 0..n {
                let v = bias[c] + (0..k).map(|i| x[r * k + i] * b[i * n + c]).sum::<f32>();
                y[r * n + c] = if relu { v.max(0.0) } else { v };
            }
        }
        y
    }

    #[test]
    fn packed_products_match_the_naive_product() {
        for &(rows, k, n) in
            &[(1, 1, 1), (3, 7, 5), (8, 33, 16), (9, 17, 17), (50, 290, 256), (13, 64, 33), (17, 40, 63), (2, 256, 1), (11, 768, 40), (5, 513, 3)]
        {
            let x: Vec<f32> = (0..rows * k).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i * 53 % 97) as f32 - 48.0) / 48.0).collect();
            let bias: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - 1.0).collect();
            // The same B given transposed (PyTorch layout) must pack to the same panels.
            let w: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
            // Every layout this CPU can multiply: an AVX-512 CPU runs the AVX2 kernel too.
            for layout in layouts() {
                let (mut packed, mut packed_t) = (vec![0.0; k * n], vec![0.0; k * n]);
                pack_with(layout, n, k, &mut packed, |row, col| b[row * n + col]);
                pack_with(layout, n, k, &mut packed_t, |row, col| w[col * k + row]);
                assert_eq!(packed, packed_t);
                for relu in [false, true] {
                    let want = naive(rows, k, n, &x, &b, &bias, relu);
                    let mut got = vec![f32::NAN; rows * n];
                    matmul_with(layout, rows, k, n, &x, k, &packed, Some(&bias), relu, &mut got, n);
                    // Accumulating onto y = bias gives the same product.
                    let mut acc: Vec<f32> = (0..rows * n).map(|i| bias[i % n]).collect();
                    if !relu {
                        matmul_with(layout, rows, k, n, &x, k, &packed, None, false, &mut acc, n);
                    }
                    for (i, ((g, a), w)) in got.iter().zip(&acc).zip(&want).enumerate() {
                        let tol = 1e-4 * (1.0 + w.abs()) * (k as f32).sqrt();
                        assert!((g - w).abs() < tol, "{rows}x{k}x{n} relu {relu} {layout:?} at {i}: {g} vs {w}");
                        assert!(relu || (a - w).abs() < tol, "{rows}x{k}x{n} accumulate {layout:?} at {i}: {a} vs {w}");
                    }
                }
            }
        }
    }

    #[test]
    fn strided_rows_leave_the_gaps_untouched() {
        let (rows, k, n, ldx, ldy) = (5, 6, 20, 9, 23);
        let x: Vec<f32> = (0..rows * ldx).map(|i| i as f32 * 0.01).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 7) as f32 - 3.0).collect();
        let mut packed = vec![0.0; k * n];
        pack(&b, k, n, &mut packed);
        let bias = vec![0.5; n];
        let mut y = vec![-7.0; rows * ldy];
        matmul_bias(rows, k, n, &x, ldx, &packed, &bias, false, &mut y, ldy);
        for r in 0..rows {
            for c in 0..ldy {
                let got = y[r * ldy + c];
                if c < n {
                    let want = 0.5 + (0..k).map(|i| x[r * ldx + i] * b[i * n + c]).sum::<f32>();
                    assert!((got - want).abs() < 1e-4, "({r},{c}): {got} vs {want}");
                } else {
                    assert_eq!(got, -7.0, "gap ({r},{c}) overwritten");
                }
            }
        }
    }

    #[test]
    fn row_blocks_cover_the_rows_evenly() {
        for (rows, max_rows) in (1..70).flat_map(|r| [(r, 6), (r, 8)]) {
            let blocks: Vec<_> = row_blocks(rows, max_rows).collect();
            assert_eq!(blocks.iter().map(|b| b.1).sum::<usize>(), rows);
            assert!(blocks.iter().all(|b| b.1 >= 1 && b.1 <= max_rows));
            assert!(blocks.iter().all(|b| b.1 + 1 >= blocks[0].1), "uneven: {blocks:?}");
            assert!(blocks.windows(2).all(|w| w[0].0 + w[0].1 == w[1].0));
        }
    }
}
