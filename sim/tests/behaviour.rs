//! The neural behaviour policy: DAgger lowers the imitation error on the policy's own states, the
//! shipped policy walks the maze, and datasets name the policy that made them.

use salt_sim::collect::{generate, DatasetKind, GenerateOptions};
use salt_sim::controller::dagger::{self, DaggerOptions};
use salt_sim::controller::neural::NeuralPolicy;
use salt_sim::controller::{evaluate, Behaviour};
use salt_sim::{EnvConfig, EnvModel};
use std::path::Path;

const SHIPPED: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/ant-behaviour.safetensors");

#[test]
fn dagger_iterations_lower_the_held_out_action_error() {
    let mut cfg = EnvConfig::preset("antmaze-umaze").unwrap();
    cfg.max_episode_steps = 300;
    let model = EnvModel::new(cfg).unwrap();
    let opts = DaggerOptions {
        iterations: 3,
        episodes_per_iteration: 20,
        episode_steps: 150,
        train_steps: 300,
        batch: 128,
        lr: 1e-3,
        hidden: vec![64, 64],
        action_noise: 0.1,
        eval_trials: 2,
        seed: 4,
    };
    let mut seen = 0;
    let (policy, reports) = dagger::train(std::slice::from_ref(&model), &opts, |_| seen += 1).unwrap();
    assert_eq!((seen, reports.len()), (3, 3));
    // Each iteration's rollouts add states; beta halves after the expert-only first one.
    assert_eq!(reports.iter().map(|r| r.beta).collect::<Vec<_>>(), vec![1.0, 0.5, 0.25]);
    assert!(reports.windows(2).all(|w| w[1].aggregate_states > w[0].aggregate_states));
    let (first, last) = (reports[0].heldout_mse, reports[2].heldout_mse);
    assert!(first.is_finite() && last < first, "held-out action error should fall: {first} -> {last}");
    assert!(policy.info["iterations"].contains("heldout_mse"));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pi.safetensors");
    policy.save(&path).unwrap();
    let back = NeuralPolicy::load(&path).unwrap();
    assert_eq!(back.params, policy.params);
    // The point mass has no neural policy.
    let point = EnvModel::new(EnvConfig::preset("pointmaze-umaze").unwrap()).unwrap();
    let e = Behaviour::choose(None, Some(&path), &point).unwrap_err().to_string();
    assert!(e.contains("pi.safetensors") && e.contains("ant"), "{e}");
}

#[test]
fn the_shipped_behaviour_policy_reaches_the_goal_and_names_itself_in_datasets() {
    let model = EnvModel::new(EnvConfig::preset("antmaze-umaze").unwrap()).unwrap();
    let behaviour = Behaviour::choose(None, Some(Path::new(SHIPPED)), &model).unwrap();
    let Behaviour::Neural(p) = &behaviour else { panic!("a neural policy") };
    assert_eq!((p.cfg.obs_dim, p.cfg.act_dim), (29, 8));
    assert_eq!(p.layout.len(), p.params.len());
    let results = evaluate(&model, &behaviour, 4, 1000).unwrap();
    assert!(results.iter().all(|r| r.success), "{results:?}");
    let mut small = EnvConfig::preset("antmaze-umaze").unwrap();
    small.max_episode_steps = 50;
    let small = EnvModel::new(small).unwrap();
    let opts = GenerateOptions { kind: DatasetKind::Diverse, episodes: 2, workers: 2, seed: 0, action_noise: 0.1, behaviour: behaviour.clone() };
    let (ds, report) = generate(&small, &opts, |_| {}).unwrap();
    assert_eq!(report.transitions, 100);
    assert_eq!(ds.metadata("behaviour_sha256"), Some(p.sha256.as_str()));
    assert!(ds.metadata("behaviour").unwrap().starts_with("neural MLP 256x256"), "{:?}", ds.metadata);
    let scripted = GenerateOptions { behaviour: Behaviour::Scripted, ..opts };
    let (ds, _) = generate(&small, &scripted, |_| {}).unwrap();
    assert_eq!((ds.metadata("behaviour"), ds.metadata("behaviour_sha256")), (Some("scripted ant gait"), None));
}

#[test]
fn the_built_in_policy_is_the_shipped_file_and_defaults_follow_the_robot() {
    use salt_sim::controller::{BehaviourKind, DEFAULT_ANT_BEHAVIOUR};
    let built_in = NeuralPolicy::shipped().unwrap();
    let file = NeuralPolicy::load(Path::new(SHIPPED)).unwrap();
    assert_eq!((built_in.sha256.clone(), built_in.params.clone()), (file.sha256, file.params));
    let ant = EnvModel::new(EnvConfig::preset("antmaze-medium").unwrap()).unwrap();
    let point = EnvModel::new(EnvConfig::preset("pointmaze-medium").unwrap()).unwrap();
    let chosen = Behaviour::choose(None, None, &ant).unwrap();
    assert_eq!(matches!(chosen, Behaviour::Neural(_)), DEFAULT_ANT_BEHAVIOUR == BehaviourKind::Neural);
    assert!(matches!(Behaviour::choose(None, None, &point).unwrap(), Behaviour::Scripted));
    assert!(matches!(Behaviour::choose(Some(BehaviourKind::Scripted), None, &ant).unwrap(), Behaviour::Scripted));
    let e = Behaviour::choose(Some(BehaviourKind::Neural), None, &point).unwrap_err().to_string();
    assert!(e.contains("built-in") && e.contains("ant"), "{e}");
    assert!("gait".parse::<BehaviourKind>().is_err());
}
