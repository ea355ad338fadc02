//! The other side of a paired benchmark: a PyTorch script kept alive in a child process that
//! times one round per request, so `salt bench` can alternate its own rounds with PyTorch's on
//! the same state of a noisy machine.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

pub struct PairedScript {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl PairedScript {
    /// Start `python script args... --serve` and wait for its `{"ready": true}` line; None when
    /// python or torch is missing or the script fails (the benchmark then runs alone).
    pub fn start(python: &str, script: &str, args: &[String]) -> Option<Self> {
        let mut child = Command::new(python).arg(script).args(args).arg("--serve").stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().ok()?;
        let stdin = child.stdin.take()?;
        let stdout = BufReader::new(child.stdout.take()?);
        let mut s = PairedScript { child, stdin, stdout };
        match s.read_line() {
            Some(v) if v["ready"].as_bool() == Some(true) => Some(s),
            _ => None,
        }
    }

    /// Ask for one round and read its reply.
    pub fn round(&mut self) -> Option<serde_json::Value> {
        writeln!(self.stdin).ok()?;
        self.stdin.flush().ok()?;
        self.read_line()
    }

    fn read_line(&mut self) -> Option<serde_json::Value> {
        let mut line = String::new();
        match self.stdout.read_line(&mut line) {
            Ok(n) if n > 0 => serde_json::from_str(&line).ok(),
            _ => None,
        }
    }
}

impl Drop for PairedScript {
    fn drop(&mut self) {
        // Closing stdin ends the script's request loop; kill in case it is stuck.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
