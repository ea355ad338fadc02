//! The learner process of the online pipeline (paper section 3.3): it owns the replay buffer,
//! stores and acknowledges the chunks the sim workers publish, runs `em_steps_per_episode` EM
//! steps per collected episode on batches of 80% offline windows and 20% online chunks (score
//! model frozen), publishes the new weights, and writes checkpoints and replay snapshots.

use crate::replay::{Insert, Replay};
use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::port::update_connections::UpdateConnections;
use rand::SeedableRng;
use salt_shared::bench_stats::median;
use salt_shared::dataset::Dataset;
use salt_shared::ipc::services::{check_shm, ipc_error, shm_estimate_bytes, CHUNK_BUFFER};
use salt_shared::ipc::{unix_us, ChunkAck, ChunkHeader, ReplayStats, RunServices, Svc, WeightsHeader, MAX_WORKERS};
use salt_shared::nn::amx::{self, MatmulPrecision};
use salt_shared::run::{run_section, section, RunSection};
use salt_shared::salt::checkpoint::TrainState;
use salt_shared::salt::data::fill_window;
use salt_shared::salt::{Batch, Checkpoint, ModelConfig, Normalizer, SaltModel, Trainer, Windows};
use serde::{Deserialize, Serialize};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerSection {
    pub replay_capacity: usize,
    pub em_steps_per_episode: usize,
    pub lr_e: f32,
    pub lr_m: f32,
    /// Fraction of each batch drawn from the online buffer (the rest: offline windows).
    pub online_fraction: f64,
    /// 0: the checkpoint's training batch size.
    pub batch_size: usize,
    /// Checkpoint and compact the replay every this many episodes.
    pub checkpoint_every: u64,
    /// Also keep a copy of the weights every this many collected episodes, as
    /// `snapshots/online-ep<N>.safetensors` (0: none), so that a run can be evaluated along its
    /// way and not only where it stopped.
    pub snapshot_every: u64,
    /// Keep the segment score model fixed, so online failures cannot corrupt the reward signal.
    pub freeze_score: bool,
    /// Keep the low-level policy fixed. Trained on its own online actions the policy imitates
    /// whatever it collected, stuck behaviour included (README, online antmaze); frozen, the
    /// encoders, prior and dynamics still adapt to the online states, in its skill space.
    pub freeze_policy: bool,
    pub threads: usize,
    /// Episodes whose EM steps may wait while the learner catches up; episodes beyond that get
    /// none (counted in the statistics), so the model never trails the data without bound.
    pub max_update_backlog: usize,
    /// Inputs of the EM steps' matrix products: f32, or bf16 with f32 sums on AMX tiles or
    /// AVX512-BF16.
    pub matmul: MatmulPrecision,
}

impl Default for LearnerSection {
    /// The paper's online finetuning (section 3.3).
    fn default() -> Self {
        LearnerSection {
            replay_capacity: 5000,
            em_steps_per_episode: 10,
            lr_e: 1e-6,
            lr_m: 1e-6,
            online_fraction: 0.2,
            batch_size: 0,
            checkpoint_every: 10,
            snapshot_every: 0,
            freeze_score: true,
            freeze_policy: false,
            threads: 1,
            max_update_backlog: 8,
            matmul: MatmulPrecision::F32,
        }
    }
}

impl LearnerSection {
    pub fn validate(&self, src: &str) -> Result<()> {
        if !(0.0..=1.0).contains(&self.online_fraction) {
            bail!("{src}: [learner] online_fraction must lie in [0, 1], not {}", self.online_fraction);
        }
        if self.replay_capacity == 0 || self.checkpoint_every == 0 {
            bail!("{src}: [learner] replay_capacity and checkpoint_every must be positive");
        }
        if self.replay_capacity > 10_000_000 || self.batch_size > 1 << 16 || self.em_steps_per_episode > 100_000 {
            bail!("{src}: [learner] replay_capacity (at most 10000000), batch_size (at most 65536) or em_steps_per_episode (at most 100000) is out of range");
        }
        for (name, v) in [("lr_e", self.lr_e), ("lr_m", self.lr_m)] {
            if !(0.0..1.0).contains(&v) {
                bail!("{src}: [learner] {name} must be in [0, 1), got {v}");
            }
        }
        salt_shared::checked_threads(self.threads).map_err(|e| anyhow!("{src}: [learner] threads: {e}"))?;
        if self.matmul == MatmulPrecision::Bf16 {
            amx::check_available().map_err(|e| anyhow!("{src}: [learner] matmul = \"bf16\": {e}"))?;
        }
        Ok(())
    }

    /// The parameter ranges that online EM steps leave unchanged.
    pub fn frozen_blocks(&self, model: &SaltModel) -> Vec<Range<usize>> {
        let mut frozen = Vec::new();
        if self.freeze_score {
            frozen.push(model.score.block.clone());
        }
        if self.freeze_policy {
            frozen.push(model.policy.block.clone());
        }
        frozen
    }
}

/// The online checkpoint of a run (restarts resume from it).
pub fn online_checkpoint(dir: &Path) -> PathBuf {
    dir.join("online.safetensors")
}

/// How far an online run has come, as its checkpoint records it (written every
/// `[learner] checkpoint_every` episodes and at a stop, so exact after a clean stop): the
/// episodes stored whole, the online EM steps and the last weights version published.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct OnlineProgress {
    pub episodes: u64,
    pub em_steps: u64,
    pub weights_version: u64,
}

impl OnlineProgress {
    const EPISODES: &str = "online_episodes";
    const EM_STEPS: &str = "online_em_steps";
    const WEIGHTS_VERSION: &str = "weights_version";

    fn record(&self, info: &mut std::collections::HashMap<String, String>) {
        info.insert(Self::EPISODES.into(), self.episodes.to_string());
        info.insert(Self::EM_STEPS.into(), self.em_steps.to_string());
        info.insert(Self::WEIGHTS_VERSION.into(), self.weights_version.to_string());
    }

    /// What a checkpoint's `info` (read from `src`) records; None for one no online run wrote
    /// (the offline checkpoint a run starts from).
    pub fn of(info: &std::collections::HashMap<String, String>, src: &Path) -> Result<Option<Self>> {
        if !info.contains_key(Self::EPISODES) {
            return Ok(None);
        }
        let read = |key: &str| -> Result<u64> {
            let v = info.get(key).map_or("", String::as_str);
            v.parse().map_err(|_| anyhow!("{}: {key} is '{v}', not a count", src.display()))
        };
        Ok(Some(OnlineProgress { episodes: read(Self::EPISODES)?, em_steps: read(Self::EM_STEPS)?, weights_version: read(Self::WEIGHTS_VERSION)? }))
    }

    /// What the online checkpoint in run folder `dir` records; None where the run has written
    /// none yet.
    pub fn read(dir: &Path) -> Result<Option<Self>> {
        let path = online_checkpoint(dir);
        if !path.exists() {
            return Ok(None);
        }
        let ck = Checkpoint::load(&path)?;
        Self::of(&ck.state.info, &path)?
            .map(Some)
            .ok_or_else(|| anyhow!("{}: not an online checkpoint (it records no {})", path.display(), Self::EPISODES))
    }
}

/// Where the weights after `episodes` collected episodes are kept (`[learner] snapshot_every`).
pub fn snapshot_path(dir: &Path, episodes: u64) -> PathBuf {
    dir.join("snapshots").join(format!("online-ep{episodes:05}.safetensors"))
}

fn version_file(dir: &Path) -> PathBuf {
    dir.join("weights_version")
}

/// The last weights version a run published (0 for a new run). A file that holds no number is
/// an error naming it: counting again from 0 would give other weights the versions that the
/// run's episode records and statistics already name.
fn last_version(path: &Path) -> Result<u64> {
    match std::fs::read_to_string(path) {
        Ok(s) => s.trim().parse().map_err(|e| anyhow!("{}: not a weights version ({e}): {:?}", path.display(), s.trim())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(anyhow!("cannot read {}: {e}", path.display())),
    }
}

/// Everything the learner needs before it touches shared memory; also what `salt up` checks
/// before starting anything.
pub struct LearnerSetup {
    pub run: RunSection,
    pub cfg: LearnerSection,
    pub ck: Checkpoint,
    pub resumed: bool,
    pub ds: Dataset,
    /// The dataset's K*H-step windows (cut here, so that a dataset too short for one fails the
    /// pre-start checks instead of every learner start).
    pub windows: Windows,
}

pub fn prepare(run_file: &Path, known_sections: &[&str]) -> Result<LearnerSetup> {
    let src = run_file.display().to_string();
    let run = run_section(run_file, known_sections)?;
    let cfg: LearnerSection = section(run_file, "learner")?;
    cfg.validate(&src)?;
    let online = online_checkpoint(&run.dir());
    let resumed = online.exists();
    let ck = Checkpoint::load(if resumed { &online } else { &run.checkpoint })?;
    let (ds, _) = Dataset::read(&run.dataset)?;
    let m = &ck.config.model;
    if ds.obs_dim != m.obs_dim || ds.act_dim != m.act_dim {
        bail!(
            "dataset {}: observations of {} and actions of {} dims, but checkpoint {} was trained on {} and {}",
            run.dataset.display(),
            ds.obs_dim,
            ds.act_dim,
            run.checkpoint.display(),
            m.obs_dim,
            m.act_dim
        );
    }
    let windows = Windows::cut(&ds, m, ck.config.train.window_stride, 0.0, run.seed, &run.dataset.display().to_string())?;
    Ok(LearnerSetup { run, cfg, ck, resumed, ds, windows })
}

type ChunkSubscriber = iceoryx2::port::subscriber::Subscriber<Svc, [f32], ChunkHeader>;
type AckPublisher = iceoryx2::port::publisher::Publisher<Svc, ChunkAck, ()>;
type WeightsPublisher = iceoryx2::port::publisher::Publisher<Svc, [f32], WeightsHeader>;
type StatsPublisher = iceoryx2::port::publisher::Publisher<Svc, ReplayStats, ()>;

/// The learner's state and ports; `run_learner` drives its steps: `drain` (store and acknowledge
/// chunks), `update` (the EM steps of one collected episode), `publish` (weights), `snapshot`
/// and `checkpoint`.
struct OnlineLearner<'a> {
    incarnation: u32,
    dir: PathBuf,
    cfg: LearnerSection,
    /// The checkpoint the run started (or resumed) from: config, normalisation, training state.
    base: &'a Checkpoint,
    window: usize,
    trainer: Trainer,
    frozen: Vec<Range<usize>>,
    batch_size: usize,
    replay: Replay,
    offline: Offline<'a>,
    rng: rand_chacha::ChaCha8Rng,
    chunks: ChunkSubscriber,
    acks: AckPublisher,
    weights: WeightsPublisher,
    stats_pub: StatsPublisher,
    /// Weights versions only grow, over restarts too (the version file keeps the last).
    version: u64,
    em_steps: u64,
    publish_us: Vec<f32>,
    pending_episodes: usize,
    last_stats: Instant,
    last_loss: f32,
    since_checkpoint: u64,
    snapshot_bucket: u64,
    rejected: u64,
    skipped_updates: u64,
}

impl OnlineLearner<'_> {
    /// Store, then acknowledge, every chunk waiting in the subscriber.
    fn drain(&mut self) -> Result<()> {
        let m = &self.base.config.model;
        while let Some(sample) = self.chunks.receive().map_err(ipc_error("receiving chunks"))? {
            let h = *sample.user_header();
            if h.len as usize != self.window
                || h.obs_dim as usize != m.obs_dim
                || h.act_dim as usize != m.act_dim
                || sample.payload().len() != h.payload_len()
            {
                self.rejected += 1;
                eprintln!(
                    "learner: dropped a malformed chunk from worker {} (len {}, dims {}x{}, {} floats)",
                    h.worker,
                    h.len,
                    h.obs_dim,
                    h.act_dim,
                    sample.payload().len()
                );
                continue;
            }
            if self.replay.insert(h, sample.payload())? == Insert::Stored && h.episode_end != 0 {
                self.pending_episodes += 1;
            }
            let _ = self.acks.send_copy(ChunkAck { worker: h.worker, incarnation: h.incarnation, seq: h.seq });
        }
        Ok(())
    }

    /// The EM steps owed to one collected episode, draining chunks between steps. Episodes
    /// beyond `max_update_backlog` get none (counted as skipped).
    fn update(&mut self, stop: &AtomicBool) -> Result<()> {
        if self.pending_episodes > self.cfg.max_update_backlog {
            self.skipped_updates += (self.pending_episodes - self.cfg.max_update_backlog) as u64;
            self.pending_episodes = self.cfg.max_update_backlog;
        }
        self.pending_episodes -= 1;
        let clip = self.base.config.train.grad_clip;
        for _ in 0..self.cfg.em_steps_per_episode {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let batch = mixed_batch(&self.offline, &self.replay, self.batch_size, self.cfg.online_fraction, &mut self.rng);
            let st = self.trainer.em_step(&batch, self.cfg.lr_e, self.cfg.lr_m, clip, &self.frozen);
            if st.diverged(&self.trainer.params) {
                return Err(st.divergence_error(&format!("online EM step {}", self.em_steps), &online_checkpoint(&self.dir)));
            }
            self.last_loss = st.m_terms.loss() as f32;
            self.em_steps += 1;
            self.drain()?;
            self.send_stats(false);
        }
        Ok(())
    }

    fn publish(&mut self) -> Result<()> {
        self.version += 1;
        let t0 = Instant::now();
        let params = &self.trainer.params;
        let mut sample = self.weights.loan_slice_uninit(params.len()).map_err(ipc_error("cannot loan a weights sample"))?;
        *sample.user_header_mut() =
            WeightsHeader { version: self.version, num_params: params.len() as u64, published_unix_us: unix_us(), em_steps: self.em_steps };
        sample.write_from_slice(params).send().map_err(ipc_error("cannot publish weights"))?;
        self.publish_us.push(t0.elapsed().as_secs_f32() * 1e6);
        // Replaced whole: a kill between truncating the file and writing it would leave it
        // empty, and the next incarnation would count the versions again from 0.
        salt_shared::replace_file(&version_file(&self.dir), self.version.to_string())
    }

    fn checkpoint_of(&self, with_adam: bool) -> Checkpoint {
        let ck = self.base;
        let mut state = TrainState { epoch: ck.state.epoch, step: self.trainer.step, adam_steps: vec![], info: ck.state.info.clone() };
        OnlineProgress { episodes: self.replay.episodes, em_steps: self.em_steps, weights_version: self.version }.record(&mut state.info);
        Checkpoint {
            config: ck.config.clone(),
            norm: ck.norm.clone(),
            params: self.trainer.params.clone(),
            adam: with_adam.then(|| self.trainer.adam.clone()),
            state,
        }
    }

    /// The online checkpoint (weights and Adam moments), then the replay compacted.
    fn checkpoint(&mut self) -> Result<()> {
        self.checkpoint_of(true).save(&online_checkpoint(&self.dir))?;
        self.since_checkpoint = 0;
        self.replay.compact()
    }

    /// A weights-only snapshot (for evaluation) each `snapshot_every` collected episodes.
    fn snapshot(&mut self) -> Result<()> {
        if let Some(bucket) = self.replay.episodes.checked_div(self.cfg.snapshot_every).filter(|&b| b > self.snapshot_bucket) {
            self.snapshot_bucket = bucket;
            let path = snapshot_path(&self.dir, self.replay.episodes);
            std::fs::create_dir_all(path.parent().expect("snapshot paths have a folder"))
                .with_context(|| format!("cannot create {}", path.display()))?;
            self.checkpoint_of(false).save(&path)?;
        }
        Ok(())
    }

    /// The replay statistics, at most four times a second unless `now`.
    fn send_stats(&mut self, now: bool) {
        if now || self.last_stats.elapsed() >= Duration::from_millis(250) {
            let s =
                stats(&self.replay, &self.cfg, self.incarnation, self.em_steps, self.version, self.last_loss, &self.publish_us, self.skipped_updates);
            let _ = self.stats_pub.send_copy(s);
            self.last_stats = Instant::now();
        }
    }
}

pub fn run_learner(run_file: &Path, known_sections: &[&str], incarnation: u32, stop: &AtomicBool) -> Result<()> {
    let LearnerSetup { run, cfg, ck, resumed, ds, windows } = prepare(run_file, known_sections)?;
    let dir = run.dir();
    let mcfg = ck.config.model.clone();
    let n_params = SaltModel::new(&mcfg).num_params();
    check_shm(shm_estimate_bytes(&mcfg, n_params))?;
    let replay = Replay::open(&dir, cfg.replay_capacity)?;
    let source = if resumed { online_checkpoint(&dir) } else { run.checkpoint.clone() };
    // The offline checkpoint a run starts from records no progress.
    let progress = OnlineProgress::of(&ck.state.info, &source)?.unwrap_or_default();
    let collected = progress.episodes;
    if resumed && replay.episodes < collected {
        // Deleted or older replay files: training goes on, but not silently on less data.
        eprintln!(
            "learner[{incarnation}]: WARNING: {} records {collected} collected episodes but the replay files in {} hold {}; the missing ones are lost",
            online_checkpoint(&dir).display(),
            dir.display(),
            replay.episodes
        );
    }
    eprintln!(
        "learner[{incarnation}]: {} from {}, replay {} chunks ({} stored ever, {} episodes)",
        if resumed { "resumed" } else { "starting" },
        source.display(),
        replay.len(),
        replay.stored(),
        replay.episodes
    );

    let svc = RunServices::open(&run.name, &format!("learner-{incarnation}"))?;
    let chunk_service = svc.chunks()?;
    let chunks = chunk_service.subscriber_builder().buffer_size(CHUNK_BUFFER).create().map_err(ipc_error("chunk subscriber"))?;
    let chunk_event = svc.event("chunks")?;
    let listener = chunk_event.listener_builder().create().map_err(ipc_error("chunk listener"))?;
    let acks = svc.acks()?.publisher_builder().create().map_err(ipc_error("ack publisher"))?;
    let weights_service = svc.weights()?;
    let weights =
        weights_service.publisher_builder().initial_max_slice_len(n_params).max_loaned_samples(1).create().map_err(ipc_error("weights publisher"))?;
    let stats_pub = svc.stats()?.publisher_builder().create().map_err(ipc_error("stats publisher"))?;

    amx::set_matmul_precision(cfg.matmul).map_err(anyhow::Error::msg)?;
    let trainer = Trainer::resume(&ck, cfg.threads, ck.config.train.seed ^ 0x0_1e4)?;
    let frozen = cfg.frozen_blocks(&trainer.model);
    let mut l = OnlineLearner {
        incarnation,
        window: mcfg.window(),
        batch_size: if cfg.batch_size > 0 { cfg.batch_size } else { ck.config.train.batch_size },
        frozen,
        trainer,
        version: last_version(&version_file(&dir))?,
        em_steps: progress.em_steps,
        rng: rand_chacha::ChaCha8Rng::seed_from_u64(run.seed ^ (incarnation as u64) << 32 ^ replay.stored()),
        snapshot_bucket: replay.episodes.checked_div(cfg.snapshot_every).unwrap_or(0),
        offline: Offline { ds: &ds, windows: &windows, norm: &ck.norm, cfg: &mcfg },
        replay,
        chunks,
        acks,
        weights,
        stats_pub,
        publish_us: Vec::new(),
        pending_episodes: 0,
        last_stats: Instant::now() - Duration::from_secs(1),
        last_loss: f32::NAN,
        since_checkpoint: 0,
        rejected: 0,
        skipped_updates: 0,
        base: &ck,
        dir,
        cfg,
    };
    l.publish()?;
    while !stop.load(Ordering::Relaxed) {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        // A subscriber that connected since the last publish (a new or restarted planner or
        // worker) gets the latest weights from the history only when the publisher looks.
        let _ = l.weights.update_connections();
        l.drain()?;
        while l.pending_episodes > 0 && !stop.load(Ordering::Relaxed) {
            l.update(stop)?;
            l.publish()?;
            l.snapshot()?;
            l.since_checkpoint += 1;
            if l.since_checkpoint >= l.cfg.checkpoint_every {
                l.checkpoint()?;
            }
        }
        l.send_stats(false);
    }
    l.checkpoint()?;
    l.send_stats(true);
    eprintln!(
        "learner[{incarnation}]: stopped after {} EM steps; {} chunks stored, {} rejected; checkpoint {}",
        l.em_steps,
        l.replay.stored(),
        l.rejected,
        online_checkpoint(&l.dir).display()
    );
    Ok(())
}

/// The offline half of the data, normalised as the checkpoint says.
struct Offline<'a> {
    ds: &'a Dataset,
    windows: &'a Windows,
    norm: &'a Normalizer,
    cfg: &'a ModelConfig,
}

/// `round(B * online_fraction)` chunks from the replay (none while it is empty), the rest
/// offline windows; both become rows through the same `fill_window`.
fn mixed_batch(off: &Offline, replay: &Replay, b: usize, online_fraction: f64, rng: &mut impl rand::Rng) -> Batch {
    let n_online = if replay.is_empty() { 0 } else { ((b as f64 * online_fraction).round() as usize).min(b) };
    let mut batch = Batch::zeros(off.cfg, b);
    for (bi, s) in off.windows.sample(rng, b - n_online).into_iter().enumerate() {
        off.windows.fill_row(off.ds, off.norm, off.cfg, s, &mut batch, bi);
    }
    for (i, c) in replay.sample(rng, n_online).into_iter().enumerate() {
        fill_window(off.norm, off.cfg, c.observations(), c.actions(), &c.header.goal, &mut batch, b - n_online + i);
    }
    batch
}

/// Mean of the finite values (NaN if there are none: episodes restored from an older log).
fn mean_finite(v: impl Iterator<Item = f32>) -> f32 {
    let (sum, n) = v.filter(|x| x.is_finite()).fold((0.0f64, 0usize), |(s, n), x| (s + x as f64, n + 1));
    if n == 0 {
        f32::NAN
    } else {
        (sum / n as f64) as f32
    }
}

#[allow(clippy::too_many_arguments)]
fn stats(
    replay: &Replay,
    cfg: &LearnerSection,
    incarnation: u32,
    em_steps: u64,
    version: u64,
    last_loss: f32,
    publish_us: &[f32],
    skipped_updates: u64,
) -> ReplayStats {
    let mut s = ReplayStats {
        size: replay.len() as u64,
        capacity: replay.capacity as u64,
        chunks_stored: replay.stored(),
        duplicates_dropped: replay.duplicates,
        episodes: replay.episodes,
        oldest_episode: replay.oldest_episode(),
        newest_episode: replay.episodes,
        env_steps: replay.env_steps,
        em_steps,
        weights_version: version,
        online_fraction: if replay.is_empty() { 0.0 } else { cfg.online_fraction as f32 },
        recent_episodes: replay.recent.len() as u32,
        recent_success_rate: replay.recent.iter().filter(|e| e.success).count() as f32 / replay.recent.len().max(1) as f32,
        // (+ 0.0: an empty f32 sum is -0.0)
        recent_mean_return: replay.recent.iter().map(|e| e.ret).sum::<f32>() / replay.recent.len().max(1) as f32 + 0.0,
        recent_mean_final_distance: mean_finite(replay.recent.iter().map(|e| e.final_distance)),
        last_loss,
        learner_incarnation: incarnation,
        weights_publish_us: if publish_us.is_empty() { 0.0 } else { median(publish_us.iter().map(|&u| u as f64).collect()) as f32 },
        skipped_updates,
        ..Default::default()
    };
    for (i, (w, c)) in replay.per_worker.iter().take(MAX_WORKERS).enumerate() {
        s.worker_ids[i] = *w;
        s.worker_chunks[i] = c.chunks;
        s.worker_weights_version[i] = c.worker_weights_version;
        s.planner_weights_version[i] = c.planner_weights_version;
        s.workers = i as u32 + 1;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use salt_shared::ipc::ChunkHeader;
    use salt_shared::salt::SaltConfig;

    /// The versions a run has published: none yet is 0, a number is read back, and a file that
    /// holds no number is an error that names it (not a silent restart from 0).
    #[test]
    fn last_version_reads_the_file_and_refuses_a_damaged_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = version_file(dir.path());
        assert_eq!(last_version(&path).unwrap(), 0);
        std::fs::write(&path, "41\n").unwrap();
        assert_eq!(last_version(&path).unwrap(), 41);
        std::fs::write(&path, "").unwrap();
        let e = format!("{:#}", last_version(&path).unwrap_err());
        assert!(e.contains("weights_version") && e.contains("not a weights version"), "{e}");
    }

    /// The progress keys the learner writes into its checkpoint read back as written; a damaged
    /// or missing count is refused by name, not read as 0.
    #[test]
    fn online_progress_is_read_back_as_written_and_a_damaged_count_is_refused() {
        let src = Path::new("run/online.safetensors");
        let mut info = std::collections::HashMap::from([("env".to_string(), "antmaze-medium".to_string())]);
        assert_eq!(OnlineProgress::of(&info, src).unwrap(), None, "an offline checkpoint records no progress");
        let p = OnlineProgress { episodes: 171, em_steps: 1687, weights_version: 174 };
        p.record(&mut info);
        assert_eq!(OnlineProgress::of(&info, src).unwrap(), Some(p));
        info.insert("online_em_steps".into(), "many".into());
        let e = OnlineProgress::of(&info, src).unwrap_err().to_string();
        assert!(e.contains("run/online.safetensors") && e.contains("online_em_steps is 'many'"), "{e}");
        info.remove("weights_version");
        info.insert("online_em_steps".into(), "3".into());
        assert!(OnlineProgress::of(&info, src).is_err(), "a count missing beside the others");
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(OnlineProgress::read(dir.path()).unwrap(), None, "no checkpoint yet");
    }

    /// `[learner] matmul`: f32 by default; bf16 passes the check only where a bf16 engine exists,
    /// and an unknown precision is a parse error naming the key's values.
    #[test]
    fn the_learner_precision_is_checked_before_the_run_starts() {
        assert_eq!(LearnerSection::default().matmul, MatmulPrecision::F32);
        let bf16: LearnerSection = toml::from_str("matmul = \"bf16\"").unwrap();
        match (amx::check_available(), bf16.validate("run.toml")) {
            (Ok(()), r) => r.unwrap(),
            (Err(_), r) => {
                let e = format!("{:#}", r.unwrap_err());
                assert!(e.contains("run.toml: [learner] matmul = \"bf16\"") && e.contains("AMX"), "{e}");
            }
        }
        let err = toml::from_str::<LearnerSection>("matmul = \"fp8\"").unwrap_err().to_string();
        assert!(err.contains("fp8") && err.contains("bf16"), "{err}");
    }

    #[test]
    fn learner_sections_out_of_range_are_refused() {
        assert!(LearnerSection::default().validate("run.toml").is_ok());
        for bad in [
            LearnerSection { batch_size: 1_000_000_000, ..Default::default() },
            LearnerSection { lr_e: f32::NAN, ..Default::default() },
            LearnerSection { threads: 1_000_000, ..Default::default() },
            LearnerSection { replay_capacity: usize::MAX, ..Default::default() },
        ] {
            let e = bad.validate("run.toml").unwrap_err().to_string();
            assert!(e.starts_with("run.toml: [learner]"), "{e}");
        }
    }

    #[test]
    fn batches_mix_offline_windows_and_online_chunks() {
        let mut cfg = SaltConfig::preset("tiny").unwrap();
        cfg.model.obs_dim = 4;
        cfg.model.act_dim = 2;
        let m = cfg.model.clone();
        let t = m.window();
        // One offline episode whose observations are all 1, one online chunk of all 5.
        let mut ds = Dataset::new(4, 2, 2, 2);
        let n = 3 * t;
        ds.observations = vec![1.0; n * 4];
        ds.actions = vec![0.1; n * 2];
        ds.rewards = vec![0.0; n];
        ds.terminals = vec![false; n];
        ds.timeouts = (0..n).map(|i| i == n - 1).collect();
        let windows = Windows::cut(&ds, &m, 10, 0.0, 0, "test").unwrap();
        let norm = Normalizer::identity(4, 2);
        let dir = tempfile::tempdir().unwrap();
        let mut replay = Replay::open(dir.path(), 10).unwrap();
        let off = Offline { ds: &ds, windows: &windows, norm: &norm, cfg: &m };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let row = |b: &Batch, i: usize| b.obs[i * (t + 1) * 4];
        let only_offline = mixed_batch(&off, &replay, 10, 0.2, &mut rng);
        assert!((0..10).all(|i| row(&only_offline, i) == 1.0), "an empty replay gives offline rows only");
        let h = ChunkHeader { len: t as u32, obs_dim: 4, act_dim: 2, goal: [3.0, 4.0], ..Default::default() };
        let data: Vec<f32> = (0..h.payload_len()).map(|i| if i < (t + 1) * 4 { 5.0 } else { 0.2 }).collect();
        replay.insert(h, &data).unwrap();
        let b = mixed_batch(&off, &replay, 10, 0.2, &mut rng);
        let rows: Vec<f32> = (0..10).map(|i| row(&b, i)).collect();
        assert_eq!(rows, [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 5.0, 5.0], "8 offline rows, then 2 online");
        assert_eq!(&b.goal[16..18], &[3.0, 4.0]);
        // Score target of an online row: minus the distance from (5, 5) to the goal (3, 4).
        assert!((b.score[8 * m.segments] + 5f32.sqrt()).abs() < 1e-5);
    }

    #[test]
    fn frozen_blocks_stay_fixed_while_the_rest_learns() {
        let mut cfg = SaltConfig::preset("tiny").unwrap();
        cfg.model.obs_dim = 4;
        cfg.model.act_dim = 2;
        let model = SaltModel::new(&cfg.model);
        let params = model.layout.init(3);
        let learner = LearnerSection { freeze_policy: true, ..LearnerSection::default() };
        let frozen = learner.frozen_blocks(&model);
        let (score, policy, prior) = (model.score.block.clone(), model.policy.block.clone(), model.prior.block.clone());
        assert_eq!(frozen, vec![score.clone(), policy.clone()]);
        assert_eq!(LearnerSection::default().frozen_blocks(&model), vec![score.clone()], "the default freezes the score model only");
        let mut tr = Trainer::new(model, params.clone(), 1, 0).unwrap();
        let batch = crate::bench::synthetic_batch(&cfg, 1);
        for _ in 0..2 {
            tr.em_step(&batch, 1e-3, 1e-3, 1.0, &frozen);
        }
        assert_eq!(tr.params[score.clone()], params[score]);
        assert_eq!(tr.params[policy.clone()], params[policy]);
        assert_ne!(tr.params[prior.clone()], params[prior], "unfrozen blocks move");
        let enc = tr.model.encoder_params.clone();
        assert_ne!(tr.params[enc.clone()], params[enc], "the encoders move");
    }
}
