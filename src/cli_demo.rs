//! `salt demo`: the whole offline pipeline on a small budget: generate a dataset with the scripted
//! controller, train a SALT model on it, evaluate it with MPC against the low-level baseline, and
//! draw the coverage, the learning curve and the rollouts.

use crate::cli_dataset::{self, GenerateArgs, MazePlotArgs, PlotCommand};
use crate::{cli_eval, cli_learn};
use anyhow::Result;
use clap::Args;
use salt_sim::collect::DatasetKind;
use std::path::PathBuf;

#[derive(Args)]
pub struct DemoArgs {
    #[arg(long, default_value = "pointmaze-medium")]
    pub env: String,
    /// Episodes of the demo dataset.
    #[arg(long, default_value_t = 200)]
    pub episodes: usize,
    #[arg(long, default_value_t = 5)]
    pub epochs: usize,
    #[arg(long, default_value_t = 200)]
    pub steps_per_epoch: usize,
    #[arg(long, default_value_t = 20)]
    pub trials: usize,
    #[arg(long, default_value_t = 30)]
    pub iterations: usize,
    #[arg(long, default_value = "runs/demo")]
    pub out_dir: PathBuf,
}

pub fn demo(a: DemoArgs) -> Result<()> {
    let data = a.out_dir.join(format!("{}-diverse.hdf5", a.env));
    eprintln!("[1/4] dataset");
    cli_dataset::generate(&GenerateArgs { env: a.env.clone(), kind: DatasetKind::Diverse, episodes: Some(a.episodes), workers: None, seed: 0, action_noise: 0.1, out: data.clone() })?;
    cli_dataset::info(&data, false)?;
    cli_dataset::plot(PlotCommand::Maze(MazePlotArgs { env: a.env.clone(), dataset: Some(data.clone()), max_episodes: 400, out: a.out_dir.join("coverage.png") }))?;
    eprintln!("[2/4] training (small preset)");
    let run = a.out_dir.join("train");
    cli_learn::train_cmd(cli_learn::TrainArgs {
        config: "small".into(),
        dataset: data,
        out: run.clone(),
        resume: None,
        epochs: Some(a.epochs),
        steps_per_epoch: Some(a.steps_per_epoch),
        threads: None,
        val_batches: 4,
        raw_state: false,
        state_kl_weight: None,
    })?;
    eprintln!("[3/4] evaluation (MPC with CEM, and the low-level policy without planning)");
    cli_eval::eval_cmd(cli_eval::EvalArgs {
        checkpoint: Some(run.join("checkpoint.safetensors")),
        bc_checkpoint: None,
        env: a.env,
        trials: a.trials,
        seed: 0,
        success_radius: 1.0,
        method: None,
        iterations: a.iterations,
        population: 100,
        elite_fraction: 0.5,
        horizon: 10,
        warm_start: false,
        batch_envs: 10,
        goal: None,
        threads: 0,
        out: a.out_dir.join("eval"),
        plot_rollouts: 3,
    })?;
    eprintln!("[4/4] done: {}/coverage.png, {}/train/learning_curve.png, {}/eval/rollouts.png", a.out_dir.display(), a.out_dir.display(), a.out_dir.display());
    Ok(())
}
