//! `salt inspect`: what a trained checkpoint knows (see `salt_shared::salt::diagnose`).

use anyhow::Result;
use clap::Args;
use salt_planner::inspect::{inspect, InspectOptions};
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
pub fn inspect_cmd(a: InspectArgs) -> Result<()> {
    let opts = InspectOptions { windows: a.windows, env: a.env.as_deref(), replay_windows: a.replay_windows };
    let r = inspect(&a.checkpoint, &a.dataset, &opts)?;
    let (d, replay, src) = (&r.diagnosis, &r.skill_replay, a.dataset.display());
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    let list = |v: &[f64]| v.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>().join(" ");
    println!("{} on {} held-out windows of {src}", a.checkpoint.display(), d.windows);
    println!("position from the boundary state (linear probe R^2, k = 0..K):  {}", list(&d.position_r2));
    println!("position from imagined states (dynamics from S_0, same probe):  {}", list(&d.imagined_position_r2));
    println!("position from the skills z_k (linear probe R^2, pooled over k): {:.3}", d.skill_position_r2);
    println!(
        "skill signal to noise (variance of posterior means across segments / posterior variance, mean over dims): {:.3}",
        d.skill_signal_to_noise
    );
    println!("position as the segment decoder reconstructs it (R^2):         {:.3}", d.decoded_position_r2);
    println!("score model R^2, posterior states and skills:                 {:.3}", d.score_r2_posterior);
    println!(
        "score model R^2, imagined states (as in planning):            {:.3} (mean abs error {:.2} m)",
        d.score_r2_imagined, d.score_mae_imagined_m
    );
    println!(
        "the data's skills in the prior's whitened space (RMS of (z - mu(S)) / sigma(S); prior draws: 1): {:.3}, 90% of its squares in {} dimensions",
        d.skill_prior_eps_rms, d.skill_prior_eps_dims_90
    );
    println!("  the same for skills drawn from the posteriors, as training sees them:                  {:.3}", d.skill_prior_draw_eps_rms);
    println!(
        "score model's predicted gain over the data's skill from the same state: a prior draw {:+.2} m, the prior's mean {:+.2} m",
        d.score_gain_prior_draw_m, d.score_gain_prior_mean_m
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
            println!("  distance the policy moved with the posterior skills (m):     {}", list(&r.policy_displacement_m));
            println!("  distance the policy moved with skills drawn from the prior (m): {}", list(&r.prior_draw_displacement_m));
            println!(
                "  score model's error on the distance to the goal after segment 1: {:.2} m with the posterior skill, {:.2} m with the prior draw",
                r.score_error_posterior_m, r.score_error_prior_draw_m
            );
        }
        None => println!("skill replay: skipped (no environment; pass --env)"),
    }
    Ok(())
}
