//! What every SALT process shares: dataset formats, the neural engine and the SALT model, the
//! messages that cross process boundaries and the services they travel on, and the run file.

pub mod bench_stats;
pub mod config_file;
pub mod dataset;
pub mod geodesic;
pub mod ipc;
pub mod maze;
pub mod nn;
pub mod oposm;
pub mod paired_script;
pub mod run;
pub mod salt;

pub use dataset::{Dataset, Layout};

/// A thread count from the command line or a config: 0 means all cores.
pub fn threads_or_all_cores(threads: usize) -> usize {
    if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
    }
}

/// Thread pools larger than this many times the cores only add contention; a larger request is
/// a typo, not a plan.
pub const MAX_THREADS_PER_CORE: usize = 4;

/// A requested thread count (0: all cores), refused past `MAX_THREADS_PER_CORE` times the cores.
pub fn checked_threads(threads: usize) -> anyhow::Result<usize> {
    let cores = threads_or_all_cores(0);
    if threads > MAX_THREADS_PER_CORE * cores {
        anyhow::bail!("{threads} threads is more than {MAX_THREADS_PER_CORE} per core on this machine's {cores} cores");
    }
    Ok(threads_or_all_cores(threads))
}

/// SHA-256 of a file's bytes, as lowercase hex: names the exact weights a dataset or an
/// evaluation came from.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    format!("{:x}", Sha256::digest(bytes))
}

/// Replace the file at `path` with `contents`: written to `<path>.partial` and renamed over it,
/// so a process killed midway leaves the old file whole rather than an empty or cut-short one.
pub fn replace_file(path: &std::path::Path, contents: impl AsRef<[u8]>) -> anyhow::Result<()> {
    use anyhow::Context;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = std::path::PathBuf::from(tmp);
    std::fs::write(&tmp, contents).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))
}

/// SHA-256 of the file at `path` (an error names the file). Streamed: a dataset hashed before
/// it is read (`salt eval --library`) is not held in memory twice.
pub fn file_sha256(path: &std::path::Path) -> anyhow::Result<String> {
    use anyhow::Context;
    use sha2::{Digest, Sha256};
    let mut hasher = Sha256::new();
    let mut file = std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    std::io::copy(&mut file, &mut hasher).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(format!("{:x}", hasher.finalize()))
}

#[cfg(test)]
mod tests {
    /// The streamed hash of a file is the hash of its bytes (the standard test vector), and a
    /// missing file is an error naming it.
    #[test]
    fn file_sha256_streams_the_same_digest_and_names_a_missing_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("abc.bin");
        std::fs::write(&path, "abc").unwrap();
        let want = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad";
        assert_eq!(super::sha256_hex(b"abc"), want);
        assert_eq!(super::file_sha256(&path).unwrap(), want);
        let missing = dir.path().join("missing.hdf5");
        let e = super::file_sha256(&missing).unwrap_err();
        assert!(format!("{e:#}").contains("missing.hdf5"), "{e:#}");
    }

    /// The new contents replace the old, nothing is left beside them, and a file that cannot be
    /// written is an error naming it.
    #[test]
    fn replace_file_replaces_whole_and_names_what_it_cannot_write() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("weights_version");
        super::replace_file(&path, "7").unwrap();
        super::replace_file(&path, "8").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "8");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no .partial left beside it");
        let e = format!("{:#}", super::replace_file(&dir.path().join("missing/x.json"), "{}").unwrap_err());
        assert!(e.contains("missing/x.json.partial"), "{e}");
    }
}
