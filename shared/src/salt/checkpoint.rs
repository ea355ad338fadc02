//! Checkpoints in safetensors: every parameter under its PyTorch-style name, the Adam moments
//! (`adam.m.<name>`, `adam.v.<name>`), the normalisation vectors (`norm.*`), and the config and
//! training state as JSON in the header's metadata. Written to a temporary file and renamed, so
//! a crash never leaves a half-written checkpoint under the final name.

use super::config::SaltConfig;
use super::data::{Normalizer, ScoreMetric};
use super::model::SaltModel;
use crate::nn::adam::Adam;
use anyhow::{anyhow, bail, Context, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// Where training stood when the checkpoint was written.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub epoch: usize,
    pub step: u64,
    pub adam_steps: Vec<u64>,
    /// Free-form provenance (dataset path, environment name, ...).
    #[serde(default)]
    pub info: HashMap<String, String>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    pub config: SaltConfig,
    pub norm: Normalizer,
    pub params: Vec<f32>,
    /// Adam moments, absent in weights-only checkpoints.
    pub adam: Option<Adam>,
    pub state: TrainState,
}

fn bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub fn floats(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// Write f32 tensors and string metadata as safetensors, via a temporary file and a rename.
pub fn write_safetensors(path: &Path, tensors: &[(String, Vec<usize>, &[f32])], meta: HashMap<String, String>) -> Result<()> {
    let owned: Vec<(String, Vec<usize>, Vec<u8>)> = tensors.iter().map(|(n, s, v)| (n.clone(), s.clone(), bytes(v))).collect();
    let views: Vec<(String, TensorView)> =
        owned.iter().map(|(name, shape, b)| Ok((name.clone(), TensorView::new(Dtype::F32, shape.clone(), b)?))).collect::<Result<_>>()?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let tmp = path.with_extension("safetensors.partial");
    safetensors::serialize_to_file(views, Some(meta), &tmp).map_err(|e| anyhow!("cannot write {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// Metadata and F32 tensors (shape, raw little-endian bytes) of a safetensors file, with errors
/// that name the file, as `what` it was read (a checkpoint, a visited-states file, ...), for a
/// missing, foreign, truncated or non-f32 file.
#[allow(clippy::type_complexity)]
pub fn read_safetensors(path: &Path, what: &str) -> Result<(HashMap<String, String>, HashMap<String, (Vec<usize>, Vec<u8>)>)> {
    let (buf, src) = read_model_file(path, what)?;
    parse_safetensors(&buf, &src)
}

/// The bytes of the file at `path`, read as `what`, and the name its errors go by ("checkpoint
/// runs/x.safetensors"): for a reader that needs the bytes themselves (to hash them) before
/// `parse_safetensors`. A missing or unreadable file is an error with that name.
pub fn read_model_file(path: &Path, what: &str) -> Result<(Vec<u8>, String)> {
    let src = format!("{what} {}", path.display());
    if !path.exists() {
        bail!("{src} does not exist");
    }
    let buf = std::fs::read(path).with_context(|| format!("cannot read {src}"))?;
    Ok((buf, src))
}

/// `read_safetensors` on bytes already in memory (weights built into the binary); `src` names
/// them in errors.
#[allow(clippy::type_complexity)]
pub fn parse_safetensors(buf: &[u8], src: &str) -> Result<(HashMap<String, String>, HashMap<String, (Vec<usize>, Vec<u8>)>)> {
    let (_, meta) = SafeTensors::read_metadata(buf).map_err(|e| anyhow!("{src}: not a safetensors file ({e})"))?;
    let st = SafeTensors::deserialize(buf).map_err(|e| anyhow!("{src}: corrupt or truncated safetensors data ({e})"))?;
    let mut tensors = HashMap::new();
    for (name, t) in st.tensors() {
        if t.dtype() != Dtype::F32 {
            bail!("{src}: tensor '{name}' is {:?}, expected F32", t.dtype());
        }
        tensors.insert(name, (t.shape().to_vec(), t.data().to_vec()));
    }
    Ok((meta.metadata().clone().unwrap_or_default(), tensors))
}

/// The f32 values of tensor `name`, which must have `shape`; errors name `src`.
#[allow(clippy::type_complexity)]
pub fn tensor_of_shape(tensors: &HashMap<String, (Vec<usize>, Vec<u8>)>, name: &str, shape: &[usize], src: &str) -> Result<Vec<f32>> {
    match tensors.get(name) {
        Some((s, b)) if s == shape => Ok(floats(b)),
        Some((s, _)) => bail!("{src}: tensor '{name}' has shape {s:?}, expected {shape:?}"),
        None => bail!("{src}: missing tensor '{name}'"),
    }
}

impl Checkpoint {
    pub fn save(&self, path: &Path) -> Result<()> {
        let model = SaltModel::new(&self.config.model);
        if self.params.len() != model.num_params() {
            bail!("checkpoint {}: {} parameters for a model of {}", path.display(), self.params.len(), model.num_params());
        }
        let adam_m: Vec<String> = model.layout.entries.iter().map(|e| format!("adam.m.{}", e.name)).collect();
        let adam_v: Vec<String> = model.layout.entries.iter().map(|e| format!("adam.v.{}", e.name)).collect();
        let mut tensors: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
        for (i, e) in model.layout.entries.iter().enumerate() {
            tensors.push((e.name.clone(), e.shape.clone(), &self.params[e.range()]));
            if let Some(adam) = &self.adam {
                tensors.push((adam_m[i].clone(), e.shape.clone(), &adam.m[e.range()]));
                tensors.push((adam_v[i].clone(), e.shape.clone(), &adam.v[e.range()]));
            }
        }
        for (name, v) in self.norm.tensors() {
            tensors.push((name.to_string(), vec![v.len()], v));
        }
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), "salt-checkpoint-v1".to_string());
        meta.insert("config".to_string(), serde_json::to_string(&self.config)?);
        meta.insert("score_metric".to_string(), serde_json::to_string(&self.norm.score_metric)?);
        let mut state = self.state.clone();
        state.adam_steps = self.adam.as_ref().map(|a| a.steps.clone()).unwrap_or_default();
        meta.insert("state".to_string(), serde_json::to_string(&state)?);
        write_safetensors(path, &tensors, meta)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let src = path.display();
        let (info, tensors) = read_safetensors(path, "checkpoint")?;
        if info.get("format").map(String::as_str) != Some("salt-checkpoint-v1") {
            bail!("checkpoint {src}: a safetensors file, but not a SALT checkpoint (no 'format: salt-checkpoint-v1' metadata)");
        }
        let config: SaltConfig = serde_json::from_str(info.get("config").ok_or_else(|| anyhow!("checkpoint {src}: no config in metadata"))?)
            .with_context(|| format!("checkpoint {src}: invalid config in metadata"))?;
        config.validate().with_context(|| format!("checkpoint {src}"))?;
        let state: TrainState = serde_json::from_str(info.get("state").map(String::as_str).unwrap_or("{}"))
            .with_context(|| format!("checkpoint {src}: invalid training state"))?;
        let model = SaltModel::new(&config.model);
        // The file must hold every tensor the config implies, at its shape, before the buffers
        // for them are allocated: a header that declares huge sizes fails here.
        for e in &model.layout.entries {
            match tensors.get(&e.name) {
                Some((s, _)) if *s == e.shape => {}
                Some((s, _)) => bail!("checkpoint {src}: tensor '{}' has shape {s:?}, the config implies {:?}", e.name, e.shape),
                None => bail!("checkpoint {src}: missing tensor '{}'", e.name),
            }
        }
        let get = |name: &str, shape: &[usize]| -> Result<Vec<f32>> {
            match tensors.get(name) {
                Some((s, b)) if s == shape => Ok(floats(b)),
                Some((s, _)) => bail!("checkpoint {src}: tensor '{name}' has shape {s:?}, the config implies {shape:?}"),
                None => bail!("checkpoint {src}: missing tensor '{name}'"),
            }
        };
        let mut params = vec![0.0; model.num_params()];
        let has_adam = tensors.contains_key(&format!("adam.m.{}", model.layout.entries[0].name));
        let mut adam = has_adam.then(|| Adam::new(model.num_params(), 2));
        for e in &model.layout.entries {
            params[e.range()].copy_from_slice(&get(&e.name, &e.shape)?);
            if let Some(a) = adam.as_mut() {
                a.m[e.range()].copy_from_slice(&get(&format!("adam.m.{}", e.name), &e.shape)?);
                a.v[e.range()].copy_from_slice(&get(&format!("adam.v.{}", e.name), &e.shape)?);
            }
        }
        if let Some(a) = adam.as_mut() {
            if state.adam_steps.len() == a.steps.len() {
                a.steps = state.adam_steps.clone();
            }
        }
        if let Some(i) = params.iter().position(|x| !x.is_finite()) {
            bail!("checkpoint {src}: parameter {i} is not finite");
        }
        let (o, g) = (config.model.obs_dim, config.model.goal_dim.min(config.model.obs_dim));
        // Checkpoints from before the maze metric have none: theirs was the straight distance.
        let metric = match info.get("score_metric") {
            Some(text) => serde_json::from_str(text).with_context(|| format!("checkpoint {src}: invalid score_metric"))?,
            None => ScoreMetric::Euclidean,
        };
        let norm = Normalizer::from_tensors(get, o, g, metric, &src.to_string())?;
        if let Some(a) = &adam {
            if let Some(i) = a.m.iter().position(|x| !x.is_finite()) {
                bail!("checkpoint {src}: adam.m[{i}] is {} (NaN or infinite)", a.m[i]);
            }
            if let Some(i) = a.v.iter().position(|x| !(x.is_finite() && *x >= 0.0)) {
                bail!("checkpoint {src}: adam.v[{i}] is {}, a second moment must be finite and >= 0", a.v[i]);
            }
        }
        Ok(Checkpoint { config, norm, params, adam, state })
    }

    /// The networks of this checkpoint's model, by the first part of their tensor names
    /// (`state_encoder`, `skill_prior`, `policy`, ...), in layout order.
    pub fn networks(&self) -> Vec<String> {
        networks_of(&SaltModel::new(&self.config.model))
    }

    /// Replace the named networks' parameters (and Adam moments, where both have them) with the
    /// donor's: for ablations that ask which network a change of weights matters in. Both must
    /// share the model config and the normalisation, or the donor's networks would read inputs
    /// scaled differently. Returns how many parameters were replaced.
    pub fn splice_from(&mut self, donor: &Checkpoint, nets: &[String]) -> Result<usize> {
        if donor.config.model != self.config.model {
            bail!("the two checkpoints have different model configs");
        }
        if donor.norm != self.norm {
            bail!("the two checkpoints normalise observations differently (trained on different data?)");
        }
        let model = SaltModel::new(&self.config.model);
        let known = networks_of(&model);
        if let Some(n) = nets.iter().find(|n| !known.contains(n)) {
            bail!("no network '{n}' in this model (it has: {})", known.join(", "));
        }
        let mut replaced = 0;
        for e in model.layout.entries.iter().filter(|e| nets.iter().any(|n| n == network_of(&e.name))) {
            self.params[e.range()].copy_from_slice(&donor.params[e.range()]);
            if let (Some(a), Some(d)) = (self.adam.as_mut(), donor.adam.as_ref()) {
                a.m[e.range()].copy_from_slice(&d.m[e.range()]);
                a.v[e.range()].copy_from_slice(&d.v[e.range()]);
            }
            replaced += e.len();
        }
        self.state.info.insert("spliced".to_string(), nets.join(","));
        Ok(replaced)
    }
}

/// The network a tensor belongs to: the first part of its name (`policy.mlp.0.weight` -> `policy`).
fn network_of(tensor: &str) -> &str {
    tensor.split('.').next().unwrap_or_default()
}

/// The networks of `model`, in layout order (each network's tensors are contiguous).
fn networks_of(model: &SaltModel) -> Vec<String> {
    let mut nets: Vec<String> = Vec::new();
    for e in &model.layout.entries {
        let net = network_of(&e.name);
        if nets.last().map(String::as_str) != Some(net) {
            nets.push(net.to_string());
        }
    }
    nets
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::salt::config::SkillEStep;

    fn checkpoint(seed: u64) -> Checkpoint {
        let mut config = SaltConfig::preset("tiny").unwrap();
        config.model.obs_dim = 4;
        config.model.act_dim = 2;
        let model = SaltModel::new(&config.model);
        let norm = Normalizer::identity(4, 2);
        Checkpoint { config, norm, params: model.layout.init(seed), adam: None, state: TrainState::default() }
    }

    #[test]
    fn non_finite_normalisation_moments_and_huge_sizes_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ck.safetensors");
        let mut ck = checkpoint(2);
        ck.save(&path).unwrap();
        assert!(Checkpoint::load(&path).is_ok());
        for (what, edit) in [
            ("norm.obs_mean[1]", Box::new(|c: &mut Checkpoint| c.norm.obs_mean[1] = f32::NAN) as Box<dyn Fn(&mut Checkpoint)>),
            ("norm.obs_std[0]", Box::new(|c: &mut Checkpoint| c.norm.obs_std[0] = 0.0)),
            ("norm.score_scale[0]", Box::new(|c: &mut Checkpoint| c.norm.score_scale = f32::INFINITY)),
            (
                "adam.m[3]",
                Box::new(|c: &mut Checkpoint| {
                    let mut a = Adam::new(c.params.len(), 2);
                    a.m[3] = f32::NAN;
                    c.adam = Some(a);
                }),
            ),
        ] {
            let mut bad = checkpoint(2);
            edit(&mut bad);
            bad.save(&path).unwrap();
            let e = format!("{:#}", Checkpoint::load(&path).unwrap_err());
            assert!(e.contains("ck.safetensors") && e.contains(what), "{what}: {e}");
        }
        // A header declaring absurd sizes is refused before any allocation.
        ck.config.model.hidden = 1 << 40;
        let (_, tensors) = read_safetensors(
            &{
                checkpoint(2).save(&path).unwrap();
                path.clone()
            },
            "checkpoint",
        )
        .unwrap();
        let owned: Vec<(String, Vec<usize>, Vec<f32>)> = tensors.into_iter().map(|(n, (s, b))| (n, s, floats(&b))).collect();
        let views: Vec<(String, Vec<usize>, &[f32])> = owned.iter().map(|(n, s, v)| (n.clone(), s.clone(), &v[..])).collect();
        // The tiny model's tensors under a header that declares another config.
        let load_with = |config: &SaltConfig| {
            let meta = HashMap::from([
                ("format".to_string(), "salt-checkpoint-v1".to_string()),
                ("config".to_string(), serde_json::to_string(config).unwrap()),
                ("state".to_string(), serde_json::to_string(&TrainState::default()).unwrap()),
            ]);
            write_safetensors(&path, &views, meta).unwrap();
            format!("{:#}", Checkpoint::load(&path).unwrap_err())
        };
        let e = load_with(&ck.config);
        assert!(e.contains("'hidden'"), "{e}");
        ck.config.model.hidden = 512;
        let e = load_with(&ck.config);
        assert!(e.contains("the config implies"), "{e}");
    }

    #[test]
    fn checkpoints_from_before_skill_e_step_keep_the_whole_elbo_e_step() {
        let mut config = checkpoint(1).config;
        assert_eq!(config.model.skill_e_step, SkillEStep::Elbo);
        config.model.skill_e_step = SkillEStep::Policy;
        let json = serde_json::to_string(&config).unwrap();
        assert_eq!(serde_json::from_str::<SaltConfig>(&json).unwrap().model.skill_e_step, SkillEStep::Policy);
        // A config stored before the field existed reads as the whole-ELBO E-step it was trained with.
        let mut old: serde_json::Value = serde_json::from_str(&json).unwrap();
        old["model"].as_object_mut().unwrap().remove("skill_e_step");
        assert_eq!(serde_json::from_str::<SaltConfig>(&old.to_string()).unwrap().model.skill_e_step, SkillEStep::Elbo);
    }

    #[test]
    fn splicing_replaces_exactly_the_named_networks() {
        let (mut base, donor) = (checkpoint(1), checkpoint(2));
        let original = base.clone();
        let nets = base.networks();
        assert!(nets.contains(&"policy".to_string()) && nets.contains(&"skill_prior".to_string()), "{nets:?}");
        let model = SaltModel::new(&base.config.model);
        let n = base.splice_from(&donor, &["policy".to_string()]).unwrap();
        assert_eq!(n, model.policy.block.len());
        assert_eq!(base.params[model.policy.block.clone()], donor.params[model.policy.block.clone()]);
        assert_eq!(base.params[..model.policy.block.start], original.params[..model.policy.block.start]);
        assert_eq!(base.params[model.policy.block.end..], original.params[model.policy.block.end..]);

        let err = base.splice_from(&donor, &["planner".to_string()]).unwrap_err().to_string();
        assert!(err.contains("no network 'planner'") && err.contains("skill_prior"), "{err}");
        let mut other = checkpoint(2);
        other.norm.obs_std[0] = 2.0;
        assert!(base.splice_from(&other, &["policy".to_string()]).unwrap_err().to_string().contains("normalise"));
    }
}
