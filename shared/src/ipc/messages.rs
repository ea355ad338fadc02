//! Every message that crosses a process boundary, defined once. All are `#[repr(C)]` plain data
//! with an explicit iceoryx2 type name, so every process agrees on their identity (the name plus
//! size and alignment). Variable-length data (chunks, weights, states, skills) travels as `[f32]`
//! slice payloads; these structs are their user headers. The ones a bridge carries between hosts
//! are also `bytemuck::Pod` (no padding, every bit pattern valid), so their bytes are their wire
//! form (`salt_bridge::wire`).

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

/// At most this many sim workers per run: the services' port limits are sized from it.
pub const MAX_WORKERS: usize = 16;
/// At most this many environments per sim worker (outstanding skill requests per client).
pub const MAX_ENVS_PER_WORKER: usize = 16;

/// Skill request (worker -> planner). Payload: the abstract state S_k (`state_dim` floats, the
/// filter's posterior mean: the summary of the observation history) then the normalised goal.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, Pod, Zeroable)]
#[type_name("salt::SkillRequestHeader")]
#[repr(C)]
pub struct SkillRequestHeader {
    pub worker: u32,
    pub env_slot: u32,
    /// Seeds the planner's CEM for this decision (reproducible per worker, episode and step).
    pub seed: u64,
}

/// Skill response (planner -> worker). Payload: the first skill z_0 of the plan (`skill_dim`).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, Pod, Zeroable)]
#[type_name("salt::SkillResponseHeader")]
#[repr(C)]
pub struct SkillResponseHeader {
    pub env_slot: u32,
    /// Requests planned together in the batch this one was part of.
    pub batch_size: u32,
    /// Version of the weights the plan was made with.
    pub weights_version: u64,
    /// Predicted score of the plan's mean and the CEM compute time for the whole batch.
    pub plan_score: f32,
    pub compute_us: u32,
}

/// A trajectory chunk (worker -> learner): `len + 1` observations then `len` actions, raw
/// (unnormalised), as one `[f32]` payload. Chunks of an episode overlap by `len - stride` steps.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("salt::ChunkHeader")]
#[repr(C)]
pub struct ChunkHeader {
    pub worker: u32,
    /// Restart count of the worker: (worker, incarnation, seq) identifies a chunk for ever.
    pub incarnation: u32,
    pub seq: u64,
    pub episode: u64,
    pub len: u32,
    pub obs_dim: u32,
    pub act_dim: u32,
    /// 1 on the last chunk of an episode: the episode summary fields below are then valid.
    pub episode_end: u32,
    pub goal: [f32; 2],
    pub episode_return: f32,
    pub episode_success: u32,
    pub episode_steps: u32,
    /// Weights versions in use at the worker and at the planner (last response) when sent.
    pub worker_weights_version: u32,
    pub planner_weights_version: u64,
    /// Distance from the agent to the goal when the episode ended (with `episode_end`).
    pub episode_final_distance: f32,
    pub _pad: u32,
}

impl ChunkHeader {
    /// Floats of observations and actions the header implies; `usize::MAX` where a damaged
    /// header's dimensions would overflow it, so that no payload matches.
    pub fn payload_len(&self) -> usize {
        let (len, obs, act) = (self.len as u128, self.obs_dim as u128, self.act_dim as u128);
        usize::try_from((len + 1) * obs + len * act).unwrap_or(usize::MAX)
    }
}

/// The learner has stored a chunk durably (appended to the replay log): the worker may forget it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, Pod, Zeroable)]
#[type_name("salt::ChunkAck")]
#[repr(C)]
pub struct ChunkAck {
    pub worker: u32,
    pub incarnation: u32,
    pub seq: u64,
}

/// Header of a weights sample (learner -> planner, workers). Payload: the flat parameter buffer.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, Pod, Zeroable)]
#[type_name("salt::WeightsHeader")]
#[repr(C)]
pub struct WeightsHeader {
    pub version: u64,
    pub num_params: u64,
    /// When the learner loaned the sample (µs since the Unix epoch): publish latency.
    pub published_unix_us: u64,
    pub em_steps: u64,
}

/// Replay-buffer statistics (learner -> supervisor, `salt stats`), published a few times a second.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("salt::ReplayStats")]
#[repr(C)]
pub struct ReplayStats {
    pub size: u64,
    pub capacity: u64,
    /// Unique chunks ever stored (acknowledged), over the learner's restarts.
    pub chunks_stored: u64,
    pub duplicates_dropped: u64,
    pub episodes: u64,
    pub oldest_episode: u64,
    pub newest_episode: u64,
    pub env_steps: u64,
    pub em_steps: u64,
    pub weights_version: u64,
    /// Fraction of each batch drawn from the online buffer (configured; 0 until it has data).
    pub online_fraction: f32,
    /// Over the most recent episodes (up to `RECENT_EPISODES`).
    pub recent_episodes: u32,
    pub recent_success_rate: f32,
    pub recent_mean_return: f32,
    /// Last EM step's -ELBO per window on the mixed batch.
    pub last_loss: f32,
    pub learner_incarnation: u32,
    pub workers: u32,
    pub worker_ids: [u32; MAX_WORKERS],
    pub worker_chunks: [u64; MAX_WORKERS],
    pub worker_weights_version: [u64; MAX_WORKERS],
    pub planner_weights_version: [u64; MAX_WORKERS],
    /// Episodes that got no EM steps because the learner was more than its backlog behind.
    pub skipped_updates: u64,
    /// Median µs from loaning a weights sample to having sent it (copy included).
    pub weights_publish_us: f32,
    /// Mean distance to the goal at the end of the recent episodes (NaN if none reports it).
    pub recent_mean_final_distance: f32,
}

impl ReplayStats {
    /// `recent_mean_final_distance`, or None if no recent episode reports one.
    pub fn recent_final_distance(&self) -> Option<f32> {
        self.recent_mean_final_distance.is_finite().then_some(self.recent_mean_final_distance)
    }
}

pub const RECENT_EPISODES: usize = 100;

impl Default for ReplayStats {
    fn default() -> Self {
        ReplayStats {
            size: 0,
            capacity: 0,
            chunks_stored: 0,
            duplicates_dropped: 0,
            episodes: 0,
            oldest_episode: 0,
            newest_episode: 0,
            env_steps: 0,
            em_steps: 0,
            weights_version: 0,
            online_fraction: 0.0,
            recent_episodes: 0,
            recent_success_rate: 0.0,
            recent_mean_return: 0.0,
            last_loss: 0.0,
            learner_incarnation: 0,
            workers: 0,
            worker_ids: [0; MAX_WORKERS],
            worker_chunks: [0; MAX_WORKERS],
            worker_weights_version: [0; MAX_WORKERS],
            planner_weights_version: [0; MAX_WORKERS],
            skipped_updates: 0,
            weights_publish_us: 0.0,
            recent_mean_final_distance: f32::NAN,
        }
    }
}

/// Which process a telemetry sample comes from.
pub const ROLE_WORKER: u32 = 1;
pub const ROLE_PLANNER: u32 = 2;
pub const ROLE_BRIDGE: u32 = 3;

/// Cumulative counters a worker or the planner publishes about once a second (-> supervisor,
/// `salt bench pipeline`). Times are in microseconds.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, Pod, Zeroable)]
#[type_name("salt::Telemetry")]
#[repr(C)]
pub struct Telemetry {
    pub role: u32,
    pub id: u32,
    pub pid: u32,
    pub envs: u32,
    pub env_steps: u64,
    pub episodes: u64,
    /// MuJoCo stepping (the work the pipeline exists to feed).
    pub sim_us: u64,
    /// Inside iceoryx2 calls and the copies into/out of samples (not waiting for the planner).
    pub ipc_us: u64,
    /// Waiting for skill responses (the planner's compute as seen by the worker).
    pub wait_us: u64,
    /// Policy and filter forward passes.
    pub policy_us: u64,
    pub requests: u64,
    /// Worker: planning rounds (every H steps all its environments ask at once).
    pub decisions: u64,
    /// Planner: CEM compute and batches served.
    pub plan_us: u64,
    pub batches: u64,
    pub weights_version: u64,
    pub chunks_sent: u64,
    pub chunks_resent: u64,
    pub chunks_unacked: u64,
    /// Worker: time spent waiting for acknowledgements before starting an episode (its outbox was full).
    pub outbox_wait_us: u64,
}

impl Telemetry {
    fn counters_mut(&mut self) -> [&mut u64; 14] {
        [
            &mut self.env_steps,
            &mut self.episodes,
            &mut self.sim_us,
            &mut self.ipc_us,
            &mut self.wait_us,
            &mut self.policy_us,
            &mut self.requests,
            &mut self.decisions,
            &mut self.plan_us,
            &mut self.batches,
            &mut self.chunks_sent,
            &mut self.chunks_resent,
            &mut self.chunks_unacked,
            &mut self.outbox_wait_us,
        ]
    }

    /// Add another process's counters (totals over workers).
    pub fn add(&mut self, other: &Telemetry) {
        let mut o = *other;
        for (a, b) in self.counters_mut().into_iter().zip(o.counters_mut()) {
            *a += *b;
        }
    }

    /// What accumulated since `earlier` (saturating: a restarted process counts from zero).
    pub fn since(&self, earlier: &Telemetry) -> Telemetry {
        let (mut d, mut e) = (*self, *earlier);
        for (a, b) in d.counters_mut().into_iter().zip(e.counters_mut()) {
            *a = a.saturating_sub(*b);
        }
        d
    }
}

/// Bytes of a host's name in the messages that carry one (longer names are cut).
pub const HOST_NAME_BYTES: usize = 32;

/// A host name as message bytes: at most `HOST_NAME_BYTES`, zero-padded.
pub fn host_name_bytes(name: &str) -> [u8; HOST_NAME_BYTES] {
    let mut b = [0u8; HOST_NAME_BYTES];
    let mut n = name.len().min(HOST_NAME_BYTES);
    while !name.is_char_boundary(n) {
        n -= 1;
    }
    b[..n].copy_from_slice(&name.as_bytes()[..n]);
    b
}

/// The host name in message bytes (empty: this host).
pub fn host_name_str(b: &[u8; HOST_NAME_BYTES]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(HOST_NAME_BYTES);
    String::from_utf8_lossy(&b[..end]).into_owned()
}

/// `salt attach-worker` -> supervisor. `reserve_only` = 1: the workers run on another host
/// (asked through the bridge); the supervisor only gives them ids and this session's number.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("salt::AttachRequest")]
#[repr(C)]
pub struct AttachRequest {
    pub workers: u32,
    pub envs_per_worker: u32,
    pub reserve_only: u32,
    pub _pad: u32,
    /// The host the workers run on (zero: the supervisor's own).
    pub host: [u8; HOST_NAME_BYTES],
}

/// Supervisor -> `salt attach-worker`: the ids given to the new workers (`count` of them), or
/// `error` != 0 with nothing started. `session`: the run folder's session, which numbers the
/// workers' chunks.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("salt::AttachResponse")]
#[repr(C)]
pub struct AttachResponse {
    pub count: u32,
    pub error: u32,
    pub ids: [u32; MAX_WORKERS],
    pub session: u64,
}

pub const ATTACH_OK: u32 = 0;
pub const ATTACH_TOO_MANY_WORKERS: u32 = 1;
pub const ATTACH_TOO_MANY_ENVS: u32 = 2;
/// This host's part of the run has no learner: workers are attached on the main host.
pub const ATTACH_NOT_MAIN: u32 = 3;

/// Which end of a bridge (`BridgeCounters::side`).
pub const BRIDGE_MAIN: u32 = 1;
pub const BRIDGE_REMOTE: u32 = 2;

/// What a bridge has carried and dropped since it started (bridge -> supervisor, about once a
/// second; the supervisor passes the main host's on in `RunStatus`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, Pod, Zeroable)]
#[type_name("salt::BridgeCounters")]
#[repr(C)]
pub struct BridgeCounters {
    pub pid: u32,
    pub side: u32,
    pub chunks: u64,
    pub acks: u64,
    pub weights: u64,
    pub telemetry: u64,
    pub skill_requests: u64,
    pub skill_replies: u64,
    /// Skill requests that got no answer in time (their workers ask again).
    pub skill_timeouts: u64,
    /// Workers attached from other hosts through this bridge (main host), or attach
    /// requests refused (binary or model mismatch).
    pub attaches: u64,
    pub attaches_refused: u64,
    /// Peers whose connection was refused for want of the credentials.
    pub refused_peers: u64,
    pub dropped_foreign_run: u64,
    pub dropped_malformed: u64,
}

/// The supervisor's view of its run (supervisor -> `salt stats`, about once a second): where
/// each worker runs, and the main host's bridge.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("salt::RunStatus")]
#[repr(C)]
pub struct RunStatus {
    pub supervisor_pid: u32,
    /// Workers with ids; hosts of each (zero: the supervisor's host).
    pub workers: u32,
    pub worker_ids: [u32; MAX_WORKERS],
    pub worker_hosts: [[u8; HOST_NAME_BYTES]; MAX_WORKERS],
    pub restarts: u64,
    /// 1 when the run has a bridge; its latest counters.
    pub bridge_up: u32,
    pub _pad: u32,
    pub bridge: BridgeCounters,
}

impl Default for RunStatus {
    fn default() -> Self {
        RunStatus {
            supervisor_pid: 0,
            workers: 0,
            worker_ids: [0; MAX_WORKERS],
            worker_hosts: [[0; HOST_NAME_BYTES]; MAX_WORKERS],
            restarts: 0,
            bridge_up: 0,
            _pad: 0,
            bridge: BridgeCounters::default(),
        }
    }
}
