//! Training OPOSM offline: stride-1 windows of the dataset, one E-step and one M-step per batch,
//! a held-out validation every `val_every` steps that keeps the checkpoint with the best s_T
//! loss (`best.safetensors`, the model that plans), metrics to JSONL, a resumable checkpoint
//! with Adam's moments (`checkpoint.safetensors`) at each validation and every few minutes,
//! and a stop on SIGINT/SIGTERM that checkpoints first.

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use salt_shared::nn::amx::PrecisionGuard;
use salt_shared::oposm::{EpochOrder, OposmCheckpoint, OposmConfig, OposmModel, OposmTerms, OposmTrainState, OposmTrainer, OposmWindows};
use salt_shared::Dataset;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct OposmTrainOptions {
    pub config: OposmConfig,
    pub dataset: PathBuf,
    pub out_dir: PathBuf,
    pub progress: bool,
    /// Also checkpoint between validations this often.
    pub checkpoint_every: Duration,
    /// Set by a signal: checkpoint after the current step and return.
    pub stop: Option<Arc<AtomicBool>>,
}

/// The held-out losses as the authors' `get_losses` defines them (each per step of a window:
/// the s_T and KL terms divided by T, the action term averaged over steps), beside the x-y
/// error of the predicted s_T in metres.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct OposmValidation {
    pub loss: f64,
    pub s_t_loss: f64,
    pub a_loss: f64,
    pub kl_loss: f64,
    pub s_t_xy_error_m: f64,
    pub action_mse: f64,
}

impl OposmValidation {
    pub fn from_terms(t: &OposmTerms, windows: usize, cfg: &OposmConfig) -> Self {
        let (n, h) = (windows as f64, cfg.model.horizon as f64);
        let s_t_loss = -t.log_st / n / h;
        let a_loss = -t.log_pi / n / h;
        let kl_loss = t.kl / n / h;
        OposmValidation {
            loss: cfg.train.alpha as f64 * s_t_loss + a_loss + cfg.train.beta as f64 * kl_loss,
            s_t_loss,
            a_loss,
            kl_loss,
            s_t_xy_error_m: t.st_xy_error / n,
            action_mse: t.action_se / (n * h * cfg.model.act_dim as f64),
        }
    }
}

/// One row of `metrics.jsonl`: the mean training losses since the last row, and the validation.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct OposmMetrics {
    pub step: u64,
    pub seconds: f64,
    pub e_loss: f64,
    pub m_loss: f64,
    pub e_grad_norm: f64,
    pub m_grad_norm: f64,
    pub val: OposmValidation,
    pub best: bool,
}

#[derive(Clone, Debug)]
pub struct OposmTrainSummary {
    pub checkpoint: PathBuf,
    pub best: PathBuf,
    pub metrics_jsonl: PathBuf,
    pub rows: Vec<OposmMetrics>,
    pub train_windows: usize,
    pub val_windows: usize,
    pub num_params: usize,
    /// Stopped by a signal before the last step (the checkpoint holds where it stopped).
    pub interrupted: Option<u64>,
}

/// Metrics accumulated since the last validation.
#[derive(Default)]
struct Interval {
    steps: u64,
    e: f64,
    m: f64,
    ge: f64,
    gm: f64,
}

pub fn train_oposm(opts: &OposmTrainOptions) -> Result<OposmTrainSummary> {
    let mut config = opts.config.clone();
    config.validate()?;
    let src = opts.dataset.display().to_string();
    let (ds, _) = Dataset::read(&opts.dataset)?;
    ds.validate(&src)?;
    config.bind_data_dims(ds.obs_dim, ds.act_dim, &src)?;
    let windows = OposmWindows::cut(&ds, config.model.horizon, config.train.val_fraction, &src)?;
    std::fs::create_dir_all(&opts.out_dir).with_context(|| format!("cannot create {}", opts.out_dir.display()))?;
    let ck_path = opts.out_dir.join("checkpoint.safetensors");
    let best_path = opts.out_dir.join("best.safetensors");
    let metrics_path = opts.out_dir.join("metrics.jsonl");
    let _precision = PrecisionGuard::set(config.train.matmul).map_err(anyhow::Error::msg)?;

    let model = OposmModel::new(&config.model);
    let (mut trainer, mut state) = if ck_path.exists() {
        let ck = OposmCheckpoint::load(&ck_path)?;
        if ck.config.model != config.model {
            bail!("{} was trained with another model config than this run's: start in another --out, or delete it", ck_path.display());
        }
        let mut t = OposmTrainer::new(model, ck.params, config.train.threads, config.train.seed, (config.train.alpha, config.train.beta))?;
        t.step = ck.state.step;
        let mut state = ck.state;
        match ck.adam {
            Some(adam) => t.adam = adam,
            None => {
                // A weights-only checkpoint carried between machines: Adam starts afresh here,
                // and the state says where.
                eprintln!("{}: no Adam moments (a carried checkpoint); they start afresh at step {}", ck_path.display(), t.step);
                let key = "adam_restarted_at_steps";
                let at = state.info.get(key).map_or(t.step.to_string(), |v| format!("{v},{}", t.step));
                state.info.insert(key.into(), at);
            }
        }
        (t, state)
    } else {
        let params = model.layout.init(config.train.seed);
        let mut state = OposmTrainState::default();
        state.info.insert("dataset".into(), src.clone());
        state.info.insert("dataset_sha256".into(), salt_shared::file_sha256(&opts.dataset)?);
        (OposmTrainer::new(model, params, config.train.threads, config.train.seed, (config.train.alpha, config.train.beta))?, state)
    };
    // A carried checkpoint comes without the best one: the next validation writes it afresh.
    if !best_path.exists() {
        state.best_val_st_loss = None;
        state.best_step = None;
    }
    // Rows past the checkpoint (a run killed between a row and its checkpoint) are redone.
    let mut rows_before = read_metrics(&metrics_path)?;
    if rows_before.iter().any(|r| r.step > trainer.step) {
        rows_before.retain(|r| r.step <= trainer.step);
        let text: String = rows_before.iter().map(|r| serde_json::to_string(r).map(|l| l + "\n")).collect::<Result<_, _>>()?;
        salt_shared::replace_file(&metrics_path, text)?;
    }
    let start = trainer.step;
    let num_params = trainer.model.num_params();
    let val_starts = windows.val_starts(config.train.val_windows);
    let tc = config.train.clone();

    let bar = if opts.progress { ProgressBar::new(tc.steps) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("OPOSM [{bar:30}] {pos}/{len} steps ({per_sec}, eta {eta}) {msg}")
            .expect("static template")
            .progress_chars("=> "),
    );
    bar.set_position(start);
    let mut order = EpochOrder::default();
    let mut interval = Interval::default();
    let mut rows = rows_before;
    let (t0, mut last_save) = (Instant::now(), Instant::now());
    let seconds_before = state.seconds;
    let save = |trainer: &OposmTrainer, state: &OposmTrainState, path: &Path| -> Result<()> {
        let mut s = state.clone();
        s.step = trainer.step;
        s.seconds = seconds_before + t0.elapsed().as_secs_f64();
        OposmCheckpoint { config: config.clone(), params: trainer.params.clone(), adam: Some(trainer.adam.clone()), state: s }.save(path)
    };
    let mut interrupted = None;
    while trainer.step < tc.steps {
        let starts = windows.train_starts(trainer.step, tc.batch_size, tc.seed, &mut order);
        let batch = windows.batch(&ds, &starts);
        let s = trainer.step(&batch, tc.lr);
        if trainer.diverged(&s) {
            bail!(
                "OPOSM training diverged at step {} (E loss {:.4e}, M loss {:.4e}); {} holds the last good state",
                trainer.step,
                s.e_loss,
                s.m_loss,
                ck_path.display()
            );
        }
        interval.steps += 1;
        interval.e += s.e_loss;
        interval.m += s.m_loss;
        interval.ge += s.e_grad_norm as f64;
        interval.gm += s.m_grad_norm as f64;
        bar.inc(1);
        if trainer.step % 20 == 0 {
            bar.set_message(format!("E {:.3} M {:.3}", s.e_loss, s.m_loss));
        }
        // Where no bar is drawn (a log file), a line now and then says how far it is.
        if opts.progress && !std::io::IsTerminal::is_terminal(&std::io::stderr()) && trainer.step % 200 == 0 {
            let rate = (trainer.step - start) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
            eprintln!("step {}/{}: {rate:.2} steps/s, E {:.4} M {:.4}", trainer.step, tc.steps, s.e_loss, s.m_loss);
        }
        let at_val = trainer.step % tc.val_every == 0 || trainer.step == tc.steps;
        if at_val {
            let mut terms = OposmTerms::default();
            for chunk in val_starts.chunks(tc.batch_size) {
                terms.add(&trainer.evaluate(&windows.batch(&ds, chunk), 0x5eed));
            }
            let val = OposmValidation::from_terms(&terms, val_starts.len(), &config);
            let best = state.best_val_st_loss.is_none_or(|b| val.s_t_loss < b);
            if best {
                state.best_val_st_loss = Some(val.s_t_loss);
                state.best_step = Some(trainer.step);
                let mut s = state.clone();
                s.step = trainer.step;
                s.seconds = seconds_before + t0.elapsed().as_secs_f64();
                OposmCheckpoint { config: config.clone(), params: trainer.params.clone(), adam: None, state: s }.save(&best_path)?;
            }
            let n = interval.steps.max(1) as f64;
            let row = OposmMetrics {
                step: trainer.step,
                seconds: seconds_before + t0.elapsed().as_secs_f64(),
                e_loss: interval.e / n,
                m_loss: interval.m / n,
                e_grad_norm: interval.ge / n,
                m_grad_norm: interval.gm / n,
                val,
                best,
            };
            append_metrics(&metrics_path, &row)?;
            bar.println(format!(
                "step {:>6}: E {:.4} M {:.4} | held-out s_T {:.4}{} ({:.3} m x-y) a {:.4} KL {:.4}",
                row.step,
                row.e_loss,
                row.m_loss,
                val.s_t_loss,
                if best { " best" } else { "" },
                val.s_t_xy_error_m,
                val.a_loss,
                val.kl_loss
            ));
            rows.push(row);
            interval = Interval::default();
        }
        let stop = opts.stop.as_ref().is_some_and(|f| f.load(Ordering::Relaxed));
        if at_val || stop || last_save.elapsed() >= opts.checkpoint_every {
            save(&trainer, &state, &ck_path)?;
            last_save = Instant::now();
        }
        if stop {
            interrupted = Some(trainer.step);
            break;
        }
    }
    bar.finish_and_clear();
    if trainer.step == start && !ck_path.exists() {
        save(&trainer, &state, &ck_path)?;
    }
    Ok(OposmTrainSummary {
        checkpoint: ck_path,
        best: best_path,
        metrics_jsonl: metrics_path,
        rows,
        train_windows: windows.train.len(),
        val_windows: windows.val.len(),
        num_params,
        interrupted,
    })
}

fn append_metrics(path: &Path, row: &OposmMetrics) -> Result<()> {
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("cannot open {}", path.display()))?;
    writeln!(f, "{}", serde_json::to_string(row)?).with_context(|| format!("cannot write {}", path.display()))?;
    f.sync_data().with_context(|| format!("cannot sync {}", path.display()))
}

/// The rows of an OPOSM `metrics.jsonl` (none if it does not exist); a damaged row is an error
/// naming the file and the line.
pub fn read_metrics(path: &Path) -> Result<Vec<OposmMetrics>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("{}: line {} is not an OPOSM metrics row", path.display(), i + 1)))
        .collect()
}
