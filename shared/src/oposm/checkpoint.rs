//! OPOSM checkpoints in safetensors: every parameter under the authors' PyTorch module names,
//! optionally the Adam moments (`adam.m.<name>`, `adam.v.<name>`) to resume training, and the
//! config and training state as JSON in the header. Written to a temporary file and renamed.

use super::config::OposmConfig;
use super::model::OposmModel;
use crate::nn::adam::Adam;
use crate::salt::checkpoint::{read_safetensors, tensor_of_shape, write_safetensors};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

pub const FORMAT: &str = "salt-oposm-v1";

/// Where training stood.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct OposmTrainState {
    pub step: u64,
    pub adam_steps: Vec<u64>,
    /// The best held-out s_T loss so far and the step that reached it.
    pub best_val_st_loss: Option<f64>,
    pub best_step: Option<u64>,
    /// Seconds spent training so far, over every resumption.
    #[serde(default)]
    pub seconds: f64,
    /// Provenance (dataset path and hash, ...).
    #[serde(default)]
    pub info: HashMap<String, String>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct OposmCheckpoint {
    pub config: OposmConfig,
    pub params: Vec<f32>,
    pub adam: Option<Adam>,
    pub state: OposmTrainState,
}

/// Whether the safetensors file at `path` is an OPOSM checkpoint (by its header's format); a
/// file that cannot be read is an error naming it.
pub fn is_oposm_file(path: &Path) -> Result<bool> {
    use std::io::Read;
    let src = format!("checkpoint {}", path.display());
    let mut f = std::fs::File::open(path).with_context(|| format!("cannot read {src}"))?;
    let mut len = [0u8; 8];
    if f.read_exact(&mut len).is_err() {
        return Ok(false);
    }
    let n = u64::from_le_bytes(len);
    if n > 100_000_000 {
        return Ok(false);
    }
    let mut header = vec![0u8; n as usize];
    if f.read_exact(&mut header).is_err() {
        return Ok(false);
    }
    let v: serde_json::Value = match serde_json::from_slice(&header) {
        Ok(v) => v,
        Err(_) => return Ok(false),
    };
    Ok(v.get("__metadata__").and_then(|m| m.get("format")).and_then(|f| f.as_str()) == Some(FORMAT))
}

impl OposmCheckpoint {
    pub fn save(&self, path: &Path) -> Result<()> {
        let model = OposmModel::new(&self.config.model);
        if self.params.len() != model.num_params() {
            bail!("OPOSM checkpoint {}: {} parameters for a model of {}", path.display(), self.params.len(), model.num_params());
        }
        let mut tensors: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
        for e in &model.layout.entries {
            tensors.push((e.name.clone(), e.shape.clone(), &self.params[e.range()]));
            if let Some(adam) = &self.adam {
                tensors.push((format!("adam.m.{}", e.name), e.shape.clone(), &adam.m[e.range()]));
                tensors.push((format!("adam.v.{}", e.name), e.shape.clone(), &adam.v[e.range()]));
            }
        }
        let mut state = self.state.clone();
        state.adam_steps = self.adam.as_ref().map(|a| a.steps.clone()).unwrap_or_default();
        let meta = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("config".to_string(), serde_json::to_string(&self.config)?),
            ("state".to_string(), serde_json::to_string(&state)?),
        ]);
        write_safetensors(path, &tensors, meta)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let (meta, tensors) = read_safetensors(path, "OPOSM checkpoint")?;
        let src = format!("OPOSM checkpoint {}", path.display());
        match meta.get("format").map(String::as_str) {
            Some(FORMAT) => {}
            Some(other) => bail!("{src}: format '{other}', expected '{FORMAT}' (a SALT checkpoint goes to `--method salt`, not `oposm`)"),
            None => bail!("{src}: no 'format' in its metadata: not written by `salt train --config oposm`"),
        }
        let config: OposmConfig = serde_json::from_str(meta.get("config").with_context(|| format!("{src}: no 'config' in its metadata"))?)
            .with_context(|| format!("{src}: its config"))?;
        config.validate().with_context(|| format!("{src}: its config"))?;
        if config.model.obs_dim == 0 || config.model.act_dim == 0 {
            bail!("{src}: its config has no data dimensions");
        }
        let state: OposmTrainState = serde_json::from_str(meta.get("state").with_context(|| format!("{src}: no 'state' in its metadata"))?)
            .with_context(|| format!("{src}: its state"))?;
        let model = OposmModel::new(&config.model);
        let mut params = vec![0.0; model.num_params()];
        let has_adam = tensors.keys().any(|k| k.starts_with("adam."));
        let mut adam = has_adam.then(|| Adam::new(model.num_params(), 2));
        for e in &model.layout.entries {
            let v = tensor_of_shape(&tensors, &e.name, &e.shape, &src)?;
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                bail!("{src}: tensor '{}' has a non-finite value at {i}", e.name);
            }
            params[e.range()].copy_from_slice(&v);
            if let Some(a) = adam.as_mut() {
                a.m[e.range()].copy_from_slice(&tensor_of_shape(&tensors, &format!("adam.m.{}", e.name), &e.shape, &src)?);
                a.v[e.range()].copy_from_slice(&tensor_of_shape(&tensors, &format!("adam.v.{}", e.name), &e.shape, &src)?);
            }
        }
        if let Some(a) = adam.as_mut() {
            if state.adam_steps.len() != 2 {
                bail!("{src}: Adam moments without the two step counts");
            }
            a.steps = state.adam_steps.clone();
        }
        Ok(OposmCheckpoint { config, params, adam, state })
    }

    /// The same weights without the Adam moments (what ships).
    pub fn weights_only(&self) -> Self {
        OposmCheckpoint { adam: None, ..self.clone() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> OposmCheckpoint {
        let mut config = OposmConfig::preset("oposm-tiny").unwrap();
        config.bind_data_dims(4, 2, "test").unwrap();
        let model = OposmModel::new(&config.model);
        let mut adam = Adam::new(model.num_params(), 2);
        adam.m[3] = 0.25;
        adam.steps = vec![7, 7];
        let state = OposmTrainState { step: 7, best_val_st_loss: Some(1.5), best_step: Some(5), ..Default::default() };
        OposmCheckpoint { params: model.layout.init(1), config, adam: Some(adam), state }
    }

    /// Weights, moments and state come back as written; a damaged file, a non-finite weight
    /// and a SALT checkpoint are refused with the file's name.
    #[test]
    fn round_trip_and_refusals_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("op.safetensors");
        let ck = tiny();
        ck.save(&path).unwrap();
        let back = OposmCheckpoint::load(&path).unwrap();
        assert_eq!(back.params, ck.params);
        assert_eq!(back.adam.as_ref().unwrap().m[3], 0.25);
        assert_eq!(back.state.step, 7);
        assert!(is_oposm_file(&path).unwrap());
        let light = dir.path().join("w.safetensors");
        ck.weights_only().save(&light).unwrap();
        assert!(OposmCheckpoint::load(&light).unwrap().adam.is_none());

        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.safetensors");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = format!("{:#}", OposmCheckpoint::load(&cut).unwrap_err());
        assert!(e.contains("cut.safetensors"), "{e}");

        let mut bad = ck.weights_only();
        bad.params[0] = f32::NAN;
        let nan = dir.path().join("nan.safetensors");
        bad.save(&nan).unwrap();
        let e = format!("{:#}", OposmCheckpoint::load(&nan).unwrap_err());
        assert!(e.contains("nan.safetensors") && e.contains("non-finite"), "{e}");

        let other = dir.path().join("salt.safetensors");
        write_safetensors(&other, &[("x".into(), vec![1], &[1.0][..])], HashMap::from([("format".to_string(), "salt-checkpoint-v1".to_string())]))
            .unwrap();
        assert!(!is_oposm_file(&other).unwrap());
        let e = format!("{:#}", OposmCheckpoint::load(&other).unwrap_err());
        assert!(e.contains("salt.safetensors") && e.contains("salt-checkpoint-v1"), "{e}");
        assert!(is_oposm_file(&dir.path().join("missing.safetensors")).unwrap_err().to_string().contains("missing.safetensors"));
    }
}
