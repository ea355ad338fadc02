//! Checkpoint files as files: `salt probe splice` (some networks taken from another checkpoint, to ask
//! which network a change of weights matters in) and `salt export` (weights, normalisation and
//! training state without the Adam moments: a third of the size, for shipping a model or
//! carrying a long run to another machine).

use anyhow::{bail, Context, Result};
use clap::Args;
use salt_shared::salt::Checkpoint;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct SpliceArgs {
    /// The checkpoint that provides every network not named in --nets.
    #[arg(long)]
    pub base: PathBuf,
    /// The checkpoint that provides the networks named in --nets.
    #[arg(long)]
    pub donor: PathBuf,
    /// Comma-separated network names, e.g. `policy` or `skill_prior,dynamics`.
    #[arg(long, value_delimiter = ',', required = true)]
    pub nets: Vec<String>,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn splice_cmd(a: SpliceArgs) -> Result<()> {
    let mut ck = Checkpoint::load(&a.base)?;
    let donor = Checkpoint::load(&a.donor)?;
    let n = ck.splice_from(&donor, &a.nets).with_context(|| format!("cannot splice {} into {}", a.donor.display(), a.base.display()))?;
    ck.save(&a.out)?;
    println!("{}: {} from {} ({n} parameters), the rest from {}", a.out.display(), a.nets.join(", "), a.donor.display(), a.base.display());
    Ok(())
}

#[derive(Args)]
pub struct ExportArgs {
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Where the weights-only checkpoint goes (must differ from --checkpoint).
    #[arg(long)]
    pub out: PathBuf,
}

/// Refuse an `--out` that is the `--checkpoint` being read: `command` writes a second file, and
/// writing over the one it reads would lose it.
pub fn refuse_out_over_checkpoint(out: &Path, checkpoint: &Path, command: &str) -> Result<()> {
    if out.canonicalize().ok().is_some_and(|o| checkpoint.canonicalize().ok() == Some(o)) {
        bail!("--out {} is --checkpoint itself: {command} writes a second file", out.display());
    }
    Ok(())
}

/// `salt train --resume` of an exported file goes on from its epoch and step with fresh Adam
/// moments; `salt eval`, `inspect` and `up` read it as they read any checkpoint.
pub fn export_cmd(a: ExportArgs) -> Result<()> {
    refuse_out_over_checkpoint(&a.out, &a.checkpoint, "export")?;
    // What was written, read back: its size and hash name the exact file.
    let report = |what: String| -> Result<()> {
        let bytes = std::fs::read(&a.out).with_context(|| format!("cannot read back {}", a.out.display()))?;
        println!("{}: {what}, {:.1} MB, sha256 {}", a.out.display(), bytes.len() as f64 / 1e6, salt_shared::sha256_hex(&bytes));
        Ok(())
    };
    if salt_shared::oposm::checkpoint::is_oposm_file(&a.checkpoint)? {
        let ck = salt_shared::oposm::OposmCheckpoint::load(&a.checkpoint)?.weights_only();
        ck.save(&a.out)?;
        return report(format!("OPOSM, {} parameters and training state (step {})", ck.params.len(), ck.state.step));
    }
    let mut ck = Checkpoint::load(&a.checkpoint)?;
    ck.adam = None;
    ck.save(&a.out)?;
    report(format!("{} parameters, normalisation and training state (epoch {})", ck.params.len(), ck.state.epoch))
}
