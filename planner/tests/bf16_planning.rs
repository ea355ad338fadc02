//! The planner's optional bf16 products on AMX tiles or AVX512-BF16 (`salt eval --matmul bf16`,
//! `[planner] matmul = "bf16"`), and their refusal where the CPU has no tiles.

use salt_planner::cem::Objective;
use salt_planner::rollout::{RolloutTiles, SaltObjective};
use salt_shared::nn::params::packed_matrices;
use salt_shared::nn::testdata::randn;
use salt_shared::salt::{SaltConfig, SaltModel};

/// Whether /proc/cpuinfo lists either bf16 engine.
fn has_bf16_engine() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default().split_whitespace().any(|w| w == "amx_bf16" || w == "avx512_bf16")
}

/// The `small` preset: its 64-wide layers are the ones that go on tiles.
fn small_model() -> (SaltModel, Vec<f32>) {
    let mut cfg = SaltConfig::preset("small").unwrap().model;
    cfg.obs_dim = 29;
    cfg.act_dim = 8;
    let model = SaltModel::new(&cfg);
    let params = model.layout.init(5);
    (model, params)
}

#[test]
fn bf16_planning_is_refused_by_name_without_a_bf16_engine_and_accepted_with_one() {
    let (model, params) = small_model();
    match RolloutTiles::new(&model, &params) {
        Ok(_) => assert!(has_bf16_engine(), "tiles made on a CPU whose /proc/cpuinfo lists neither amx_bf16 nor avx512_bf16"),
        Err(e) => {
            assert!(!has_bf16_engine(), "/proc/cpuinfo lists a bf16 engine, yet: {e:#}");
            let e = format!("{e:#}");
            assert!(e.contains("bf16 planning") && e.contains("AMX-BF16") && e.contains("AVX512-BF16") && e.contains("f32"), "{e}");
        }
    }
}

/// The rollout's scores with bf16 products are not the f32 scores bit for bit (the tiles ran)
/// but lie within bf16's rounding of them.
#[test]
#[ignore = "needs AMX-BF16 or AVX512-BF16: .ci/run runs the bf16_engine_ tests where /proc/cpuinfo lists either"]
fn bf16_engine_rollout_scores_lie_within_rounding_of_the_f32_scores() {
    let (model, params) = small_model();
    let packed = packed_matrices(&model.layout, &params);
    let tiles = RolloutTiles::new(&model, &params).expect("this test needs AMX-BF16 or AVX512-BF16");
    let (sd, zd, horizon, pop, problems) = (model.cfg.state_dim, model.cfg.skill_dim, 10, 100, 3);
    let s0 = randn(problems * sd, 1, 1.0);
    let goals = randn(problems * 2, 2, 1.0);
    let eps = randn(problems * pop * horizon * zd, 3, 1.0);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let scores = |t: Option<&RolloutTiles>| {
        let mut obj = SaltObjective::new(&model, &params, &packed, t, s0.clone(), goals.clone(), horizon, &pool);
        let mut s = vec![0.0; problems * pop];
        obj.evaluate(&eps, pop, &mut s);
        s
    };
    let (f32_scores, bf16_scores) = (scores(None), scores(Some(&tiles)));
    assert_ne!(f32_scores, bf16_scores, "no product ran on the tiles");
    let spread = f32_scores.iter().map(|s| s.abs()).fold(0.0f32, f32::max);
    for (r, (a, b)) in f32_scores.iter().zip(&bf16_scores).enumerate() {
        assert!(b.is_finite() && (a - b).abs() <= 2e-2 * spread, "row {r}: f32 {a}, bf16 {b} (largest |score| {spread})");
    }
}
