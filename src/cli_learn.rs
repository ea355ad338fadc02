//! `salt train` and `salt bench learner`.

use crate::plot;
use anyhow::{bail, Result};
use clap::Args;
use salt_learner::{bench, train, TrainOptions};
use salt_shared::nn::amx::MatmulPrecision;
use salt_shared::salt::{SaltConfig, ScoreTarget, SkillEStep};
use std::path::PathBuf;

#[derive(Args)]
pub struct TrainArgs {
    /// A preset (paper, small, tiny; oposm, oposm-tiny: the OPOSM reference) or a TOML file
    /// (may start from `preset = "..."`).
    #[arg(long, default_value = "small")]
    pub config: String,
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long, default_value = "runs/train")]
    pub out: PathBuf,
    /// Resume from a checkpoint (weights, Adam state, normalisation, epoch counter; within an
    /// epoch, the steps already done).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Also write the checkpoint within an epoch this often (minutes). SIGINT or SIGTERM writes
    /// it at once and stops.
    #[arg(long, default_value_t = 10.0)]
    pub checkpoint_minutes: f64,
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Training steps in all (the OPOSM presets, which count steps, not epochs).
    #[arg(long)]
    pub steps: Option<u64>,
    #[arg(long)]
    pub steps_per_epoch: Option<usize>,
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long, default_value_t = 4)]
    pub val_batches: usize,
    /// The raw-state variant (OPOSM-like baseline): no state abstraction, S_k = o_{kH}.
    #[arg(long)]
    pub raw_state: bool,
    /// Weight of the abstract-state KL terms (1: the paper's ELBO).
    #[arg(long)]
    pub state_kl_weight: Option<f32>,
    /// What trains the skill encoder in the E-step: `elbo` (every term that depends on z; the
    /// default) or `policy` (eq. 4 of the paper: the prior and the policy's likelihood of the actions).
    #[arg(long, value_parser = ["policy", "elbo"])]
    pub skill_e_step: Option<String>,
    /// Decay both learning rates along a cosine to this fraction by the last epoch (1: constant).
    #[arg(long)]
    pub lr_final_scale: Option<f32>,
    /// Width of the low-level policy's hidden layers (default: the model's `hidden`).
    #[arg(long)]
    pub policy_hidden: Option<usize>,
    /// Precision of the matrix products' inputs (overrides `[train] matmul`): f32, or bf16
    /// with f32 sums on AMX tiles or AVX512-BF16.
    #[arg(long)]
    pub matmul: Option<MatmulPrecision>,
    /// What the score targets measure (overrides `[train] score_target`): `euclidean`, the
    /// paper's straight distance to the goal, or `maze`, the shortest path around the walls of
    /// the dataset's maze.
    #[arg(long)]
    pub score_target: Option<ScoreTarget>,
}

#[derive(Args)]
pub struct BcArgs {
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long, default_value = "runs/bc/bc.safetensors")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 256)]
    pub hidden: usize,
    #[arg(long, default_value_t = 5000)]
    pub steps: usize,
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Goals to condition on: `commanded` (the behaviour's goal, `infos/goal`) or `hindsight`
    /// (a later position of the same episode, as GCSL and RvS-G relabel).
    #[arg(long, default_value = "commanded")]
    pub goals: salt_learner::bc::BcGoals,
}

pub fn train_bc_cmd(a: BcArgs) -> Result<()> {
    let opts = salt_learner::bc::BcOptions { hidden: a.hidden, steps: a.steps, batch: a.batch, lr: a.lr, seed: a.seed, goals: a.goals };
    let t = std::time::Instant::now();
    let (ck, first, last) = salt_learner::bc::train_bc(&a.dataset, &opts)?;
    ck.save(&a.out)?;
    eprintln!(
        "behaviour cloning: action log-likelihood {first:.3} -> {last:.3} over {} steps ({:.1} s); wrote {}",
        a.steps,
        t.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

/// What every fit reads and writes, and how it reports.
#[derive(Args)]
pub struct FitFiles {
    /// A trained SALT checkpoint: its encoders read the windows, and only the fitted network
    /// changes.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The dataset it was trained on (its own training and validation windows are used).
    #[arg(long)]
    pub dataset: PathBuf,
    /// The fitted checkpoint (never --checkpoint itself).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 1024)]
    pub val_windows: usize,
    /// Validation measurements printed along the way (the first before any step).
    #[arg(long, default_value_t = 11)]
    pub measurements: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print the measurements as one JSON array at the end instead of lines.
    #[arg(long)]
    pub json: bool,
}

impl FitFiles {
    /// A fit's schedule: its own steps, rate, batch and windows, with these measurements.
    fn schedule(&self, steps: usize, lr: f32, batch: usize, windows: usize) -> salt_learner::fit::FitSchedule {
        salt_learner::fit::FitSchedule { steps, lr, batch, windows, val_windows: self.val_windows, measurements: self.measurements, seed: self.seed }
    }
}

#[derive(Args)]
pub struct FitPolicyArgs {
    #[command(flatten)]
    pub files: FitFiles,
    #[arg(long, default_value_t = 5000)]
    pub steps: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    /// Time steps per Adam step (the EM step's 100 windows of 40 steps are 4,000).
    #[arg(long, default_value_t = 4000)]
    pub batch: usize,
    /// Train a new policy of this width (two hidden layers) from a fresh initialisation instead.
    #[arg(long)]
    pub policy_hidden: Option<usize>,
}

/// What every fit does around its own loop: refuse to write over the checkpoint read, load it
/// and the dataset, print a header and a row per measurement (or one JSON array at the end),
/// save the fitted checkpoint.
struct FitRun<'a> {
    files: &'a FitFiles,
    command: &'a str,
    /// What the encoders read, and what the fit changed (for the progress lines).
    reads: &'a str,
    changes: &'a str,
    header: String,
}

impl FitRun<'_> {
    fn run<M: serde::Serialize>(
        &self,
        fit: impl FnOnce(
            &salt_shared::salt::Checkpoint,
            &salt_shared::Dataset,
            &str,
            &mut dyn FnMut(&M),
        ) -> Result<(salt_shared::salt::Checkpoint, Vec<M>)>,
        row: impl Fn(&M, f64) -> String,
    ) -> Result<()> {
        crate::cli_checkpoint::refuse_out_over_checkpoint(&self.files.out, &self.files.checkpoint, self.command)?;
        let ck = salt_shared::salt::Checkpoint::load(&self.files.checkpoint)?;
        let (ds, _) = salt_shared::Dataset::read(&self.files.dataset)?;
        let t = std::time::Instant::now();
        if !self.files.json {
            eprintln!("reading the {} of {}'s windows with {}'s encoders", self.reads, self.files.dataset.display(), self.files.checkpoint.display());
            println!("{}", self.header);
        }
        let json = self.files.json;
        let (fitted, curve) = fit(&ck, &ds, &self.files.dataset.display().to_string(), &mut |m| {
            if !json {
                println!("{}", row(m, t.elapsed().as_secs_f64()));
            }
        })?;
        fitted.save(&self.files.out)?;
        if self.files.json {
            println!("{}", serde_json::to_string(&curve)?);
        }
        eprintln!("wrote {} ({}, every other tensor as in {})", self.files.out.display(), self.changes, self.files.checkpoint.display());
        Ok(())
    }
}

pub fn fit_policy_cmd(a: FitPolicyArgs) -> Result<()> {
    let opts = salt_learner::policy_fit::PolicyFitOptions {
        steps: a.steps,
        lr: a.lr,
        batch: a.batch,
        val_windows: a.files.val_windows,
        measurements: a.files.measurements,
        seed: a.files.seed,
        policy_hidden: a.policy_hidden,
    };
    opts.validate()?;
    FitRun {
        files: &a.files,
        command: "fit-policy",
        reads: "skills",
        changes: "the policy fitted",
        header: format!("{:>8} {:>15} {:>12} {:>9}", "step", "val action MSE", "val log-lik", "time (s)"),
    }
    .run(
        |ck, ds, src, on| salt_learner::policy_fit::fit_policy(ck, ds, src, &opts, on),
        |m, secs| format!("{:>8} {:>15.5} {:>12.3} {:>9.1}", m.step, m.val_action_mse, m.val_log_lik, secs),
    )
}

#[derive(Args)]
pub struct FitScoreArgs {
    #[command(flatten)]
    pub files: FitFiles,
    #[arg(long, default_value_t = 20000)]
    pub steps: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    /// Segments per Adam step (the EM step's 100 windows have 400).
    #[arg(long, default_value_t = 1024)]
    pub batch: usize,
    /// Training windows whose posteriors are read, at most.
    #[arg(long, default_value_t = 20000)]
    pub windows: usize,
    /// The distance the targets measure: `euclidean` (the paper's) or `maze` (through the
    /// maze's free space); default: the checkpoint's own.
    #[arg(long)]
    pub score_target: Option<ScoreTarget>,
    /// The training rows' goals: `drawn` from the data's positions, or each window's `own` (the
    /// ELBO's rows; the control that refits without relabelling).
    #[arg(long, default_value = "drawn")]
    pub goals: salt_learner::score_fit::FitGoals,
}

pub fn fit_score_cmd(a: FitScoreArgs) -> Result<()> {
    let opts = salt_learner::score_fit::ScoreFitOptions {
        schedule: a.files.schedule(a.steps, a.lr, a.batch, a.windows),
        score_target: a.score_target,
        goals: a.goals,
    };
    opts.validate()?;
    FitRun {
        files: &a.files,
        command: "fit-score",
        reads: "states and skills",
        changes: "the score model refitted",
        header: format!(
            "{:>8} {:>24} {:>22} {:>20} {:>9}",
            "step", "MAE, goals from data (m)", "log-lik, those goals", "MAE, own goals (m)", "time (s)"
        ),
    }
    .run(
        |ck, ds, src, on| salt_learner::score_fit::fit_score(ck, ds, src, &opts, on),
        |m, secs| format!("{:>8} {:>24.3} {:>22.3} {:>20.3} {:>9.1}", m.step, m.relabelled_mae_m, m.relabelled_log_lik, m.own_goal_mae_m, secs),
    )
}

#[derive(Args)]
pub struct FitProposalArgs {
    #[command(flatten)]
    pub files: FitFiles,
    #[arg(long, default_value_t = 10000)]
    pub steps: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    /// Segments per Adam step.
    #[arg(long, default_value_t = 1024)]
    pub batch: usize,
    /// Training windows whose posteriors are read, at most.
    #[arg(long, default_value_t = 40000)]
    pub windows: usize,
    /// Width of the proposal's two hidden layers.
    #[arg(long, default_value_t = 512)]
    pub hidden: usize,
    /// What it reads besides the goal: `state`, the boundary state planning sees, or
    /// `observation`, the observation there (the control for the state abstraction; executed
    /// by `--method proposal` only).
    #[arg(long, default_value = "state")]
    pub input: salt_shared::salt::ProposalInput,
    #[command(flatten)]
    pub dagger: DaggerArgs,
}

/// DAgger in skill space after the fit (beyond the paper): the proposal drives the robot in
/// `--env`, the behaviour policy labels every state it decides at with its own skill there,
/// and the proposal is fitted further on the data and all visited states.
#[derive(Args)]
pub struct DaggerArgs {
    /// Rounds of rollouts and refits in all, those --dagger-visited holds included (0: the fit
    /// on the data alone).
    #[arg(long, default_value_t = 0)]
    pub dagger_rounds: usize,
    /// Start the rounds from this checkpoint's proposal (an earlier `salt probe fit-proposal` of
    /// --checkpoint with the same width and input) instead of fitting one on the data first.
    #[arg(long)]
    pub dagger_start: Option<PathBuf>,
    /// Keep the labelled states here (safetensors), written after every round with the
    /// proposal (--out): where the file exists, the run goes on from its states and round
    /// count (with --dagger-start --out, from where a stopped run left off).
    #[arg(long)]
    pub dagger_visited: Option<PathBuf>,
    /// Trials the proposal drives each round.
    #[arg(long, default_value_t = 50)]
    pub dagger_trials: usize,
    /// The first round's first trial seed (far from `salt eval`'s, which start at 0).
    #[arg(long, default_value_t = 1_000_000)]
    pub dagger_seed: u64,
    /// Adam steps per round, from the last round's proposal.
    #[arg(long, default_value_t = 2000)]
    pub dagger_steps: usize,
    /// The share of each batch drawn from the visited states.
    #[arg(long, default_value_t = 0.5)]
    pub dagger_fraction: f32,
    /// The environment the rollouts run in.
    #[arg(long, default_value = "antmaze-medium")]
    pub env: String,
    /// Success radius of the rollouts (a trial ends there).
    #[arg(long, default_value_t = 1.0)]
    pub success_radius: f64,
    /// Environments stepped together.
    #[arg(long, default_value_t = 10)]
    pub batch_envs: usize,
    /// Cut the filter's history every N steps (default: the checkpoint's training window), as
    /// `salt eval --filter-window`.
    #[arg(long)]
    pub filter_window: Option<usize>,
}

impl DaggerArgs {
    /// The rounds' options, checked, or None for no rounds.
    fn options(&self) -> Result<Option<salt_planner::proposal_dagger::DaggerOptions>> {
        if self.dagger_rounds == 0 {
            if self.dagger_start.is_some() || self.dagger_visited.is_some() {
                bail!("--dagger-start and --dagger-visited go with --dagger-rounds (at least 1)");
            }
            return Ok(None);
        }
        let env = salt_sim::EnvConfig::resolve_with_radius(&self.env, Some(self.success_radius))?;
        let opts = salt_planner::proposal_dagger::DaggerOptions {
            env,
            rounds: self.dagger_rounds,
            trials: self.dagger_trials,
            seed: self.dagger_seed,
            batch_envs: self.batch_envs,
            steps: self.dagger_steps,
            fraction: self.dagger_fraction,
            filter_window: self.filter_window,
            threads: 0,
        };
        opts.validate()?;
        Ok(Some(opts))
    }
}

pub fn fit_proposal_cmd(a: FitProposalArgs) -> Result<()> {
    use salt_learner::proposal_fit::ProposalFitter;
    let opts = salt_learner::proposal_fit::ProposalFitOptions {
        schedule: a.files.schedule(a.steps, a.lr, a.batch, a.windows),
        hidden: a.hidden,
        input: a.input,
    };
    opts.validate()?;
    let dagger = a.dagger.options()?;
    FitRun {
        files: &a.files,
        command: "fit-proposal",
        reads: "states and skills",
        changes: "a skill proposal added",
        header: format!(
            "{:>6} {:>8} {:>12} {:>24} {:>26} {:>9}",
            "round", "step", "val log-lik", "whitened error RMS", "the prior mean's, as base", "time (s)"
        ),
    }
    .run(
        |ck, ds, src, on| {
            let fitter = ProposalFitter::new(ck, ds, src, &opts)?;
            let (fitted, mut curve) = match &a.dagger.dagger_start {
                Some(path) => (fitter.proposal_of(salt_shared::salt::Checkpoint::load(path)?, &path.display().to_string())?, vec![]),
                None => fitter.fit(None, &mut *on)?,
            };
            let Some(d) = &dagger else { return Ok((fitted, curve)) };
            let last = dagger_rounds(&fitter, fitted, d, &a.dagger, &a.files.out, &mut |m| {
                curve.push(*m);
                on(m)
            })?;
            Ok((last, curve))
        },
        |m, secs| {
            format!(
                "{:>6} {:>8} {:>12.2} {:>24.3} {:>26.3} {:>9.1}",
                m.round, m.step, m.val_log_lik, m.whitened_error_rms, m.prior_mean_error_rms, secs
            )
        },
    )
}

/// The DAgger rounds after the fit: from `fitted` and the states `args.dagger_visited` holds
/// (where it exists), each round's proposal written to `out` and its states back to the file.
/// Returns the last round's proposal.
fn dagger_rounds(
    fitter: &salt_learner::proposal_fit::ProposalFitter,
    fitted: salt_shared::salt::Checkpoint,
    opts: &salt_planner::proposal_dagger::DaggerOptions,
    args: &DaggerArgs,
    out: &std::path::Path,
    on_measure: &mut dyn FnMut(&salt_learner::proposal_fit::ProposalMeasurement),
) -> Result<salt_shared::salt::Checkpoint> {
    use salt_learner::proposal_fit::VisitedSkills;
    use salt_planner::proposal_dagger::{dagger, DaggerState, RoundReport};
    let (width, zd) = (fitter.input_width(), fitted.config.model.skill_dim);
    let (visited, rounds_done) = match &args.dagger_visited {
        Some(path) if path.exists() => {
            let (v, rounds) = VisitedSkills::load(path, width, zd)?;
            eprintln!("going on after round {rounds}: {} labelled states from {}", v.rows(zd), path.display());
            (v, rounds)
        }
        _ => (VisitedSkills::default(), 0),
    };
    let round_line = |r: &RoundReport| {
        let m = &r.rollouts;
        let off =
            m.plan_check.and_then(|c| c.oracle_distance).map(|d| format!(", its skills {d:.3} from the oracle's (whitened RMS)")).unwrap_or_default();
        eprintln!(
            "round {}: the proposal reached {}/{} goals ({:.1}%, 95% CI {:.1}-{:.1}%), {:.2} m from them on average{off}; {} states labelled ({} in all)",
            r.round,
            m.successes,
            m.trials,
            100.0 * m.success_rate,
            100.0 * m.ci_low,
            100.0 * m.ci_high,
            m.mean_final_distance,
            r.new_rows,
            r.rows
        );
    };
    let keep = |state: &DaggerState| -> Result<()> {
        state.proposal.save(out)?;
        match &args.dagger_visited {
            Some(path) => state.visited.save(path, width, zd, state.rounds_done),
            None => Ok(()),
        }
    };
    let (last, reports) = dagger(fitter, DaggerState { proposal: fitted, visited, rounds_done }, opts, round_line, on_measure, keep)?;
    if reports.is_empty() {
        eprintln!("all {} rounds asked for were done already; {} is the last round's proposal", opts.rounds, out.display());
    }
    Ok(last.proposal)
}

#[derive(Args)]
pub struct LearnerBenchArgs {
    #[arg(long, default_value = "paper")]
    pub preset: String,
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Also time the same model in PyTorch (bench/torch_salt.py) if python3 can import torch.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Precision of the matrix products' inputs, on both sides: f32, or bf16 with f32 sums (AMX
    /// tiles or AVX512-BF16 here; PyTorch's `mkldnn` fp32_precision "bf16").
    #[arg(long, default_value = "f32")]
    pub matmul: MatmulPrecision,
    #[arg(long)]
    pub json: bool,
}

pub fn train_cmd(a: TrainArgs) -> Result<()> {
    if salt_shared::oposm::config::PRESETS.contains(&a.config.as_str()) {
        return oposm_train_cmd(a);
    }
    if a.steps.is_some() {
        bail!("--steps counts the OPOSM presets' training; SALT's training runs for --epochs");
    }
    let mut config = SaltConfig::resolve(&a.config)?;
    if let Some(e) = a.epochs {
        config.train.epochs = e;
    }
    if let Some(s) = a.steps_per_epoch {
        config.train.steps_per_epoch = s;
    }
    if let Some(t) = a.threads {
        config.train.threads = t;
    }
    if a.raw_state {
        config.model.state_abstraction = false;
    }
    if let Some(f) = a.lr_final_scale {
        config.train.lr_final_scale = f;
    }
    if let Some(w) = a.state_kl_weight {
        config.model.state_kl_weight = w;
    }
    if let Some(e) = a.skill_e_step.as_deref() {
        config.model.skill_e_step = if e == "elbo" { SkillEStep::Elbo } else { SkillEStep::Policy };
    }
    if let Some(w) = a.policy_hidden {
        config.model.policy_hidden = Some(w);
    }
    if let Some(m) = a.matmul {
        config.train.matmul = m;
    }
    if let Some(t) = a.score_target {
        config.train.score_target = Some(t);
    }
    if !(a.checkpoint_minutes.is_finite() && a.checkpoint_minutes > 0.0 && a.checkpoint_minutes <= 1e6) {
        bail!("--checkpoint-minutes must be a positive number of minutes, got {}", a.checkpoint_minutes);
    }
    let stop = crate::cli_pipeline::stop_flag()?;
    let opts = TrainOptions {
        config,
        dataset: a.dataset,
        out_dir: a.out.clone(),
        resume: a.resume,
        val_batches: a.val_batches,
        progress: true,
        checkpoint_every: Some(std::time::Duration::from_secs_f64(a.checkpoint_minutes * 60.0)),
        stop: Some(stop),
    };
    let s = train(&opts)?;
    if let Some(at) = &s.interrupted {
        bail!("stopped by a signal at {at}; {} holds where it stopped: go on with --resume {}", s.checkpoint.display(), s.checkpoint.display());
    }
    eprintln!(
        "{} parameters, {} training / {} validation windows, products: {}",
        s.num_params,
        s.train_windows,
        s.val_windows,
        salt_shared::nn::amx::describe(opts.config.train.matmul)
    );
    plot::learning_curve(&s.metrics_jsonl, &a.out.join("learning_curve.png"), false)?;
    eprintln!(
        "wrote {}, {}, {} and {}",
        s.checkpoint.display(),
        s.metrics_jsonl.display(),
        s.metrics_csv.display(),
        a.out.join("learning_curve.png").display()
    );
    Ok(())
}

pub fn bench_learner(a: LearnerBenchArgs) -> Result<()> {
    // Resolved before PyTorch starts (seconds), so a bad preset is refused at once.
    let config = SaltConfig::resolve(&a.preset)?;
    let threads = salt_shared::threads_or_all_cores(a.threads);
    let args = ["--preset".to_string(), a.preset.clone(), "--threads".into(), threads.to_string(), "--matmul".into(), a.matmul.to_string()];
    let mut torch = salt_shared::paired_script::PairedScript::start(&a.python, "bench/torch_salt.py", &args);
    if torch.is_none() && !a.json {
        eprintln!("(PyTorch comparison skipped: {} bench/torch_salt.py did not start; is torch installed?)", a.python);
    }
    let r = bench::bench(&a.preset, &config, 29, 8, threads, a.repeats, a.matmul, || {
        let v = torch.as_mut()?.round()?;
        Some((v["ms_per_step"].as_f64()?, v["ms_per_full_pass"].as_f64()?))
    })?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "preset {} ({} parameters), B={} windows of T={}, {} threads, products: {}",
            r.preset, r.params, r.batch, r.window, r.threads, r.products
        );
        println!("  EM step (M + E pass):    {:8.1} ms  {:6.1} GFLOP/s  ({:.1} GFLOP)", r.ms_per_step, r.gflops, r.gflop_per_step);
        println!("  joint fwd+bwd+Adam pass: {:8.1} ms  {:6.1} GFLOP/s", r.ms_per_full_pass, r.full_pass_gflops);
        match (r.torch_ms_per_step, r.torch_ms_per_full_pass, r.ratio_step, r.ratio_full_pass) {
            (Some(t), Some(tf), Some(rs), Some(rf)) => {
                println!(
                    "  PyTorch: EM step {t:.1} ms (ratio {rs:.2}), joint pass {tf:.1} ms (ratio {rf:.2}); ratios are medians of {} paired rounds",
                    r.rounds.len()
                );
                let per: Vec<String> = r.rounds.iter().filter_map(|x| Some(format!("{:.0}/{:.0}", x.ms_per_step, x.torch_ms_per_step?))).collect();
                println!("  EM step rounds (ours/PyTorch ms): {}", per.join("  "));
            }
            _ => println!("  PyTorch: not available"),
        }
    }
    Ok(())
}

/// `salt train --config oposm`: the OPOSM reference; it resumes from `--out` by itself.
fn oposm_train_cmd(a: TrainArgs) -> Result<()> {
    use salt_learner::oposm_train::{train_oposm, OposmTrainOptions};
    let mut config = salt_shared::oposm::OposmConfig::preset(&a.config)?;
    for (flag, set) in [
        ("--epochs", a.epochs.is_some()),
        ("--steps-per-epoch", a.steps_per_epoch.is_some()),
        ("--raw-state", a.raw_state),
        ("--state-kl-weight", a.state_kl_weight.is_some()),
        ("--skill-e-step", a.skill_e_step.is_some()),
        ("--lr-final-scale", a.lr_final_scale.is_some()),
        ("--policy-hidden", a.policy_hidden.is_some()),
        ("--score-target", a.score_target.is_some()),
        ("--resume", a.resume.is_some()),
    ] {
        if set {
            bail!(
                "{flag} is a SALT training flag; --config {} takes --steps, --threads and --matmul (it resumes from --out's checkpoint by itself)",
                a.config
            );
        }
    }
    if let Some(s) = a.steps {
        config.train.steps = s;
    }
    if let Some(t) = a.threads {
        config.train.threads = salt_shared::checked_threads(t)?;
    }
    if let Some(m) = a.matmul {
        config.train.matmul = m;
    }
    if !(a.checkpoint_minutes.is_finite() && a.checkpoint_minutes > 0.0 && a.checkpoint_minutes <= 1e6) {
        bail!("--checkpoint-minutes must be a positive number of minutes, got {}", a.checkpoint_minutes);
    }
    let opts = OposmTrainOptions {
        config,
        dataset: a.dataset,
        out_dir: a.out.clone(),
        progress: true,
        checkpoint_every: std::time::Duration::from_secs_f64(a.checkpoint_minutes * 60.0),
        stop: Some(crate::cli_pipeline::stop_flag()?),
    };
    let s = train_oposm(&opts)?;
    eprintln!(
        "{} parameters, {} training / {} held-out windows, products: {}",
        s.num_params,
        s.train_windows,
        s.val_windows,
        salt_shared::nn::amx::describe(opts.config.train.matmul)
    );
    if let Some(step) = s.interrupted {
        bail!("stopped by a signal at step {step}; {} holds where it stopped, and the same command goes on from it", s.checkpoint.display());
    }
    let curve = a.out.join("learning_curve.png");
    plot::learning_curve(&s.metrics_jsonl, &curve, false)?;
    eprintln!(
        "wrote {} (resumable), {} (the best held-out s_T loss), {} and {}",
        s.checkpoint.display(),
        s.best.display(),
        s.metrics_jsonl.display(),
        curve.display()
    );
    Ok(())
}
