//! The clients of a running pipeline on this host: asking its supervisor for more sim workers
//! (`salt attach-worker`), and reading its replay statistics (`salt stats`).

use anyhow::{bail, Result};
use iceoryx2::prelude::PortFactory;
use salt_shared::ipc::services::ipc_error;
use salt_shared::ipc::{
    AttachRequest, ReplayStats, RunServices, RunStatus, ATTACH_NOT_MAIN, ATTACH_OK, ATTACH_TOO_MANY_ENVS, MAX_ENVS_PER_WORKER, MAX_WORKERS,
};
use std::time::{Duration, Instant};

/// How long the supervisor may take to answer an attach request.
const ATTACH_TIMEOUT: Duration = Duration::from_secs(10);

/// Ask the supervisor of `run` to start `workers` more sim workers of `envs` environments each;
/// the ids they were given.
pub fn attach_workers(run: &str, workers: u32, envs: u32) -> Result<Vec<u32>> {
    let svc = RunServices::open(run, &format!("attach-{}", std::process::id()))?;
    let control = svc.control()?;
    if control.dynamic_config().number_of_servers() == 0 {
        bail!("no run '{run}' is up on this host (start it with `salt up --config ...`)");
    }
    if workers == 0 || workers as usize > MAX_WORKERS {
        bail!("--workers must be 1 to {MAX_WORKERS}");
    }
    let client = control.client_builder().create().map_err(ipc_error("control client"))?;
    let pending =
        client.send_copy(AttachRequest { workers, envs_per_worker: envs, ..Default::default() }).map_err(ipc_error("cannot ask the supervisor"))?;
    let t0 = Instant::now();
    while t0.elapsed() < ATTACH_TIMEOUT {
        if let Some(resp) = pending.receive().map_err(ipc_error("waiting for the supervisor"))? {
            let r = *resp.payload();
            return match r.error {
                ATTACH_OK => Ok(r.ids[..r.count as usize].to_vec()),
                ATTACH_TOO_MANY_ENVS => bail!("the supervisor refused: a worker runs 1 to {MAX_ENVS_PER_WORKER} environments"),
                ATTACH_NOT_MAIN => bail!(
                    "run '{run}' runs on this host only as sim workers of another host's run (`salt attach-worker --connect`): \
                     attach workers on the main host, or start another `salt attach-worker --connect` here with more --workers after stopping this one"
                ),
                _ => bail!("the supervisor refused: run '{run}' would exceed the {MAX_WORKERS} workers its services allow"),
            };
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    bail!("the supervisor of run '{run}' did not answer within {} s", ATTACH_TIMEOUT.as_secs())
}

/// The latest replay statistics of a running pipeline (`None` if none arrived within `wait`),
/// with its supervisor's status (where each worker runs, the bridge) where there is one.
pub fn read_stats(run: &str, wait: Duration) -> Result<Option<(ReplayStats, Option<RunStatus>)>> {
    let svc = RunServices::open(run, &format!("stats-{}", std::process::id()))?;
    let status = svc.status()?.subscriber_builder().create().map_err(ipc_error("status subscriber"))?;
    let Some(stats) = latest_stats(&svc, wait)? else { return Ok(None) };
    // A subscriber gets the kept sample with the publisher's next send: within its second.
    let (t0, mut last) = (Instant::now(), None);
    while last.is_none() && t0.elapsed() < Duration::from_millis(1500) {
        while let Some(s) = status.receive().map_err(ipc_error("receiving the run's status"))? {
            last = Some(*s.payload());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(Some((stats, last)))
}

fn latest_stats(svc: &RunServices, wait: Duration) -> Result<Option<ReplayStats>> {
    let service = svc.stats()?;
    let sub = service.subscriber_builder().create().map_err(ipc_error("stats subscriber"))?;
    let t0 = Instant::now();
    let mut latest = None;
    while t0.elapsed() < wait {
        while let Some(s) = sub.receive().map_err(ipc_error("receiving stats"))? {
            latest = Some(*s.payload());
        }
        if latest.is_some() {
            break;
        }
        if service.dynamic_config().number_of_publishers() == 0 && t0.elapsed() > Duration::from_millis(500) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(latest)
}
