//! The bridge as a role of a run (`salt process bridge`), started and restarted by a supervisor:
//! on the main host beside the learner and the planner (`salt up` with a `[bridge]` section), on
//! another host beside its sim workers (`salt attach-worker --connect`). It reads the run file's
//! `[run]` and `[bridge]`, takes the model's dimensions from the checkpoint, and publishes its
//! counters about once a second, which is also how its supervisor knows it is alive.

use crate::bridge::run;
use crate::config::BridgeSection;
use crate::link::{BridgeOptions, Dims, Side};
use anyhow::{anyhow, Result};
use salt_shared::ipc::services::{domain_from_env, ipc_error};
use salt_shared::ipc::RunServices;
use salt_shared::run::{optional_section, run_section};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// The run file's `[bridge]` section, checked; an error naming the file where it is absent.
pub fn bridge_section(run_file: &Path) -> Result<BridgeSection> {
    let src = run_file.display().to_string();
    let section: BridgeSection =
        optional_section(run_file, "bridge")?.ok_or_else(|| anyhow!("{src}: no [bridge] section (listen, credentials) to bridge the run with"))?;
    section.validate(&src)?;
    Ok(section)
}

/// The options of this host's bridge for the run file (`connect`: the main host's endpoint, on
/// a remote host), with the section they came from.
pub fn options(run_file: &Path, known_sections: &[&str], side: Side, connect: Option<&str>) -> Result<(BridgeOptions, BridgeSection)> {
    let run = run_section(run_file, known_sections)?;
    let section = bridge_section(run_file)?;
    let ck = salt_shared::salt::Checkpoint::load(&run.checkpoint)?;
    let opts = BridgeOptions {
        run: run.name,
        side,
        dims: Dims::of(&ck.config.model),
        zenoh: section.zenoh_config(side, connect)?,
        domain: domain_from_env()?,
        skill_timeout: Duration::from_secs_f64(section.skill_timeout_s),
        binary: crate::attach::binary_id()?,
        weights_every: Duration::from_secs_f64(section.weights_every_s),
    };
    Ok((opts, section))
}

/// Run this host's bridge until `stop`.
pub fn run_bridge(run_file: &Path, known_sections: &[&str], side: Side, connect: Option<&str>, incarnation: u32, stop: &AtomicBool) -> Result<()> {
    crate::refusals::log_refusals();
    let (opts, section) = options(run_file, known_sections, side, connect)?;
    let svc = RunServices::open(&opts.run, &format!("bridge-{incarnation}"))?;
    let reports = svc.bridge_reports()?.publisher_builder().create().map_err(ipc_error("bridge report publisher"))?;
    match side {
        Side::Main => eprintln!("bridge[{incarnation}] of run '{}': listening on {} for remote hosts", opts.run, section.listen),
        Side::Remote => eprintln!("bridge[{incarnation}] of run '{}': connecting to {}", opts.run, connect.unwrap_or("?")),
    }
    let last = run(&opts, stop, |c| {
        let _ = reports.send_copy(*c);
    })?;
    eprintln!(
        "bridge[{incarnation}]: stopped; carried {} chunks, {} acknowledgements, {} weights versions, {} skill requests ({} answered, {} timed out); dropped {} of other runs and {} malformed; refused {} peers",
        last.chunks,
        last.acks,
        last.weights,
        last.skill_requests,
        last.skill_replies,
        last.skill_timeouts,
        last.dropped_foreign_run,
        last.dropped_malformed,
        last.refused_peers
    );
    Ok(())
}
