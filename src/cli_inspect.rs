//! `salt inspect`: what a trained checkpoint knows (see `salt_shared::salt::diagnose`).

use anyhow::{bail, Result};
use clap::Args;
use salt_shared::dataset::Dataset;
use salt_shared::salt::diagnose::diagnose;
use salt_shared::salt::{Checkpoint, SaltModel, Windows};
use std::path::PathBuf;

#[derive(Args)]
pub struct InspectArgs {
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The dataset the checkpoint was trained on (its validation episodes are measured).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Most validation windows to measure.
    #[arg(long, default_value_t = 1024)]
    pub windows: usize,
    #[arg(long)]
    pub json: bool,
}

pub fn inspect_cmd(a: InspectArgs) -> Result<()> {
    let ck = Checkpoint::load(&a.checkpoint)?;
    let (ds, _) = Dataset::read(&a.dataset)?;
    let src = a.dataset.display().to_string();
    let m = &ck.config.model;
    if (ds.obs_dim, ds.act_dim) != (m.obs_dim, m.act_dim) {
        bail!("{src}: observations/actions have {}/{} dims but checkpoint {} was trained on {}/{}", ds.obs_dim, ds.act_dim, a.checkpoint.display(), m.obs_dim, m.act_dim);
    }
    let tc = &ck.config.train;
    let windows = Windows::cut(&ds, m, tc.window_stride, tc.val_fraction, tc.seed, &src)?;
    let model = SaltModel::new(m);
    let d = diagnose(&model, &ck.params, &ck.norm, &ds, &windows, a.windows).map_err(|e| e.context(format!("{src}: validation split")))?;
    if a.json {
        println!("{}", serde_json::to_string(&d)?);
        return Ok(());
    }
    let list = |v: &[f64]| v.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>().join(" ");
    println!("{} on {} held-out windows of {src}", a.checkpoint.display(), d.windows);
    println!("position from the boundary state (linear probe R^2, k = 0..K):  {}", list(&d.position_r2));
    println!("position from imagined states (dynamics from S_0, same probe):  {}", list(&d.imagined_position_r2));
    println!("score model R^2, posterior states and skills:                 {:.3}", d.score_r2_posterior);
    println!("score model R^2, imagined states (as in planning):            {:.3} (mean abs error {:.2} m)", d.score_r2_imagined, d.score_mae_imagined_m);
    Ok(())
}
