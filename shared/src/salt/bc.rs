//! The behaviour-cloning baseline: a plain MLP policy pi(a | o, g) with a Gaussian head, trained on
//! the same data and normalisation, saved as safetensors (`format: salt-bc-v1`).

use super::checkpoint::{read_safetensors, tensor_of_shape, write_safetensors};
use super::data::Normalizer;
use crate::nn::mlp::{GaussianMlp, GaussianMlpCache};
use crate::nn::params::ParamLayout;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BcConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub goal_dim: usize,
    pub hidden: usize,
    pub min_std: f32,
}

#[derive(Clone, Debug)]
pub struct BcModel {
    pub cfg: BcConfig,
    pub layout: ParamLayout,
    pub net: GaussianMlp,
}

impl BcModel {
    pub fn new(cfg: &BcConfig) -> Self {
        let mut layout = ParamLayout::new();
        layout.begin_block("bc");
        let net = GaussianMlp::new(&mut layout, "net", cfg.obs_dim + cfg.goal_dim, &[cfg.hidden, cfg.hidden], cfg.act_dim, cfg.min_std);
        layout.end_block();
        BcModel { cfg: cfg.clone(), layout, net }
    }

    /// Mean actions (clipped to [-1, 1]) for rows of normalised `[obs | goal]`.
    pub fn act(&self, params: &[f32], input: &[f32], rows: usize, cache: &mut GaussianMlpCache, actions: &mut [f32]) {
        self.net.forward(params, input, rows, cache);
        for (a, m) in actions.iter_mut().zip(&cache.head.mean) {
            *a = m.clamp(-1.0, 1.0);
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct BcCheckpoint {
    pub cfg: BcConfig,
    pub norm: Normalizer,
    pub params: Vec<f32>,
}

impl BcCheckpoint {
    pub fn save(&self, path: &Path) -> Result<()> {
        let model = BcModel::new(&self.cfg);
        let mut tensors: Vec<(String, Vec<usize>, &[f32])> =
            model.layout.entries.iter().map(|e| (e.name.clone(), e.shape.clone(), &self.params[e.range()])).collect();
        for (name, v) in self.norm.tensors() {
            tensors.push((name.to_string(), vec![v.len()], v));
        }
        let meta = HashMap::from([("format".to_string(), "salt-bc-v1".to_string()), ("config".to_string(), serde_json::to_string(&self.cfg)?)]);
        write_safetensors(path, &tensors, meta)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let src = path.display().to_string();
        let (meta, tensors) = read_safetensors(path, "behaviour-cloning checkpoint")?;
        if meta.get("format").map(String::as_str) != Some("salt-bc-v1") {
            bail!("{src}: not a behaviour-cloning checkpoint (no 'format: salt-bc-v1' metadata)");
        }
        let cfg: BcConfig =
            serde_json::from_str(meta.get("config").map(String::as_str).unwrap_or("")).with_context(|| format!("{src}: invalid config"))?;
        let model = BcModel::new(&cfg);
        let get = |name: &str, shape: &[usize]| tensor_of_shape(&tensors, name, shape, &src);
        let mut params = vec![0.0; model.layout.len()];
        for e in &model.layout.entries {
            params[e.range()].copy_from_slice(&get(&e.name, &e.shape)?);
        }
        let norm = Normalizer::from_tensors(get, cfg.obs_dim, cfg.goal_dim, Default::default(), &src)?;
        Ok(BcCheckpoint { cfg, norm, params })
    }
}
