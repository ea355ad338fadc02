//! One run's services on this host joined to the same run's on another host over Zenoh. The
//! main host runs the learner and the planner; a remote host runs only sim workers. Each service
//! crosses in one direction only, so nothing a bridge imports is exported again:
//!
//! | service | direction | on the main host | on the remote host |
//! |---|---|---|---|
//! | chunks | remote -> main | published to the learner | taken from the workers |
//! | acknowledgements | main -> remote | taken from the learner | published to the workers |
//! | weights | main -> remote | taken from the learner, the latest kept for late joiners | published (history 1) |
//!
//! (The weights cross on a thread of their own: `crate::weights`.)
//! | telemetry | remote -> main | published to the supervisor | taken from the workers |
//! | skill requests | remote -> main -> remote | asked of the planner for the remote worker | served to the workers |
//!
//! Key expressions are `salt/<run>/<service>`. A message for another run or with a payload
//! length this run's model does not have is dropped and counted. Nothing here needs to be
//! reliable on its own: a chunk stays in its worker's outbox until its acknowledgement comes back
//! through both bridges, and a skill request that gets no answer is asked again by its worker.

use crate::attach::{AttachAnswer, AttachAsk, ATTACH_NO_SUPERVISOR};
use crate::link::{publisher, run_of, subscriber, take, zerr, BridgeOptions, FifoSubscriber, Side};
use crate::wire::{decode, encode};
use anyhow::{anyhow, Result};
use salt_shared::ipc::services::{ipc_error, EventService, ResponseNotifiers};
use salt_shared::ipc::{
    host_name_str, AttachRequest, AttachResponse, BridgeCounters, ChunkAck, ChunkHeader, RunServices, SkillRequestHeader, SkillResponseHeader, Svc,
    Telemetry, BRIDGE_MAIN, BRIDGE_REMOTE, MAX_ENVS_PER_WORKER, MAX_WORKERS,
};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Run the bridge until `stop` is set; `report` sees the counters about once a second.
pub fn run(opts: &BridgeOptions, stop: &AtomicBool, mut report: impl FnMut(&BridgeCounters)) -> Result<BridgeCounters> {
    let session = zenoh::open(opts.zenoh.clone()).wait().map_err(zerr("cannot open the Zenoh session"))?;
    let side = match opts.side {
        Side::Main => BRIDGE_MAIN,
        Side::Remote => BRIDGE_REMOTE,
    };
    // The weights (28 MB a version at the paper's sizes) cross on a thread of their own, so that
    // copying and sending them never holds up a skill reply or an acknowledgement.
    let (weights, done) = (Mutex::new(BridgeCounters::default()), AtomicBool::new(false));
    std::thread::scope(|scope| {
        let thread = scope.spawn(|| {
            let r = crate::weights::run(opts, &session, stop, &done, &weights);
            done.store(true, Ordering::Relaxed);
            r
        });
        let result = pump_all(opts, &session, stop, &done, &weights, side, &mut report);
        done.store(true, Ordering::Relaxed);
        let crossed = thread.join().map_err(|_| anyhow!("the bridge's weights thread panicked"))?;
        crossed?;
        result
    })
}

/// This side's counters with the weights thread's.
fn with_weights(own: &BridgeCounters, weights: &Mutex<BridgeCounters>) -> BridgeCounters {
    let w = *weights.lock().unwrap_or_else(|e| e.into_inner());
    BridgeCounters {
        weights: w.weights,
        dropped_foreign_run: own.dropped_foreign_run + w.dropped_foreign_run,
        dropped_malformed: own.dropped_malformed + w.dropped_malformed,
        ..*own
    }
}

/// Everything but the weights, until `stop` (or the weights thread ended: `done`).
fn pump_all(
    opts: &BridgeOptions,
    session: &zenoh::Session,
    stop: &AtomicBool,
    done: &AtomicBool,
    weights: &Mutex<BridgeCounters>,
    side: u32,
    report: &mut impl FnMut(&BridgeCounters),
) -> Result<BridgeCounters> {
    let svc = RunServices::open_in(&opts.run, &format!("bridge-{}", std::process::id()), opts.domain.as_deref())?;
    let mut bridge = match opts.side {
        Side::Main => Bridge::Main(Box::new(MainBridge::new(opts, &svc, session)?)),
        Side::Remote => Bridge::Remote(Box::new(RemoteBridge::new(opts, &svc, session)?)),
    };
    let mut counters = BridgeCounters { pid: std::process::id(), side, ..Default::default() };
    let mut last_report = Instant::now();
    let mut idle_rounds = 0u32;
    while !stop.load(Ordering::Relaxed) && !done.load(Ordering::Relaxed) {
        let moved = match &mut bridge {
            Bridge::Main(b) => b.pump(opts, &mut counters)?,
            Bridge::Remote(b) => b.pump(opts, &svc, session, &mut counters)?,
        };
        counters.refused_peers = crate::refusals::refused_peers();
        if last_report.elapsed() >= Duration::from_secs(1) {
            report(&with_weights(&counters, weights));
            last_report = Instant::now();
        }
        // Idle: a sleep keeps the loop off the CPU, which the planner and the workers share
        // with it. Short while messages keep coming, longer (at most 1 ms a hop, against a
        // planning decision's hundreds) once a few hundred rounds found nothing.
        if moved == 0 {
            idle_rounds = idle_rounds.saturating_add(1);
            std::thread::sleep(Duration::from_micros(if idle_rounds > 200 { 1000 } else { 100 }));
        } else {
            idle_rounds = 0;
        }
    }
    let last = with_weights(&counters, weights);
    report(&last);
    Ok(last)
}

enum Bridge<'a> {
    Main(Box<MainBridge<'a>>),
    Remote(Box<RemoteBridge<'a>>),
}

type SkillClient = iceoryx2::port::client::Client<Svc, [f32], SkillRequestHeader, [f32], SkillResponseHeader>;
/// The main host's end: imports chunks and telemetry, exports acknowledgements and weights,
/// and asks the local planner on behalf of remote workers.
struct MainBridge<'a> {
    chunks_in: FifoSubscriber,
    chunk_pub: iceoryx2::port::publisher::Publisher<Svc, [f32], ChunkHeader>,
    chunk_notifier: iceoryx2::port::notifier::Notifier<Svc>,
    _chunk_event: EventService,
    acks: iceoryx2::port::subscriber::Subscriber<Svc, ChunkAck, ()>,
    acks_out: zenoh::pubsub::Publisher<'a>,
    /// Workers whose chunks came through this bridge: their acknowledgements go back.
    remote_workers: std::collections::HashSet<u32>,
    telemetry_in: FifoSubscriber,
    telemetry_pub: iceoryx2::port::publisher::Publisher<Svc, Telemetry, ()>,
    skill_queries: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    skill_service: salt_shared::ipc::services::SkillService,
    /// One client per remote worker: a client may have only so many requests open.
    clients: HashMap<u32, SkillClient>,
    request_notifier: iceoryx2::port::notifier::Notifier<Svc>,
    _request_event: EventService,
    pending: Vec<PendingSkill>,
    attach_queries: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    control: ControlClient,
    attaching: Vec<PendingAttach>,
}

type ControlClient = iceoryx2::port::client::Client<Svc, AttachRequest, (), AttachResponse, ()>;

/// A remote host's attach request, passed on to the supervisor.
struct PendingAttach {
    query: zenoh::query::Query,
    response: iceoryx2::pending_response::PendingResponse<Svc, AttachRequest, (), AttachResponse, ()>,
    asked: Instant,
    host: String,
}

/// How long the supervisor may take to reserve worker ids.
const ATTACH_TIMEOUT: Duration = Duration::from_secs(5);

struct PendingSkill {
    query: zenoh::query::Query,
    response: iceoryx2::pending_response::PendingResponse<Svc, [f32], SkillRequestHeader, [f32], SkillResponseHeader>,
    asked: Instant,
}

impl<'a> MainBridge<'a> {
    fn new(opts: &BridgeOptions, svc: &RunServices, session: &'a zenoh::Session) -> Result<Self> {
        let run = &opts.run;
        let chunk_event = svc.event("chunks")?;
        let request_event = svc.event("skill-requests")?;
        Ok(MainBridge {
            chunks_in: subscriber(session, "salt/*/chunks".into())?,
            chunk_pub: svc
                .chunks()?
                .publisher_builder()
                .initial_max_slice_len(opts.dims.chunk_floats)
                .create()
                .map_err(ipc_error("bridge chunk publisher"))?,
            chunk_notifier: chunk_event.notifier_builder().create().map_err(ipc_error("bridge chunk notifier"))?,
            _chunk_event: chunk_event,
            acks: svc.acks()?.subscriber_builder().create().map_err(ipc_error("bridge ack subscriber"))?,
            acks_out: publisher(session, format!("salt/{run}/acks"))?,
            remote_workers: Default::default(),
            telemetry_in: subscriber(session, "salt/*/telemetry".into())?,
            telemetry_pub: svc.telemetry()?.publisher_builder().create().map_err(ipc_error("bridge telemetry publisher"))?,
            skill_queries: session.declare_queryable("salt/*/skill").wait().map_err(zerr("cannot declare the skill queryable"))?,
            skill_service: svc.skill()?,
            clients: HashMap::new(),
            request_notifier: request_event.notifier_builder().create().map_err(ipc_error("bridge request notifier"))?,
            _request_event: request_event,
            pending: Vec::new(),
            attach_queries: session.declare_queryable("salt/*/attach").wait().map_err(zerr("cannot declare the attach queryable"))?,
            control: svc.control()?.client_builder().create().map_err(ipc_error("bridge control client"))?,
            attaching: Vec::new(),
        })
    }

    /// Attach requests from other hosts: refused here for another binary or model, otherwise
    /// the supervisor reserves the ids and the answer goes back when it comes.
    fn pump_attaches(&mut self, opts: &BridgeOptions, c: &mut BridgeCounters) -> Result<usize> {
        let mut moved = 0;
        while let Some(query) = self.attach_queries.try_recv().map_err(zerr("receiving attach requests"))? {
            moved += 1;
            if run_of(query.key_expr().as_str()) != Some(opts.run.as_str()) {
                c.dropped_foreign_run += 1;
                continue;
            }
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            if bytes.len() != size_of::<AttachAsk>() {
                c.dropped_malformed += 1;
                continue;
            }
            let ask: AttachAsk = bytemuck::pod_read_unaligned(&bytes);
            if let Some(refusal) = ask.refusal(&opts.binary, opts.dims) {
                let why = refusal.result(&ask, &opts.run).err().map(|e| e.to_string()).unwrap_or_default();
                eprintln!("bridge: refused workers of host '{}': {why}", host_name_str(&ask.host));
                let _ = query.reply(query.key_expr().clone(), bytemuck::bytes_of(&refusal).to_vec()).wait();
                c.attaches_refused += 1;
                continue;
            }
            let request = AttachRequest { workers: ask.workers, envs_per_worker: ask.envs_per_worker, reserve_only: 1, _pad: 0, host: ask.host };
            match self.control.send_copy(request) {
                Ok(response) => self.attaching.push(PendingAttach { query, response, asked: Instant::now(), host: host_name_str(&ask.host) }),
                Err(_) => {
                    let answer = AttachAnswer { error: ATTACH_NO_SUPERVISOR, ..Default::default() };
                    let _ = query.reply(query.key_expr().clone(), bytemuck::bytes_of(&answer).to_vec()).wait();
                }
            }
        }
        let mut i = 0;
        while i < self.attaching.len() {
            let p = &self.attaching[i];
            let answer = match p.response.receive().map_err(ipc_error("receiving the supervisor's answer"))? {
                Some(r) => {
                    let r = *r.payload();
                    AttachAnswer { error: r.error, count: r.count, ids: r.ids, session: r.session, ..Default::default() }
                }
                None if p.asked.elapsed() > ATTACH_TIMEOUT => AttachAnswer { error: ATTACH_NO_SUPERVISOR, ..Default::default() },
                None => {
                    i += 1;
                    continue;
                }
            };
            moved += 1;
            let p = self.attaching.swap_remove(i);
            if answer.error == salt_shared::ipc::ATTACH_OK {
                eprintln!("bridge: host '{}' attached worker(s) {:?}", p.host, &answer.ids[..answer.count as usize]);
                c.attaches += 1;
            }
            let _ = p.query.reply(p.query.key_expr().clone(), bytemuck::bytes_of(&answer).to_vec()).wait();
        }
        Ok(moved)
    }

    fn pump(&mut self, opts: &BridgeOptions, c: &mut BridgeCounters) -> Result<usize> {
        let (run, dims) = (opts.run.as_str(), opts.dims);
        let mut moved = self.pump_attaches(opts, c)?;
        let mut new_chunks = false;
        while let Some(sample) = self.chunks_in.try_recv().map_err(zerr("receiving chunks"))? {
            moved += 1;
            if let Some((h, data)) = take::<ChunkHeader>(&sample, run, Some(dims.chunk_floats), c) {
                let mut s = self.chunk_pub.loan_slice_uninit(data.len()).map_err(ipc_error("cannot loan a chunk sample"))?;
                *s.user_header_mut() = h;
                s.write_from_slice(&data).send().map_err(ipc_error("cannot publish a bridged chunk"))?;
                self.remote_workers.insert(h.worker);
                c.chunks += 1;
                new_chunks = true;
            }
        }
        if new_chunks {
            let _ = self.chunk_notifier.notify();
        }
        while let Some(ack) = self.acks.receive().map_err(ipc_error("receiving acknowledgements"))? {
            moved += 1;
            // Only the workers on other hosts need theirs.
            if self.remote_workers.contains(&ack.payload().worker) {
                self.acks_out.put(encode(ack.payload(), &[])).wait().map_err(zerr("sending an acknowledgement"))?;
                c.acks += 1;
            }
        }
        while let Some(sample) = self.telemetry_in.try_recv().map_err(zerr("receiving telemetry"))? {
            moved += 1;
            if let Some((t, _)) = take::<Telemetry>(&sample, run, Some(0), c) {
                let _ = self.telemetry_pub.send_copy(t);
                c.telemetry += 1;
            }
        }
        let mut asked = false;
        while let Some(query) = self.skill_queries.try_recv().map_err(zerr("receiving skill requests"))? {
            moved += 1;
            if run_of(query.key_expr().as_str()) != Some(run) {
                c.dropped_foreign_run += 1;
                continue;
            }
            let Some(Ok((h, state))) = query.payload().map(|p| decode::<SkillRequestHeader>(&p.to_bytes(), Some(dims.request_floats))) else {
                c.dropped_malformed += 1;
                continue;
            };
            if h.worker as usize >= 1 << 20 || self.clients.len() >= MAX_WORKERS && !self.clients.contains_key(&h.worker) {
                c.dropped_malformed += 1;
                continue;
            }
            if let std::collections::hash_map::Entry::Vacant(slot) = self.clients.entry(h.worker) {
                let client = self
                    .skill_service
                    .client_builder()
                    .initial_max_slice_len(dims.request_floats)
                    .max_active_requests(MAX_ENVS_PER_WORKER)
                    .create()
                    .map_err(ipc_error("bridge skill client"))?;
                slot.insert(client);
            }
            let client = &self.clients[&h.worker];
            // A full client (its worker asked again before the old answers came) drops the request: the worker re-asks.
            let Ok(mut req) = client.loan_slice_uninit(state.len()) else {
                c.skill_timeouts += 1;
                continue;
            };
            *req.user_header_mut() = h;
            let response = req.write_from_slice(&state).send().map_err(ipc_error("cannot send a bridged skill request"))?;
            self.pending.push(PendingSkill { query, response, asked: Instant::now() });
            c.skill_requests += 1;
            asked = true;
        }
        if asked {
            let _ = self.request_notifier.notify();
        }
        let timeout = opts.skill_timeout;
        let mut i = 0;
        while i < self.pending.len() {
            let p = &self.pending[i];
            match p.response.receive().map_err(ipc_error("receiving a skill"))? {
                Some(resp) => {
                    moved += 1;
                    if resp.payload().len() == dims.skill_floats {
                        let _ = p.query.reply(p.query.key_expr().clone(), encode(resp.user_header(), resp.payload())).wait();
                        c.skill_replies += 1;
                    } else {
                        c.dropped_malformed += 1;
                    }
                    drop(resp);
                    self.pending.swap_remove(i);
                }
                None if p.asked.elapsed() > timeout => {
                    c.skill_timeouts += 1;
                    self.pending.swap_remove(i);
                }
                None => i += 1,
            }
        }
        Ok(moved)
    }
}

/// A remote host's end: exports chunks and telemetry, imports acknowledgements and weights,
/// and serves the workers' skill requests by asking the main host.
struct RemoteBridge<'a> {
    chunks: iceoryx2::port::subscriber::Subscriber<Svc, [f32], ChunkHeader>,
    chunks_out: zenoh::pubsub::Publisher<'a>,
    acks_in: FifoSubscriber,
    ack_pub: iceoryx2::port::publisher::Publisher<Svc, ChunkAck, ()>,
    telemetry: iceoryx2::port::subscriber::Subscriber<Svc, Telemetry, ()>,
    telemetry_out: zenoh::pubsub::Publisher<'a>,
    skill_server: iceoryx2::port::server::Server<Svc, [f32], SkillRequestHeader, [f32], SkillResponseHeader>,
    /// Wake-up services of the workers answered, as the planner keeps them.
    notifiers: ResponseNotifiers,
    pending: Vec<RemoteSkill>,
}

struct RemoteSkill {
    request: iceoryx2::active_request::ActiveRequest<Svc, [f32], SkillRequestHeader, [f32], SkillResponseHeader>,
    replies: zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>,
    asked: Instant,
}

impl<'a> RemoteBridge<'a> {
    fn new(opts: &BridgeOptions, svc: &RunServices, session: &'a zenoh::Session) -> Result<Self> {
        let run = &opts.run;
        Ok(RemoteBridge {
            chunks: svc.chunks()?.subscriber_builder().create().map_err(ipc_error("bridge chunk subscriber"))?,
            chunks_out: publisher(session, format!("salt/{run}/chunks"))?,
            acks_in: subscriber(session, "salt/*/acks".into())?,
            ack_pub: svc.acks()?.publisher_builder().create().map_err(ipc_error("bridge ack publisher"))?,
            telemetry: svc.telemetry()?.subscriber_builder().create().map_err(ipc_error("bridge telemetry subscriber"))?,
            telemetry_out: publisher(session, format!("salt/{run}/telemetry"))?,
            skill_server: svc
                .skill()?
                .server_builder()
                .initial_max_slice_len(opts.dims.skill_floats)
                .create()
                .map_err(ipc_error("bridge skill server"))?,
            notifiers: ResponseNotifiers::default(),
            pending: Vec::new(),
        })
    }

    fn pump(&mut self, opts: &BridgeOptions, svc: &RunServices, session: &zenoh::Session, c: &mut BridgeCounters) -> Result<usize> {
        let (run, dims) = (opts.run.as_str(), opts.dims);
        let mut moved = 0;
        while let Some(s) = self.chunks.receive().map_err(ipc_error("receiving chunks"))? {
            moved += 1;
            self.chunks_out.put(encode(s.user_header(), s.payload())).wait().map_err(zerr("sending a chunk"))?;
            c.chunks += 1;
        }
        while let Some(sample) = self.acks_in.try_recv().map_err(zerr("receiving acknowledgements"))? {
            moved += 1;
            if let Some((ack, _)) = take::<ChunkAck>(&sample, run, Some(0), c) {
                let _ = self.ack_pub.send_copy(ack);
                c.acks += 1;
            }
        }
        while let Some(t) = self.telemetry.receive().map_err(ipc_error("receiving telemetry"))? {
            moved += 1;
            // A pid means nothing on the main host (it could even be one of its own children's).
            let t = Telemetry { pid: 0, ..*t.payload() };
            self.telemetry_out.put(encode(&t, &[])).wait().map_err(zerr("sending telemetry"))?;
            c.telemetry += 1;
        }
        while let Some(request) = self.skill_server.receive().map_err(ipc_error("receiving skill requests"))? {
            moved += 1;
            if request.payload().len() != dims.request_floats {
                c.dropped_malformed += 1;
                continue;
            }
            let replies = session
                .get(format!("salt/{run}/skill"))
                .payload(encode(request.user_header(), request.payload()))
                .timeout(opts.skill_timeout)
                .wait()
                .map_err(zerr("cannot forward a skill request"))?;
            self.pending.push(RemoteSkill { request, replies, asked: Instant::now() });
            c.skill_requests += 1;
        }
        let mut i = 0;
        while i < self.pending.len() {
            let p = &self.pending[i];
            let answer = match p.replies.try_recv() {
                Ok(Some(reply)) => Some(reply.result().ok().map(|s| decode::<SkillResponseHeader>(&s.payload().to_bytes(), Some(dims.skill_floats)))),
                Ok(None) if p.asked.elapsed() <= opts.skill_timeout => None,
                _ => Some(None), // no answer in time, or the query ended without one
            };
            let Some(answer) = answer else {
                i += 1;
                continue;
            };
            moved += 1;
            let p = self.pending.swap_remove(i);
            match answer {
                Some(Ok((h, z))) => {
                    let worker = p.request.user_header().worker;
                    if let Ok(mut resp) = p.request.loan_slice_uninit(z.len()) {
                        *resp.user_header_mut() = h;
                        let _ = resp.write_from_slice(&z).send();
                    }
                    self.notifiers.notify(svc, worker)?;
                    c.skill_replies += 1;
                }
                Some(Err(_)) => c.dropped_malformed += 1,
                None => c.skill_timeouts += 1,
            }
        }
        Ok(moved)
    }
}
