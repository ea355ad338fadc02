//! The data's skill directions (`salt eval --skill-basis`; beyond the paper's protocol): the
//! principal axes of the dataset's skills (posterior means) in the planner's whitened space,
//! eps = (z - mu(S)) / sigma(S); CEM searching over the few leading ones (`InBasis`), and a
//! skill's part along them or across them (`part_of`), to cut the oracle's skills by.
//!
//! Why: the oracle's skills moved at random by the prior's own scale still reach most goals,
//! while the proposal's far smaller error, and CEM's plans, do not: few of a skill's whitened
//! directions matter to the policy. Where the data's skills vary is a candidate for those
//! directions; a search restricted to them has fewer dimensions to find the score's errors in.

use crate::agent::Agent;
use crate::cem::{optimise, CemConfig, CemWorkspace, Objective, Plan, SearchSpace};
use crate::library::training_window_skills;
use crate::rollout::whiten;
use anyhow::{bail, Result};
use salt_shared::dataset::Dataset;
use salt_shared::nn::mlp::GaussianMlpCache;

/// The leading principal axes of whitened skills. A coordinate c_j counts the j-th axis's
/// standard deviations, so that c ~ N(0, I) spreads as the data's skills do along them.
#[derive(Clone, Debug)]
pub struct SkillBasis {
    /// The data's mean whitened skill, `[skill]`.
    mean: Vec<f32>,
    /// `[axis][skill]`: unit principal axes, leading first.
    units: Vec<f32>,
    /// Each kept axis's standard deviation.
    stds: Vec<f32>,
    /// Every axis's variance (the covariance's eigenvalues), largest first: `[skill]`.
    pub variances: Vec<f64>,
    skill_dim: usize,
}

impl SkillBasis {
    /// The leading `dims` axes of the whitened skills of at most `max_windows` of the
    /// checkpoint's training windows of `ds` (every segment's skill at its posterior boundary
    /// state). `source` names the dataset in errors.
    pub fn build(agent: &Agent, ds: &Dataset, source: &str, max_windows: usize, dims: usize) -> Result<Self> {
        let p = training_window_skills(agent, ds, source, max_windows)?;
        let c = &agent.model.cfg;
        let (sd, k, zd) = (c.state_dim, c.segments, c.skill_dim);
        // Segment j of a window starts at boundary state j of its K + 1.
        let states: Vec<f32> = p.states.chunks(sd * (k + 1)).flat_map(|w| w[..k * sd].to_vec()).collect();
        let n = states.len() / sd;
        let mut prior = GaussianMlpCache::default();
        agent.model.prior.mlp.forward(&agent.ck.params[agent.model.prior.block.clone()], &states, n, &mut prior);
        let whitened = whiten(&p.skill_means[..n * zd], &prior.head.mean[..n * zd], &prior.head.std[..n * zd]);
        Self::fit(&whitened, zd, dims).map_err(|e| anyhow::anyhow!("{source}: {e}"))
    }

    /// Principal axes of the rows of `whitened` (`[sample][skill_dim]`), keeping `dims`.
    pub fn fit(whitened: &[f32], skill_dim: usize, dims: usize) -> Result<Self> {
        let n = whitened.len() / skill_dim.max(1);
        if !(1..=skill_dim).contains(&dims) {
            bail!("the skill basis keeps 1 to {skill_dim} directions (the skill's size), got {dims}");
        }
        if n < 2 || whitened.len() != n * skill_dim {
            bail!("a skill basis needs at least 2 whole skills of {skill_dim} values, got {} values", whitened.len());
        }
        if whitened.iter().any(|x| !x.is_finite()) {
            bail!("the whitened skills hold non-finite values: the checkpoint's encoders or prior give NaN on this data");
        }
        let mut mean = vec![0.0f64; skill_dim];
        for row in whitened.chunks(skill_dim) {
            mean.iter_mut().zip(row).for_each(|(m, &x)| *m += x as f64);
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let centred = nalgebra::DMatrix::<f64>::from_fn(n, skill_dim, |r, c| whitened[r * skill_dim + c] as f64 - mean[c]);
        let cov = centred.tr_mul(&centred) / (n - 1) as f64;
        let eig = nalgebra::SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..skill_dim).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let variances: Vec<f64> = order.iter().map(|&i| eig.eigenvalues[i].max(0.0)).collect();
        let units = order[..dims].iter().flat_map(|&i| eig.eigenvectors.column(i).iter().map(|&x| x as f32).collect::<Vec<_>>()).collect();
        let stds = variances[..dims].iter().map(|v| v.sqrt() as f32).collect();
        Ok(SkillBasis { mean: mean.iter().map(|&m| m as f32).collect(), units, stds, variances, skill_dim })
    }

    /// Directions kept.
    pub fn dims(&self) -> usize {
        self.stds.len()
    }

    /// The share of the whitened skills' variance the kept directions hold.
    pub fn explained(&self) -> f64 {
        let total: f64 = self.variances.iter().sum();
        if total > 0.0 {
            self.variances[..self.dims()].iter().sum::<f64>() / total
        } else {
            0.0
        }
    }

    /// The whitened skill at coordinates `c` (`[dims]`): mean + sum_j c_j std_j axis_j.
    pub fn expand(&self, c: &[f32], eps: &mut [f32]) {
        eps.copy_from_slice(&self.mean);
        self.shift(c, eps);
    }

    /// Move whitened skill `eps` by `dc` (`[dims]`) along the kept axes, in their standard
    /// deviations: eps + sum_j dc_j std_j axis_j. Its part across them stays.
    pub fn shift(&self, dc: &[f32], eps: &mut [f32]) {
        for ((cj, sd), axis) in dc.iter().zip(&self.stds).zip(self.units.chunks(self.skill_dim)) {
            eps.iter_mut().zip(axis).for_each(|(e, a)| *e += cj * sd * a);
        }
    }

    /// The part of whitened skill `eps` that `part` keeps, about the data's mean: its
    /// projection onto the kept axes (`Within`), or what is left of it (`Outside`).
    pub fn part_of(&self, eps: &[f32], part: BasisPart) -> Vec<f32> {
        let d: Vec<f32> = eps.iter().zip(&self.mean).map(|(e, m)| e - m).collect();
        let mut within = vec![0.0f32; self.skill_dim];
        for axis in self.units.chunks(self.skill_dim) {
            let along: f32 = axis.iter().zip(&d).map(|(a, x)| a * x).sum();
            within.iter_mut().zip(axis).for_each(|(w, a)| *w += along * a);
        }
        let kept = match part {
            BasisPart::Within => within,
            BasisPart::Outside => d.iter().zip(&within).map(|(x, w)| x - w).collect(),
        };
        kept.iter().zip(&self.mean).map(|(k, m)| k + m).collect()
    }

    /// The coordinates of whitened skill `eps` (`[dims]`): its projection onto the kept axes,
    /// about the data's mean, in their standard deviations (`expand`'s inverse within the span).
    pub fn coordinates(&self, eps: &[f32]) -> Vec<f32> {
        self.units
            .chunks(self.skill_dim)
            .zip(&self.stds)
            .map(|(axis, sd)| axis.iter().zip(eps).zip(&self.mean).map(|((a, e), m)| a * (e - m)).sum::<f32>() / sd)
            .collect()
    }

    /// A sequence of coordinates (`[l][dims]`) as whitened skills (`[l][skill]`).
    pub fn expand_sequence(&self, c: &[f32]) -> Vec<f32> {
        let mut eps = Vec::new();
        self.expand_sequence_into(c, &mut eps);
        eps
    }

    /// `expand_sequence` into `eps`, resized to fit, so that a search reuses one buffer.
    pub fn expand_sequence_into(&self, c: &[f32], eps: &mut Vec<f32>) {
        let d = self.dims();
        eps.resize(c.len() / d * self.skill_dim, 0.0);
        for (cl, el) in c.chunks(d).zip(eps.chunks_mut(self.skill_dim)) {
            self.expand(cl, el);
        }
    }
}

/// Which part of a skill, about the data's mean, `SkillBasis::part_of` keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BasisPart {
    /// Along the basis's axes only.
    Within,
    /// Across them: everything but the part along the axes.
    Outside,
}

impl std::str::FromStr for BasisPart {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "within" => Ok(BasisPart::Within),
            "outside" => Ok(BasisPart::Outside),
            _ => Err(format!("'{s}': expected within or outside")),
        }
    }
}

/// An objective over whitened skill sequences searched through a basis's coordinates: CEM
/// samples `dims` numbers a skill, and `inner` scores the whitened skills they make.
pub struct InBasis<'a> {
    pub inner: &'a mut dyn Objective,
    pub basis: &'a SkillBasis,
    eps: Vec<f32>,
}

impl<'a> InBasis<'a> {
    pub fn new(inner: &'a mut dyn Objective, basis: &'a SkillBasis) -> Self {
        InBasis { inner, basis, eps: Vec::new() }
    }
}

impl Objective for InBasis<'_> {
    fn evaluate(&mut self, c: &[f32], population: usize, scores: &mut [f32]) {
        self.basis.expand_sequence_into(c, &mut self.eps);
        self.inner.evaluate(&self.eps, population, scores);
    }

    fn dim(&self) -> usize {
        self.basis.dims()
    }

    fn problems(&self) -> usize {
        self.inner.problems()
    }
}

/// CEM in the basis's coordinates; the plans come back in whitened skills (`std` stays per
/// coordinate).
impl SearchSpace for SkillBasis {
    fn skill_dim(&self) -> usize {
        self.variances.len()
    }
    fn check(&self, cfg: &CemConfig) -> anyhow::Result<()> {
        cfg.check_searchable_in_basis()
    }
    fn optimise(&self, cfg: &CemConfig, obj: &mut dyn Objective, seeds: &[u64], ws: &mut CemWorkspace) -> Vec<Plan> {
        optimise(cfg, &mut InBasis::new(obj, self), seeds, None, ws)
            .into_iter()
            .map(|p| Plan { mean: self.expand_sequence(&p.mean), best: self.expand_sequence(&p.best), ..p })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Samples that vary along two known directions (scales 3 and 1) and little elsewhere.
    fn samples(n: usize, zd: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut u = vec![0.0f32; zd];
        let mut v = vec![0.0f32; zd];
        (u[0], u[1]) = (0.6, 0.8);
        (v[0], v[1]) = (-0.8, 0.6);
        let mut x = Vec::with_capacity(n * zd);
        for _ in 0..n {
            let (a, b): (f32, f32) = (rng.sample(rand_distr::StandardNormal), rng.sample(rand_distr::StandardNormal));
            for d in 0..zd {
                let small: f32 = rng.sample(rand_distr::StandardNormal);
                x.push(0.5 + 3.0 * a * u[d] + b * v[d] + 0.01 * small);
            }
        }
        (x, u, v)
    }

    #[test]
    fn the_leading_axes_are_the_datas_directions_of_spread_at_their_scale() {
        let zd = 6;
        let (x, u, v) = samples(20_000, zd);
        let basis = SkillBasis::fit(&x, zd, 2).unwrap();
        assert_eq!(basis.dims(), 2);
        assert!((basis.variances[0] - 9.0).abs() < 0.4 && (basis.variances[1] - 1.0).abs() < 0.05, "{:?}", basis.variances);
        assert!(basis.explained() > 0.999, "{}", basis.explained());
        for ((axis, sd), (dir, scale)) in basis.units.chunks(zd).zip(&basis.stds).zip([(&u, 3.0f32), (&v, 1.0)]) {
            let along: f32 = axis.iter().zip(dir.iter()).map(|(a, d)| a * d).sum();
            assert!((along.abs() - 1.0).abs() < 0.01 && (sd - scale).abs() < 0.1, "axis {axis:?} x {sd} against {dir:?} x {scale}");
        }
        // c = 0 is the data's mean; a coordinate moves along its axis.
        let mut eps = vec![0.0f32; zd];
        basis.expand(&[0.0, 0.0], &mut eps);
        assert!(eps.iter().all(|e| (e - 0.5).abs() < 0.05), "{eps:?}");
        let seq = basis.expand_sequence(&[1.0, 0.0, 0.0, 1.0]);
        assert_eq!(seq.len(), 2 * zd);
        let first: Vec<f32> = basis.units[..zd].iter().zip(&basis.mean).map(|(a, m)| a * basis.stds[0] + m).collect();
        assert!(seq[..zd].iter().zip(&first).all(|(a, b)| (a - b).abs() < 1e-6), "{seq:?} against {first:?}");
        // The two parts of a skill add up to it, and the part within lies along the axes.
        let eps: Vec<f32> = (0..zd).map(|d| 0.3 * d as f32 - 0.2).collect();
        let (within, outside) = (basis.part_of(&eps, BasisPart::Within), basis.part_of(&eps, BasisPart::Outside));
        for d in 0..zd {
            assert!((within[d] + outside[d] - basis.mean[d] - eps[d]).abs() < 1e-5, "{within:?} + {outside:?} against {eps:?}");
        }
        let c: Vec<f32> = basis
            .units
            .chunks(zd)
            .zip(&basis.stds)
            .map(|(a, sd)| a.iter().zip(&within).zip(&basis.mean).map(|((a, w), m)| a * (w - m)).sum::<f32>() / sd)
            .collect();
        let mut back = vec![0.0; zd];
        basis.expand(&c, &mut back);
        assert!(back.iter().zip(&within).all(|(a, b)| (a - b).abs() < 1e-5), "{back:?} against {within:?}");
        let outside_along: f32 = basis.units[..zd].iter().zip(&outside).zip(&basis.mean).map(|((a, o), m)| a * (o - m)).sum();
        assert!(outside_along.abs() < 1e-5, "the outside part has {outside_along} along the first axis");
    }

    #[test]
    fn bad_inputs_are_refused_with_what_is_wrong() {
        let (x, _, _) = samples(10, 4);
        assert!(SkillBasis::fit(&x, 4, 0).unwrap_err().to_string().contains("1 to 4"));
        assert!(SkillBasis::fit(&x, 4, 5).unwrap_err().to_string().contains("1 to 4"));
        assert!(SkillBasis::fit(&x[..4], 4, 1).unwrap_err().to_string().contains("at least 2"));
        assert!(SkillBasis::fit(&x[..7], 4, 1).unwrap_err().to_string().contains("whole skills"));
        let mut nan = x.clone();
        nan[3] = f32::NAN;
        assert!(SkillBasis::fit(&nan, 4, 1).unwrap_err().to_string().contains("non-finite"));
    }

    /// An objective that records what it was asked to score.
    struct Seen(Vec<f32>, usize);
    impl Objective for Seen {
        fn evaluate(&mut self, eps: &[f32], _population: usize, scores: &mut [f32]) {
            self.0 = eps.to_vec();
            scores.iter_mut().for_each(|s| *s = 0.0);
        }
        fn dim(&self) -> usize {
            self.1
        }
        fn problems(&self) -> usize {
            1
        }
    }

    #[test]
    fn the_search_in_a_basis_hands_whole_whitened_skills_to_the_objective() {
        let zd = 6;
        let (x, _, _) = samples(2_000, zd);
        let basis = SkillBasis::fit(&x, zd, 2).unwrap();
        let mut seen = Seen(vec![], zd);
        let mut obj = InBasis::new(&mut seen, &basis);
        assert_eq!((obj.dim(), obj.problems()), (2, 1));
        // Two candidates of a 3-skill horizon: 2 x 3 x 2 coordinates.
        let c: Vec<f32> = (0..12).map(|i| i as f32 * 0.1).collect();
        let mut scores = vec![1.0; 2];
        obj.evaluate(&c, 2, &mut scores);
        assert_eq!(seen.0, basis.expand_sequence(&c));
        assert_eq!(seen.0.len(), 2 * 3 * zd);
    }
}
