//! The `salt` binary end to end: generate -> info -> plot, benchmark JSON, and failures that name
//! the file and exit non-zero.

use std::process::Command;

fn salt(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_salt")).args(args).output().expect("run salt");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

#[test]
fn generate_info_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("pm.hdf5");
    let d = data.to_str().unwrap();
    let (ok, _, err) = salt(&["dataset", "generate", "--env", "pointmaze-medium", "--episodes", "4", "--workers", "2", "--out", d]);
    assert!(ok, "{err}");
    assert!(err.contains("2400 transitions"), "{err}");
    // With stderr not a terminal the bar is hidden, and a line says how far the work is.
    assert!(err.contains("dataset: ") && err.contains(" of 2400 transitions after "), "{err}");
    let (ok, out, err) = salt(&["dataset", "info", d, "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["transitions"], 2400);
    assert_eq!(v["episodes"], 4);
    assert_eq!(v["obs_dim"], 4);
    for ext in ["png", "svg"] {
        let img = dir.path().join(format!("maze.{ext}"));
        let (ok, _, err) = salt(&["plot", "maze", "--env", "pointmaze-medium", "--dataset", d, "--out", img.to_str().unwrap()]);
        assert!(ok, "{err}");
        assert!(std::fs::metadata(&img).unwrap().len() > 1000);
    }
}

#[test]
fn bench_sim_json_has_the_documented_fields() {
    let (ok, out, err) =
        salt(&["bench", "sim", "--env", "pointmaze-medium", "--steps", "500", "--repeats", "1", "--python", "/nonexistent/python", "--json"]);
    assert!(ok, "{err}");
    for line in out.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        for k in ["env", "env_steps_per_s", "raw_mj_steps_per_s", "overhead_fraction", "threads"] {
            assert!(!v[k].is_null(), "missing {k} in {line}");
        }
        assert!(v["env_steps_per_s"].as_f64().unwrap() > 0.0);
    }
}

/// The planner, learner and sim benchmarks pair each of their rounds with one round of a process kept
/// alive for the run: here a stand-in for the PyTorch script that reports fixed times.
#[test]
fn benchmarks_pair_their_rounds_with_the_other_side() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let fake = dir.path().join("fake-python");
    std::fs::write(&fake, "#!/bin/sh\necho '{\"ready\": true}'\nwhile read line; do echo '{\"ms_per_iteration\": 1000.0, \"ms_per_step\": 100000.0, \"ms_per_full_pass\": 50000.0, \"env_steps_per_s\": 1000.0}'; done\n").unwrap();
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let fake = fake.to_str().unwrap();
    let (ok, out, err) =
        salt(&["bench", "planner", "--preset", "tiny", "--iterations", "3", "--repeats", "3", "--threads", "1", "--python", fake, "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    for k in ["ms_per_iteration", "ms_per_decision", "gflops", "threads"] {
        assert!(v[k].as_f64().unwrap() > 0.0, "{k} in {out}");
    }
    let rounds = v["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), 3);
    assert!(rounds.iter().all(|r| r[1].as_f64() == Some(1000.0)), "{out}");
    assert_eq!(v["torch_ms_per_iteration"].as_f64(), Some(1000.0));
    let ratio = v["ratio"].as_f64().unwrap();
    assert!((ratio - v["ms_per_iteration"].as_f64().unwrap() / 1000.0).abs() < 1e-9, "{out}");

    let (ok, out, err) = salt(&["bench", "learner", "--preset", "tiny", "--repeats", "2", "--threads", "1", "--python", fake, "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["rounds"].as_array().unwrap().len(), 2);
    assert_eq!(v["torch_ms_per_step"].as_f64(), Some(100000.0));
    // Two rounds: the ratio is the mean of the two per-round ratios.
    let per: Vec<f64> = v["rounds"].as_array().unwrap().iter().map(|r| r["ms_per_step"].as_f64().unwrap() / 100000.0).collect();
    assert!((v["ratio_step"].as_f64().unwrap() - (per[0] + per[1]) / 2.0).abs() < 1e-9, "{out}");

    // The sim benchmark pairs its one-thread rounds only (Gymnasium steps one environment).
    let (ok, out, err) = salt(&["bench", "sim", "--env", "pointmaze-medium", "--steps", "300", "--repeats", "2", "--python", fake, "--json"]);
    assert!(ok, "{err}");
    for line in out.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        if v["threads"].as_u64() == Some(1) {
            assert_eq!(v["gymnasium_env_steps_per_s"].as_f64(), Some(1000.0), "{line}");
            let want = 1000.0 / v["env_steps_per_s"].as_f64().unwrap();
            assert!(
                (v["gymnasium_ratio"].as_f64().unwrap() / want - 1.0).abs() < 0.5,
                "the median of per-round ratios, near the ratio of medians: {line}"
            );
        } else {
            assert!(v["gymnasium_ratio"].is_null(), "{line}");
        }
    }

    // Without the other side: its fields are null.
    let (ok, out, err) =
        salt(&["bench", "planner", "--preset", "tiny", "--iterations", "2", "--repeats", "1", "--python", "/nonexistent/python", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert!(v["torch_ms_per_iteration"].is_null() && v["ratio"].is_null(), "{out}");
}

#[test]
fn failures_name_the_file_and_exit_nonzero() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.hdf5");
    let (ok, _, err) = salt(&["dataset", "info", missing.to_str().unwrap()]);
    assert!(!ok && err.contains("missing.hdf5") && err.contains("does not exist"), "{err}");

    let cfg = dir.path().join("env.toml");
    std::fs::write(&cfg, "preset = \"antmaze-medium\"\nmodel_file = \"/nonexistent/ant.xml\"\n").unwrap();
    let out = dir.path().join("x.hdf5");
    let (ok, _, err) = salt(&["dataset", "generate", "--env", cfg.to_str().unwrap(), "--episodes", "1", "--out", out.to_str().unwrap()]);
    assert!(!ok && err.contains("/nonexistent/ant.xml"), "{err}");
    assert!(!out.exists(), "nothing is written on failure");

    // A pointmaze dataset plotted over the ant maze: wrong dimensions.
    let pm = dir.path().join("pm.hdf5");
    let (ok, _, err) = salt(&["dataset", "generate", "--env", "pointmaze-umaze", "--episodes", "1", "--out", pm.to_str().unwrap()]);
    assert!(ok, "{err}");
    let (ok, _, err) =
        salt(&["plot", "maze", "--env", "antmaze-umaze", "--dataset", pm.to_str().unwrap(), "--out", dir.path().join("p.png").to_str().unwrap()]);
    assert!(!ok && err.contains("pm.hdf5") && err.contains("4 dims") && err.contains("29"), "{err}");

    let (ok, _, err) = salt(&["dataset", "generate", "--env", "antmaze-giant", "--out", out.to_str().unwrap()]);
    assert!(!ok && err.contains("unknown environment 'antmaze-giant'"), "{err}");

    // An evaluation that cannot start prints its error alone: no table header before it.
    let ck = dir.path().join("nope.safetensors");
    let (ok, stdout, err) = salt(&["eval", "--checkpoint", ck.to_str().unwrap(), "--env", "pointmaze-medium", "--trials", "1"]);
    assert!(!ok && err.contains("nope.safetensors") && err.contains("does not exist"), "{err}");
    assert!(stdout.trim().is_empty(), "nothing on stdout: {stdout}");

    // A stopped run's progress: a folder that is not there, a damaged checkpoint, and one no
    // online run wrote are refused by name; a folder without a checkpoint has collected nothing.
    let run_dir = dir.path().join("run");
    let (ok, _, err) = salt(&["stats", "--run-dir", run_dir.to_str().unwrap()]);
    assert!(!ok && err.contains("no such run folder"), "{err}");
    std::fs::create_dir_all(&run_dir).unwrap();
    let (ok, out, err) = salt(&["stats", "--run-dir", run_dir.to_str().unwrap(), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out} {err}"));
    assert!(ok && v["episodes"] == 0 && v["checkpoint"].is_null(), "{out}");
    std::fs::write(run_dir.join("online.safetensors"), "garbage").unwrap();
    let (ok, _, err) = salt(&["stats", "--run-dir", run_dir.to_str().unwrap()]);
    assert!(!ok && err.contains("online.safetensors") && err.contains("not a safetensors file"), "{err}");
    let (ok, _, err) = salt(&["stats"]);
    assert!(!ok && err.contains("--run-dir"), "{err}");
}

#[test]
fn shipped_config_files_parse() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if name.starts_with("train-") {
            let c = salt_shared::salt::SaltConfig::from_toml_file(&path).unwrap();
            assert_eq!(c, salt_shared::salt::SaltConfig::preset("paper").unwrap(), "{name} spells out the paper preset");
        } else if name.starts_with("env-") {
            let c = salt_sim::EnvConfig::from_toml_file(&path).unwrap();
            assert_eq!(c.success_radius, 1.0);
        } else if name.starts_with("online-") {
            let sections = ["worker", "planner", "learner"];
            let run = salt_shared::run::run_section(&path, &sections).unwrap();
            salt_sim::EnvConfig::resolve(&run.env).unwrap();
            let _: salt_sim::worker::WorkerSection = salt_shared::run::section(&path, "worker").unwrap();
            let p: salt_planner::server::PlannerSection = salt_shared::run::section(&path, "planner").unwrap();
            p.validate(&name).unwrap();
            let l: salt_learner::online::LearnerSection = salt_shared::run::section(&path, "learner").unwrap();
            // A run file that trains in bf16 is refused, by name, where the CPU has no bf16 engine.
            match (l.matmul, salt_shared::nn::amx::check_available()) {
                (salt_shared::nn::amx::MatmulPrecision::Bf16, Err(_)) => {
                    let e = format!("{:#}", l.validate(&name).unwrap_err());
                    assert!(e.contains(&name) && e.contains("matmul"), "{e}");
                }
                _ => l.validate(&name).unwrap(),
            }
            if name.contains("antmaze") {
                assert_eq!(
                    (l.replay_capacity, l.em_steps_per_episode, l.online_fraction, l.freeze_score),
                    (5000, 10, 0.2, true),
                    "{name} uses the paper's online settings"
                );
            }
            // Every run file collects with the paper's CEM except the one that names its planner.
            if name.contains("best-of-n") {
                assert_eq!(
                    (p.cem.iterations, p.cem.population, p.cem.execute),
                    (1, 300, salt_planner::Execute::Best),
                    "{name} collects with random shooting"
                );
            } else if name.contains("antmaze") {
                assert_eq!((p.cem.iterations, p.cem.execute), (100, salt_planner::Execute::Mean), "{name} collects with the paper's CEM");
            }
            if name == "online-antmaze-medium.toml" {
                assert_eq!((l.lr_e, l.lr_m, l.freeze_policy), (1e-6, 1e-6, false), "{name} is the paper's run");
            }
            if name.contains("frozen-policy") {
                assert!(l.freeze_policy, "{name} freezes the policy");
            }
            if name.contains("-policy.toml") && !name.contains("frozen") {
                assert!(!l.freeze_policy, "{name} trains the policy online");
            }
            if name.contains("maze-score") {
                assert!(!l.freeze_policy && l.snapshot_every > 0, "{name} trains the policy online and keeps snapshots");
            }
        }
        n += 1;
    }
    assert!(n >= 2);
}

#[test]
fn inspect_reports_what_a_checkpoint_knows_and_rejects_a_foreign_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let (ok, _, err) = salt(&["dataset", "generate", "--env", "pointmaze-medium", "--episodes", "6", "--workers", "2", "--out", &p("pm.hdf5")]);
    assert!(ok, "{err}");
    let (ok, _, err) = salt(&[
        "train",
        "--config",
        "tiny",
        "--dataset",
        &p("pm.hdf5"),
        "--out",
        &p("train"),
        "--epochs",
        "1",
        "--steps-per-epoch",
        "10",
        "--val-batches",
        "1",
        "--checkpoint-minutes",
        "0.000001",
    ]);
    assert!(ok, "{err}");
    // A run in the background has no progress bar in its log: each checkpoint within an epoch
    // writes a line instead.
    assert!(err.contains("epoch 1: step 1 of 10, ") && err.contains(" s per step, checkpoint written"), "{err}");
    // The learning curve drawn again from the run's folder, as for a training still running.
    let (ok, _, err) = salt(&["plot", "training", "--run-dir", &p("train"), "--out", &p("curve.png")]);
    assert!(ok, "{err}");
    assert!(std::fs::metadata(p("curve.png")).unwrap().len() > 1000);
    let (ok, _, err) = salt(&["plot", "training", "--run-dir", &p("pm.hdf5")]);
    assert!(!ok && err.contains("metrics.jsonl"), "{err}");
    // Beside another training: here the same epochs under another folder.
    std::fs::create_dir_all(p("other")).unwrap();
    std::fs::copy(p("train/metrics.jsonl"), p("other/metrics.jsonl")).unwrap();
    let (ok, _, err) = salt(&["plot", "training", "--run-dir", &p("train"), "--compare", &p("other"), "--out", &p("compared.png")]);
    assert!(ok, "{err}");
    assert!(std::fs::metadata(p("compared.png")).unwrap().len() > 1000);
    let (ok, _, err) = salt(&["plot", "training", "--run-dir", &p("train"), "--compare", &p("missing")]);
    assert!(!ok && err.contains("missing/metrics.jsonl"), "{err}");
    let ck = p("train/checkpoint.safetensors");
    let (ok, out, err) = salt(&["inspect", "--checkpoint", &ck, "--dataset", &p("pm.hdf5"), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["position_r2"].as_array().unwrap().len(), 5, "K + 1 boundaries: {out}");
    assert!(v["windows"].as_u64().unwrap() >= 8);
    for k in [
        "score_r2_posterior",
        "score_r2_imagined",
        "score_mae_imagined_m",
        "skill_position_r2",
        "decoded_position_r2",
        "skill_signal_to_noise",
        "skill_prior_eps_rms",
        "skill_prior_draw_eps_rms",
        "skill_prior_eps_dims_90",
        "score_gain_prior_draw_m",
        "score_gain_prior_mean_m",
    ] {
        assert!(v[k].as_f64().is_some(), "missing {k} in {out}");
    }
    // The skill replay runs in the environment the dataset records. The recorded actions,
    // replayed from the recorded state, must retrace the data: this pins the state restore and
    // the window indexing of the replay.
    let r = &v["skill_replay"];
    let floats = |k: &str| r[k].as_array().unwrap_or_else(|| panic!("missing {k} in {out}")).iter().map(|x| x.as_f64().unwrap()).collect::<Vec<_>>();
    assert_eq!(floats("policy_error_m").len(), 4, "one entry per segment: {out}");
    for k in ["policy_displacement_m", "prior_draw_displacement_m"] {
        assert!(floats(k).len() == 4 && floats(k).iter().all(|&d| d.is_finite() && d >= 0.0), "{k}: {out}");
    }
    for k in ["score_error_posterior_m", "score_error_prior_draw_m"] {
        assert!(r[k].as_f64().is_some_and(|e| e.is_finite() && e >= 0.0), "{k}: {out}");
    }
    assert!(floats("data_displacement_m").iter().all(|&d| d > 0.0), "{out}");
    assert!(floats("replay_error_m").iter().all(|&e| e < 1e-3), "recorded actions drift: {out}");
    // The data's own behaviour policy, run without its action noise, is the floor for any
    // imitator: it is known here (the scripted point-mass controller) and ends off the noisy data.
    assert_eq!(r["behaviour"], "scripted point-mass PD", "{out}");
    let floor = floats("behaviour_error_m");
    assert!(floor.len() == 4 && floor.iter().all(|&e| e.is_finite() && e > 0.0), "{out}");
    let (ok, out, err) = salt(&["inspect", "--checkpoint", &ck, "--dataset", &p("pm.hdf5"), "--env", "none"]);
    assert!(ok && out.contains("skill replay: skipped"), "{out}{err}");

    // Evaluation writes the per-method summary and, with --log-decisions, every decision.
    let eval_dir = p("eval");
    let eval_args = [
        "probe",
        "eval",
        "--checkpoint",
        &ck,
        "--env",
        "pointmaze-medium",
        "--iterations",
        "2",
        "--batch-envs",
        "2",
        "--plot-rollouts",
        "0",
        "--log-decisions",
        "--out",
        &eval_dir,
    ];
    let with = |extra: &[&'static str]| -> Vec<String> { eval_args.iter().chain(extra).map(|s| s.to_string()).collect() };
    let salt_owned = |v: Vec<String>| salt(&v.iter().map(String::as_str).collect::<Vec<_>>());
    let (ok, out, err) = salt_owned(with(&["--trials", "2"]));
    assert!(ok && out.contains("score model over"), "{out}{err}");
    // Its stderr is no terminal: the bar's progress goes out as a line, a batch of trials (they
    // finish together) counted at once, so that the time to go is not the first trial's.
    assert!(err.contains("salt: 2 of 2 trials run, ") && err.contains(" so far, about"), "{err}");
    // The time so far exactly (hh:mm:ss), the time to go roughly.
    assert!(err.lines().any(|l| l.contains("trials run, ") && l.contains("; 00:")), "{err}");
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p("eval/summary.json")).unwrap()).unwrap();
    let methods: Vec<&str> = summary.as_array().unwrap().iter().map(|m| m["method"].as_str().unwrap()).collect();
    assert_eq!(methods, ["salt", "lowlevel"], "{summary}");
    assert!(
        summary
            .as_array()
            .unwrap()
            .iter()
            .all(|m| m["trials"] == 2 && m["final_distance_se"].as_f64().is_some() && m["plan_check"]["decisions"].as_u64().unwrap() > 0),
        "{summary}"
    );
    let trials = std::fs::read_to_string(p("eval/trials.jsonl")).unwrap();
    assert_eq!(trials.lines().count(), 4);
    for line in trials.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert!(!v["decision_log"].as_array().unwrap().is_empty(), "{line}");
    }
    // The finished trials are never overwritten; --resume goes on from them with the same seeds,
    // and refuses other settings.
    let (ok, _, err) = salt_owned(with(&["--trials", "2"]));
    assert!(!ok && err.contains("--resume") && err.contains("trials.jsonl"), "{err}");
    let (ok, _, err) = salt_owned(with(&["--trials", "4", "--resume", "--seed", "5"]));
    assert!(!ok && err.contains("eval.json") && err.contains("seed: 0 then, 5 now"), "{err}");
    let (ok, out, err) = salt_owned(with(&["--trials", "4", "--resume"]));
    assert!(ok && err.contains("4 trials already recorded"), "{out}{err}");
    let resumed = std::fs::read_to_string(p("eval/trials.jsonl")).unwrap();
    assert!(resumed.starts_with(&trials), "the earlier trials are kept as they were");
    let seeds: Vec<(String, u64)> = resumed
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .map(|v| (v["method"].as_str().unwrap().to_string(), v["seed"].as_u64().unwrap()))
        .collect();
    for m in ["salt", "lowlevel"] {
        let mut s: Vec<u64> = seeds.iter().filter(|(k, _)| k == m).map(|x| x.1).collect();
        s.sort();
        assert_eq!(s, [0, 1, 2, 3], "{m}");
    }
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p("eval/summary.json")).unwrap()).unwrap();
    assert!(summary.as_array().unwrap().iter().all(|m| m["trials"] == 4 && m["trials_by_matmul"] == serde_json::json!({"f32": 4})), "{summary}");
    // It goes on in bf16 where this CPU has an engine, each trial recording its products;
    // elsewhere bf16 is refused by name and the log is left as it was.
    let bf16_engine = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default().split_whitespace().any(|w| w == "amx_bf16" || w == "avx512_bf16");
    let (ok, out, err) = salt_owned(with(&["--trials", "6", "--resume", "--matmul", "bf16"]));
    if bf16_engine {
        assert!(
            ok && err.contains("started with f32 products, goes on in bf16") && out.contains("the model's products: 4 f32, 2 bf16"),
            "{out}{err}"
        );
        let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p("eval/summary.json")).unwrap()).unwrap();
        assert!(summary.as_array().unwrap().iter().all(|m| m["trials_by_matmul"] == serde_json::json!({"f32": 4, "bf16": 2})), "{summary}");
        let (ok, out, err) = salt(&["results", &eval_dir]);
        assert!(ok && out.contains("4 f32, 2 bf16"), "{out}{err}");
    } else {
        assert!(!ok && err.contains("--matmul bf16") && err.contains("AVX512-BF16"), "{out}{err}");
        assert_eq!(std::fs::read_to_string(p("eval/trials.jsonl")).unwrap(), resumed);
    }
    // Planner settings out of range are refused before anything runs.
    for (flag, value) in [
        ("--horizon", "0"),
        ("--elite-fraction", "2"),
        ("--elite-fraction", "NaN"),
        ("--population", "100000000"),
        ("--threads", "100000"),
        ("--trials", "0"),
    ] {
        let (ok, _, err) = salt(&["eval", "--checkpoint", &ck, "--env", "pointmaze-medium", flag, value, "--out", &p("eval-bad")]);
        let field = flag.trim_start_matches("--").replace('-', "_");
        assert!(!ok && !err.contains("panicked") && (err.contains(&field) || err.contains(flag) || err.contains("threads")), "{flag} {value}: {err}");
    }

    // Splice: the policy of a checkpoint trained 10 steps further, the rest of the first one.
    // One more epoch of 10 steps from a checkpoint.
    let resume = |from: &str, out: &str| {
        salt(&[
            "train",
            "--config",
            "tiny",
            "--dataset",
            &p("pm.hdf5"),
            "--resume",
            from,
            "--out",
            &p(out),
            "--epochs",
            "2",
            "--steps-per-epoch",
            "10",
            "--val-batches",
            "1",
        ])
    };
    let (ok, _, err) = resume(&ck, "train2");
    assert!(ok, "{err}");
    let (ok, _, err) = salt(&[
        "probe",
        "splice",
        "--base",
        &ck,
        "--donor",
        &p("train2/checkpoint.safetensors"),
        "--nets",
        "policy",
        "--out",
        &p("spliced.safetensors"),
    ]);
    assert!(ok, "{err}");
    let load = |f: &str| salt_shared::salt::Checkpoint::load(std::path::Path::new(f)).unwrap();
    let (base, donor, spliced) = (load(&ck), load(&p("train2/checkpoint.safetensors")), load(&p("spliced.safetensors")));
    let policy = salt_shared::salt::SaltModel::new(&base.config.model).policy.block;
    assert_ne!(base.params[policy.clone()], donor.params[policy.clone()], "training moved the policy");
    assert_eq!(spliced.params[policy.clone()], donor.params[policy.clone()]);
    assert_eq!(spliced.params[..policy.start], base.params[..policy.start]);
    let (ok, _, err) = salt(&["probe", "splice", "--base", &ck, "--donor", &ck, "--nets", "planner", "--out", &p("x.safetensors")]);
    assert!(!ok && err.contains("no network 'planner'"), "{err}");
    let (ok, _, err) = salt(&["dataset", "generate", "--env", "antmaze-umaze", "--episodes", "1", "--out", &p("am.hdf5")]);
    assert!(ok, "{err}");
    let (ok, _, err) = salt(&["inspect", "--checkpoint", &ck, "--dataset", &p("am.hdf5")]);
    assert!(!ok && err.contains("am.hdf5") && err.contains("29/8"), "{err}");

    // An exported checkpoint holds the same weights without the Adam moments, and training
    // resumes from it at its epoch.
    let (ok, out, err) = salt(&["export", "--checkpoint", &ck, "--out", &p("exported.safetensors")]);
    assert!(ok && out.contains("sha256"), "{out}{err}");
    let exported = load(&p("exported.safetensors"));
    assert!(exported.adam.is_none() && base.adam.is_some());
    assert_eq!((&exported.params, &exported.norm, exported.state.epoch), (&base.params, &base.norm, base.state.epoch));
    let size = |f: &str| std::fs::metadata(f).unwrap().len();
    assert!(size(&p("exported.safetensors")) * 2 < size(&ck), "the moments are two thirds of a checkpoint");
    let (ok, _, err) = salt(&["export", "--checkpoint", &ck, "--out", &ck]);
    assert!(!ok && err.contains("is --checkpoint itself"), "{err}");
    let (ok, _, err) = salt(&["export", "--checkpoint", &p("pm.hdf5"), "--out", &p("y.safetensors")]);
    assert!(!ok && err.contains("pm.hdf5"), "{err}");
    let (ok, _, err) = resume(&p("exported.safetensors"), "resumed");
    assert!(ok, "{err}");
    let resumed = load(&p("resumed/checkpoint.safetensors"));
    assert_eq!(resumed.state.epoch, 2);
    assert!(resumed.adam.is_some(), "a resumed run saves its new moments");
    assert_ne!(resumed.params, exported.params);

    // A skill proposal added by fit-proposal, executed by --method proposal; a checkpoint
    // without one is refused, by name, before any trial runs.
    let fit_proposal = |out: &str, input: &str| {
        salt(&[
            "probe",
            "fit-proposal",
            "--checkpoint",
            &ck,
            "--dataset",
            &p("pm.hdf5"),
            "--out",
            out,
            "--steps",
            "20",
            "--hidden",
            "16",
            "--measurements",
            "2",
            "--input",
            input,
        ])
    };
    let (ok, out, err) = fit_proposal(&p("proposal.safetensors"), "state");
    assert!(ok && out.contains("whitened error RMS"), "{out}{err}");
    assert_eq!(load(&p("proposal.safetensors")).config.model.skill_proposal_hidden, Some(16));
    let eval_method = |checkpoint: &str, out: &str, method: &str| {
        salt(&[
            "probe",
            "eval",
            "--checkpoint",
            checkpoint,
            "--env",
            "pointmaze-medium",
            "--trials",
            "2",
            "--batch-envs",
            "2",
            "--plot-rollouts",
            "0",
            "--method",
            method,
            "--out",
            out,
        ])
    };
    let proposal_eval = |checkpoint: &str, out: &str| eval_method(checkpoint, out, "proposal");
    let (ok, out, err) = proposal_eval(&p("proposal.safetensors"), &p("eval-proposal"));
    assert!(ok && out.contains("proposal") && out.contains("score model over"), "{out}{err}");
    let (ok, _, err) = proposal_eval(&ck, &p("eval-no-proposal"));
    assert!(!ok && err.contains(&ck) && err.contains("fit-proposal"), "{err}");
    assert!(!std::path::Path::new(&p("eval-no-proposal")).join("trials.jsonl").exists(), "refused before the trial log");
    // The model's pick among the proposal's sequences towards the goal and other cells, likewise.
    let (ok, out, err) = eval_method(&p("proposal.safetensors"), &p("eval-subgoals"), "subgoals");
    assert!(ok && out.contains("subgoals") && out.contains("score model over"), "{out}{err}");
    let (ok, _, err) = eval_method(&ck, &p("eval-subgoals-none"), "subgoals");
    assert!(!ok && err.contains(&ck) && err.contains("fit-proposal"), "{err}");
    // CEM started from the proposal, likewise.
    let cem_from_proposal = |checkpoint: &str, out: &str| {
        let common = ["--env", "pointmaze-medium", "--trials", "1", "--plot-rollouts", "0", "--method", "salt", "--iterations", "2"];
        let args: Vec<&str> = ["probe", "eval", "--checkpoint", checkpoint]
            .into_iter()
            .chain(common)
            .chain(["--start", "proposal", "--start-std", "0.2", "--out", out])
            .collect();
        salt(&args)
    };
    let (ok, out, err) = cem_from_proposal(&p("proposal.safetensors"), &p("eval-cem-proposal"));
    assert!(ok && out.contains("score model over"), "{out}{err}");
    let (ok, _, err) = cem_from_proposal(&ck, &p("eval-cem-no-proposal"));
    assert!(!ok && err.contains(&ck) && err.contains("fit-proposal"), "{err}");
    // The same compared with the oracle within a skill basis, which then measures the search
    // instead of shaping it: the start from the proposal stays allowed.
    #[rustfmt::skip]
    let compared = [
        "probe", "eval", "--checkpoint", &p("proposal.safetensors"), "--env", "pointmaze-medium", "--trials", "1", "--plot-rollouts", "0",
        "--method", "salt", "--iterations", "2", "--start", "proposal", "--start-std", "0.2", "--compare-oracle",
        "--skill-basis", &p("pm.hdf5"), "--basis-dims", "2", "--basis-windows", "50", "--out", &p("eval-cem-compared"),
    ];
    let (ok, out, err) = salt(&compared);
    assert!(ok && out.contains("from the oracle's") && out.contains("successive errors") && err.contains("measured along them"), "{out}{err}");
    // A proposal that reads the observation is executed alone, and refused as a CEM start.
    let (ok, out, err) = fit_proposal(&p("proposal-obs.safetensors"), "observation");
    assert!(ok, "{out}{err}");
    let (ok, out, err) = proposal_eval(&p("proposal-obs.safetensors"), &p("eval-proposal-obs"));
    assert!(ok && out.contains("proposal"), "{out}{err}");
    let (ok, _, err) = cem_from_proposal(&p("proposal-obs.safetensors"), &p("eval-cem-proposal-obs"));
    assert!(!ok && err.contains("reads the observation"), "{err}");
    let (ok, _, err) = eval_method(&p("proposal-obs.safetensors"), &p("eval-subgoals-obs"), "subgoals");
    assert!(!ok && err.contains("reads the observation"), "{err}");
    // DAgger rounds from the fitted proposal keep their labelled states and the proposal after
    // every round; a second run with more rounds in all goes on from them with the next round.
    let dagger = |start: &str, rounds: &str| {
        salt(&[
            "probe",
            "fit-proposal",
            "--checkpoint",
            &ck,
            "--dataset",
            &p("pm.hdf5"),
            "--out",
            &p("dagger.safetensors"),
            "--hidden",
            "16",
            "--measurements",
            "2",
            "--dagger-rounds",
            rounds,
            "--dagger-trials",
            "2",
            "--batch-envs",
            "2",
            "--dagger-steps",
            "10",
            "--env",
            "pointmaze-medium",
            "--dagger-start",
            start,
            "--dagger-visited",
            &p("visited.safetensors"),
        ])
    };
    let (ok, out, err) = dagger(&p("proposal.safetensors"), "1");
    assert!(ok && err.contains("round 1: the proposal reached") && out.lines().any(|l| l.trim_start().starts_with("1 ")), "{out}{err}");
    assert!(std::path::Path::new(&p("visited.safetensors")).exists() && std::path::Path::new(&p("dagger.safetensors")).exists());
    let (ok, out, err) = dagger(&p("dagger.safetensors"), "2");
    assert!(ok && err.contains("going on after round 1") && err.contains("round 2: the proposal reached"), "{out}{err}");
    let (ok, _, err) = dagger(&ck, "2");
    assert!(!ok && err.contains(&ck) && err.contains("layout"), "{err}");
}

#[test]
fn controller_eval_names_the_behaviour_policy_that_ran() {
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/models/ant-behaviour.safetensors");
    let (ok, out, err) = salt(&["controller", "eval", "--env", "antmaze-umaze", "--policy", shipped, "--trials", "2", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["behaviour"].as_str().unwrap().starts_with("neural MLP"), "{out}");
    assert_eq!(v["policy_sha256"].as_str().unwrap().len(), 64, "{out}");
    assert_eq!(v["success_rate"], 1.0, "{out}");
    let (ok, out, err) = salt(&["controller", "eval", "--env", "antmaze-umaze", "--behaviour", "scripted", "--trials", "1", "--json"]);
    assert!(ok && out.contains("scripted ant gait"), "{out}{err}");
    // The ant's default is the built-in copy of the shipped policy: the same weights.
    let (ok, out, err) = salt(&["controller", "eval", "--env", "antmaze-umaze", "--trials", "1", "--json"]);
    assert!(ok, "{err}");
    let builtin: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(builtin["policy_sha256"], v["policy_sha256"], "{out}");
    let (ok, _, err) = salt(&["controller", "eval", "--env", "antmaze-umaze", "--behaviour", "scripted", "--policy", shipped, "--trials", "1"]);
    assert!(!ok && err.contains("--behaviour scripted"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, b"garbage").unwrap();
    let (ok, _, err) = salt(&["controller", "eval", "--env", "antmaze-umaze", "--policy", bad.to_str().unwrap(), "--trials", "1"]);
    assert!(!ok && err.contains("bad.safetensors"), "{err}");
    let missing = dir.path().join("missing.safetensors");
    let (ok, _, err) = salt(&["controller", "eval", "--env", "antmaze-umaze", "--policy", missing.to_str().unwrap(), "--trials", "1"]);
    assert!(!ok && err.contains("behaviour policy") && err.contains("missing.safetensors does not exist"), "{err}");
    let (ok, _, err) = salt(&["controller", "eval", "--env", "pointmaze-umaze", "--policy", shipped, "--trials", "1"]);
    assert!(!ok && err.contains("drives the ant"), "{err}");
    let (ok, _, err) = salt(&["controller", "eval", "--env", "antmaze-umaze", "--trials", "0"]);
    assert!(!ok && err.contains("--trials"), "{err}");
}

/// Values out of range are refused with a message naming the flag, never a panic or a hang.
#[test]
fn out_of_range_command_line_values_are_errors_not_panics() {
    let cases: [(&[&str], &str); 33] = [
        (&["train", "--config", "tiny", "--dataset", "none.hdf5", "--out", "/tmp/salt-no-epochs", "--epochs", "0"], "--epochs"),
        (&["stats", "--run", "none", "--wait=-1"], "--wait"),
        (&["stats", "--run", "none", "--wait=nan"], "--wait"),
        (&["stats", "--run", "none", "--wait=1e300"], "--wait"),
        (&["up", "--config", "config/online-pointmaze-medium.toml", "--seconds=nan"], "--seconds"),
        (&["up", "--config", "config/online-pointmaze-medium.toml", "--seconds=-1"], "--seconds"),
        (&["train-bc", "--dataset", "none.hdf5", "--hidden", "0"], "--hidden"),
        (&["dataset", "generate", "--env", "pointmaze-umaze", "--action-noise", "nan", "--out", "/tmp/x.hdf5"], "--action-noise"),
        (&["controller", "eval", "--env", "antmaze-umaze", "--success-radius=-1"], "--success-radius"),
        (&["controller", "eval", "--env", "antmaze-umaze", "--behaviour", "gait"], "unknown behaviour"),
        (&["probe", "fit-score", "--checkpoint", "none", "--dataset", "none.hdf5", "--out", "x", "--windows", "0"], "--windows"),
        (&["probe", "fit-score", "--checkpoint", "none", "--dataset", "none.hdf5", "--out", "x", "--lr", "nan"], "--lr"),
        (&["probe", "fit-proposal", "--checkpoint", "none", "--dataset", "none.hdf5", "--out", "x", "--hidden", "0"], "--hidden"),
        (
            &[
                "probe",
                "fit-proposal",
                "--checkpoint",
                "none",
                "--dataset",
                "none.hdf5",
                "--out",
                "x",
                "--dagger-rounds",
                "1",
                "--dagger-fraction",
                "0",
            ],
            "--dagger-fraction",
        ),
        (
            &["probe", "fit-proposal", "--checkpoint", "none", "--dataset", "none.hdf5", "--out", "x", "--dagger-rounds", "1", "--env", "nowhere"],
            "nowhere",
        ),
        (
            &["probe", "fit-proposal", "--checkpoint", "none", "--dataset", "none.hdf5", "--out", "x", "--dagger-start", "p.safetensors"],
            "--dagger-rounds",
        ),
        (&["probe", "eval", "--checkpoint", "none", "--method", "choice", "--candidates", "1"], "--candidates"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "oracle", "--skill-noise", "nan"], "--skill-noise"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "salt", "--skill-noise", "0.1"], "--method oracle alone"),
        (
            &["probe", "eval", "--checkpoint", "none", "--method", "lowlevel", "--skill-basis", "none.hdf5", "--skill-noise", "0.5"],
            "--method oracle alone",
        ),
        (&["probe", "eval", "--checkpoint", "none", "--method", "oracle", "--compare-oracle"], "--method proposal, salt or lowlevel"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "library"], "--library"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "salt", "--library", "none.hdf5"], "--method library"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "library", "--library", "none.hdf5", "--library-windows", "0"], "--library-windows"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "lowlevel", "--skill-basis", "none.hdf5"], "--method salt alone"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "salt", "--skill-basis", "none.hdf5", "--basis-windows", "0"], "--basis-windows"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "salt", "--skill-basis", "none.hdf5", "--basis-dims", "0"], "--basis-dims"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "oracle", "--oracle-part", "within"], "--skill-basis and --method oracle alone"),
        (&["probe", "eval", "--checkpoint", "none", "--method", "oracle", "--skill-basis", "d.hdf5", "--oracle-part", "across"], "within or outside"),
        (&["dataset", "generate", "--env", "antmaze-umaze", "--episodes", "0", "--out", "/tmp/x.hdf5"], "--episodes"),
        (&["dataset", "generate", "--env", "antmaze-umaze", "--workers", "0", "--out", "/tmp/x.hdf5"], "--workers"),
        (&["bench", "learner", "--preset", "nope"], "nope"),
        (&["bench", "planner", "--preset", "nope"], "nope"),
    ];
    // The 0-epoch training's folder must not appear: none is left from an earlier run.
    let _ = std::fs::remove_dir_all("/tmp/salt-no-epochs");
    for (args, expect) in cases {
        let (ok, out, err) = salt(args);
        assert!(!ok && err.contains(expect) && !err.contains("panicked"), "{args:?}: {out}{err}");
        // Refused before any work starts: the behaviour policy is not loaded, PyTorch not started.
        assert!(!err.contains("behaviour policy:") && !err.contains("PyTorch"), "{args:?}: {err}");
    }
    assert!(!std::path::Path::new("/tmp/salt-no-epochs").exists(), "the refused 0-epoch training made its run folder");
}

/// What `models/` may ship, and what each is: every file there must be one of these, so that a
/// newly shipped model cannot go untested.
#[derive(Clone, Copy)]
enum Shipped {
    /// The ant's behaviour policy, checked by `controller_eval_names_the_behaviour_policy_that_ran`.
    Behaviour,
    /// A SALT checkpoint of `preset` for `env` (`raw_state`: the preset without state abstraction).
    Salt { preset: &'static str, env: &'static str, raw_state: bool },
    /// A goal-conditioned BC policy for `env`.
    Bc { env: &'static str },
    /// An OPOSM checkpoint of the `oposm` preset for `env` (`salt train --config oposm`).
    Oposm { env: &'static str },
}

const SHIPPED: [(&str, Shipped); 8] = [
    ("models/in-progress/antmaze-medium-oposm.safetensors", Shipped::Oposm { env: "antmaze-medium" }),
    ("models/ant-behaviour.safetensors", Shipped::Behaviour),
    ("models/in-progress/antmaze-neural-paper.safetensors", Shipped::Salt { preset: "paper", env: "antmaze-medium", raw_state: false }),
    ("models/antmaze-medium-offline.safetensors", Shipped::Salt { preset: "paper", env: "antmaze-medium", raw_state: false }),
    ("models/antmaze-medium-online.safetensors", Shipped::Salt { preset: "paper", env: "antmaze-medium", raw_state: false }),
    ("models/in-progress/antmaze-neural-paper-raw.safetensors", Shipped::Salt { preset: "paper", env: "antmaze-medium", raw_state: true }),
    ("models/antmaze-medium-raw-state.safetensors", Shipped::Salt { preset: "paper", env: "antmaze-medium", raw_state: true }),
    ("models/antmaze-medium-bc.safetensors", Shipped::Bc { env: "antmaze-medium" }),
];

#[test]
fn every_file_under_models_is_a_known_shipped_model() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut pending = vec![root.join("models")];
    let mut found = 0;
    while let Some(dir) = pending.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                pending.push(path);
                continue;
            }
            let rel = path.strip_prefix(root).unwrap().to_str().unwrap().to_string();
            assert!(SHIPPED.iter().any(|(f, _)| *f == rel), "{rel} ships without a test: add it to SHIPPED in tests/cli.rs");
            found += 1;
        }
    }
    assert!(found >= 2, "models/ should hold the behaviour policy and a SALT model, found {found} files");
}

/// The models in `models/`: each is a weights-only file of at most 32 MiB. A SALT checkpoint is
/// laid out as its preset (every tensor of `SaltModel::new` on the preset, with the
/// environment's sizes, and nothing else); `salt eval` plays an episode with each on a fresh
/// clone.
#[test]
fn shipped_models_fit_their_preset_and_play_an_episode() {
    use salt_shared::salt::{Checkpoint, SaltConfig, SaltModel};
    let dir = tempfile::tempdir().unwrap();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut salt_models = 0;
    for (i, (file, kind)) in SHIPPED.iter().enumerate() {
        let path = root.join(file);
        if !path.exists() {
            continue; // not shipped yet: the paper run's finished models join as they land
        }
        let bytes = std::fs::metadata(&path).unwrap().len();
        assert!(bytes <= 32 << 20, "{file}: {bytes} bytes, over 32 MiB");
        let (flag, method, env) = match *kind {
            Shipped::Behaviour => continue,
            Shipped::Bc { env } => ("--bc-checkpoint", "bc", env),
            Shipped::Oposm { env } => {
                let ck = salt_shared::oposm::OposmCheckpoint::load(&path).unwrap();
                assert!(ck.adam.is_none(), "{file}: ships Adam moments");
                let sizes = salt_sim::EnvConfig::resolve(env).unwrap();
                let mut want = salt_shared::oposm::OposmConfig::preset("oposm").unwrap().model;
                (want.obs_dim, want.act_dim) = (sizes.obs_dim(), sizes.act_dim());
                assert_eq!(ck.config.model, want, "{file}: not the oposm preset for {env}");
                ("--checkpoint", "oposm", env)
            }
            Shipped::Salt { preset, env, raw_state } => {
                salt_models += 1;
                let ck = Checkpoint::load(&path).unwrap();
                assert!(ck.adam.is_none(), "{file}: ships Adam moments");
                let mut want = SaltConfig::preset(preset).unwrap().model;
                let sizes = salt_sim::EnvConfig::resolve(env).unwrap();
                (want.obs_dim, want.act_dim) = (sizes.obs_dim(), sizes.act_dim());
                if raw_state {
                    (want.state_abstraction, want.state_dim) = (false, want.obs_dim);
                }
                let have = &ck.config.model;
                assert_eq!(
                    (
                        have.hidden,
                        have.state_dim,
                        have.skill_dim,
                        have.gru_layers,
                        have.segment_len,
                        have.obs_dim,
                        have.act_dim,
                        have.state_abstraction
                    ),
                    (
                        want.hidden,
                        want.state_dim,
                        want.skill_dim,
                        want.gru_layers,
                        want.segment_len,
                        want.obs_dim,
                        want.act_dim,
                        want.state_abstraction
                    ),
                    "{file}: not the {preset} preset for {env}"
                );
                let layout = SaltModel::new(&want).layout;
                let shapes =
                    |l: &salt_shared::nn::params::ParamLayout| l.entries.iter().map(|e| (e.name.clone(), e.shape.clone())).collect::<Vec<_>>();
                assert_eq!(shapes(&SaltModel::new(have).layout), shapes(&layout), "{file}: tensors other than the {preset} preset's");
                assert_eq!(ck.params.len(), layout.len());
                assert!(ck.params.iter().all(|p| p.is_finite()), "{file}: non-finite weights");
                ("--checkpoint", "salt,lowlevel", env)
            }
        };
        let out = dir.path().join(i.to_string());
        #[rustfmt::skip]
        let (ok, stdout, err) = salt(&[
            "probe", "eval", flag, path.to_str().unwrap(), "--env", env, "--method", method, "--trials", "1", "--iterations", "2",
            "--batch-envs", "1", "--plot-rollouts", "0", "--out", out.to_str().unwrap(),
        ]);
        assert!(ok, "{file}: {err}");
        let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
        for m in summary.as_array().unwrap() {
            assert_eq!(m["trials"], 1, "{stdout}");
            assert!(m["mean_steps"].as_f64().unwrap() > 0.0 && m["mean_final_distance"].as_f64().unwrap().is_finite(), "{stdout}");
        }
    }
    assert!(salt_models >= 1, "no SALT model under models/: the paper run's state or its finished models should be there");
}

#[test]
fn results_reports_evaluation_folders_even_while_they_are_written() {
    use salt_planner::{CemConfig, EvalSettings, Method, TrialLog, TrialRecord};
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("eval-offline");
    let settings = EvalSettings {
        env: "antmaze-medium".into(),
        success_radius: 1.0,
        seed: 0,
        batch_envs: 4,
        goal: None,
        methods: vec![Method::Salt, Method::Lowlevel],
        cem: CemConfig::default(),
        oposm: None,
        max_episode_steps: None,
        candidates: None,
        library_sha256: None,
        library_windows: None,
        library_match: None,
        matmul: Default::default(),
        filter_window: Some(40),
        skill_noise: None,
        compare_oracle: None,
        skill_basis: None,
        checkpoint_sha256: Some("ab".repeat(32)),
        bc_checkpoint_sha256: None,
    };
    let (mut log, _) = TrialLog::open(&run, &settings, false).unwrap();
    for trial in 0..4 {
        for (method, success) in [(Method::Salt, trial != 2), (Method::Lowlevel, false)] {
            let distance = if success { 0.5 } else { 10.0 + trial as f64 };
            let steps = if success { 300 } else { 1000 };
            let r = TrialRecord {
                trial,
                seed: trial as u64,
                method,
                success,
                steps,
                final_distance: distance,
                goal: [20.0, 20.0],
                decisions: 30,
                // SALT's trials record what the score model predicted; the plan plot draws them.
                plan_check: (method == Method::Salt).then(|| salt_planner::PlanCheck {
                    decisions: 30,
                    predicted_distance: 5.0 + trial as f64,
                    realised_distance: distance,
                    abs_error: (distance - 5.0 - trial as f64).abs(),
                    skill_eps_rms: Some(1.0),
                    goal_skills_rate: None,
                    choice_rank_correlation: None,
                    goal_best_by_outcome_rate: None,
                    oracle_distance: None,
                    oracle_basis_distance: None,
                    basis_error: None,
                }),
                decision_log: vec![],
                path: vec![],
                // Resumed on a machine with a bf16 engine after two trials; the low-level
                // policy's trials recorded without their products (read as eval.json's f32).
                matmul: (method == Method::Salt).then_some(if trial < 2 {
                    salt_shared::nn::amx::MatmulPrecision::F32
                } else {
                    salt_shared::nn::amx::MatmulPrecision::Bf16
                }),
            };
            log.append(&r).unwrap();
        }
    }
    drop(log);
    // An evaluation still writing its next record: the torn line is skipped and left in place.
    let trials = run.join("trials.jsonl");
    let mut text = std::fs::read_to_string(&trials).unwrap();
    text.push_str("{\"trial\":4,\"se");
    std::fs::write(&trials, &text).unwrap();

    let (ok, out, err) = salt(&["results", run.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let rows: serde_json::Value = serde_json::from_str(&out).unwrap();
    let salt_row = &rows[0];
    assert_eq!((salt_row["method"].as_str(), salt_row["trials"].as_u64(), salt_row["successes"].as_u64()), (Some("salt"), Some(4), Some(3)), "{out}");
    assert!(salt_row["ci_low"].as_f64().unwrap() < 0.75 && salt_row["ci_high"].as_f64().unwrap() > 0.75, "{out}");
    assert!(
        salt_row["planner"].as_str().unwrap().contains("CEM 100x100") && salt_row["planner"].as_str().unwrap().ends_with("2 f32, 2 bf16"),
        "{out}"
    );
    assert_eq!(rows[1]["trials_by_matmul"], serde_json::json!({"f32": 4}), "{out}");
    assert_eq!((rows[1]["method"].as_str(), rows[1]["successes"].as_u64(), rows[1]["planner"].is_null()), (Some("lowlevel"), Some(0), true), "{out}");
    assert_eq!(std::fs::read_to_string(&trials).unwrap(), text, "results changes no trial log");

    // An evaluation that has not finished its first trial: no rate, rather than a measured 0%.
    let started = dir.path().join("eval-online");
    TrialLog::open(&started, &EvalSettings { methods: vec![Method::Salt], ..settings.clone() }, false).unwrap();

    let png = dir.path().join("results.png");
    let (ok, out, err) = salt(&["results", run.to_str().unwrap(), started.to_str().unwrap(), "--plot", png.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("| eval-offline | salt | 4 | 75.0% |") && out.contains("| eval-offline | lowlevel | 4 | 0.0% |"), "{out}");
    assert!(out.contains("| eval-online | salt | 0 | - | - | - |"), "{out}");
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    // Every bar's label is drawn, and inside the image, however long a folder name is.
    let long = dir.path().join("eval-with-a-folder-name-long-enough-to-overflow-a-fixed-margin");
    std::fs::rename(&run, &long).unwrap();
    let bars = dir.path().join("results.svg");
    let (ok, _, err) = salt(&["results", long.to_str().unwrap(), started.to_str().unwrap(), "--plot", bars.to_str().unwrap()]);
    std::fs::rename(&long, &run).unwrap();
    assert!(ok, "{err}");
    let drawn = std::fs::read_to_string(&bars).unwrap();
    let attr = |tag: &str, name: &str| -> f64 {
        let start = tag.find(&format!("{name}=\"")).unwrap_or_else(|| panic!("no {name} in {tag}")) + name.len() + 2;
        tag[start..].split('"').next().unwrap().parse().unwrap()
    };
    let width = attr(drawn.split("<svg").nth(1).unwrap(), "width");
    for label in ["eval-with-a-folder-name-long-enough-to-overflow-a-fixed-margin salt: 3/4 (75.0%)", "eval-online salt: no trial finished yet"] {
        let text = drawn.split("<text").find(|t| t.contains(label)).unwrap_or_else(|| panic!("no label {label:?} in the chart"));
        // Labels end at x (text-anchor end); 0.6 em a character is wider than sans-serif's average.
        let (x, em) = (attr(text, "x"), attr(text, "font-size"));
        let left = x - 0.6 * em * label.chars().count() as f64;
        assert!(text.contains("text-anchor=\"end\"") && left > 0.0 && x < width, "label {label:?} spans {left}..{x}, outside the chart's 0..{width}");
    }

    let (ok, _, err) = salt(&["results", dir.path().join("missing").to_str().unwrap()]);
    assert!(!ok && err.contains("missing") && err.contains("eval.json"), "{err}");
    let (ok, _, err) = salt(&["results", run.to_str().unwrap(), "--plot", dir.path().join("r.gif").to_str().unwrap()]);
    assert!(!ok && err.contains(".png or .svg"), "{err}");

    // The plan plot: drawn from the trials that carry a plan check, refused where none does.
    let svg = dir.path().join("plan.svg");
    let (ok, _, err) = salt(&["results", run.to_str().unwrap(), started.to_str().unwrap(), "--plan-plot", svg.to_str().unwrap()]);
    assert!(ok, "{err}");
    let drawn = std::fs::read_to_string(&svg).unwrap();
    assert!(drawn.contains("eval-offline salt (4 trials)") && !drawn.contains("lowlevel"), "the legend names the method with plan checks only");
    let (ok, _, err) = salt(&["results", started.to_str().unwrap(), "--plan-plot", svg.to_str().unwrap()]);
    assert!(!ok && err.contains("no trial") && err.contains("eval-online"), "{err}");
}
