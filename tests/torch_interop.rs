//! The PyTorch definition of the model (`bench/salt_torch.py`) against ours.
//!
//! - Always: our forward terms and gradients on `tests/fixtures/tiny_reference.safetensors`, a
//!   fixture PyTorch wrote once (a `tiny` model, one batch, its ELBO terms and gradients).
//! - Always: every preset's parameter layout (SALT and raw-state) equals the manifest that the
//!   PyTorch definition wrote (`bench/salt_layout.json`), names, shapes, dtypes and order, and the
//!   manifest's model configs are our presets'. A renamed or reshaped tensor on either side fails.
//! - Where torch is importable (`cargo test --test torch_interop -- --ignored`, which `.ci/run`
//!   runs when it finds torch and reports as skipped otherwise): a checkpoint loaded into PyTorch
//!   gives our ELBO terms on one batch and our gradient of every tensor (the reference gradients,
//!   as llm.c's `test_gpt2` checks its engine against PyTorch's), and written back it is the
//!   same checkpoint, on which `salt eval` makes the same plans.

use salt_shared::salt::checkpoint::write_safetensors;
use salt_shared::salt::{Batch, Checkpoint, ElboTerms, ModelConfig, Normalizer, Pass, SaltConfig, SaltModel, Workspace};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bound(preset: &str, obs: usize, act: usize, raw_state: bool) -> SaltConfig {
    let mut c = SaltConfig::preset(preset).unwrap();
    c.model.state_abstraction = !raw_state;
    c.bind_data_dims(obs, act, "test").unwrap();
    c
}

/// Names, shapes and dtypes in parameter order, as the manifest lists them.
fn layout_rows(model: &SaltModel) -> Vec<Value> {
    model.layout.entries.iter().map(|e| serde_json::json!([e.name, e.shape, "F32"])).collect()
}

fn manifest_mismatches(manifest: &Value) -> Vec<String> {
    let mut problems = vec![];
    for (key, entry) in manifest.as_object().expect("the manifest is an object") {
        let (preset, raw) = match key.strip_suffix("-raw-state") {
            Some(p) => (p, true),
            None => (key.as_str(), false),
        };
        let ours = bound(preset, 29, 8, raw).model;
        let theirs: ModelConfig = serde_json::from_value(entry["config"].clone()).unwrap_or_else(|e| panic!("{key}: config: {e}"));
        if theirs != ours {
            problems.push(format!("{key}: the PyTorch config {theirs:?} is not our preset {ours:?}"));
        }
        let (want, got) = (entry["tensors"].as_array().unwrap(), layout_rows(&SaltModel::new(&ours)));
        for i in 0..want.len().max(got.len()) {
            if want.get(i) != got.get(i) {
                let show = |v: Option<&Value>| v.map_or("nothing".to_string(), Value::to_string);
                problems.push(format!("{key}: tensor {i}: PyTorch {}, ours {}", show(want.get(i)), show(got.get(i))));
            }
        }
    }
    problems
}

#[test]
fn every_preset_has_the_layout_of_the_pytorch_definition() {
    let path = repo().join("bench/salt_layout.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let manifest: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(manifest.as_object().unwrap().len(), 6, "3 presets x (SALT, raw-state)");
    let problems = manifest_mismatches(&manifest);
    assert!(problems.is_empty(), "{}", problems.join("\n"));

    // The test can fail: one renamed tensor of one network is caught, by name.
    let mut renamed = manifest.clone();
    renamed["paper"]["tensors"][40][0] = Value::from("dynamics.net.trunk.0.weight_renamed");
    let problems = manifest_mismatches(&renamed);
    assert!(problems.len() == 1 && problems[0].contains("paper: tensor 40") && problems[0].contains("weight_renamed"), "{problems:?}");
}

/// The reference fixture (`python3 bench/salt_torch.py fixture --out tests/fixtures/tiny_reference.safetensors`,
/// written once with torch): a `tiny` model with PyTorch's initialisation, one batch, and
/// PyTorch's ELBO terms and gradients at the posterior means. Our engine must reproduce them;
/// no torch needed. Returns the worst gradient difference (relative to its tensor's scale).
fn check_against_fixture(perturb: Option<(&str, usize, f32)>) -> Result<f64, String> {
    let path = repo().join("tests/fixtures/tiny_reference.safetensors");
    let (meta, t) = salt_shared::salt::checkpoint::read_safetensors(&path, "PyTorch fixture").unwrap();
    let mc: ModelConfig = serde_json::from_str(&meta["config"]).unwrap();
    assert_eq!(mc, bound("tiny", 29, 8, false).model, "the fixture is of the tiny preset");
    let model = SaltModel::new(&mc);
    let mut params = vec![0.0; model.num_params()];
    for e in &model.layout.entries {
        params[e.range()].copy_from_slice(&tensor(&t, &format!("param.{}", e.name), &e.shape));
    }
    let (b, w) = (t["batch.goal"].0[0], mc.window());
    let batch = Batch {
        size: b,
        obs: tensor(&t, "batch.obs", &[b, w + 1, mc.obs_dim]),
        act: tensor(&t, "batch.act", &[b, w, mc.act_dim]),
        goal: tensor(&t, "batch.goal", &[b, mc.goal_dim]),
        score: tensor(&t, "batch.score", &[b, mc.segments]),
    };
    let mut grads = vec![0.0; model.num_params()];
    let sums = model.elbo_shard(&params, &batch, 0, Pass::FullAtMeans, 1.0 / b as f32, &mut grads, &mut Workspace::default());
    if let Some((name, i, by)) = perturb {
        let e = model.layout.entries.iter().find(|e| e.name == name).unwrap();
        grads[e.offset + i] += by;
    }
    let mut ours = ElboTerms::default();
    ours.add_scaled(&sums, 1.0 / b as f64);
    let terms: Value = serde_json::from_str(&meta["terms"]).unwrap();
    compare_terms(&ours, &terms, 1e-5, "fixture");
    let (worst, name) = compare_grads(&model, &grads, &t, "grad.");
    if worst < 1e-4 {
        Ok(worst)
    } else {
        Err(format!("the gradient of {name} differs from PyTorch's by {worst:.2e} of its scale"))
    }
}

#[test]
fn our_engine_reproduces_pytorchs_terms_and_gradients_on_the_fixture() {
    let worst = check_against_fixture(None).unwrap();
    eprintln!("largest gradient difference from PyTorch's: {worst:.2e} of its tensor's scale");
    // One gradient entry off by 1e-3 is caught, by name.
    let e = check_against_fixture(Some(("dynamics.net.trunk.0.weight", 5, 1e-3))).unwrap_err();
    eprintln!("perturbed: {e}");
    assert!(e.contains("dynamics.net.trunk.0.weight"), "{e}");
}

fn python_has_torch() -> bool {
    Command::new("python3").args(["-c", "import torch"]).output().is_ok_and(|o| o.status.success())
}

fn salt_torch(args: &[&str]) -> String {
    let out = Command::new("python3").arg(repo().join("bench/salt_torch.py")).args(args).output().expect("run python3");
    assert!(out.status.success(), "salt_torch.py {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// Uniform numbers in [0, 1) from splitmix64, reproducible.
fn uniform(seed: u64) -> impl FnMut() -> f32 {
    let mut state = seed;
    move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A checkpoint of freshly initialised weights (slightly spread, so no term is degenerate) with
/// a non-trivial normalisation.
fn checkpoint(cfg: &SaltConfig, path: &Path) -> Checkpoint {
    let model = SaltModel::new(&cfg.model);
    let mut u = uniform(7);
    let params: Vec<f32> = model.layout.init(3).into_iter().map(|p| p * 1.5 + 0.02 * (u() - 0.5)).collect();
    let (o, g) = (cfg.model.obs_dim, cfg.model.goal_dim);
    let norm = Normalizer {
        obs_mean: (0..o).map(|i| 0.1 * i as f32).collect(),
        obs_std: (0..o).map(|i| 1.0 + 0.05 * i as f32).collect(),
        goal_mean: vec![0.1; g],
        goal_std: vec![1.1; g],
        score_scale: 3.5,
        score_metric: Default::default(),
    };
    let ck = Checkpoint { config: cfg.clone(), norm, params, adam: None, state: Default::default() };
    ck.save(path).unwrap();
    ck
}

fn random_batch(cfg: &ModelConfig, b: usize) -> Batch {
    let mut u = uniform(11);
    let mut batch = Batch::zeros(cfg, b);
    batch.obs.iter_mut().for_each(|x| *x = 4.0 * u() - 2.0);
    batch.act.iter_mut().for_each(|x| *x = 2.0 * u() - 1.0);
    batch.goal.iter_mut().for_each(|x| *x = 3.0 * u() - 1.5);
    batch.score.iter_mut().for_each(|x| *x = -3.0 * u());
    batch
}

/// Our terms with every posterior replaced by its mean, per window, and the gradient of the
/// mean -ELBO there.
fn our_terms(ck: &Checkpoint, batch: &Batch) -> (ElboTerms, Vec<f32>) {
    let model = SaltModel::new(&ck.config.model);
    let mut grads = vec![0.0; model.num_params()];
    let scale = 1.0 / batch.size as f32;
    let sums = model.elbo_shard(&ck.params, batch, 0, Pass::FullAtMeans, scale, &mut grads, &mut Workspace::default());
    let mut t = ElboTerms::default();
    t.add_scaled(&sums, 1.0 / batch.size as f64);
    (t, grads)
}

type Tensors = std::collections::HashMap<String, (Vec<usize>, Vec<u8>)>;

/// Tensor `name` of a safetensors file's tensors, which must have `shape`.
fn tensor(tensors: &Tensors, name: &str, shape: &[usize]) -> Vec<f32> {
    let (have, bytes) = tensors.get(name).unwrap_or_else(|| panic!("no tensor {name}"));
    assert_eq!(have, shape, "{name}");
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
}

/// The largest difference of a gradient entry from PyTorch's (tensor `prefix + name`), relative
/// to the largest entry of its tensor (the scale that entry's rounding lives on), over all
/// tensors; with its tensor.
fn compare_grads(model: &SaltModel, ours: &[f32], theirs: &Tensors, prefix: &str) -> (f64, String) {
    let mut worst = (0.0f64, String::new());
    for e in &model.layout.entries {
        let g = tensor(theirs, &format!("{prefix}{}", e.name), &e.shape);
        let mine = &ours[e.range()];
        let scale = g.iter().chain(mine).fold(1e-6f32, |m, x| m.max(x.abs())) as f64;
        let d = g.iter().zip(mine).map(|(a, b)| (a - b).abs() as f64).fold(0.0, f64::max) / scale;
        if d > worst.0 {
            worst = (d, e.name.clone());
        }
    }
    worst
}

fn write_batch(cfg: &ModelConfig, batch: &Batch, path: &Path) {
    let (b, t) = (batch.size, cfg.window());
    let tensors: Vec<(String, Vec<usize>, &[f32])> = vec![
        ("obs".into(), vec![b, t + 1, cfg.obs_dim], &batch.obs),
        ("act".into(), vec![b, t, cfg.act_dim], &batch.act),
        ("goal".into(), vec![b, cfg.goal_dim], &batch.goal),
        ("score".into(), vec![b, cfg.segments], &batch.score),
    ];
    write_safetensors(path, &tensors, Default::default()).unwrap();
}

/// The largest absolute difference between our terms and PyTorch's, after checking each
/// against `rel` relative tolerance.
fn compare_terms(ours: &ElboTerms, theirs: &Value, rel: f64, what: &str) -> f64 {
    let ours = serde_json::to_value(ours).unwrap();
    let mut worst = 0.0f64;
    for (name, v) in ours.as_object().unwrap() {
        let (a, b) = (v.as_f64().unwrap(), theirs[name].as_f64().unwrap_or_else(|| panic!("{what}: PyTorch has no term {name}")));
        let d = (a - b).abs();
        assert!(d <= rel * a.abs().max(1.0), "{what}: {name}: ours {a}, PyTorch {b} (difference {d:.3e})");
        worst = worst.max(d);
    }
    worst
}

#[test]
#[ignore = "needs PyTorch (python3 -c 'import torch'); .ci/run runs it where torch is importable"]
fn pytorch_gives_our_elbo_terms_and_writes_back_the_same_checkpoint() {
    assert!(python_has_torch(), "python3 cannot import torch: this test needs it");
    let dir = tempfile::tempdir().unwrap();
    for (preset, raw, b) in [("paper", false, 16), ("paper", true, 16), ("small", false, 32), ("tiny", false, 8)] {
        let cfg = bound(preset, 29, 8, raw);
        let what = format!("{preset}{}", if raw { " raw-state" } else { "" });
        let ck_path = dir.path().join(format!("{preset}-{raw}.safetensors"));
        let ck = checkpoint(&cfg, &ck_path);
        let batch = random_batch(&cfg.model, b);
        let batch_path = dir.path().join(format!("{preset}-{raw}-batch.safetensors"));
        write_batch(&cfg.model, &batch, &batch_path);
        let grads_path = dir.path().join(format!("{preset}-{raw}-grads.safetensors"));
        let (ck_arg, batch_arg, grads_arg) = (ck_path.to_str().unwrap(), batch_path.to_str().unwrap(), grads_path.to_str().unwrap());
        let theirs: Value =
            serde_json::from_str(&salt_torch(&["terms", "--checkpoint", ck_arg, "--batch", batch_arg, "--grads", grads_arg])).unwrap();
        let (ours, grads) = our_terms(&ck, &batch);
        let worst = compare_terms(&ours, &theirs, 2e-5, &what);
        let (_, theirs_grads) = salt_shared::salt::checkpoint::read_safetensors(&grads_path, "PyTorch gradients").unwrap();
        let (worst_grad, tensor) = compare_grads(&SaltModel::new(&cfg.model), &grads, &theirs_grads, "");
        eprintln!(
            "{what}: -ELBO {:.4} ours; largest absolute difference of a term {worst:.3e}, of a gradient entry {worst_grad:.2e} of its tensor's largest ({tensor})",
            ours.loss()
        );
        assert!(worst_grad < 1e-4, "{what}: gradients of {tensor} differ from PyTorch's by {worst_grad:.2e} of their scale");

        let back = dir.path().join(format!("{preset}-{raw}-back.safetensors"));
        salt_torch(&["roundtrip", "--checkpoint", ck_path.to_str().unwrap(), "--out", back.to_str().unwrap()]);
        let again = Checkpoint::load(&back).unwrap();
        assert!(again.params == ck.params, "{what}: weights changed on the way through PyTorch");
        assert_eq!((&again.config, &again.norm), (&ck.config, &ck.norm), "{what}");
    }

    // `salt eval` on the written-back checkpoint makes the same plans, so the same trials.
    let cfg = bound("tiny", 4, 2, false);
    let ck_path = dir.path().join("pm.safetensors");
    checkpoint(&cfg, &ck_path);
    let back = dir.path().join("pm-back.safetensors");
    salt_torch(&["roundtrip", "--checkpoint", ck_path.to_str().unwrap(), "--out", back.to_str().unwrap()]);
    let trials = |ck: &Path, out: &str| -> String {
        let out = dir.path().join(out);
        let o = Command::new(env!("CARGO_BIN_EXE_salt"))
            .args([
                "eval",
                "--checkpoint",
                ck.to_str().unwrap(),
                "--env",
                "pointmaze-umaze",
                "--trials",
                "2",
                "--method",
                "salt",
                "--iterations",
                "5",
            ])
            .args(["--population", "32", "--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(out.join("trials.jsonl")).unwrap()
    };
    let (a, b) = (trials(&ck_path, "eval-ours"), trials(&back, "eval-back"));
    assert_eq!(a.lines().count(), 2);
    assert_eq!(a, b, "plans differ after the round trip through PyTorch");
}
