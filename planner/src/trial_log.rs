//! An evaluation's trial log, `trials.jsonl` (one `TrialRecord` a line, written as each trial
//! ends), and the settings those trials depend on, `eval.json`, so a stopped evaluation can go on
//! where it stopped: same seeds, same batches, the finished trials kept.

use crate::cem::CemConfig;
use crate::eval::{Method, TrialRecord};
use anyhow::{bail, Context, Result};
use salt_shared::nn::amx::MatmulPrecision;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Everything a trial's outcome depends on except the trial count (which a resumed run may
/// raise, to run 300 trials in parts).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalSettings {
    pub env: String,
    pub success_radius: f64,
    pub seed: u64,
    pub batch_envs: usize,
    pub goal: Option<[f64; 2]>,
    pub methods: Vec<Method>,
    pub cem: CemConfig,
    /// `Method::Oposm`'s planner settings (absent for the other methods).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oposm: Option<crate::oposm::OposmPlanConfig>,
    /// The episode length where it was not the environment's own (absent: the environment's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_episode_steps: Option<usize>,
    /// Look-aheads per decision of `Method::Choice`, or windows scored per decision of
    /// `Method::Library` (absent where neither is evaluated).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidates: Option<usize>,
    /// SHA-256 of `Method::Library`'s dataset, and the windows read from it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub library_sha256: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub library_windows: Option<usize>,
    /// What `Method::Library` matches its windows by.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub library_match: Option<salt_shared::salt::ProposalInput>,
    /// The products the evaluation started with (absent in runs from before bf16 planning:
    /// f32). A resumed run may use others: each trial records its own (`TrialRecord::matmul`),
    /// and trials recorded without it ran in these.
    #[serde(default)]
    pub matmul: MatmulPrecision,
    /// Steps after which the abstract-state filter's history is cut (absent: the whole episode).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filter_window: Option<usize>,
    /// Prior standard deviations by which `Method::Oracle`'s skills were moved (absent: none);
    /// with `skill_basis`, the data's standard deviations along each of its axes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skill_noise: Option<f32>,
    /// Whether `Method::Proposal`'s skills were measured against the oracle's (absent: not).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compare_oracle: Option<bool>,
    /// The skill basis `Method::Salt` searched in (absent: the whole whitened space), or the
    /// one `Method::Oracle`'s skills were cut or moved by.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skill_basis: Option<BasisSettings>,
    /// SHA-256 of the SALT and behaviour-cloning checkpoints evaluated.
    pub checkpoint_sha256: Option<String>,
    pub bc_checkpoint_sha256: Option<String>,
}

/// Where `salt eval --skill-basis` took its directions from: the dataset (by hash), the
/// training windows read from it, and the directions kept; and, for the oracle, which part of
/// its skills it kept.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BasisSettings {
    pub dataset_sha256: String,
    pub windows: usize,
    pub dims: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_part: Option<crate::skill_basis::BasisPart>,
}

pub struct TrialLog {
    path: PathBuf,
    file: File,
}

impl TrialLog {
    /// Open `dir/trials.jsonl` for a run with `settings`. Fresh (`resume` false): the folder
    /// must hold no earlier trials, which are never overwritten. Resumed: the settings must be
    /// those of `dir/eval.json`, but for the products (a machine without a bf16 engine goes on
    /// in f32 from one with it, and the other way), and the finished trials are returned. A
    /// torn last line (a crash mid-write) is cut off; damage elsewhere is an error naming the line.
    pub fn open(dir: &Path, settings: &EvalSettings, resume: bool) -> Result<(TrialLog, Vec<TrialRecord>)> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let path = dir.join("trials.jsonl");
        let settings_path = dir.join("eval.json");
        let mut done = Vec::new();
        // A folder with nothing in it yet starts the evaluation, so one command both starts
        // and resumes it.
        let nothing_yet = !settings_path.exists() && !path.exists();
        if resume && !nothing_yet {
            let stored = read_settings(dir).context("--resume")?;
            check_same(&EvalSettings { matmul: settings.matmul, ..stored.clone() }, settings, &settings_path)?;
            if stored.matmul != settings.matmul {
                eprintln!(
                    "{}: started with {} products, goes on in {}; each trial records its own, and the summary counts each",
                    settings_path.display(),
                    stored.matmul,
                    settings.matmul
                );
            }
            if path.exists() {
                // The stored settings: a trial without its products ran in the start's.
                done = read_records(&path, &stored)?;
            }
        } else if !resume && path.exists() && std::fs::metadata(&path).map(|m| m.len() > 0).unwrap_or(false) {
            bail!("{} holds the trials of an earlier evaluation: pass --resume to continue it, or choose another --out", path.display());
        } else {
            let json = serde_json::to_string_pretty(settings)?;
            std::fs::write(&settings_path, json).with_context(|| format!("cannot write {}", settings_path.display()))?;
        }
        let file = OpenOptions::new().create(true).append(true).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        Ok((TrialLog { path, file }, done))
    }

    /// Append one finished trial (its path is not kept), flushed to the file at once.
    pub fn append(&mut self, r: &TrialRecord) -> Result<()> {
        let mut r = r.clone();
        r.path.clear();
        let line = serde_json::to_string(&r)? + "\n";
        self.file.write_all(line.as_bytes()).with_context(|| format!("cannot write {}", self.path.display()))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Trials already recorded for `method`.
pub fn finished(records: &[TrialRecord], method: Method) -> BTreeSet<usize> {
    records.iter().filter(|r| r.method == method).map(|r| r.trial).collect()
}

fn check_same(stored: &EvalSettings, now: &EvalSettings, src: &Path) -> Result<()> {
    if stored == now {
        return Ok(());
    }
    let (a, b) = (serde_json::to_value(stored)?, serde_json::to_value(now)?);
    // Every key either side has: a setting left out of one of them (an optional one unset) differs too.
    let differ: Vec<String> = match (a.as_object(), b.as_object()) {
        (Some(a), Some(b)) => {
            let keys: BTreeSet<&String> = a.keys().chain(b.keys()).collect();
            keys.into_iter()
                .filter(|k| a.get(*k) != b.get(*k))
                .map(|k| format!("{k}: {} then, {} now", a.get(k).cloned().unwrap_or_default(), b.get(k).cloned().unwrap_or_default()))
                .collect()
        }
        _ => vec![],
    };
    bail!("--resume: {} was made with other settings ({}); rerun with those, or choose another --out", src.display(), differ.join("; "))
}

/// An evaluation folder's settings and finished trials, read without changing anything: an
/// evaluation still running may be appending, so a torn last line is skipped, not cut off.
pub fn read_folder(dir: &Path) -> Result<(EvalSettings, Vec<TrialRecord>)> {
    let settings = read_settings(dir)?;
    let path = dir.join("trials.jsonl");
    let records = if path.exists() {
        let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
        parse_records(&bytes, &path, &settings)?.0
    } else {
        Vec::new()
    };
    Ok((settings, records))
}

/// A folder's `eval.json`.
fn read_settings(dir: &Path) -> Result<EvalSettings> {
    let path = dir.join("eval.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {} (is {} a folder made by salt eval?)", path.display(), dir.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not valid evaluation settings", path.display()))
}

fn read_records(path: &Path, settings: &EvalSettings) -> Result<Vec<TrialRecord>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let (records, good_len) = parse_records(&bytes, path, settings)?;
    if good_len < bytes.len() {
        eprintln!("{}: dropping a torn last line ({} bytes); its trial runs again", path.display(), bytes.len() - good_len);
        let f = OpenOptions::new().write(true).open(path).with_context(|| format!("cannot open {}", path.display()))?;
        f.set_len(good_len as u64).with_context(|| format!("cannot truncate {}", path.display()))?;
    }
    Ok(records)
}

/// The complete records of a trial log, checked against its settings, and the length of the
/// log they fill (short of the whole when the last line is torn). A SALT-model trial recorded
/// without its products ran in those the evaluation started with.
fn parse_records(bytes: &[u8], path: &Path, settings: &EvalSettings) -> Result<(Vec<TrialRecord>, usize)> {
    let mut records: Vec<TrialRecord> = Vec::new();
    let mut seen = BTreeSet::new();
    let mut good_len = 0usize;
    let mut offset = 0usize;
    let lines: Vec<&[u8]> = bytes.split_inclusive(|&b| b == b'\n').collect();
    for (i, line) in lines.iter().enumerate() {
        let complete = line.ends_with(b"\n");
        let parsed = std::str::from_utf8(line).ok().and_then(|s| serde_json::from_str::<TrialRecord>(s.trim_end()).ok());
        match parsed {
            Some(mut r) if complete => {
                if r.method != Method::Bc {
                    r.matmul.get_or_insert(settings.matmul);
                }
                if !settings.methods.contains(&r.method) {
                    bail!("{} line {}: a trial of method {:?}, which this evaluation does not run", path.display(), i + 1, r.method);
                }
                if r.seed != settings.seed + r.trial as u64 {
                    bail!("{} line {}: trial {} has seed {}, expected {}", path.display(), i + 1, r.trial, r.seed, settings.seed + r.trial as u64);
                }
                if !seen.insert((r.method as u8, r.trial)) {
                    bail!("{} line {}: trial {} of {:?} is recorded twice", path.display(), i + 1, r.trial, r.method);
                }
                records.push(r);
                offset += line.len();
                good_len = offset;
            }
            // Only the last line can be torn by a crash (or still being written).
            _ if i + 1 == lines.len() => {}
            _ => bail!("{} line {}: not a trial record; the log is damaged", path.display(), i + 1),
        }
    }
    Ok((records, good_len))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> EvalSettings {
        EvalSettings {
            env: "pointmaze-umaze".into(),
            success_radius: 0.5,
            seed: 10,
            batch_envs: 2,
            goal: None,
            methods: vec![Method::Salt, Method::Lowlevel],
            cem: CemConfig::default(),
            oposm: None,
            max_episode_steps: None,
            candidates: None,
            library_sha256: None,
            library_windows: None,
            library_match: None,
            matmul: MatmulPrecision::F32,
            filter_window: None,
            skill_noise: None,
            compare_oracle: None,
            skill_basis: None,
            checkpoint_sha256: Some("ab".into()),
            bc_checkpoint_sha256: None,
        }
    }

    fn rec(trial: usize, method: Method) -> TrialRecord {
        TrialRecord {
            trial,
            seed: 10 + trial as u64,
            method,
            success: trial.is_multiple_of(2),
            steps: 5,
            final_distance: 1.5,
            goal: [1.0, 2.0],
            decisions: 1,
            plan_check: None,
            decision_log: vec![],
            path: vec![[0.0, 0.0]],
            matmul: Some(MatmulPrecision::F32),
        }
    }

    #[test]
    fn a_log_resumes_with_its_trials_and_refuses_to_be_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let (mut log, done) = TrialLog::open(dir.path(), &settings(), false).unwrap();
        assert!(done.is_empty());
        for t in 0..3 {
            log.append(&rec(t, Method::Salt)).unwrap();
        }
        log.append(&rec(0, Method::Lowlevel)).unwrap();
        drop(log);
        let e = TrialLog::open(dir.path(), &settings(), false).err().unwrap().to_string();
        assert!(e.contains("--resume") && e.contains("trials.jsonl"), "{e}");
        let (_, done) = TrialLog::open(dir.path(), &settings(), true).unwrap();
        let mut expect = rec(1, Method::Salt);
        expect.path.clear();
        assert_eq!(done.len(), 4);
        assert_eq!(done[1], expect);
        assert_eq!(finished(&done, Method::Salt), BTreeSet::from([0, 1, 2]));
        assert_eq!(finished(&done, Method::Lowlevel), BTreeSet::from([0]));
        // Other settings are refused, naming what differs.
        let other = EvalSettings { seed: 11, ..settings() };
        let e = TrialLog::open(dir.path(), &other, true).err().unwrap().to_string();
        assert!(e.contains("seed: 10 then, 11 now"), "{e}");
        // A folder from before bf16 planning (no `matmul` in its eval.json, nor in its trials)
        // resumes as f32, and its SALT-model trials read as f32 ones.
        let json = dir.path().join("eval.json");
        let mut stored: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        stored.as_object_mut().unwrap().remove("matmul").unwrap();
        std::fs::write(&json, stored.to_string()).unwrap();
        let trials = dir.path().join("trials.jsonl");
        let untagged = std::fs::read_to_string(&trials).unwrap().replace(",\"matmul\":\"f32\"", "");
        assert!(!untagged.contains("matmul"), "{untagged}");
        std::fs::write(&trials, untagged).unwrap();
        let (_, done) = TrialLog::open(dir.path(), &settings(), true).unwrap();
        assert_eq!(done.len(), 4);
        assert!(done.iter().all(|r| r.matmul == Some(MatmulPrecision::F32)));
        // It goes on in bf16 (a machine with a bf16 engine): the settings keep the start's
        // products, and each trial its own.
        let bf16 = EvalSettings { matmul: MatmulPrecision::Bf16, ..settings() };
        let (mut log, done) = TrialLog::open(dir.path(), &bf16, true).unwrap();
        assert!(done.len() == 4 && done.iter().all(|r| r.matmul == Some(MatmulPrecision::F32)), "{done:?}");
        log.append(&TrialRecord { matmul: Some(MatmulPrecision::Bf16), ..rec(3, Method::Salt) }).unwrap();
        drop(log);
        let (stored, done) = read_folder(dir.path()).unwrap();
        assert_eq!(stored.matmul, MatmulPrecision::F32);
        let by: Vec<_> = done.iter().map(|r| r.matmul.unwrap()).collect();
        assert_eq!(by, [MatmulPrecision::F32, MatmulPrecision::F32, MatmulPrecision::F32, MatmulPrecision::F32, MatmulPrecision::Bf16]);
        // Behaviour cloning runs no SALT model: its trials carry no products.
        let bc = EvalSettings { methods: vec![Method::Bc], ..settings() };
        let bc_dir = dir.path().join("bc");
        let (mut log, _) = TrialLog::open(&bc_dir, &bc, false).unwrap();
        log.append(&TrialRecord { matmul: None, ..rec(0, Method::Bc) }).unwrap();
        drop(log);
        assert_eq!(TrialLog::open(&bc_dir, &bc, true).unwrap().1[0].matmul, None);
        // Such a folder's filter read whole episodes: a run with the training window's cut
        // does not resume it.
        let windowed = EvalSettings { filter_window: Some(40), ..settings() };
        let e = TrialLog::open(dir.path(), &windowed, true).err().unwrap().to_string();
        assert!(e.contains("filter_window: null then, 40 now"), "{e}");
    }

    /// `--resume` on a folder that holds nothing yet starts the evaluation there (one command
    /// starts and resumes), and then resumes it; trials without their settings are refused.
    #[test]
    fn resuming_a_folder_with_nothing_yet_starts_it() {
        let dir = tempfile::tempdir().unwrap();
        let fresh = dir.path().join("new");
        let (mut log, done) = TrialLog::open(&fresh, &settings(), true).unwrap();
        assert!(done.is_empty() && fresh.join("eval.json").exists());
        log.append(&rec(0, Method::Salt)).unwrap();
        drop(log);
        assert_eq!(TrialLog::open(&fresh, &settings(), true).unwrap().1.len(), 1);
        let e = TrialLog::open(&fresh, &EvalSettings { seed: 11, ..settings() }, true).err().unwrap().to_string();
        assert!(e.contains("seed"), "{e}");
        std::fs::remove_file(fresh.join("eval.json")).unwrap();
        let e = format!("{:#}", TrialLog::open(&fresh, &settings(), true).err().unwrap());
        assert!(e.contains("eval.json") && e.contains("--resume"), "{e}");
    }

    #[test]
    fn a_torn_last_line_is_dropped_and_damage_elsewhere_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let (mut log, _) = TrialLog::open(dir.path(), &settings(), false).unwrap();
        log.append(&rec(0, Method::Salt)).unwrap();
        log.append(&rec(1, Method::Salt)).unwrap();
        drop(log);
        let path = dir.path().join("trials.jsonl");
        let mut text = std::fs::read_to_string(&path).unwrap();
        let intact = text.len();
        text.push_str("{\"trial\": 2, \"se");
        std::fs::write(&path, &text).unwrap();
        // Reading a folder (an evaluation may still be writing it) skips the torn line and
        // changes nothing.
        let (stored, read) = read_folder(dir.path()).unwrap();
        assert_eq!((stored, read.len()), (settings(), 2));
        assert_eq!(std::fs::read_to_string(&path).unwrap(), text, "read_folder leaves the log as it is");
        let (mut log, done) = TrialLog::open(dir.path(), &settings(), true).unwrap();
        assert_eq!(done.len(), 2);
        assert_eq!(std::fs::metadata(&path).unwrap().len() as usize, intact, "the torn line is cut off");
        log.append(&rec(2, Method::Salt)).unwrap();
        drop(log);
        assert_eq!(TrialLog::open(dir.path(), &settings(), true).unwrap().1.len(), 3);
        // A damaged line in the middle is not silently dropped with what follows it.
        let text = std::fs::read_to_string(&path).unwrap().replacen("\"trial\":1", "\"trial\":x", 1);
        std::fs::write(&path, text).unwrap();
        let e = TrialLog::open(dir.path(), &settings(), true).err().unwrap().to_string();
        assert!(e.contains("line 2"), "{e}");
        let e = read_folder(dir.path()).err().unwrap().to_string();
        assert!(e.contains("line 2"), "{e}");
        let e = read_folder(&dir.path().join("nothing")).err().unwrap().to_string();
        assert!(e.contains("eval.json") && e.contains("salt eval"), "{e}");
    }
}
