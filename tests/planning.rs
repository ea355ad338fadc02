//! That planning works: on a small open hall of the point maze, a `small` SALT model trained for
//! 1,200 EM steps plans its way to the goal with the paper's CEM, where the same model's
//! low-level policy with skills drawn from the prior wanders, on the same seeds.
//!
//! The model is the one training seed 0 gives (the run is deterministic: fixed seeds, two
//! threads, the same sums on every instruction set). It is not every seed's: with training seeds
//! 1 and 2 the same CEM ends farther from the goal than the prior's skills
//! (docs/antmaze-diagnosis.md, "An open hall"), which is the planner's open problem, measured.
//! This test holds the seed where planning works, so that a change that breaks planning fails.

use std::path::Path;
use std::process::Command;

fn salt(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_salt")).args(args).output().expect("run salt");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "salt {}: {err}", args.join(" "));
    err
}

/// A 2 x 8 room, the goal at the far end of it: no wall between start and goal.
const HALL: &str = r#"preset = "pointmaze-umaze"
name = "pointmaze-hall"
maze = ["1111111111", "1000000001", "1000000001", "1111111111"]
start_cell = [1, 1]
goal_cell = [2, 8]
max_episode_steps = 300
"#;

fn summary(dir: &Path, method: &str) -> (f64, f64, f64) {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let m = v.as_array().unwrap().iter().find(|m| m["method"] == method).unwrap();
    (m["mean_final_distance"].as_f64().unwrap(), m["final_distance_se"].as_f64().unwrap(), m["success_rate"].as_f64().unwrap())
}

#[test]
fn planning_beats_prior_skills() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    std::fs::write(p("hall.toml"), HALL).unwrap();
    salt(&["dataset", "generate", "--env", &p("hall.toml"), "--kind", "diverse", "--episodes", "60", "--workers", "2", "--out", &p("hall.hdf5")]);
    salt(&[
        "train",
        "--config",
        "small",
        "--dataset",
        &p("hall.hdf5"),
        "--out",
        &p("train"),
        "--epochs",
        "4",
        "--steps-per-epoch",
        "300",
        "--threads",
        "2",
    ]);
    let ck = p("train/checkpoint.safetensors");
    salt(&[
        "eval",
        "--checkpoint",
        &ck,
        "--env",
        &p("hall.toml"),
        "--method",
        "salt,lowlevel",
        "--trials",
        "16",
        "--iterations",
        "20",
        "--batch-envs",
        "16",
        "--threads",
        "2",
        "--plot-rollouts",
        "0",
        "--out",
        &p("eval"),
    ]);
    let (cem, cem_se, cem_rate) = summary(&dir.path().join("eval"), "salt");
    let (prior, prior_se, prior_rate) = summary(&dir.path().join("eval"), "lowlevel");
    eprintln!("CEM {cem:.2} +- {cem_se:.2} m ({:.0}%), prior skills {prior:.2} +- {prior_se:.2} m ({:.0}%)", 100.0 * cem_rate, 100.0 * prior_rate);
    assert!(prior - cem > 2.0 * (cem_se + prior_se), "CEM ends {cem:.2} +- {cem_se:.2} m from the goal, prior skills {prior:.2} +- {prior_se:.2} m");
    assert!(cem_rate > prior_rate, "CEM reaches {cem_rate}, prior skills {prior_rate}");
}
