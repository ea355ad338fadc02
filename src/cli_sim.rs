//! `salt bench sim` and `salt controller ...`.

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use salt_sim::controller::dagger::{self, DaggerOptions};
use salt_sim::controller::{self, ant::AntGait, tune, Behaviour};
use salt_sim::{bench, EnvConfig, EnvModel};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Env steps/s (one thread and all threads) against raw mj_step of the same model.
    Sim(SimBenchArgs),
    /// ms per EM step of the SALT model and achieved GFLOP/s, beside PyTorch if installed.
    Learner(crate::cli_learn::LearnerBenchArgs),
    /// ms per CEM iteration and per decision, beside PyTorch if installed.
    Planner(crate::cli_eval::PlannerBenchArgs),
    /// The online pipeline with 1, 2 and 4 sim workers: env steps/s, IPC cost, planner latency,
    /// weight publishing, overhead; and iceoryx2 against a Unix socket.
    Pipeline(crate::bench_pipeline::PipelineBenchArgs),
}

#[derive(Args)]
pub struct SimBenchArgs {
    /// Environments to measure (default: antmaze-medium and pointmaze-medium).
    #[arg(long)]
    pub env: Vec<String>,
    /// Env steps per thread per repeat.
    #[arg(long, default_value_t = 4000)]
    pub steps: usize,
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Print one JSON object per measurement instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Also time Gymnasium-Robotics' environment of the same name, one round after each of ours
    /// on one thread (bench/gym_sim.py), if this python can import gymnasium_robotics.
    #[arg(long, default_value = "python3")]
    pub python: String,
}

#[derive(Subcommand)]
pub enum ControllerCommand {
    /// Success rate of a behaviour policy (--behaviour scripted|neural, --policy FILE) from the
    /// start to the goal cell.
    Eval(ControllerEvalArgs),
    /// Tune the ant gait by CEM in an open arena and write the parameters.
    TuneAnt(TuneArgs),
    /// Train the neural ant behaviour policy by DAgger against the scripted gait.
    TrainAntPolicy(TrainPolicyArgs),
}

#[derive(Args)]
pub struct TrainPolicyArgs {
    /// Mazes to collect in (repeat the flag; episodes cycle through them). Success is measured
    /// in the first.
    #[arg(long, default_values_t = ["antmaze-medium".to_string()])]
    pub env: Vec<String>,
    #[arg(long, default_value_t = 12)]
    pub iterations: usize,
    /// Episodes collected per iteration.
    #[arg(long, default_value_t = 60)]
    pub episodes: usize,
    #[arg(long, default_value_t = 1000)]
    pub episode_steps: usize,
    /// Adam steps after each iteration's collection.
    #[arg(long, default_value_t = 4000)]
    pub train_steps: usize,
    #[arg(long, default_value_t = 512)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    /// Hidden layer widths, comma-separated.
    #[arg(long, default_value = "256,256", value_delimiter = ',')]
    pub hidden: Vec<usize>,
    /// Gaussian noise on executed actions during collection (labels stay clean).
    #[arg(long, default_value_t = 0.1)]
    pub action_noise: f32,
    /// Start-to-goal trials after each iteration.
    #[arg(long, default_value_t = 20)]
    pub eval_trials: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value = "models/ant-behaviour.safetensors")]
    pub out: PathBuf,
}

#[derive(Args)]
pub struct ControllerEvalArgs {
    #[arg(long, default_value = "antmaze-medium")]
    pub env: String,
    #[arg(long, default_value_t = 50)]
    pub trials: usize,
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Override the environment's success radius.
    #[arg(long)]
    pub success_radius: Option<f64>,
    /// `scripted` (the hand-built gait or PD controller) or `neural` (the ant's MLP policy);
    /// default: neural for the ant, scripted for the point mass.
    #[arg(long)]
    pub behaviour: Option<salt_sim::controller::BehaviourKind>,
    /// A neural behaviour policy file (`salt controller train-ant-policy`); default: the one
    /// built in (models/ant-behaviour.safetensors).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct TuneArgs {
    #[arg(long, default_value_t = 10)]
    pub iterations: usize,
    #[arg(long, default_value_t = 32)]
    pub population: usize,
    #[arg(long, default_value_t = 120)]
    pub steps: usize,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    #[arg(long, default_value = "sim/params/ant_gait.toml")]
    pub out: PathBuf,
}

pub fn bench(cmd: BenchCommand) -> Result<()> {
    let a = match cmd {
        BenchCommand::Sim(a) => a,
        BenchCommand::Learner(a) => return crate::cli_learn::bench_learner(a),
        BenchCommand::Planner(a) => return crate::cli_eval::bench_planner(a),
        BenchCommand::Pipeline(a) => return crate::bench_pipeline::bench_pipeline(a),
    };
    let envs = if a.env.is_empty() { vec!["antmaze-medium".into(), "pointmaze-medium".into()] } else { a.env };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut thread_counts = vec![1];
    if cores > 1 {
        thread_counts.push(cores);
    }
    if !a.json {
        println!(
            "{:<18} {:>7} {:>14} {:>14} {:>16} {:>10} {:>16} {:>8}",
            "env", "threads", "env steps/s", "per thread", "raw mj_step/s", "overhead", "Gymnasium st/s", "ratio"
        );
    }
    for name in &envs {
        let model = EnvModel::new(EnvConfig::resolve(name)?)?;
        let args = ["--env".to_string(), name.clone(), "--steps".into(), a.steps.to_string()];
        let mut gym = salt_shared::paired_script::PairedScript::start(&a.python, "bench/gym_sim.py", &args);
        for &t in &thread_counts {
            // Gymnasium steps one environment in one process: paired with our one-thread rounds.
            let r = bench::bench(&model, t, a.steps, a.repeats, || gym.as_mut().filter(|_| t == 1)?.round()?["env_steps_per_s"].as_f64())?;
            if a.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                let opt = |v: Option<f64>, digits: usize| v.map_or("-".to_string(), |x| format!("{x:.digits$}"));
                println!(
                    "{:<18} {:>7} {:>14.0} {:>14.0} {:>16.0} {:>9.1}% {:>16} {:>8}",
                    r.env,
                    r.threads,
                    r.env_steps_per_s,
                    r.env_steps_per_s_per_thread,
                    r.raw_mj_steps_per_s,
                    100.0 * r.overhead_fraction,
                    opt(r.gymnasium_env_steps_per_s, 0),
                    opt(r.gymnasium_ratio, 2)
                );
            }
        }
    }
    Ok(())
}

pub fn controller(cmd: ControllerCommand) -> Result<()> {
    match cmd {
        ControllerCommand::Eval(a) => {
            let cfg = EnvConfig::resolve_with_radius(&a.env, a.success_radius)?;
            if !(1..=100_000).contains(&a.trials) {
                anyhow::bail!("--trials must be 1 to 100000, got {}", a.trials);
            }
            let radius = cfg.success_radius;
            let model = EnvModel::new(cfg)?;
            let behaviour = Behaviour::choose(a.behaviour, a.policy.as_deref(), &model)?;
            let results = controller::evaluate(&model, &behaviour, a.trials, a.seed)?;
            let ok: Vec<_> = results.iter().filter_map(|r| r.steps_to_goal).collect();
            let mean_steps = ok.iter().sum::<usize>() as f64 / ok.len().max(1) as f64;
            let mean_dist = results.iter().map(|r| r.final_distance).sum::<f64>() / results.len().max(1) as f64;
            let name = behaviour.describe(model.config.robot);
            let summary = serde_json::json!({
                "env": a.env, "behaviour": name, "policy": a.policy, "policy_sha256": behaviour.sha256(),
                "trials": a.trials, "seeds": format!("{}..{}", a.seed, a.seed + a.trials as u64),
                "success_radius": radius, "successes": ok.len(),
                "success_rate": ok.len() as f64 / a.trials as f64, "mean_steps_to_goal": mean_steps,
                "mean_final_distance": mean_dist,
            });
            if a.json {
                println!("{summary}");
            } else {
                println!(
                    "{} ({name}): {}/{} trials reached the goal (radius {radius}) within {} steps; mean {:.0} steps; seeds {}..{}",
                    a.env,
                    ok.len(),
                    a.trials,
                    model.config.max_episode_steps,
                    mean_steps,
                    a.seed,
                    a.seed + a.trials as u64
                );
            }
            Ok(())
        }
        ControllerCommand::TrainAntPolicy(a) => train_ant_policy(a),
        ControllerCommand::TuneAnt(a) => {
            let start = AntGait::shipped()?;
            let (best, score) = tune::tune(&start, a.iterations, a.population, a.steps, a.seed, |it, s, _| {
                eprintln!("iteration {it}: best mean speed along command {:.3} m/step", s)
            })?;
            let text = format!(
                "# Tuned by `salt controller tune-ant --iterations {} --population {} --steps {} --seed {}`: score {score:.4} m/step\n{}",
                a.iterations,
                a.population,
                a.steps,
                a.seed,
                toml::to_string(&best)?
            );
            std::fs::write(&a.out, text).with_context(|| format!("cannot write {}", a.out.display()))?;
            eprintln!("wrote {}", a.out.display());
            Ok(())
        }
    }
}

fn train_ant_policy(a: TrainPolicyArgs) -> Result<()> {
    let models = a.env.iter().map(|e| EnvModel::new(EnvConfig::resolve(e)?)).collect::<Result<Vec<_>>>()?;
    let opts = DaggerOptions {
        iterations: a.iterations,
        episodes_per_iteration: a.episodes,
        episode_steps: a.episode_steps,
        train_steps: a.train_steps,
        batch: a.batch,
        lr: a.lr,
        hidden: a.hidden.clone(),
        action_noise: a.action_noise,
        eval_trials: a.eval_trials,
        seed: a.seed,
    };
    let pb = crate::progress::bar(a.iterations as u64, "DAgger iterations");
    let (mut policy, reports) = dagger::train(&models, &opts, |r| {
        pb.suspend(|| eprintln!(
            "iteration {:>2}: beta {:.3}, {} new states ({} in all), action MSE train {:.4} / held-out {:.4}, {}: {:.0}% success, {:.2} m mean final distance ({:.0} s)",
            r.iteration, r.beta, r.new_states, r.aggregate_states, r.train_mse, r.heldout_mse, a.env[0], 100.0 * r.success_rate, r.mean_final_distance, r.seconds
        ));
        pb.inc(1);
    })?;
    pb.finish_and_clear();
    let command: Vec<String> = std::env::args().collect();
    policy.info.insert("command".into(), command.join(" "));
    policy.save(&a.out)?;
    let last = reports.last().expect("at least one iteration");
    eprintln!(
        "wrote {}: {} after {} iterations ({:.0}% success on {})",
        a.out.display(),
        policy.describe(),
        reports.len(),
        100.0 * last.success_rate,
        a.env[0]
    );
    Ok(())
}
