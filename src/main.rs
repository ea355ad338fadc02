//! `salt`: the command-line front end (datasets, training, evaluation, plots, benchmarks, scripted
//! controllers) and the supervisor of the online pipeline (`up`, `attach-worker`, `stats`).

mod bench_pipeline;
mod cli_checkpoint;
mod cli_dataset;
mod cli_demo;
mod cli_eval;
mod cli_inspect;
mod cli_learn;
mod cli_pipeline;
mod cli_results;
mod cli_sim;
mod pipeline;
mod plot;
mod progress;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "salt", version, about = "SALT: state- and temporally-abstracted latent skills for temporal planning")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The built-in default job: dataset -> training -> MPC evaluation -> plots -> online finetuning, on a small budget.
    Demo(cli_demo::DemoArgs),
    /// Generate and inspect offline datasets (D4RL layout; D4RL and Minari files are read too).
    #[command(subcommand)]
    Dataset(cli_dataset::DatasetCommand),
    /// Render pictures.
    #[command(subcommand)]
    Plot(cli_dataset::PlotCommand),
    /// Train the SALT world model offline (EM on the ELBO) from a dataset.
    Train(cli_learn::TrainArgs),
    /// Train the behaviour-cloning baseline (an MLP policy on the same data).
    TrainBc(cli_learn::BcArgs),
    /// What a checkpoint knows: position in its abstract states, score-model accuracy on posterior and imagined states.
    Inspect(cli_inspect::InspectArgs),
    /// A checkpoint without its Adam moments (weights, normalisation, training state): for shipping, or resuming elsewhere.
    Export(cli_checkpoint::ExportArgs),
    /// Evaluate a checkpoint with MPC (CEM planning) and the low-level-policy baseline, BC, or OPOSM.
    Eval(cli_eval::EvalArgs),
    /// Experiments that take SALT's decision apart, beside the paper's path (docs/antmaze-diagnosis.md).
    #[command(subcommand)]
    Probe(ProbeCommand),
    /// Evaluation folders side by side: a markdown table (or JSON) and a chart of success rates.
    Results(cli_results::ResultsArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(cli_sim::BenchCommand),
    /// Scripted behaviour controllers: measure and tune them.
    #[command(subcommand)]
    Controller(cli_sim::ControllerCommand),
    /// Online finetuning: launch learner, planner and sim workers from a run file and watch them.
    Up(cli_pipeline::UpArgs),
    /// Add sim workers to a running pipeline.
    AttachWorker(cli_pipeline::AttachArgs),
    /// Replay-buffer statistics of a running pipeline.
    Stats(cli_pipeline::StatsArgs),
    /// The processes `salt up` launches (not for direct use).
    #[command(subcommand, hide = true)]
    Process(cli_pipeline::ProcessCommand),
}

#[derive(Subcommand)]
enum ProbeCommand {
    /// `salt eval` with the probes: the oracle's, the choice's, the proposal's, the library's and the subgoals' skills, skill noise, skill bases, and the search's settings beyond the paper.
    Eval(cli_eval::ProbeEvalArgs),
    /// Fit a checkpoint's low-level policy to the skills its encoders read off the data (the M-step's policy term, run on).
    FitPolicy(cli_learn::FitPolicyArgs),
    /// Refit a checkpoint's segment score model with goals drawn from the data (relabelled), so that it ranks skills leading towards and away from a goal.
    FitScore(cli_learn::FitScoreArgs),
    /// Add a goal-conditioned skill proposal q(z | S, g) to a checkpoint, fitted to the skills its encoders read off the data with the goals the data was heading for (`salt probe eval --method proposal`; beyond the paper).
    FitProposal(cli_learn::FitProposalArgs),
    /// A checkpoint with the named networks taken from another one (ablations).
    Splice(cli_checkpoint::SpliceArgs),
}

fn probe(c: ProbeCommand) -> anyhow::Result<()> {
    match c {
        ProbeCommand::Eval(a) => cli_eval::probe_eval_cmd(a),
        ProbeCommand::FitPolicy(a) => cli_learn::fit_policy_cmd(a),
        ProbeCommand::FitScore(a) => cli_learn::fit_score_cmd(a),
        ProbeCommand::FitProposal(a) => cli_learn::fit_proposal_cmd(a),
        ProbeCommand::Splice(a) => cli_checkpoint::splice_cmd(a),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(a) => cli_demo::demo(a),
        Command::Dataset(c) => cli_dataset::run(c),
        Command::Plot(c) => cli_dataset::plot(c),
        Command::Train(a) => cli_learn::train_cmd(a),
        Command::TrainBc(a) => cli_learn::train_bc_cmd(a),
        Command::Eval(a) => cli_eval::eval_cmd(a),
        Command::Probe(c) => probe(c),
        Command::Results(a) => cli_results::results_cmd(a),
        Command::Export(a) => cli_checkpoint::export_cmd(a),
        Command::Inspect(a) => cli_inspect::inspect_cmd(a),
        Command::Bench(c) => cli_sim::bench(c),
        Command::Controller(c) => cli_sim::controller(c),
        Command::Up(a) => cli_pipeline::up(a),
        Command::AttachWorker(a) => cli_pipeline::attach_worker(a),
        Command::Stats(a) => cli_pipeline::stats(a),
        Command::Process(c) => cli_pipeline::process(c),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
