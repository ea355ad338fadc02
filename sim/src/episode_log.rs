//! A sim worker's episode records, one JSON line per episode in
//! `<run dir>/episodes/worker-<id>.jsonl`.
//!
//! A record is written only once the learner has acknowledged every chunk of its episode. Written
//! at the episode's end instead, a worker killed with chunks still unacknowledged (they are lost,
//! as the outbox keeps them in memory) left records of episodes the learner never stored, and the
//! records counted more episodes than the replay holds. Now the records never name an episode the
//! learner lacks; a worker killed between an acknowledgement and the write loses that record only.

use anyhow::{Context, Result};
use salt_shared::run::EpisodeRecord;
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};

pub struct EpisodeLog {
    path: PathBuf,
    file: std::fs::File,
    /// Finished episodes not yet written, oldest first, each with the sequence number of its
    /// episode's last chunk.
    pending: VecDeque<(u64, EpisodeRecord)>,
}

impl EpisodeLog {
    /// Appends to `path` (created if missing).
    pub fn open(path: &Path) -> Result<Self> {
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("cannot open {}", path.display()))?;
        Ok(EpisodeLog { path: path.to_path_buf(), file, pending: VecDeque::new() })
    }

    /// An episode has ended; `last_seq` is the sequence number of its last chunk (chunk numbers
    /// grow, so every chunk of the episode has a number at most this).
    pub fn finished(&mut self, last_seq: u64, record: EpisodeRecord) {
        self.pending.push_back((last_seq, record));
    }

    /// Writes the record of every episode whose chunks are all acknowledged: those whose last
    /// chunk comes before `oldest_unacked`, the outbox's oldest chunk (all of them when it is
    /// empty). Returns how many were written.
    pub fn write_acknowledged(&mut self, oldest_unacked: Option<u64>) -> Result<usize> {
        let mut written = 0;
        while let Some((last, record)) = self.pending.front() {
            if oldest_unacked.is_some_and(|oldest| oldest <= *last) {
                break;
            }
            writeln!(self.file, "{}", serde_json::to_string(record)?).with_context(|| format!("cannot append to {}", self.path.display()))?;
            self.pending.pop_front();
            written += 1;
        }
        Ok(written)
    }

    /// Finished episodes whose records wait for acknowledgements.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(episode: u64) -> EpisodeRecord {
        EpisodeRecord {
            unix_ms: 1,
            worker: 0,
            incarnation: 0,
            episode,
            success: false,
            episode_return: 0.0,
            steps: 100,
            final_distance: 2.5,
            weights_version: 0,
        }
    }

    #[test]
    fn a_record_waits_until_every_chunk_of_its_episode_is_acknowledged() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("worker-0.jsonl");
        let mut log = EpisodeLog::open(&path).unwrap();
        // Episode 0 is chunks 0-4, episode 1 chunks 5-9.
        log.finished(4, record(0));
        log.finished(9, record(1));
        let lines = || std::fs::read_to_string(&path).unwrap().lines().count();
        // Chunk 3 of episode 0 unacknowledged: nothing is written.
        assert_eq!(log.write_acknowledged(Some(3)).unwrap(), 0);
        assert_eq!((lines(), log.pending()), (0, 2));
        // Chunk 4, its last, still out: nothing either.
        assert_eq!(log.write_acknowledged(Some(4)).unwrap(), 0);
        // Episode 0 complete, episode 1 not.
        assert_eq!(log.write_acknowledged(Some(5)).unwrap(), 1);
        assert_eq!((lines(), log.pending()), (1, 1));
        assert_eq!(log.write_acknowledged(Some(9)).unwrap(), 0);
        // The outbox empty: everything.
        assert_eq!(log.write_acknowledged(None).unwrap(), 1);
        assert_eq!((lines(), log.pending()), (2, 0));
        let written: Vec<u64> =
            std::fs::read_to_string(&path).unwrap().lines().map(|l| serde_json::from_str::<EpisodeRecord>(l).unwrap().episode).collect();
        assert_eq!(written, vec![0, 1]);
        // Reopened, it appends.
        let mut again = EpisodeLog::open(&path).unwrap();
        again.finished(12, record(2));
        assert_eq!(again.write_acknowledged(None).unwrap(), 1);
        assert_eq!(lines(), 3);
    }
}
