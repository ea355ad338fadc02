//! The OPOSM reference end to end through the `salt` binary: training that resumes from its own
//! folder, planning with `salt eval --method oposm` under a chosen episode length, and the
//! inputs it refuses by name.

use std::process::Command;

fn salt(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_salt")).args(args).output().expect("run salt");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn lines(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn oposm_trains_resumes_and_plans() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("pm.hdf5");
    let d = data.to_str().unwrap();
    let (ok, _, err) = salt(&["dataset", "generate", "--env", "pointmaze-umaze", "--episodes", "6", "--workers", "2", "--out", d]);
    assert!(ok, "{err}");
    let run = dir.path().join("oposm");
    let r = run.to_str().unwrap();
    let (ok, _, err) = salt(&["train", "--config", "oposm-tiny", "--dataset", d, "--out", r, "--steps", "40"]);
    assert!(ok, "{err}");
    let rows = lines(&run.join("metrics.jsonl"));
    assert_eq!(rows.iter().map(|v| v["step"].as_u64().unwrap()).collect::<Vec<_>>(), vec![20, 40], "a validation every 20 steps");
    assert!(rows.iter().all(|v| v["val"]["s_t_loss"].as_f64().unwrap().is_finite()));
    assert!(run.join("best.safetensors").exists() && run.join("checkpoint.safetensors").exists());
    assert!(std::fs::metadata(run.join("learning_curve.png")).unwrap().len() > 1000, "its held-out curves");
    // A carried run has no best.safetensors: the resumed run writes one at its first validation.
    std::fs::remove_file(run.join("best.safetensors")).unwrap();
    // The same command with more steps goes on from the checkpoint.
    let (ok, _, err) = salt(&["train", "--config", "oposm-tiny", "--dataset", d, "--out", r, "--steps", "60"]);
    assert!(ok, "{err}");
    let steps: Vec<u64> = lines(&run.join("metrics.jsonl")).iter().map(|v| v["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, vec![20, 40, 60], "resumed at 40, not started again");

    let eval = dir.path().join("eval");
    let best = run.join("best.safetensors");
    let (ok, out, err) = salt(&[
        "eval",
        "--checkpoint",
        best.to_str().unwrap(),
        "--env",
        "pointmaze-umaze",
        "--method",
        "oposm",
        "--trials",
        "3",
        "--iterations",
        "3",
        "--max-steps",
        "60",
        "--plot-rollouts",
        "0",
        "--out",
        eval.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("oposm") || err.contains("oposm"), "{out}{err}");
    let trials = lines(&eval.join("trials.jsonl"));
    assert_eq!(trials.len(), 3);
    let longest = trials.iter().map(|t| t["steps"].as_u64().unwrap()).max().unwrap();
    for t in &trials {
        assert_eq!(t["method"], "oposm");
        assert!(t["steps"].as_u64().unwrap() <= 60, "the episode length is --max-steps: {t}");
        // A decision every 10 steps, counted over the batch the trials ran in together.
        assert_eq!(t["decisions"].as_u64().unwrap(), longest.div_ceil(10), "{t}");
    }
    let settings: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(eval.join("eval.json")).unwrap()).unwrap();
    assert_eq!(settings["max_episode_steps"], 60);
    assert_eq!(settings["oposm"]["replan_every"], 10);
    assert_eq!(settings["oposm"]["action"], "sample");
    assert_eq!(settings["cem"]["sample_std"], true);
    assert_eq!(settings["cem"]["min_std"], 0.0);
    // `salt results` prints the row with its protocol and planner.
    let (ok, table, err) = salt(&["results", eval.to_str().unwrap()]);
    assert!(ok, "{err}");
    let row = table.lines().find(|l| l.contains("| oposm |")).unwrap_or_else(|| panic!("{table}"));
    assert!(row.contains("| 3 |") && row.contains("60 steps") && row.contains("replan every 10"), "{row}");
}

#[test]
fn oposm_refuses_what_cannot_work_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let bogus = dir.path().join("salt.safetensors");
    std::fs::write(&bogus, b"not a checkpoint").unwrap();
    let b = bogus.to_str().unwrap();
    let (ok, _, err) = salt(&[
        "eval",
        "--checkpoint",
        b,
        "--env",
        "pointmaze-umaze",
        "--method",
        "oposm",
        "--trials",
        "1",
        "--out",
        dir.path().join("e").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("salt.safetensors"), "{err}");
    let (ok, _, err) =
        salt(&["eval", "--env", "pointmaze-umaze", "--method", "oposm", "--trials", "1", "--out", dir.path().join("f").to_str().unwrap()]);
    assert!(!ok && err.contains("--checkpoint"), "{err}");
    let (ok, _, err) = salt(&[
        "eval",
        "--checkpoint",
        b,
        "--env",
        "pointmaze-umaze",
        "--method",
        "oposm,salt",
        "--trials",
        "1",
        "--out",
        dir.path().join("g").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("alone"), "{err}");
    let (ok, _, err) =
        salt(&["train", "--config", "oposm-tiny", "--dataset", "/nonexistent/d.hdf5", "--out", dir.path().join("t").to_str().unwrap()]);
    assert!(!ok && err.contains("/nonexistent/d.hdf5"), "{err}");
    let (ok, _, err) = salt(&["train", "--config", "oposm-tiny", "--dataset", b, "--epochs", "3", "--out", dir.path().join("t").to_str().unwrap()]);
    assert!(!ok && err.contains("--epochs"), "{err}");
    let (ok, _, err) = salt(&["train", "--config", "small", "--dataset", b, "--steps", "3", "--out", dir.path().join("t").to_str().unwrap()]);
    assert!(!ok && err.contains("--steps"), "{err}");
    let (ok, _, err) = salt(&[
        "eval",
        "--checkpoint",
        b,
        "--env",
        "pointmaze-umaze",
        "--method",
        "oposm",
        "--max-steps",
        "0",
        "--out",
        dir.path().join("h").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("--max-steps"), "{err}");
}
