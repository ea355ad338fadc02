//! The run's progress log, `online_progress.jsonl` in the run folder: one JSON row about once a
//! second from the learner's latest statistics (what `salt plot online` draws), written by the
//! supervisor as it reads them, not by the terminal display.

use anyhow::{Context, Result};
use salt_shared::ipc::ReplayStats;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub struct ProgressLog {
    path: PathBuf,
    file: std::fs::File,
    started: Instant,
    last: Option<Instant>,
}

impl ProgressLog {
    pub const FILE: &'static str = "online_progress.jsonl";

    /// Appends to the run folder's log (a resumed run goes on in the same file).
    pub fn open(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join(Self::FILE);
        let file = std::fs::OpenOptions::new().create(true).append(true).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        Ok(ProgressLog { path, file, started: Instant::now(), last: None })
    }

    /// One row, unless one was written less than a second ago.
    pub fn record(&mut self, s: &ReplayStats, restarts: u64) -> Result<()> {
        if self.last.is_some_and(|t| t.elapsed() < Duration::from_secs(1)) {
            return Ok(());
        }
        self.write(s, restarts)
    }

    /// The run's last state, however soon after the previous row: a run stopped within its
    /// first second still leaves one.
    pub fn finish(&mut self, s: &ReplayStats, restarts: u64) -> Result<()> {
        self.write(s, restarts)
    }

    fn write(&mut self, s: &ReplayStats, restarts: u64) -> Result<()> {
        self.last = Some(Instant::now());
        let row = serde_json::json!({"seconds": self.started.elapsed().as_secs_f64(), "episodes": s.episodes, "env_steps": s.env_steps,
            "em_steps": s.em_steps, "recent_success_rate": s.recent_success_rate, "recent_episodes": s.recent_episodes,
            "recent_mean_final_distance": s.recent_final_distance(), "loss": s.last_loss, "replay_size": s.size,
            "weights_version": s.weights_version, "restarts": restarts});
        writeln!(self.file, "{row}").with_context(|| format!("cannot append to {}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_appended_at_most_once_a_second_and_the_last_state_always() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = ProgressLog::open(dir.path()).unwrap();
        let s = ReplayStats { episodes: 7, ..Default::default() };
        log.record(&s, 0).unwrap();
        log.record(&s, 0).unwrap();
        let text = std::fs::read_to_string(dir.path().join(ProgressLog::FILE)).unwrap();
        assert_eq!(text.lines().count(), 1);
        let row: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        assert_eq!(row["episodes"], 7);
        // The last state is written even within the second.
        log.finish(&ReplayStats { episodes: 8, ..Default::default() }, 0).unwrap();
        let text = std::fs::read_to_string(dir.path().join(ProgressLog::FILE)).unwrap();
        assert_eq!(text.lines().count(), 2);
        assert_eq!(serde_json::from_str::<serde_json::Value>(text.lines().last().unwrap()).unwrap()["episodes"], 8);
        // A reopened log (a resumed run) appends.
        ProgressLog::open(dir.path()).unwrap().record(&s, 1).unwrap();
        assert_eq!(std::fs::read_to_string(dir.path().join(ProgressLog::FILE)).unwrap().lines().count(), 3);
    }
}
