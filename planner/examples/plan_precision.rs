//! Do bf16 products change what CEM plans? For start states filtered from a dataset's
//! episodes and goals drawn from its positions, plan with f32 products, with bf16 products (the
//! same seeds) and with f32 products and other seeds, then score every final plan mean with the
//! f32 model. bf16 plans as well as f32 when the first gap is no larger than the second (seed
//! noise).
//!
//!   cargo run --release -p salt-planner --example plan_precision -- CHECKPOINT DATASET [PROBLEMS] [ITERATIONS]
use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use salt_planner::cem::{CemConfig, Objective};
use salt_planner::rollout::SaltObjective;
use salt_planner::Agent;
use salt_shared::nn::amx::MatmulPrecision;
use salt_shared::nn::params::packed_matrices;
use salt_shared::salt::{Checkpoint, StateFilter};
use salt_shared::Dataset;
use std::time::Instant;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        bail!("usage: plan_precision CHECKPOINT DATASET [PROBLEMS] [ITERATIONS]");
    }
    let problems: usize = args.get(2).map(|s| s.parse()).transpose().context("PROBLEMS")?.unwrap_or(40);
    let iterations: usize = args.get(3).map(|s| s.parse()).transpose().context("ITERATIONS")?.unwrap_or(100);
    let ck = Checkpoint::load(std::path::Path::new(&args[0]))?;
    let (ds, _) = Dataset::read(std::path::Path::new(&args[1]))?;
    let mut agent = Agent::new(ck, 0)?;
    let (model, ck) = (agent.model.clone(), agent.ck.clone());
    let c = &model.cfg;
    let (od, ad, sd, gd) = (c.obs_dim, c.act_dim, c.state_dim, c.goal_dim);
    if ds.obs_dim != od {
        bail!("{}: observations of {} values, the checkpoint expects {od}", args[1], ds.obs_dim);
    }
    // Filter each problem's history from its episode's start up to a random step.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let episodes: Vec<_> = ds.episodes().into_iter().filter(|e| e.len() > 200).collect();
    let picks: Vec<(usize, usize)> = (0..problems)
        .map(|_| {
            let e = &episodes[rng.random_range(0..episodes.len())];
            (e.start, e.start + rng.random_range(0..e.len() - 100))
        })
        .collect();
    let packed = packed_matrices(&model.layout, &ck.params);
    let mut filter = StateFilter::new(&model, problems);
    let longest = picks.iter().map(|(s, t)| t - s).max().unwrap_or(0);
    let (mut obs, mut prev) = (vec![0.0; problems * od], vec![0.0; problems * ad]);
    let mut s0 = vec![0.0; problems * sd];
    for step in 0..=longest {
        for (i, &(start, end)) in picks.iter().enumerate() {
            let t = (start + step).min(end);
            ck.norm.obs(&ds.observations[t * od..(t + 1) * od], &mut obs[i * od..(i + 1) * od]);
            if step > 0 && t > start {
                prev[i * ad..(i + 1) * ad].copy_from_slice(&ds.actions[(t - 1) * ad..t * ad]);
            }
        }
        filter.observe(&model, &ck.params, &packed, &obs, &prev);
        for (i, &(start, end)) in picks.iter().enumerate() {
            if start + step == end {
                s0[i * sd..(i + 1) * sd].copy_from_slice(&filter.state().0[i * sd..(i + 1) * sd]);
            }
        }
    }
    let mut goals = vec![0.0; problems * gd];
    for i in 0..problems {
        let t = rng.random_range(0..ds.observations.len() / od);
        ck.norm.goal(&ds.observations[t * od..t * od + gd], &mut goals[i * gd..(i + 1) * gd]);
    }
    let cem = CemConfig { iterations, ..CemConfig::default() };
    let seeds = |base: u64| (0..problems as u64).map(|i| base + i).collect::<Vec<_>>();
    let plan = |agent: &mut Agent, m: MatmulPrecision, base: u64| -> Result<(Vec<Vec<f32>>, f64)> {
        agent.use_matmul(m)?;
        let t = Instant::now();
        let (_, plans) = agent.plan(&cem, &s0, &goals, &seeds(base), None);
        Ok((plans.into_iter().map(|p| p.mean).collect(), t.elapsed().as_secs_f64()))
    };
    let (f32_a, t_f32) = plan(&mut agent, MatmulPrecision::F32, 1)?;
    let (bf16_a, t_bf16) = plan(&mut agent, MatmulPrecision::Bf16, 1)?;
    let (f32_b, _) = plan(&mut agent, MatmulPrecision::F32, 1_000_001)?;
    // Each plan mean as the one candidate of its own problem, scored with f32 products: the
    // predicted distance to the goal (metres), averaged over the horizon's segments.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let value = |means: &[Vec<f32>]| -> Vec<f64> {
        let mut obj = SaltObjective::new(&model, &ck.params, &packed, None, s0.clone(), goals.clone(), cem.horizon, &pool);
        let eps: Vec<f32> = means.iter().flatten().copied().collect();
        let mut scores = vec![0.0; problems];
        obj.evaluate(&eps, 1, &mut scores);
        scores.iter().map(|&u| -(u as f64) * ck.norm.score_scale as f64 / cem.horizon as f64).collect()
    };
    let (va, vb16, vb) = (value(&f32_a), value(&bf16_a), value(&f32_b));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let gap = |x: &[f64], y: &[f64]| mean(&x.iter().zip(y).map(|(a, b)| (a - b).abs()).collect::<Vec<_>>());
    println!(
        "{problems} problems, {iterations} CEM iterations, population {}: predicted distance to the goal per segment (m, f32 model)",
        cem.population
    );
    println!("  f32 plans:              {:.3}   ({t_f32:.1} s)", mean(&va));
    println!("  bf16 plans, same seeds: {:.3}   ({t_bf16:.1} s)", mean(&vb16));
    println!("  f32 plans, other seeds: {:.3}", mean(&vb));
    println!("  mean |bf16 - f32| {:.3} m, mean |other seeds - f32| {:.3} m", gap(&vb16, &va), gap(&vb, &va));
    Ok(())
}
