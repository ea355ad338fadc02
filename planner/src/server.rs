//! The planner process of the online pipeline: it serves skill requests from the sim workers by
//! CEM, planning every request waiting at that moment in one batched call, and picks up the
//! weights the learner publishes.

use crate::agent::Agent;
use crate::cem::CemConfig;
use anyhow::{bail, Result};
use salt_shared::config_file::overlay_defaults;
use salt_shared::ipc::services::{ipc_error, receive_weights, ResponseNotifiers};
use salt_shared::ipc::{RunServices, SkillResponseHeader, Telemetry, ROLE_PLANNER};
use salt_shared::nn::amx::MatmulPrecision;
use salt_shared::run::{run_section, section};
use salt_shared::salt::Checkpoint;
use serde::Deserialize;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// `[planner]`: every `CemConfig` key (missing ones keep the paper's values), and how the
/// service runs the CEM.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(try_from = "PlannerKeys")]
pub struct PlannerSection {
    pub cem: CemConfig,
    /// CEM threads (0: all cores).
    pub threads: usize,
    /// Most requests planned in one call.
    pub max_batch: usize,
    /// The planner's products: `f32`, or `bf16` inputs with f32 sums on AMX tiles
    /// or AVX512-BF16.
    pub matmul: MatmulPrecision,
}

/// The section as written: the service's own keys, and the rest for `CemConfig`, which refuses
/// keys it does not know.
#[derive(Deserialize)]
struct PlannerKeys {
    #[serde(default = "one_thread")]
    threads: usize,
    #[serde(default = "max_batch")]
    max_batch: usize,
    #[serde(default)]
    matmul: MatmulPrecision,
    #[serde(flatten)]
    cem: toml::Table,
}

fn one_thread() -> usize {
    1
}
fn max_batch() -> usize {
    64
}

impl TryFrom<PlannerKeys> for PlannerSection {
    type Error = String;
    fn try_from(k: PlannerKeys) -> Result<Self, String> {
        let cem = overlay_defaults(k.cem).map_err(|e| format!("{e} (and the service's own: threads, max_batch, matmul)"))?;
        Ok(PlannerSection { cem, threads: k.threads, max_batch: k.max_batch, matmul: k.matmul })
    }
}

impl Default for PlannerSection {
    fn default() -> Self {
        PlannerSection { cem: CemConfig::default(), threads: one_thread(), max_batch: max_batch(), matmul: MatmulPrecision::F32 }
    }
}

impl PlannerSection {
    pub fn validate(&self, src: &str) -> Result<()> {
        self.cem.validate(&format!("{src}: [planner]"))?;
        if !(1..=4096).contains(&self.max_batch) {
            bail!("{src}: [planner] max_batch must be 1 to 4096, got {}", self.max_batch);
        }
        salt_shared::checked_threads(self.threads).map_err(|e| anyhow::anyhow!("{src}: [planner] threads: {e}"))?;
        // Refused before anything starts, not by a planner that then keeps failing.
        if self.matmul == MatmulPrecision::Bf16 {
            salt_shared::nn::amx::check_available().map_err(|e| anyhow::anyhow!("{src}: [planner] matmul = \"bf16\": {e}"))?;
        }
        Ok(())
    }
}

pub fn run_planner(run_file: &Path, known_sections: &[&str], incarnation: u32, stop: &AtomicBool) -> Result<()> {
    let run = run_section(run_file, known_sections)?;
    let cfg: PlannerSection = section(run_file, "planner")?;
    cfg.validate(&run_file.display().to_string())?;
    let cem = &cfg.cem;
    let mut agent = Agent::new(Checkpoint::load(&run.checkpoint)?, cfg.threads)?;
    agent.use_matmul(cfg.matmul).map_err(|e| anyhow::anyhow!("{}: [planner] matmul = \"{}\": {e:#}", run_file.display(), cfg.matmul))?;
    agent.check_planner(cem, &run.checkpoint.display().to_string())?;
    let (sd, gd, zd) = (agent.model.cfg.state_dim, agent.model.cfg.goal_dim, agent.model.cfg.skill_dim);

    let svc = RunServices::open(&run.name, &format!("planner-{incarnation}"))?;
    let skill = svc.skill()?;
    let server = skill.server_builder().initial_max_slice_len(zd).create().map_err(ipc_error("skill server"))?;
    let requests_event = svc.event("skill-requests")?;
    let listener = requests_event.listener_builder().create().map_err(ipc_error("request listener"))?;
    // One wake-up service per worker, so a response wakes only the worker it is for.
    let mut notifiers = ResponseNotifiers::default();
    let weights_service = svc.weights()?;
    let weights = weights_service.subscriber_builder().create().map_err(ipc_error("weights subscriber"))?;
    let telemetry = svc.telemetry()?.publisher_builder().create().map_err(ipc_error("telemetry publisher"))?;
    eprintln!(
        "planner[{incarnation}]: serving run '{}' ({} CEM iterations, population {}, horizon {}, {} thread(s), {} products)",
        run.name,
        cem.iterations,
        cem.population,
        cem.horizon,
        salt_shared::threads_or_all_cores(cfg.threads),
        agent.matmul()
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
            let (skills, plans) = agent.plan(cem, &s0, &goals, &seeds, None);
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
                notifiers.notify(&svc, worker)?;
            }
        }
        if last_tel.elapsed() >= Duration::from_secs(1) {
            let _ = telemetry.send_copy(tel);
            last_tel = Instant::now();
        }
    }
    eprintln!(
        "planner[{incarnation}]: stopped after {} requests in {} batches, {:.2} ms of planning a batch on average",
        tel.requests,
        tel.batches,
        tel.plan_us as f64 / 1e3 / tel.batches.max(1) as f64
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cem::Execute;

    fn parse(text: &str) -> Result<PlannerSection, toml::de::Error> {
        toml::from_str(text)
    }

    #[test]
    fn the_planner_section_reads_the_cem_keys_and_its_own() {
        assert_eq!(parse("").unwrap(), PlannerSection::default());
        assert_eq!(PlannerSection::default().cem, CemConfig::default());
        let p = parse("iterations = 7\nexecute = \"best\"\nmax_skill_rms = 1.2\nthreads = 2\nmax_batch = 8\n").unwrap();
        assert_eq!((p.cem.iterations, p.cem.execute, p.cem.max_skill_rms, p.threads, p.max_batch), (7, Execute::Best, Some(1.2), 2, 8));
        assert_eq!(p.cem.population, CemConfig::default().population);
        let e = parse("iteratons = 7\n").unwrap_err().to_string();
        assert!(e.contains("unknown field `iteratons`") && e.contains("threads, max_batch, matmul"), "{e}");
        assert!(parse("threads = \"two\"\n").is_err());
        let bf16 = parse("matmul = \"bf16\"\n").unwrap();
        assert_eq!(bf16.matmul, MatmulPrecision::Bf16);
        // Accepted where the CPU has a bf16 engine; refused by name before the run starts elsewhere.
        match (salt_shared::nn::amx::check_available(), bf16.validate("run.toml")) {
            (Ok(()), r) => r.unwrap(),
            (Err(_), r) => {
                let e = r.unwrap_err().to_string();
                assert!(e.contains("run.toml: [planner] matmul = \"bf16\"") && e.contains("AMX"), "{e}");
            }
        }
        let e = parse("matmul = \"fp16\"\n").unwrap_err().to_string();
        assert!(e.contains("matmul"), "{e}");
    }

    #[test]
    fn the_planner_section_checks_the_trust_region() {
        let mut ok = PlannerSection::default();
        ok.cem.max_skill_rms = Some(1.2);
        ok.validate("run.toml").unwrap();
        for bad in [0.0, -1.0, f32::NAN] {
            let mut p = PlannerSection::default();
            p.cem.max_skill_rms = Some(bad);
            let err = p.validate("run.toml").unwrap_err().to_string();
            assert!(err.contains("run.toml: [planner]") && err.contains("max_skill_rms must be finite and > 0"), "{err}");
        }
    }
}
