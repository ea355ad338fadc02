//! A neural behaviour policy for the ant, the way D4RL's antmaze data was made: an MLP
//! goal-reaching policy steered along the maze's waypoints. It maps the observation without the
//! torso's x, y (so one policy walks in every maze) and the unit direction to the current waypoint
//! to an action, `a = clip(MLP((o[2..], d) - mean) / std)`. It is trained by DAgger against the
//! scripted gait (`dagger.rs`) and stored as safetensors with `format: salt-behaviour-v1`.

use super::waypoints::WaypointFollower;
use super::Controller;
use crate::env::{EnvModel, MazeEnv, Robot};
use anyhow::{bail, Context, Result};
use salt_shared::nn::mlp::{Mlp, MlpCache};
use salt_shared::nn::params::ParamLayout;
use salt_shared::salt::checkpoint::{parse_safetensors, read_model_file, tensor_of_shape, write_safetensors};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

const FORMAT: &str = "salt-behaviour-v1";
const SHIPPED: &[u8] = include_bytes!("../../../models/ant-behaviour.safetensors");
/// The torso's x, y lead the observation; the policy does not see them.
pub const SKIPPED_OBS: usize = 2;
/// Largest width and depth a file may declare (a corrupt header must not allocate terabytes).
const MAX_HIDDEN: usize = 8192;
const MAX_LAYERS: usize = 16;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// The environment's observation and action sizes (the ant's 29 and 8).
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Widths of the hidden layers.
    pub hidden: Vec<usize>,
    /// Wall clearance of the waypoint line (m), as the scripted gait's `clearance`.
    pub clearance: f64,
}

impl PolicyConfig {
    pub fn input_dim(&self) -> usize {
        self.obs_dim - SKIPPED_OBS + 2
    }

    fn validate(&self, src: &str) -> Result<()> {
        if self.obs_dim <= SKIPPED_OBS || self.act_dim == 0 {
            bail!("{src}: a behaviour policy needs obs_dim > {SKIPPED_OBS} and act_dim > 0, got {} and {}", self.obs_dim, self.act_dim);
        }
        if self.hidden.is_empty() || self.hidden.len() > MAX_LAYERS || self.hidden.iter().any(|&h| h == 0 || h > MAX_HIDDEN) {
            bail!("{src}: hidden layers {:?} must be 1 to {MAX_LAYERS} widths of 1 to {MAX_HIDDEN}", self.hidden);
        }
        if !(self.clearance.is_finite() && self.clearance >= 0.0) {
            bail!("{src}: clearance {} must be a finite distance >= 0", self.clearance);
        }
        Ok(())
    }
}

/// The network, its input normalisation and where it came from.
#[derive(Clone, Debug)]
pub struct NeuralPolicy {
    pub cfg: PolicyConfig,
    pub layout: ParamLayout,
    pub net: Mlp,
    pub params: Vec<f32>,
    pub in_mean: Vec<f32>,
    pub in_std: Vec<f32>,
    /// Free-form provenance written into the file (the training command, iterations, ...).
    pub info: HashMap<String, String>,
    /// SHA-256 of the file it was loaded from (empty for a policy not read from a file).
    pub sha256: String,
}

impl NeuralPolicy {
    /// Fresh weights (seeded) with the given input normalisation.
    pub fn new(cfg: PolicyConfig, in_mean: Vec<f32>, in_std: Vec<f32>, seed: u64) -> Result<Self> {
        cfg.validate("behaviour policy")?;
        let (layout, net) = Self::network(&cfg);
        let params = layout.init(seed);
        Self::assemble(cfg, layout, net, params, in_mean, in_std, HashMap::new(), String::new(), "behaviour policy")
    }

    fn network(cfg: &PolicyConfig) -> (ParamLayout, Mlp) {
        let mut layout = ParamLayout::new();
        layout.begin_block("policy");
        let dims: Vec<usize> = std::iter::once(cfg.input_dim()).chain(cfg.hidden.iter().copied()).chain([cfg.act_dim]).collect();
        let net = Mlp::new(&mut layout, "net", &dims, false);
        layout.end_block();
        (layout, net)
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        cfg: PolicyConfig,
        layout: ParamLayout,
        net: Mlp,
        params: Vec<f32>,
        in_mean: Vec<f32>,
        in_std: Vec<f32>,
        info: HashMap<String, String>,
        sha256: String,
        src: &str,
    ) -> Result<Self> {
        let d = cfg.input_dim();
        if in_mean.len() != d || in_std.len() != d {
            bail!("{src}: input normalisation has {} and {} entries, the policy takes {d} inputs", in_mean.len(), in_std.len());
        }
        if in_std.iter().any(|s| !(s.is_finite() && *s > 0.0)) || in_mean.iter().any(|m| !m.is_finite()) {
            bail!("{src}: input normalisation must be finite with positive standard deviations");
        }
        if params.iter().any(|p| !p.is_finite()) {
            bail!("{src}: the policy's weights contain NaN or infinity");
        }
        Ok(NeuralPolicy { cfg, layout, net, params, in_mean, in_std, info, sha256 })
    }

    /// Write one normalised input row from an observation and the unit direction to the waypoint.
    pub fn write_input(&self, obs: &[f32], dir: [f64; 2], out: &mut [f32]) {
        let raw = obs[SKIPPED_OBS..].iter().copied().chain([dir[0] as f32, dir[1] as f32]);
        for (((o, x), m), s) in out.iter_mut().zip(raw).zip(&self.in_mean).zip(&self.in_std) {
            *o = (x - m) / s;
        }
    }

    /// Raw input row (unnormalised), as DAgger stores it.
    pub fn raw_input(obs: &[f32], dir: [f64; 2]) -> Vec<f32> {
        obs[SKIPPED_OBS..].iter().copied().chain([dir[0] as f32, dir[1] as f32]).collect()
    }

    /// Actions (clipped to [-1, 1]) for `rows` normalised input rows.
    pub fn act_rows(&self, input: &[f32], rows: usize, cache: &mut MlpCache, actions: &mut [f32]) {
        self.net.forward(&self.params, input, rows, cache);
        for (a, y) in actions.iter_mut().zip(cache.output()) {
            *a = y.clamp(-1.0, 1.0);
        }
    }

    /// A short name for logs, `--json` output and dataset metadata.
    pub fn describe(&self) -> String {
        let widths: Vec<String> = self.cfg.hidden.iter().map(|h| h.to_string()).collect();
        let hash = if self.sha256.is_empty() { String::new() } else { format!(", sha256 {}", &self.sha256[..16]) };
        format!("neural MLP {}{hash}", widths.join("x"))
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let mut tensors: Vec<(String, Vec<usize>, &[f32])> =
            self.layout.entries.iter().map(|e| (e.name.clone(), e.shape.clone(), &self.params[e.range()])).collect();
        tensors.push(("norm.input_mean".into(), vec![self.in_mean.len()], &self.in_mean));
        tensors.push(("norm.input_std".into(), vec![self.in_std.len()], &self.in_std));
        let meta = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("config".to_string(), serde_json::to_string(&self.cfg)?),
            ("info".to_string(), serde_json::to_string(&self.info)?),
        ]);
        write_safetensors(path, &tensors, meta)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let (bytes, src) = read_model_file(path, "behaviour policy")?;
        Self::from_bytes(&bytes, &src)
    }

    /// The policy shipped in `models/ant-behaviour.safetensors`, built into the binary so that
    /// dataset generation needs no file next to it.
    pub fn shipped() -> Result<Self> {
        Self::from_bytes(SHIPPED, "models/ant-behaviour.safetensors (built in)")
    }

    /// A policy from the bytes of a safetensors file; `src` names it in errors.
    pub fn from_bytes(bytes: &[u8], src: &str) -> Result<Self> {
        let src = src.to_string();
        let sha256 = salt_shared::sha256_hex(bytes);
        let (meta, tensors) = parse_safetensors(bytes, &src)?;
        if meta.get("format").map(String::as_str) != Some(FORMAT) {
            bail!("{src}: not a behaviour policy (no 'format: {FORMAT}' metadata)");
        }
        let cfg: PolicyConfig =
            serde_json::from_str(meta.get("config").map(String::as_str).unwrap_or("")).with_context(|| format!("{src}: invalid config"))?;
        cfg.validate(&src)?;
        let info: HashMap<String, String> = match meta.get("info") {
            Some(s) => serde_json::from_str(s).with_context(|| format!("{src}: invalid info"))?,
            None => HashMap::new(),
        };
        let (layout, net) = Self::network(&cfg);
        let get = |name: &str, shape: &[usize]| tensor_of_shape(&tensors, name, shape, &src);
        let mut params = vec![0.0; layout.len()];
        for e in &layout.entries {
            params[e.range()].copy_from_slice(&get(&e.name, &e.shape)?);
        }
        let d = cfg.input_dim();
        let (in_mean, in_std) = (get("norm.input_mean", &[d])?, get("norm.input_std", &[d])?);
        Self::assemble(cfg, layout, net, params, in_mean, in_std, info, sha256, &src)
    }

    /// Refuse an environment this policy was not built for.
    pub fn check_env(&self, model: &EnvModel, src: &str) -> Result<()> {
        if model.config.robot != Robot::Ant {
            bail!("{src}: a neural behaviour policy drives the ant, but {} is a {:?} maze", model.config.name, model.config.robot);
        }
        if model.obs_dim() != self.cfg.obs_dim || model.act_dim() != self.cfg.act_dim {
            bail!(
                "{src}: the policy takes {} observations and writes {} actions, {} has {} and {}",
                self.cfg.obs_dim,
                self.cfg.act_dim,
                model.config.name,
                model.obs_dim(),
                model.act_dim()
            );
        }
        Ok(())
    }
}

/// The policy driving one environment along its maze's waypoints.
pub struct NeuralController {
    policy: Arc<NeuralPolicy>,
    follower: WaypointFollower,
    obs: Vec<f32>,
    input: Vec<f32>,
    cache: MlpCache,
}

impl NeuralController {
    pub fn new(policy: Arc<NeuralPolicy>, env: &MazeEnv) -> Self {
        let follower = WaypointFollower::new(env.maze().clone(), policy.cfg.clearance);
        let (obs, input) = (vec![0.0; policy.cfg.obs_dim], vec![0.0; policy.cfg.input_dim()]);
        NeuralController { policy, follower, obs, input, cache: MlpCache::default() }
    }
}

impl Controller for NeuralController {
    fn act(&mut self, env: &MazeEnv, action: &mut [f32]) {
        let dir = self.follower.direction(env.xy(), env.goal());
        env.write_observation(&mut self.obs);
        self.policy.write_input(&self.obs, dir, &mut self.input);
        self.policy.act_rows(&self.input, 1, &mut self.cache, action);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> PolicyConfig {
        PolicyConfig { obs_dim: 29, act_dim: 8, hidden: vec![16, 16], clearance: 1.0 }
    }

    #[test]
    fn save_and_load_round_trip_with_a_hash() {
        let d = cfg().input_dim();
        let p = NeuralPolicy::new(cfg(), vec![0.5; d], vec![2.0; d], 3).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pi.safetensors");
        p.save(&path).unwrap();
        let q = NeuralPolicy::load(&path).unwrap();
        assert_eq!(q.params, p.params);
        assert_eq!((q.in_mean.clone(), q.in_std.clone()), (p.in_mean.clone(), p.in_std.clone()));
        assert_eq!(q.sha256.len(), 64);
        assert!(q.describe().contains("16x16") && q.describe().contains(&q.sha256[..16]), "{}", q.describe());
        let obs = vec![0.3f32; 29];
        let (mut a, mut b) = (vec![0.0; d], vec![0.0; d]);
        p.write_input(&obs, [0.6, 0.8], &mut a);
        q.write_input(&obs, [0.6, 0.8], &mut b);
        let (mut ya, mut yb) = (vec![0.0; 8], vec![0.0; 8]);
        p.act_rows(&a, 1, &mut MlpCache::default(), &mut ya);
        q.act_rows(&b, 1, &mut MlpCache::default(), &mut yb);
        assert_eq!(ya, yb);
        assert!(ya.iter().all(|v| (-1.0..=1.0).contains(v)));
    }

    #[test]
    fn bad_files_are_refused_with_their_name() {
        let dir = tempfile::tempdir().unwrap();
        let garbage = dir.path().join("garbage.safetensors");
        std::fs::write(&garbage, b"not a safetensors file").unwrap();
        let e = NeuralPolicy::load(&garbage).unwrap_err().to_string();
        assert!(e.contains("garbage.safetensors"), "{e}");
        let missing = NeuralPolicy::load(&dir.path().join("none.safetensors")).unwrap_err().to_string();
        assert!(missing.contains("none.safetensors"), "{missing}");
        // A foreign safetensors file (no format tag) and NaN weights.
        let other = dir.path().join("other.safetensors");
        write_safetensors(&other, &[("x".into(), vec![1], &[1.0][..])], HashMap::new()).unwrap();
        assert!(NeuralPolicy::load(&other).unwrap_err().to_string().contains("not a behaviour policy"));
        let d = cfg().input_dim();
        let mut p = NeuralPolicy::new(cfg(), vec![0.0; d], vec![1.0; d], 1).unwrap();
        p.params[5] = f32::NAN;
        let nan = dir.path().join("nan.safetensors");
        p.save(&nan).unwrap();
        assert!(NeuralPolicy::load(&nan).unwrap_err().to_string().contains("NaN"));
        // Absurd widths in the header are refused before anything is allocated.
        let huge = PolicyConfig { hidden: vec![1 << 40], ..cfg() };
        assert!(NeuralPolicy::new(huge, vec![0.0; d], vec![1.0; d], 1).is_err());
    }
}
