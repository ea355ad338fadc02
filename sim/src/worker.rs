//! A sim worker process of the online pipeline: it owns `envs` MuJoCo environments stepped in
//! lock-step and a copy of the model's weights (for the abstract-state filter and the low-level
//! policy). Every H steps it sends each environment's history summary S_k and goal to the planner
//! and receives a skill; it runs pi_theta for H steps; at the end of an episode it publishes the
//! trajectory as overlapping K*H-step chunks, keeping each until the learner acknowledges it, and
//! records the episode once all of its chunks are acknowledged (`episode_log.rs`).

use crate::episode_log::EpisodeLog;
use crate::outbox::Outbox;
use crate::{EnvConfig, EnvModel, MazeEnv};
use anyhow::{bail, Context, Result};
use salt_shared::ipc::services::{ipc_error, receive_weights, CHUNK_CREDIT};
use salt_shared::ipc::{unix_us, ChunkHeader, RunServices, SkillRequestHeader, Telemetry, MAX_ENVS_PER_WORKER, ROLE_WORKER};
use salt_shared::run::{episodes_dir, run_section, section, EpisodeRecord};
use salt_shared::salt::{Checkpoint, DecisionInputs, MpcActor, SaltModel, SkillSource, Stepped};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorkerSection {
    /// Steps per episode (0: the environment's `max_episode_steps`).
    pub episode_steps: usize,
    /// Offset between consecutive chunks of an episode (chunks are K*H steps long).
    pub chunk_stride: usize,
    /// Publish an unacknowledged chunk again after this long.
    pub resend_after_s: f64,
    /// A new episode starts only while at most this many chunks are unacknowledged: the worker
    /// waits for the learner instead of piling up (or dropping) chunks.
    pub max_unacked: usize,
    /// At shutdown, wait this long at most for the acknowledgement of every chunk.
    pub flush_s: f64,
    /// Ask the planner again if a skill has not come after this long (the planner may have died).
    pub request_timeout_s: f64,
}

impl WorkerSection {
    /// Every field in range; `src` names the run file.
    pub fn validate(&self, src: &str) -> anyhow::Result<()> {
        for (name, v) in [("resend_after_s", self.resend_after_s), ("request_timeout_s", self.request_timeout_s), ("flush_s", self.flush_s)] {
            if !(v.is_finite() && v > 0.0 && v <= 3600.0) {
                anyhow::bail!("{src}: [worker] {name} must be a time in (0, 3600] seconds, got {v}");
            }
        }
        if self.chunk_stride == 0 || self.max_unacked == 0 || self.episode_steps > 1_000_000 {
            anyhow::bail!("{src}: [worker] chunk_stride and max_unacked must be positive and episode_steps at most 1000000");
        }
        Ok(())
    }
}

impl Default for WorkerSection {
    fn default() -> Self {
        WorkerSection { episode_steps: 0, chunk_stride: 10, resend_after_s: 5.0, max_unacked: 8192, flush_s: 10.0, request_timeout_s: 60.0 }
    }
}

/// Adds the time spent in a closure to a counter (µs).
fn timed<T>(acc: &mut u64, f: impl FnOnce() -> T) -> T {
    let t0 = Instant::now();
    let r = f();
    *acc += t0.elapsed().as_micros() as u64;
    r
}

/// `session`: how often the run folder was started before; chunk numbers start at `session << 40`
/// so that the chunks of a resumed run are never taken for ones already stored.
pub fn run_worker(
    run_file: &Path,
    known_sections: &[&str],
    worker: u32,
    incarnation: u32,
    session: u64,
    envs: usize,
    stop: &AtomicBool,
) -> Result<()> {
    let run = run_section(run_file, known_sections)?;
    let cfg: WorkerSection = section(run_file, "worker")?;
    cfg.validate(&run_file.display().to_string())?;
    if envs == 0 || envs > MAX_ENVS_PER_WORKER {
        bail!("a worker runs 1 to {MAX_ENVS_PER_WORKER} environments, not {envs}");
    }
    let ck = Checkpoint::load(&run.checkpoint)?;
    let env_model = EnvModel::new(EnvConfig::resolve(&run.env)?)?;
    let model = SaltModel::new(&ck.config.model);
    let c = model.cfg.clone();
    env_model.config.check_model_dims(c.obs_dim, c.act_dim, &run.checkpoint.display().to_string())?;
    if model.state_encoder.is_none() {
        bail!(
            "checkpoint {}: the raw-state variant has no state encoder to filter with; online finetuning needs a SALT checkpoint",
            run.checkpoint.display()
        );
    }
    let (o, a, sd, gd, hh) = (c.obs_dim, c.act_dim, c.state_dim, c.goal_dim, c.segment_len);
    if gd != 2 {
        bail!("checkpoint {}: goal_dim = {gd}, but the maze environments' goals are 2-D positions", run.checkpoint.display());
    }
    let window = c.window();
    let steps = if cfg.episode_steps > 0 { cfg.episode_steps } else { env_model.config.max_episode_steps };
    if steps < window {
        bail!("{}: [worker] episode_steps {steps} is shorter than one K*H = {window} step chunk", run_file.display());
    }
    let chunk_floats = c.chunk_floats();

    let svc = RunServices::open(&run.name, &format!("worker-{worker}-{incarnation}"))?;
    let skill = svc.skill()?;
    let client =
        skill.client_builder().initial_max_slice_len(sd + gd).max_active_requests(MAX_ENVS_PER_WORKER).create().map_err(ipc_error("skill client"))?;
    let req_event = svc.event("skill-requests")?;
    let req_notifier = req_event.notifier_builder().create().map_err(ipc_error("request notifier"))?;
    let resp_event = svc.event(&salt_shared::ipc::services::response_event_name(worker))?;
    let resp_listener = resp_event.listener_builder().create().map_err(ipc_error("response listener"))?;
    let chunk_service = svc.chunks()?;
    let chunk_event = svc.event("chunks")?;
    let link = ChunkLink {
        chunks: chunk_service.publisher_builder().initial_max_slice_len(chunk_floats).create().map_err(ipc_error("chunk publisher"))?,
        notifier: chunk_event.notifier_builder().create().map_err(ipc_error("chunk notifier"))?,
        acks: svc.acks()?.subscriber_builder().create().map_err(ipc_error("ack subscriber"))?,
        worker,
        incarnation,
    };
    let weights_service = svc.weights()?;
    let weights = weights_service.subscriber_builder().create().map_err(ipc_error("weights subscriber"))?;
    let mut heartbeat = Heartbeat { publisher: svc.telemetry()?.publisher_builder().create().map_err(ipc_error("telemetry publisher"))?, last: None };
    eprintln!("worker {worker}[{incarnation}]: {envs} x {} for run '{}', {steps}-step episodes", run.env, run.name);

    let episodes_folder = episodes_dir(&run.dir());
    std::fs::create_dir_all(&episodes_folder).with_context(|| format!("cannot create {}", episodes_folder.display()))?;
    let mut records = EpisodeLog::open(&episodes_folder.join(format!("worker-{worker}.jsonl")))?;
    let mut envs_v: Vec<MazeEnv> = (0..envs).map(|_| MazeEnv::new(env_model.clone())).collect();
    let mut mpc = MpcActor::new(&ck, envs);
    let n_params = ck.params.len();
    let mut tel = Telemetry { role: ROLE_WORKER, id: worker, pid: std::process::id(), envs: envs as u32, ..Default::default() };
    let mut planner_version = 0u64;
    let mut outbox = Outbox::new(CHUNK_CREDIT);
    let resend_after = Duration::from_secs_f64(cfg.resend_after_s);
    let mut seq = session << 40;
    let (mut obs, mut goals, mut actions) = (vec![0f32; envs * o], vec![0f32; envs * gd], vec![0f32; envs * a]);
    let mut traj_obs: Vec<Vec<f32>> = vec![Vec::with_capacity((steps + 1) * o); envs];
    let mut traj_act: Vec<Vec<f32>> = vec![Vec::with_capacity(steps * a); envs];
    let timeout = Duration::from_secs_f64(cfg.request_timeout_s);

    let mut episode = 0u64;
    'episodes: while !stop.load(Ordering::Relaxed) {
        // Back-pressure: a learner slower than the workers makes them wait, never drop.
        let waited = Instant::now();
        while outbox.len() > cfg.max_unacked && !stop.load(Ordering::Relaxed) {
            link.pump(&mut outbox, &mut records, resend_after, &mut tel)?;
            heartbeat.beat(&tel);
            std::thread::sleep(Duration::from_millis(5));
        }
        tel.outbox_wait_us += waited.elapsed().as_micros() as u64;
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let (mut returns, mut success) = (vec![0f32; envs], vec![false; envs]);
        for (e, env) in envs_v.iter_mut().enumerate() {
            env.reset(
                run.seed
                    ^ (session << 52)
                    ^ ((worker as u64) << 40)
                    ^ ((incarnation as u64) << 32)
                    ^ (episode * MAX_ENVS_PER_WORKER as u64 + e as u64),
            );
            mpc.reset(e);
            traj_obs[e].clear();
            traj_act[e].clear();
        }
        for t in 0..=steps {
            for (e, env) in envs_v.iter().enumerate() {
                env.write_observation(&mut obs[e * o..(e + 1) * o]);
                traj_obs[e].extend_from_slice(&obs[e * o..(e + 1) * o]);
                let g = env.goal();
                goals[e * gd..(e + 1) * gd].copy_from_slice(&[g[0] as f32, g[1] as f32]);
            }
            if t == steps {
                break;
            }
            if t % hh == 0 {
                // New weights are picked up at decision points, so a skill and its policy match.
                let fresh = timed(&mut tel.ipc_us, || receive_weights(&weights, n_params, &format!("worker {worker}"), |w| mpc.set_params(w)))?;
                if let Some(v) = fresh {
                    tel.weights_version = v;
                }
            }
            let (t0, waited) = (Instant::now(), tel.wait_us + tel.ipc_us);
            let mut planner = PlannerSkills {
                client: &client,
                notifier: &req_notifier,
                listener: &resp_listener,
                worker,
                goal_dim: gd,
                request_seed: run.seed ^ ((worker as u64) << 48) ^ (episode << 20),
                timeout,
                stop,
                tel: &mut tel,
                heartbeat: &mut heartbeat,
                planner_version: &mut planner_version,
            };
            let stepped = mpc.step(t, &obs, &goals, &mut planner, &mut actions)?;
            // Filter and policy time: the step's, less what the planner took.
            let spent = t0.elapsed().as_micros() as u64;
            tel.policy_us += spent.saturating_sub(tel.wait_us + tel.ipc_us - waited);
            match stepped {
                Stepped::Stopped => break 'episodes,
                Stepped::Decided => tel.decisions += 1,
                Stepped::Acted => {}
            }
            for e in 0..envs {
                traj_act[e].extend_from_slice(&actions[e * a..(e + 1) * a]);
            }
            let outcomes = timed(&mut tel.sim_us, || -> Result<Vec<_>> {
                envs_v.iter_mut().enumerate().map(|(e, env)| env.step(&actions[e * a..(e + 1) * a])).collect()
            })?;
            for (e, r) in outcomes.iter().enumerate() {
                returns[e] += r.reward;
                success[e] |= r.success;
            }
            tel.env_steps += envs as u64;
            // The outbox drains while the next episode runs, at the pace of the learner's acks.
            link.pump(&mut outbox, &mut records, resend_after, &mut tel)?;
            heartbeat.beat(&tel);
        }
        // The episode as overlapping chunks; the last chunk of each carries its summary.
        let mut last_seq = vec![0u64; envs];
        for e in 0..envs {
            let starts: Vec<usize> = (0..=steps - window).step_by(cfg.chunk_stride.max(1)).collect();
            for (i, &s) in starts.iter().enumerate() {
                let mut data = Vec::with_capacity(chunk_floats);
                data.extend_from_slice(&traj_obs[e][s * o..(s + window + 1) * o]);
                data.extend_from_slice(&traj_act[e][s * a..(s + window) * a]);
                let g = envs_v[e].goal();
                let last = i + 1 == starts.len();
                let header = ChunkHeader {
                    worker,
                    incarnation,
                    seq,
                    episode: episode * envs as u64 + e as u64,
                    len: window as u32,
                    obs_dim: o as u32,
                    act_dim: a as u32,
                    episode_end: last as u32,
                    goal: [g[0] as f32, g[1] as f32],
                    episode_return: returns[e],
                    episode_success: success[e] as u32,
                    episode_steps: steps as u32,
                    worker_weights_version: tel.weights_version as u32,
                    planner_weights_version: planner_version,
                    episode_final_distance: envs_v[e].distance_to_goal() as f32,
                    _pad: 0,
                };
                last_seq[e] = seq;
                seq += 1;
                outbox.push(header, data);
            }
        }
        for (e, env) in envs_v.iter().enumerate() {
            records.finished(
                last_seq[e],
                EpisodeRecord {
                    unix_ms: unix_us() / 1000,
                    worker,
                    incarnation,
                    episode: episode * envs as u64 + e as u64,
                    success: success[e],
                    episode_return: returns[e],
                    steps: steps as u32,
                    final_distance: env.distance_to_goal(),
                    weights_version: tel.weights_version,
                },
            );
        }
        link.pump(&mut outbox, &mut records, resend_after, &mut tel)?;
        tel.episodes += envs as u64;
        episode += 1;
    }
    // Every finished episode's chunks must reach the learner, which still runs (the supervisor
    // stops workers first); what does not arrive in time is an error, not a silent loss.
    let t0 = Instant::now();
    let flush_resend = resend_after.min(Duration::from_millis(500));
    while !outbox.is_empty() && t0.elapsed() < Duration::from_secs_f64(cfg.flush_s) {
        link.pump(&mut outbox, &mut records, flush_resend, &mut tel)?;
        heartbeat.beat(&tel);
        std::thread::sleep(Duration::from_millis(2));
    }
    heartbeat.send_now(&tel);
    // Where a decision's time went: the planner's answer, or this worker's own stepping and policy.
    let per_decision_ms = |us: u64| us as f64 / 1e3 / tel.decisions.max(1) as f64;
    eprintln!(
        "worker {worker}[{incarnation}]: stopped after {} episodes; {} chunks sent, {} resent, {} unacknowledged; \
         each planning round (H steps of its environments): {:.2} ms waiting for skills, {:.2} ms stepping MuJoCo, {:.2} ms in the policy and filter",
        tel.episodes,
        tel.chunks_sent,
        tel.chunks_resent,
        outbox.len(),
        per_decision_ms(tel.wait_us),
        per_decision_ms(tel.sim_us),
        per_decision_ms(tel.policy_us)
    );
    if !outbox.is_empty() {
        bail!(
            "{} chunks of finished episodes were not acknowledged within [worker] flush_s = {} s of stopping: they are lost, \
             and the records of those {} episodes are not written",
            outbox.len(),
            cfg.flush_s,
            records.pending()
        );
    }
    Ok(())
}

type SkillClient = iceoryx2::port::client::Client<salt_shared::ipc::Svc, [f32], SkillRequestHeader, [f32], salt_shared::ipc::SkillResponseHeader>;
type Listener = iceoryx2::port::listener::Listener<salt_shared::ipc::Svc>;

/// Skills from the planner service: one request per environment, answered in one batch. A
/// request the planner has not answered after a quiet second while it is gone (it died), or
/// after `timeout`, is asked again, of its successor.
struct PlannerSkills<'a> {
    client: &'a SkillClient,
    notifier: &'a Notifier,
    listener: &'a Listener,
    worker: u32,
    goal_dim: usize,
    /// Seeds the planner's CEM per (worker, episode); the step and environment are mixed in.
    request_seed: u64,
    timeout: Duration,
    stop: &'a AtomicBool,
    tel: &'a mut Telemetry,
    heartbeat: &'a mut Heartbeat,
    planner_version: &'a mut u64,
}

impl SkillSource for PlannerSkills<'_> {
    fn decide(&mut self, t: usize, at: &DecisionInputs, skills: &mut [f32]) -> Result<bool> {
        let (states, goals) = (at.states, at.goals);
        let tel = &mut *self.tel;
        let gd = self.goal_dim;
        let envs = goals.len() / gd;
        let (sd, zd) = (states.len() / envs, skills.len() / envs);
        let mut todo: Vec<usize> = (0..envs).collect();
        while !todo.is_empty() {
            if self.stop.load(Ordering::Relaxed) {
                return Ok(false);
            }
            let mut pending = Vec::with_capacity(todo.len());
            for &e in &todo {
                let sent = timed(&mut tel.ipc_us, || -> Result<_> {
                    let mut req = self.client.loan_slice_uninit(sd + gd).map_err(ipc_error("cannot loan a skill request"))?;
                    *req.user_header_mut() =
                        SkillRequestHeader { worker: self.worker, env_slot: e as u32, seed: self.request_seed ^ ((t as u64) << 4) ^ e as u64 };
                    let req = req.write_from_fn(|i| if i < sd { states[e * sd + i] } else { goals[e * gd + i - sd] });
                    req.send().map_err(ipc_error("cannot send a skill request"))
                })?;
                pending.push((e, sent));
            }
            tel.requests += todo.len() as u64;
            timed(&mut tel.ipc_us, || self.notifier.notify()).map_err(ipc_error("notify planner"))?;
            let asked = Instant::now();
            let mut missing = Vec::new();
            // Planning takes milliseconds: wait for the planner's signal before polling.
            timed(&mut tel.wait_us, || self.listener.timed_wait(|_| {}, Duration::from_millis(100))).ok();
            for (e, p) in pending {
                loop {
                    let got = timed(&mut tel.ipc_us, || -> Result<bool> {
                        match p.receive().map_err(ipc_error("receiving a skill"))? {
                            Some(resp) if resp.payload().len() == zd => {
                                skills[e * zd..(e + 1) * zd].copy_from_slice(resp.payload());
                                *self.planner_version = resp.user_header().weights_version;
                                Ok(true)
                            }
                            Some(resp) => bail!("the planner answered with a skill of {} floats, the model's are {zd}", resp.payload().len()),
                            None => Ok(false),
                        }
                    })?;
                    if got {
                        break;
                    }
                    // Block until the planner signals this worker, at most 100 ms.
                    let mut ours = false;
                    timed(&mut tel.wait_us, || self.listener.timed_wait(|_| ours = true, Duration::from_millis(100))).ok();
                    // Waiting is not a stall: keep reporting while the planner works.
                    self.heartbeat.beat(tel);
                    // After a quiet second: is there still a planner? If not, ask its successor.
                    if !ours
                        && ((asked.elapsed() > Duration::from_secs(1) && !timed(&mut tel.ipc_us, || p.is_connected()))
                            || asked.elapsed() > self.timeout
                            || self.stop.load(Ordering::Relaxed))
                    {
                        missing.push(e);
                        break;
                    }
                }
            }
            if !missing.is_empty() {
                timed(&mut tel.wait_us, || std::thread::sleep(Duration::from_millis(50)));
            }
            todo = missing;
        }
        Ok(true)
    }
}

/// The worker's telemetry, sent at most once a second: the supervisor takes a worker that has
/// been silent for long as stalled.
struct Heartbeat {
    publisher: iceoryx2::port::publisher::Publisher<salt_shared::ipc::Svc, Telemetry, ()>,
    last: Option<Instant>,
}

impl Heartbeat {
    fn beat(&mut self, tel: &Telemetry) {
        if self.last.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            self.send_now(tel);
        }
    }

    fn send_now(&mut self, tel: &Telemetry) {
        let _ = self.publisher.send_copy(*tel);
        self.last = Some(Instant::now());
    }
}

type ChunkPublisher = iceoryx2::port::publisher::Publisher<salt_shared::ipc::Svc, [f32], ChunkHeader>;
type AckSubscriber = iceoryx2::port::subscriber::Subscriber<salt_shared::ipc::Svc, salt_shared::ipc::ChunkAck, ()>;
type Notifier = iceoryx2::port::notifier::Notifier<salt_shared::ipc::Svc>;

/// One chunk, copied once from the worker's trajectory into the loaned sample.
fn publish_chunk(chunks: &ChunkPublisher, header: &ChunkHeader, data: &[f32]) -> Result<()> {
    let mut sample = chunks.loan_slice_uninit(data.len()).map_err(ipc_error("cannot loan a chunk sample"))?;
    *sample.user_header_mut() = *header;
    sample.write_from_slice(data).send().map_err(ipc_error("cannot publish a chunk"))?;
    Ok(())
}

/// The worker's side of the chunk channel: chunks out to the learner, acknowledgements back.
struct ChunkLink {
    acks: AckSubscriber,
    chunks: ChunkPublisher,
    notifier: Notifier,
    worker: u32,
    incarnation: u32,
}

impl ChunkLink {
    /// Take the learner's acknowledgements and write the records of episodes now stored whole,
    /// then resend overdue chunks and publish waiting ones within the worker's credit, waking
    /// the learner if anything went out.
    fn pump(&self, outbox: &mut Outbox, records: &mut EpisodeLog, resend_after: Duration, tel: &mut Telemetry) -> Result<()> {
        let t0 = Instant::now();
        while let Some(ack) = self.acks.receive().map_err(ipc_error("receiving acks"))? {
            if ack.worker == self.worker && ack.incarnation == self.incarnation {
                outbox.acknowledge(ack.seq);
            }
        }
        records.write_acknowledged(outbox.oldest_unacked())?;
        let p = outbox.pump(t0, resend_after, |h, d| publish_chunk(&self.chunks, h, d))?;
        if p.published() {
            self.notifier.notify().map_err(ipc_error("notify learner"))?;
        }
        tel.chunks_sent += p.sent as u64;
        tel.chunks_resent += p.resent as u64;
        tel.chunks_unacked = outbox.len() as u64;
        tel.ipc_us += t0.elapsed().as_micros() as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worker_sections_out_of_range_are_refused() {
        assert!(WorkerSection::default().validate("run.toml").is_ok());
        for bad in [-1.0, f64::NAN, 0.0, 1e300] {
            let e = WorkerSection { resend_after_s: bad, ..Default::default() }.validate("run.toml").unwrap_err().to_string();
            assert!(e.contains("run.toml: [worker] resend_after_s"), "{e}");
        }
        assert!(WorkerSection { chunk_stride: 0, ..Default::default() }.validate("run.toml").is_err());
    }
}
