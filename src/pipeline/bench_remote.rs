//! `salt bench pipeline --remote`: sim workers on this host against the same workers on another
//! "host" (an iceoryx2 domain of its own, joined only by the run's two bridges over Zenoh on
//! 127.0.0.1), one after the other in one invocation, each in a real run (supervisor, learner,
//! planner, bridges). Per mode: env steps/s and the skill round trip a worker sees, from the
//! workers' telemetry; chunk throughput, as chunks the learner acknowledges per second from a
//! sender that keeps the learner's buffer full (the workers held meanwhile); and, bridged, the
//! CPU both bridges use.

use crate::pipeline::bench::{artifacts, PipelineBench};
use crate::pipeline::Supervisor;
use anyhow::{bail, Context, Result};
use salt_shared::ipc::services::{ipc_error, CHUNK_BUFFER};
use salt_shared::ipc::{ChunkHeader, RunServices, Telemetry};
use salt_shared::salt::Checkpoint;
use serde::Serialize;
use std::collections::BTreeSet;
use std::path::Path;
use std::time::{Duration, Instant};

/// One mode's measurement.
#[derive(Clone, Debug, Serialize)]
pub struct RemoteRow {
    /// "local" or "bridged".
    pub mode: &'static str,
    pub workers: usize,
    pub envs_per_worker: usize,
    pub env: String,
    pub cem_iterations: usize,
    pub seconds: f64,
    pub env_steps_per_s: f64,
    /// Request to response, as the workers see it, per planning decision.
    pub skill_rtt_us: f64,
    /// The planner's CEM compute per batch: the part of the round trip that is not transport
    /// (on a machine shared by every role, it grows with whatever else runs).
    pub planner_compute_us_per_batch: f64,
    /// Chunks stored and acknowledged per second (`chunk_floats` each), from a sender keeping
    /// `chunk_window` chunks in flight.
    pub chunks_per_s: f64,
    pub chunk_floats: usize,
    pub chunk_window: usize,
    /// Both bridges' CPU time over the wall time of the env-step measurement, and per env step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bridge_cpu_fraction: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bridge_cpu_us_per_env_step: Option<f64>,
}

/// Chunks sent in each mode's throughput measurement.
const FLOOD_CHUNKS: u64 = 20_000;
/// Worker id of the chunk sender (above any real worker of the bench run).
const FLOOD_WORKER: u32 = 15;

/// For each worker count: the local row, then the bridged one.
pub fn run(b: &PipelineBench, mut row: impl FnMut(&RemoteRow)) -> Result<Vec<RemoteRow>> {
    let env = salt_sim::EnvConfig::resolve(&b.env)?;
    let dir = tempfile::tempdir()?;
    let (data, ck, _) = artifacts(dir.path(), &env, &b.preset)?;
    let model = Checkpoint::load(&ck)?.config.model;
    let mut rows = vec![];
    for &w in &b.workers {
        for bridged in [false, true] {
            let r = measure(dir.path(), b, w, &data, &ck, &model, bridged)?;
            row(&r);
            rows.push(r);
        }
    }
    Ok(rows)
}

/// A run file `folder.toml` for run `name` with its run folder `dir/folder`.
#[allow(clippy::too_many_arguments)]
fn run_file(
    dir: &Path,
    name: &str,
    folder: &str,
    b: &PipelineBench,
    workers: usize,
    data: &Path,
    ck: &Path,
    bridge: Option<(&str, &Path)>,
) -> Result<std::path::PathBuf> {
    let path = dir.join(format!("{folder}.toml"));
    let mut text = format!(
        "[run]\nname = \"{name}\"\ncheckpoint = \"{}\"\ndataset = \"{}\"\nenv = \"{}\"\nworkers = {workers}\nenvs_per_worker = {}\ndir = \"{}\"\n\n[planner]\niterations = {}\nthreads = 1\n",
        ck.display(),
        data.display(),
        b.env,
        b.envs_per_worker,
        dir.join(folder).display(),
        b.iterations
    );
    if let Some((listen, credentials)) = bridge {
        text += &format!("\n[bridge]\nlisten = \"{listen}\"\ncredentials = \"{}\"\n", credentials.display());
    }
    std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(path)
}

/// The pids of the roles `which` picks, from a supervisor's process table in its run folder.
fn pids(run_dir: &Path, which: impl Fn(&str) -> bool) -> Vec<u32> {
    let Some(table) = std::fs::read_to_string(run_dir.join("processes.json")).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    else {
        return vec![];
    };
    let rows = table["processes"].as_array().cloned().unwrap_or_default();
    rows.iter().filter(|p| p["role"].as_str().is_some_and(&which)).filter_map(|p| p["pid"].as_u64().map(|p| p as u32)).collect()
}

/// Send `signal` to each pid.
fn signal_all(pids: &[u32], signal: i32) {
    for &pid in pids {
        // SAFETY: kill(2) on a pid of this bench's own run.
        unsafe { libc::kill(pid as i32, signal) };
    }
}

/// CPU seconds a process has used (user and system), from /proc.
fn cpu_seconds(pid: u32) -> Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).with_context(|| format!("cannot read /proc/{pid}/stat"))?;
    // Fields after the command name (which may hold spaces) closed by ')'.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or_default();
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    Ok((ticks(11) + ticks(12)) / hz)
}

/// The other "host": `salt attach-worker --connect` in an iceoryx2 domain of its own, as a
/// user starts it there.
struct RemoteHost {
    child: std::process::Child,
    dir: std::path::PathBuf,
    domain: String,
}

impl RemoteHost {
    fn start(run_file: &Path, run: &str, dir: &Path, connect: &str, workers: usize, envs: usize, domain: &str) -> Result<Self> {
        let exe = std::env::current_exe().context("cannot find the salt executable")?;
        std::fs::create_dir_all(dir)?;
        let log = std::fs::File::create(dir.join("attach.log"))?;
        let child = std::process::Command::new(exe)
            .args(["attach-worker", "--run", run, "--connect", connect, "--config"])
            .arg(run_file)
            .args(["--workers", &workers.to_string(), "--envs", &envs.to_string()])
            .env(salt_shared::ipc::services::DOMAIN_VAR, domain)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(log)
            .spawn()
            .context("cannot start salt attach-worker")?;
        Ok(RemoteHost { child, dir: dir.to_path_buf(), domain: domain.to_string() })
    }

    /// The remote bridge's pid, from the remote supervisor's process table.
    fn bridge_pid(&self) -> Option<u32> {
        pids(&self.dir, |role| role == "bridge").first().copied()
    }

    fn check_alive(&mut self) -> Result<()> {
        if let Some(status) = self.child.try_wait()? {
            let log = std::fs::read_to_string(self.dir.join("attach.log")).unwrap_or_default();
            bail!("salt attach-worker on the bench's other host exited ({status}):\n{log}");
        }
        Ok(())
    }

    fn stop(mut self) -> Result<()> {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let status = self.child.wait()?;
        if !status.success() {
            let log = std::fs::read_to_string(self.dir.join("attach.log")).unwrap_or_default();
            bail!("salt attach-worker on the bench's other host stopped with {status}:\n{log}");
        }
        Ok(())
    }
}

fn measure(
    dir: &Path,
    b: &PipelineBench,
    workers: usize,
    data: &Path,
    ck: &Path,
    model: &salt_shared::salt::ModelConfig,
    bridged: bool,
) -> Result<RemoteRow> {
    let mode = if bridged { "bridged" } else { "local" };
    let name = format!("remote-bench-{}-{workers}-{mode}", std::process::id());
    let (mut main, mut remote) = if bridged {
        let credentials = dir.join(format!("{name}.credentials"));
        {
            use std::io::Write;
            use std::os::unix::fs::OpenOptionsExt;
            let mut f = std::fs::OpenOptions::new().create(true).truncate(true).write(true).mode(0o600).open(&credentials)?;
            writeln!(f, "salt:bench{}", std::process::id())?;
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let listen = format!("tcp/127.0.0.1:{port}");
        // All workers on the other host: the main host runs the learner, planner and bridge.
        let main = Supervisor::start(&run_file(dir, &name, &name, b, 0, data, ck, Some((&listen, &credentials)))?)?;
        // The remote host's copy of the run file: the same run, its own run folder.
        let folder = format!("{name}-remote");
        let remote_file = run_file(dir, &name, &folder, b, 0, data, ck, Some((&listen, &credentials)))?;
        let domain = format!("bench{}", std::process::id());
        let remote = RemoteHost::start(&remote_file, &name, &dir.join(&folder), &listen, workers, b.envs_per_worker, &domain)?;
        (main, Some(remote))
    } else {
        (Supervisor::start(&run_file(dir, &name, &name, b, workers, data, ck, None)?)?, None)
    };
    // The remote workers' telemetry reaches the main host's supervisor through the bridges.
    let settle = |main: &mut Supervisor, remote: &mut Option<RemoteHost>, secs: f64| -> Result<()> {
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < secs {
            for e in main.poll()? {
                eprintln!("bench: {e:?}");
            }
            if let Some(r) = remote.as_mut() {
                r.check_alive()?;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(())
    };
    let bridge_cpu = |main: &Supervisor, remote: &Option<RemoteHost>| -> Result<Option<f64>> {
        let Some(r) = remote else { return Ok(None) };
        let mut sum = 0.0;
        for pid in [main.bridge_pid(), r.bridge_pid()] {
            sum += cpu_seconds(pid.context("a bridge of the bench run is not running")?)?;
        }
        Ok(Some(sum))
    };
    settle(&mut main, &mut remote, b.warmup)?;
    // Joining from the other host takes a moment: measure once its workers step.
    let t_join = Instant::now();
    while main.worker_totals().env_steps == 0 {
        if t_join.elapsed() > Duration::from_secs(120) {
            bail!("the {mode} workers made no env step within 120 s of the warm-up: see the logs in {}", dir.display());
        }
        settle(&mut main, &mut remote, 0.2)?;
    }
    let planner = |main: &Supervisor| main.planner_telemetry().unwrap_or_default();
    let (w0, p0, c0, t0): (Telemetry, _, _, _) = (main.worker_totals(), planner(&main), bridge_cpu(&main, &remote)?, Instant::now());
    settle(&mut main, &mut remote, b.seconds)?;
    let (w1, p1, c1, secs) = (main.worker_totals(), planner(&main), bridge_cpu(&main, &remote)?, t0.elapsed().as_secs_f64());
    let (w, p) = (w1.since(&w0), p1.since(&p0));
    if w.env_steps == 0 {
        bail!("no env steps in {secs:.0} s with {workers} {mode} worker(s): see the logs in {}", dir.join(&name).join("logs").display());
    }
    // Throughput: a sender on the workers' host, through the bridges where there are any, with
    // the workers held (SIGSTOP) meanwhile, so that it measures the transport and the learner,
    // not how much of the two cores the planner leaves them.
    let workers_dir = remote.as_ref().map_or(main.dir(), |r| r.dir.clone());
    let held = pids(&workers_dir, |role| role.starts_with("worker-"));
    signal_all(&held, libc::SIGSTOP);
    let flood = chunk_flood(&name, remote.as_ref().map(|r| r.domain.as_str()), model, &mut main);
    signal_all(&held, libc::SIGCONT);
    let chunks_per_s = flood?;
    if let Some(r) = remote {
        r.stop()?;
    }
    for problem in main.shutdown(Duration::from_secs(20)) {
        eprintln!("supervisor: {problem}");
    }
    let cpu = c0.zip(c1).map(|(a, b)| b - a);
    Ok(RemoteRow {
        mode,
        workers,
        envs_per_worker: b.envs_per_worker,
        env: b.env.clone(),
        cem_iterations: b.iterations,
        seconds: secs,
        env_steps_per_s: w.env_steps as f64 / secs,
        skill_rtt_us: w.wait_us as f64 / w.decisions.max(1) as f64,
        planner_compute_us_per_batch: p.plan_us as f64 / p.batches.max(1) as f64,
        chunks_per_s,
        chunk_floats: model.chunk_floats(),
        chunk_window: CHUNK_BUFFER,
        bridge_cpu_fraction: cpu.map(|c| c / secs),
        bridge_cpu_us_per_env_step: cpu.map(|c| c * 1e6 / w.env_steps as f64),
    })
}

/// Acknowledged chunks per second: `FLOOD_CHUNKS` chunks of the run's size from a sender in
/// `domain`, at most `CHUNK_BUFFER` unacknowledged (the learner's buffer, so none overflow), each
/// resent after a second without its acknowledgement, as a worker's outbox does. The
/// main host's supervisor keeps being polled, as in a run.
fn chunk_flood(run: &str, domain: Option<&str>, m: &salt_shared::salt::ModelConfig, main: &mut Supervisor) -> Result<f64> {
    let svc = RunServices::open_in(run, "chunk-flood", domain)?;
    let floats = m.chunk_floats();
    let chunks = svc.chunks()?.publisher_builder().initial_max_slice_len(floats).create().map_err(ipc_error("flood chunk publisher"))?;
    let event = svc.event("chunks")?;
    let wake = event.notifier_builder().create().map_err(ipc_error("flood chunk notifier"))?;
    let acks = svc.acks()?.subscriber_builder().create().map_err(ipc_error("flood ack subscriber"))?;
    let payload = vec![0.5f32; floats];
    let header = |seq: u64| ChunkHeader {
        worker: FLOOD_WORKER,
        incarnation: 7,
        seq,
        len: m.window() as u32,
        obs_dim: m.obs_dim as u32,
        act_dim: m.act_dim as u32,
        ..Default::default()
    };
    let mut in_flight: std::collections::BTreeMap<u64, Instant> = Default::default();
    let mut acked = BTreeSet::new();
    let (mut next, mut last_poll) = (0u64, Instant::now());
    let t0 = Instant::now();
    while (acked.len() as u64) < FLOOD_CHUNKS {
        if t0.elapsed() > Duration::from_secs(300) {
            bail!("the chunk throughput measurement got {} of {FLOOD_CHUNKS} acknowledgements in 300 s", acked.len());
        }
        let mut sent = false;
        while in_flight.len() < CHUNK_BUFFER && next < FLOOD_CHUNKS {
            let mut s = chunks.loan_slice_uninit(floats).map_err(ipc_error("flood loan"))?;
            *s.user_header_mut() = header(next);
            s.write_from_slice(&payload).send().map_err(ipc_error("flood send"))?;
            in_flight.insert(next, Instant::now());
            (next, sent) = (next + 1, true);
        }
        let late: Vec<u64> = in_flight.iter().filter(|(_, t)| t.elapsed() > Duration::from_secs(1)).map(|(s, _)| *s).collect();
        for seq in late {
            let mut s = chunks.loan_slice_uninit(floats).map_err(ipc_error("flood loan"))?;
            *s.user_header_mut() = header(seq);
            s.write_from_slice(&payload).send().map_err(ipc_error("flood resend"))?;
            in_flight.insert(seq, Instant::now());
            sent = true;
        }
        if sent {
            let _ = wake.notify();
        }
        let mut got = false;
        while let Some(a) = acks.receive().map_err(ipc_error("flood acks"))? {
            let a = *a.payload();
            if a.worker == FLOOD_WORKER && in_flight.remove(&a.seq).is_some() {
                acked.insert(a.seq);
                got = true;
            }
        }
        if last_poll.elapsed() > Duration::from_millis(100) {
            main.poll()?;
            last_poll = Instant::now();
        }
        // Nothing to do: wait a little rather than spin, as the CPU is the bridges' and the
        // learner's too (on one machine both "hosts" share it).
        if !sent && !got {
            std::thread::sleep(Duration::from_micros(50));
        }
    }
    Ok(FLOOD_CHUNKS as f64 / t0.elapsed().as_secs_f64())
}
