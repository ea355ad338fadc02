//! Offline training: windows from the dataset, EM steps, per-epoch validation, metrics to
//! JSONL/CSV, checkpoints every epoch and every few minutes within one, resume (mid-epoch
//! too), a stop on SIGINT/SIGTERM that checkpoints first, and a NaN/inf guard that stops cleanly.

use anyhow::{anyhow, bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use salt_shared::nn::amx::PrecisionGuard;
use salt_shared::salt::checkpoint::TrainState;
use salt_shared::salt::{Checkpoint, ElboTerms, Normalizer, SaltConfig, SaltModel, ScoreMetric, Trainer, Windows};
use salt_shared::Dataset;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub config: SaltConfig,
    pub dataset: PathBuf,
    pub out_dir: PathBuf,
    pub resume: Option<PathBuf>,
    /// Validation batches per epoch (each of `batch_size` windows).
    pub val_batches: usize,
    pub progress: bool,
    /// Also checkpoint within an epoch this often (an epoch of the paper preset takes half an
    /// hour on two cores), so a killed run loses at most this much.
    pub checkpoint_every: Option<std::time::Duration>,
    /// Set by a signal: checkpoint after the current step and return.
    pub stop: Option<Arc<AtomicBool>>,
}

impl TrainOptions {
    /// Quiet training of `config` on `dataset` into `out_dir`: no resume, 4 validation batches,
    /// no progress bar, checkpoints at epoch ends only, no stop flag.
    pub fn new(config: SaltConfig, dataset: PathBuf, out_dir: PathBuf) -> Self {
        TrainOptions { config, dataset, out_dir, resume: None, val_batches: 4, progress: false, checkpoint_every: None, stop: None }
    }
}

/// Where a checkpoint written inside an epoch left off (`info["epoch_progress"]`): the steps of
/// epoch `state.epoch + 1` already done and the sums of its metrics so far.
#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
struct EpochProgress {
    steps_done: usize,
    acc: ElboTerms,
    e_grad_norm: f32,
    m_grad_norm: f32,
    seconds: f64,
}

/// One row of `metrics.jsonl` / `metrics.csv`.
#[derive(Clone, Debug, Serialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub steps: u64,
    pub seconds: f64,
    pub train: ElboTerms,
    pub train_loss: f64,
    pub val: ElboTerms,
    pub val_loss: f64,
    pub e_grad_norm: f32,
    pub m_grad_norm: f32,
}

#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub epochs: Vec<EpochMetrics>,
    pub checkpoint: PathBuf,
    pub metrics_jsonl: PathBuf,
    pub metrics_csv: PathBuf,
    pub train_windows: usize,
    pub val_windows: usize,
    pub num_params: usize,
    /// Stopped by a signal before the last epoch (the checkpoint holds where it stopped).
    pub interrupted: Option<String>,
}

fn bar(total: u64, show: bool) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} steps ({per_sec}, eta {eta})").expect("static template").progress_chars("=> "),
    );
    pb
}

pub fn train(opts: &TrainOptions) -> Result<TrainSummary> {
    // Refused before the dataset is read and the run folder made: a run of no epochs would leave
    // a folder without a checkpoint.
    if opts.config.train.epochs == 0 {
        bail!("0 epochs asked for (--epochs, or epochs in the config's [train]): nothing to train");
    }
    let (ds, _) = Dataset::read(&opts.dataset)?;
    let src = opts.dataset.display().to_string();
    let mut config = opts.config.clone();
    config.validate()?;
    config.bind_data_dims(ds.obs_dim, ds.act_dim, &src)?;
    if ds.obs_dim < config.model.goal_dim {
        bail!("{src}: observations have {} dims, fewer than the goal's {}", ds.obs_dim, config.model.goal_dim);
    }
    let resumed = match &opts.resume {
        Some(path) => {
            let ck = Checkpoint::load(path)?;
            if ck.config.model != config.model {
                bail!("checkpoint {}: its model config differs from the requested one (checkpoint: {:?})", path.display(), ck.config.model);
            }
            Some(ck)
        }
        None => None,
    };
    let tc = config.train.clone();
    let _precision = PrecisionGuard::set(tc.matmul).map_err(|e| anyhow!("[train] matmul = \"{}\": {e}", tc.matmul))?;
    let windows = Windows::cut(&ds, &config.model, tc.window_stride, tc.val_fraction, tc.seed, &src)?;
    let mut norm = match &resumed {
        Some(ck) => ck.norm.clone(),
        None => Normalizer::fit(&ds, config.model.goal_dim),
    };
    if let Some(target) = tc.score_target {
        if target == salt_shared::salt::ScoreTarget::Maze && config.model.goal_dim != 2 {
            bail!("score_target = \"maze\" needs 2-D goals (x, y); the model's goal_dim is {}", config.model.goal_dim);
        }
        if target != norm.score_metric.target() && resumed.is_some() && opts.progress {
            eprintln!("score targets switch from the checkpoint's {:?} distance to the {target:?} distance", norm.score_metric.target());
        }
        norm.score_metric = ScoreMetric::for_dataset(target, &ds, &src)?;
    }
    let model = SaltModel::new(&config.model);
    let num_params = model.num_params();
    let (mut trainer, start_epoch) = match &resumed {
        Some(ck) => (Trainer::resume(ck, tc.threads, tc.seed)?, ck.state.epoch),
        None => {
            let params = model.layout.init(tc.seed);
            (Trainer::new(model, params, tc.threads, tc.seed)?, 0)
        }
    };
    std::fs::create_dir_all(&opts.out_dir).with_context(|| format!("cannot create {}", opts.out_dir.display()))?;
    let ck_path = opts.out_dir.join("checkpoint.safetensors");
    let jsonl = opts.out_dir.join("metrics.jsonl");
    let csv = opts.out_dir.join("metrics.csv");
    let append = resumed.is_some();
    let open = |p: &Path| {
        std::fs::OpenOptions::new()
            .create(true)
            .append(append)
            .write(true)
            .truncate(!append)
            .open(p)
            .with_context(|| format!("cannot open {}", p.display()))
    };
    let mut jf = open(&jsonl)?;
    let mut cf = open(&csv)?;
    if !append {
        writeln!(cf, "epoch,steps,seconds,train_loss,val_loss,train_rec_o0,train_rec_segment,train_score,train_policy,train_kl_s0,train_kl_s,train_kl_z,val_rec_o0,val_rec_segment,val_score,val_policy,val_kl_s0,val_kl_s,val_kl_z,val_action_mse,e_grad_norm,m_grad_norm")?;
    }
    let steps_per_epoch = if tc.steps_per_epoch > 0 { tc.steps_per_epoch } else { windows.train.len().div_ceil(tc.batch_size) };
    let val_sets: Vec<Vec<usize>> = {
        let pool = if windows.val.is_empty() { &windows.train } else { &windows.val };
        let n = opts.val_batches.max(1);
        (0..n).map(|i| (0..tc.batch_size).map(|j| pool[(i * tc.batch_size + j) * 7919 % pool.len()]).collect()).collect()
    };
    // `epoch`: the epochs completed; `progress`: how far into the next one.
    let save = |trainer: &Trainer, epoch: usize, progress: Option<&EpochProgress>| -> Result<()> {
        let mut info = std::collections::HashMap::new();
        info.insert("dataset".into(), src.clone());
        if let Some(env) = ds.metadata("env") {
            info.insert("env".into(), env.to_string());
        }
        if let Some(p) = progress {
            info.insert("epoch_progress".into(), serde_json::to_string(p)?);
        }
        Checkpoint {
            config: config.clone(),
            norm: norm.clone(),
            params: trainer.params.clone(),
            adam: Some(trainer.adam.clone()),
            state: TrainState { epoch, step: trainer.step, adam_steps: vec![], info },
        }
        .save(&ck_path)
    };
    // The learning-rate schedule runs over every step of every epoch, resumed runs included.
    let total_steps = tc.epochs * steps_per_epoch;
    let mut resume_progress: EpochProgress = match resumed.as_ref().and_then(|ck| ck.state.info.get("epoch_progress")) {
        Some(text) => {
            serde_json::from_str(text).with_context(|| format!("checkpoint {}: 'epoch_progress'", opts.resume.as_ref().unwrap().display()))?
        }
        None => EpochProgress::default(),
    };
    resume_progress.steps_done = resume_progress.steps_done.min(steps_per_epoch);
    if !(resume_progress.seconds.is_finite() && resume_progress.seconds >= 0.0) {
        bail!("checkpoint {}: 'epoch_progress' has {} seconds", opts.resume.as_ref().unwrap().display(), resume_progress.seconds);
    }
    let mut epochs = Vec::new();
    let mut last_save = std::time::Instant::now();
    for epoch in start_epoch + 1..=tc.epochs {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(tc.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9));
        // A run stopped within this epoch goes on where it stopped: the same batches follow.
        let p = std::mem::take(&mut resume_progress);
        for _ in 0..p.steps_done {
            windows.sample(&mut rng, tc.batch_size);
        }
        // The epoch's time so far: before the stop, plus since (an Instant cannot be moved back
        // before the machine's boot, which may be more recent than the epoch's start).
        let (t0, seconds_before) = (std::time::Instant::now(), p.seconds);
        let pb = bar(steps_per_epoch as u64, opts.progress);
        pb.set_message(format!("epoch {epoch}/{}", tc.epochs));
        pb.set_position(p.steps_done as u64);
        let (mut acc, mut en, mut mn) = (p.acc, p.e_grad_norm, p.m_grad_norm);
        for i in p.steps_done..steps_per_epoch {
            let starts = windows.sample(&mut rng, tc.batch_size);
            let batch = windows.batch(&ds, &norm, &config.model, &starts);
            let scale = tc.lr_scale(trainer.step as usize, total_steps);
            let st = trainer.em_step(&batch, tc.lr_e * scale, tc.lr_m * scale, tc.grad_clip, &[]);
            if st.diverged(&trainer.params) {
                pb.abandon();
                return Err(st.divergence_error(&format!("epoch {epoch}, step {}", trainer.step), &ck_path));
            }
            acc.add_scaled(&st.m_terms, 1.0 / steps_per_epoch as f64);
            en += st.e_grad_norm / steps_per_epoch as f32;
            mn += st.m_grad_norm / steps_per_epoch as f32;
            pb.inc(1);
            let stop = opts.stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed));
            let due = opts.checkpoint_every.is_some_and(|every| last_save.elapsed() >= every);
            if (stop || due) && i + 1 < steps_per_epoch {
                let progress =
                    EpochProgress { steps_done: i + 1, acc, e_grad_norm: en, m_grad_norm: mn, seconds: seconds_before + t0.elapsed().as_secs_f64() };
                save(&trainer, epoch - 1, Some(&progress))?;
                last_save = std::time::Instant::now();
                if opts.progress {
                    // A run in the background writes no bar into its log: this line says it moves.
                    let per_step = t0.elapsed().as_secs_f64() / (i + 1 - p.steps_done) as f64;
                    pb.suspend(|| eprintln!("epoch {epoch}: step {} of {steps_per_epoch}, {per_step:.2} s per step, checkpoint written", i + 1));
                }
                if stop {
                    pb.abandon();
                    return Ok(TrainSummary {
                        epochs,
                        checkpoint: ck_path.clone(),
                        metrics_jsonl: jsonl,
                        metrics_csv: csv,
                        train_windows: windows.train.len(),
                        val_windows: windows.val.len(),
                        num_params,
                        interrupted: Some(format!("epoch {epoch}, step {} of {steps_per_epoch}", i + 1)),
                    });
                }
            }
        }
        pb.finish_and_clear();
        let mut val = ElboTerms::default();
        for (i, starts) in val_sets.iter().enumerate() {
            let batch = windows.batch(&ds, &norm, &config.model, starts);
            val.add_scaled(&trainer.evaluate(&batch, 12345 + i as u64), 1.0 / val_sets.len() as f64);
        }
        save(&trainer, epoch, None)?;
        last_save = std::time::Instant::now();
        let m = EpochMetrics {
            epoch,
            steps: trainer.step,
            seconds: seconds_before + t0.elapsed().as_secs_f64(),
            train_loss: acc.loss(),
            train: acc,
            val_loss: val.loss(),
            val,
            e_grad_norm: en,
            m_grad_norm: mn,
        };
        writeln!(jf, "{}", serde_json::to_string(&m)?)?;
        let (a, v) = (&m.train, &m.val);
        writeln!(
            cf,
            "{},{},{:.3},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.4},{:.4}",
            m.epoch,
            m.steps,
            m.seconds,
            m.train_loss,
            m.val_loss,
            a.rec_o0,
            a.rec_segment,
            a.score,
            a.policy,
            a.kl_s0,
            a.kl_s,
            a.kl_z,
            v.rec_o0,
            v.rec_segment,
            v.score,
            v.policy,
            v.kl_s0,
            v.kl_s,
            v.kl_z,
            v.action_mse,
            m.e_grad_norm,
            m.m_grad_norm
        )?;
        jf.flush()?;
        cf.flush()?;
        if opts.progress {
            eprintln!(
                "epoch {epoch}: train loss {:.3}  val loss {:.3}  val policy ll {:.3}  val action mse {:.4}  ({:.1} s)",
                m.train_loss, m.val_loss, v.policy, v.action_mse, m.seconds
            );
        }
        epochs.push(m);
    }
    Ok(TrainSummary {
        epochs,
        checkpoint: ck_path,
        metrics_jsonl: jsonl,
        metrics_csv: csv,
        train_windows: windows.train.len(),
        val_windows: windows.val.len(),
        num_params,
        interrupted: None,
    })
}
