//! The purpose-built neural engine: layers with their backward passes side by side, parameters in
//! one flat buffer, activations in reusable caches, big GEMMs for the GRU time loops.

pub mod adam;
pub mod amx;
pub mod dist;
pub mod gru;
pub mod kernels;
pub mod linear;
pub mod mlp;
pub mod ops;
pub mod packed;
pub mod params;
pub mod tower;

pub mod testdata;

#[cfg(test)]
pub(crate) mod gradcheck;
