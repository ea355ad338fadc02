//! `salt bench pipeline`: the real pipeline (supervisor, learner, planner, N sim workers) on
//! this machine for each worker count, measured from the processes' own telemetry: env steps/s,
//! IPC time per env step, the skill latency a worker sees, the weight-publish cost, and the
//! pipeline overhead (time in IPC calls and copies over MuJoCo stepping time). Then chunk and
//! weight transfers over iceoryx2 against a plain Unix-socket copy of the same bytes.

use crate::pipeline::Supervisor;
use anyhow::{anyhow, Context, Result};
use iceoryx2::prelude::*;
use salt_shared::ipc::services::ipc_error;
use salt_shared::ipc::RunServices;
use salt_shared::salt::{Checkpoint, Normalizer, SaltConfig, SaltModel};
use salt_sim::collect::{generate, DatasetKind, GenerateOptions};
use salt_sim::{EnvConfig, EnvModel};
use serde::Serialize;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// What to measure.
#[derive(Clone, Debug)]
pub struct PipelineBench {
    /// Worker counts, in order.
    pub workers: Vec<usize>,
    pub env: String,
    /// Model preset (weights freshly initialised: throughput does not depend on them).
    pub preset: String,
    /// CEM iterations per decision.
    pub iterations: usize,
    pub envs_per_worker: usize,
    /// Measured seconds per worker count, after `warmup` seconds.
    pub seconds: f64,
    pub warmup: f64,
    /// Also compare iceoryx2 with a Unix socket on chunk- and weights-sized messages.
    pub transfer: bool,
}

/// One worker count's measurement.
#[derive(Clone, Debug, Serialize)]
pub struct PipelineRow {
    pub workers: usize,
    pub envs_per_worker: usize,
    pub env: String,
    pub cem_iterations: usize,
    pub seconds: f64,
    pub env_steps_per_s: f64,
    pub ipc_us_per_step: f64,
    pub sim_us_per_step: f64,
    /// Skill latency a worker sees: request to response.
    pub planner_ms_per_request: f64,
    pub planner_compute_ms_per_batch: f64,
    pub requests_per_batch: f64,
    pub weights_publish_us: Option<f64>,
    /// Time in IPC calls and copies over MuJoCo stepping time.
    pub pipeline_loss_fraction: f64,
}

/// One message size through iceoryx2 and through a Unix socket (median of 3 rounds each).
#[derive(Clone, Debug, Serialize)]
pub struct TransferRow {
    pub transfer: &'static str,
    pub bytes: usize,
    pub iceoryx2_msgs_per_s: f64,
    pub unix_socket_msgs_per_s: f64,
    pub iceoryx2_gb_per_s: f64,
    pub unix_socket_gb_per_s: f64,
    pub speedup: f64,
}

/// Run the measurements (the roles are started from the running executable, as `salt up`
/// starts them, so this runs inside `salt`); `row` sees each worker count's row as soon as it is measured.
pub fn run(b: &PipelineBench, mut row: impl FnMut(&PipelineRow)) -> Result<(Vec<PipelineRow>, Vec<TransferRow>)> {
    let env = EnvConfig::resolve(&b.env)?;
    let dir = tempfile::tempdir()?;
    let (data, ck, num_params) = artifacts(dir.path(), &env, &b.preset)?;
    let chunk_floats = Checkpoint::load(&ck)?.config.model.chunk_floats();
    let mut rows = vec![];
    for &w in &b.workers {
        let r = measure(dir.path(), b, w, &data, &ck)?;
        row(&r);
        rows.push(r);
    }
    let mut transfers = vec![];
    if b.transfer {
        for (what, floats, n) in [("chunk", chunk_floats, 20_000), ("weights", num_params, 200)] {
            let (ice, sock) = transfer_rates(floats, n, 3, what)?;
            let gb = |r: f64| r * floats as f64 * 4.0 / 1e9;
            transfers.push(TransferRow {
                transfer: what,
                bytes: floats * 4,
                iceoryx2_msgs_per_s: ice,
                unix_socket_msgs_per_s: sock,
                iceoryx2_gb_per_s: gb(ice),
                unix_socket_gb_per_s: gb(sock),
                speedup: ice / sock,
            });
        }
    }
    Ok((rows, transfers))
}

/// A dataset and a freshly initialised checkpoint for the bench run.
pub(crate) fn artifacts(dir: &Path, env: &EnvConfig, preset: &str) -> Result<(PathBuf, PathBuf, usize)> {
    let model = EnvModel::new(env.clone())?;
    let opts = GenerateOptions {
        kind: DatasetKind::Diverse,
        episodes: 8,
        workers: 2,
        seed: 0,
        action_noise: 0.1,
        behaviour: salt_sim::controller::Behaviour::Scripted,
    };
    let (ds, _) = generate(&model, &opts, |_| {})?;
    let data = dir.join("bench.hdf5");
    ds.write_d4rl(&data)?;
    let mut config = SaltConfig::preset(preset)?;
    config.bind_data_dims(ds.obs_dim, ds.act_dim, "bench dataset")?;
    let m = SaltModel::new(&config.model);
    let ck =
        Checkpoint { norm: Normalizer::fit(&ds, config.model.goal_dim), params: m.layout.init(0), adam: None, state: Default::default(), config };
    let path = dir.join("bench.safetensors");
    ck.save(&path)?;
    Ok((data, path, m.num_params()))
}

fn measure(dir: &Path, a: &PipelineBench, workers: usize, data: &Path, ck: &Path) -> Result<PipelineRow> {
    let name = format!("bench-{}-{workers}", std::process::id());
    let run_dir = dir.join(&name);
    let run_file = dir.join(format!("{name}.toml"));
    std::fs::write(
        &run_file,
        format!(
            "[run]\nname = \"{name}\"\ncheckpoint = \"{}\"\ndataset = \"{}\"\nenv = \"{}\"\nworkers = {workers}\nenvs_per_worker = {}\ndir = \"{}\"\n\n[planner]\niterations = {}\nthreads = 1\n",
            ck.display(), data.display(), a.env, a.envs_per_worker, run_dir.display(), a.iterations
        ),
    )?;
    let mut sup = Supervisor::start(&run_file)?;
    let settle = |sup: &mut Supervisor, secs: f64| -> Result<()> {
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < secs {
            for e in sup.poll()? {
                eprintln!("bench: {e:?}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(())
    };
    settle(&mut sup, a.warmup)?;
    let (w0, p0, t0) = (sup.worker_totals(), sup.planner_telemetry().unwrap_or_default(), Instant::now());
    settle(&mut sup, a.seconds)?;
    let (w1, p1, secs) = (sup.worker_totals(), sup.planner_telemetry().unwrap_or_default(), t0.elapsed().as_secs_f64());
    let stats = sup.stats;
    for problem in sup.shutdown(Duration::from_secs(20)) {
        eprintln!("supervisor: {problem}");
    }
    let w = w1.since(&w0);
    let p = p1.since(&p0);
    if w.env_steps == 0 {
        anyhow::bail!("no env steps in {secs:.0} s with {workers} worker(s): see the logs in {}", run_dir.join("logs").display());
    }
    Ok(PipelineRow {
        workers,
        envs_per_worker: a.envs_per_worker,
        env: a.env.clone(),
        cem_iterations: a.iterations,
        seconds: secs,
        env_steps_per_s: w.env_steps as f64 / secs,
        ipc_us_per_step: w.ipc_us as f64 / w.env_steps as f64,
        sim_us_per_step: w.sim_us as f64 / w.env_steps as f64,
        planner_ms_per_request: w.wait_us as f64 / 1e3 / w.decisions.max(1) as f64,
        planner_compute_ms_per_batch: p.plan_us as f64 / 1e3 / p.batches.max(1) as f64,
        requests_per_batch: p.requests as f64 / p.batches.max(1) as f64,
        weights_publish_us: stats.map(|s| s.weights_publish_us as f64),
        pipeline_loss_fraction: w.ipc_us as f64 / w.sim_us.max(1) as f64,
    })
}

/// Messages per second and GB/s through iceoryx2 (copy into a loaned sample, copy out at the
/// subscriber) and through a Unix socket (write, read into a buffer), median of `repeats`.
fn transfer_rates(floats: usize, messages: usize, repeats: usize, tag: &str) -> Result<(f64, f64)> {
    let mut ice = vec![];
    let mut sock = vec![];
    for r in 0..repeats {
        ice.push(iceoryx_transfer(floats, messages, &format!("{tag}-{r}"))?);
        sock.push(socket_transfer(floats, messages)?);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    Ok((med(&mut ice), med(&mut sock)))
}

fn iceoryx_transfer(floats: usize, messages: usize, tag: &str) -> Result<f64> {
    let run = format!("xfer-{}-{tag}", std::process::id());
    let open = |svc: &RunServices| {
        svc.node
            .service_builder(&format!("salt/{}/transfer", svc.run).as_str().try_into().map_err(ipc_error("transfer service name"))?)
            .publish_subscribe::<[f32]>()
            .subscriber_max_buffer_size(8)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(ipc_error("transfer service"))
    };
    let rx_run = run.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let receiver = std::thread::spawn(move || -> Result<f64> {
        let svc = RunServices::open(&rx_run, "rx")?;
        let service = open(&svc)?;
        let sub = service.subscriber_builder().create().map_err(ipc_error("transfer subscriber"))?;
        ready_tx.send(()).ok();
        let mut local = vec![0f32; floats];
        let mut got = 0;
        let mut check = 0f32;
        while got < messages {
            match sub.receive().map_err(ipc_error("transfer receive"))? {
                Some(s) => {
                    local.copy_from_slice(s.payload());
                    check += local[floats - 1];
                    got += 1;
                }
                None => std::hint::spin_loop(),
            }
        }
        Ok(check as f64)
    });
    ready_rx.recv().context("receiver thread")?;
    let svc = RunServices::open(&run, "tx")?;
    let service = open(&svc)?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(floats)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(ipc_error("transfer publisher"))?;
    while service.dynamic_config().number_of_subscribers() == 0 {
        std::thread::yield_now();
    }
    let src: Vec<f32> = (0..floats).map(|i| i as f32).collect();
    let t0 = Instant::now();
    let mut sent = 0;
    while sent < messages {
        let sample = publisher.loan_slice_uninit(floats).map_err(ipc_error("transfer loan"))?;
        // Until the subscriber's connection is set up, a send reaches no one: send it again.
        if sample.write_from_slice(&src).send().map_err(ipc_error("transfer send"))? > 0 {
            sent += 1;
        }
    }
    receiver.join().map_err(|_| anyhow!("receiver panicked"))??;
    Ok(messages as f64 / t0.elapsed().as_secs_f64())
}

fn socket_transfer(floats: usize, messages: usize) -> Result<f64> {
    let (mut a, mut b) = std::os::unix::net::UnixStream::pair()?;
    let bytes = floats * 4;
    let receiver = std::thread::spawn(move || -> std::io::Result<()> {
        let mut buf = vec![0u8; bytes];
        for _ in 0..messages {
            b.read_exact(&mut buf)?;
        }
        Ok(())
    });
    let src: Vec<u8> = (0..bytes).map(|i| i as u8).collect();
    let t0 = Instant::now();
    for _ in 0..messages {
        a.write_all(&src)?;
    }
    receiver.join().map_err(|_| anyhow!("receiver panicked"))??;
    Ok(messages as f64 / t0.elapsed().as_secs_f64())
}
