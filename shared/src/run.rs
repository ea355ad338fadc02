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

/// A section a run file may leave out: None where it is absent.
pub fn optional_section<T: DeserializeOwned>(path: &Path, name: &str) -> Result<Option<T>> {
    if !read_table(path)?.contains_key(name) {
        return Ok(None);
    }
    section(path, name).map(Some)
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

/// One finished online episode, as a sim worker records it once the learner has acknowledged
/// the episode's every chunk (`salt_sim::episode_log`): one JSON line per episode in
/// `<run dir>/episodes/worker-<id>.jsonl` (read by `salt plot online`). Success alone says little
/// while it is rare; the final distance moves before it does.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub unix_ms: u64,
    pub worker: u32,
    pub incarnation: u32,
    /// The worker's episode number times its env count plus the env slot (as in chunk headers).
    pub episode: u64,
    pub success: bool,
    pub episode_return: f32,
    pub steps: u32,
    /// Distance from the agent to the goal at the end of the episode.
    pub final_distance: f64,
    pub weights_version: u64,
}

pub fn episodes_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("episodes")
}

/// Every worker's episode records of a run, oldest first (empty if none were written).
pub fn read_episode_records(run_dir: &Path) -> Result<Vec<EpisodeRecord>> {
    let dir = episodes_dir(run_dir);
    let mut all = Vec::new();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(all);
    };
    for entry in entries {
        let path = entry.with_context(|| format!("cannot list {}", dir.display()))?.path();
        if path.extension().and_then(|e| e.to_str()) != Some("jsonl") {
            continue;
        }
        let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        let lines: Vec<&str> = text.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            match serde_json::from_str::<EpisodeRecord>(line) {
                Ok(r) => all.push(r),
                // A worker killed mid-write leaves at most a torn last line.
                Err(_) if i + 1 == lines.len() => {}
                Err(e) => bail!("{}: line {}: not an episode record ({e})", path.display(), i + 1),
            }
        }
    }
    all.sort_by_key(|r| r.unix_ms);
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_records_read_back_oldest_first_and_tolerate_only_a_torn_last_line() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(episodes_dir(dir.path())).unwrap();
        let rec = |t: u64, w: u32| EpisodeRecord {
            unix_ms: t,
            worker: w,
            incarnation: 0,
            episode: t,
            success: t.is_multiple_of(2),
            episode_return: 0.0,
            steps: 10,
            final_distance: t as f64,
            weights_version: 1,
        };
        let lines = |rs: &[EpisodeRecord]| rs.iter().map(|r| serde_json::to_string(r).unwrap() + "\n").collect::<String>();
        std::fs::write(episodes_dir(dir.path()).join("worker-0.jsonl"), lines(&[rec(1, 0), rec(5, 0)]) + "{\"unix_ms\": 7, \"wor").unwrap();
        std::fs::write(episodes_dir(dir.path()).join("worker-1.jsonl"), lines(&[rec(3, 1)])).unwrap();
        let got = read_episode_records(dir.path()).unwrap();
        assert_eq!(got.iter().map(|r| r.unix_ms).collect::<Vec<_>>(), [1, 3, 5]);
        assert!(read_episode_records(&dir.path().join("none")).unwrap().is_empty());
        std::fs::write(episodes_dir(dir.path()).join("worker-2.jsonl"), "garbage\n".to_string() + &lines(&[rec(9, 2)])).unwrap();
        let err = read_episode_records(dir.path()).unwrap_err().to_string();
        assert!(err.contains("worker-2.jsonl") && err.contains("line 1"), "{err}");
    }
}

/// An exclusive claim on a folder, held while the value lives: an advisory lock (`flock`) on a
/// file in it, which the kernel releases when the holder exits, however it exits. Two runs on
/// one run folder, or two learners on one replay, would write the same files; the second is
/// refused instead.
#[derive(Debug)]
pub struct FolderLock {
    _file: std::fs::File,
}

impl FolderLock {
    /// Claim `dir` through the lock file `name` in it for `what` (a run, a replay); refused
    /// with the holder's pid where another process holds it.
    pub fn acquire(dir: &Path, name: &str, what: &str) -> Result<Self> {
        use std::io::{Read, Seek, Write};
        use std::os::unix::io::AsRawFd;
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let path = dir.join(name);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        // SAFETY: flock on a descriptor this function owns; it touches no memory.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                let by = if holder.is_empty() { String::new() } else { format!(" (pid {holder})") };
                bail!(
                    "{}: another process holds this folder for {what}{by}, through {}: stop it, or use another folder",
                    dir.display(),
                    path.display()
                );
            }
            return Err(err).with_context(|| format!("cannot lock {}", path.display()));
        }
        file.set_len(0)
            .and_then(|_| file.rewind())
            .and_then(|_| write!(file, "{}", std::process::id()))
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(FolderLock { _file: file })
    }
}

#[cfg(test)]
mod folder_lock_tests {
    use super::FolderLock;

    /// A held folder is refused with the holder's pid and the lock file's name; once the
    /// holder lets go, it can be claimed again.
    #[test]
    fn a_held_folder_is_refused_and_freed_when_its_holder_goes() {
        let dir = tempfile::tempdir().unwrap();
        let first = FolderLock::acquire(dir.path(), "run.lock", "run 'a'").unwrap();
        let e = FolderLock::acquire(dir.path(), "run.lock", "run 'b'").unwrap_err().to_string();
        assert!(e.contains("run.lock") && e.contains(&format!("pid {}", std::process::id())) && e.contains("run 'b'"), "{e}");
        drop(first);
        FolderLock::acquire(dir.path(), "run.lock", "run 'b'").unwrap();
        let e = FolderLock::acquire(&dir.path().join("f/g"), "x.lock", "x").map(|_| ());
        assert!(e.is_ok(), "a missing folder is made: {e:?}");
    }
}
