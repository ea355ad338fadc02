//! `salt splice`: a checkpoint with some networks taken from another one, to ask which network a
//! change of weights (online finetuning, a longer run) matters in.

use anyhow::{Context, Result};
use clap::Args;
use salt_shared::salt::Checkpoint;
use std::path::PathBuf;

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
