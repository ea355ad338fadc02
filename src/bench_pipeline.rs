//! `salt bench pipeline`: arguments and the printed table; the measurement is
//! `crate::pipeline::bench`.

use crate::pipeline::bench::{self, PipelineBench};
use anyhow::Result;
use clap::Args;

#[derive(Args)]
pub struct PipelineBenchArgs {
    /// Worker counts to measure, in order.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    pub workers: Vec<usize>,
    #[arg(long, default_value = "antmaze-medium")]
    pub env: String,
    /// Model preset (weights are freshly initialised: throughput does not depend on them).
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// CEM iterations per decision (the paper collects with 100).
    #[arg(long, default_value_t = 100)]
    pub iterations: usize,
    #[arg(long, default_value_t = 1)]
    pub envs_per_worker: usize,
    /// Measured seconds per worker count (after a warm-up).
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    #[arg(long, default_value_t = 4.0)]
    pub warmup: f64,
    /// Skip the iceoryx2-versus-Unix-socket transfer comparison.
    #[arg(long)]
    pub no_transfer: bool,
    /// One JSON object per worker count (the last line is the largest count).
    #[arg(long)]
    pub json: bool,
    /// Local workers against the same workers on another "host" (an iceoryx2 domain of its
    /// own, joined by the run's bridges over Zenoh on 127.0.0.1), one after the other; with
    /// --json one row per mode ("mode": "local" or "bridged").
    #[arg(long)]
    pub remote: bool,
}

pub fn bench_pipeline(a: PipelineBenchArgs) -> Result<()> {
    let b = PipelineBench {
        workers: a.workers.clone(),
        env: a.env.clone(),
        preset: a.preset.clone(),
        iterations: a.iterations,
        envs_per_worker: a.envs_per_worker,
        seconds: a.seconds,
        warmup: a.warmup,
        transfer: !a.no_transfer,
    };
    if a.remote {
        return bench_remote(&a, &b);
    }
    let say = |w: usize| eprintln!("measuring {w} worker(s) x {} env(s) of {} for {:.0} s ...", a.envs_per_worker, a.env, a.seconds);
    if let (Some(&w), false) = (a.workers.first(), a.json) {
        say(w);
    }
    let mut next = 0;
    let (rows, transfers) = bench::run(&b, |r| {
        next += 1;
        if a.json {
            println!("{}", serde_json::to_string(r).expect("a row serialises"));
        }
        if let (Some(&w), false) = (a.workers.get(next), a.json) {
            say(w);
        }
    })?;
    if !a.json {
        println!(
            "{:>7} {:>12} {:>13} {:>13} {:>15} {:>14} {:>12} {:>10}",
            "workers", "env steps/s", "IPC us/step", "sim us/step", "skill ms/req", "CEM ms/batch", "publish us", "overhead"
        );
        for r in &rows {
            println!(
                "{:>7} {:>12.0} {:>13.2} {:>13.1} {:>15.1} {:>14.1} {:>12.0} {:>9.2}%",
                r.workers,
                r.env_steps_per_s,
                r.ipc_us_per_step,
                r.sim_us_per_step,
                r.planner_ms_per_request,
                r.planner_compute_ms_per_batch,
                r.weights_publish_us.unwrap_or(0.0),
                100.0 * r.pipeline_loss_fraction
            );
        }
    }
    for t in &transfers {
        if a.json {
            eprintln!("{}", serde_json::to_string(t)?);
        } else {
            println!(
                "{} ({} KiB): iceoryx2 {:.0} msg/s ({:.2} GB/s), Unix socket {:.0} msg/s ({:.2} GB/s): {:.1}x",
                t.transfer,
                t.bytes / 1024,
                t.iceoryx2_msgs_per_s,
                t.iceoryx2_gb_per_s,
                t.unix_socket_msgs_per_s,
                t.unix_socket_gb_per_s,
                t.speedup
            );
        }
    }
    Ok(())
}

fn bench_remote(a: &PipelineBenchArgs, b: &PipelineBench) -> Result<()> {
    if !a.json {
        eprintln!(
            "measuring local and bridged workers ({:?} x {} env(s) of {}, {} CEM iterations) for {:.0} s each, then the chunk throughput ...",
            a.workers, a.envs_per_worker, a.env, a.iterations, a.seconds
        );
    }
    let rows = crate::pipeline::bench_remote::run(b, |r| {
        if a.json {
            println!("{}", serde_json::to_string(r).expect("a row serialises"));
        } else {
            eprintln!("measured {} x {}", r.workers, r.mode);
        }
    })?;
    if !a.json {
        println!(
            "{:>8} {:>7} {:>12} {:>14} {:>17} {:>11} {:>17} {:>16}",
            "mode", "workers", "env steps/s", "skill RTT us", "of it CEM us", "chunks/s", "bridge CPU/wall", "bridge us/step"
        );
        for r in &rows {
            println!(
                "{:>8} {:>7} {:>12.0} {:>14.0} {:>17.0} {:>11.0} {:>17} {:>16}",
                r.mode,
                r.workers,
                r.env_steps_per_s,
                r.skill_rtt_us,
                r.planner_compute_us_per_batch,
                r.chunks_per_s,
                r.bridge_cpu_fraction.map_or("-".into(), |f| format!("{:.1}%", 100.0 * f)),
                r.bridge_cpu_us_per_env_step.map_or("-".into(), |u| format!("{u:.1}"))
            );
        }
        for pair in rows.chunks(2) {
            if let [l, r] = pair {
                println!(
                    "{} worker(s): bridged/local env steps/s {:.2}x, chunks/s {:.2}x",
                    l.workers,
                    r.env_steps_per_s / l.env_steps_per_s,
                    r.chunks_per_s / l.chunks_per_s
                );
            }
        }
    }
    Ok(())
}
