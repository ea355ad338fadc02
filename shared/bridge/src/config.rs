//! The run file's `[bridge]` section and the Zenoh configuration a bridge runs with: where the
//! main host's bridge listens (loopback unless the run file says otherwise), and the credentials
//! every peer must present (Zenoh's user/password authentication, the secret in a file of mode
//! 0600 that the run file names, never on a command line).

use crate::link::Side;
use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeSection {
    /// Where the main host's bridge listens, as a Zenoh endpoint (`tcp/ADDR:PORT`).
    #[serde(default = "loopback")]
    pub listen: String,
    /// A file of mode 0600 holding one line `user:password`: the main host's bridge accepts
    /// only peers that present it, and a remote bridge presents it.
    pub credentials: PathBuf,
    /// How long a skill request may wait for the main host's answer (seconds).
    #[serde(default = "skill_timeout_s")]
    pub skill_timeout_s: f64,
    /// The main host sends the remote hosts at most one weights version per this many seconds
    /// (the paper model's weights are 28 MB; on one host every version is shared for free).
    #[serde(default = "weights_every_s")]
    pub weights_every_s: f64,
}

fn loopback() -> String {
    "tcp/127.0.0.1:7447".into()
}
fn skill_timeout_s() -> f64 {
    5.0
}
fn weights_every_s() -> f64 {
    1.0
}

/// A Zenoh endpoint this project accepts: TCP to a host and port.
pub fn check_endpoint(e: &str, what: &str) -> Result<()> {
    let Some(addr) = e.strip_prefix("tcp/") else {
        bail!("{what} = \"{e}\" must be a TCP endpoint, tcp/HOST:PORT");
    };
    match addr.rsplit_once(':') {
        Some((host, port)) if !host.is_empty() && port.parse::<u16>().is_ok_and(|p| p > 0) => Ok(()),
        _ => bail!("{what} = \"{e}\" must be tcp/HOST:PORT with a port of 1 to 65535"),
    }
}

/// The user and password of a credentials file, refused unless only its owner can read it.
pub fn read_credentials(path: &Path) -> Result<(String, String)> {
    let meta = std::fs::metadata(path).with_context(|| format!("cannot read the bridge credentials {}", path.display()))?;
    if !meta.is_file() {
        bail!("bridge credentials {}: not a file", path.display());
    }
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        bail!("bridge credentials {}: mode {mode:o} lets others read the secret; chmod 600 it", path.display());
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read the bridge credentials {}", path.display()))?;
    let line = text.trim_end_matches('\n');
    match line.split_once(':') {
        Some((user, password))
            if !user.is_empty() && !password.is_empty() && !line.contains('\n') && !line.chars().any(|c| c.is_whitespace() || c.is_control()) =>
        {
            Ok((user.to_string(), password.to_string()))
        }
        _ => bail!("bridge credentials {}: must hold one line user:password (no spaces)", path.display()),
    }
}

impl BridgeSection {
    pub fn validate(&self, src: &str) -> Result<()> {
        check_endpoint(&self.listen, &format!("{src}: [bridge] listen"))?;
        read_credentials(&self.credentials).with_context(|| format!("{src}: [bridge] credentials"))?;
        if !(self.skill_timeout_s.is_finite() && self.skill_timeout_s > 0.0 && self.skill_timeout_s <= 600.0) {
            bail!("{src}: [bridge] skill_timeout_s must be in (0, 600] seconds, got {}", self.skill_timeout_s);
        }
        if !(self.weights_every_s.is_finite() && (0.0..=3600.0).contains(&self.weights_every_s)) {
            bail!("{src}: [bridge] weights_every_s must be in [0, 3600] seconds, got {}", self.weights_every_s);
        }
        Ok(())
    }

    /// The Zenoh configuration of a bridge: the main host's listens on `listen`, a remote one
    /// connects to `connect`. Neither scouts: peers are only those named here.
    pub fn zenoh_config(&self, side: Side, connect: Option<&str>) -> Result<zenoh::Config> {
        let (user, password) = read_credentials(&self.credentials)?;
        // Zenoh's configuration takes JSON5 values: strings as JSON string literals.
        let json = |v: &str| serde_json::Value::from(v).to_string();
        let mut c = zenoh::Config::default();
        let mut set = |key: &str, value: String| c.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("Zenoh configuration {key}: {e}"));
        set("mode", json("peer"))?;
        set("scouting/multicast/enabled", "false".into())?;
        set("scouting/gossip/enabled", "false".into())?;
        set("transport/auth/usrpwd/user", json(&user))?;
        set("transport/auth/usrpwd/password", json(&password))?;
        match side {
            Side::Main => {
                set("listen/endpoints", format!("[{}]", json(&self.listen)))?;
                set("connect/endpoints", "[]".into())?;
                set("transport/auth/usrpwd/dictionary_file", json(&self.credentials.display().to_string()))?;
            }
            Side::Remote => {
                let to = connect.ok_or_else(|| anyhow::anyhow!("a remote bridge needs the main host's endpoint (--connect)"))?;
                check_endpoint(to, "--connect")?;
                set("listen/endpoints", "[]".into())?;
                set("connect/endpoints", format!("[{}]", json(to)))?;
            }
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn credentials(dir: &Path, text: &str, mode: u32) -> PathBuf {
        let p = dir.join("run.credentials");
        std::fs::write(&p, text).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
        p
    }

    #[test]
    fn credentials_must_be_private_and_well_formed() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(read_credentials(&credentials(dir.path(), "salt:s3cret\n", 0o600)).unwrap(), ("salt".into(), "s3cret".into()));
        for (text, mode, want) in [
            ("salt:s3cret\n", 0o644, "chmod 600"),
            ("salt:s3cret\n", 0o640, "chmod 600"),
            ("salt\n", 0o600, "one line user:password"),
            (":x\n", 0o600, "one line user:password"),
            ("a:b c\n", 0o600, "one line user:password"),
            ("a:b\nc:d\n", 0o600, "one line user:password"),
        ] {
            let e = format!("{:#}", read_credentials(&credentials(dir.path(), text, mode)).unwrap_err());
            assert!(e.contains(want) && e.contains("run.credentials"), "{text:?} {mode:o}: {e}");
        }
        assert!(format!("{:#}", read_credentials(&dir.path().join("none")).unwrap_err()).contains("cannot read"));
    }

    #[test]
    fn endpoints_are_tcp_host_and_port() {
        check_endpoint("tcp/127.0.0.1:7447", "listen").unwrap();
        check_endpoint("tcp/host.example:1", "listen").unwrap();
        for bad in ["udp/1.2.3.4:5", "tcp/:5", "tcp/1.2.3.4", "tcp/1.2.3.4:0", "tcp/1.2.3.4:70000", "127.0.0.1:7447"] {
            assert!(check_endpoint(bad, "listen").is_err(), "{bad}");
        }
    }

    #[test]
    fn the_section_defaults_to_loopback_and_checks_its_values() {
        let dir = tempfile::tempdir().unwrap();
        let cred = credentials(dir.path(), "salt:s3cret\n", 0o600);
        let s: BridgeSection = toml::from_str(&format!("credentials = \"{}\"", cred.display())).unwrap();
        assert_eq!(s.listen, "tcp/127.0.0.1:7447");
        s.validate("run.toml").unwrap();
        s.zenoh_config(Side::Main, None).unwrap();
        s.zenoh_config(Side::Remote, Some("tcp/10.0.0.2:7447")).unwrap();
        assert!(s.zenoh_config(Side::Remote, None).is_err());
        let bad = BridgeSection { skill_timeout_s: 0.0, ..s.clone() };
        assert!(bad.validate("run.toml").unwrap_err().to_string().contains("skill_timeout_s"));
        assert!(toml::from_str::<BridgeSection>("listen = \"tcp/1.2.3.4:5\"").is_err(), "credentials are required");
    }
}
