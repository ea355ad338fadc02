//! `salt demo`: the whole system on a small budget: generate a dataset with the scripted
//! controller, train a SALT model on it, evaluate it with MPC against the low-level baseline, draw
//! the coverage, the learning curve and the rollouts, then finetune it online for a few episodes
//! with the full pipeline (supervisor, learner, planner, two sim workers over iceoryx2).

use crate::cli_dataset::{self, GenerateArgs, MazePlotArgs, PlotCommand};
use crate::{cli_eval, cli_inspect, cli_learn, cli_pipeline};
use anyhow::{Context, Result};
use clap::Args;
use salt_sim::collect::DatasetKind;
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct DemoArgs {
    #[arg(long, default_value = "pointmaze-medium")]
    pub env: String,
    /// Episodes of the demo dataset.
    #[arg(long, default_value = "200")]
    pub episodes: NonZeroUsize,
    #[arg(long, default_value_t = 5)]
    pub epochs: usize,
    #[arg(long, default_value_t = 200)]
    pub steps_per_epoch: usize,
    #[arg(long, default_value_t = 20)]
    pub trials: usize,
    #[arg(long, default_value_t = 30)]
    pub iterations: usize,
    /// Online episodes of the finetuning stage (0 skips it).
    #[arg(long, default_value_t = 20)]
    pub online_episodes: u64,
    #[arg(long, default_value = "runs/demo")]
    pub out_dir: PathBuf,
}

pub fn demo(a: DemoArgs) -> Result<()> {
    let data = a.out_dir.join(format!("{}-diverse.hdf5", a.env));
    eprintln!("[1/5] dataset");
    cli_dataset::generate(&GenerateArgs {
        env: a.env.clone(),
        kind: DatasetKind::Diverse,
        episodes: Some(a.episodes),
        workers: None,
        seed: 0,
        action_noise: 0.1,
        behaviour: None,
        policy: None,
        out: data.clone(),
    })?;
    cli_dataset::info(&data, false)?;
    cli_dataset::plot(PlotCommand::Maze(MazePlotArgs {
        env: a.env.clone(),
        dataset: Some(data.clone()),
        max_episodes: 400,
        out: a.out_dir.join("coverage.png"),
    }))?;
    eprintln!("[2/5] training (small preset)");
    let run = a.out_dir.join("train");
    cli_learn::train_cmd(cli_learn::TrainArgs {
        config: "small".into(),
        dataset: data.clone(),
        out: run.clone(),
        resume: None,
        checkpoint_minutes: 10.0,
        epochs: Some(a.epochs),
        steps: None,
        steps_per_epoch: Some(a.steps_per_epoch),
        threads: None,
        val_batches: 4,
        raw_state: false,
        state_kl_weight: None,
        skill_e_step: None,
        lr_final_scale: None,
        policy_hidden: None,
        matmul: None,
        score_target: None,
    })?;
    // What the trained model knows, on its validation episodes (explains the success rates).
    cli_inspect::inspect_cmd(cli_inspect::InspectArgs {
        checkpoint: run.join("checkpoint.safetensors"),
        dataset: data.clone(),
        env: None,
        replay_windows: 64,
        windows: 512,
        json: false,
    })?;
    eprintln!("[3/5] evaluation (MPC with CEM, and the low-level policy without planning)");
    // The demo trains a new model each time, so an earlier run's trials are not its own.
    let eval_dir = a.out_dir.join("eval");
    if eval_dir.exists() {
        std::fs::remove_dir_all(&eval_dir).with_context(|| format!("cannot clear {}", eval_dir.display()))?;
    }
    cli_eval::eval_cmd(cli_eval::EvalArgs {
        checkpoint: Some(run.join("checkpoint.safetensors")),
        bc_checkpoint: None,
        env: a.env.clone(),
        trials: a.trials,
        seed: 0,
        success_radius: 1.0,
        method: None,
        iterations: a.iterations,
        population: 100,
        elite_fraction: 0.5,
        horizon: 10,
        batch_envs: 10,
        max_steps: None,
        action: Default::default(),
        goal: None,
        threads: 0,
        matmul: salt_shared::nn::amx::MatmulPrecision::F32,
        out: eval_dir,
        plot_rollouts: 3,
        resume: false,
    })?;
    if a.online_episodes > 0 {
        eprintln!("[4/5] online finetuning: supervisor, learner, planner and 2 sim workers over iceoryx2");
        let online = a.out_dir.join("online");
        if online.exists() {
            std::fs::remove_dir_all(&online).with_context(|| format!("cannot clear {}", online.display()))?;
        }
        std::fs::create_dir_all(&online)?;
        let run_file = online.join("demo-run.toml");
        let abs = |p: &Path| std::fs::canonicalize(p).with_context(|| format!("cannot resolve {}", p.display()));
        std::fs::write(
            &run_file,
            format!(
                "[run]\nname = \"demo-{}\"\ncheckpoint = \"{}\"\ndataset = \"{}\"\nenv = \"{}\"\nworkers = 2\nenvs_per_worker = 1\ndir = \"{}\"\n\n[planner]\niterations = {}\n",
                std::process::id(),
                abs(&run.join("checkpoint.safetensors"))?.display(),
                abs(&data)?.display(),
                a.env,
                abs(&online)?.display(),
                a.iterations
            ),
        )?;
        cli_pipeline::up(cli_pipeline::UpArgs { config: run_file, episodes: Some(a.online_episodes), seconds: None })?;
    }
    eprintln!(
        "[5/5] done: {d}/coverage.png, {d}/train/learning_curve.png, {d}/eval/rollouts.png{}",
        if a.online_episodes > 0 { format!(", {}/online/online_curve.png", a.out_dir.display()) } else { String::new() },
        d = a.out_dir.display()
    );
    Ok(())
}
