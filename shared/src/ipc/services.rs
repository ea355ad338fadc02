//! The services of one run, created in one place so that every process asks for the same limits
//! (the creator of a service fixes them). Names are `salt/<run>/<service>`: two runs on one host
//! never see each other. Every pub-sub service overflows instead of blocking: a SIGKILLed
//! subscriber can never stall a publisher, and lost chunks are resent until acknowledged.

use super::messages::*;
use crate::salt::ModelConfig;
use anyhow::{anyhow, bail, Result};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};

pub type Svc = ipc::Service;
pub type SkillService = request_response::PortFactory<Svc, [f32], SkillRequestHeader, [f32], SkillResponseHeader>;
pub type ChunkService = publish_subscribe::PortFactory<Svc, [f32], ChunkHeader>;
pub type WeightsService = publish_subscribe::PortFactory<Svc, [f32], WeightsHeader>;
pub type AckService = publish_subscribe::PortFactory<Svc, ChunkAck, ()>;
pub type StatsService = publish_subscribe::PortFactory<Svc, ReplayStats, ()>;
pub type TelemetryService = publish_subscribe::PortFactory<Svc, Telemetry, ()>;
pub type StatusService = publish_subscribe::PortFactory<Svc, RunStatus, ()>;
pub type BridgeReportService = publish_subscribe::PortFactory<Svc, BridgeCounters, ()>;
pub type ControlService = request_response::PortFactory<Svc, AttachRequest, (), AttachResponse, ()>;
pub type EventService = event::PortFactory<Svc>;

/// Ports per service: every worker ever attached, a replacement for each process while its
/// predecessor's resources are being cleaned, and the supervisor/benchmark.
const PORTS: usize = MAX_WORKERS + 4;
const NODES: usize = 2 * MAX_WORKERS + 8;
/// Chunks a subscriber buffers: enough for an EM burst of the learner at full collection speed.
pub const CHUNK_BUFFER: usize = 256;
/// Chunks one worker may have in flight (published, not yet acknowledged): the credits of the
/// most workers a run allows fill the learner's buffer exactly, so it never overflows.
pub const CHUNK_CREDIT: usize = CHUNK_BUFFER / MAX_WORKERS;
pub const ACK_BUFFER: usize = 1024;

/// A run name is part of every service name and of the run folder: keep it plain.
pub fn check_run_name(run: &str) -> Result<()> {
    if run.is_empty() || run.len() > 48 || !run.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        bail!("run name '{run}' must be 1-48 characters of A-Z, a-z, 0-9, '-' and '_'");
    }
    Ok(())
}

/// iceoryx2's errors are enums without messages: `map_err(ipc_error("what failed"))`.
pub fn ipc_error<E: std::fmt::Debug>(what: impl std::fmt::Display) -> impl FnOnce(E) -> anyhow::Error {
    move |e| anyhow!("{what}: {e:?}")
}

/// The environment variable that names this process's iceoryx2 domain: processes of different
/// domains on one machine share no service, as if on different hosts (the two "hosts" of the
/// bridge tests). The supervisor's children inherit it. Unset: the default domain.
pub const DOMAIN_VAR: &str = "SALT_IPC_DOMAIN";

/// The domain named by `SALT_IPC_DOMAIN`, checked (None where it is unset or empty).
pub fn domain_from_env() -> Result<Option<String>> {
    match std::env::var(DOMAIN_VAR) {
        Ok(d) if d.is_empty() => Ok(None),
        Ok(d) => check_domain(&d).map(|_| Some(d)),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(e) => bail!("{DOMAIN_VAR}: {e}"),
    }
}

/// A domain becomes part of file names: keep it plain.
pub fn check_domain(d: &str) -> Result<()> {
    if d.is_empty() || d.len() > 32 || !d.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
        bail!("{DOMAIN_VAR}='{d}' must be 1-32 characters of A-Z, a-z, 0-9 and '_'");
    }
    Ok(())
}

/// iceoryx2's configuration for a domain: every file it creates (shared memory, service and node
/// records) carries the domain in its prefix, so domains cannot find each other's.
fn domain_config(domain: &str) -> Result<Config> {
    let mut cfg = Config::default();
    let prefix = format!("iox2_salt_{domain}_");
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(ipc_error(format!("iceoryx2 prefix for domain '{domain}'")))?;
    Ok(cfg)
}

/// A process's handle on one run's services.
pub struct RunServices {
    pub node: Node<Svc>,
    pub run: String,
}

impl RunServices {
    /// `role` names the node (shown by iceoryx2's tools); the domain is `SALT_IPC_DOMAIN`'s.
    pub fn open(run: &str, role: &str) -> Result<Self> {
        Self::open_in(run, role, domain_from_env()?.as_deref())
    }

    /// The same in a named domain (None: the default one).
    pub fn open_in(run: &str, role: &str, domain: Option<&str>) -> Result<Self> {
        check_run_name(run)?;
        // iceoryx2 warns on stderr that it found no config file and uses its defaults: we set
        // every limit where services are created, so the defaults are what we want.
        set_log_level(LogLevel::Error);
        let name: NodeName = format!("salt-{run}-{role}").as_str().try_into().map_err(ipc_error(format!("node name for {role}")))?;
        // Signals are ours to handle (the supervisor forwards them; workers flush on SIGTERM).
        let mut builder = NodeBuilder::new().name(&name).signal_handling_mode(SignalHandlingMode::Disabled);
        if let Some(d) = domain {
            check_domain(d)?;
        }
        let cfg = domain.map(domain_config).transpose()?;
        if let Some(cfg) = &cfg {
            builder = builder.config(cfg);
        }
        let node = builder.create::<Svc>().map_err(ipc_error(format!("cannot create the iceoryx2 node for {role} of run '{run}'")))?;
        Ok(RunServices { node, run: run.to_string() })
    }

    fn name(&self, service: &str) -> Result<ServiceName> {
        format!("salt/{}/{service}", self.run).as_str().try_into().map_err(ipc_error(format!("service name {service}")))
    }

    fn what(&self, service: &str) -> String {
        format!("cannot open service '{service}' of run '{}'", self.run)
    }

    /// A pub-sub service of plain messages (no payload slice): its port limits, the samples a
    /// subscriber buffers, and the history a new subscriber gets.
    fn plain<T: std::fmt::Debug + ZeroCopySend + 'static>(
        &self,
        service: &str,
        publishers: usize,
        subscribers: usize,
        buffer: usize,
        history: usize,
    ) -> Result<publish_subscribe::PortFactory<Svc, T, ()>> {
        self.node
            .service_builder(&self.name(service)?)
            .publish_subscribe::<T>()
            .max_publishers(publishers)
            .max_subscribers(subscribers)
            .max_nodes(NODES)
            .subscriber_max_buffer_size(buffer)
            .history_size(history)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(ipc_error(self.what(service)))
    }

    pub fn skill(&self) -> Result<SkillService> {
        self.node
            .service_builder(&self.name("skill")?)
            .request_response::<[f32], [f32]>()
            .request_user_header::<SkillRequestHeader>()
            .response_user_header::<SkillResponseHeader>()
            .max_clients(PORTS)
            .max_servers(2)
            .max_nodes(NODES)
            .max_active_requests_per_client(MAX_ENVS_PER_WORKER)
            .max_loaned_requests(MAX_ENVS_PER_WORKER)
            .max_response_buffer_size(2)
            .enable_safe_overflow_for_responses(true)
            .open_or_create()
            .map_err(ipc_error(self.what("skill")))
    }

    pub fn chunks(&self) -> Result<ChunkService> {
        self.node
            .service_builder(&self.name("chunks")?)
            .publish_subscribe::<[f32]>()
            .user_header::<ChunkHeader>()
            .max_publishers(PORTS)
            .max_subscribers(2)
            .max_nodes(NODES)
            .subscriber_max_buffer_size(CHUNK_BUFFER)
            .subscriber_max_borrowed_samples(4)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(ipc_error(self.what("chunks")))
    }

    pub fn acks(&self) -> Result<AckService> {
        self.plain("acks", 2, PORTS, ACK_BUFFER, 0)
    }

    /// The latest weights stay in the service (history 1): a process that starts or restarts
    /// gets them at once.
    pub fn weights(&self) -> Result<WeightsService> {
        self.node
            .service_builder(&self.name("weights")?)
            .publish_subscribe::<[f32]>()
            .user_header::<WeightsHeader>()
            .max_publishers(2)
            .max_subscribers(PORTS)
            .max_nodes(NODES)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .history_size(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(ipc_error(self.what("weights")))
    }

    pub fn stats(&self) -> Result<StatsService> {
        self.plain("replay-stats", 2, 8, 1, 1)
    }

    pub fn telemetry(&self) -> Result<TelemetryService> {
        self.plain("telemetry", PORTS, 4, 64, 0)
    }

    /// The supervisor's `RunStatus` (history 1: `salt stats` gets the latest at once).
    pub fn status(&self) -> Result<StatusService> {
        self.plain("status", 2, 8, 1, 1)
    }

    /// Each bridge's counters, about once a second (-> supervisor).
    pub fn bridge_reports(&self) -> Result<BridgeReportService> {
        self.plain("bridge-reports", 4, 4, 8, 0)
    }

    pub fn control(&self) -> Result<ControlService> {
        self.node
            .service_builder(&self.name("control")?)
            .request_response::<AttachRequest, AttachResponse>()
            .max_clients(8)
            .max_servers(2)
            .max_nodes(NODES)
            .open_or_create()
            .map_err(ipc_error(self.what("control")))
    }

    /// Wake-up events, so that idle processes block: `skill-requests` (workers -> planner),
    /// `response_event_name(worker)` (planner -> that worker), `chunks` (workers -> learner).
    pub fn event(&self, which: &str) -> Result<EventService> {
        self.node
            .service_builder(&self.name(&format!("{which}-event"))?)
            .event()
            .max_notifiers(PORTS)
            .max_listeners(PORTS)
            .max_nodes(NODES)
            .event_id_max_value(MAX_WORKERS + 1)
            .open_or_create()
            .map_err(ipc_error(self.what(which)))
    }

    /// Remove what dead processes left in shared memory; returns how many nodes were cleaned.
    pub fn clean_dead_nodes(&self) -> u64 {
        self.node.try_cleanup_dead_nodes().cleanups
    }
}

pub type WeightsSubscriber = iceoryx2::port::subscriber::Subscriber<Svc, [f32], WeightsHeader>;

/// Take the newest published weights if any arrived (the subscriber buffers one): `apply` gets the
/// parameters while the sample is held, and the version is returned. Weights of another size
/// than `expected` are reported and ignored.
pub fn receive_weights(sub: &WeightsSubscriber, expected: usize, who: &str, apply: impl FnOnce(&[f32])) -> Result<Option<u64>> {
    let Some(sample) = sub.receive().map_err(ipc_error("receiving weights"))? else {
        return Ok(None);
    };
    if sample.payload().len() != expected {
        eprintln!("{who}: ignored weights of {} parameters (the model has {expected})", sample.payload().len());
        return Ok(None);
    }
    apply(sample.payload());
    Ok(Some(sample.user_header().version))
}

/// The wake-up event of one worker's skill responses.
pub fn response_event_name(worker: u32) -> String {
    format!("skill-responses-{worker}")
}

/// The wake-up signals of the workers a skill server answers, one per worker, opened the first
/// time that worker is answered (the planner and a remote bridge serve skills alike).
#[derive(Default)]
pub struct ResponseNotifiers {
    by_worker: std::collections::HashMap<u32, (iceoryx2::port::notifier::Notifier<Svc>, EventService)>,
}

impl ResponseNotifiers {
    /// Wake `worker`: its answer is there. A worker that died meanwhile is no error.
    pub fn notify(&mut self, svc: &RunServices, worker: u32) -> Result<()> {
        if let std::collections::hash_map::Entry::Vacant(slot) = self.by_worker.entry(worker) {
            let service = svc.event(&response_event_name(worker))?;
            slot.insert((service.notifier_builder().create().map_err(ipc_error("response notifier"))?, service));
        }
        let _ = self.by_worker[&worker].0.notify();
        Ok(())
    }
}

/// Bytes free in the shared-memory file system (a too-small /dev/shm shows up as SIGBUS later).
pub fn shm_free_bytes() -> Result<u64> {
    let path = std::ffi::CString::new("/dev/shm").unwrap();
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: statvfs writes into the zeroed struct we own; the path is NUL-terminated.
    if unsafe { libc::statvfs(path.as_ptr(), &mut st) } != 0 {
        bail!("cannot stat /dev/shm: {}", std::io::Error::last_os_error());
    }
    Ok(st.f_bavail as u64 * st.f_frsize as u64)
}

/// An upper estimate of the shared memory a run of this model (`num_params` parameters) preallocates.
pub fn shm_estimate_bytes(cfg: &ModelConfig, num_params: usize) -> u64 {
    let (chunk_floats, request_floats) = (cfg.chunk_floats(), cfg.state_dim + cfg.goal_dim + cfg.skill_dim);
    let f = 4u64;
    // Weights: the publisher preallocates a sample per subscriber buffer slot and borrow, plus history.
    let weights = (2 * PORTS as u64 + 2) * num_params as u64 * f * 2;
    let chunks = PORTS as u64 * (2 * (CHUNK_BUFFER as u64 + 4) + 2) * chunk_floats as u64 * f;
    let skill = PORTS as u64 * (MAX_ENVS_PER_WORKER as u64 * 4) * request_floats as u64 * f;
    weights + chunks + skill + (32 << 20)
}

/// Fail before anything starts if /dev/shm cannot hold the run.
pub fn check_shm(need: u64) -> Result<()> {
    let free = shm_free_bytes()?;
    if free < need {
        bail!(
            "/dev/shm has {:.0} MiB free but this run needs about {:.0} MiB of shared memory; enlarge it (e.g. `mount -o remount,size=2G /dev/shm`, or docker --shm-size) or use a smaller model",
            free as f64 / (1 << 20) as f64,
            need as f64 / (1 << 20) as f64
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_domains_share_no_service() {
        let run = format!("domains-{}", std::process::id());
        let a = RunServices::open_in(&run, "a", Some("test_a")).unwrap();
        let b = RunServices::open_in(&run, "b", Some("test_b")).unwrap();
        let a2 = RunServices::open_in(&run, "a2", Some("test_a")).unwrap();
        let service = a.telemetry().unwrap();
        let _publisher = service.publisher_builder().create().unwrap();
        let publishers = |svc: &RunServices| svc.telemetry().unwrap().dynamic_config().number_of_publishers();
        assert_eq!(publishers(&a2), 1, "the same domain sees the publisher");
        assert_eq!(publishers(&b), 0, "another domain has a service of its own");
        for bad in ["a-b", "x y", "", "../up", &"d".repeat(33)] {
            let e = RunServices::open_in(&run, "c", Some(bad)).err().expect("refused").to_string();
            assert!(e.contains("SALT_IPC_DOMAIN") && e.contains("must be"), "{bad:?}: {e}");
        }
    }

    #[test]
    fn too_little_shared_memory_is_a_clear_error() {
        let e = check_shm(u64::MAX / 2).unwrap_err().to_string();
        assert!(e.contains("/dev/shm") && e.contains("MiB"), "{e}");
        assert!(check_shm(1).is_ok());
        let mut cfg = crate::salt::SaltConfig::preset("small").unwrap().model;
        (cfg.obs_dim, cfg.act_dim) = (29, 8);
        assert!(shm_estimate_bytes(&cfg, 1_000_000) > 8_000_000);
    }

    #[test]
    fn run_names_are_checked() {
        assert!(check_run_name("pm-online_2").is_ok());
        for bad in ["", "a/b", "with space", &"x".repeat(49)] {
            assert!(check_run_name(bad).is_err(), "{bad}");
        }
    }
}
