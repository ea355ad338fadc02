//! Skills measured and moved in the planner's whitened space at a state (the prior's mean and
//! standard deviations there) and in a skill basis: the diagnoses' distances and perturbations.

use crate::agent::Agent;
use crate::rollout::{unwhiten, whiten};
use crate::skill_basis::{BasisPart, SkillBasis};
use rand::Rng;

/// `z`'s part in the whitened space at state `s`, along `basis`'s axes or across them
/// (`SkillBasis::part_of`), as a skill again.
pub fn part_of_skill(agent: &Agent, s: &[f32], z: &[f32], basis: &SkillBasis, part: BasisPart) -> Vec<f32> {
    let (mu, sigma) = agent.prior_at(s);
    unwhiten(&basis.part_of(&whiten(z, &mu, &sigma), part), &mu, &sigma)
}

/// `z` moved by `r` prior standard deviations at state `s` along a standard normal draw, so
/// that its whitened distance from `z` has an RMS of about `r` per dimension.
pub fn perturbed(agent: &Agent, s: &[f32], z: &[f32], r: f32, rng: &mut impl Rng) -> Vec<f32> {
    let sigma = agent.prior_std(s);
    z.iter().zip(&sigma).map(|(z, sd)| z + r * sd * rng.sample::<f32, _>(rand_distr::StandardNormal)).collect()
}

/// `z` moved at state `s` by `r` times a standard normal draw along each of `basis`'s axes, in
/// the data's standard deviations along them: its coordinates move by an RMS of about `r`, and
/// its whitened part across the axes stays.
pub fn perturbed_in_basis(agent: &Agent, s: &[f32], z: &[f32], basis: &SkillBasis, r: f32, rng: &mut impl Rng) -> Vec<f32> {
    let (mu, sigma) = agent.prior_at(s);
    let mut eps = whiten(z, &mu, &sigma);
    let dc: Vec<f32> = (0..basis.dims()).map(|_| r * rng.sample::<f32, _>(rand_distr::StandardNormal)).collect();
    basis.shift(&dc, &mut eps);
    unwhiten(&eps, &mu, &sigma)
}

/// The RMS over dimensions of `(a - b) / sigma(s)`, sigma the prior's standard deviations at
/// state `s`: how far apart two skills lie in the planner's whitened space.
pub fn whitened_distance(agent: &Agent, s: &[f32], a: &[f32], b: &[f32]) -> f64 {
    rms_f64(&whiten(a, b, &agent.prior_std(s)))
}

/// The RMS of `e`, summed in f64 (the distances are recorded in the trial log).
pub(crate) fn rms_f64(e: &[f32]) -> f64 {
    (e.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / e.len() as f64).sqrt()
}

/// The coordinates of skill `z` in `basis`, whitened at state `s` (`SkillBasis::coordinates`).
pub fn basis_coordinates(agent: &Agent, s: &[f32], z: &[f32], basis: &SkillBasis) -> Vec<f32> {
    let (mu, sigma) = agent.prior_at(s);
    basis.coordinates(&whiten(z, &mu, &sigma))
}

/// The RMS of the difference of two skills' coordinates in a basis: how far apart they lie
/// along the directions the data's skills vary in, in the data's standard deviations.
pub(crate) fn coordinate_distance(a: &[f32], b: &[f32]) -> f64 {
    rms_f64(&a.iter().zip(b).map(|(x, y)| x - y).collect::<Vec<_>>())
}
