//! The planner process of the online pipeline: it serves skill requests from the sim workers by
//! CEM, planning every request waiting at that moment in one batched call, and picks up the
//! weights the learner publishes.

use crate::agent::Agent;
use crate::cem::{CemConfig, Execute};
use anyhow::{bail, Result};
use salt_shared::ipc::services::{ipc_error, receive_weights, response_event_name};
use salt_shared::ipc::{RunServices, SkillResponseHeader, Telemetry, ROLE_PLANNER};
use salt_shared::run::{run_section, section};
use salt_shared::salt::Checkpoint;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerSection {
    /// CEM iterations per decision (100 when collecting, per the paper).
    pub iterations: usize,
    pub population: usize,
    pub elite_fraction: f64,
    /// Skills per planned sequence.
    pub horizon: usize,
    pub min_std: f32,
    /// Trust region on the whitened skills (`CemConfig::max_skill_rms`); absent: none.
    pub max_skill_rms: Option<f32>,
    /// `mean` (the paper) or `best` (`CemConfig::execute`).
    pub execute: Execute,
    /// CEM threads (0: all cores).
    pub threads: usize,
    /// Most requests planned in one call.
    pub max_batch: usize,
}

impl Default for PlannerSection {
    fn default() -> Self {
        let c = CemConfig::default();
        PlannerSection {
            iterations: c.iterations,
            population: c.population,
            elite_fraction: c.elite_fraction,
            horizon: c.horizon,
            min_std: c.min_std,
            max_skill_rms: c.max_skill_rms,
            execute: c.execute,
            threads: 1,
            max_batch: 64,
        }
    }
}

impl PlannerSection {
    pub fn cem(&self) -> CemConfig {
        CemConfig {
            population: self.population,
            elite_fraction: self.elite_fraction,
            iterations: self.iterations,
            horizon: self.horizon,
            min_std: self.min_std,
            warm_start: false,
            max_skill_rms: self.max_skill_rms,
            execute: self.execute,
        }
    }
    pub fn validate(&self, src: &str) -> Result<()> {
        self.cem().validate(&format!("{src}: [planner]"))?;
        if !(1..=4096).contains(&self.max_batch) {
            bail!("{src}: [planner] max_batch must be 1 to 4096, got {}", self.max_batch);
        }
        salt_shared::checked_threads(self.threads).map_err(|e| anyhow::anyhow!("{src}: [planner] threads: {e}"))?;
        Ok(())
    }
}

pub fn run_planner(run_file: &Path, known_sections: &[&str], incarnation: u32, stop: &AtomicBool) -> Result<()> {
    let run = run_section(run_file, known_sections)?;
    let cfg: PlannerSection = section(run_file, "planner")?;
    cfg.validate(&run_file.display().to_string())?;
    let cem = cfg.cem();
    let mut agent = Agent::new(Checkpoint::load(&run.checkpoint)?, cfg.threads)?;
    let (sd, gd, zd) = (agent.model.cfg.state_dim, agent.model.cfg.goal_dim, agent.model.cfg.skill_dim);

    let svc = RunServices::open(&run.name, &format!("planner-{incarnation}"))?;
    let skill = svc.skill()?;
    let server = skill.server_builder().initial_max_slice_len(zd).create().map_err(ipc_error("skill server"))?;
    let requests_event = svc.event("skill-requests")?;
    let listener = requests_event.listener_builder().create().map_err(ipc_error("request listener"))?;
    // One wake-up service per worker, so a response wakes only the worker it is for.
    let mut notifiers = std::collections::HashMap::new();
    let weights_service = svc.weights()?;
    let weights = weights_service.subscriber_builder().create().map_err(ipc_error("weights subscriber"))?;
    let telemetry = svc.telemetry()?.publisher_builder().create().map_err(ipc_error("telemetry publisher"))?;
    eprintln!(
        "planner[{incarnation}]: serving run '{}' ({} CEM iterations, population {}, horizon {})",
        run.name, cem.iterations, cem.population, cem.horizon
    );

    let mut tel = Telemetry { role: ROLE_PLANNER, id: incarnation, pid: std::process::id(), ..Default::default() };
    let mut last_tel = Instant::now();
    let (mut s0, mut goals, mut seeds) = (Vec::new(), Vec::new(), Vec::new());
    let mut batch = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        // Newest weights, if the learner published since the last look.
        if let Some(v) = receive_weights(&weights, agent.params().len(), "planner", |w| agent.set_params(w))? {
            tel.weights_version = v;
        }
        while batch.len() < cfg.max_batch {
            match server.receive().map_err(ipc_error("receiving skill requests"))? {
                Some(req) if req.payload().len() == sd + gd => batch.push(req),
                Some(req) => eprintln!(
                    "planner: dropped a request of {} floats from worker {} (expected {})",
                    req.payload().len(),
                    req.user_header().worker,
                    sd + gd
                ),
                None => break,
            }
        }
        if !batch.is_empty() {
            s0.clear();
            goals.clear();
            seeds.clear();
            for req in &batch {
                s0.extend_from_slice(&req.payload()[..sd]);
                goals.extend_from_slice(&req.payload()[sd..]);
                seeds.push(req.user_header().seed);
            }
            let t0 = Instant::now();
            let (skills, plans) = agent.plan(&cem, &s0, &goals, &seeds, None);
            let compute_us = t0.elapsed().as_micros() as u32;
            tel.plan_us += compute_us as u64;
            tel.batches += 1;
            tel.requests += batch.len() as u64;
            let n = batch.len() as u32;
            let mut answered = std::collections::BTreeSet::new();
            for ((req, z), plan) in batch.drain(..).zip(&skills).zip(&plans) {
                let worker = req.user_header().worker;
                answered.insert(worker);
                let Ok(mut resp) = req.loan_slice_uninit(zd) else {
                    continue;
                };
                *resp.user_header_mut() = SkillResponseHeader {
                    env_slot: req.user_header().env_slot,
                    batch_size: n,
                    weights_version: tel.weights_version,
                    plan_score: plan.best_score,
                    compute_us,
                };
                // A worker that died meanwhile is no error: its replacement asks again.
                let _ = resp.write_from_slice(z).send();
            }
            for worker in answered {
                if let std::collections::hash_map::Entry::Vacant(slot) = notifiers.entry(worker) {
                    let service = svc.event(&response_event_name(worker))?;
                    slot.insert((service.notifier_builder().create().map_err(ipc_error("response notifier"))?, service));
                }
                let _ = notifiers[&worker].0.notify();
            }
        }
        if last_tel.elapsed() >= Duration::from_secs(1) {
            let _ = telemetry.send_copy(tel);
            last_tel = Instant::now();
        }
    }
    eprintln!("planner[{incarnation}]: stopped after {} requests in {} batches", tel.requests, tel.batches);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_planner_section_carries_and_checks_the_trust_region() {
        let ok = PlannerSection { max_skill_rms: Some(1.2), ..PlannerSection::default() };
        ok.validate("run.toml").unwrap();
        assert_eq!(ok.cem().max_skill_rms, Some(1.2));
        assert_eq!(PlannerSection::default().cem(), CemConfig { iterations: 100, ..CemConfig::default() });
        for bad in [0.0, -1.0, f32::NAN] {
            let err = PlannerSection { max_skill_rms: Some(bad), ..PlannerSection::default() }.validate("run.toml").unwrap_err().to_string();
            assert!(err.contains("run.toml: [planner]") && err.contains("max_skill_rms must be finite and > 0"), "{err}");
        }
    }
}
