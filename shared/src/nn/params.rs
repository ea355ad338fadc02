//! All parameters of a model live in one contiguous f32 buffer (as in llm.c); gradients and Adam
//! moments use buffers of the same layout. Networks are contiguous blocks, so a parameter group
//! (the encoders for the E-step, the generative part for the M-step) is a single range, and
//! publishing weights or writing a checkpoint is one copy of the bytes.

use std::ops::Range;

#[derive(Clone, Debug, PartialEq)]
pub struct ParamEntry {
    /// PyTorch-style name, e.g. `state_encoder.gru.weight_ih_l0`.
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
    /// Initialisation: uniform in (-bound, bound) (PyTorch's default for Linear and GRU).
    pub init_bound: f32,
}

impl ParamEntry {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn range(&self) -> Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// Builds the layout. Parameters are added inside named blocks; each layer keeps the range of its
/// tensors relative to its block, and the block's absolute range is returned by `end_block`.
#[derive(Clone, Debug, Default)]
pub struct ParamLayout {
    pub entries: Vec<ParamEntry>,
    len: usize,
    block: Option<(String, usize)>,
}

impl ParamLayout {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn begin_block(&mut self, prefix: &str) {
        assert!(self.block.is_none(), "blocks do not nest");
        self.block = Some((prefix.to_string(), self.len));
    }

    pub fn end_block(&mut self) -> Range<usize> {
        let (_, base) = self.block.take().expect("end_block without begin_block");
        base..self.len
    }

    /// Add a tensor named `<block>.<name>`; returns its range relative to the current block.
    pub fn add(&mut self, name: &str, shape: &[usize], init_bound: f32) -> Range<usize> {
        let (prefix, base) = self.block.as_ref().expect("parameters are added inside a block");
        let entry = ParamEntry { name: format!("{prefix}.{name}"), shape: shape.to_vec(), offset: self.len, init_bound };
        let rel = self.len - base..self.len - base + entry.len();
        self.len += entry.len();
        self.entries.push(entry);
        rel
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn find(&self, name: &str) -> Option<&ParamEntry> {
        self.entries.iter().find(|e| e.name == name)
    }

    /// Fresh parameters, PyTorch-style uniform initialisation, seeded.
    pub fn init(&self, seed: u64) -> Vec<f32> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut p = vec![0.0f32; self.len];
        for e in &self.entries {
            for x in &mut p[e.range()] {
                *x = if e.init_bound > 0.0 { rng.random_range(-e.init_bound..e.init_bound) } else { 0.0 };
            }
        }
        p
    }
}

/// A copy of `params` in which every matrix (2-D tensor, `out x in`) is packed for the few-row
/// kernel (`packed::pack_transposed`), for inference (`Linear::infer`). Vectors are
/// copied as is, so the copy has the layout of `params`.
pub fn packed_matrices(layout: &ParamLayout, params: &[f32]) -> Vec<f32> {
    let mut out = params.to_vec();
    for e in &layout.entries {
        if let [rows, cols] = e.shape[..] {
            super::packed::pack_transposed(&params[e.range()], rows, cols, &mut out[e.range()]);
        }
    }
    out
}
