//! `salt dataset ...`, `salt plot maze` and `salt demo`.

use crate::plot::{self, MazePlot, Trajectory};
use crate::progress;
use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use indicatif::{FormattedDuration, HumanDuration};
use salt_shared::Dataset;
use salt_sim::collect::{self, DatasetKind, GenerateOptions};
use salt_sim::controller::Behaviour;
use salt_sim::{EnvConfig, EnvModel};
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Generate a dataset with a behaviour policy (--behaviour scripted|neural, --policy FILE).
    Generate(GenerateArgs),
    /// Print the shape and statistics of a dataset file.
    Info {
        file: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
pub struct GenerateArgs {
    /// Environment preset (antmaze-medium, pointmaze-medium, ...) or a TOML file.
    #[arg(long, default_value = "antmaze-medium")]
    pub env: String,
    /// diverse (random starts and goals) or play (fixed start, random goals).
    #[arg(long, default_value = "diverse")]
    pub kind: DatasetKind,
    /// Episodes to generate; default: enough for 1e6 transitions, as D4RL. At least 1, refused
    /// as it is parsed, before the behaviour policy is loaded.
    #[arg(long)]
    pub episodes: Option<NonZeroUsize>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub workers: Option<NonZeroUsize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Gaussian noise on the controller's actions.
    #[arg(long, default_value_t = 0.1)]
    pub action_noise: f32,
    /// `scripted` (the hand-built gait or PD controller) or `neural` (the ant's MLP policy);
    /// default: neural for the ant, scripted for the point mass.
    #[arg(long)]
    pub behaviour: Option<salt_sim::controller::BehaviourKind>,
    /// A neural behaviour policy file (`salt controller train-ant-policy`); default: the one
    /// built in (models/ant-behaviour.safetensors).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Subcommand)]
pub enum PlotCommand {
    /// Draw the maze, and the trajectories of a dataset if given.
    Maze(MazePlotArgs),
    /// Draw an online run's curve (success rate, loss) from its folder, also while it runs.
    Online(CurvePlotArgs),
    /// Draw a training's learning curve from its `--out` folder (metrics.jsonl), also while it
    /// runs; with `--compare`, several trainings' validation curves in one figure.
    Training(TrainingPlotArgs),
}

#[derive(Args)]
pub struct TrainingPlotArgs {
    /// The training's `--out` folder.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Another training's folder, drawn beside it (repeatable): the validation policy
    /// log-likelihood and action error of each run, one colour each.
    #[arg(long)]
    pub compare: Vec<PathBuf>,
    /// Default: `<run_dir>/learning_curve.png`, or `<run_dir>/compared_curves.png` with `--compare`.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Args)]
pub struct CurvePlotArgs {
    /// The online run's `[run] dir` (default `runs/<name>`).
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Default: `<run_dir>/online_curve.png`.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Args)]
pub struct MazePlotArgs {
    #[arg(long, default_value = "antmaze-medium")]
    pub env: String,
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// At most this many episodes are drawn (evenly spread over the file).
    #[arg(long, default_value_t = 400)]
    pub max_episodes: usize,
    /// Output file, .png or .svg.
    #[arg(long, default_value = "maze.png")]
    pub out: PathBuf,
}

pub fn run(cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Generate(a) => generate(&a).map(|_| ()),
        DatasetCommand::Info { file, json } => info(&file, json),
    }
}

pub fn generate(a: &GenerateArgs) -> Result<Dataset> {
    let cfg = EnvConfig::resolve(&a.env)?;
    let model = EnvModel::new(cfg)?;
    let episodes = a.episodes.map_or_else(|| collect::default_episodes(model.config.max_episode_steps), NonZeroUsize::get);
    let workers = a.workers.map_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()), NonZeroUsize::get);
    if a.out.extension().and_then(|e| e.to_str()) != Some("hdf5") {
        bail!("{}: the output file must end in .hdf5", a.out.display());
    }
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    if !(a.action_noise.is_finite() && (0.0..=2.0).contains(&a.action_noise)) {
        bail!("--action-noise must be in [0, 2], got {}", a.action_noise);
    }
    let behaviour = Behaviour::choose(a.behaviour, a.policy.as_deref(), &model)?;
    eprintln!("behaviour policy: {}", behaviour.describe(model.config.robot));
    let opts = GenerateOptions { kind: a.kind, episodes, workers, seed: a.seed, action_noise: a.action_noise, behaviour };
    let total = (episodes * model.config.max_episode_steps) as u64;
    let pb = progress::bar(total, "transitions");
    // The workers report from their own threads; a line that another is writing is skipped.
    let lines = std::sync::Mutex::new(progress::LogLines::every(progress::LOG_EVERY));
    let (ds, report) = collect::generate(&model, &opts, |n| {
        pb.set_position(n as u64);
        if let Ok(mut lines) = lines.try_lock() {
            lines.tick(&pb, || {
                let elapsed = pb.elapsed();
                format!(
                    "dataset: {n} of {total} transitions after {}, about {} to go",
                    FormattedDuration(elapsed),
                    HumanDuration(progress::time_to_go(elapsed, n as u64, total))
                )
            });
        }
    })?;
    pb.finish_and_clear();
    ds.write_d4rl(&a.out)?;
    eprintln!(
        "wrote {}: {} transitions, {} episodes, {} goals reached, {:.1} s on {} workers ({:.0} transitions/s)",
        a.out.display(),
        report.transitions,
        report.episodes,
        report.goals_reached,
        report.seconds,
        workers,
        report.transitions as f64 / report.seconds
    );
    Ok(ds)
}

pub fn info(file: &Path, json: bool) -> Result<()> {
    let (ds, layout) = Dataset::read(file)?;
    let i = ds.info();
    if json {
        println!("{}", serde_json::to_string_pretty(&i)?);
        return Ok(());
    }
    println!("{} ({layout:?} layout)", file.display());
    println!("  transitions      {}", i.transitions);
    println!("  episodes         {} (length min {} / mean {:.1} / max {})", i.episodes, i.episode_len_min, i.episode_len_mean, i.episode_len_max);
    println!("  observations     ({}, {})", i.transitions, i.obs_dim);
    println!("  actions          ({}, {})  range [{:.3}, {:.3}]", i.transitions, i.act_dim, i.act_min, i.act_max);
    println!("  rewards          sum {:.0}", i.reward_sum);
    println!("  terminals        {}", i.terminals);
    println!("  timeouts         {}", i.timeouts);
    println!("  infos/goal       {}", if i.has_goals { "yes" } else { "no" });
    println!("  infos/qpos,qvel  ({}, {})", i.nq, i.nv);
    let fmt = |v: &[f32]| v.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>().join(" ");
    println!("  obs mean         {}", fmt(&i.obs_mean));
    println!("  obs std          {}", fmt(&i.obs_std));
    println!("  act mean         {}", fmt(&i.act_mean));
    println!("  act std          {}", fmt(&i.act_std));
    for (k, v) in &i.metadata {
        if k != "env_config" {
            println!("  {k:<16} {v}");
        }
    }
    Ok(())
}

/// x/y paths of up to `max` episodes spread evenly over the dataset.
fn dataset_trajectories(ds: &Dataset, max: usize) -> Vec<Trajectory> {
    let eps = ds.episodes();
    let stride = eps.len().div_ceil(max.max(1)).max(1);
    eps.iter()
        .step_by(stride)
        .enumerate()
        .map(|(k, r)| Trajectory {
            xy: r.clone().map(|i| [ds.observation(i)[0] as f64, ds.observation(i)[1] as f64]).collect(),
            color: plot::palette(k),
            label: None,
        })
        .collect()
}

/// Each training folder named for the legend and paired with its metrics: by its last
/// component, or by the whole path where two runs share one (`a/run`, `b/run`).
fn training_runs(first: &Path, others: &[PathBuf]) -> Vec<(String, PathBuf)> {
    let dirs: Vec<&Path> = std::iter::once(first).chain(others.iter().map(PathBuf::as_path)).collect();
    let short = |d: &Path| d.file_name().map_or_else(|| d.display().to_string(), |n| n.to_string_lossy().into_owned());
    let unique = dirs.iter().map(|d| short(d)).collect::<std::collections::HashSet<_>>().len() == dirs.len();
    dirs.iter().map(|d| (if unique { short(d) } else { d.display().to_string() }, d.join("metrics.jsonl"))).collect()
}

pub fn plot(cmd: PlotCommand) -> Result<()> {
    let a = match cmd {
        PlotCommand::Maze(a) => a,
        PlotCommand::Online(o) => {
            let out = o.out.unwrap_or_else(|| o.run_dir.join("online_curve.png"));
            crate::plot::online_curve(&o.run_dir, &out)?;
            eprintln!("wrote {}", out.display());
            return Ok(());
        }
        PlotCommand::Training(t) => {
            let out = if t.compare.is_empty() {
                let out = t.out.unwrap_or_else(|| t.run_dir.join("learning_curve.png"));
                crate::plot::learning_curve(&t.run_dir.join("metrics.jsonl"), &out, true)?;
                out
            } else {
                let out = t.out.unwrap_or_else(|| t.run_dir.join("compared_curves.png"));
                crate::plot::compared_learning_curves(&training_runs(&t.run_dir, &t.compare), &out, true)?;
                out
            };
            eprintln!("wrote {}", out.display());
            return Ok(());
        }
    };
    let cfg = EnvConfig::resolve(&a.env)?;
    let maze = cfg.maze_grid()?;
    let mut trajectories = vec![];
    let mut title = cfg.name.clone();
    if let Some(path) = &a.dataset {
        let (ds, _) = Dataset::read(path)?;
        if ds.obs_dim != cfg.obs_dim() {
            bail!("dataset {}: observations have {} dims, environment '{}' has {}", path.display(), ds.obs_dim, cfg.name, cfg.obs_dim());
        }
        trajectories = dataset_trajectories(&ds, a.max_episodes);
        title = format!(
            "{} — {} ({} of {} episodes)",
            cfg.name,
            path.file_name().unwrap_or_default().to_string_lossy(),
            trajectories.len(),
            ds.episodes().len()
        );
    }
    let p = MazePlot {
        maze: &maze,
        title,
        alpha: if trajectories.len() > 50 { 0.35 } else { 0.9 },
        trajectories,
        start: Some(maze.cell_to_xy(cfg.start_cell)),
        goal: Some(maze.cell_to_xy(cfg.goal_cell)),
    };
    plot::render(&p, &a.out)?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trainings_are_named_by_their_folder_unless_two_share_it() {
        let names = |first: &str, others: &[&str]| -> Vec<String> {
            training_runs(Path::new(first), &others.iter().map(PathBuf::from).collect::<Vec<_>>()).into_iter().map(|r| r.0).collect()
        };
        assert_eq!(names("runs/salt", &["runs/raw"]), ["salt", "raw"]);
        assert_eq!(names("a/run", &["b/run"]), ["a/run", "b/run"]);
        assert_eq!(training_runs(Path::new("runs/salt"), &[])[0].1, Path::new("runs/salt/metrics.jsonl"));
    }
}
