//! The paper run's job scripts, which carry it between machines: `scripts/carry-out.sh` must stop
//! the job and put every piece of its state into the checkout, and `scripts/antmaze-paper.sh`
//! must go on from each piece, or a machine that does not come back takes hours of training and
//! evaluation with it.

use salt_shared::nn::adam::Adam;
use salt_shared::salt::{Checkpoint, Normalizer, SaltConfig, SaltModel};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// A `tiny` checkpoint with Adam's moments, as training writes it.
fn training_checkpoint(path: &Path) -> Checkpoint {
    let mut config = SaltConfig::preset("tiny").unwrap();
    (config.model.obs_dim, config.model.act_dim) = (4, 2);
    let model = SaltModel::new(&config.model);
    let params = model.layout.init(7);
    let norm = Normalizer::identity(4, 2);
    let adam = Some(Adam::new(params.len(), 2));
    let mut ck = Checkpoint { config, norm, params, adam, state: Default::default() };
    ck.state.epoch = 12;
    ck.state.step = 345;
    ck.save(path).unwrap();
    ck
}

/// The stand-in job's process group, killed when the test ends however it ends, unless its
/// leader has been reaped (its id may then belong to another process): the thread that waits
/// for it has finished.
struct JobGroup {
    pgid: u32,
    waiter: std::thread::JoinHandle<()>,
}

impl JobGroup {
    /// Starts `cmd` in a process group of its own, written to `runs/job.pgid` as the paper job
    /// writes its own. Reaped as soon as it ends: the script waits until no process of the group
    /// is left, and a zombie still counts.
    fn start(mut cmd: Command, runs: &Path) -> JobGroup {
        let mut job = cmd.process_group(0).spawn().unwrap();
        let pgid = job.id();
        std::fs::create_dir_all(runs).unwrap();
        std::fs::write(runs.join("job.pgid"), format!("{pgid}\n")).unwrap();
        let waiter = std::thread::spawn(move || {
            let _ = job.wait();
        });
        JobGroup { pgid, waiter }
    }

    /// Whether the job has ended, within 5 s (the waiting thread returns a moment after the
    /// script has seen the group empty).
    fn stopped(&self) -> bool {
        let deadline = Instant::now() + Duration::from_secs(5);
        while !self.waiter.is_finished() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(100));
        }
        self.waiter.is_finished()
    }
}

impl Drop for JobGroup {
    fn drop(&mut self) {
        if !self.waiter.is_finished() {
            // The system call, not /usr/bin/kill: procps's kill, given "-KILL -PGID", killed
            // far more than the group on a Debian machine.
            unsafe { libc::kill(-(self.pgid as libc::pid_t), libc::SIGKILL) };
        }
    }
}

/// A scratch checkout holding a copy of `script`: the scripts write into the checkout they sit in.
fn scratch_checkout(dir: &Path, script: &str) -> PathBuf {
    let checkout = dir.join("checkout");
    std::fs::create_dir_all(checkout.join("scripts")).unwrap();
    std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts").join(script), checkout.join("scripts").join(script)).unwrap();
    checkout
}

/// Runs the checkout's copy of `script` on the job in `runs` with the `salt` binary `salt`, as the
/// paper preset with the defaults except `env`; its stdout.
fn run_script(checkout: &Path, script: &str, runs: &Path, salt: &Path, env: &[(&str, &str)]) -> String {
    let mut cmd = Command::new("bash");
    cmd.arg(checkout.join("scripts").join(script)).env("SALT", salt).env("SALT_RUNS", runs);
    for var in [
        "PRESET",
        "EPOCHS",
        "TRIALS",
        "DIAG_TRIALS",
        "EPISODES",
        "BC_STEPS",
        "ONLINE_EPISODES",
        "FIT_STEPS",
        "KEEP_RUNNING",
        "AFTER_TRIALS",
        "AFTER_TRIALS_MINUTES",
        "LOW_PRIORITY",
        "CARRIED",
    ] {
        cmd.env_remove(var);
    }
    let out = cmd.envs(env.iter().copied()).output().expect("run bash");
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{script} failed:\n{stdout}\n{stderr}");
    stdout.into_owned()
}

fn carry_out(checkout: &Path, runs: &Path) -> String {
    run_script(checkout, "carry-out.sh", runs, Path::new(env!("CARGO_BIN_EXE_salt")), &[])
}

#[test]
fn carry_out_stops_the_job_and_puts_its_state_into_the_checkout() {
    let dir = tempfile::tempdir().unwrap();
    let checkout = scratch_checkout(dir.path(), "carry-out.sh");
    let runs = dir.path().join("runs");
    let run = runs.join("paper/antmaze-neural-paper");
    std::fs::create_dir_all(run.join("eval-offline")).unwrap();

    // Mid-training, an evaluation of an earlier model part-way, the job running in its own
    // process group.
    let trained = training_checkpoint(&run.join("checkpoint.safetensors"));
    let trials = "{\"trial\":0}\n{\"trial\":1}\n";
    std::fs::write(run.join("eval-offline/eval.json"), "{}").unwrap();
    std::fs::write(run.join("eval-offline/trials.jsonl"), trials).unwrap();
    let metrics = "{\"epoch\":11}\n{\"epoch\":12}\n";
    std::fs::write(run.join("metrics.jsonl"), metrics).unwrap();
    std::fs::write(run.join("inspect-offline.json"), "{}").unwrap();
    let mut sleep = Command::new("sleep");
    sleep.arg("600");
    let job = JobGroup::start(sleep, &runs);

    let said = carry_out(&checkout, &runs);
    assert!(job.stopped(), "the job is still running after carry-out:\n{said}");
    let in_progress = checkout.join("models/in-progress/antmaze-neural-paper.safetensors");
    let carried = Checkpoint::load(&in_progress).unwrap_or_else(|e| panic!("{e:#}\n{said}"));
    assert!(carried.adam.is_none(), "the carried state ships Adam's moments");
    assert_eq!((carried.params, carried.state.epoch, carried.state.step), (trained.params, 12, 345), "not the run's own state");
    let carried_eval = checkout.join("results/antmaze-paper/eval-offline");
    assert_eq!(std::fs::read_to_string(carried_eval.join("trials.jsonl")).unwrap(), trials);
    assert!(carried_eval.join("eval.json").is_file());
    let carried_metrics = checkout.join("results/antmaze-paper/training/antmaze-neural-paper/metrics.jsonl");
    assert_eq!(std::fs::read_to_string(carried_metrics).unwrap(), metrics, "{said}");
    assert!(checkout.join("results/antmaze-paper/inspect-offline.json").is_file(), "{said}");
    assert!(!checkout.join("models/antmaze-medium-offline.safetensors").exists(), "shipped an unfinished training");

    // Training finished: the offline model ships in place of the state so far, and a policy and
    // a score model fitted to it travel with that model's hash.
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
    std::fs::copy(&in_progress, run.join("score-relabelled.safetensors")).unwrap();
    let said = carry_out(&checkout, &runs);
    let shipped = checkout.join("models/antmaze-medium-offline.safetensors");
    assert_eq!(std::fs::read(&shipped).unwrap(), std::fs::read(&offline).unwrap(), "{said}");
    assert!(!in_progress.exists(), "the superseded in-progress state is still there:\n{said}");
    let fitted = checkout.join("results/antmaze-paper/fitted");
    assert!(fitted.join("policy-512.safetensors").is_file(), "{said}");
    for name in ["policy-512.safetensors", "score-relabelled.safetensors"] {
        assert!(fitted.join(name).is_file(), "{name}: {said}");
        let hash = std::fs::read_to_string(fitted.join(format!("{name}.offline-sha256"))).unwrap();
        assert_eq!(hash.trim(), salt_shared::sha256_hex(&std::fs::read(&offline).unwrap()), "{name}");
    }

    // Online finetuning part-way: its weights exported without Adam's moments, its replay and
    // its record carried.
    let online = run.join("online");
    std::fs::create_dir_all(online.join("episodes")).unwrap();
    let tuned = training_checkpoint(&online.join("online.safetensors"));
    let files = [
        ("replay.snapshot", "snapshot"),
        ("replay.log", "log"),
        ("weights_version", "7"),
        ("sessions", "2"),
        ("online_progress.jsonl", "{\"episodes\":2}\n"),
        ("episodes/worker-0.jsonl", "{}\n{}\n"),
    ];
    for (f, text) in files {
        std::fs::write(online.join(f), text).unwrap();
    }
    let said = carry_out(&checkout, &runs);
    let carried_online = checkout.join("results/antmaze-paper/online");
    let weights = Checkpoint::load(&carried_online.join("online.safetensors")).unwrap_or_else(|e| panic!("{e:#}\n{said}"));
    assert!(weights.adam.is_none() && weights.params == tuned.params, "{said}");
    for (f, text) in files {
        assert_eq!(std::fs::read_to_string(carried_online.join(f)).ok().as_deref(), Some(text), "{f}: {said}");
    }
    assert!(!checkout.join("models/antmaze-medium-online.safetensors").exists(), "shipped an unfinished online run");

    // Finished (the job exported its model): the model ships, and of the run only its record
    // stays, the replay and the weights gone.
    let export = Command::new(env!("CARGO_BIN_EXE_salt"))
        .args(["export", "--checkpoint"])
        .arg(online.join("online.safetensors"))
        .arg("--out")
        .arg(run.join("online.safetensors"))
        .status();
    assert!(export.unwrap().success(), "salt export failed");
    let said = carry_out(&checkout, &runs);
    let shipped = checkout.join("models/antmaze-medium-online.safetensors");
    assert_eq!(std::fs::read(&shipped).ok(), std::fs::read(run.join("online.safetensors")).ok(), "{said}");
    for (f, text) in files {
        let kept = std::fs::read_to_string(carried_online.join(f)).ok();
        let record = ["sessions", "online_progress.jsonl", "episodes/worker-0.jsonl"].contains(&f);
        assert_eq!(kept.as_deref(), record.then_some(text), "{f}: {said}");
    }
    assert!(!carried_online.join("online.safetensors").exists(), "{said}");

    // The next machine takes the shipped model and has no run folder: the carried record stays.
    std::fs::remove_dir_all(&online).unwrap();
    let said = carry_out(&checkout, &runs);
    for f in ["sessions", "online_progress.jsonl", "episodes/worker-0.jsonl"] {
        assert!(carried_online.join(f).is_file(), "{f} of the carried record is gone: {said}");
    }
}

/// With AFTER_TRIALS=1 the evaluation under way records its batch of trials before the job
/// is stopped, where a plain stop would lose it.
#[test]
fn carry_out_after_trials_waits_for_the_batch_under_way() {
    let dir = tempfile::tempdir().unwrap();
    let checkout = scratch_checkout(dir.path(), "carry-out.sh");
    let runs = dir.path().join("runs");
    let eval = runs.join("paper/antmaze-neural-paper/eval-online");
    std::fs::create_dir_all(&eval).unwrap();
    std::fs::write(eval.join("eval.json"), "{}").unwrap();
    std::fs::write(eval.join("trials.jsonl"), "{\"trial\":0}\n").unwrap();
    // A stand-in evaluation, called as the job calls `salt eval`: it records its next trial
    // after 2 s, then runs on until it is stopped.
    let stand_in = dir.path().join("salt-bin");
    std::fs::write(&stand_in, "sleep 2\necho '{\"trial\":1}' >> \"$3/trials.jsonl\"\nexec sleep 600\n").unwrap();
    let mut eval_cmd = Command::new("bash");
    eval_cmd.arg(&stand_in).args(["eval", "--out"]).arg(&eval);
    let job = JobGroup::start(eval_cmd, &runs);

    let said = run_script(&checkout, "carry-out.sh", &runs, Path::new(env!("CARGO_BIN_EXE_salt")), &[("AFTER_TRIALS", "1")]);
    assert!(said.contains("waiting for") && said.contains("2 trials recorded"), "{said}");
    assert!(job.stopped(), "the job is still running after carry-out:\n{said}");
    let carried = std::fs::read_to_string(checkout.join("results/antmaze-paper/eval-online/trials.jsonl")).unwrap();
    assert_eq!(carried.lines().count(), 2, "the batch under way was not carried: {said}");
}

/// A stand-in for the `salt` binary: it records each call in $CALLS, and writes the files the job
/// reads next (a training's checkpoint where it has none, an export's copy, an evaluation's
/// eval.json naming its model's hash, an online run's episodes up to --episodes, which `stats
/// --run-dir` counts).
const SALT_STAND_IN: &str = r#"#!/usr/bin/env bash
set -euo pipefail
echo "$*" >> "$CALLS.raw"
cmd=$1
shift
# `salt probe eval` and `salt probe fit-*` are recorded as the command they run.
if [ "$cmd" = probe ]; then
    cmd=$1
    shift
fi
echo "$cmd $*" >> "$CALLS"
out="" model="" episodes=0 config="" run_dir=""
while [ $# -gt 0 ]; do
    case $1 in
        --out) out=$2 ;;
        --run-dir) run_dir=$2 ;;
        --checkpoint | --bc-checkpoint) model=$2 ;;
        --episodes) episodes=$2 ;;
        --config) config=$2 ;;
    esac
    shift
done
case $cmd in
    dataset) mkdir -p "$(dirname "$out")" && echo data > "$out" ;;
    train) mkdir -p "$out" && { [ -f "$out/checkpoint.safetensors" ] || echo "trained here" > "$out/checkpoint.safetensors"; } ;;
    export) cp "$model" "$out" ;;
    eval)
        mkdir -p "$out"
        [ -f "$out/eval.json" ] || sha256sum "$model" > "$out/eval.json"
        echo '{"trial":"here"}' >> "$out/trials.jsonl" ;;
    fit-policy | fit-score | fit-proposal | train-bc) echo "made here" > "$out" ;;
    inspect) echo "{\"of\":\"$model\"}" ;;
    up)
        dir=$(sed -n 's/^dir = "\(.*\)"$/\1/p' "$config")
        mkdir -p "$dir/episodes"
        echo "online here" > "$dir/online.safetensors"
        have=$( (cat "$dir"/episodes/*.jsonl 2> /dev/null || true) | wc -l)
        for _ in $(seq $((episodes - have))); do echo '{}' >> "$dir/episodes/here.jsonl"; done ;;
    stats) echo "{\"episodes\":$( (cat "$run_dir"/episodes/*.jsonl 2> /dev/null || true) | wc -l)}" ;;
esac
"#;

#[test]
fn the_job_goes_on_from_each_piece_carried_into_the_checkout() {
    let dir = tempfile::tempdir().unwrap();
    let checkout = scratch_checkout(dir.path(), "antmaze-paper.sh");
    let salt = dir.path().join("salt");
    std::fs::write(&salt, SALT_STAND_IN).unwrap();
    std::fs::set_permissions(&salt, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let write = |rel: &str, text: &str| {
        let path = checkout.join(rel);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    };
    // What carry-out.sh left on the machine that stopped: the training's state, so the offline
    // model exported from it has this hash...
    write("models/in-progress/antmaze-neural-paper.safetensors", "carried state");
    write("results/antmaze-paper/training/antmaze-neural-paper/metrics.jsonl", "{\"epoch\":1}\n");
    let offline_sha = salt_shared::sha256_hex(b"carried state");
    // ...an evaluation of that model part-way, and one of another model,
    write("results/antmaze-paper/eval-offline/eval.json", &format!("{{\"checkpoint_sha256\":\"{offline_sha}\"}}"));
    write("results/antmaze-paper/eval-offline/trials.jsonl", "{\"trial\":\"carried\"}\n");
    write("results/antmaze-paper/eval-oracle/eval.json", &format!("{{\"checkpoint_sha256\":\"{}\"}}", "0".repeat(64)));
    write("results/antmaze-paper/eval-oracle/trials.jsonl", "{\"trial\":\"carried\"}\n");
    // ...a policy fitted to that model and one fitted to another,
    write("results/antmaze-paper/fitted/policy-512.safetensors", "fitted there");
    write("results/antmaze-paper/fitted/policy-512.safetensors.offline-sha256", &format!("{offline_sha}\n"));
    write("results/antmaze-paper/fitted/policy-256.safetensors", "fitted there");
    write("results/antmaze-paper/fitted/policy-256.safetensors.offline-sha256", &format!("{}\n", "1".repeat(64)));
    write("results/antmaze-paper/fitted/score-relabelled.safetensors", "fitted there");
    write("results/antmaze-paper/fitted/score-relabelled.safetensors.offline-sha256", &format!("{offline_sha}\n"));
    // ...and an online run 2 episodes in.
    write("results/antmaze-paper/online/online.safetensors", "online there");
    write("results/antmaze-paper/online/episodes/there.jsonl", "{}\n{}\n");

    let runs = dir.path().join("runs");
    let calls_file = dir.path().join("calls");
    let calls_path = calls_file.to_str().unwrap();
    let said = run_script(&checkout, "antmaze-paper.sh", &runs, &salt, &[("CALLS", calls_path), ("ONLINE_EPISODES", "3"), ("MATMUL", "bf16")]);
    let calls = std::fs::read_to_string(&calls_file).unwrap();
    let call = |prefix: &str| calls.lines().filter(|l| l.starts_with(prefix)).collect::<Vec<_>>();
    let context = format!("{said}\ncalls:\n{calls}");
    let run = runs.join("paper/antmaze-neural-paper");
    let read = |p: PathBuf| std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}\n{context}", p.display()));

    // The training goes on from the carried state, its metrics with it.
    let ck = run.join("checkpoint.safetensors");
    assert_eq!(read(ck.clone()), "carried state", "{context}");
    assert_eq!(read(run.join("metrics.jsonl")), "{\"epoch\":1}\n", "{context}");
    let train = call("train --config paper");
    assert!(train[0].ends_with(&format!("--resume {}", ck.display())), "{context}");
    // The evaluation of this model goes on from its carried trials; the other model's trials
    // are not mixed in.
    let evals = call("eval ");
    let eval_of = |name: &str| *evals.iter().find(|l| l.contains(&format!("/{name} "))).unwrap_or_else(|| panic!("no {name}\n{context}"));
    assert!(eval_of("eval-offline").ends_with("--resume"), "{context}");
    assert!(read(run.join("eval-offline/trials.jsonl")).starts_with("{\"trial\":\"carried\"}\n"), "{context}");
    assert!(!eval_of("eval-oracle").contains("--resume"), "{context}");
    assert!(!read(run.join("eval-oracle/trials.jsonl")).contains("carried"), "{context}");
    // The fit of this model is used, the other fitted again.
    assert_eq!(read(run.join("policy-512.safetensors")), "fitted there", "{context}");
    let fits = call("fit-policy");
    assert!(fits.len() == 1 && fits[0].contains("--policy-hidden 256"), "{context}");
    assert_eq!(read(run.join("score-relabelled.safetensors")), "fitted there", "{context}");
    let rescored = call("fit-score");
    assert!(rescored.len() == 1 && rescored[0].contains("--score-target maze"), "{context}");
    // The choice diagnoses run on the offline model and on its relabelled score model.
    assert!(eval_of("eval-choice").contains("--method choice") && eval_of("eval-choice").contains("offline.safetensors"), "{context}");
    assert!(eval_of("eval-choice-relabelled").contains("score-relabelled.safetensors"), "{context}");
    assert!(eval_of("eval-choice-maze").contains("score-maze.safetensors"), "{context}");
    assert!(eval_of("eval-offline-relabelled").contains("--method salt"), "{context}");
    // The skill proposal is fitted on the offline model, executed alone, and searched from.
    assert!(call("fit-proposal").len() == 1 && call("fit-proposal")[0].contains("offline.safetensors"), "{context}");
    assert!(eval_of("eval-proposal").contains("--method proposal") && eval_of("eval-proposal").contains("proposal.safetensors"), "{context}");
    assert!(eval_of("eval-offline-from-proposal").contains("--start proposal"), "{context}");
    // The table's rows come first, BC right after the oracle; every diagnosis comes after the
    // last row, and no fit keeps online finetuning waiting.
    let order = |name: &str| evals.iter().position(|l| l.contains(&format!("/{name} "))).unwrap();
    assert!(order("eval-oracle") < order("eval-bc") && order("eval-bc") < order("eval-offline"), "{context}");
    assert!(order("eval-offline") < order("eval-online") && order("eval-online") < order("eval-raw-state"), "{context}");
    for diagnosis in
        ["eval-choice", "eval-proposal", "eval-oracle-p512", "eval-offline-relabelled", "eval-offline-p512", "eval-offline-from-proposal"]
    {
        assert!(order("eval-raw-state") < order(diagnosis), "{diagnosis}: {context}");
    }
    // The probes go through `salt probe`, the paper's rows through `salt eval`.
    let raw = std::fs::read_to_string(format!("{calls_path}.raw")).unwrap();
    let raw_of = |name: &str| raw.lines().find(|l| l.contains(&format!("/{name} "))).unwrap_or_else(|| panic!("no {name}\n{context}")).to_string();
    assert!(raw_of("eval-oracle").starts_with("probe eval ") && raw_of("eval-choice").starts_with("probe eval "), "{context}");
    assert!(raw_of("eval-offline").starts_with("eval ") && raw_of("eval-bc").starts_with("eval "), "{context}");
    assert!(raw.lines().any(|l| l.starts_with("probe fit-score ")), "{context}");
    let at = |prefix: &str| calls.lines().position(|l| l.starts_with(prefix)).unwrap_or_else(|| panic!("no {prefix}\n{context}"));
    assert!(at("up ") < at("fit-score") && at("up ") < at("fit-policy") && at("up ") < at("fit-proposal"), "{context}");
    // Training, online finetuning and the evaluations take the machine's bf16 products (an
    // evaluation resumed elsewhere records each trial's).
    assert!(train[0].contains("--matmul bf16"), "{context}");
    let planned: Vec<&&str> = evals.iter().filter(|l| l.contains("--method salt") || l.contains("lowlevel")).collect();
    assert!(!planned.is_empty() && planned.iter().all(|l| l.contains("--matmul bf16")), "{context}");
    let online_run = read(run.join("online.toml"));
    assert_eq!(online_run.matches("matmul = \"bf16\"").count(), 2, "the planner's and the learner's: {online_run}");
    // The online run goes on from its 2 episodes to 3.
    assert!(said.contains("resuming the online run from"), "{context}");
    assert_eq!(read(run.join("online/episodes/there.jsonl")), "{}\n{}\n", "{context}");
    assert_eq!(read(run.join("online/episodes/here.jsonl")), "{}\n", "{context}");
    // What each exported model knows, beside its evaluations.
    let raw_state = runs.join("paper/antmaze-neural-paper-raw/raw-state.safetensors");
    for (name, model) in [("offline", run.join("offline.safetensors")), ("online", run.join("online.safetensors")), ("raw-state", raw_state)] {
        assert!(read(run.join(format!("inspect-{name}.json"))).contains(&format!("{}\"", model.display())), "{name}: {context}");
    }
    // The raw-state baseline has nothing carried: it starts afresh, and the job ends.
    assert!(!call("train --config paper --raw-state")[0].contains("--resume"), "{context}");
    assert!(said.contains("done: results in"), "{context}");
}
