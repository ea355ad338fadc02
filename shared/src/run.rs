//! The run file of the online pipeline (`salt up --config run.toml`). `[run]` is common to all
//! processes; each process owns one more section (`[worker]` in sim, `[planner]`, `[learner]`) and
//! reads it with `section`. Unknown keys are errors naming the file.

use crate::ipc::services::check_run_name;
use anyhow::{bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Namespaces the shared-memory services and names the run folder.
    pub name: String,
    /// The offline checkpoint finetuning starts from.
    pub checkpoint: PathBuf,
    /// The offline dataset (80% of every batch).
    pub dataset: PathBuf,
    /// Environment preset or TOML file.
    pub env: String,
    #[serde(default = "two")]
    pub workers: usize,
    #[serde(default = "one")]
    pub envs_per_worker: usize,
    /// Stop after this many online episodes (0: run until Ctrl-C).
    #[serde(default)]
    pub episodes: u64,
    /// Run folder (checkpoints, replay log, logs); default `runs/<name>`.
    #[serde(default)]
    pub dir: Option<PathBuf>,
    #[serde(default)]
    pub seed: u64,
}

fn one() -> usize {
    1
}
fn two() -> usize {
    2
}

impl RunSection {
    pub fn dir(&self) -> PathBuf {
        self.dir.clone().unwrap_or_else(|| PathBuf::from("runs").join(&self.name))
    }
}

fn read_table(path: &Path) -> Result<toml::Table> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read run config {}", path.display()))?;
    text.parse().with_context(|| format!("{}: not valid TOML", path.display()))
}

/// One section of the run file, deserialised (a missing section is its defaults).
pub fn section<T: DeserializeOwned>(path: &Path, name: &str) -> Result<T> {
    let mut table = read_table(path)?;
    let value = table.remove(name).unwrap_or_else(|| toml::Value::Table(toml::Table::new()));
    value.try_into().with_context(|| format!("{}: section [{name}]", path.display()))
}

/// `[run]`, checked: a plain name, and only known top-level sections.
pub fn run_section(path: &Path, known_sections: &[&str]) -> Result<RunSection> {
    let table = read_table(path)?;
    for key in table.keys() {
        if key != "run" && !known_sections.contains(&key.as_str()) {
            bail!("{}: unknown section [{key}] (known: run, {})", path.display(), known_sections.join(", "));
        }
    }
    if !table.contains_key("run") {
        bail!("{}: missing section [run] (name, checkpoint, dataset, env)", path.display());
    }
    let run: RunSection = section(path, "run")?;
    check_run_name(&run.name).with_context(|| path.display().to_string())?;
    Ok(run)
}
