//! `salt inspect`: what a trained checkpoint knows (see `salt_shared::salt::diagnose`).

use anyhow::{bail, Context, Result};
use clap::Args;
use salt_planner::replay::replay_skills;
use salt_planner::Agent;
use salt_shared::dataset::Dataset;
use salt_shared::salt::diagnose::diagnose;
use salt_shared::salt::{Checkpoint, SaltModel, Windows};
use salt_sim::{EnvConfig, EnvModel};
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
    /// Environment for the skill replay (default: the one the dataset records; `none` skips it).
    #[arg(long)]
    pub env: Option<String>,
    /// Most validation windows replayed in the simulator.
    #[arg(long, default_value_t = 256)]
    pub replay_windows: usize,
    #[arg(long)]
    pub json: bool,
}

/// The environment a dataset was generated in, from its metadata, unless `--env` names one.
fn replay_env(flag: Option<&str>, ds: &Dataset, src: &str) -> Result<Option<EnvConfig>> {
    match flag {
        Some("none") => Ok(None),
        Some(name) => EnvConfig::resolve(name).map(Some),
        None => match (ds.metadata.get("env_config"), ds.metadata.get("env")) {
            (Some(json), _) => serde_json::from_str(json).map(Some).with_context(|| format!("{src}: invalid 'env_config' attribute")),
            (None, Some(name)) => EnvConfig::resolve(name).map(Some),
            (None, None) => Ok(None),
        },
    }
}

pub fn inspect_cmd(a: InspectArgs) -> Result<()> {
    let ck = Checkpoint::load(&a.checkpoint)?;
    let (ds, _) = Dataset::read(&a.dataset)?;
    let src = a.dataset.display().to_string();
    let m = &ck.config.model;
    if (ds.obs_dim, ds.act_dim) != (m.obs_dim, m.act_dim) {
        bail!(
            "{src}: observations/actions have {}/{} dims but checkpoint {} was trained on {}/{}",
            ds.obs_dim,
            ds.act_dim,
            a.checkpoint.display(),
            m.obs_dim,
            m.act_dim
        );
    }
    let tc = &ck.config.train;
    let windows = Windows::cut(&ds, m, tc.window_stride, tc.val_fraction, tc.seed, &src)?;
    let model = SaltModel::new(m);
    let d = diagnose(&model, &ck.params, &ck.norm, &ds, &windows, a.windows).map_err(|e| e.context(format!("{src}: validation split")))?;
    let replay = match replay_env(a.env.as_deref(), &ds, &src)? {
        Some(env) => {
            env.check_model_dims(m.obs_dim, m.act_dim, &a.checkpoint.display().to_string())?;
            let mut agent = Agent::new(ck, 0)?;
            let env = EnvModel::new(env)?;
            let behaviour = salt_sim::controller::Behaviour::of_dataset(&ds, &env);
            Some(
                replay_skills(&mut agent, &env, &ds, &windows, a.replay_windows, behaviour.as_ref())
                    .map_err(|e| e.context(format!("{src}: skill replay")))?,
            )
        }
        None => None,
    };
    if a.json {
        let mut v = serde_json::to_value(&d)?;
        v["skill_replay"] = serde_json::to_value(&replay)?;
        println!("{v}");
        return Ok(());
    }
    let list = |v: &[f64]| v.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>().join(" ");
    println!("{} on {} held-out windows of {src}", a.checkpoint.display(), d.windows);
    println!("position from the boundary state (linear probe R^2, k = 0..K):  {}", list(&d.position_r2));
    println!("position from imagined states (dynamics from S_0, same probe):  {}", list(&d.imagined_position_r2));
    println!("position from the skills z_k (linear probe R^2, pooled over k): {:.3}", d.skill_position_r2);
    println!("position as the segment decoder reconstructs it (R^2):         {:.3}", d.decoded_position_r2);
    println!("score model R^2, posterior states and skills:                 {:.3}", d.score_r2_posterior);
    println!(
        "score model R^2, imagined states (as in planning):            {:.3} (mean abs error {:.2} m)",
        d.score_r2_imagined, d.score_mae_imagined_m
    );
    match replay {
        Some(r) => {
            let list = |v: &[f64]| v.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>().join(" ");
            println!("skill replay in the simulator, {} windows, at the end of segment k = 1..K:", r.windows);
            println!("  distance the data moved (m):                                {}", list(&r.data_displacement_m));
            println!("  policy with the posterior skills, off the data by (m):      {}", list(&r.policy_error_m));
            println!("  recorded actions replayed, off the data by (m):             {}", list(&r.replay_error_m));
            if let (Some(e), Some(b)) = (&r.behaviour_error_m, &r.behaviour) {
                println!("  the data's behaviour ({b}), noise-free, off by (m): {}", list(e));
            }
            println!("  direction cosine, policy vs data over the window:           {:.3}", r.direction_cosine);
        }
        None => println!("skill replay: skipped (no environment; pass --env)"),
    }
    Ok(())
}
