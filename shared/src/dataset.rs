//! Offline datasets in D4RL's HDF5 layout (flat arrays over all transitions), and a reader for
//! Minari's layout (a group per episode). Everything lands in one in-memory [`Dataset`].
//!
//! D4RL keys: `observations (N,o)`, `actions (N,a)`, `rewards (N,)`, `terminals (N,)`,
//! `timeouts (N,)`, `infos/goal (N,2)`, `infos/qpos (N,nq)`, `infos/qvel (N,nv)`.

use anyhow::{anyhow, bail, Context, Result};
use hdf5::types::{TypeDescriptor, VarLenUnicode};
use ndarray::{ArrayView1, ArrayView2};
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

/// Chunk size (KiB) of written arrays; each chunk carries a Fletcher-32 checksum.
const CHUNK_KB: usize = 256;

/// All transitions of a dataset, row-major, in D4RL's flat layout.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Dataset {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminals: Vec<bool>,
    pub timeouts: Vec<bool>,
    /// `(N, 2)` goal of each transition (empty if the file had none).
    pub goals: Vec<f32>,
    pub nq: usize,
    pub qpos: Vec<f32>,
    pub nv: usize,
    pub qvel: Vec<f32>,
    /// Free-form provenance (environment name, generator, seed), stored as HDF5 attributes.
    pub metadata: BTreeMap<String, String>,
}

/// Which on-disk layout a file used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    D4rl,
    Minari,
}

impl Dataset {
    pub fn new(obs_dim: usize, act_dim: usize, nq: usize, nv: usize) -> Self {
        Dataset { obs_dim, act_dim, nq, nv, ..Default::default() }
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
    pub fn has_goals(&self) -> bool {
        !self.goals.is_empty()
    }

    pub fn observation(&self, i: usize) -> &[f32] {
        &self.observations[i * self.obs_dim..(i + 1) * self.obs_dim]
    }
    pub fn action(&self, i: usize) -> &[f32] {
        &self.actions[i * self.act_dim..(i + 1) * self.act_dim]
    }
    pub fn goal(&self, i: usize) -> Option<[f32; 2]> {
        self.has_goals().then(|| [self.goals[2 * i], self.goals[2 * i + 1]])
    }

    pub fn metadata(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    /// Append another dataset's transitions (episodes stay separated by their flags).
    pub fn extend(&mut self, other: &Dataset) {
        self.observations.extend_from_slice(&other.observations);
        self.actions.extend_from_slice(&other.actions);
        self.rewards.extend_from_slice(&other.rewards);
        self.terminals.extend_from_slice(&other.terminals);
        self.timeouts.extend_from_slice(&other.timeouts);
        self.goals.extend_from_slice(&other.goals);
        self.qpos.extend_from_slice(&other.qpos);
        self.qvel.extend_from_slice(&other.qvel);
    }

    /// Episodes as index ranges, cut after every `terminals | timeouts` (and at the end).
    pub fn episodes(&self) -> Vec<Range<usize>> {
        let mut out = Vec::new();
        let mut start = 0;
        for i in 0..self.len() {
            if self.terminals[i] || self.timeouts[i] {
                out.push(start..i + 1);
                start = i + 1;
            }
        }
        if start < self.len() {
            out.push(start..self.len());
        }
        out
    }

    /// Check that every array agrees with N and the declared widths, and that values are finite.
    pub fn validate(&self, source: &str) -> Result<()> {
        let n = self.len();
        let check = |name: &str, len: usize, width: usize| -> Result<()> {
            if len != n * width {
                bail!("{source}: '{name}' has {len} values, expected {n} x {width}");
            }
            Ok(())
        };
        check("observations", self.observations.len(), self.obs_dim)?;
        check("actions", self.actions.len(), self.act_dim)?;
        check("terminals", self.terminals.len(), 1)?;
        check("timeouts", self.timeouts.len(), 1)?;
        if self.has_goals() {
            check("infos/goal", self.goals.len(), 2)?;
        }
        if !self.qpos.is_empty() {
            check("infos/qpos", self.qpos.len(), self.nq)?;
        }
        if !self.qvel.is_empty() {
            check("infos/qvel", self.qvel.len(), self.nv)?;
        }
        for (name, data) in
            [("observations", &self.observations), ("actions", &self.actions), ("rewards", &self.rewards), ("infos/goal", &self.goals)]
        {
            if let Some(i) = data.iter().position(|x| !x.is_finite()) {
                bail!("{source}: '{name}' holds a non-finite value at flat index {i}");
            }
        }
        Ok(())
    }

    /// Write in D4RL's layout (checksummed: see `CHUNK_KB`). The file is written beside the target and renamed into place, so an
    /// interrupted write never leaves a truncated dataset under the final name.
    pub fn write_d4rl(&self, path: &Path) -> Result<()> {
        self.validate(&path.display().to_string())?;
        let tmp = path.with_extension("hdf5.partial");
        {
            let file = hdf5::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
            let n = self.len();
            // Every array is chunked with HDF5's Fletcher-32 checksum filter, so a flipped byte in
            // the data is an error on read rather than a silently wrong value.
            let put2 = |g: &hdf5::Group, name: &str, data: &[f32], w: usize| -> Result<()> {
                let view = ArrayView2::from_shape((n, w), data)?;
                g.new_dataset_builder().with_data(&view).chunk_min_kb(CHUNK_KB).fletcher32().create(name)?;
                Ok(())
            };
            put2(&file, "observations", &self.observations, self.obs_dim)?;
            put2(&file, "actions", &self.actions, self.act_dim)?;
            file.new_dataset_builder().with_data(&ArrayView1::from(&self.rewards)).chunk_min_kb(CHUNK_KB).fletcher32().create("rewards")?;
            file.new_dataset_builder().with_data(&ArrayView1::from(&self.terminals)).chunk_min_kb(CHUNK_KB).fletcher32().create("terminals")?;
            file.new_dataset_builder().with_data(&ArrayView1::from(&self.timeouts)).chunk_min_kb(CHUNK_KB).fletcher32().create("timeouts")?;
            let infos = file.create_group("infos")?;
            if self.has_goals() {
                put2(&infos, "goal", &self.goals, 2)?;
            }
            if !self.qpos.is_empty() {
                put2(&infos, "qpos", &self.qpos, self.nq)?;
            }
            if !self.qvel.is_empty() {
                put2(&infos, "qvel", &self.qvel, self.nv)?;
            }
            for (k, v) in &self.metadata {
                let value: VarLenUnicode = v.parse().map_err(|e| anyhow!("metadata {k}: {e:?}"))?;
                file.new_attr::<VarLenUnicode>().create(k.as_str())?.write_scalar(&value)?;
            }
            file.flush()?;
        }
        std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))?;
        Ok(())
    }

    /// Read a D4RL-layout file or a Minari `main_data.hdf5` (detected from the keys).
    pub fn read(path: &Path) -> Result<(Self, Layout)> {
        let src = path.display().to_string();
        if !path.exists() {
            bail!("dataset {src} does not exist");
        }
        let file = hdf5::File::open(path).map_err(|e| anyhow!("dataset {src}: not a readable HDF5 file ({e})"))?;
        let (ds, layout) = if file.link_exists("observations") {
            (read_d4rl(&file, &src)?, Layout::D4rl)
        } else if file.member_names()?.iter().any(|m| m.starts_with("episode_")) {
            (read_minari(&file, &src)?, Layout::Minari)
        } else {
            bail!("dataset {src}: neither D4RL ('observations' at the root) nor Minari ('episode_*' groups) layout");
        };
        ds.validate(&src)?;
        Ok((ds, layout))
    }
}

/// Read a float array of any float/int width as f32, returning (values, shape).
fn read_f32(g: &hdf5::Group, name: &str, src: &str) -> Result<(Vec<f32>, Vec<usize>)> {
    let d = g.dataset(name).map_err(|_| anyhow!("dataset {src}: missing '{name}'"))?;
    let shape = d.shape();
    let v = match d.dtype()?.to_descriptor()? {
        TypeDescriptor::Float(_) | TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
            d.read_raw::<f32>().with_context(|| format!("dataset {src}: cannot read '{name}' as float"))?
        }
        TypeDescriptor::Boolean => d.read_raw::<bool>()?.into_iter().map(|b| b as u8 as f32).collect(),
        other => bail!("dataset {src}: '{name}' has unsupported type {other:?}"),
    };
    Ok((v, shape))
}

/// Read a flag array stored as bool (h5py), integers or floats.
fn read_flags(g: &hdf5::Group, name: &str, src: &str) -> Result<Vec<bool>> {
    let d = g.dataset(name).map_err(|_| anyhow!("dataset {src}: missing '{name}'"))?;
    Ok(match d.dtype()?.to_descriptor()? {
        TypeDescriptor::Boolean => d.read_raw::<bool>()?,
        TypeDescriptor::Enum(_) | TypeDescriptor::Unsigned(_) | TypeDescriptor::Integer(_) => {
            d.read_raw::<i64>()?.into_iter().map(|x| x != 0).collect()
        }
        TypeDescriptor::Float(_) => d.read_raw::<f64>()?.into_iter().map(|x| x != 0.0).collect(),
        other => bail!("dataset {src}: '{name}' has unsupported type {other:?}"),
    })
}

fn width(shape: &[usize], name: &str, src: &str) -> Result<usize> {
    match shape {
        [_] => Ok(1),
        [_, w] => Ok(*w),
        _ => bail!("dataset {src}: '{name}' has shape {shape:?}, expected 1 or 2 dimensions"),
    }
}

fn read_d4rl(file: &hdf5::File, src: &str) -> Result<Dataset> {
    let (observations, os) = read_f32(file, "observations", src)?;
    let (actions, as_) = read_f32(file, "actions", src)?;
    let (rewards, _) = read_f32(file, "rewards", src)?;
    let terminals = read_flags(file, "terminals", src)?;
    let timeouts = if file.link_exists("timeouts") { read_flags(file, "timeouts", src)? } else { vec![false; rewards.len()] };
    let mut ds = Dataset {
        obs_dim: width(&os, "observations", src)?,
        act_dim: width(&as_, "actions", src)?,
        observations,
        actions,
        rewards,
        terminals,
        timeouts,
        ..Default::default()
    };
    if file.link_exists("infos") {
        let infos = file.group("infos")?;
        if infos.link_exists("goal") {
            let (g, s) = read_f32(&infos, "goal", src)?;
            if width(&s, "infos/goal", src)? != 2 {
                bail!("dataset {src}: 'infos/goal' must be (N, 2), found {s:?}");
            }
            ds.goals = g;
        }
        for (name, dst, w) in [("qpos", &mut ds.qpos, &mut ds.nq), ("qvel", &mut ds.qvel, &mut ds.nv)] {
            if infos.link_exists(name) {
                let (v, s) = read_f32(&infos, name, src)?;
                *w = width(&s, name, src)?;
                *dst = v;
            }
        }
    }
    for name in file.attr_names()? {
        if let Ok(v) = file.attr(&name).and_then(|a| a.read_scalar::<VarLenUnicode>()) {
            ds.metadata.insert(name, v.to_string());
        }
    }
    Ok(ds)
}

/// Minari: `episode_<i>` groups; observations have T+1 rows (the last is dropped, D4RL stores none),
/// goal environments keep a dict of `observation`, `achieved_goal`, `desired_goal`.
fn read_minari(file: &hdf5::File, src: &str) -> Result<Dataset> {
    let mut names: Vec<(usize, String)> =
        file.member_names()?.into_iter().filter_map(|n| n.strip_prefix("episode_").and_then(|i| i.parse().ok()).map(|i| (i, n))).collect();
    names.sort();
    let mut ds = Dataset::default();
    for (_, name) in names {
        let ep = file.group(&name)?;
        let esrc = format!("{src}:{name}");
        let (actions, as_) = read_f32(&ep, "actions", &esrc)?;
        let t = as_[0];
        let act_dim = width(&as_, "actions", &esrc)?;
        let (obs, obs_dim, goals) = if ep.dataset("observations").is_ok() {
            let (o, s) = read_f32(&ep, "observations", &esrc)?;
            (o, width(&s, "observations", &esrc)?, Vec::new())
        } else {
            let og = ep.group("observations").map_err(|_| anyhow!("{esrc}: missing 'observations'"))?;
            let (o, s) = read_f32(&og, "observation", &esrc)?;
            let w = width(&s, "observation", &esrc)?;
            let goals = if og.link_exists("desired_goal") { read_f32(&og, "desired_goal", &esrc)?.0 } else { vec![] };
            if og.link_exists("achieved_goal") {
                let (ag, _) = read_f32(&og, "achieved_goal", &esrc)?;
                // Gymnasium's AntMaze drops x,y from `observation` and reports them as
                // `achieved_goal`; put them back in front to recover D4RL's qpos+qvel layout.
                let rows = s[0];
                let leading_xy = (0..rows).all(|r| w >= 2 && o[r * w] == ag[2 * r] && o[r * w + 1] == ag[2 * r + 1]);
                if leading_xy {
                    (o, w, goals)
                } else {
                    let mut merged = Vec::with_capacity(rows * (w + 2));
                    for r in 0..rows {
                        merged.extend_from_slice(&ag[2 * r..2 * r + 2]);
                        merged.extend_from_slice(&o[r * w..(r + 1) * w]);
                    }
                    (merged, w + 2, goals)
                }
            } else {
                (o, w, goals)
            }
        };
        if obs.len() / obs_dim < t {
            bail!("{esrc}: {} observations for {t} actions", obs.len() / obs_dim);
        }
        if ds.obs_dim == 0 {
            (ds.obs_dim, ds.act_dim) = (obs_dim, act_dim);
        } else if (ds.obs_dim, ds.act_dim) != (obs_dim, act_dim) {
            bail!("{esrc}: observation/action widths ({obs_dim}, {act_dim}) differ from earlier episodes ({}, {})", ds.obs_dim, ds.act_dim);
        }
        ds.observations.extend_from_slice(&obs[..t * obs_dim]);
        ds.actions.extend_from_slice(&actions);
        let (rewards, _) = read_f32(&ep, "rewards", &esrc)?;
        ds.rewards.extend_from_slice(&rewards[..t]);
        let term = read_flags(&ep, "terminations", &esrc)?;
        let mut trunc = read_flags(&ep, "truncations", &esrc)?;
        // Every episode ends with a cut, so episodes never merge in the flat layout.
        if t > 0 && !term[t - 1] {
            trunc[t - 1] = true;
        }
        ds.terminals.extend_from_slice(&term[..t]);
        ds.timeouts.extend_from_slice(&trunc[..t]);
        if !goals.is_empty() {
            ds.goals.extend_from_slice(&goals[..2 * t]);
        }
    }
    if ds.goals.len() != 2 * ds.rewards.len() {
        ds.goals.clear();
    }
    Ok(ds)
}

/// Summary statistics of one dataset, for `salt dataset info`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DatasetInfo {
    pub transitions: usize,
    pub episodes: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub episode_len_min: usize,
    pub episode_len_mean: f64,
    pub episode_len_max: usize,
    pub reward_sum: f64,
    pub terminals: usize,
    pub timeouts: usize,
    pub has_goals: bool,
    pub nq: usize,
    pub nv: usize,
    pub obs_mean: Vec<f32>,
    pub obs_std: Vec<f32>,
    pub act_mean: Vec<f32>,
    pub act_std: Vec<f32>,
    pub act_min: f32,
    pub act_max: f32,
    pub metadata: BTreeMap<String, String>,
}

/// Column means and standard deviations of a row-major `(n, w)` array.
pub fn column_stats(data: &[f32], w: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (data.len() / w.max(1)).max(1) as f64;
    let mut mean = vec![0.0f64; w];
    let mut sq = vec![0.0f64; w];
    for row in data.chunks_exact(w) {
        for (j, &x) in row.iter().enumerate() {
            mean[j] += x as f64;
            sq[j] += (x as f64) * (x as f64);
        }
    }
    let m: Vec<f32> = mean.iter().map(|s| (s / n) as f32).collect();
    let s: Vec<f32> = mean.iter().zip(&sq).map(|(s, q)| ((q / n - (s / n).powi(2)).max(0.0)).sqrt() as f32).collect();
    (m, s)
}

impl Dataset {
    pub fn info(&self) -> DatasetInfo {
        let eps = self.episodes();
        let lens: Vec<usize> = eps.iter().map(|r| r.len()).collect();
        let (obs_mean, obs_std) = column_stats(&self.observations, self.obs_dim);
        let (act_mean, act_std) = column_stats(&self.actions, self.act_dim);
        DatasetInfo {
            transitions: self.len(),
            episodes: eps.len(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            episode_len_min: lens.iter().copied().min().unwrap_or(0),
            episode_len_mean: lens.iter().sum::<usize>() as f64 / lens.len().max(1) as f64,
            episode_len_max: lens.iter().copied().max().unwrap_or(0),
            reward_sum: self.rewards.iter().map(|&r| r as f64).sum(),
            terminals: self.terminals.iter().filter(|&&b| b).count(),
            timeouts: self.timeouts.iter().filter(|&&b| b).count(),
            has_goals: self.has_goals(),
            nq: if self.qpos.is_empty() { 0 } else { self.nq },
            nv: if self.qvel.is_empty() { 0 } else { self.nv },
            obs_mean,
            obs_std,
            act_mean,
            act_std,
            act_min: self.actions.iter().copied().fold(f32::INFINITY, f32::min),
            act_max: self.actions.iter().copied().fold(f32::NEG_INFINITY, f32::max),
            metadata: self.metadata.clone(),
        }
    }
}
