//! The supervisor of an online run: it checks everything before starting, launches the learner,
//! the planner and the sim workers as child processes (this same executable, `salt process ...`),
//! notices a dead child within a poll interval, cleans what it left in shared memory and restarts
//! it, attaches extra workers on request (`salt attach-worker`), and collects replay statistics
//! and telemetry for the live display, `salt stats` and `salt bench pipeline`.

use anyhow::{bail, Context, Result};
use salt_bridge::attach::AttachAsk;
use salt_bridge::{Dims, Side};
use salt_shared::ipc::services::{check_shm, ipc_error, shm_estimate_bytes};
use salt_shared::ipc::{
    host_name_bytes, host_name_str, AttachRequest, AttachResponse, BridgeCounters, ReplayStats, RunServices, RunStatus, Telemetry, ATTACH_NOT_MAIN,
    ATTACH_OK, ATTACH_TOO_MANY_ENVS, ATTACH_TOO_MANY_WORKERS, MAX_ENVS_PER_WORKER, MAX_WORKERS, ROLE_PLANNER, ROLE_WORKER,
};
use salt_shared::run::RunSection;
use salt_shared::salt::ModelConfig;
use salt_shared::salt::SaltModel;
use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The sections a run file may have.
pub const SECTIONS: [&str; 5] = ["worker", "planner", "learner", "supervisor", "bridge"];

/// `[supervisor]`: how the supervisor watches its roles.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorSection {
    /// A role that has sent no statistics or telemetry for this long is reported as stalled
    /// (a stopped or hung process; workers and the planner report every second, the learner
    /// four times a second, and all of them while they wait).
    pub stall_after_s: f64,
    /// A stalled role still silent this much later is killed, and so restarted (within the
    /// restart budget).
    pub stall_restart_after_s: f64,
}

impl Default for SupervisorSection {
    fn default() -> Self {
        SupervisorSection { stall_after_s: 120.0, stall_restart_after_s: 120.0 }
    }
}

impl SupervisorSection {
    pub fn validate(&self, src: &str) -> Result<()> {
        for (name, v) in [("stall_after_s", self.stall_after_s), ("stall_restart_after_s", self.stall_restart_after_s)] {
            if !(v.is_finite() && v > 0.0 && v <= 86_400.0) {
                bail!("{src}: [supervisor] {name} must be a time in (0, 86400] seconds, got {v}");
            }
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    Learner,
    Planner,
    Bridge,
    Worker { id: u32, envs: u32 },
}

impl Role {
    fn label(&self) -> String {
        match self {
            Role::Learner => "learner".into(),
            Role::Planner => "planner".into(),
            Role::Bridge => "bridge".into(),
            Role::Worker { id, .. } => format!("worker-{id}"),
        }
    }
}

struct Proc {
    role: Role,
    incarnation: u32,
    child: Child,
}

/// Something the supervisor did that the display should mention.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A role exited; its next incarnation starts after `delay`.
    Restarted {
        role: String,
        incarnation: u32,
        status: String,
        delay: Duration,
    },
    Attached {
        ids: Vec<u32>,
    },
    /// Ids reserved for workers on another host, asked through the bridge.
    AttachedRemote {
        ids: Vec<u32>,
        host: String,
    },
    /// A role has been silent for `silent`; it is killed (and restarted) after `kill_in` more.
    Stalled {
        role: String,
        silent: Duration,
        kill_in: Duration,
    },
    /// A stalled role stayed silent and was killed.
    StallKilled {
        role: String,
        silent: Duration,
    },
}

/// When `Supervisor::run_until` returns: after this many collected episodes (0: no limit) or
/// this many seconds (None: no limit).
#[derive(Clone, Copy, Debug, Default)]
pub struct Until {
    pub episodes: u64,
    pub seconds: Option<f64>,
}

/// Why `run_until` returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Finished {
    Episodes,
    Time,
    Stopped,
}

/// How long joining a run from another host may take to reach the main host's bridge and be answered.
const JOIN_TIMEOUT: Duration = Duration::from_secs(20);

/// Restarts of one role allowed within `RESTART_WINDOW`; the next exit stops the run.
pub const RESTART_BUDGET: usize = 5;
pub const RESTART_WINDOW: Duration = Duration::from_secs(60);
/// The second restart within the window waits this long, each later one twice as long.
const FIRST_BACKOFF: Duration = Duration::from_millis(250);
const MAX_BACKOFF: Duration = Duration::from_secs(8);

/// When to restart a role that exited, or that it has failed too often: the first restart is
/// at once (a killed process comes back within a poll), later ones back off exponentially, and
/// past the budget the run stops instead of looping.
#[derive(Debug, Default)]
pub struct RestartPolicy {
    recent: BTreeMap<String, std::collections::VecDeque<Instant>>,
}

impl RestartPolicy {
    /// The delay before `role`'s next start, or `Err(exits)` if it has exited more than the
    /// budget allows within the window.
    pub fn on_exit(&mut self, role: &str, now: Instant) -> std::result::Result<Duration, usize> {
        let times = self.recent.entry(role.to_string()).or_default();
        while times.front().is_some_and(|t| now.duration_since(*t) > RESTART_WINDOW) {
            times.pop_front();
        }
        if times.len() >= RESTART_BUDGET {
            return Err(times.len() + 1);
        }
        let delay = match times.len() {
            0 => Duration::ZERO,
            n => (FIRST_BACKOFF * 2u32.pow(n as u32 - 1)).min(MAX_BACKOFF),
        };
        times.push_back(now);
        Ok(delay)
    }
}

/// The last lines of a role's log, for the message that stops a run.
fn log_tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read(path).map(|b| String::from_utf8_lossy(&b).into_owned()).unwrap_or_default();
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// Which part of a run a supervisor runs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Part {
    /// The learner, the planner and sim workers, and a bridge to other hosts where the run file
    /// has a `[bridge]` section (`salt up`).
    Main { bridge: bool },
    /// Sim workers on another host, joined to the main host by a bridge that connects to
    /// `connect` (`salt attach-worker --connect`).
    Remote { connect: String },
}

pub struct Supervisor {
    pub run: RunSection,
    pub part: Part,
    /// The run file as the children read it (a copy inside the run folder).
    pub run_file: PathBuf,
    exe: PathBuf,
    procs: Vec<Proc>,
    next_worker: u32,
    svc: RunServices,
    control_server: iceoryx2::port::server::Server<salt_shared::ipc::Svc, salt_shared::ipc::AttachRequest, (), AttachResponse, ()>,
    stats_sub: iceoryx2::port::subscriber::Subscriber<salt_shared::ipc::Svc, ReplayStats, ()>,
    telemetry_sub: iceoryx2::port::subscriber::Subscriber<salt_shared::ipc::Svc, Telemetry, ()>,
    bridge_sub: iceoryx2::port::subscriber::Subscriber<salt_shared::ipc::Svc, BridgeCounters, ()>,
    status_pub: iceoryx2::port::publisher::Publisher<salt_shared::ipc::Svc, RunStatus, ()>,
    last_status: Option<Instant>,
    pub stats: Option<ReplayStats>,
    /// The latest counters of this host's bridge.
    pub bridge: Option<BridgeCounters>,
    /// Workers running on other hosts (ids reserved through the bridge), by id: their host.
    pub remote_workers: BTreeMap<u32, String>,
    /// Latest telemetry per (role, id).
    pub telemetry: BTreeMap<(u32, u32), Telemetry>,
    pub restarts: u64,
    restart_policy: RestartPolicy,
    /// `[worker] flush_s`: how long stopping workers may wait for their last acknowledgements.
    worker_flush: Duration,
    watch: SupervisorSection,
    progress: crate::pipeline::ProgressLog,
    /// When each role (by label) last reported, and whether its silence was already reported.
    last_heard: BTreeMap<String, (Instant, bool)>,
    /// Roles waiting out their back-off: when to start them, and their next incarnation.
    pending: Vec<(Instant, Role, u32)>,
    /// How many times `salt up` has started this run folder before: workers number their
    /// chunks from `session << 40`, so a resumed run's chunks never collide with stored ones.
    session: u64,
    /// This run's claim on its folder (`run.lock`), held until the supervisor exits.
    _folder_lock: salt_shared::run::FolderLock,
}

/// Everything that can be checked before a process starts: the run file and its sections, the
/// checkpoint and dataset (and that they fit each other and the environment), worker limits and
/// free shared memory.
pub fn check_run_file(path: &Path) -> Result<RunSection> {
    let src = path.display().to_string();
    let run = salt_shared::run::run_section(path, &SECTIONS)?;
    let bridged = salt_shared::run::optional_section::<toml::Value>(path, "bridge")?.is_some();
    // With a bridge, every worker may be on other hosts.
    let fewest = if bridged { 0 } else { 1 };
    if run.workers < fewest || run.workers > MAX_WORKERS {
        bail!("{src}: [run] workers = {} but a run's services allow {fewest} to {MAX_WORKERS} sim workers on this host", run.workers);
    }
    if run.envs_per_worker == 0 || run.envs_per_worker > MAX_ENVS_PER_WORKER {
        bail!("{src}: [run] envs_per_worker = {} but a worker runs 1 to {MAX_ENVS_PER_WORKER}", run.envs_per_worker);
    }
    let planner: salt_planner::server::PlannerSection = salt_shared::run::section(path, "planner")?;
    planner.validate(&src)?;
    let setup = salt_learner::online::prepare(path, &SECTIONS)?;
    check_worker_side(path, &run, &setup.ck.config.model)?;
    if bridged {
        salt_bridge::process::bridge_section(path)?;
    }
    Ok(run)
}

/// What another host needs to run sim workers for a run: the run file's `[run]`, `[worker]` and
/// `[bridge]`, and a checkpoint that fits the environment (the dataset stays on the main host).
pub fn check_remote_run_file(path: &Path) -> Result<(RunSection, ModelConfig)> {
    let run = salt_shared::run::run_section(path, &SECTIONS)?;
    salt_bridge::process::bridge_section(path)?;
    let ck = salt_shared::salt::Checkpoint::load(&run.checkpoint)?;
    check_worker_side(path, &run, &ck.config.model)?;
    Ok((run, ck.config.model))
}

/// The checks of sim workers and their supervision: sections, the environment against the
/// model, the MJCF, and shared memory.
fn check_worker_side(path: &Path, run: &RunSection, m: &ModelConfig) -> Result<()> {
    let src = path.display().to_string();
    let worker: salt_sim::worker::WorkerSection = salt_shared::run::section(path, "worker")?;
    worker.validate(&src)?;
    salt_shared::run::section::<SupervisorSection>(path, "supervisor")?.validate(&src)?;
    let env = salt_sim::EnvConfig::resolve(&run.env).with_context(|| format!("{src}: [run] env"))?;
    env.check_model_dims(m.obs_dim, m.act_dim, &run.checkpoint.display().to_string()).with_context(|| src.clone())?;
    // Compile the environment's MJCF once here: a broken model file stops the run before any
    // worker is started (and restarted) on it.
    let steps = if worker.episode_steps > 0 { worker.episode_steps } else { env.max_episode_steps };
    salt_sim::EnvModel::new(env).with_context(|| format!("{src}: [run] env = \"{}\"", run.env))?;
    if steps < m.window() {
        bail!("{src}: episodes of {steps} steps are shorter than one K*H = {} step chunk; raise [worker] episode_steps", m.window());
    }
    if !m.state_abstraction {
        bail!("{src}: checkpoint {} is the raw-state variant; online finetuning runs a SALT checkpoint", run.checkpoint.display());
    }
    check_shm(shm_estimate_bytes(m, SaltModel::new(m).num_params()))
}

impl Supervisor {
    /// Check the run file, refuse a run name that is already up, and start the processes.
    pub fn start(config: &Path) -> Result<Self> {
        let run = check_run_file(config)?;
        let bridge = salt_shared::run::optional_section::<toml::Value>(config, "bridge")?.is_some();
        let mut s = Self::open(config, run, Part::Main { bridge })?;
        let sessions = s.dir().join("sessions");
        s.session = match std::fs::read_to_string(&sessions) {
            Ok(t) => t.trim().parse().with_context(|| format!("{}: not a number", sessions.display()))?,
            Err(_) => 0,
        };
        std::fs::write(&sessions, (s.session + 1).to_string()).with_context(|| format!("cannot write {}", sessions.display()))?;
        s.spawn(Role::Learner, 0)?;
        s.spawn(Role::Planner, 0)?;
        if bridge {
            s.spawn(Role::Bridge, 0)?;
        }
        for _ in 0..s.run.workers {
            let envs = s.run.envs_per_worker as u32;
            s.add_worker(envs)?;
        }
        Ok(s)
    }

    /// On another host: check the run file, ask the main host's bridge at `connect` for `workers`
    /// worker ids (it refuses another binary or model), then start this host's bridge and the
    /// workers under those ids.
    pub fn join(config: &Path, connect: &str, workers: u32, envs: u32) -> Result<Self> {
        salt_bridge::config::check_endpoint(connect, "--connect")?;
        if workers == 0 || workers as usize > MAX_WORKERS {
            bail!("--workers must be 1 to {MAX_WORKERS}, got {workers}");
        }
        if envs == 0 || envs as usize > MAX_ENVS_PER_WORKER {
            bail!("--envs must be 1 to {MAX_ENVS_PER_WORKER}, got {envs}");
        }
        let (run, model) = check_remote_run_file(config)?;
        let section = salt_bridge::process::bridge_section(config)?;
        let mut s = Self::open(config, run, Part::Remote { connect: connect.to_string() })?;
        let host = salt_bridge::attach::host_label();
        let ask = AttachAsk::new(workers, envs, salt_bridge::attach::binary_id()?, &host, Dims::of(&model));
        let zenoh = section.zenoh_config(Side::Remote, Some(connect))?;
        let (ids, session) = salt_bridge::attach::ask(zenoh, &s.run.name, &ask, connect, JOIN_TIMEOUT)?;
        s.session = session;
        s.spawn(Role::Bridge, 0)?;
        for id in ids {
            s.spawn(Role::Worker { id, envs }, 0)?;
        }
        Ok(s)
    }

    /// The services and the run folder, with this host's claim on the run name.
    fn open(config: &Path, run: RunSection, part: Part) -> Result<Self> {
        let worker: salt_sim::worker::WorkerSection = salt_shared::run::section(config, "worker")?;
        let worker_flush = Duration::from_secs_f64(worker.flush_s);
        let watch: SupervisorSection = salt_shared::run::section(config, "supervisor")?;
        let svc = RunServices::open(&run.name, "supervisor")?;
        // Leftovers of a crashed earlier run with this name must not look alive.
        svc.clean_dead_nodes();
        let control = svc.control()?;
        {
            use iceoryx2::prelude::PortFactory;
            if control.dynamic_config().number_of_servers() > 0 {
                bail!("run '{}' is already up on this host (stop it, or pick another [run] name)", run.name);
            }
        }
        let control_server = control.server_builder().create().map_err(ipc_error("control server"))?;
        let stats_sub = svc.stats()?.subscriber_builder().create().map_err(ipc_error("stats subscriber"))?;
        let telemetry_sub = svc.telemetry()?.subscriber_builder().create().map_err(ipc_error("telemetry subscriber"))?;
        let bridge_sub = svc.bridge_reports()?.subscriber_builder().create().map_err(ipc_error("bridge report subscriber"))?;
        let status_pub = svc.status()?.publisher_builder().create().map_err(ipc_error("status publisher"))?;
        let dir = run.dir();
        // One run a folder: another run's supervisor, under any name, holds it while it lives.
        let folder_lock = salt_shared::run::FolderLock::acquire(&dir, "run.lock", &format!("run '{}'", run.name))?;
        std::fs::create_dir_all(dir.join("logs")).with_context(|| format!("cannot create {}", dir.join("logs").display()))?;
        let run_file = dir.join("run.toml");
        if config.canonicalize().ok() != run_file.canonicalize().ok() {
            std::fs::copy(config, &run_file).with_context(|| format!("cannot copy {} to {}", config.display(), run_file.display()))?;
        }
        let exe = std::env::current_exe().context("cannot find the salt executable")?;
        Ok(Supervisor {
            run_file,
            exe,
            procs: vec![],
            next_worker: 0,
            svc,
            control_server,
            stats_sub,
            telemetry_sub,
            bridge_sub,
            status_pub,
            last_status: None,
            stats: None,
            bridge: None,
            remote_workers: BTreeMap::new(),
            telemetry: BTreeMap::new(),
            restarts: 0,
            restart_policy: RestartPolicy::default(),
            worker_flush,
            watch,
            progress: crate::pipeline::ProgressLog::open(&dir)?,
            last_heard: BTreeMap::new(),
            pending: Vec::new(),
            session: 0,
            part,
            run,
            _folder_lock: folder_lock,
        })
    }

    pub fn dir(&self) -> PathBuf {
        self.run.dir()
    }

    fn spawn(&mut self, role: Role, incarnation: u32) -> Result<()> {
        let mut cmd = Command::new(&self.exe);
        cmd.arg("process");
        match role {
            Role::Learner => cmd.arg("learner"),
            Role::Planner => cmd.arg("planner"),
            Role::Bridge => match &self.part {
                Part::Main { .. } => cmd.args(["bridge", "--side", "main"]),
                Part::Remote { connect } => cmd.args(["bridge", "--side", "remote", "--connect", connect]),
            },
            Role::Worker { id, envs } => {
                cmd.args(["worker", "--id", &id.to_string(), "--envs", &envs.to_string(), "--session", &self.session.to_string()])
            }
        };
        cmd.arg("--config").arg(&self.run_file).args(["--incarnation", &incarnation.to_string()]);
        let log_path = self.dir().join("logs").join(format!("{}.log", role.label()));
        let log =
            std::fs::OpenOptions::new().create(true).append(true).open(&log_path).with_context(|| format!("cannot open {}", log_path.display()))?;
        // Own process group: a Ctrl-C at the terminal reaches the supervisor only, which stops
        // the children in order instead of racing them.
        cmd.stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log).process_group(0);
        // SAFETY: prctl is async-signal-safe; it makes the child get SIGTERM if we die.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let child = cmd.spawn().with_context(|| format!("cannot start {}", role.label()))?;
        // A new process gets the full stall time to load and report.
        self.last_heard.insert(role.label(), (Instant::now(), false));
        self.procs.push(Proc { role, incarnation, child });
        self.write_process_table()
    }

    /// `processes.json` in the run folder: role, pid and incarnation of every child, rewritten
    /// on each start (for operators, and for the fault tests that kill them).
    fn write_process_table(&self) -> Result<()> {
        let rows: Vec<serde_json::Value> =
            self.procs.iter().map(|p| serde_json::json!({"role": p.role.label(), "pid": p.child.id(), "incarnation": p.incarnation})).collect();
        let table = serde_json::to_string_pretty(&serde_json::json!({"supervisor": std::process::id(), "processes": rows}))?;
        salt_shared::replace_file(&self.dir().join("processes.json"), table)
    }

    fn add_worker(&mut self, envs: u32) -> Result<u32> {
        let id = self.next_worker;
        self.next_worker += 1;
        self.spawn(Role::Worker { id, envs }, 0)?;
        Ok(id)
    }

    /// The running bridge's process id, if this part has one.
    pub fn bridge_pid(&self) -> Option<u32> {
        self.procs.iter().find(|p| p.role == Role::Bridge).map(|p| p.child.id())
    }

    pub fn workers(&self) -> usize {
        self.procs.iter().filter(|p| matches!(p.role, Role::Worker { .. })).count()
    }

    /// Add `count` workers, each with `envs` environments; refuses beyond the services' limits.
    pub fn attach(&mut self, count: u32, envs: u32) -> Result<Vec<u32>> {
        if self.next_worker as usize + count as usize > MAX_WORKERS {
            bail!("run '{}' has had {} workers; the services allow {MAX_WORKERS}", self.run.name, self.next_worker);
        }
        if envs == 0 || envs as usize > MAX_ENVS_PER_WORKER {
            bail!("a worker runs 1 to {MAX_ENVS_PER_WORKER} environments, not {envs}");
        }
        (0..count).map(|_| self.add_worker(envs)).collect()
    }

    /// One round of watching: restart dead children, serve attach requests, read statistics.
    pub fn poll(&mut self) -> Result<Vec<Event>> {
        let mut events = vec![];
        let mut dead = vec![];
        for (i, p) in self.procs.iter_mut().enumerate() {
            if let Some(status) = p.child.try_wait()? {
                dead.push((i, status));
            }
        }
        let now = Instant::now();
        for (i, status) in dead.into_iter().rev() {
            let p = self.procs.remove(i);
            // What a killed process left in shared memory would block its ports' slots.
            self.svc.clean_dead_nodes();
            let label = p.role.label();
            let delay = match self.restart_policy.on_exit(&label, now) {
                Ok(d) => d,
                Err(exits) => {
                    let log = self.dir().join("logs").join(format!("{label}.log"));
                    bail!(
                        "{label} exited {exits} times within {} s (last: {status}); stopping the run instead of restarting it again. The end of {}:\n{}",
                        RESTART_WINDOW.as_secs(),
                        log.display(),
                        log_tail(&log, 12)
                    );
                }
            };
            let incarnation = p.incarnation + 1;
            self.pending.push((now + delay, p.role, incarnation));
            self.restarts += 1;
            events.push(Event::Restarted { role: label, incarnation, status: status.to_string(), delay });
        }
        let (due, waiting): (Vec<_>, Vec<_>) = self.pending.drain(..).partition(|(at, _, _)| *at <= now);
        self.pending = waiting;
        for (_, role, incarnation) in due {
            self.spawn(role, incarnation)?;
        }
        while let Some(req) = self.control_server.receive().map_err(ipc_error("control requests"))? {
            let r = *req.payload();
            let resp = self.answer_attach(&r, &mut events)?;
            let _ = req.send_copy(resp);
        }
        self.read_reports()?;
        if let Some(s) = self.stats {
            self.progress.record(&s, self.restarts)?;
        }
        self.watch_for_stalls(now, &mut events);
        if self.last_status.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            let _ = self.status_pub.send_copy(self.status());
            self.last_status = Some(now);
        }
        Ok(events)
    }

    /// An attach request, served: workers started here, or (`reserve_only`, from another host
    /// through the bridge) ids reserved for workers there.
    fn answer_attach(&mut self, r: &AttachRequest, events: &mut Vec<Event>) -> Result<AttachResponse> {
        let mut resp = AttachResponse { session: self.session, ..Default::default() };
        if matches!(self.part, Part::Remote { .. }) {
            resp.error = ATTACH_NOT_MAIN;
        } else if r.workers == 0 || self.next_worker as usize + r.workers as usize > MAX_WORKERS {
            resp.error = ATTACH_TOO_MANY_WORKERS;
        } else if r.envs_per_worker == 0 || r.envs_per_worker as usize > MAX_ENVS_PER_WORKER {
            resp.error = ATTACH_TOO_MANY_ENVS;
        } else {
            let ids: Vec<u32> = if r.reserve_only == 1 {
                let host = host_name_str(&r.host);
                let ids: Vec<u32> = (self.next_worker..self.next_worker + r.workers).collect();
                self.next_worker += r.workers;
                for &id in &ids {
                    self.remote_workers.insert(id, host.clone());
                }
                events.push(Event::AttachedRemote { ids: ids.clone(), host });
                ids
            } else {
                let ids = self.attach(r.workers, r.envs_per_worker)?;
                events.push(Event::Attached { ids: ids.clone() });
                ids
            };
            resp.count = ids.len() as u32;
            resp.ids[..ids.len()].copy_from_slice(&ids);
            resp.error = ATTACH_OK;
        }
        Ok(resp)
    }

    /// What `salt stats` shows beside the learner's statistics.
    pub fn status(&self) -> RunStatus {
        let mut st = RunStatus { supervisor_pid: std::process::id(), restarts: self.restarts, ..Default::default() };
        let local = self.procs.iter().filter_map(|p| match p.role {
            Role::Worker { id, .. } => Some((id, String::new())),
            _ => None,
        });
        let pending = self.pending.iter().filter_map(|(_, r, _)| match r {
            Role::Worker { id, .. } => Some((*id, String::new())),
            _ => None,
        });
        let all: BTreeMap<u32, String> = local.chain(pending).chain(self.remote_workers.clone()).collect();
        for (i, (id, host)) in all.iter().take(MAX_WORKERS).enumerate() {
            st.worker_ids[i] = *id;
            st.worker_hosts[i] = host_name_bytes(host);
            st.workers = i as u32 + 1;
        }
        if let Some(b) = self.bridge {
            st.bridge_up = 1;
            st.bridge = b;
        }
        st
    }

    /// Supervise until `until` says the run is done or `stop` is set (SIGINT/SIGTERM), polling
    /// ten times a second; `tick` sees the supervisor and what happened after each poll (the
    /// display). Does not shut down: call `shutdown` after.
    pub fn run_until(&mut self, until: Until, stop: &AtomicBool, mut tick: impl FnMut(&Supervisor, &[Event])) -> Result<Finished> {
        let t0 = Instant::now();
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(Finished::Stopped);
            }
            let events = self.poll()?;
            tick(self, &events);
            if until.episodes > 0 && self.stats.is_some_and(|s| s.episodes >= until.episodes) {
                return Ok(Finished::Episodes);
            }
            if until.seconds.is_some_and(|s| t0.elapsed().as_secs_f64() >= s) {
                return Ok(Finished::Time);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Report roles that have gone silent, and kill those that stay silent: the restart path
    /// then replaces them like any role that died.
    fn watch_for_stalls(&mut self, now: Instant, events: &mut Vec<Event>) {
        let stall = Duration::from_secs_f64(self.watch.stall_after_s);
        let kill_in = Duration::from_secs_f64(self.watch.stall_restart_after_s);
        for p in &mut self.procs {
            let role = p.role.label();
            let Some((heard, reported)) = self.last_heard.get_mut(&role) else { continue };
            let silent = now.saturating_duration_since(*heard);
            if silent > stall + kill_in {
                let _ = p.child.kill();
                *heard = now;
                *reported = false;
                events.push(Event::StallKilled { role, silent });
            } else if silent > stall && !*reported {
                *reported = true;
                events.push(Event::Stalled { role, silent, kill_in });
            }
        }
    }

    /// Take the newest replay statistics and every telemetry sample that came in.
    fn read_reports(&mut self) -> Result<()> {
        let now = Instant::now();
        while let Some(s) = self.stats_sub.receive().map_err(ipc_error("replay stats"))? {
            self.stats = Some(*s.payload());
            self.last_heard.insert(Role::Learner.label(), (now, false));
        }
        while let Some(b) = self.bridge_sub.receive().map_err(ipc_error("bridge reports"))? {
            let b = *b.payload();
            if let Some(p) = self.procs.iter().find(|p| p.child.id() == b.pid) {
                self.last_heard.insert(p.role.label(), (now, false));
                self.bridge = Some(b);
            }
        }
        while let Some(t) = self.telemetry_sub.receive().map_err(ipc_error("telemetry"))? {
            let t = *t.payload();
            self.telemetry.insert((t.role, t.id), t);
            // By pid: only the running incarnation counts (a dead one's last sample may still arrive).
            if let Some(p) = self.procs.iter().find(|p| p.child.id() == t.pid) {
                self.last_heard.insert(p.role.label(), (now, false));
            }
        }
        Ok(())
    }

    /// Sum of the workers' telemetry counters.
    pub fn worker_totals(&self) -> Telemetry {
        let mut s = Telemetry { role: ROLE_WORKER, ..Default::default() };
        for t in self.telemetry.values().filter(|t| t.role == ROLE_WORKER) {
            s.add(t);
        }
        s
    }

    pub fn planner_telemetry(&self) -> Option<Telemetry> {
        self.telemetry.values().filter(|t| t.role == ROLE_PLANNER).max_by_key(|t| t.requests).copied()
    }

    /// Stop the children in order: sim workers first (they wait up to `[worker] flush_s` for the
    /// acknowledgement of their last chunks while the learner still runs), then the planner, then
    /// the learner (which writes its checkpoint and replay snapshot and publishes its last
    /// statistics, read here before its samples are cleaned away). Each gets SIGTERM and up to
    /// `grace` (workers: their flush time on top), then SIGKILL; finally shared-memory leftovers
    /// are cleaned. Returns the roles that did not stop cleanly, with why.
    pub fn shutdown(&mut self, grace: Duration) -> Vec<String> {
        let mut unclean = vec![];
        // Each stage: which roles, and the time they get on top of `grace`.
        let stages: [(RoleFilter, Duration); 4] = [
            (|r| matches!(r, Role::Worker { .. }), self.worker_flush),
            (|r| *r == Role::Bridge, Duration::ZERO),
            (|r| *r == Role::Planner, Duration::ZERO),
            (|r| *r == Role::Learner, Duration::ZERO),
        ];
        for (in_stage, extra) in stages {
            let (mut stage, rest): (Vec<Proc>, Vec<Proc>) = self.procs.drain(..).partition(|p| in_stage(&p.role));
            self.procs = rest;
            for p in &stage {
                // SAFETY: kill(2) on our own child's pid.
                unsafe { libc::kill(p.child.id() as i32, libc::SIGTERM) };
            }
            let limit = grace + extra;
            let t0 = Instant::now();
            while t0.elapsed() < limit && stage.iter_mut().any(|p| matches!(p.child.try_wait(), Ok(None))) {
                let _ = self.read_reports();
                std::thread::sleep(Duration::from_millis(20));
            }
            for p in &mut stage {
                let label = p.role.label();
                match p.child.try_wait() {
                    Ok(Some(status)) if status.success() => {}
                    Ok(Some(status)) => unclean.push(format!("{label} stopped with {status} (see logs/{label}.log)")),
                    _ => {
                        eprintln!("supervisor: {label} did not stop within {limit:?}; killing it");
                        let _ = p.child.kill();
                        let _ = p.child.wait();
                        unclean.push(format!("{label} did not stop within {limit:?} and was killed"));
                    }
                }
            }
            let _ = self.read_reports();
        }
        if let Some(s) = self.stats {
            if let Err(e) = self.progress.finish(&s, self.restarts) {
                unclean.push(format!("the progress log: {e:#}"));
            }
        }
        self.svc.clean_dead_nodes();
        unclean
    }
}

/// Which roles one step of an ordered stop takes.
type RoleFilter = fn(&Role) -> bool;

impl Drop for Supervisor {
    fn drop(&mut self) {
        if !self.procs.is_empty() {
            for problem in self.shutdown(Duration::from_secs(10)) {
                eprintln!("supervisor: {problem}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn supervisor_sections_out_of_range_are_refused() {
        assert!(SupervisorSection::default().validate("run.toml").is_ok());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = SupervisorSection { stall_after_s: bad, ..Default::default() }.validate("run.toml").unwrap_err().to_string();
            assert!(e.contains("run.toml: [supervisor] stall_after_s"), "{e}");
        }
    }

    #[test]
    fn restarts_back_off_and_stop_past_the_budget() {
        let mut p = RestartPolicy::default();
        let t0 = Instant::now();
        let delays: Vec<Duration> = (0..RESTART_BUDGET).map(|i| p.on_exit("learner", t0 + Duration::from_secs(i as u64)).unwrap()).collect();
        assert_eq!(delays[0], Duration::ZERO, "a killed role comes back at once");
        assert!(delays.windows(2).all(|w| w[1] > w[0]), "{delays:?}");
        assert_eq!(p.on_exit("learner", t0 + Duration::from_secs(10)), Err(RESTART_BUDGET + 1));
        // Other roles keep their own budget, and exits older than the window are forgotten.
        assert_eq!(p.on_exit("planner", t0), Ok(Duration::ZERO));
        let later = t0 + RESTART_WINDOW + Duration::from_secs(20);
        assert_eq!(p.on_exit("learner", later), Ok(Duration::ZERO));
    }
}
