//! Multi-layer GRU (PyTorch gate equations and parameter names), causal or bidirectional, over
//! time-major sequences `[T][B][features]`.
//!
//! The input projections of all time steps are one GEMM before the recurrence, and the weight
//! gradients of all steps are one GEMM after the backward recurrence; only the `B x H x 3H`
//! recurrent product runs per step.
//!
//! r = σ(x W_ir + b_ir + h W_hr + b_hr);  z = σ(x W_iz + b_iz + h W_hz + b_hz)
//! n = tanh(x W_in + b_in + r ⊙ (h W_hn + b_hn));  h' = (1 - z) ⊙ n + z ⊙ h

use super::amx::{self, PackedB};
use super::kernels::{add_colsum, gru_step_backward, gru_step_forward, StepBackward, StepForward};
use super::ops::{ensure, sgemm};
use super::packed::{matmul_add, matmul_bias, pack, pack_transposed};
use super::params::ParamLayout;
use std::ops::Range;

#[derive(Clone, Debug)]
pub struct GruLayer {
    pub inp: usize,
    pub hid: usize,
    pub reverse: bool,
    pub w_ih: Range<usize>,
    pub w_hh: Range<usize>,
    pub b_ih: Range<usize>,
    pub b_hh: Range<usize>,
}

/// Per-layer activations; buffers are reused between calls.
#[derive(Clone, Debug, Default)]
pub struct GruLayerCache {
    pub steps: usize,
    pub batch: usize,
    pub r: Vec<f32>,
    pub z: Vec<f32>,
    pub n: Vec<f32>,
    /// `h W_hn + b_hn`, needed by the gradient of the r gate.
    pub hn: Vec<f32>,
    /// Hidden state after each step, `[T][B][hid]`.
    pub out: Vec<f32>,
    pub h0: Vec<f32>,
    xp: Vec<f32>,
    hp: Vec<f32>,
    /// W_hh packed for the per-step products: as W_hh^T (forward) and as W_hh (backward).
    w_hh_fwd: Vec<f32>,
    w_hh_bwd: Vec<f32>,
    /// The same two in bf16 tiles, when training-time products run in bf16 (`amx`).
    w_hh_fwd_bf16: PackedB,
    w_hh_bwd_bf16: PackedB,
    dxp: Vec<f32>,
    dhp: Vec<f32>,
    dh: Vec<f32>,
}

impl GruLayer {
    pub fn new(layout: &mut ParamLayout, prefix: &str, layer: usize, reverse: bool, inp: usize, hid: usize) -> Self {
        let sfx = if reverse { "_reverse" } else { "" };
        let bound = 1.0 / (hid as f32).sqrt();
        let w_ih = layout.add(&format!("{prefix}.weight_ih_l{layer}{sfx}"), &[3 * hid, inp], bound);
        let w_hh = layout.add(&format!("{prefix}.weight_hh_l{layer}{sfx}"), &[3 * hid, hid], bound);
        let b_ih = layout.add(&format!("{prefix}.bias_ih_l{layer}{sfx}"), &[3 * hid], bound);
        let b_hh = layout.add(&format!("{prefix}.bias_hh_l{layer}{sfx}"), &[3 * hid], bound);
        GruLayer { inp, hid, reverse, w_ih, w_hh, b_ih, b_hh }
    }

    pub fn flops(&self, steps: usize, batch: usize) -> f64 {
        2.0 * (steps * batch * 3 * self.hid * (self.inp + self.hid)) as f64
    }

    /// Time index processed at step `s` (reverse layers run from the end).
    fn time(&self, s: usize, steps: usize) -> usize {
        if self.reverse {
            steps - 1 - s
        } else {
            s
        }
    }

    /// Run over `x` (`[T][B][inp]`), from `h0` (`[B][hid]`, zero if `None`).
    pub fn forward(&self, p: &[f32], x: &[f32], steps: usize, batch: usize, h0: Option<&[f32]>, c: &mut GruLayerCache) {
        // The recurrent product runs with few rows (the batch) once per step: W_hh is packed
        // once here.
        let w_hh = &p[self.w_hh.clone()];
        if amx::enabled() {
            let mut packed = std::mem::take(&mut c.w_hh_fwd_bf16);
            packed.pack(self.hid, 3 * self.hid, w_hh, true);
            self.run(p, None, StepWeights::Bf16(&packed), x, steps, batch, h0, c);
            c.w_hh_fwd_bf16 = packed;
        } else {
            let mut packed = std::mem::take(&mut c.w_hh_fwd);
            ensure(&mut packed, 3 * self.hid * self.hid);
            pack_transposed(w_hh, 3 * self.hid, self.hid, &mut packed);
            self.run(p, None, StepWeights::F32(&packed), x, steps, batch, h0, c);
            c.w_hh_fwd = packed;
        }
    }

    /// `forward` on weights packed once per weight version (`params::packed_matrices`), for
    /// inference with few rows such as the per-step state filter: nothing is packed per call.
    #[allow(clippy::too_many_arguments)]
    pub fn infer(&self, p: &[f32], packed: &[f32], x: &[f32], steps: usize, batch: usize, h0: Option<&[f32]>, c: &mut GruLayerCache) {
        self.run(p, Some(&packed[self.w_ih.clone()]), StepWeights::F32(&packed[self.w_hh.clone()]), x, steps, batch, h0, c);
    }

    /// The forward recursion; `w_ih_packed`: W_ih packed for the few-row kernel (else the input
    /// projection is one large GEMM on W_ih), `w_hh`: W_hh^T packed for the per-step product.
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        p: &[f32],
        w_ih_packed: Option<&[f32]>,
        w_hh: StepWeights,
        x: &[f32],
        steps: usize,
        batch: usize,
        h0: Option<&[f32]>,
        c: &mut GruLayerCache,
    ) {
        let (h, rows) = (self.hid, steps * batch);
        c.steps = steps;
        c.batch = batch;
        for buf in [&mut c.r, &mut c.z, &mut c.n, &mut c.hn, &mut c.out] {
            ensure(buf, rows * h);
        }
        ensure(&mut c.h0, batch * h);
        match h0 {
            Some(v) => c.h0.copy_from_slice(v),
            None => c.h0.fill(0.0),
        }
        ensure(&mut c.xp, rows * 3 * h);
        ensure(&mut c.hp, batch * 3 * h);
        let b_ih = &p[self.b_ih.clone()];
        match w_ih_packed {
            Some(w) => matmul_bias(rows, self.inp, 3 * h, x, self.inp, w, b_ih, false, &mut c.xp, 3 * h),
            None => {
                for r in 0..rows {
                    c.xp[r * 3 * h..(r + 1) * 3 * h].copy_from_slice(b_ih);
                }
                sgemm(rows, 3 * h, self.inp, 1.0, x, false, &p[self.w_ih.clone()], true, 1.0, &mut c.xp);
            }
        }
        let b_hh = &p[self.b_hh.clone()];
        for s in 0..steps {
            let t = self.time(s, steps);
            let cur = t * batch * h..(t + 1) * batch * h;
            let prev_t = (s > 0).then(|| self.time(s - 1, steps));
            let (out_t, prev) = step_rows(&mut c.out, &c.h0, cur.clone(), prev_t, batch * h);
            w_hh.matmul(batch, h, 3 * h, prev, Some(b_hh), &mut c.hp);
            gru_step_forward(StepForward {
                hid: h,
                xp: &c.xp[t * batch * 3 * h..(t + 1) * batch * 3 * h],
                hp: &c.hp,
                prev,
                r: &mut c.r[cur.clone()],
                z: &mut c.z[cur.clone()],
                n: &mut c.n[cur.clone()],
                hn: &mut c.hn[cur],
                out: out_t,
            });
        }
    }

    /// Backward from `dout` (`[T][B][hid]`, gradient w.r.t. every output). Accumulates the weight
    /// gradients into `g`, writes (`false`) or adds (`true`) the input gradient into `dx` if
    /// given, and returns the gradient w.r.t. `h0` in `c` (see `dh0`).
    pub fn backward(&self, p: &[f32], g: &mut [f32], x: &[f32], dout: &[f32], c: &mut GruLayerCache, dx: Option<(&mut [f32], bool)>) {
        let (h, steps, batch) = (self.hid, c.steps, c.batch);
        let rows = steps * batch;
        ensure(&mut c.dxp, rows * 3 * h);
        ensure(&mut c.dhp, rows * 3 * h);
        ensure(&mut c.dh, batch * h);
        c.dh.fill(0.0);
        let w_hh = &p[self.w_hh.clone()];
        let bf16 = amx::enabled();
        if bf16 {
            c.w_hh_bwd_bf16.pack(3 * h, h, w_hh, false);
        } else {
            ensure(&mut c.w_hh_bwd, 3 * h * h);
            pack(w_hh, 3 * h, h, &mut c.w_hh_bwd);
        }
        for s in (0..steps).rev() {
            let t = self.time(s, steps);
            let cur = t * batch * h..(t + 1) * batch * h;
            let prev: &[f32] = match s {
                0 => &c.h0,
                _ => {
                    let pt = self.time(s - 1, steps);
                    &c.out[pt * batch * h..(pt + 1) * batch * h]
                }
            };
            let gates = t * batch * 3 * h..(t + 1) * batch * 3 * h;
            gru_step_backward(StepBackward {
                hid: h,
                dout: &dout[cur.clone()],
                prev,
                r: &c.r[cur.clone()],
                z: &c.z[cur.clone()],
                n: &c.n[cur.clone()],
                hn: &c.hn[cur],
                dh: &mut c.dh,
                dxp: &mut c.dxp[gates.clone()],
                dhp: &mut c.dhp[gates.clone()],
            });
            let w = if bf16 { StepWeights::Bf16(&c.w_hh_bwd_bf16) } else { StepWeights::F32(&c.w_hh_bwd) };
            w.matmul(batch, 3 * h, h, &c.dhp[gates], None, &mut c.dh);
        }
        // dW_hh = sum_t dhp_t^T h_{t-1}: the previous states of all steps but the first are rows
        // of `out` shifted by one step, so this is one GEMM (plus the h0 term).
        let (dhp_rows, prev_rows) = if self.reverse { (0..(steps - 1) * batch, batch..rows) } else { (batch..rows, 0..(steps - 1) * batch) };
        if steps > 1 {
            sgemm(
                3 * h,
                h,
                (steps - 1) * batch,
                1.0,
                &c.dhp[dhp_rows.start * 3 * h..dhp_rows.end * 3 * h],
                true,
                &c.out[prev_rows.start * h..prev_rows.end * h],
                false,
                1.0,
                &mut g[self.w_hh.clone()],
            );
        }
        let t0 = self.time(0, steps);
        sgemm(3 * h, h, batch, 1.0, &c.dhp[t0 * batch * 3 * h..(t0 + 1) * batch * 3 * h], true, &c.h0, false, 1.0, &mut g[self.w_hh.clone()]);
        add_colsum(&c.dhp, rows, 3 * h, &mut g[self.b_hh.clone()]);
        sgemm(3 * h, self.inp, rows, 1.0, &c.dxp, true, x, false, 1.0, &mut g[self.w_ih.clone()]);
        add_colsum(&c.dxp, rows, 3 * h, &mut g[self.b_ih.clone()]);
        if let Some((dx, accumulate)) = dx {
            sgemm(rows, self.inp, 3 * h, 1.0, &c.dxp, false, &p[self.w_ih.clone()], false, if accumulate { 1.0 } else { 0.0 }, dx);
        }
    }
}

/// The recurrent weights as packed for the per-step product: f32 panels (`packed`) or bf16 tiles.
#[derive(Clone, Copy)]
enum StepWeights<'a> {
    F32(&'a [f32]),
    Bf16(&'a PackedB),
}

impl StepWeights<'_> {
    /// `y = x B + bias` (`Some`) or `y += x B` for `rows` contiguous rows (`x`: rows x k).
    fn matmul(self, rows: usize, k: usize, n: usize, x: &[f32], bias: Option<&[f32]>, y: &mut [f32]) {
        match (self, bias) {
            (StepWeights::F32(w), Some(b)) => matmul_bias(rows, k, n, x, k, w, b, false, y, n),
            (StepWeights::F32(w), None) => matmul_add(rows, k, n, x, k, w, y, n),
            (StepWeights::Bf16(w), bias) => amx::matmul_rows(rows, x, k, w, bias, y, n),
        }
    }
}

/// The output rows of step `cur` (mutable) and the state they start from: the rows of step
/// `prev_t` of the same buffer, or `h0` on the first step. The two row blocks never overlap.
fn step_rows<'a>(out: &'a mut [f32], h0: &'a [f32], cur: Range<usize>, prev_t: Option<usize>, block: usize) -> (&'a mut [f32], &'a [f32]) {
    match prev_t {
        None => (&mut out[cur], h0),
        Some(pt) => {
            let p = pt * block;
            if p < cur.start {
                let (lo, hi) = out.split_at_mut(cur.start);
                (&mut hi[..block], &lo[p..p + block])
            } else {
                let (lo, hi) = out.split_at_mut(p);
                (&mut lo[cur], &hi[..block])
            }
        }
    }
}

impl GruLayerCache {
    /// Gradient w.r.t. the initial state after `backward`.
    pub fn dh0(&self) -> &[f32] {
        &self.dh
    }
}

/// Stacked GRU; `bidirectional` layers feed `[forward, reverse]` concatenated to the next layer.
#[derive(Clone, Debug)]
pub struct Gru {
    pub layers: Vec<Vec<GruLayer>>,
    pub hid: usize,
    pub inp: usize,
}

#[derive(Clone, Debug, Default)]
pub struct GruCache {
    pub steps: usize,
    pub batch: usize,
    /// `inputs[l]`: input of layer l, `[T][B][in_l]`; the last entry is the stack's output.
    pub inputs: Vec<Vec<f32>>,
    pub layers: Vec<Vec<GruLayerCache>>,
    dy: Vec<f32>,
    dprev: Vec<f32>,
    ddir: Vec<f32>,
}

impl Gru {
    pub fn new(layout: &mut ParamLayout, prefix: &str, inp: usize, hid: usize, num_layers: usize, bidirectional: bool) -> Self {
        let dirs = if bidirectional { 2 } else { 1 };
        let layers = (0..num_layers)
            .map(|l| {
                let i = if l == 0 { inp } else { hid * dirs };
                (0..dirs).map(|d| GruLayer::new(layout, prefix, l, d == 1, i, hid)).collect()
            })
            .collect();
        Gru { layers, hid, inp }
    }

    pub fn dirs(&self) -> usize {
        self.layers[0].len()
    }
    pub fn out_dim(&self) -> usize {
        self.hid * self.dirs()
    }
    pub fn flops(&self, steps: usize, batch: usize) -> f64 {
        self.layers.iter().flatten().map(|l| l.flops(steps, batch)).sum()
    }

    /// Forward over `x` (`[T][B][inp]`); `h0[l][d]` optional initial states. Output in
    /// `cache.output()`, `[T][B][hid * dirs]`.
    pub fn forward(&self, p: &[f32], x: &[f32], steps: usize, batch: usize, h0: Option<&[Vec<f32>]>, c: &mut GruCache) {
        self.run(p, None, x, steps, batch, h0, c)
    }

    /// `forward` on pre-packed weights (`GruLayer::infer`).
    #[allow(clippy::too_many_arguments)]
    pub fn infer(&self, p: &[f32], packed: &[f32], x: &[f32], steps: usize, batch: usize, h0: Option<&[Vec<f32>]>, c: &mut GruCache) {
        self.run(p, Some(packed), x, steps, batch, h0, c)
    }

    #[allow(clippy::too_many_arguments)]
    fn run(&self, p: &[f32], packed: Option<&[f32]>, x: &[f32], steps: usize, batch: usize, h0: Option<&[Vec<f32>]>, c: &mut GruCache) {
        let rows = steps * batch;
        let dirs = self.dirs();
        c.steps = steps;
        c.batch = batch;
        c.inputs.resize_with(self.layers.len() + 1, Vec::new);
        c.layers.resize_with(self.layers.len(), Vec::new);
        ensure(&mut c.inputs[0], rows * self.inp);
        c.inputs[0].copy_from_slice(&x[..rows * self.inp]);
        for (l, layer) in self.layers.iter().enumerate() {
            c.layers[l].resize_with(dirs, Default::default);
            for (d, dir) in layer.iter().enumerate() {
                let init = h0.map(|h| h[l * dirs + d].as_slice());
                match packed {
                    Some(w) => dir.infer(p, w, &c.inputs[l], steps, batch, init, &mut c.layers[l][d]),
                    None => dir.forward(p, &c.inputs[l], steps, batch, init, &mut c.layers[l][d]),
                }
            }
            let next = &mut c.inputs[l + 1];
            ensure(next, rows * self.hid * dirs);
            if dirs == 1 {
                next.copy_from_slice(&c.layers[l][0].out);
            } else {
                let hid = self.hid;
                for r in 0..rows {
                    for d in 0..dirs {
                        next[r * dirs * hid + d * hid..r * dirs * hid + (d + 1) * hid].copy_from_slice(&c.layers[l][d].out[r * hid..(r + 1) * hid]);
                    }
                }
            }
        }
    }

    /// Backward from `dy` (gradient w.r.t. the stack output); input gradient into `dx` if given.
    pub fn backward(&self, p: &[f32], g: &mut [f32], dy: &[f32], c: &mut GruCache, dx: Option<&mut [f32]>) {
        let (rows, dirs, hid) = (c.steps * c.batch, self.dirs(), self.hid);
        let mut cur = std::mem::take(&mut c.dy);
        let mut dprev = std::mem::take(&mut c.dprev);
        let mut ddir = std::mem::take(&mut c.ddir);
        ensure(&mut cur, rows * hid * dirs);
        cur.copy_from_slice(&dy[..rows * hid * dirs]);
        let mut dx = dx;
        for l in (0..self.layers.len()).rev() {
            let inp = self.layers[l][0].inp;
            let want_dx = l > 0 || dx.is_some();
            if want_dx {
                ensure(&mut dprev, rows * inp);
            }
            if dirs == 1 {
                let out = if want_dx { Some((dprev.as_mut_slice(), false)) } else { None };
                self.layers[l][0].backward(p, g, &c.inputs[l], &cur, &mut c.layers[l][0], out);
            } else {
                ensure(&mut ddir, rows * hid);
                for d in 0..dirs {
                    for r in 0..rows {
                        ddir[r * hid..(r + 1) * hid].copy_from_slice(&cur[r * dirs * hid + d * hid..r * dirs * hid + (d + 1) * hid]);
                    }
                    // Both directions read the same input: the first writes its gradient, the
                    // second adds to it inside its GEMM.
                    let out = if want_dx { Some((dprev.as_mut_slice(), d > 0)) } else { None };
                    self.layers[l][d].backward(p, g, &c.inputs[l], &ddir, &mut c.layers[l][d], out);
                }
            }
            if l == 0 {
                if let Some(dx) = dx.take() {
                    dx[..rows * inp].copy_from_slice(&dprev);
                }
            } else {
                std::mem::swap(&mut cur, &mut dprev);
            }
        }
        c.dy = cur;
        c.dprev = dprev;
        c.ddir = ddir;
    }
}

impl GruCache {
    pub fn output(&self) -> &[f32] {
        self.inputs.last().expect("forward ran")
    }
}
