//! The other side of a paired benchmark: a PyTorch script kept alive in a child process that
//! times one round per request, so `salt bench` can alternate its own rounds with PyTorch's on
//! the same state of a noisy machine.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver};
use std::time::Duration;

/// Longest wait for the script's start (importing torch, warm-up) or for one round; past it the
/// script is taken as hung, killed, and the benchmark goes on alone.
const REPLY_TIMEOUT: Duration = Duration::from_secs(300);

pub struct PairedScript {
    child: Child,
    stdin: ChildStdin,
    /// Lines of the script's stdout, read on their own thread so that a wait can time out.
    lines: Receiver<String>,
    timeout: Duration,
    /// Set once a reply timed out and the script was killed: later rounds fail at once (a
    /// grandchild of the script may still hold its pipes open, so they would wait otherwise).
    gone: bool,
}

impl PairedScript {
    /// Start `python script args... --serve` and wait for its `{"ready": true}` line; None when
    /// python or torch is missing or the script fails (the benchmark then runs alone).
    pub fn start(python: &str, script: &str, args: &[String]) -> Option<Self> {
        Self::start_with_timeout(python, script, args, REPLY_TIMEOUT)
    }

    fn start_with_timeout(python: &str, script: &str, args: &[String], timeout: Duration) -> Option<Self> {
        let mut child = Command::new(python)
            .arg(script)
            .args(args)
            .arg("--serve")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .ok()?;
        let stdin = child.stdin.take()?;
        let stdout = BufReader::new(child.stdout.take()?);
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in stdout.lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut s = PairedScript { child, stdin, lines, timeout, gone: false };
        match s.reply() {
            Some(v) if v["ready"].as_bool() == Some(true) => Some(s),
            _ => None,
        }
    }

    /// Ask for one round and read its reply (None if the script died, hung or answered garbage).
    pub fn round(&mut self) -> Option<serde_json::Value> {
        if self.gone {
            return None;
        }
        writeln!(self.stdin).ok()?;
        self.stdin.flush().ok()?;
        self.reply()
    }

    fn reply(&mut self) -> Option<serde_json::Value> {
        match self.lines.recv_timeout(self.timeout) {
            Ok(line) => serde_json::from_str(&line).ok(),
            Err(_) => {
                // Dead or hung: make sure it is gone, so later rounds fail at once.
                let _ = self.child.kill();
                self.gone = true;
                None
            }
        }
    }
}

impl Drop for PairedScript {
    fn drop(&mut self) {
        // The request loop would end with stdin; kill in case the script is stuck.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    /// A fake benchmark script, run by `/bin/sh` in place of python. It is not executed itself:
    /// exec'ing a file just written races with the fork of a test running beside it, whose
    /// child briefly holds the file open for writing (ETXTBSY).
    fn script(dir: &std::path::Path, body: &str) -> String {
        let p = dir.join("fake-bench.sh");
        std::fs::write(&p, format!("{body}\n")).unwrap();
        p.to_str().unwrap().to_string()
    }

    #[test]
    fn a_hung_script_times_out_and_later_rounds_fail_at_once() {
        let dir = tempfile::tempdir().unwrap();
        // Ready, one good round, then it hangs.
        let body = script(dir.path(), "echo '{\"ready\": true}'\nread line; echo '{\"ms\": 2.5}'\nsleep 60");
        let mut s = PairedScript::start_with_timeout("/bin/sh", &body, &[], Duration::from_millis(1000)).expect("started");
        assert_eq!(s.round().unwrap()["ms"].as_f64(), Some(2.5));
        let t = Instant::now();
        assert!(s.round().is_none(), "a hung round gives nothing");
        assert!(t.elapsed() < Duration::from_secs(5), "waited {:?}", t.elapsed());
        let t = Instant::now();
        assert!(s.round().is_none());
        assert!(t.elapsed() < Duration::from_secs(1), "a killed script is not waited for again");
    }

    #[test]
    fn a_script_that_never_gets_ready_is_not_started() {
        let dir = tempfile::tempdir().unwrap();
        let body = script(dir.path(), "echo 'Traceback: no module named torch' >&2; exit 1");
        assert!(PairedScript::start_with_timeout("/bin/sh", &body, &[], Duration::from_secs(5)).is_none());
        assert!(PairedScript::start_with_timeout("/nonexistent/python", "x.py", &[], Duration::from_secs(5)).is_none());
    }
}
