//! Joining a run from another host: the remote host asks the main host's bridge for worker ids
//! (`salt/<run>/attach`), saying which binary it runs and the model's dimensions. The main host's
//! bridge refuses a different binary or other dimensions, and otherwise has its supervisor
//! reserve the ids, so that no two workers of a run, on any host, share one.

use crate::link::Dims;
use anyhow::{anyhow, bail, Context, Result};
use bytemuck::{Pod, Zeroable};
use salt_shared::ipc::{host_name_str, ATTACH_NOT_MAIN, ATTACH_OK, ATTACH_TOO_MANY_ENVS, HOST_NAME_BYTES, MAX_ENVS_PER_WORKER, MAX_WORKERS};
use sha2::{Digest, Sha256};
use std::io::Read;
use std::time::Duration;
use zenoh::Wait;

/// The other host runs another build of `salt`.
pub const ATTACH_OTHER_BINARY: u32 = 10;
/// The other host's checkpoint has other dimensions than the main host's.
pub const ATTACH_OTHER_MODEL: u32 = 11;
/// The main host's bridge could not reach its supervisor.
pub const ATTACH_NO_SUPERVISOR: u32 = 12;

/// Remote host -> main host's bridge.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
#[repr(C)]
pub struct AttachAsk {
    pub workers: u32,
    pub envs_per_worker: u32,
    /// SHA-256 of the asking host's `salt` executable.
    pub binary: [u8; 32],
    pub host: [u8; HOST_NAME_BYTES],
    pub dims: [u64; 6],
}

/// Main host's bridge -> remote host: the ids and session (error `ATTACH_OK`), or why not, with
/// the main host's binary and dimensions for the message.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
#[repr(C)]
pub struct AttachAnswer {
    pub error: u32,
    pub count: u32,
    pub ids: [u32; MAX_WORKERS],
    pub session: u64,
    pub binary: [u8; 32],
    pub dims: [u64; 6],
}

impl Dims {
    fn to_wire(self) -> [u64; 6] {
        [self.chunk_floats, self.num_params, self.request_floats, self.skill_floats, self.obs_dim, self.act_dim].map(|d| d as u64)
    }
}

const DIM_NAMES: [&str; 6] = ["chunk floats", "parameters", "skill-request floats", "skill floats", "observation dim", "action dim"];

/// SHA-256 of the running executable: both hosts must run the same build.
pub fn binary_id() -> Result<[u8; 32]> {
    let exe = std::env::current_exe().context("cannot find the salt executable")?;
    let mut f = std::fs::File::open(&exe).with_context(|| format!("cannot read {}", exe.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).with_context(|| format!("cannot read {}", exe.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().into())
}

fn hex(b: &[u8]) -> String {
    b.iter().take(8).map(|x| format!("{x:02x}")).collect()
}

impl AttachAsk {
    pub fn new(workers: u32, envs_per_worker: u32, binary: [u8; 32], host: &str, dims: Dims) -> Self {
        AttachAsk { workers, envs_per_worker, binary, host: salt_shared::ipc::host_name_bytes(host), dims: dims.to_wire() }
    }

    /// The main host's verdict before its supervisor is asked: `Some(answer)` refuses.
    pub fn refusal(&self, binary: &[u8; 32], dims: Dims) -> Option<AttachAnswer> {
        let refuse = |error| Some(AttachAnswer { error, binary: *binary, dims: dims.to_wire(), ..Default::default() });
        if &self.binary != binary {
            return refuse(ATTACH_OTHER_BINARY);
        }
        if self.dims != dims.to_wire() {
            return refuse(ATTACH_OTHER_MODEL);
        }
        None
    }
}

impl AttachAnswer {
    /// The ids and session, or the refusal in words.
    pub fn result(&self, ask: &AttachAsk, run: &str) -> Result<(Vec<u32>, u64)> {
        match self.error {
            ATTACH_OK if self.count as usize <= MAX_WORKERS => Ok((self.ids[..self.count as usize].to_vec(), self.session)),
            ATTACH_OTHER_BINARY => bail!(
                "the main host of run '{run}' runs another salt binary (sha256 {}..., this host {}...): build the same commit on both",
                hex(&self.binary),
                hex(&ask.binary)
            ),
            ATTACH_OTHER_MODEL => {
                let diffs: Vec<String> = (0..6)
                    .filter(|&i| self.dims[i] != ask.dims[i])
                    .map(|i| format!("{} {} there, {} here", DIM_NAMES[i], self.dims[i], ask.dims[i]))
                    .collect();
                bail!("the main host of run '{run}' has a checkpoint of other dimensions ({}): copy its checkpoint here", diffs.join(", "))
            }
            ATTACH_TOO_MANY_ENVS => bail!("the main host refused: a worker runs 1 to {MAX_ENVS_PER_WORKER} environments"),
            ATTACH_NOT_MAIN => bail!("the bridge answering for run '{run}' is not on the main host"),
            ATTACH_NO_SUPERVISOR => bail!("the main host's bridge of run '{run}' could not reach its supervisor"),
            _ => bail!("the main host refused: run '{run}' would exceed the {MAX_WORKERS} workers its services allow"),
        }
    }
}

/// Ask the main host's bridge at `connect` for worker ids (`zenoh`: this host's remote-side
/// configuration, which carries the credentials).
pub fn ask(zenoh: zenoh::Config, run: &str, ask: &AttachAsk, connect: &str, timeout: Duration) -> Result<(Vec<u32>, u64)> {
    let session = zenoh::open(zenoh).wait().map_err(|e| anyhow!("cannot open a Zenoh session to {connect}: {e}"))?;
    // Zenoh connects in the background: a query sent before the link is up reaches no one.
    let t0 = std::time::Instant::now();
    while !crate::link::has_peer(&session) {
        if t0.elapsed() > timeout {
            bail!(
                "cannot reach run '{run}' at {connect} within {:.0} s: is `salt up` running there with a [bridge] section that listens on it, \
                 and do both hosts' credentials files hold the same user:password? (the main host's logs/bridge.log lists refused peers)",
                timeout.as_secs_f64()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // A bridge whose link just came up may not have told us of its queryable yet: a query that
    // ends with no reply is asked again until the timeout.
    while t0.elapsed() < timeout {
        let replies = session
            .get(format!("salt/{run}/attach"))
            .payload(bytemuck::bytes_of(ask).to_vec())
            .timeout(timeout.saturating_sub(t0.elapsed()))
            .wait()
            .map_err(|e| anyhow!("cannot ask {connect} to attach: {e}"))?;
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            let bytes = sample.payload().to_bytes();
            if bytes.len() != size_of::<AttachAnswer>() {
                bail!("the main host's bridge at {connect} answered with {} bytes, not an attach answer: another version of salt?", bytes.len());
            }
            let answer: AttachAnswer = bytemuck::pod_read_unaligned(&bytes);
            return answer.result(ask, run);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    bail!(
        "the main host at {connect} is reachable but no bridge of run '{run}' answered within {:.0} s: is that the run's name there?",
        timeout.as_secs_f64()
    )
}

/// This host's name, for `salt stats` on the main host (the iceoryx2 domain is added where one is
/// set, so two "hosts" on one machine are told apart).
pub fn host_label() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most buf.len() bytes into the buffer we own.
    let name = if unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0 {
        let end = buf.iter().position(|&c| c == 0).unwrap_or(buf.len());
        String::from_utf8_lossy(&buf[..end]).into_owned()
    } else {
        "unknown-host".into()
    };
    match salt_shared::ipc::services::domain_from_env() {
        Ok(Some(d)) => format!("{name}/{d}"),
        _ => name,
    }
}

/// The label as sent (cut to what a message holds).
pub fn host_label_sent() -> String {
    host_name_str(&salt_shared::ipc::host_name_bytes(&host_label()))
}

#[cfg(test)]
mod tests {
    use super::*;

    const DIMS: Dims = Dims { chunk_floats: 900, num_params: 5000, request_floats: 10, skill_floats: 8, obs_dim: 29, act_dim: 8 };

    #[test]
    fn other_binaries_and_models_are_refused_by_name() {
        let ours = [7u8; 32];
        let ask = AttachAsk::new(2, 1, ours, "hostb", DIMS);
        assert_eq!(ask.refusal(&ours, DIMS), None);
        let e = ask.refusal(&[8u8; 32], DIMS).unwrap().result(&ask, "r").unwrap_err().to_string();
        assert!(e.contains("another salt binary") && e.contains("0808") && e.contains("0707"), "{e}");
        let theirs = Dims { num_params: 6000, obs_dim: 31, ..DIMS };
        let e = ask.refusal(&ours, theirs).unwrap().result(&ask, "r").unwrap_err().to_string();
        assert!(e.contains("parameters 6000 there, 5000 here") && e.contains("observation dim 31 there, 29 here"), "{e}");
        assert!(!e.contains("action dim"), "{e}");
        let ok = AttachAnswer {
            error: ATTACH_OK,
            count: 2,
            ids: {
                let mut i = [0; MAX_WORKERS];
                i[..2].copy_from_slice(&[4, 5]);
                i
            },
            session: 3,
            ..Default::default()
        };
        assert_eq!(ok.result(&ask, "r").unwrap(), (vec![4, 5], 3));
        assert!(AttachAnswer { count: 99, ..ok }.result(&ask, "r").is_err(), "a count past the ids is refused, not sliced");
    }

    #[test]
    fn the_host_label_fits_a_message() {
        assert!(!host_label_sent().is_empty() && host_label_sent().len() <= HOST_NAME_BYTES);
    }
}
