//! `scripts/carry-out.sh`, which carries the paper run between machines: it must stop the job and
//! put every piece of its state into the checkout, or a machine that does not come back takes
//! hours of training and evaluation with it.

use salt_shared::nn::adam::Adam;
use salt_shared::salt::{Checkpoint, Normalizer, SaltConfig, SaltModel, ScoreMetric};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// A `tiny` checkpoint with Adam's moments, as training writes it.
fn training_checkpoint(path: &Path) -> Checkpoint {
    let mut config = SaltConfig::preset("tiny").unwrap();
    (config.model.obs_dim, config.model.act_dim) = (4, 2);
    let model = SaltModel::new(&config.model);
    let params = model.layout.init(7);
    let norm = Normalizer {
        obs_mean: vec![0.0; 4],
        obs_std: vec![1.0; 4],
        goal_mean: vec![0.0; 2],
        goal_std: vec![1.0; 2],
        score_scale: 1.0,
        score_metric: ScoreMetric::Euclidean,
    };
    let adam = Some(Adam::new(params.len(), 2));
    let mut ck = Checkpoint { config, norm, params, adam, state: Default::default() };
    ck.state.epoch = 12;
    ck.state.step = 345;
    ck.save(path).unwrap();
    ck
}

/// The stand-in job's process group, killed when the test ends however it ends.
struct JobGroup(u32);

impl Drop for JobGroup {
    fn drop(&mut self) {
        // The system call, not /usr/bin/kill: procps's kill, given "-KILL -PGID", killed far
        // more than the group on a Debian machine.
        unsafe { libc::kill(-(self.0 as libc::pid_t), libc::SIGKILL) };
    }
}

/// Runs the checkout's copy of carry-out.sh on the job in `runs`, as the paper preset.
fn carry_out(checkout: &Path, runs: &Path) -> String {
    let out = Command::new("bash")
        .arg(checkout.join("scripts/carry-out.sh"))
        .env("SALT", env!("CARGO_BIN_EXE_salt"))
        .env("SALT_RUNS", runs)
        .env_remove("PRESET")
        .env_remove("KEEP_RUNNING")
        .output()
        .expect("run bash");
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "carry-out.sh failed:\n{stdout}\n{stderr}");
    stdout.into_owned()
}

#[test]
fn carry_out_stops_the_job_and_puts_its_state_into_the_checkout() {
    let dir = tempfile::tempdir().unwrap();
    // The script writes into the checkout it sits in: a copy of it in a scratch checkout.
    let checkout = dir.path().join("checkout");
    std::fs::create_dir_all(checkout.join("scripts")).unwrap();
    std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/carry-out.sh"), checkout.join("scripts/carry-out.sh")).unwrap();
    let runs = dir.path().join("runs");
    let run = runs.join("paper/antmaze-neural-paper");
    std::fs::create_dir_all(run.join("eval-offline")).unwrap();

    // Mid-training, an evaluation of an earlier model part-way, the job running in its own
    // process group.
    let trained = training_checkpoint(&run.join("checkpoint.safetensors"));
    let trials = "{\"trial\":0}\n{\"trial\":1}\n";
    std::fs::write(run.join("eval-offline/eval.json"), "{}").unwrap();
    std::fs::write(run.join("eval-offline/trials.jsonl"), trials).unwrap();
    let mut job = Command::new("sleep").arg("600").process_group(0).spawn().unwrap();
    let group = JobGroup(job.id());
    std::fs::write(runs.join("job.pgid"), format!("{}\n", group.0)).unwrap();
    // Reaped as soon as it ends: the script waits until no process of the group is left, and a
    // zombie still counts.
    let job = std::thread::spawn(move || job.wait());

    let said = carry_out(&checkout, &runs);
    // The waiting thread returns a moment after the script has seen the group empty.
    let deadline = Instant::now() + Duration::from_secs(5);
    while !job.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    let stopped = job.is_finished();
    assert!(stopped, "the job is still running after carry-out:\n{said}");
    let in_progress = checkout.join("models/in-progress/antmaze-neural-paper.safetensors");
    let carried = Checkpoint::load(&in_progress).unwrap_or_else(|e| panic!("{e:#}\n{said}"));
    assert!(carried.adam.is_none(), "the carried state ships Adam's moments");
    assert_eq!((carried.params, carried.state.epoch, carried.state.step), (trained.params, 12, 345), "not the run's own state");
    let carried_eval = checkout.join("results/antmaze-paper/eval-offline");
    assert_eq!(std::fs::read_to_string(carried_eval.join("trials.jsonl")).unwrap(), trials);
    assert!(carried_eval.join("eval.json").is_file());
    assert!(!checkout.join("models/antmaze-medium-offline.safetensors").exists(), "shipped an unfinished training");

    // Training finished: the offline model ships in place of the state so far, and a policy
    // fitted to it travels with that model's hash.
    let offline = run.join("offline.safetensors");
    let export = Command::new(env!("CARGO_BIN_EXE_salt"))
        .arg("export")
        .arg("--checkpoint")
        .arg(run.join("checkpoint.safetensors"))
        .arg("--out")
        .arg(&offline)
        .status();
    assert!(export.unwrap().success(), "salt export failed");
    std::fs::copy(&in_progress, run.join("policy-512.safetensors")).unwrap();
    let said = carry_out(&checkout, &runs);
    let shipped = checkout.join("models/antmaze-medium-offline.safetensors");
    assert_eq!(std::fs::read(&shipped).unwrap(), std::fs::read(&offline).unwrap(), "{said}");
    assert!(!in_progress.exists(), "the superseded in-progress state is still there:\n{said}");
    let fitted = checkout.join("results/antmaze-paper/fitted");
    assert!(fitted.join("policy-512.safetensors").is_file(), "{said}");
    let hash = std::fs::read_to_string(fitted.join("policy-512.safetensors.offline-sha256")).unwrap();
    assert_eq!(hash.trim(), salt_shared::sha256_hex(&std::fs::read(&offline).unwrap()));
}
