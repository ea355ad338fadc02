//! `salt up`, `salt attach-worker`, `salt stats` and the hidden `salt process ...` entry points of
//! the learner, planner and sim-worker processes the supervisor launches.

use crate::pipeline::{Event, Finished, Supervisor, Until, SECTIONS};
use crate::progress;
use anyhow::{anyhow, bail, Result};
use clap::{Args, Subcommand};
use indicatif::{FormattedDuration, ProgressBar, ProgressStyle};
use salt_learner::online::{online_checkpoint, OnlineProgress};
use salt_shared::ipc::{host_name_str, ReplayStats, RunStatus};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Args)]
pub struct UpArgs {
    /// The run file: [run] (name, checkpoint, dataset, env, workers, ...) and optional
    /// [worker], [planner], [learner] sections.
    #[arg(long)]
    pub config: PathBuf,
    /// Stop after this many online episodes (default: [run] episodes; 0 runs until Ctrl-C).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub seconds: Option<f64>,
}

#[derive(Args)]
pub struct AttachArgs {
    #[arg(long)]
    pub run: String,
    /// Environments in each new worker.
    #[arg(long, default_value_t = 1)]
    pub envs: u32,
    /// Workers to add.
    #[arg(long, default_value_t = 1)]
    pub workers: u32,
    /// Run the workers on this host for a run on another one: the main host's bridge endpoint
    /// (`tcp/ADDR:PORT`, its [bridge] listen). Needs --config. Runs until Ctrl-C or --seconds.
    #[arg(long, requires = "config")]
    pub connect: Option<String>,
    /// With --connect: this host's copy of the run file (its [run] checkpoint and env, [worker],
    /// and [bridge] credentials, all as paths on this host).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// With --connect: stop after this many seconds.
    #[arg(long, requires = "connect")]
    pub seconds: Option<f64>,
}

#[derive(Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["run", "run_dir"])))]
pub struct StatsArgs {
    /// A running run, by its [run] name: the learner's live statistics.
    #[arg(long)]
    pub run: Option<String>,
    /// A run's folder, running or not: the progress its online checkpoint records (written
    /// every [learner] checkpoint_every episodes and at a stop).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// One JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Seconds to wait for the learner's statistics.
    #[arg(long, default_value_t = 5.0)]
    pub wait: f64,
}

#[derive(Subcommand)]
pub enum ProcessCommand {
    Learner(ProcArgs),
    Planner(ProcArgs),
    Worker(WorkerArgs),
    Bridge(BridgeArgs),
}

#[derive(Args)]
pub struct BridgeArgs {
    #[command(flatten)]
    pub common: ProcArgs,
    #[arg(long, value_enum)]
    pub side: BridgeSide,
    /// The main host's endpoint (remote side).
    #[arg(long)]
    pub connect: Option<String>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum BridgeSide {
    Main,
    Remote,
}

#[derive(Args)]
pub struct ProcArgs {
    #[arg(long)]
    pub config: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub incarnation: u32,
}

#[derive(Args)]
pub struct WorkerArgs {
    #[command(flatten)]
    pub common: ProcArgs,
    #[arg(long)]
    pub id: u32,
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Sessions of this run folder before this one (numbers the chunks apart).
    #[arg(long, default_value_t = 0)]
    pub session: u64,
}

/// A flag set by SIGINT or SIGTERM (one per process: the handler is installed once).
pub fn stop_flag() -> Result<Arc<AtomicBool>> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    if let Some(f) = FLAG.get() {
        return Ok(f.clone());
    }
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed)).map_err(|e| anyhow!("cannot install the signal handler: {e}"))?;
    Ok(FLAG.get_or_init(|| stop).clone())
}

pub fn process(c: ProcessCommand) -> Result<()> {
    let stop = stop_flag()?;
    match c {
        ProcessCommand::Learner(a) => salt_learner::online::run_learner(&a.config, &SECTIONS, a.incarnation, &stop),
        ProcessCommand::Planner(a) => salt_planner::server::run_planner(&a.config, &SECTIONS, a.incarnation, &stop),
        ProcessCommand::Worker(a) => salt_sim::worker::run_worker(&a.common.config, &SECTIONS, a.id, a.common.incarnation, a.session, a.envs, &stop),
        ProcessCommand::Bridge(a) => {
            let side = match a.side {
                BridgeSide::Main => salt_bridge::Side::Main,
                BridgeSide::Remote => salt_bridge::Side::Remote,
            };
            salt_bridge::process::run_bridge(&a.common.config, &SECTIONS, side, a.connect.as_deref(), a.common.incarnation, &stop)
        }
    }
}

fn describe(e: &Event) -> String {
    match e {
        Event::Restarted { role, incarnation, status, delay } if delay.is_zero() => {
            format!("supervisor: {role} exited ({status}); restarted it (incarnation {incarnation})")
        }
        Event::Restarted { role, incarnation, status, delay } => {
            format!("supervisor: {role} exited ({status}) again; restarting it in {:.2} s (incarnation {incarnation})", delay.as_secs_f64())
        }
        Event::Attached { ids } => format!("supervisor: attached worker(s) {ids:?}"),
        Event::AttachedRemote { ids, host } => format!("supervisor: host '{host}' attached worker(s) {ids:?} through the bridge"),
        Event::Stalled { role, silent, kill_in } => format!(
            "supervisor: {role} has sent nothing for {:.0} s (stopped or hung?); it is restarted if still silent in {:.0} s",
            silent.as_secs_f64(),
            kill_in.as_secs_f64()
        ),
        Event::StallKilled { role, silent } => format!("supervisor: {role} stayed silent for {:.0} s; killed it to restart it", silent.as_secs_f64()),
    }
}

/// Above the bar on a terminal; plain lines in logs (a hidden bar prints nothing).
fn say(pb: &ProgressBar, msg: &str) {
    if pb.is_hidden() {
        eprintln!("{msg}");
    } else {
        pb.println(msg);
    }
}

/// Supervise until `until` or a stop, printing the supervisor's events above the bar and
/// `status` (given the workers' env steps/s over the last two seconds) on it.
fn supervise(
    sup: &mut Supervisor,
    until: Until,
    stop: &AtomicBool,
    pb: &ProgressBar,
    mut status: impl FnMut(&Supervisor, f64) -> Option<String>,
) -> Result<Finished> {
    let (mut last_steps, mut last_t, mut steps_per_s) = (0u64, Instant::now(), 0.0);
    let result = sup.run_until(until, stop, |sup, events| {
        for e in events {
            say(pb, &describe(e));
        }
        let steps = sup.worker_totals().env_steps;
        if last_t.elapsed() >= Duration::from_secs(2) {
            steps_per_s = steps.saturating_sub(last_steps) as f64 / last_t.elapsed().as_secs_f64();
            (last_steps, last_t) = (steps, Instant::now());
        }
        if let Some(msg) = status(sup, steps_per_s) {
            pb.set_message(msg);
        }
    });
    if let Ok(Finished::Stopped) = result {
        say(pb, "supervisor: stopping (Ctrl-C or SIGTERM)");
    }
    result
}

pub fn up(a: UpArgs) -> Result<()> {
    if let Some(s) = a.seconds.filter(|s| !(s.is_finite() && *s > 0.0)) {
        bail!("--seconds must be a positive, finite duration, got {s}");
    }
    let stop = stop_flag()?;
    let mut sup = Supervisor::start(&a.config)?;
    let dir = sup.dir();
    let budget = a.episodes.unwrap_or(sup.run.episodes);
    eprintln!(
        "run '{}': learner, planner and {} sim worker(s) x {} env(s) of {}; folder {} (logs in {}/logs)",
        sup.run.name,
        sup.run.workers,
        sup.run.envs_per_worker,
        sup.run.env,
        dir.display(),
        dir.display()
    );
    let pb = if budget > 0 { ProgressBar::new(budget) } else { ProgressBar::new_spinner() };
    pb.set_style(
        ProgressStyle::with_template(if budget > 0 {
            "{elapsed_precise} [{bar:30}] {pos}/{len} episodes  {msg}"
        } else {
            "{elapsed_precise} {spinner} {msg}"
        })
        .expect("static template")
        .progress_chars("=> "),
    );
    let until = Until { episodes: budget, seconds: a.seconds };
    let mut lines = progress::LogLines::every(progress::LOG_EVERY);
    let result = supervise(&mut sup, until, &stop, &pb, |sup, steps_per_s| {
        let s = sup.stats?;
        pb.set_position(s.episodes.min(budget.max(1)));
        let msg = format!(
            "{:.0} steps/s | success {:.0}% (last {}), final distance {} | replay {}/{} | EM {} | v{} | {} workers | {} restarts",
            steps_per_s,
            100.0 * s.recent_success_rate,
            s.recent_episodes,
            final_distance_text(&s),
            s.size,
            s.capacity,
            s.em_steps,
            s.weights_version,
            sup.workers(),
            sup.restarts
        );
        let budget_text = if budget > 0 { format!(" of {budget}") } else { String::new() };
        lines.tick(&pb, || format!("{} episodes{budget_text} after {}: {msg}", s.episodes, FormattedDuration(pb.elapsed())));
        Some(msg)
    });
    pb.finish_and_clear();
    eprintln!("supervisor: shutting down (the learner writes its checkpoint and replay snapshot)");
    let unclean = sup.shutdown(Duration::from_secs(20));
    // Taken after the learner's last update, so it counts every chunk it stored.
    if let Some(s) = sup.stats {
        eprintln!("{}", stats_table(&sup.run.name, &s, Some(&sup.status())));
    }
    match crate::plot::online_curve(&dir, &dir.join("online_curve.png")) {
        Ok(()) => eprintln!("wrote {}", dir.join("online_curve.png").display()),
        Err(e) => eprintln!("no learning curve: {e:#}"),
    }
    eprintln!("online checkpoint: {}", online_checkpoint(&dir).display());
    result?;
    if !unclean.is_empty() {
        // A worker that could not deliver its finished episodes says so in its log and exits 1.
        bail!("the run did not stop cleanly; data may be lost:\n  {}", unclean.join("\n  "));
    }
    Ok(())
}

pub fn attach_worker(a: AttachArgs) -> Result<()> {
    if let (Some(connect), Some(config)) = (&a.connect, &a.config) {
        return join_run(&a, connect, config);
    }
    let ids = crate::pipeline::client::attach_workers(&a.run, a.workers, a.envs)?;
    println!("attached worker(s) {ids:?} to run '{}' ({} env(s) each)", a.run, a.envs);
    Ok(())
}

/// `salt attach-worker --connect`: this host's bridge and workers for a run on another host,
/// supervised here until Ctrl-C or `--seconds`.
fn join_run(a: &AttachArgs, connect: &str, config: &std::path::Path) -> Result<()> {
    if let Some(s) = a.seconds.filter(|s| !(s.is_finite() && *s > 0.0)) {
        bail!("--seconds must be a positive, finite duration, got {s}");
    }
    let run = salt_shared::run::run_section(config, &SECTIONS)?;
    if run.name != a.run {
        bail!("{}: [run] name is '{}', not the --run '{}' to join", config.display(), run.name, a.run);
    }
    let stop = stop_flag()?;
    let mut sup = Supervisor::join(config, connect, a.workers, a.envs)?;
    let dir = sup.dir();
    eprintln!(
        "run '{}' at {connect}: {} sim worker(s) x {} env(s) on this host, through this host's bridge; logs in {}/logs",
        a.run,
        a.workers,
        a.envs,
        dir.display()
    );
    let pb = ProgressBar::new_spinner();
    pb.set_style(ProgressStyle::with_template("{elapsed_precise} {spinner} {msg}").expect("static template"));
    let until = Until { episodes: 0, seconds: a.seconds };
    let mut lines = progress::LogLines::every(progress::LOG_EVERY);
    let result = supervise(&mut sup, until, &stop, &pb, |sup, steps_per_s| {
        let (totals, b) = (sup.worker_totals(), sup.bridge.unwrap_or_default());
        let msg = format!(
            "{steps_per_s:.0} steps/s | {} episodes | bridge: {} chunks out, {} acknowledged, {} skills ({} timed out), weights v{} | {} workers | {} restarts",
            totals.episodes,
            b.chunks,
            b.acks,
            b.skill_replies,
            b.skill_timeouts,
            totals.weights_version,
            sup.workers(),
            sup.restarts
        );
        lines.tick(&pb, || format!("after {}: {msg}", FormattedDuration(pb.elapsed())));
        Some(msg)
    });
    pb.finish_and_clear();
    eprintln!("supervisor: shutting down (workers wait for the acknowledgement of their last chunks)");
    let unclean = sup.shutdown(Duration::from_secs(20));
    result?;
    if !unclean.is_empty() {
        bail!("this host's part of the run did not stop cleanly; unacknowledged chunks may be lost:\n  {}", unclean.join("\n  "));
    }
    Ok(())
}

/// Where a worker runs, as `salt stats` names it.
fn host_of(status: Option<&RunStatus>, worker: u32) -> String {
    let Some(st) = status else { return "?".into() };
    let n = st.workers as usize;
    match st.worker_ids[..n].iter().position(|&id| id == worker) {
        Some(i) => match host_name_str(&st.worker_hosts[i]) {
            h if h.is_empty() => "main".into(),
            h => h,
        },
        None => "?".into(),
    }
}

pub fn stats_json(run: &str, s: &ReplayStats, status: Option<&RunStatus>) -> serde_json::Value {
    let n = s.workers as usize;
    let workers: Vec<serde_json::Value> = (0..n)
        .map(|i| serde_json::json!({"worker": s.worker_ids[i], "host": host_of(status, s.worker_ids[i]), "chunks": s.worker_chunks[i], "worker_weights_version": s.worker_weights_version[i], "planner_weights_version": s.planner_weights_version[i]}))
        .collect();
    let bridge = status.filter(|st| st.bridge_up == 1).map(|st| {
        let b = st.bridge;
        serde_json::json!({"chunks": b.chunks, "acks": b.acks, "weights": b.weights, "telemetry": b.telemetry, "skill_requests": b.skill_requests,
            "skill_replies": b.skill_replies, "skill_timeouts": b.skill_timeouts, "attaches": b.attaches, "attaches_refused": b.attaches_refused,
            "refused_peers": b.refused_peers, "dropped_foreign_run": b.dropped_foreign_run, "dropped_malformed": b.dropped_malformed})
    });
    serde_json::json!({
        "run": run, "size": s.size, "capacity": s.capacity, "chunks_stored": s.chunks_stored, "duplicates_dropped": s.duplicates_dropped,
        "episodes": s.episodes, "oldest_episode": s.oldest_episode, "newest_episode": s.newest_episode, "env_steps": s.env_steps,
        "em_steps": s.em_steps, "weights_version": s.weights_version, "online_fraction": s.online_fraction, "offline_fraction": 1.0 - s.online_fraction,
        "recent_episodes": s.recent_episodes, "recent_success_rate": s.recent_success_rate, "recent_mean_return": s.recent_mean_return,
        "recent_mean_final_distance": s.recent_final_distance(),
        "last_loss": s.last_loss, "skipped_updates": s.skipped_updates, "learner_incarnation": s.learner_incarnation, "weights_publish_us": s.weights_publish_us, "workers": workers,
        "restarts": status.map(|st| st.restarts), "bridge": bridge,
    })
}

fn final_distance_text(s: &ReplayStats) -> String {
    s.recent_final_distance().map_or("n/a".into(), |d| format!("{d:.2} m"))
}

pub fn stats_table(run: &str, s: &ReplayStats, status: Option<&RunStatus>) -> String {
    let mut t = format!(
        "run '{run}': replay {}/{} chunks ({:.1}% full), {} stored ever, {} duplicates dropped\n\
         episodes {} (oldest in buffer: {}, newest: {}), {} env steps, {} EM steps, weights v{} (publish {:.0} us)\n\
         batches: {:.0}% offline / {:.0}% online; last loss {}; {} episodes without EM steps (learner behind); learner incarnation {}\n\
         recent {} episodes: success {:.1}%, mean return {:.2}, mean final distance {}\n\
         worker  host                 chunks   worker weights   planner weights\n",
        s.size,
        s.capacity,
        100.0 * s.size as f64 / s.capacity.max(1) as f64,
        s.chunks_stored,
        s.duplicates_dropped,
        s.episodes,
        s.oldest_episode,
        s.newest_episode,
        s.env_steps,
        s.em_steps,
        s.weights_version,
        s.weights_publish_us,
        100.0 * (1.0 - s.online_fraction),
        100.0 * s.online_fraction,
        if s.last_loss.is_finite() { format!("{:.2}", s.last_loss) } else { "n/a (no EM step yet)".into() },
        s.skipped_updates,
        s.learner_incarnation,
        s.recent_episodes,
        100.0 * s.recent_success_rate,
        s.recent_mean_return,
        final_distance_text(s)
    );
    for i in 0..s.workers as usize {
        t += &format!(
            "{:>6}  {:<18} {:>8} {:>16} {:>17}\n",
            s.worker_ids[i],
            host_of(status, s.worker_ids[i]),
            s.worker_chunks[i],
            format!("v{}", s.worker_weights_version[i]),
            format!("v{}", s.planner_weights_version[i])
        );
    }
    if let Some(b) = status.filter(|st| st.bridge_up == 1).map(|st| st.bridge) {
        t += &format!(
            "bridge: {} chunks in, {} acknowledgements out, {} weights versions out, {} skill requests ({} answered, {} timed out); \
             {} hosts attached, {} refused (other binary or model), {} peers refused (credentials); dropped {} of other runs, {} malformed\n",
            b.chunks,
            b.acks,
            b.weights,
            b.skill_requests,
            b.skill_replies,
            b.skill_timeouts,
            b.attaches,
            b.attaches_refused,
            b.refused_peers,
            b.dropped_foreign_run,
            b.dropped_malformed
        );
    }
    t
}

pub fn stats(a: StatsArgs) -> Result<()> {
    let Some(run) = a.run else {
        let dir = a.run_dir.expect("clap requires --run or --run-dir");
        return checkpointed_stats(&dir, a.json);
    };
    if !(a.wait.is_finite() && (0.0..=3600.0).contains(&a.wait)) {
        bail!("--wait must be 0 to 3600 seconds, got {}", a.wait);
    }
    match crate::pipeline::client::read_stats(&run, Duration::from_secs_f64(a.wait))? {
        Some((s, st)) if a.json => println!("{}", stats_json(&run, &s, st.as_ref())),
        Some((s, st)) => print!("{}", stats_table(&run, &s, st.as_ref())),
        None => bail!("no statistics from run '{run}' within {:.1} s: is it up (`salt up`)?", a.wait),
    }
    Ok(())
}

/// `salt stats --run-dir`: how far a run came, from its online checkpoint (a run that has
/// written none yet has collected nothing).
fn checkpointed_stats(dir: &std::path::Path, json: bool) -> Result<()> {
    if !dir.is_dir() {
        bail!("{}: no such run folder", dir.display());
    }
    let progress = OnlineProgress::read(dir)?;
    let p = progress.unwrap_or_default();
    let checkpoint = online_checkpoint(dir);
    if json {
        println!(
            "{}",
            serde_json::json!({"run_dir": dir, "checkpoint": progress.map(|_| &checkpoint), "episodes": p.episodes, "em_steps": p.em_steps, "weights_version": p.weights_version})
        );
    } else if progress.is_some() {
        println!(
            "run folder {}: {} episodes collected, {} online EM steps, weights v{} (as {} records them)",
            dir.display(),
            p.episodes,
            p.em_steps,
            p.weights_version,
            checkpoint.display()
        );
    } else {
        println!("run folder {}: no online checkpoint yet ({}), so no episodes collected", dir.display(), checkpoint.display());
    }
    Ok(())
}
