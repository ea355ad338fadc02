//! The online pipeline end to end, through the supervisor: `salt up` launches learner, planner
//! and two sim workers on pointmaze with a tiny model; a third worker is attached mid-run; `salt
//! stats` must show chunks from every worker and the learner's weights versions at the planner
//! and at every worker. Then a sim worker, the planner and the learner are SIGKILLed in turn: the
//! supervisor restarts each, the run goes on, and no chunk the learner acknowledged is lost.

use salt_shared::ipc::services::CHUNK_CREDIT;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn salt(args: &[&str]) -> (bool, String, String) {
    salt_in(None, args)
}

/// `salt` in an iceoryx2 domain of its own (a "host"; None: the default one).
fn salt_in(domain: Option<&str>, args: &[&str]) -> (bool, String, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_salt"));
    if let Some(d) = domain {
        cmd.env("SALT_IPC_DOMAIN", d);
    }
    let out = cmd.args(args).output().expect("run salt");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

/// A pointmaze dataset and a tiny checkpoint trained on it for a few steps.
fn offline_artifacts(dir: &Path) -> (PathBuf, PathBuf) {
    let data = dir.join("pm.hdf5");
    let (ok, _, err) =
        salt(&["dataset", "generate", "--env", "pointmaze-medium", "--episodes", "6", "--workers", "2", "--out", data.to_str().unwrap()]);
    assert!(ok, "{err}");
    let train = dir.join("train");
    let (ok, _, err) = salt(&[
        "train",
        "--config",
        "tiny",
        "--dataset",
        data.to_str().unwrap(),
        "--out",
        train.to_str().unwrap(),
        "--epochs",
        "1",
        "--steps-per-epoch",
        "20",
        "--val-batches",
        "1",
    ]);
    assert!(ok, "{err}");
    (data, train.join("checkpoint.safetensors"))
}

fn write_run_file(dir: &Path, name: &str, data: &Path, ck: &Path) -> PathBuf {
    let path = dir.join("run.toml");
    std::fs::write(
        &path,
        format!(
            r#"[run]
name = "{name}"
checkpoint = "{}"
dataset = "{}"
env = "pointmaze-medium"
workers = 2
envs_per_worker = 1
dir = "{}"

[worker]
episode_steps = 60
resend_after_s = 2.0

[planner]
iterations = 3
population = 16
horizon = 3

[learner]
em_steps_per_episode = 2
checkpoint_every = 2
snapshot_every = 3
batch_size = 8
"#,
            ck.display(),
            data.display(),
            dir.join("run").display()
        ),
    )
    .unwrap();
    path
}

fn stats(run: &str) -> Option<Value> {
    stats_in(None, run)
}

fn stats_in(domain: Option<&str>, run: &str) -> Option<Value> {
    let (ok, out, _) = salt_in(domain, &["stats", "--run", run, "--json", "--wait", "3"]);
    ok.then(|| serde_json::from_str(&out).expect("stats --json prints one JSON object"))
}

/// How far the run in `run_dir` came, as its checkpoint records it (`salt stats --run-dir`).
fn run_progress(run_dir: &Path) -> Value {
    let (ok, out, err) = salt(&["stats", "--run-dir", run_dir.to_str().unwrap(), "--json"]);
    assert!(ok, "salt stats --run-dir failed: {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"))
}

/// Poll `salt stats` until `pred` holds; panics with the last statistics after `secs`.
fn wait_for(run: &str, secs: u64, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    wait_for_in(None, run, secs, what, pred)
}

fn wait_for_in(domain: Option<&str>, run: &str, secs: u64, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let t0 = Instant::now();
    let mut last = None;
    while t0.elapsed() < Duration::from_secs(secs) {
        if let Some(s) = stats_in(domain, run) {
            if pred(&s) {
                return s;
            }
            last = Some(s);
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    panic!("timed out waiting for {what}; last stats: {last:?}");
}

/// A temporary folder with a dataset, a tiny checkpoint and a run file for run `test-NAME-PID`.
struct Setup {
    dir: tempfile::TempDir,
    run: String,
    run_file: PathBuf,
    ck: PathBuf,
}

fn setup(name: &str) -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let (data, ck) = offline_artifacts(dir.path());
    let run = format!("test-{name}-{}", std::process::id());
    let run_file = write_run_file(dir.path(), &run, &data, &ck);
    Setup { dir, run, run_file, ck }
}

fn worker(s: &Value, id: u64) -> Option<&Value> {
    s["workers"].as_array()?.iter().find(|w| w["worker"] == id)
}

fn process(dir: &Path, role: &str) -> (i32, u64) {
    let table: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("run/processes.json")).unwrap()).unwrap();
    let p = table["processes"].as_array().unwrap().iter().find(|p| p["role"] == role).unwrap_or_else(|| panic!("no {role} in {table}"));
    (p["pid"].as_i64().unwrap() as i32, p["incarnation"].as_u64().unwrap())
}

/// SIGKILL `role` and wait until the supervisor has started its next incarnation.
fn kill_and_await_restart(dir: &Path, role: &str) -> Duration {
    let (pid, inc) = process(dir, role);
    let t0 = Instant::now();
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill {role} ({pid})");
    while t0.elapsed() < Duration::from_secs(10) {
        if std::fs::read_to_string(dir.join("run/processes.json")).is_ok_and(|t| t.contains(role)) {
            let (_, now) = process(dir, role);
            if now == inc + 1 {
                return t0.elapsed();
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    panic!("{role} was not restarted within 10 s");
}

struct Up(Child);
impl Drop for Up {
    fn drop(&mut self) {
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

/// `salt up` on `run_file` for at most `seconds`, its stderr in `dir/up.log`.
fn start_up(dir: &Path, run_file: &Path, seconds: u32) -> Up {
    start_in(None, dir, "up.log", &["up", "--config", run_file.to_str().unwrap(), "--episodes", "0", "--seconds", &seconds.to_string()])
}

/// A long-running `salt` command in `domain`, its stderr in `dir/log`.
fn start_in(domain: Option<&str>, dir: &Path, log: &str, args: &[&str]) -> Up {
    let log = std::fs::File::create(dir.join(log)).unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_salt"));
    if let Some(d) = domain {
        cmd.env("SALT_IPC_DOMAIN", d);
    }
    Up(cmd.args(args).stdout(Stdio::null()).stderr(log).spawn().unwrap())
}

#[test]
fn supervised_pipeline_attaches_workers_publishes_weights_and_survives_kills() {
    let Setup { dir, run, run_file, .. } = setup("main");
    let mut up = start_up(dir.path(), &run_file, 300);

    // Both initial workers deliver chunks, and weights from EM steps come back.
    wait_for(&run, 90, "chunks from workers 0 and 1", |s| worker(s, 0).is_some() && worker(s, 1).is_some() && s["em_steps"].as_u64() > Some(0));

    let (ok, out, err) = salt(&["attach-worker", "--run", &run, "--envs", "1"]);
    assert!(ok, "attach-worker failed: {err}");
    assert!(out.contains("[2]"), "{out}");
    let s = wait_for(&run, 90, "chunks from the attached worker and weights v3+ everywhere", |s| {
        let v = s["weights_version"].as_u64().unwrap_or(0);
        v >= 3
            && (0..3).all(|w| {
                worker(s, w).is_some_and(|w| {
                    w["chunks"].as_u64() > Some(0)
                        && w["worker_weights_version"].as_u64() >= Some(2)
                        && w["planner_weights_version"].as_u64() >= Some(2)
                })
            })
    });
    assert_eq!(s["capacity"], 5000);
    assert!((s["online_fraction"].as_f64().unwrap() - 0.2).abs() < 1e-6);
    // Episodes have ended (chunks carry episode ends), so their final distances are reported.
    let d = s["recent_mean_final_distance"].as_f64().unwrap_or_else(|| panic!("no final distance in {s}"));
    assert!(d > 0.0 && d < 20.0, "{s}");
    let (ok, table, _) = salt(&["stats", "--run", &run]);
    assert!(ok && table.contains("worker weights") && table.contains("mean final distance"), "{table}");
    // From another iceoryx2 domain (another "host") the run is not there.
    let other =
        Command::new(env!("CARGO_BIN_EXE_salt")).args(["stats", "--run", &run, "--wait", "1"]).env("SALT_IPC_DOMAIN", "elsewhere").output().unwrap();
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success() && err.contains("no statistics from run"), "another domain saw the run: {err}");

    // A sim worker dies: noticed and replaced within a second; its replacement contributes.
    let before = stats(&run).unwrap();
    let took = kill_and_await_restart(dir.path(), "worker-0");
    assert!(took < Duration::from_secs(1), "worker restart took {took:?}");
    let c0 = worker(&before, 0).unwrap()["chunks"].as_u64().unwrap();
    wait_for(&run, 60, "new chunks from the restarted worker 0", |s| worker(s, 0).is_some_and(|w| w["chunks"].as_u64() > Some(c0)));

    // The planner dies: workers re-ask the new one and episodes keep coming.
    let e0 = stats(&run).unwrap()["episodes"].as_u64().unwrap();
    let took = kill_and_await_restart(dir.path(), "planner");
    assert!(took < Duration::from_secs(1), "planner restart took {took:?}");
    wait_for(&run, 60, "episodes after the planner restart", |s| s["episodes"].as_u64() > Some(e0 + 3));

    // The learner dies: it comes back from its checkpoint and replay log with every chunk it had
    // acknowledged (stats only count acknowledged chunks).
    let acked = stats(&run).unwrap();
    let took = kill_and_await_restart(dir.path(), "learner");
    assert!(took < Duration::from_secs(1), "learner restart took {took:?}");
    let after = wait_for(&run, 60, "statistics of the restarted learner", |s| s["learner_incarnation"] == 1);
    assert!(after["chunks_stored"].as_u64() >= acked["chunks_stored"].as_u64(), "acknowledged chunks lost: {acked} -> {after}");
    for w in 0..3 {
        let (a, b) = (worker(&acked, w).unwrap()["chunks"].as_u64().unwrap(), worker(&after, w).unwrap()["chunks"].as_u64().unwrap());
        assert!(b >= a, "worker {w}: {a} acknowledged chunks before the kill, {b} after");
    }
    assert!(
        after["weights_version"].as_u64() > acked["weights_version"].as_u64(),
        "versions keep growing over a learner restart: {acked} -> {after}"
    );
    let n = after["chunks_stored"].as_u64().unwrap();
    wait_for(&run, 60, "new chunks stored by the restarted learner", |s| s["chunks_stored"].as_u64() > Some(n));

    // Clean shutdown: exit 0, an online checkpoint, no child left behind.
    let table: Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("run/processes.json")).unwrap()).unwrap();
    unsafe { libc::kill(up.0.id() as i32, libc::SIGTERM) };
    let status = up.0.wait().unwrap();
    let log = std::fs::read_to_string(dir.path().join("up.log")).unwrap();
    assert!(status.success(), "salt up exited with {status}: {log}");
    assert!(log.contains("restarted it"), "{log}");
    assert!(dir.path().join("run/online.safetensors").exists());
    // Weight snapshots along the way, named by the episodes collected, loadable for evaluation.
    let snaps: Vec<PathBuf> = std::fs::read_dir(dir.path().join("run/snapshots")).unwrap().map(|e| e.unwrap().path()).collect();
    assert!(!snaps.is_empty() && snaps.iter().all(|p| p.file_name().unwrap().to_string_lossy().starts_with("online-ep")), "{snaps:?}");
    let snap = salt_shared::salt::Checkpoint::load(&snaps[0]).unwrap();
    assert!(snap.adam.is_none() && snap.state.info.contains_key("online_episodes"));
    // Every worker records the episodes the learner stored whole (checked against the learner's
    // count below).
    let records = salt_shared::run::read_episode_records(&dir.path().join("run")).unwrap();
    let recorded: std::collections::BTreeSet<u32> = records.iter().map(|r| r.worker).collect();
    assert!(
        records.len() as u64 >= e0.saturating_sub(2) && recorded.len() >= 2,
        "{} episode records from workers {recorded:?}, {e0} episodes counted before the planner's kill",
        records.len()
    );
    assert!(records.iter().all(|r| r.final_distance.is_finite() && r.final_distance >= 0.0 && r.steps > 0), "{records:?}");
    for p in table["processes"].as_array().unwrap() {
        let pid = p["pid"].as_i64().unwrap() as i32;
        assert!(unsafe { libc::kill(pid, 0) } != 0, "{} (pid {pid}) still runs after shutdown", p["role"]);
    }
    assert!(stats(&run).is_none(), "statistics still published after shutdown");
    // A record is written once the learner acknowledged its episode's every chunk, so the records
    // never name an episode the replay lacks. The killed worker leaves stored episodes without a
    // record: those of its chunks in flight (at most CHUNK_CREDIT), which the learner stored
    // after the kill or acknowledged too late. The learner's count after the stop is its
    // checkpoint's (`salt stats --run-dir`).
    let progress = run_progress(&dir.path().join("run"));
    let stored_episodes = progress["episodes"].as_u64().unwrap_or_else(|| panic!("{progress}"));
    assert!(
        records.len() as u64 <= stored_episodes && records.len() as u64 + CHUNK_CREDIT as u64 >= stored_episodes,
        "{} episode records, {stored_episodes} episodes stored by the first session: {progress}",
        records.len()
    );

    // Starting the same run file again resumes: the learner restores its replay, and the new
    // workers' chunks are stored, not taken for the ones of the first session.
    let log = std::fs::File::create(dir.path().join("up2.log")).unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_salt"))
        .args(["up", "--config", run_file.to_str().unwrap(), "--episodes", "0", "--seconds", "120"])
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let _up2 = Up(child);
    let first = wait_for(&run, 60, "statistics of the resumed run", |s| s["learner_incarnation"] == 0);
    assert!(first["chunks_stored"].as_u64() >= after["chunks_stored"].as_u64(), "the resumed learner restored its replay: {first}");
    let (n0, d0) = (first["chunks_stored"].as_u64().unwrap(), first["duplicates_dropped"].as_u64().unwrap());
    let s = wait_for(&run, 60, "new chunks in the resumed run", |s| s["chunks_stored"].as_u64() >= Some(n0 + 30));
    assert!(s["duplicates_dropped"].as_u64().unwrap() < d0 + 30, "new chunks were taken for old ones: {s}");
}

#[test]
fn bad_run_files_fail_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run.toml");
    let write = |body: &str| std::fs::write(&run, body).unwrap();
    let up = || salt(&["up", "--config", run.to_str().unwrap()]);

    let (ok, _, err) = salt(&["up", "--config", dir.path().join("missing.toml").to_str().unwrap()]);
    assert!(!ok && err.contains("missing.toml"), "{err}");
    write("[run]\nname = \"x\"\ncheckpoint = \"nope.safetensors\"\ndataset = \"nope.hdf5\"\nenv = \"pointmaze-medium\"\n");
    let (ok, _, err) = up();
    assert!(!ok && err.contains("nope.safetensors") && err.contains("does not exist"), "{err}");
    write("[run]\nname = \"bad name!\"\ncheckpoint = \"a\"\ndataset = \"b\"\nenv = \"pointmaze-medium\"\n");
    let (ok, _, err) = up();
    assert!(!ok && err.contains("run name"), "{err}");
    write("[run]\nname = \"x\"\ncheckpoint = \"a\"\ndataset = \"b\"\nenv = \"pointmaze-medium\"\n[planer]\niterations = 3\n");
    let (ok, _, err) = up();
    assert!(!ok && err.contains("unknown section [planer]"), "{err}");
    write("[run]\nname = \"x\"\ncheckpoint = \"a\"\ndataset = \"b\"\nenv = \"pointmaze-medium\"\nworkers = 17\n");
    let (ok, _, err) = up();
    assert!(!ok && err.contains("workers = 17") && err.contains("allow 1 to 16"), "{err}");
    let (ok, _, err) = salt(&["attach-worker", "--run", &format!("absent-{}", std::process::id())]);
    assert!(!ok && err.contains("is up"), "{err}");
    let (ok, _, err) = salt(&["stats", "--run", &format!("absent-{}", std::process::id()), "--wait", "0.5"]);
    assert!(!ok && err.contains("no statistics"), "{err}");
}

/// A role that keeps dying is restarted with growing delays, then stops the run: `salt up` exits
/// non-zero and shows why, instead of restarting it for ever.
#[test]
fn a_role_that_keeps_dying_stops_the_run_loudly() {
    let Setup { dir, run_file, .. } = setup("dying");
    let mut up = start_up(dir.path(), &run_file, 120);
    let t0 = Instant::now();
    while !std::fs::read_to_string(dir.path().join("run/processes.json")).is_ok_and(|t| t.contains("planner")) {
        assert!(t0.elapsed() < Duration::from_secs(60), "the run did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    // The budget's restarts come back, later ones after a back-off.
    let took: Vec<Duration> = (0..5).map(|_| kill_and_await_restart(dir.path(), "planner")).collect();
    assert!(took[0] < Duration::from_secs(1) && took[4] > took[1], "{took:?}");
    let (pid, _) = process(dir.path(), "planner");
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let t1 = Instant::now();
    let status = loop {
        if let Some(s) = up.0.try_wait().unwrap() {
            break s;
        }
        assert!(t1.elapsed() < Duration::from_secs(30), "salt up did not stop after the sixth exit");
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = std::fs::read_to_string(dir.path().join("up.log")).unwrap();
    assert!(!status.success(), "salt up exited with {status}: {log}");
    assert!(log.contains("planner exited 6 times within 60 s") && log.contains("planner.log"), "{log}");
}

/// One worker with 16 environments makes bursts of thousands of chunks at every episode end, far
/// beyond the learner's 256-slot buffer. Flow control delivers all of them: after a normal stop,
/// every finished episode's chunks are stored, nothing waits unacknowledged, resends stay rare,
/// and the final summary is the learner's last word.
#[test]
fn sixteen_environments_per_worker_lose_no_chunk_at_shutdown() {
    let Setup { dir, run, run_file, ck, .. } = setup("burst");
    let text = std::fs::read_to_string(&run_file).unwrap();
    let text = text
        .replace("workers = 2\nenvs_per_worker = 1", "workers = 1\nenvs_per_worker = 16")
        .replace("episode_steps = 60\nresend_after_s = 2.0", "episode_steps = 300\nchunk_stride = 2\nresend_after_s = 2.0\nflush_s = 30.0");
    std::fs::write(&run_file, text).unwrap();
    let mut up = start_up(dir.path(), &run_file, 300);
    wait_for(&run, 120, "two finished rounds of 16 episodes", |s| s["episodes"].as_u64() >= Some(32));
    unsafe { libc::kill(up.0.id() as i32, libc::SIGTERM) };
    let status = up.0.wait().unwrap();
    let log = std::fs::read_to_string(dir.path().join("up.log")).unwrap();
    let worker_log = std::fs::read_to_string(dir.path().join("run/logs/worker-0.log")).unwrap();
    assert!(status.success(), "salt up exited with {status}: {log}\n{worker_log}");

    let window = salt_shared::salt::Checkpoint::load(&ck).unwrap().config.model.window();
    let per_episode = (300 - window) / 2 + 1;
    let records = salt_shared::run::read_episode_records(&dir.path().join("run")).unwrap();
    assert!(records.len() >= 32 && records.len().is_multiple_of(16), "{} episode records", records.len());
    let stored: u64 = log
        .split(" stored ever")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no final summary in {log}"));
    eprintln!("stored {stored}, {} records, {per_episode} chunks per episode", records.len());
    assert!(per_episode * 16 > 256, "each round's burst must exceed the learner's buffer");
    assert_eq!(stored, (records.len() * per_episode) as u64, "every finished episode's chunks are stored: {log}");
    // After the clean stop, the run's checkpoint counts the same episodes (`salt stats --run-dir`,
    // which the paper job reads).
    let progress = run_progress(&dir.path().join("run"));
    assert!(progress["episodes"] == records.len() as u64 && progress["em_steps"].as_u64() > Some(0), "{progress}");
    let line = worker_log.lines().rfind(|l| l.contains("stopped after")).unwrap_or_else(|| panic!("{worker_log}"));
    assert!(line.contains(" 0 unacknowledged;"), "{line}");
    // Where the rounds' time went, the worker's side and the planner's.
    let waited: f64 = line.split(" ms waiting for skills").next().and_then(|h| h.rsplit(' ').next()).and_then(|n| n.parse().ok()).unwrap();
    assert!(waited > 0.0 && line.contains("ms stepping MuJoCo") && line.contains("ms in the policy and filter"), "{line}");
    let planner_log = std::fs::read_to_string(dir.path().join("run/logs/planner.log")).unwrap();
    let planned = planner_log.lines().rfind(|l| l.contains("stopped after")).unwrap_or_else(|| panic!("{planner_log}"));
    let per_batch: f64 = planned.split(" ms of planning a batch").next().and_then(|h| h.rsplit(' ').next()).and_then(|n| n.parse().ok()).unwrap();
    assert!(per_batch > 0.0 && per_batch <= waited * 1.5 + 5.0, "the planner's compute is part of the worker's wait: {planned} / {line}");
    let resent: u64 = line.split(" resent").next().and_then(|h| h.rsplit(' ').next()).and_then(|n| n.parse().ok()).unwrap();
    assert!(resent * 20 < stored, "resends stay rare: {line}");
}

/// A worker held by SIGSTOP sends nothing: the supervisor reports it as stalled, then kills it
/// once it stays silent, and its replacement goes on.
#[test]
fn a_stopped_worker_is_reported_then_restarted() {
    let Setup { dir, run, run_file, .. } = setup("stall");
    let text = std::fs::read_to_string(&run_file).unwrap() + "\n[supervisor]\nstall_after_s = 3.0\nstall_restart_after_s = 3.0\n";
    std::fs::write(&run_file, text).unwrap();
    let mut up = start_up(dir.path(), &run_file, 300);
    wait_for(&run, 90, "chunks from worker 0", |s| worker(s, 0).is_some());
    let (pid, inc) = process(dir.path(), "worker-0");
    let t0 = Instant::now();
    assert_eq!(unsafe { libc::kill(pid, libc::SIGSTOP) }, 0);
    let log_path = dir.path().join("up.log");
    while !std::fs::read_to_string(&log_path).unwrap().contains("worker-0 stayed silent") {
        assert!(t0.elapsed() < Duration::from_secs(30), "no stall handling: {}", std::fs::read_to_string(&log_path).unwrap());
        std::thread::sleep(Duration::from_millis(100));
    }
    let log = std::fs::read_to_string(&log_path).unwrap();
    let reported = log.find("worker-0 has sent nothing for").unwrap_or_else(|| panic!("not reported as stalled first: {log}"));
    assert!(reported < log.find("worker-0 stayed silent").unwrap(), "{log}");
    // Only the stopped role is killed. (On a loaded machine the learner may go quiet for the
    // test's short 3 s and be reported; that report is true, so only a kill would be wrong.)
    assert!(!log.contains("planner stayed silent") && !log.contains("learner stayed silent"), "only the stopped role is killed: {log}");
    while process(dir.path(), "worker-0").1 != inc + 1 {
        assert!(t0.elapsed() < Duration::from_secs(40), "worker-0 was not restarted");
        std::thread::sleep(Duration::from_millis(50));
    }
    // Silence counts from the worker's last report, at most about a second before the stop.
    assert!(t0.elapsed() >= Duration::from_millis(4500), "killed before both timeouts passed ({:?})", t0.elapsed());
    let c0 = worker(&stats(&run).unwrap(), 0).unwrap()["chunks"].as_u64().unwrap();
    wait_for(&run, 60, "chunks from the replacement", |s| worker(s, 0).is_some_and(|w| w["chunks"].as_u64() > Some(c0)));
    unsafe { libc::kill(up.0.id() as i32, libc::SIGTERM) };
    assert!(up.0.wait().unwrap().success(), "{}", std::fs::read_to_string(&log_path).unwrap());
}

/// Inputs that would make a role fail at every start (and so be restarted until the budget runs
/// out) are refused by `salt up` before anything starts: a garbage MJCF, and episodes shorter
/// than one chunk.
#[test]
fn inputs_that_fail_every_start_are_refused_before_anything_starts() {
    let Setup { dir, run_file, .. } = setup("prestart");
    let good = std::fs::read_to_string(&run_file).unwrap();
    let up = || salt(&["up", "--config", run_file.to_str().unwrap(), "--seconds", "30"]);

    let xml = dir.path().join("garbage.xml");
    std::fs::write(&xml, "<mujoco><worldbody><body").unwrap();
    let env = dir.path().join("env.toml");
    std::fs::write(&env, format!("preset = \"pointmaze-medium\"\nmodel_file = \"{}\"\n", xml.display())).unwrap();
    std::fs::write(&run_file, good.replace("env = \"pointmaze-medium\"", &format!("env = \"{}\"", env.display()))).unwrap();
    let (ok, _, err) = up();
    assert!(!ok && err.contains("garbage.xml"), "{err}");

    std::fs::write(&run_file, good.replace("episode_steps = 60", "episode_steps = 3")).unwrap();
    let (ok, _, err) = up();
    assert!(!ok && err.contains("shorter than one K*H"), "{err}");
    // Nothing was started: no process table, no logs.
    assert!(!dir.path().join("run/processes.json").exists());
}

/// A resumed run whose replay files were deleted says so in the learner's log instead of going
/// on silently with an empty buffer.
#[test]
fn deleted_replay_files_are_reported_on_resume() {
    let Setup { dir, run, run_file, .. } = setup("deleted");
    let mut up = start_up(dir.path(), &run_file, 300);
    wait_for(&run, 90, "a few episodes", |s| s["episodes"].as_u64() >= Some(4));
    // Its log, where no bar is drawn, has the bar's line in plain text, once the supervisor has
    // the learner's statistics (which `salt stats` may read first).
    let has_bar_line = |log: &str| log.lines().any(|l| l.contains(" episodes after 00:") && l.contains("steps/s | success"));
    let up_log = dir.path().join("up.log");
    let t0 = Instant::now();
    while !has_bar_line(&std::fs::read_to_string(&up_log).unwrap_or_default()) && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(100));
    }
    unsafe { libc::kill(up.0.id() as i32, libc::SIGTERM) };
    assert!(up.0.wait().unwrap().success());
    // The supervisor logged the run's progress, a row about every second.
    let rows = std::fs::read_to_string(dir.path().join("run/online_progress.jsonl")).unwrap();
    let last: Value = serde_json::from_str(rows.lines().last().expect("progress rows")).unwrap();
    assert!(last["episodes"].as_u64() > Some(0) && last["seconds"].as_f64() > Some(0.0), "{last}");
    let log = std::fs::read_to_string(&up_log).unwrap();
    assert!(has_bar_line(&log), "{log}");
    for f in ["replay.log", "replay.snapshot"] {
        let _ = std::fs::remove_file(dir.path().join("run").join(f));
    }
    let _up = start_up(dir.path(), &run_file, 300);
    wait_for(&run, 60, "the resumed learner", |s| s["learner_incarnation"] == 0);
    let log = std::fs::read_to_string(dir.path().join("run/logs/learner.log")).unwrap();
    assert!(log.contains("WARNING") && log.contains("collected episodes but the replay files"), "{log}");
}

#[test]
fn the_pipeline_benchmark_measures_the_real_pipeline() {
    // Bounded: 1 s of warm-up and 2 s measured per worker count, a tiny model, 2 CEM iterations.
    let (ok, out, err) = salt(&[
        "bench",
        "pipeline",
        "--workers",
        "1,2",
        "--env",
        "pointmaze-medium",
        "--preset",
        "tiny",
        "--iterations",
        "2",
        "--seconds",
        "2",
        "--warmup",
        "1",
        "--no-transfer",
        "--json",
    ]);
    assert!(ok, "{err}");
    let rows: Vec<Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.iter().map(|r| r["workers"].as_u64().unwrap()).collect::<Vec<_>>(), [1, 2], "{out}");
    for r in &rows {
        assert!(r["env_steps_per_s"].as_f64().unwrap() > 10.0, "{r}");
        assert!(r["planner_ms_per_request"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["sim_us_per_step"].as_f64().unwrap() > 0.0, "{r}");
    }
}

/// The run file with a `[bridge]` on a free loopback port, and a credentials file `secret`.
fn add_bridge(dir: &Path, run_file: &Path, secret: &str) -> String {
    use std::os::unix::fs::PermissionsExt;
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let credentials = dir.join(format!("{secret}.credentials"));
    std::fs::write(&credentials, format!("salt:{secret}\n")).unwrap();
    std::fs::set_permissions(&credentials, std::fs::Permissions::from_mode(0o600)).unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let text =
        std::fs::read_to_string(run_file).unwrap() + &format!("\n[bridge]\nlisten = \"{endpoint}\"\ncredentials = \"{}\"\n", credentials.display());
    std::fs::write(run_file, text).unwrap();
    endpoint
}

/// Two "hosts" on this machine (two iceoryx2 domains that share nothing), joined only by the
/// bridges of a real run over Zenoh on 127.0.0.1: `salt up` with a `[bridge]` on one, `salt
/// attach-worker --connect` on the other. The remote worker's chunks are stored and its weights
/// advance. SIGKILL of either bridge (restarted by its supervisor) and a 30 s partition (the remote
/// bridge held by SIGSTOP) lose nothing: after a clean stop, the learner has stored exactly the
/// chunks the remote worker sent, each once. A binary other than the main host's is refused.
#[test]
fn a_remote_hosts_worker_loses_no_chunk_across_bridge_kills_and_a_partition() {
    let Setup { dir, run, run_file, .. } = setup("hosts");
    let pid = std::process::id();
    let (main_host, remote_host) = (format!("main{pid}"), format!("remote{pid}"));
    let (main, remote) = (Some(main_host.as_str()), Some(remote_host.as_str()));
    let text = std::fs::read_to_string(&run_file).unwrap().replace("workers = 2", "workers = 1");
    std::fs::write(&run_file, text).unwrap();
    let endpoint = add_bridge(dir.path(), &run_file, "s3cret");
    // The remote host's copy of the run file: its own run folder.
    let remote_dir = dir.path().join("remote-host");
    std::fs::create_dir_all(&remote_dir).unwrap();
    let remote_file = remote_dir.join("run.toml");
    let text = std::fs::read_to_string(&run_file).unwrap();
    std::fs::write(&remote_file, text.replace(&dir.path().join("run").display().to_string(), &remote_dir.join("run").display().to_string())).unwrap();

    let mut up = start_in(main, dir.path(), "up.log", &["up", "--config", run_file.to_str().unwrap(), "--episodes", "0", "--seconds", "400"]);
    wait_for_in(main, &run, 90, "chunks from the main host's worker", |s| worker(s, 0).is_some());
    // Another build of salt (here: the same file with a byte added) is refused by the main host.
    let other = dir.path().join("salt-other");
    let mut bytes = std::fs::read(env!("CARGO_BIN_EXE_salt")).unwrap();
    bytes.push(0);
    std::fs::write(&other, bytes).unwrap();
    std::fs::set_permissions(&other, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let out = Command::new(&other)
        .args(["attach-worker", "--run", &run, "--connect", &endpoint, "--config", remote_file.to_str().unwrap(), "--seconds", "5"])
        .env("SALT_IPC_DOMAIN", &remote_host)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("another salt binary"), "{err}");

    let mut attached = start_in(
        remote,
        dir.path(),
        "attach.log",
        &["attach-worker", "--run", &run, "--connect", &endpoint, "--config", remote_file.to_str().unwrap(), "--workers", "1", "--seconds", "300"],
    );
    let remote_chunks = |s: &Value| worker(s, 1).and_then(|w| w["chunks"].as_u64()).unwrap_or(0);
    // (The bridge's counters reach `salt stats` within about two seconds.)
    let s = wait_for_in(main, &run, 90, "chunks and weights at the remote worker, counted by the bridge", |s| {
        worker(s, 1).is_some_and(|w| w["chunks"].as_u64() > Some(0) && w["worker_weights_version"].as_u64() >= Some(2))
            && s["bridge"]["chunks"].as_u64() > Some(0)
    });
    let host = worker(&s, 1).unwrap()["host"].as_str().unwrap().to_string();
    assert!(host.ends_with(&remote_host), "stats name the remote worker's host: {s}");
    assert_eq!(worker(&s, 0).unwrap()["host"], "main", "{s}");
    assert!(s["bridge"]["attaches"] == 1 && s["bridge"]["attaches_refused"] == 1, "{s}");

    // Either bridge dies: its supervisor restarts it, and the remote worker's chunks flow again.
    for (host_dir, domain) in [(dir.path().to_path_buf(), main), (remote_dir.clone(), remote)] {
        let before = remote_chunks(&stats_in(main, &run).unwrap());
        let took = kill_and_await_restart(&host_dir, "bridge");
        assert!(took < Duration::from_secs(5), "bridge restart in {domain:?} took {took:?}");
        wait_for_in(main, &run, 60, "remote chunks after a bridge restart", |s| remote_chunks(s) > before + 10);
    }

    // A partition: the remote bridge stopped for 30 s. The worker waits; then everything resumes.
    let (bridge_pid, _) = process(&remote_dir, "bridge");
    assert_eq!(unsafe { libc::kill(bridge_pid, libc::SIGSTOP) }, 0);
    std::thread::sleep(Duration::from_secs(30));
    let during = remote_chunks(&stats_in(main, &run).unwrap());
    assert_eq!(unsafe { libc::kill(bridge_pid, libc::SIGCONT) }, 0);
    wait_for_in(main, &run, 90, "remote chunks after the partition", |s| remote_chunks(s) > during + 10);

    // A clean stop of the remote host: its worker waits for its last acknowledgements.
    unsafe { libc::kill(attached.0.id() as i32, libc::SIGTERM) };
    let status = attached.0.wait().unwrap();
    let log = std::fs::read_to_string(dir.path().join("attach.log")).unwrap();
    assert!(status.success(), "attach-worker exited with {status}: {log}");
    // Its log (no terminal) says how far this host's part is, as `salt up`'s does.
    assert!(log.lines().any(|l| l.starts_with("after 00:") && l.contains("steps/s |") && l.contains("bridge:")), "{log}");
    let worker_log = std::fs::read_to_string(remote_dir.join("run/logs/worker-1.log")).unwrap();
    let line = worker_log.lines().rfind(|l| l.contains("stopped after")).unwrap_or_else(|| panic!("{worker_log}"));
    assert!(line.contains(" 0 unacknowledged;"), "{line}");
    let sent: u64 = line.split(" chunks sent").next().and_then(|h| h.rsplit(' ').next()).and_then(|n| n.parse().ok()).unwrap();
    let s = stats_in(main, &run).unwrap();
    assert_eq!(remote_chunks(&s), sent, "the learner stored each chunk the remote worker sent exactly once: {line}\n{s}");
    let bridge_log = std::fs::read_to_string(remote_dir.join("run/logs/bridge.log")).unwrap();
    assert!(bridge_log.contains("bridge[1]"), "the remote bridge's second incarnation ran: {bridge_log}");
    unsafe { libc::kill(up.0.id() as i32, libc::SIGTERM) };
    assert!(up.0.wait().unwrap().success(), "{}", std::fs::read_to_string(dir.path().join("up.log")).unwrap());
}

#[test]
fn the_remote_benchmark_measures_local_and_bridged_workers() {
    // Bounded: 1 s of warm-up and 2 s measured per mode, a tiny model, 2 CEM iterations.
    let (ok, out, err) = salt(&[
        "bench",
        "pipeline",
        "--remote",
        "--workers",
        "1",
        "--env",
        "pointmaze-medium",
        "--preset",
        "tiny",
        "--iterations",
        "2",
        "--seconds",
        "2",
        "--warmup",
        "1",
        "--json",
    ]);
    assert!(ok, "{err}");
    let rows: Vec<Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.iter().map(|r| r["mode"].as_str().unwrap()).collect::<Vec<_>>(), ["local", "bridged"], "{out}");
    for r in &rows {
        for key in ["env_steps_per_s", "skill_rtt_us", "chunks_per_s"] {
            assert!(r[key].as_f64().is_some_and(|v| v > 0.0), "{key}: {r}");
        }
    }
    assert!(rows[0].get("bridge_cpu_fraction").is_none(), "{}", rows[0]);
    let cpu = rows[1]["bridge_cpu_fraction"].as_f64().unwrap();
    assert!(cpu > 0.0 && cpu < 2.0, "two bridges use between none and both cores: {}", rows[1]);
}

/// Two runs with different names on one run folder: the second is refused before it starts
/// anything, naming the folder's lock and the first run's pid, and the first runs on; once the
/// first has stopped, the folder can be used again.
#[test]
fn a_second_run_on_the_same_folder_is_refused() {
    let Setup { dir, run, run_file, .. } = setup("shared-dir");
    let mut up = start_up(dir.path(), &run_file, 300);
    wait_for(&run, 90, "the first run", |s| s["episodes"].as_u64() >= Some(1));
    let other = format!("{run}-other");
    let text = std::fs::read_to_string(&run_file).unwrap().replace(&format!("name = \"{run}\""), &format!("name = \"{other}\""));
    let other_file = dir.path().join("other.toml");
    std::fs::write(&other_file, text).unwrap();
    let (ok, _, err) = salt(&["up", "--config", other_file.to_str().unwrap(), "--episodes", "0", "--seconds", "5"]);
    assert!(!ok && err.contains("run.lock") && err.contains(&format!("pid {}", up.0.id())), "{err}");
    assert!(stats(&run).is_some(), "the first run is still up");
    unsafe { libc::kill(up.0.id() as i32, libc::SIGTERM) };
    assert!(up.0.wait().unwrap().success());
    let (ok, _, err) = salt(&["up", "--config", other_file.to_str().unwrap(), "--episodes", "0", "--seconds", "3"]);
    assert!(ok, "the folder is free once the first run has stopped: {err}");
}
