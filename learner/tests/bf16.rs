//! Training with bf16 matrix products (`[train] matmul = "bf16"`). Its own test binary: the
//! precision is a process-wide switch and must not reach the f32 tests running in parallel.

use salt_learner::{train, TrainOptions};
use salt_shared::nn::amx::{matmul_precision, set_matmul_precision, MatmulPrecision};
use salt_shared::salt::{Checkpoint, SaltModel, Trainer, Windows};
use salt_shared::Dataset;

mod common;
use common::{dataset, tiny};

fn train_with(m: MatmulPrecision, data: &std::path::Path, out: std::path::PathBuf) -> anyhow::Result<salt_learner::TrainSummary> {
    let mut config = tiny(4, 40);
    config.train.matmul = m;
    train(&TrainOptions {
        config,
        dataset: data.to_path_buf(),
        out_dir: out,
        resume: None,
        val_batches: 2,
        progress: false,
        checkpoint_every: None,
        stop: None,
    })
}

/// Where the CPU has neither AMX-BF16 tiles nor AVX512-BF16, asking for bf16 products fails,
/// naming the setting and what is missing; where it has either (as /proc/cpuinfo says), the
/// switch is accepted.
#[test]
fn bf16_is_refused_by_name_without_a_bf16_engine_and_accepted_with_one() {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let has_engine = cpuinfo.split_whitespace().any(|w| w == "amx_bf16" || w == "avx512_bf16");
    if has_engine {
        set_matmul_precision(MatmulPrecision::Bf16).expect("/proc/cpuinfo lists a bf16 engine");
        set_matmul_precision(MatmulPrecision::F32).unwrap();
        return;
    }
    assert!(set_matmul_precision(MatmulPrecision::Bf16).is_err());
    let dir = tempfile::tempdir().unwrap();
    let data = dataset("pointmaze-medium", 4, 200, dir.path());
    let err = format!("{:#}", train_with(MatmulPrecision::Bf16, &data, dir.path().join("bf16")).unwrap_err());
    assert!(err.contains("[train] matmul = \"bf16\"") && err.contains("AVX512-BF16"), "{err}");
}

/// Where the CPU has a bf16 engine: the loss falls about as far as with f32 products, and one model
/// evaluated both ways gives nearly the same ELBO.
#[test]
#[ignore = "needs AMX-BF16 or AVX512-BF16: .ci/run runs the bf16_engine_ tests where /proc/cpuinfo lists either"]
fn bf16_engine_products_train_like_f32() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset("pointmaze-medium", 24, 200, dir.path());
    set_matmul_precision(MatmulPrecision::Bf16).expect("this test needs AMX-BF16 or AVX512-BF16");
    let run = |m: MatmulPrecision, name: &str| train_with(m, &data, dir.path().join(name));
    set_matmul_precision(MatmulPrecision::F32).unwrap();
    let f32_run = run(MatmulPrecision::F32, "f32").unwrap();
    let bf16_run = run(MatmulPrecision::Bf16, "bf16").unwrap();
    assert_eq!(matmul_precision(), MatmulPrecision::F32, "training restores the precision it found");
    let (a0, a1) = (f32_run.epochs[0].val_loss, f32_run.epochs.last().unwrap().val_loss);
    let (b0, b1) = (bf16_run.epochs[0].val_loss, bf16_run.epochs.last().unwrap().val_loss);
    eprintln!("validation loss: f32 {a0:.2} -> {a1:.2}, bf16 {b0:.2} -> {b1:.2}");
    assert!(b1 < b0, "bf16: validation loss did not fall: {b0} -> {b1}");
    assert!((b1 - a1).abs() < 0.25 * (a0 - a1).abs(), "bf16 ends at {b1:.2}, f32 at {a1:.2} (f32 fell {:.2})", a0 - a1);
    let ck = Checkpoint::load(&bf16_run.checkpoint).unwrap();
    assert_eq!(ck.config.train.matmul, MatmulPrecision::Bf16, "the checkpoint records the precision");

    // The same parameters and noise, evaluated with f32 and with bf16 products.
    let (ds, _) = Dataset::read(&data).unwrap();
    let t = &ck.config.train;
    let w = Windows::cut(&ds, &ck.config.model, t.window_stride, t.val_fraction, t.seed, "test").unwrap();
    let batch = w.batch(&ds, &ck.norm, &ck.config.model, &w.val[..w.val.len().min(64)]);
    let mut tr = Trainer::new(SaltModel::new(&ck.config.model), ck.params.clone(), 2, 0).unwrap();
    set_matmul_precision(MatmulPrecision::Bf16).unwrap();
    let bf = -tr.evaluate(&batch, 5).elbo();
    set_matmul_precision(MatmulPrecision::F32).unwrap();
    let fp = -tr.evaluate(&batch, 5).elbo();
    assert!(bf.is_finite() && ((bf - fp) / fp).abs() < 1e-2, "negative ELBO: bf16 {bf}, f32 {fp}");
}
