//! `salt inspect`, apart from its command line: what a trained checkpoint knows, measured on
//! the held-out windows of its dataset (`salt_shared::salt::diagnose`), and the skill replay in
//! the simulator (`replay::replay_skills`).

use crate::replay::{replay_skills, SkillReplay};
use crate::Agent;
use anyhow::{bail, Context, Result};
use salt_shared::dataset::Dataset;
use salt_shared::salt::diagnose::{diagnose, Diagnosis};
use salt_shared::salt::{Checkpoint, SaltModel, Windows};
use salt_sim::{EnvConfig, EnvModel};
use std::path::Path;

/// What to measure.
pub struct InspectOptions<'a> {
    /// Most validation windows to measure.
    pub windows: usize,
    /// Environment for the skill replay (None: the one the dataset records; `none` skips it).
    pub env: Option<&'a str>,
    /// Most validation windows replayed in the simulator.
    pub replay_windows: usize,
}

/// The measurements, as `salt inspect --json` prints them.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Inspection {
    #[serde(flatten)]
    pub diagnosis: Diagnosis,
    pub skill_replay: Option<SkillReplay>,
}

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

pub fn inspect(checkpoint: &Path, dataset: &Path, o: &InspectOptions) -> Result<Inspection> {
    let ck = Checkpoint::load(checkpoint)?;
    let (ds, _) = Dataset::read(dataset)?;
    let src = dataset.display().to_string();
    let m = &ck.config.model;
    if (ds.obs_dim, ds.act_dim) != (m.obs_dim, m.act_dim) {
        bail!(
            "{src}: observations/actions have {}/{} dims but checkpoint {} was trained on {}/{}",
            ds.obs_dim,
            ds.act_dim,
            checkpoint.display(),
            m.obs_dim,
            m.act_dim
        );
    }
    let tc = &ck.config.train;
    let windows = Windows::cut(&ds, m, tc.window_stride, tc.val_fraction, tc.seed, &src)?;
    let model = SaltModel::new(m);
    let d = diagnose(&model, &ck.params, &ck.norm, &ds, &windows, o.windows).map_err(|e| e.context(format!("{src}: validation split")))?;
    let replay = match replay_env(o.env, &ds, &src)? {
        Some(env) => {
            env.check_model_dims(m.obs_dim, m.act_dim, &checkpoint.display().to_string())?;
            let mut agent = Agent::new(ck, 0)?;
            let env = EnvModel::new(env)?;
            let behaviour = salt_sim::controller::Behaviour::of_dataset(&ds, &env);
            Some(
                replay_skills(&mut agent, &env, &ds, &windows, o.replay_windows, behaviour.as_ref())
                    .map_err(|e| e.context(format!("{src}: skill replay")))?,
            )
        }
        None => None,
    };
    Ok(Inspection { diagnosis: d, skill_replay: replay })
}
