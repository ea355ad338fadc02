//! The online replay buffer: a circular buffer of trajectory chunks, durable across crashes.
//!
//! Every chunk is appended to `replay.log` (length- and CRC-framed records) before the learner
//! acknowledges it, so a SIGKILLed learner restarts with every acknowledged chunk. A checkpoint
//! compacts the log into `replay.snapshot` (written aside and renamed), then empties the log; a
//! crash between the two only leaves records that the snapshot already has, which the (worker,
//! incarnation, seq) keys drop on replay. A last record cut short (killed mid-write) is cut off.
//! Damage anywhere else loses only the records it touches: the scan resumes at the next valid
//! record, the damaged file is kept aside (`<name>.damaged`), and a clean snapshot is written.

use anyhow::{bail, Context, Result};
use rand::Rng;
use salt_shared::ipc::{ChunkHeader, RECENT_EPISODES};
use std::collections::{BTreeMap, HashSet, VecDeque};
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// "SRPL"
const MAGIC: u32 = 0x4C50_5253;
// Kinds 1 and 2 are the first format's chunk and meta records; 3 and 4 add each episode's final
// distance to the goal. Both are read; the second is written.
const KIND_CHUNK_V1: u32 = 1;
const KIND_META_V1: u32 = 2;
const KIND_CHUNK: u32 = 3;
const KIND_META: u32 = 4;

/// Identifies a chunk for ever: worker id, worker incarnation, sequence number.
pub type ChunkKey = (u32, u32, u64);

#[derive(Clone, Debug, PartialEq)]
pub struct StoredChunk {
    pub header: ChunkHeader,
    /// Raw observations `[len+1][obs]` then actions `[len][act]`.
    pub data: Vec<f32>,
    /// Episodes completed (at the learner) when this chunk arrived.
    pub arrival_episode: u64,
}

impl StoredChunk {
    pub fn key(&self) -> ChunkKey {
        (self.header.worker, self.header.incarnation, self.header.seq)
    }
    pub fn observations(&self) -> &[f32] {
        &self.data[..(self.header.len as usize + 1) * self.header.obs_dim as usize]
    }
    pub fn actions(&self) -> &[f32] {
        &self.data[(self.header.len as usize + 1) * self.header.obs_dim as usize..]
    }
}

/// What the replay keeps of a recent finished episode, for the statistics (the sim workers'
/// full records are `salt_shared::run::EpisodeRecord`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RecentEpisode {
    pub worker: u32,
    pub episode: u64,
    pub ret: f32,
    pub success: bool,
    pub steps: u32,
    /// NaN for episodes restored from a first-format log.
    pub final_distance: f32,
}

/// Per-worker counters reported by `salt stats`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WorkerCounts {
    pub chunks: u64,
    pub worker_weights_version: u64,
    pub planner_weights_version: u64,
}

#[derive(Debug, PartialEq, Eq)]
pub enum Insert {
    Stored,
    Duplicate,
}

pub struct Replay {
    pub capacity: usize,
    chunks: VecDeque<StoredChunk>,
    keys: HashSet<ChunkKey>,
    pub per_worker: BTreeMap<u32, WorkerCounts>,
    pub episodes: u64,
    pub env_steps: u64,
    pub duplicates: u64,
    pub recent: VecDeque<RecentEpisode>,
    dir: PathBuf,
    log: File,
    scratch: Vec<u8>,
    /// The claim on the folder (`replay.lock`), held while the replay is open.
    _lock: salt_shared::run::FolderLock,
    /// What was repaired when the replay was opened (None: its files were intact).
    pub recovery: Option<Recovery>,
}

fn put_u32(b: &mut Vec<u8>, v: u32) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_u64(b: &mut Vec<u8>, v: u64) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_f32(b: &mut Vec<u8>, v: f32) {
    b.extend_from_slice(&v.to_le_bytes());
}

/// Reads little-endian fields from a record body; running out is a corrupt record.
struct Cursor<'a>(&'a [u8]);
impl Cursor<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8]> {
        if self.0.len() < n {
            bail!("record too short");
        }
        let (a, b) = self.0.split_at(n);
        self.0 = b;
        Ok(a)
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into()?))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into()?))
    }
    fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_le_bytes(self.take(4)?.try_into()?))
    }
}

/// The header as kind-3 records store it: the first format's fields, then the final distance.
fn encode_header(b: &mut Vec<u8>, h: &ChunkHeader) {
    encode_header_v1(b, h);
    put_f32(b, h.episode_final_distance);
}

fn encode_header_v1(b: &mut Vec<u8>, h: &ChunkHeader) {
    put_u32(b, h.worker);
    put_u32(b, h.incarnation);
    put_u64(b, h.seq);
    put_u64(b, h.episode);
    put_u32(b, h.len);
    put_u32(b, h.obs_dim);
    put_u32(b, h.act_dim);
    put_u32(b, h.episode_end);
    put_f32(b, h.goal[0]);
    put_f32(b, h.goal[1]);
    put_f32(b, h.episode_return);
    put_u32(b, h.episode_success);
    put_u32(b, h.episode_steps);
    put_u32(b, h.worker_weights_version);
    put_u64(b, h.planner_weights_version);
}

fn decode_header(c: &mut Cursor, with_distance: bool) -> Result<ChunkHeader> {
    let mut h = decode_header_v1(c)?;
    h.episode_final_distance = if with_distance { c.f32()? } else { f32::NAN };
    Ok(h)
}

fn decode_header_v1(c: &mut Cursor) -> Result<ChunkHeader> {
    Ok(ChunkHeader {
        worker: c.u32()?,
        incarnation: c.u32()?,
        seq: c.u64()?,
        episode: c.u64()?,
        len: c.u32()?,
        obs_dim: c.u32()?,
        act_dim: c.u32()?,
        episode_end: c.u32()?,
        goal: [c.f32()?, c.f32()?],
        episode_return: c.f32()?,
        episode_success: c.u32()?,
        episode_steps: c.u32()?,
        worker_weights_version: c.u32()?,
        planner_weights_version: c.u64()?,
        ..Default::default()
    })
}

/// CRC32 of a record's kind, length and body. The first files' CRC covered the body alone, so
/// a flipped byte in a kind passed as a record of another kind.
fn record_crc(kind: u32, body: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&kind.to_le_bytes());
    h.update(&(body.len() as u32).to_le_bytes());
    h.update(body);
    h.finalize()
}

/// Frame `body` as one record: magic, kind, length, CRC32 (of kind, length and body), body.
fn frame(out: &mut Vec<u8>, kind: u32, body: &[u8]) {
    put_u32(out, MAGIC);
    put_u32(out, kind);
    put_u32(out, body.len() as u32);
    put_u32(out, record_crc(kind, body));
    out.extend_from_slice(body);
}

fn known_kind(kind: u32) -> bool {
    matches!(kind, KIND_CHUNK_V1 | KIND_META_V1 | KIND_CHUNK | KIND_META)
}

/// A record's content, decoded whole before any of it is applied.
enum Decoded {
    Chunk(StoredChunk),
    Meta(Meta),
}

/// A meta record: the counters, every key stored, per-worker counts and the recent episodes.
struct Meta {
    episodes: u64,
    env_steps: u64,
    duplicates: u64,
    keys: Vec<ChunkKey>,
    per_worker: Vec<(u32, WorkerCounts)>,
    recent: Vec<RecentEpisode>,
}

/// Decode a framed record. One that does not decode as its kind, or leaves bytes over, is an
/// error: a first-format record (whose CRC covered the body alone) with its kind damaged into
/// another known kind passes the frame check, and would otherwise apply garbage.
fn decode_record(kind: u32, body: &[u8]) -> Result<Decoded> {
    let mut c = Cursor(body);
    let record = match kind {
        KIND_CHUNK | KIND_CHUNK_V1 => {
            let header = decode_header(&mut c, kind == KIND_CHUNK)?;
            let arrival_episode = c.u64()?;
            let data = salt_shared::salt::checkpoint::floats(c.take(header.payload_len().saturating_mul(4))?);
            Decoded::Chunk(StoredChunk { header, data, arrival_episode })
        }
        KIND_META | KIND_META_V1 => {
            let (episodes, env_steps, duplicates) = (c.u64()?, c.u64()?, c.u64()?);
            let mut keys = Vec::new();
            for _ in 0..c.u64()? {
                keys.push((c.u32()?, c.u32()?, c.u64()?));
            }
            let mut per_worker = Vec::new();
            for _ in 0..c.u64()? {
                let w = c.u32()?;
                per_worker.push((w, WorkerCounts { chunks: c.u64()?, worker_weights_version: c.u64()?, planner_weights_version: c.u64()? }));
            }
            let mut recent = Vec::new();
            for _ in 0..c.u64()? {
                let (worker, episode, ret, success, steps) = (c.u32()?, c.u64()?, c.f32()?, c.u32()? != 0, c.u32()?);
                let final_distance = if kind == KIND_META { c.f32()? } else { f32::NAN };
                recent.push(RecentEpisode { worker, episode, ret, success, steps, final_distance });
            }
            Decoded::Meta(Meta { episodes, env_steps, duplicates, keys, per_worker, recent })
        }
        k => bail!("unknown record kind {k}"),
    };
    if !c.0.is_empty() {
        bail!("{} bytes left over after a record of kind {kind}", c.0.len());
    }
    Ok(record)
}

/// (offset, kind, body) of each record.
type Records = Vec<(u64, u32, Vec<u8>)>;

/// What a scan of a record file found: the intact records, the damaged byte ranges skipped
/// between or after them, and where a record cut short by the end of the file (a crash
/// mid-write) starts.
#[derive(Debug, Default)]
struct Scan {
    records: Records,
    damage: Vec<(u64, u64)>,
    torn_at: Option<u64>,
}

/// A damaged replay file found when a replay was opened.
#[derive(Clone, Debug, PartialEq)]
pub struct DamagedFile {
    pub path: PathBuf,
    /// Where the damaged file was moved (empty until it has been).
    pub moved_to: PathBuf,
    /// Damaged (offset, length) byte ranges.
    pub damage: Vec<(u64, u64)>,
    /// Intact records kept from it.
    pub kept: usize,
}

/// Damage found and repaired when a replay was opened.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Recovery {
    pub files: Vec<DamagedFile>,
}

/// (kind, frame length) of a valid record starting at `off`. A record written before the CRC
/// covered the header (its CRC that of the body alone) is valid if its kind is one this file
/// knows; a damaged kind there that names another known kind is caught by `decode_record`.
fn frame_at(buf: &[u8], off: usize) -> Option<(u32, usize)> {
    let head = buf.get(off..off + 16)?;
    let word = |i: usize| u32::from_le_bytes(head[i..i + 4].try_into().expect("4 bytes"));
    let (kind, len, crc) = (word(4), word(8) as usize, word(12));
    if word(0) != MAGIC {
        return None;
    }
    let body = buf.get(off + 16..(off + 16).checked_add(len)?)?;
    let valid = known_kind(kind) && (record_crc(kind, body) == crc || crc32fast::hash(body) == crc);
    valid.then_some((kind, 16 + len))
}

/// Every intact record of a file. Past a damaged record the scan goes on at the next offset
/// where a valid record starts, so damage loses only the records it touches.
fn scan_records(path: &Path) -> Result<Scan> {
    let mut buf = Vec::new();
    File::open(path)
        .with_context(|| format!("cannot open {}", path.display()))?
        .read_to_end(&mut buf)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let mut scan = Scan::default();
    let mut off = 0usize;
    while off < buf.len() {
        if let Some((kind, n)) = frame_at(&buf, off) {
            scan.records.push((off as u64, kind, buf[off + 16..off + n].to_vec()));
            off += n;
            continue;
        }
        match (off + 1..buf.len()).find(|&o| frame_at(&buf, o).is_some()) {
            Some(next) => {
                scan.damage.push((off as u64, (next - off) as u64));
                off = next;
            }
            None => {
                // A header cut short, or a record whose length runs past the end: the write of
                // the last record was interrupted. Anything else is damage.
                let declared = buf.get(off + 8..off + 12).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize);
                let magic_ok = buf.get(off..off + 4).is_some_and(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) == MAGIC);
                let cut_short = buf.len() - off < 16 || (magic_ok && declared.is_some_and(|n| off + 16 + n > buf.len()));
                if cut_short {
                    scan.torn_at = Some(off as u64);
                } else {
                    scan.damage.push((off as u64, (buf.len() - off) as u64));
                }
                break;
            }
        }
    }
    Ok(scan)
}

/// A free name beside `path` for its damaged copy: `<name>.damaged`, `.damaged.2`, ...
fn aside(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut k = 1;
    loop {
        let suffix = if k == 1 { String::new() } else { format!(".{k}") };
        let p = path.with_file_name(format!("{name}.damaged{suffix}"));
        if !p.exists() {
            return p;
        }
        k += 1;
    }
}

fn describe(damage: &[(u64, u64)]) -> String {
    let shown: Vec<String> = damage.iter().take(5).map(|(o, n)| format!("{n} bytes at {o}")).collect();
    let more = if damage.len() > 5 { format!(" and {} more ranges", damage.len() - 5) } else { String::new() };
    shown.join(", ") + &more
}

impl Replay {
    /// Open (or create) the replay of a run folder, restoring the snapshot and the log.
    pub fn open(dir: &Path, capacity: usize) -> Result<Self> {
        // One learner a replay: a second one (another run on this folder, or an old learner
        // still stopping) is refused until the first lets go.
        let lock = salt_shared::run::FolderLock::acquire(dir, "replay.lock", "a learner's replay")?;
        let log_path = dir.join("replay.log");
        let log = OpenOptions::new().create(true).append(true).open(&log_path).with_context(|| format!("cannot open {}", log_path.display()))?;
        let mut r = Replay {
            capacity: capacity.max(1),
            chunks: VecDeque::new(),
            keys: HashSet::new(),
            per_worker: BTreeMap::new(),
            episodes: 0,
            env_steps: 0,
            duplicates: 0,
            recent: VecDeque::new(),
            dir: dir.to_path_buf(),
            log,
            scratch: Vec::new(),
            recovery: None,
            _lock: lock,
        };
        let snap = dir.join("replay.snapshot");
        let mut damaged: Vec<DamagedFile> = Vec::new();
        if snap.exists() {
            let scan = scan_records(&snap)?;
            // A snapshot is written aside and renamed, so even a cut-short end is damage.
            let mut damage = scan.damage;
            damage.extend(scan.torn_at.map(|o| (o, std::fs::metadata(&snap).map_or(0, |m| m.len()) - o)));
            let kept = r.apply_scanned(scan.records, &snap, &mut damage);
            if !damage.is_empty() {
                damaged.push(DamagedFile { path: snap.clone(), moved_to: PathBuf::new(), damage, kept });
            }
        }
        let mut scan = scan_records(&log_path)?;
        let kept = r.apply_scanned(scan.records, &log_path, &mut scan.damage);
        if !scan.damage.is_empty() {
            damaged.push(DamagedFile { path: log_path.clone(), moved_to: PathBuf::new(), damage: scan.damage, kept });
        } else if let Some(valid) = scan.torn_at {
            eprintln!("learner: {} ends in a record cut short (a crash mid-write); keeping its first {valid} bytes", log_path.display());
            r.log.set_len(valid).with_context(|| format!("cannot truncate {}", log_path.display()))?;
        }
        if !damaged.is_empty() {
            r.recovery = Some(r.repair(damaged)?);
        }
        Ok(r)
    }

    /// Keep each damaged file aside (its bytes never rewritten), then write what was recovered
    /// as a clean snapshot with an empty log.
    ///
    /// The order keeps a crash at any point safe: the damaged files are first linked under
    /// their new names (the original bytes stay where they were), then the clean snapshot is
    /// renamed into place, and only then is an empty log renamed over the old one. A restart
    /// before the end finds the damaged files where they were and repairs again.
    fn repair(&mut self, damaged: Vec<DamagedFile>) -> Result<Recovery> {
        let mut rec = Recovery::default();
        for mut f in damaged {
            f.moved_to = aside(&f.path);
            std::fs::hard_link(&f.path, &f.moved_to)
                .or_else(|_| std::fs::copy(&f.path, &f.moved_to).map(|_| ()))
                .with_context(|| format!("cannot keep damaged {} as {}", f.path.display(), f.moved_to.display()))?;
            eprintln!(
                "learner: {} is damaged ({}); kept its {} intact records; the damaged file is kept as {}",
                f.path.display(),
                describe(&f.damage),
                f.kept,
                f.moved_to.display()
            );
            rec.files.push(f);
        }
        self.write_snapshot()?;
        let log_path = self.dir.join("replay.log");
        let fresh = self.dir.join("replay.log.partial");
        File::create(&fresh).and_then(|f| f.sync_all()).with_context(|| format!("cannot create {}", fresh.display()))?;
        std::fs::rename(&fresh, &log_path).with_context(|| format!("cannot move {} to {}", fresh.display(), log_path.display()))?;
        self.log = OpenOptions::new().append(true).open(&log_path).with_context(|| format!("cannot open {}", log_path.display()))?;
        Ok(rec)
    }

    /// Apply a file's intact records in order; one that does not decode is damage (its range
    /// added to `damage`, in order) and changes nothing. Returns how many were applied.
    fn apply_scanned(&mut self, records: Records, path: &Path, damage: &mut Vec<(u64, u64)>) -> usize {
        let mut kept = 0;
        for (offset, kind, body) in records {
            match decode_record(kind, &body) {
                Ok(record) => {
                    self.apply(record);
                    kept += 1;
                }
                Err(e) => {
                    eprintln!("learner: {}: the record at byte {offset} does not decode ({e:#})", path.display());
                    damage.push((offset, 16 + body.len() as u64));
                }
            }
        }
        damage.sort_unstable();
        kept
    }

    fn apply(&mut self, record: Decoded) {
        match record {
            Decoded::Chunk(chunk) => self.store(chunk),
            Decoded::Meta(m) => {
                self.episodes = self.episodes.max(m.episodes);
                self.env_steps = self.env_steps.max(m.env_steps);
                self.duplicates = self.duplicates.max(m.duplicates);
                self.keys.extend(m.keys);
                self.per_worker.extend(m.per_worker);
                self.recent = m.recent.into();
            }
        }
    }

    /// In-memory effect of a new chunk (also used on replay of the log).
    fn store(&mut self, chunk: StoredChunk) {
        if !self.keys.insert(chunk.key()) {
            return;
        }
        let h = chunk.header;
        let w = self.per_worker.entry(h.worker).or_default();
        w.chunks += 1;
        w.worker_weights_version = w.worker_weights_version.max(h.worker_weights_version as u64);
        w.planner_weights_version = w.planner_weights_version.max(h.planner_weights_version);
        if h.episode_end != 0 {
            self.episodes += 1;
            self.env_steps += h.episode_steps as u64;
            self.recent.push_back(RecentEpisode {
                worker: h.worker,
                episode: h.episode,
                ret: h.episode_return,
                success: h.episode_success != 0,
                steps: h.episode_steps,
                final_distance: h.episode_final_distance,
            });
            if self.recent.len() > RECENT_EPISODES {
                self.recent.pop_front();
            }
        }
        self.chunks.push_back(chunk);
        if self.chunks.len() > self.capacity {
            self.chunks.pop_front();
        }
    }

    /// Store a chunk durably (appended to the log, handed to the kernel) unless it is already
    /// stored. Only after this returns may the chunk be acknowledged.
    pub fn insert(&mut self, header: ChunkHeader, data: &[f32]) -> Result<Insert> {
        if self.keys.contains(&(header.worker, header.incarnation, header.seq)) {
            self.duplicates += 1;
            return Ok(Insert::Duplicate);
        }
        if data.len() != header.payload_len() {
            bail!("chunk {:?} carries {} floats, its header implies {}", (header.worker, header.seq), data.len(), header.payload_len());
        }
        let chunk = StoredChunk { header, data: data.to_vec(), arrival_episode: self.episodes };
        let mut body = Vec::with_capacity(96 + data.len() * 4);
        encode_header(&mut body, &header);
        put_u64(&mut body, chunk.arrival_episode);
        data.iter().for_each(|x| put_f32(&mut body, *x));
        self.scratch.clear();
        frame(&mut self.scratch, KIND_CHUNK, &body);
        self.log.write_all(&self.scratch).with_context(|| format!("cannot append to {}", self.dir.join("replay.log").display()))?;
        self.store(chunk);
        Ok(Insert::Stored)
    }

    /// Rewrite the buffer as a snapshot and empty the log (at checkpoints).
    pub fn compact(&mut self) -> Result<()> {
        self.write_snapshot()?;
        self.log.set_len(0).with_context(|| format!("cannot empty {}", self.dir.join("replay.log").display()))?;
        Ok(())
    }

    /// The whole buffer as `replay.snapshot`, written aside and renamed into place.
    fn write_snapshot(&self) -> Result<()> {
        let snap = self.dir.join("replay.snapshot");
        let tmp = self.dir.join("replay.snapshot.partial");
        let mut out = Vec::new();
        let mut meta = Vec::new();
        put_u64(&mut meta, self.episodes);
        put_u64(&mut meta, self.env_steps);
        put_u64(&mut meta, self.duplicates);
        put_u64(&mut meta, self.keys.len() as u64);
        for &(w, i, s) in &self.keys {
            put_u32(&mut meta, w);
            put_u32(&mut meta, i);
            put_u64(&mut meta, s);
        }
        put_u64(&mut meta, self.per_worker.len() as u64);
        for (w, c) in &self.per_worker {
            put_u32(&mut meta, *w);
            put_u64(&mut meta, c.chunks);
            put_u64(&mut meta, c.worker_weights_version);
            put_u64(&mut meta, c.planner_weights_version);
        }
        put_u64(&mut meta, self.recent.len() as u64);
        for e in &self.recent {
            put_u32(&mut meta, e.worker);
            put_u64(&mut meta, e.episode);
            put_f32(&mut meta, e.ret);
            put_u32(&mut meta, e.success as u32);
            put_u32(&mut meta, e.steps);
            put_f32(&mut meta, e.final_distance);
        }
        for c in &self.chunks {
            let mut body = Vec::with_capacity(96 + c.data.len() * 4);
            encode_header(&mut body, &c.header);
            put_u64(&mut body, c.arrival_episode);
            c.data.iter().for_each(|x| put_f32(&mut body, *x));
            frame(&mut out, KIND_CHUNK, &body);
        }
        // Meta last: replaying the chunks first would count their episodes again otherwise.
        frame(&mut out, KIND_META, &meta);
        let mut f = File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        f.write_all(&out).and_then(|_| f.sync_all()).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, &snap).with_context(|| format!("cannot move {} to {}", tmp.display(), snap.display()))?;
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.chunks.len()
    }
    pub fn is_empty(&self) -> bool {
        self.chunks.is_empty()
    }
    /// Unique chunks ever stored.
    pub fn stored(&self) -> u64 {
        self.keys.len() as u64
    }
    pub fn contains(&self, key: ChunkKey) -> bool {
        self.keys.contains(&key)
    }
    pub fn oldest_episode(&self) -> u64 {
        self.chunks.front().map_or(0, |c| c.arrival_episode)
    }
    pub fn sample<'a>(&'a self, rng: &mut impl Rng, n: usize) -> Vec<&'a StoredChunk> {
        if self.chunks.is_empty() {
            return vec![];
        }
        (0..n).map(|_| &self.chunks[rng.random_range(0..self.chunks.len())]).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(worker: u32, seq: u64, end: bool) -> ChunkHeader {
        ChunkHeader {
            worker,
            incarnation: 0,
            seq,
            episode: seq / 3,
            len: 4,
            obs_dim: 2,
            act_dim: 1,
            episode_end: end as u32,
            episode_steps: 10,
            episode_success: 1,
            episode_return: -1.0,
            ..Default::default()
        }
    }
    fn data(seed: u64) -> Vec<f32> {
        (0..14).map(|i| (seed * 100 + i) as f32).collect()
    }

    /// Each episode's final distance reaches the recent-episode records through the log and
    /// through a snapshot; a log of the first format (kinds 1 and 2, without it) still opens, framed
    /// as every file before the CRC covered the header was (the CRC of the body alone).
    #[test]
    fn final_distances_survive_and_first_format_logs_still_open() {
        let dir = tempfile::tempdir().unwrap();
        {
            let mut r = Replay::open(dir.path(), 10).unwrap();
            r.insert(ChunkHeader { episode_final_distance: 3.25, ..header(1, 2, true) }, &data(2)).unwrap();
        }
        let mut r = Replay::open(dir.path(), 10).unwrap();
        assert_eq!(r.recent.back().unwrap().final_distance, 3.25, "from the log");
        r.compact().unwrap();
        drop(r);
        let r = Replay::open(dir.path(), 10).unwrap();
        assert_eq!(r.recent.back().unwrap().final_distance, 3.25, "from the snapshot");
        assert_eq!(r.chunks[0].header.episode_final_distance, 3.25);

        let old = tempfile::tempdir().unwrap();
        let mut body = Vec::new();
        encode_header_v1(&mut body, &header(4, 2, true));
        put_u64(&mut body, 0);
        data(7).iter().for_each(|x| put_f32(&mut body, *x));
        // As the first files framed it: the CRC of the body alone.
        let mut log = Vec::new();
        put_u32(&mut log, MAGIC);
        put_u32(&mut log, KIND_CHUNK_V1);
        put_u32(&mut log, body.len() as u32);
        put_u32(&mut log, crc32fast::hash(&body));
        log.extend_from_slice(&body);
        std::fs::write(old.path().join("replay.log"), &log).unwrap();
        let r = Replay::open(old.path(), 10).unwrap();
        assert_eq!((r.len(), r.episodes), (1, 1));
        assert_eq!(r.chunks[0].data, data(7));
        assert_eq!(r.chunks[0].header.worker, 4);
        assert!(r.recent[0].final_distance.is_nan() && r.chunks[0].header.episode_final_distance.is_nan());
    }

    #[test]
    fn survives_reopen_dedups_and_keeps_capacity() {
        let dir = tempfile::tempdir().unwrap();
        {
            let mut r = Replay::open(dir.path(), 3).unwrap();
            for s in 0..5 {
                assert_eq!(r.insert(header(1, s, s % 3 == 2), &data(s)).unwrap(), Insert::Stored);
            }
            assert_eq!(r.insert(header(1, 2, true), &data(2)).unwrap(), Insert::Duplicate);
            assert_eq!((r.len(), r.stored(), r.episodes), (3, 5, 1));
        } // dropped without compaction: a crash
        let mut r = Replay::open(dir.path(), 3).unwrap();
        assert_eq!((r.len(), r.stored(), r.episodes, r.env_steps), (3, 5, 1, 10));
        assert_eq!(r.chunks.back().unwrap().data, data(4));
        assert_eq!(r.insert(header(1, 0, false), &data(0)).unwrap(), Insert::Duplicate, "evicted chunks are still known");
        r.compact().unwrap();
        r.insert(header(2, 0, true), &data(9)).unwrap();
        drop(r);
        let r = Replay::open(dir.path(), 3).unwrap();
        assert_eq!((r.len(), r.stored(), r.episodes), (3, 6, 2));
        assert_eq!(r.per_worker[&1].chunks, 5);
        assert_eq!(r.per_worker[&2].chunks, 1);
        assert_eq!(r.recent.len(), 2);
    }

    #[test]
    fn a_cut_short_tail_is_cut_and_a_garbage_snapshot_is_moved_aside() {
        let dir = tempfile::tempdir().unwrap();
        {
            let mut r = Replay::open(dir.path(), 10).unwrap();
            r.insert(header(1, 0, false), &data(0)).unwrap();
            r.insert(header(1, 1, false), &data(1)).unwrap();
        }
        let log = dir.path().join("replay.log");
        let len = std::fs::metadata(&log).unwrap().len();
        let f = OpenOptions::new().write(true).open(&log).unwrap();
        f.set_len(len - 7).unwrap();
        let mut r = Replay::open(dir.path(), 10).unwrap();
        assert_eq!(r.stored(), 1, "the cut-short second record is dropped");
        assert_eq!(r.recovery, None, "a crash mid-write is not damage");
        r.insert(header(1, 1, false), &data(1)).unwrap();
        drop(r);
        assert_eq!(Replay::open(dir.path(), 10).unwrap().stored(), 2, "appending after the cut is readable");
        std::fs::write(dir.path().join("replay.snapshot"), b"garbage that is long enough to be a header").unwrap();
        let r = Replay::open(dir.path(), 10).unwrap();
        assert_eq!(r.stored(), 2, "the log's records survive a garbage snapshot");
        let rec = r.recovery.clone().unwrap();
        assert_eq!(rec.files.len(), 1);
        assert_eq!(rec.files[0].moved_to, dir.path().join("replay.snapshot.damaged"));
        assert_eq!(std::fs::read(&rec.files[0].moved_to).unwrap(), b"garbage that is long enough to be a header", "kept as it was");
        drop(r);
        let r = Replay::open(dir.path(), 10).unwrap();
        assert_eq!((r.stored(), r.recovery.clone()), (2, None), "the repaired files are clean");
    }

    /// Byte offsets of each record a fresh replay writes for `n` chunks (one frame each).
    fn log_of(dir: &Path, n: u64) -> Vec<(ChunkKey, std::ops::Range<usize>)> {
        let mut r = Replay::open(dir, 1000).unwrap();
        let log = dir.join("replay.log");
        let mut spans = Vec::new();
        for s in 0..n {
            let start = std::fs::metadata(&log).unwrap().len() as usize;
            let h = header(1 + (s % 3) as u32, s, s % 4 == 3);
            r.insert(h, &data(s)).unwrap();
            spans.push(((h.worker, h.incarnation, h.seq), start..std::fs::metadata(&log).unwrap().len() as usize));
        }
        spans
    }

    #[test]
    fn a_flipped_byte_mid_log_loses_only_its_record() {
        let dir = tempfile::tempdir().unwrap();
        let spans = log_of(dir.path(), 20);
        let log = dir.path().join("replay.log");
        let mut bytes = std::fs::read(&log).unwrap();
        let hit = spans[7].1.start + 40;
        bytes[hit] ^= 0xFF;
        std::fs::write(&log, &bytes).unwrap();
        let r = Replay::open(dir.path(), 1000).unwrap();
        assert_eq!(r.len(), 19);
        let has = |k: ChunkKey| r.chunks.iter().any(|c| c.key() == k);
        assert!(!has(spans[7].0) && has(spans[8].0) && has(spans[19].0));
        let rec = r.recovery.clone().unwrap();
        assert_eq!(rec.files[0].damage, vec![(spans[7].1.start as u64, spans[7].1.len() as u64)]);
        assert_eq!(rec.files[0].kept, 19);
        assert_eq!(std::fs::read(&rec.files[0].moved_to).unwrap(), bytes, "the damaged log is kept as it was");
        assert_eq!(std::fs::metadata(&log).unwrap().len(), 0, "its intact records now live in the snapshot");
        drop(r);
        assert_eq!(Replay::open(dir.path(), 1000).unwrap().len(), 19);
    }

    /// The CRC of a record covers its kind and length too: a flipped byte there loses that
    /// record alone, where a body-only CRC let it through as a record of an unknown (or the
    /// wrong) kind and the whole replay refused to open.
    #[test]
    fn a_flipped_byte_in_a_header_loses_only_its_record() {
        for (field, value) in [(4usize, 0x41u8), (7, 0x41), (4, 0x07), (8, 0x01)] {
            let dir = tempfile::tempdir().unwrap();
            let spans = log_of(dir.path(), 12);
            let log = dir.path().join("replay.log");
            let mut bytes = std::fs::read(&log).unwrap();
            bytes[spans[5].1.start + field] ^= value;
            std::fs::write(&log, &bytes).unwrap();
            let r = Replay::open(dir.path(), 1000).unwrap_or_else(|e| panic!("header byte {field} ^ {value:#x}: {e:#}"));
            let has = |k: ChunkKey| r.chunks.iter().any(|c| c.key() == k);
            assert!(!has(spans[5].0), "header byte {field} ^ {value:#x}: the damaged record was kept");
            assert_eq!(r.len(), 11, "header byte {field} ^ {value:#x}");
            assert!(spans.iter().enumerate().all(|(i, (k, _))| i == 5 || has(*k)));
        }
    }

    /// A first-format record (its CRC that of the body alone) whose kind was damaged into
    /// another known kind passes the frame check. Its body does not decode as that kind (too
    /// short, or bytes left over), so it is damage: the replay opens with every other record
    /// and the file kept aside, where it had refused to open (a chunk read as a meta record) or
    /// stored a chunk of shifted floats (a kind-3 chunk read as kind 1).
    #[test]
    fn a_first_format_record_of_a_damaged_kind_loses_only_its_record() {
        for wrong_kind in [KIND_META_V1, KIND_CHUNK_V1] {
            let dir = tempfile::tempdir().unwrap();
            let spans = log_of(dir.path(), 6);
            let log = dir.path().join("replay.log");
            let mut bytes = std::fs::read(&log).unwrap();
            let span = spans[3].1.clone();
            let body = bytes[span.start + 16..span.end].to_vec();
            bytes[span.start + 4..span.start + 8].copy_from_slice(&wrong_kind.to_le_bytes());
            bytes[span.start + 12..span.start + 16].copy_from_slice(&crc32fast::hash(&body).to_le_bytes());
            std::fs::write(&log, &bytes).unwrap();
            let r = Replay::open(dir.path(), 1000).unwrap_or_else(|e| panic!("kind {wrong_kind}: {e:#}"));
            let has = |k: ChunkKey| r.chunks.iter().any(|c| c.key() == k);
            assert_eq!(r.len(), 5, "kind {wrong_kind}");
            assert!(!has(spans[3].0) && spans.iter().enumerate().all(|(i, (k, _))| i == 3 || has(*k)), "kind {wrong_kind}");
            assert!(r.chunks.iter().all(|c| c.data == data(c.header.seq)), "kind {wrong_kind}: a chunk's floats changed");
            let rec = r.recovery.clone().unwrap();
            assert_eq!(rec.files[0].damage, vec![(span.start as u64, span.len() as u64)], "kind {wrong_kind}");
            assert_eq!((rec.files[0].kept, std::fs::read(&rec.files[0].moved_to).unwrap()), (5, bytes), "kind {wrong_kind}");
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::test_runner::Config { cases: 48, ..Default::default() })]

        /// Random damage to a log, or to a snapshot: opening never panics or fails, and every
        /// record whose bytes the damage did not touch is recovered.
        #[test]
        fn damage_loses_only_the_records_it_touches(
            n in 2u64..24,
            at in 0.0f64..1.0,
            width in 1usize..300,
            seed in proptest::prelude::any::<u64>(),
            snapshot in proptest::prelude::any::<bool>(),
        ) {
            let dir = tempfile::tempdir().unwrap();
            let mut spans = log_of(dir.path(), n);
            let mut file = dir.path().join("replay.log");
            if snapshot {
                // The same records as a snapshot: chunk frames in order, then the meta frame.
                let mut r = Replay::open(dir.path(), 1000).unwrap();
                r.compact().unwrap();
                drop(r);
                file = dir.path().join("replay.snapshot");
                let mut off = 0;
                for (_, span) in spans.iter_mut() {
                    let len = span.len();
                    *span = off..off + len;
                    off += len;
                }
            }
            let mut bytes = std::fs::read(&file).unwrap();
            let start = ((bytes.len() as f64 * at) as usize).min(bytes.len() - 1);
            let end = (start + width).min(bytes.len());
            let mut x = seed | 1;
            for b in &mut bytes[start..end] {
                x ^= x << 13; x ^= x >> 7; x ^= x << 17;
                *b ^= (x as u8) | 1;
            }
            std::fs::write(&file, &bytes).unwrap();
            let r = Replay::open(dir.path(), 1000).unwrap();
            for (key, span) in &spans {
                if span.end <= start || span.start >= end {
                    let kept = r.chunks.iter().any(|c| c.key() == *key && c.data == data(key.2));
                    proptest::prop_assert!(kept, "record {:?} at {:?} lost to damage {}..{}", key, span, start, end);
                }
            }
        }
    }
}
