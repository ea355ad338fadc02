//! `salt eval` (MPC evaluation with CEM, and the low-level-policy baseline, plus a Fig. 2-style
//! picture) and `salt bench planner`.

use crate::plot::{self, MazePlot, Trajectory};
use crate::progress;
use anyhow::Result;
use clap::Args;
use indicatif::{FormattedDuration, HumanDuration, ProgressBar};
use plotters::style::RGBColor;
use salt_planner::eval_run::{EvalObserver, EvalRun};
use salt_planner::{bench as pbench, CemConfig, Execute, Method, MethodSummary, Start, TrialRecord};
use salt_shared::nn::amx::MatmulPrecision;
use salt_sim::EnvConfig;
use std::path::{Path, PathBuf};

/// `salt eval`: what a user of the paper needs.
#[derive(Args, Clone)]
pub struct EvalArgs {
    /// A SALT checkpoint (`salt train`), for the salt and lowlevel methods.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// A behaviour-cloning checkpoint (`salt train-bc`), for the bc method.
    #[arg(long)]
    pub bc_checkpoint: Option<PathBuf>,
    #[arg(long, default_value = "antmaze-medium")]
    pub env: String,
    #[arg(long, default_value_t = 300)]
    pub trials: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Success radius (1.0 as the SALT paper; 0.5 as D4RL).
    #[arg(long, default_value_t = 1.0)]
    pub success_radius: f64,
    /// Comma-separated: salt (CEM planning, the paper's), lowlevel (prior skills, no planning), bc,
    /// oposm (the OPOSM reference on its own checkpoint, `salt train --config oposm`, planned as
    /// its authors' code plans; alone); default: salt,lowlevel with --checkpoint, plus bc with
    /// --bc-checkpoint. The probes' methods are `salt probe eval`'s.
    #[arg(long)]
    pub method: Option<String>,
    #[arg(long, default_value_t = 100)]
    pub iterations: usize,
    #[arg(long, default_value_t = 100)]
    pub population: usize,
    #[arg(long, default_value_t = 0.5)]
    pub elite_fraction: f64,
    /// Skills per planned sequence.
    #[arg(long, default_value_t = 10)]
    pub horizon: usize,
    /// Environments run (and planned for) together.
    #[arg(long, default_value_t = 8)]
    pub batch_envs: usize,
    /// Steps an episode may last (default: the environment's own; OPOSM's protocol: 2000).
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Method oposm: the low-level policy's action is a draw from its Gaussian (`sample`, the
    /// authors') or its mean (`mean`).
    #[arg(long, default_value = "sample")]
    pub action: salt_planner::oposm::ActionChoice,
    /// Override the goal: "x,y" in world coordinates.
    #[arg(long)]
    pub goal: Option<String>,
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// The planner's products: f32, or bf16 inputs with f32 sums on AMX tiles (about 2x faster
    /// decisions) or AVX512-BF16 (0.69x the time); an error where the CPU has neither. Each trial
    /// records its own, so a resumed evaluation may go on in the other.
    #[arg(long, default_value = "f32")]
    pub matmul: MatmulPrecision,
    #[arg(long, default_value = "runs/eval")]
    pub out: PathBuf,
    /// Rollouts per method drawn in the Fig. 2-style plot (0: no plot).
    #[arg(long, default_value_t = 3)]
    pub plot_rollouts: usize,
    /// Go on with the evaluation in --out: its finished trials (trials.jsonl) are kept and the
    /// rest run with the same seeds. The settings must match its eval.json; --trials may grow.
    /// A folder with nothing in it yet is started, so one command starts and resumes.
    #[arg(long)]
    pub resume: bool,
}

/// `salt probe eval`: `salt eval` with the probes' methods (oracle, choice, proposal, library,
/// subgoals) and the flags that take SALT's decision apart.
#[derive(Args)]
pub struct ProbeEvalArgs {
    #[command(flatten)]
    pub eval: EvalArgs,
    #[command(flatten)]
    pub probe: ProbeFlags,
}

/// The probes' flags of `salt probe eval`.
#[derive(Args, Clone)]
pub struct ProbeFlags {
    /// Start CEM from the previous decision's shifted mean.
    #[arg(long)]
    pub warm_start: bool,
    /// Keep each planned skill eps_k within this RMS in the whitened space (prior draws: ~1);
    /// default: unconstrained, as the paper.
    #[arg(long)]
    pub max_skill_rms: Option<f32>,
    /// Execute the first skill of the final CEM mean (`mean`, the paper) or of the best
    /// candidate of the last iteration (`best`; with `--iterations 1`: random shooting).
    #[arg(long, default_value = "mean")]
    pub execute: Execute,
    /// Where each decision's search starts: `prior` (eps = 0, the paper) or `proposal`, the
    /// checkpoint's skill proposal rolled out through the dynamics (`salt probe fit-proposal`).
    #[arg(long, default_value = "prior")]
    pub start: Start,
    /// The first iteration's sampling standard deviation in the whitened space (the paper: 1).
    #[arg(long, default_value_t = 1.0)]
    pub start_std: f32,
    /// Look-aheads per decision for the choice method: towards the goal and towards
    /// candidates - 1 random free cells; for the subgoals method, the proposal's sequences
    /// towards the same; for the library method, the windows nearest the agent's abstract
    /// state whose skills are scored (2 to 64).
    #[arg(long, default_value_t = 8)]
    pub candidates: usize,
    /// The library method's dataset (this environment's, HDF5): its training windows' skills,
    /// as the checkpoint's encoders read them, are the candidates.
    #[arg(long)]
    pub library: Option<PathBuf>,
    /// Training windows of --library read (at most, spread evenly over them).
    #[arg(long, default_value_t = 40_000)]
    pub library_windows: usize,
    /// What the library's windows are matched by: `state` (their first abstract state against
    /// the agent's) or `observation` (their first observation against the agent's).
    #[arg(long, default_value = "state")]
    pub library_match: salt_shared::salt::ProposalInput,
    /// Write every planning decision of each trial (position, predicted and realised distance)
    /// into trials.jsonl.
    #[arg(long)]
    pub log_decisions: bool,
    /// Cut the abstract-state filter's history every N steps, as training's encoder reads each
    /// window from its start; default: the checkpoint's training window (K*H), 0: never (the
    /// whole episode's history, as before this option).
    #[arg(long)]
    pub filter_window: Option<usize>,
    /// The oracle's skills moved by R prior standard deviations along a random direction each
    /// decision (a skill at whitened RMS distance about R from the data's): how far from the
    /// data's skills the policy still reaches goals (oracle only; default: none). With
    /// --skill-basis, moved by R of the data's standard deviations along each of its
    /// directions instead, the rest of the skill kept.
    #[arg(long)]
    pub skill_noise: Option<f32>,
    /// Look the oracle's skill up at every decision of the proposal, salt or lowlevel method and
    /// record how far the executed skill lies from it in the whitened space (the trials are
    /// unchanged). With --skill-basis, also within the basis, which then does not shape CEM's
    /// search.
    #[arg(long)]
    pub compare_oracle: bool,
    /// A dataset of this environment (HDF5): CEM searches the leading --basis-dims principal
    /// directions of its training windows' skills in the whitened space, starting from their
    /// mean, instead of the whole space (method salt; beyond the paper). With --oracle-part
    /// it cuts the oracle's skills, with --skill-noise it moves them along its directions,
    /// with --compare-oracle it measures the executed skills along them.
    #[arg(long)]
    pub skill_basis: Option<PathBuf>,
    /// With --skill-basis and --method oracle: keep only the part of each of the oracle's
    /// skills (whitened, about the data's mean) `within` the basis's directions or `outside`
    /// them: whether the directions a search in the basis reaches hold what the policy needs.
    #[arg(long)]
    pub oracle_part: Option<salt_planner::skill_basis::BasisPart>,
    /// Directions of --skill-basis searched (1 to the skill's size).
    #[arg(long, default_value_t = 16)]
    pub basis_dims: usize,
    /// Training windows of --skill-basis read (at most, spread evenly over them).
    #[arg(long, default_value_t = 10_000)]
    pub basis_windows: usize,
    /// How SALT's CEM scores a plan from its segments' scores: `sum` (the paper) or `best`
    /// (the nearest the plan is predicted to come to the goal, as OPOSM's cost; beyond the paper).
    #[arg(long, default_value = "sum")]
    pub plan_score: salt_planner::cem::PlanScore,
}

/// `ProbeFlags` at their defaults: `salt eval` runs with no probe.
fn no_probe() -> ProbeFlags {
    #[derive(clap::Parser)]
    struct Defaults {
        #[command(flatten)]
        probe: ProbeFlags,
    }
    <Defaults as clap::Parser>::parse_from(["salt eval"]).probe
}

#[derive(Args)]
pub struct PlannerBenchArgs {
    #[arg(long, default_value = "paper")]
    pub preset: String,
    /// Plan with this trained checkpoint's model and weights instead of the preset's initial
    /// ones (then without PyTorch beside, whose side has the preset's).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[arg(long, default_value_t = 100)]
    pub iterations: usize,
    /// Environments planned together in one batched decision (`salt eval --batch-envs`, the
    /// planner process's batch of waiting requests).
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Timed decisions; with PyTorch each is paired with one PyTorch decision right after it.
    #[arg(long, default_value_t = 7)]
    pub repeats: usize,
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Our products and PyTorch's in f32, or with bf16 inputs on AMX tiles or AVX512-BF16 (then our f32
    /// decision is timed in each round too).
    #[arg(long, default_value = "f32")]
    pub matmul: MatmulPrecision,
    #[arg(long)]
    pub json: bool,
}

/// The printed side of a run: a progress bar per method (in a log, a line now and then), then
/// its table row.
struct Table {
    bar: Option<ProgressBar>,
    /// The header goes out with the first row, so that a run that fails to start (a missing
    /// checkpoint, say) prints its error alone.
    header_printed: bool,
    lines: progress::LogLines,
    under_way: Option<MethodProgress>,
}

/// This run's trials of the method under way, for the log's lines.
struct MethodProgress {
    method: Method,
    run: usize,
    reached: usize,
    distance_sum: f64,
}

impl Table {
    fn new() -> Self {
        Table { bar: None, header_printed: false, lines: progress::LogLines::every(progress::LOG_EVERY), under_way: None }
    }
}

impl EvalObserver for Table {
    fn resumed(&mut self, log: &Path, earlier_trials: usize) {
        eprintln!("resuming {}: {earlier_trials} trials already recorded", log.display());
    }
    fn method_started(&mut self, method: Method, pending_trials: usize) {
        self.bar = Some(progress::bar(pending_trials as u64, &format!("{method:?}")));
        self.under_way = Some(MethodProgress { method, run: 0, reached: 0, distance_sum: 0.0 });
    }
    fn trials_finished(&mut self, records: &[TrialRecord]) {
        let (Some(b), Some(p)) = (&self.bar, &mut self.under_way) else { return };
        // A batch at once, so that the time to go counts the trials that ran together.
        b.inc(records.len() as u64);
        for r in records {
            p.run += 1;
            p.reached += r.success as usize;
            p.distance_sum += r.final_distance;
        }
        self.lines.tick(b, || {
            format!(
                "{}: {} of {} trials run, {} reached the goal, {:.2} m from it on average; {} so far, about {} to go",
                p.method,
                p.run,
                b.length().unwrap_or(0),
                p.reached,
                p.distance_sum / p.run as f64,
                FormattedDuration(b.elapsed()),
                HumanDuration(progress::time_to_go(b.elapsed(), p.run as u64, b.length().unwrap_or(0)))
            )
        });
    }
    fn method_finished(&mut self, m: &MethodSummary) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        if !std::mem::replace(&mut self.header_printed, true) {
            println!("{:<10} {:>7} {:>9} {:>16} {:>11} {:>15}", "method", "trials", "success", "95% CI", "mean steps", "mean distance +- SE");
        }
        println!(
            "{:<10} {:>7} {:>8.1}% {:>7.1}-{:>5.1}% {:>11.0} {:>9.2} +- {:.2}",
            m.method.to_string(),
            m.trials,
            100.0 * m.success_rate,
            100.0 * m.ci_low,
            100.0 * m.ci_high,
            m.mean_steps,
            m.mean_final_distance,
            m.final_distance_se
        );
        // Said only where bf16 ran: f32 is the reference, and a row mixed across machines shows it.
        if let (true, Some(products)) = (m.trials_by_matmul.contains_key(&MatmulPrecision::Bf16), m.products()) {
            println!("{:<10} the model's products: {products}", "");
        }
        if let Some(c) = &m.plan_check {
            let eps = c.skill_eps_rms.map(|e| format!(", executed eps RMS {e:.2}")).unwrap_or_default();
            println!(
                "{:<10} score model over {} executed skills: predicted {:.2} m to go, realised {:.2} m (mean |error| {:.2} m){eps}",
                "", c.decisions, c.predicted_distance, c.realised_distance, c.abs_error
            );
            if let Some(rate) = c.goal_skills_rate {
                println!("{:<10} the model picked the goal's look-ahead in {:.1}% of its choices", "", 100.0 * rate);
            }
            if let Some(d) = c.oracle_distance {
                println!("{:<10} the executed skills lay at a whitened RMS of {d:.3} from the oracle's for the same states", "");
            }
            if let Some(d) = c.oracle_basis_distance {
                println!(
                    "{:<10} within the skill basis, the executed skills lay at an RMS of {d:.3} of the data's standard deviations from the oracle's",
                    ""
                );
            }
            if let Some(b) = c.basis_error {
                println!(
                    "{:<10} their coordinates at RMS {:.3} (the oracle's {:.3}), at a mean cosine of {:.2} to the oracle's; successive errors at a mean cosine of {:.2}",
                    "", b.executed_rms, b.oracle_rms, b.cosine, b.successive_error_cosine
                );
            }
            if let Some(rho) = c.choice_rank_correlation {
                println!("{:<10} its scores ranked the look-aheads against their outcomes at a mean Spearman rho of {rho:.2}", "");
            }
            if let Some(rate) = c.goal_best_by_outcome_rate {
                println!("{:<10} the goal's look-ahead had the best outcome by the score's own measure in {:.1}% of the choices", "", 100.0 * rate);
            }
        }
    }
}

fn parse_goal(s: &str) -> Result<[f64; 2]> {
    let parts: Vec<&str> = s.split(',').collect();
    let bad = || anyhow::anyhow!("--goal must be 'x,y', got '{s}'");
    if parts.len() != 2 {
        return Err(bad());
    }
    Ok([parts[0].trim().parse().map_err(|_| bad())?, parts[1].trim().parse().map_err(|_| bad())?])
}

/// `salt eval`: the paper's methods, no probe.
pub fn eval_cmd(c: EvalArgs) -> Result<()> {
    let probes = ["oracle", "choice", "proposal", "library", "subgoals"];
    if let Some(m) = c.method.as_deref().and_then(|l| l.split(',').map(str::trim).find(|m| probes.contains(m))) {
        anyhow::bail!("'{m}' is a probe, not a method of the paper: run it with `salt probe eval --method {m}`");
    }
    run_eval(c, no_probe())
}

/// `salt probe eval`: every method and flag.
pub fn probe_eval_cmd(a: ProbeEvalArgs) -> Result<()> {
    run_eval(a.eval, a.probe)
}

fn run_eval(c: EvalArgs, p: ProbeFlags) -> Result<()> {
    let mut env = EnvConfig::resolve_with_radius(&c.env, Some(c.success_radius))?;
    if let Some(n) = c.max_steps {
        if !(1..=1_000_000).contains(&n) {
            anyhow::bail!("--max-steps must be 1 to 1000000, got {n}");
        }
        env.max_episode_steps = n;
    }
    let default_methods =
        [c.checkpoint.as_ref().map(|_| "salt,lowlevel"), c.bc_checkpoint.as_ref().map(|_| "bc")].into_iter().flatten().collect::<Vec<_>>().join(",");
    let method_list = c.method.clone().unwrap_or(default_methods);
    let methods: Vec<Method> = method_list
        .split(',')
        .filter(|m| !m.is_empty())
        .map(|m| match m.trim() {
            "salt" => Ok(Method::Salt),
            "lowlevel" => Ok(Method::Lowlevel),
            "bc" => Ok(Method::Bc),
            "oracle" => Ok(Method::Oracle),
            "choice" => Ok(Method::Choice),
            "proposal" => Ok(Method::Proposal),
            "library" => Ok(Method::Library),
            "subgoals" => Ok(Method::Subgoals),
            "oposm" => Ok(Method::Oposm),
            other => Err(anyhow::anyhow!("unknown method '{other}' (salt, lowlevel, bc, oposm, oracle, choice, proposal, library, subgoals)")),
        })
        .collect::<Result<_>>()?;
    if methods.is_empty() {
        anyhow::bail!("nothing to evaluate: give --checkpoint (salt, lowlevel) and/or --bc-checkpoint (bc)");
    }
    let goal = c.goal.as_deref().map(parse_goal).transpose()?;
    let cem = CemConfig {
        population: c.population,
        elite_fraction: c.elite_fraction,
        iterations: c.iterations,
        horizon: c.horizon,
        warm_start: p.warm_start,
        max_skill_rms: p.max_skill_rms,
        execute: p.execute,
        start: p.start,
        start_std: p.start_std,
        plan_score: p.plan_score,
        ..CemConfig::default()
    };
    cem.validate("salt eval")?;
    let oposm = salt_planner::oposm::OposmPlanConfig {
        cem: CemConfig { min_std: 0.0, sample_std: true, ..cem.clone() },
        action: c.action,
        ..Default::default()
    };
    if methods.contains(&Method::Oposm) {
        if methods.len() > 1 {
            anyhow::bail!("--method oposm plans with its own checkpoint: evaluate it alone");
        }
        oposm.validate("salt eval --method oposm")?;
    }
    if let Some(r) = p.skill_noise {
        if !(r.is_finite() && (0.0..=10.0).contains(&r)) {
            anyhow::bail!("--skill-noise must be 0 to 10 standard deviations, got {r}");
        }
        if methods.iter().any(|&m| m != Method::Oracle) {
            anyhow::bail!("--skill-noise perturbs the oracle's skills: it goes with --method oracle alone");
        }
    }
    if p.oracle_part.is_some() && (p.skill_basis.is_none() || methods != [Method::Oracle] || p.skill_noise.is_some()) {
        anyhow::bail!(
            "--oracle-part cuts the oracle's skills by --skill-basis: it goes with --skill-basis and --method oracle alone, without --skill-noise"
        );
    }
    let edits_oracle = p.oracle_part.is_some() || p.skill_noise.is_some();
    if p.skill_basis.is_some() && !edits_oracle && !p.compare_oracle && methods.iter().any(|&m| m != Method::Salt) {
        anyhow::bail!(
            "--skill-basis shapes the planner's search: it goes with --method salt alone (or with --method oracle and --oracle-part or --skill-noise, or with --compare-oracle)"
        );
    }
    if !(1..=100_000).contains(&p.basis_windows) || !(1..=4096).contains(&p.basis_dims) {
        anyhow::bail!(
            "--basis-windows must be 1 to 100000 and --basis-dims 1 to 4096 (at most the skill's size), got {} and {}",
            p.basis_windows,
            p.basis_dims
        );
    }
    if p.filter_window.is_some_and(|w| w > 1_000_000) {
        anyhow::bail!("--filter-window must be 0 to 1000000 steps, got {:?}", p.filter_window);
    }
    if !(1..=1_000_000).contains(&c.trials) || !(1..=1024).contains(&c.batch_envs) {
        anyhow::bail!("--trials must be 1 to 1000000 and --batch-envs 1 to 1024, got {} and {}", c.trials, c.batch_envs);
    }
    if !(1..=10_000_000).contains(&p.library_windows) {
        anyhow::bail!("--library-windows must be 1 to 10000000, got {}", p.library_windows);
    }
    if methods.contains(&Method::Library) != p.library.is_some() {
        anyhow::bail!("--library (a dataset) goes with --method library, and the library method needs it");
    }
    if !(2..=64).contains(&p.candidates) {
        anyhow::bail!("--candidates must be 2 to 64 (the goal's look-ahead and at least one other), got {}", p.candidates);
    }
    let run = EvalRun {
        env: env.clone(),
        methods,
        checkpoint: c.checkpoint.clone(),
        bc_checkpoint: c.bc_checkpoint.clone(),
        cem,
        oposm,
        max_steps: c.max_steps,
        candidates: p.candidates,
        library: p.library.clone(),
        library_windows: p.library_windows,
        library_match: p.library_match,
        matmul: c.matmul,
        trials: c.trials,
        seed: c.seed,
        batch_envs: c.batch_envs,
        goal,
        log_decisions: p.log_decisions,
        filter_window: p.filter_window,
        skill_noise: p.skill_noise,
        compare_oracle: p.compare_oracle,
        skill_basis: p.skill_basis.clone().map(|d| (d, p.basis_windows, p.basis_dims)),
        oracle_part: p.oracle_part,
        threads: c.threads,
        out: c.out.clone(),
        resume: c.resume,
    };
    let outcome = run.run(&mut Table::new())?;
    eprintln!("per-trial results in {}, per-method summary in {}", outcome.trials_path.display(), outcome.summary_path.display());
    let all = outcome.records;
    if c.plot_rollouts > 0 {
        let maze = env.maze_grid()?;
        let mut trajectories = vec![];
        // Name the planner that ran: with one iteration and the best candidate executed, CEM
        // is random shooting.
        let salt_label = match (p.execute, c.iterations, p.start) {
            (Execute::Best, 1, Start::Prior) => format!("SALT (best of {} prior draws)", c.population),
            (_, _, Start::Prior) => format!("SALT (CEM, {} iterations)", c.iterations),
            (_, _, Start::Proposal) => format!("SALT (CEM from the skill proposal, {} iterations)", c.iterations),
        };
        for (method, color, label) in [
            (Method::Salt, RGBColor(214, 39, 40), salt_label.as_str()),
            (Method::Lowlevel, RGBColor(31, 119, 180), "low-level policy"),
            (Method::Bc, RGBColor(44, 160, 44), "behaviour cloning"),
            (Method::Oracle, RGBColor(148, 103, 189), "low-level policy, the data's skills"),
            (Method::Choice, RGBColor(255, 127, 14), "low-level policy, the model's pick of the data's skills"),
            (Method::Proposal, RGBColor(140, 86, 75), "low-level policy, the skill proposal's skills"),
            (Method::Library, RGBColor(227, 119, 194), "low-level policy, the model's pick of the dataset's skills"),
            (Method::Subgoals, RGBColor(23, 190, 207), "low-level policy, the model's pick of the proposal's subgoal skills"),
        ] {
            // Trials recorded before a resume kept no path.
            for r in all.iter().filter(|r| r.method == method && !r.path.is_empty()).take(c.plot_rollouts) {
                trajectories.push(Trajectory { xy: r.path.iter().map(|p| [p[0] as f64, p[1] as f64]).collect(), color, label: Some(label.into()) });
            }
        }
        let g = all.first().map(|r| r.goal).unwrap_or(maze.cell_to_xy(env.goal_cell));
        let out = c.out.join("rollouts.png");
        plot::render(
            &MazePlot {
                maze: &maze,
                title: format!("{}: rollouts toward the goal", env.name),
                trajectories,
                start: Some(maze.cell_to_xy(env.start_cell)),
                goal: Some(g),
                alpha: 0.9,
            },
            &out,
        )?;
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}

pub fn bench_planner(a: PlannerBenchArgs) -> Result<()> {
    if !(1..=1024).contains(&a.envs) {
        anyhow::bail!("--envs must be 1 to 1024, got {}", a.envs);
    }
    // Resolved before PyTorch starts (seconds), so a bad preset is refused at once.
    let config = salt_shared::salt::SaltConfig::resolve(&a.preset)?;
    let threads = salt_shared::threads_or_all_cores(a.threads);
    let args = [
        "--preset".to_string(),
        a.preset.clone(),
        "--threads".into(),
        threads.to_string(),
        "--iterations".into(),
        a.iterations.to_string(),
        "--envs".into(),
        a.envs.to_string(),
        "--matmul".into(),
        a.matmul.to_string(),
    ];
    let trained = a.checkpoint.as_deref().map(salt_shared::salt::Checkpoint::load).transpose()?;
    let checkpoint_name = a.checkpoint.as_ref().map(|p| p.display().to_string()).unwrap_or_default();
    let what = match &trained {
        Some(checkpoint) => pbench::BenchModel::Trained { name: &checkpoint_name, checkpoint },
        None => pbench::BenchModel::Preset { name: &a.preset, config: &config },
    };
    let mut torch = if trained.is_some() { None } else { salt_shared::paired_script::PairedScript::start(&a.python, "bench/torch_cem.py", &args) };
    let r = pbench::bench(what, threads, a.iterations, a.envs, a.repeats, a.matmul, || torch.as_mut()?.round()?["ms_per_iteration"].as_f64())?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "{} {}: population {}, horizon {}, {} environment(s) per decision, {} threads, products: {}",
            if a.checkpoint.is_some() { "checkpoint" } else { "preset" },
            r.preset,
            r.population,
            r.horizon,
            r.envs,
            r.threads,
            r.products
        );
        println!("  CEM iteration: {:7.2} ms  {:6.1} GFLOP/s", r.ms_per_iteration, r.gflops);
        if let (Some(f), Some(ratio)) = (r.f32_ms_per_iteration, r.bf16_over_f32) {
            println!("  the same in f32: {f:.2} ms; bf16 / f32 {ratio:.2} (median of {} paired rounds)", r.rounds.len());
        }
        println!("  decision ({} iterations): {:7.1} ms", r.iterations, r.ms_per_decision);
        if r.envs > 1 {
            println!("  per environment: {:7.1} ms", r.ms_per_env_decision);
        }
        match (r.torch_ms_per_iteration, r.ratio) {
            (Some(t), Some(ratio)) => {
                println!("  PyTorch iteration: {t:.2} ms; ratio {ratio:.2} (median of {} paired rounds)", r.rounds.len());
                let per: Vec<String> = r.rounds.iter().filter_map(|&(o, t)| t.map(|t| format!("{o:.2}/{t:.2}"))).collect();
                println!("  rounds (ours/PyTorch ms): {}", per.join("  "));
            }
            _ => println!("  PyTorch: not available"),
        }
    }
    Ok(())
}
