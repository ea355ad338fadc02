//! What each planning decision measured about its skill, and how the score model's predictions
//! for the executed skills turned out (`PlanCheck`, per trial and pooled over trials).

use crate::skill_geometry::rms_f64;
use serde::{Deserialize, Serialize};

/// One planning decision and how its skill turned out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub t: usize,
    /// Where the agent was (world x, y).
    pub xy: [f32; 2],
    /// The score model's distance to the goal after the skill (metres).
    pub predicted_distance: f64,
    /// The distance at the next decision; None for the episode's last decision.
    pub realised_distance: Option<f64>,
    /// What the skill source measured about its pick (flattened: the same JSON keys as before).
    #[serde(flatten)]
    pub notes: DecisionNotes,
}

/// What a decision's skill source measured about the skill it picked, each only where the
/// method measures it (None elsewhere).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DecisionNotes {
    /// RMS of the executed normalised skill eps_0 (planned skills only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skill_eps_rms: Option<f64>,
    /// Whether the model's choice among the data's skills was the goal's look-ahead
    /// (`Method::Choice` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub chose_goal_skills: Option<bool>,
    /// How the model's scores of the look-aheads ranked them against where they took the robot
    /// (Spearman's rho; 1: the model orders them as their outcomes do; `Method::Choice` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub choice_rank_correlation: Option<f64>,
    /// Whether the goal's look-ahead was the best by where the look-aheads took the robot,
    /// measured as the score model's target (`Method::Choice` only): how often a perfect score
    /// model would have picked it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal_best_by_outcome: Option<bool>,
    /// How far the executed skill lay from the oracle's for the same state: the RMS of their
    /// difference over the prior's standard deviations (`Method::Proposal` with the oracle
    /// looked up beside it only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub oracle_distance: Option<f64>,
    /// The same within a skill basis: the RMS of the difference of the two skills'
    /// coordinates, in the data's standard deviations along the basis's axes (with
    /// `--skill-basis` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_basis_distance: Option<f64>,
    /// The executed skill's and the oracle's coordinates in the skill basis, in the data's
    /// standard deviations along its axes (the proposal compared with the oracle, or the
    /// oracle's skills moved along the basis): how the executed skill errs, not only how far.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub basis_coordinates: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_basis_coordinates: Option<Vec<f32>>,
}

/// How the executed skills' coordinates in the skill basis err from the oracle's, over an
/// episode's decisions (`DecisionNotes::basis_coordinates`): a generator that misses by as much
/// as random noise can still fail where its error is shrunk towards the data's mean, or points
/// the same way decision after decision.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BasisError {
    /// The RMS of the executed skills' coordinates and of the oracle's (the data's own: about 1).
    pub executed_rms: f64,
    pub oracle_rms: f64,
    /// The mean cosine between the executed and the oracle's coordinates (1: the same direction).
    pub cosine: f64,
    /// The mean cosine between the errors (executed less oracle) of successive decisions: about 0
    /// for errors drawn afresh each decision, near 1 for one that persists.
    pub successive_error_cosine: f64,
}

impl BasisError {
    fn of(pairs: &[(&[f32], &[f32])]) -> Option<BasisError> {
        if pairs.is_empty() {
            return None;
        }
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum::<f64>();
        let cos = |a: &[f32], b: &[f32]| dot(a, b) / (dot(a, a) * dot(b, b)).sqrt().max(1e-12);
        let mean = |v: &mut dyn Iterator<Item = f64>| {
            let (sum, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
            if n > 0 {
                sum / n as f64
            } else {
                0.0
            }
        };
        let errors: Vec<Vec<f32>> = pairs.iter().map(|(e, o)| e.iter().zip(*o).map(|(x, y)| x - y).collect()).collect();
        Some(BasisError {
            executed_rms: rms_f64(&pairs.iter().flat_map(|(e, _)| e.iter().copied()).collect::<Vec<_>>()),
            oracle_rms: rms_f64(&pairs.iter().flat_map(|(_, o)| o.iter().copied()).collect::<Vec<_>>()),
            cosine: mean(&mut pairs.iter().map(|(e, o)| cos(e, o))),
            successive_error_cosine: mean(&mut errors.windows(2).map(|w| cos(&w[0], &w[1]))),
        })
    }
}

/// The score model's prediction for each executed skill against the outcome: the distance to the
/// goal it predicted after the skill's H steps and the distance the agent was at when the next
/// decision came (metres, means over the episode's checked decisions). A planner that exploits
/// model errors shows `realised - predicted` well above the prior-skill baseline's.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PlanCheck {
    pub decisions: usize,
    pub predicted_distance: f64,
    pub realised_distance: f64,
    pub abs_error: f64,
    /// RMS of the executed normalised skills eps_0 (planned skills only; about 1 for prior draws).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skill_eps_rms: Option<f64>,
    /// The fraction of choices that took the goal's look-ahead (`Method::Choice` only; a
    /// random pick among C candidates takes it 1/C of the time).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_skills_rate: Option<f64>,
    /// The mean rank correlation between the model's scores of the look-aheads and their
    /// outcomes (`Method::Choice` only; 0 for a model that cannot tell them apart).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub choice_rank_correlation: Option<f64>,
    /// The fraction of choices where the goal's look-ahead was the best by its outcome, as the
    /// score's target measures it (`Method::Choice` only): what a perfect score model's
    /// `goal_skills_rate` would be.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_best_by_outcome_rate: Option<f64>,
    /// The mean whitened RMS distance of the executed skills from the oracle's for the same
    /// states (`Method::Proposal` compared with the oracle only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_distance: Option<f64>,
    /// The same within the skill basis, in the data's standard deviations along its axes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oracle_basis_distance: Option<f64>,
    /// How the executed skills err from the oracle's within the basis (where the decisions carry
    /// both skills' coordinates).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub basis_error: Option<BasisError>,
}

impl PlanCheck {
    /// The means over the decisions whose outcome is known.
    pub fn of(decisions: &[Decision]) -> Option<PlanCheck> {
        let checked: Vec<(&Decision, f64)> = decisions.iter().filter_map(|d| d.realised_distance.map(|r| (d, r))).collect();
        let n = checked.len();
        let mean = |f: &dyn Fn(&Decision, f64) -> f64| checked.iter().map(|&(d, r)| f(d, r)).sum::<f64>() / n as f64;
        // The mean of a note over the decisions that carry it.
        let average = |f: &dyn Fn(&DecisionNotes) -> Option<f64>| {
            let v: Vec<f64> = checked.iter().filter_map(|(d, _)| f(&d.notes)).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let rate = |b: Option<bool>| b.map(|b| b as u8 as f64);
        (n > 0).then(|| PlanCheck {
            decisions: n,
            predicted_distance: mean(&|d, _| d.predicted_distance),
            realised_distance: mean(&|_, r| r),
            abs_error: mean(&|d, r| (r - d.predicted_distance).abs()),
            skill_eps_rms: average(&|n| n.skill_eps_rms),
            goal_skills_rate: average(&|n| rate(n.chose_goal_skills)),
            choice_rank_correlation: average(&|n| n.choice_rank_correlation),
            goal_best_by_outcome_rate: average(&|n| rate(n.goal_best_by_outcome)),
            oracle_distance: average(&|n| n.oracle_distance),
            oracle_basis_distance: average(&|n| n.oracle_basis_distance),
            basis_error: BasisError::of(
                &checked
                    .iter()
                    .filter_map(|(d, _)| Some((d.notes.basis_coordinates.as_deref()?, d.notes.oracle_basis_coordinates.as_deref()?)))
                    .collect::<Vec<_>>(),
            ),
        })
    }

    /// Decision-weighted mean over episodes.
    pub fn pooled(checks: impl IntoIterator<Item = PlanCheck>) -> Option<PlanCheck> {
        let cs: Vec<PlanCheck> = checks.into_iter().filter(|c| c.decisions > 0).collect();
        let n: usize = cs.iter().map(|c| c.decisions).sum();
        let weighted = |f: &dyn Fn(&PlanCheck) -> Option<f64>| {
            let (sum, w) =
                cs.iter().filter_map(|c| f(c).map(|x| (x * c.decisions as f64, c.decisions as f64))).fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
            (w > 0.0).then(|| sum / w)
        };
        (n > 0).then(|| PlanCheck {
            decisions: n,
            predicted_distance: weighted(&|c| Some(c.predicted_distance)).unwrap_or(0.0),
            realised_distance: weighted(&|c| Some(c.realised_distance)).unwrap_or(0.0),
            abs_error: weighted(&|c| Some(c.abs_error)).unwrap_or(0.0),
            skill_eps_rms: weighted(&|c| c.skill_eps_rms),
            goal_skills_rate: weighted(&|c| c.goal_skills_rate),
            choice_rank_correlation: weighted(&|c| c.choice_rank_correlation),
            goal_best_by_outcome_rate: weighted(&|c| c.goal_best_by_outcome_rate),
            oracle_distance: weighted(&|c| c.oracle_distance),
            oracle_basis_distance: weighted(&|c| c.oracle_basis_distance),
            basis_error: {
                let part = |f: fn(&BasisError) -> f64| weighted(&|c| c.basis_error.as_ref().map(f));
                part(|b| b.cosine).map(|cosine| BasisError {
                    // RMS pooled as the root of the weighted mean square.
                    executed_rms: part(|b| b.executed_rms.powi(2)).unwrap_or(0.0).sqrt(),
                    oracle_rms: part(|b| b.oracle_rms.powi(2)).unwrap_or(0.0).sqrt(),
                    cosine,
                    successive_error_cosine: part(|b| b.successive_error_cosine).unwrap_or(0.0),
                })
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decision(predicted: f64, realised: Option<f64>, eps: Option<f64>) -> Decision {
        Decision {
            t: 0,
            xy: [0.0, 0.0],
            predicted_distance: predicted,
            realised_distance: realised,
            notes: DecisionNotes { skill_eps_rms: eps, ..DecisionNotes::default() },
        }
    }

    /// A decision's notes sit beside its other keys in `trials.jsonl`, as they did before they
    /// were grouped, so logs written earlier still resume; absent notes are left out.
    #[test]
    fn decision_notes_keep_their_json_keys() {
        let d = Decision {
            notes: DecisionNotes {
                skill_eps_rms: Some(1.25),
                chose_goal_skills: Some(true),
                choice_rank_correlation: Some(0.5),
                goal_best_by_outcome: None,
                oracle_distance: None,
                oracle_basis_distance: None,
                basis_coordinates: None,
                oracle_basis_coordinates: None,
            },
            ..decision(2.0, Some(3.0), None)
        };
        let v = serde_json::to_value(&d).unwrap();
        assert_eq!(v["skill_eps_rms"], 1.25);
        assert_eq!(v["chose_goal_skills"], true);
        assert_eq!(v["choice_rank_correlation"], 0.5);
        assert!(v.get("goal_best_by_outcome").is_none() && v.get("notes").is_none(), "{v}");
        let earlier = r#"{"t":10,"xy":[1.0,2.0],"predicted_distance":4.0,"realised_distance":null,"skill_eps_rms":0.5}"#;
        let back: Decision = serde_json::from_str(earlier).unwrap();
        assert_eq!(back.notes, DecisionNotes { skill_eps_rms: Some(0.5), ..DecisionNotes::default() });
        assert_eq!(serde_json::from_value::<Decision>(v).unwrap(), d);
    }

    /// The basis error's measures on known coordinates: an error that persists has successive
    /// cosines of 1, one that flips each decision -1; a shrunk skill shows a smaller RMS at a
    /// cosine of 1; episodes pool their mean squares, not their RMS.
    #[test]
    fn basis_errors_tell_a_shrunk_or_persistent_error_from_fresh_noise() {
        let oracle = [[1.0f32, 0.0], [-1.0, 0.0], [0.0, 1.0]];
        let shrunk: Vec<Vec<f32>> = oracle.iter().map(|o| o.iter().map(|x| 0.5 * x).collect()).collect();
        let pairs: Vec<(&[f32], &[f32])> = shrunk.iter().map(|e| e.as_slice()).zip(oracle.iter().map(|o| o.as_slice())).collect();
        let b = BasisError::of(&pairs).unwrap();
        let near = |x: f64, want: f64| assert!((x - want).abs() < 1e-6, "{x} against {want}");
        near(b.executed_rms, 0.5 / 2f64.sqrt());
        near(b.oracle_rms, 1.0 / 2f64.sqrt());
        near(b.cosine, 1.0);
        // Errors -0.5 * oracle: (-0.5, 0), (0.5, 0), (0, -0.5), successive cosines -1 and 0.
        near(b.successive_error_cosine, -0.5);
        let biased: Vec<Vec<f32>> = oracle.iter().map(|o| vec![o[0] + 0.3, o[1] - 0.4]).collect();
        let pairs: Vec<(&[f32], &[f32])> = biased.iter().map(|e| e.as_slice()).zip(oracle.iter().map(|o| o.as_slice())).collect();
        near(BasisError::of(&pairs).unwrap().successive_error_cosine, 1.0);
        assert_eq!(BasisError::of(&[]), None);

        let with = |e: &[f32], o: &[f32]| Decision {
            realised_distance: Some(1.0),
            notes: DecisionNotes { basis_coordinates: Some(e.to_vec()), oracle_basis_coordinates: Some(o.to_vec()), ..DecisionNotes::default() },
            ..decision(1.0, Some(1.0), None)
        };
        let one = PlanCheck::of(&[with(&[2.0, 0.0], &[1.0, 0.0])]).unwrap();
        let three = PlanCheck::of(&[with(&[0.0, 0.0], &[1.0, 0.0]), with(&[0.0, 0.0], &[1.0, 0.0]), with(&[0.0, 0.0], &[1.0, 0.0])]).unwrap();
        let pooled = PlanCheck::pooled([one, three]).unwrap().basis_error.unwrap();
        // Mean squares per coordinate 2 and 0 over 1 and 3 decisions: sqrt(0.5).
        near(pooled.executed_rms, 0.5f64.sqrt());
        near(pooled.oracle_rms, 0.5f64.sqrt());
        assert!(PlanCheck::of(&[decision(1.0, Some(1.0), None)]).unwrap().basis_error.is_none());
    }

    /// Decisions without an outcome do not count; episodes are pooled by their decision counts.
    #[test]
    fn plan_checks_average_over_checked_decisions() {
        let a = PlanCheck::of(&[decision(2.0, Some(3.0), Some(1.0)), decision(1.0, None, Some(9.0))]).unwrap();
        assert_eq!(
            a,
            PlanCheck {
                decisions: 1,
                predicted_distance: 2.0,
                realised_distance: 3.0,
                abs_error: 1.0,
                skill_eps_rms: Some(1.0),
                goal_skills_rate: None,
                choice_rank_correlation: None,
                goal_best_by_outcome_rate: None,
                oracle_distance: None,
                oracle_basis_distance: None,
                basis_error: None
            }
        );
        let b = PlanCheck::of(&vec![decision(4.0, Some(2.0), Some(2.0)); 3]).unwrap();
        let p = PlanCheck::pooled([a, b]).unwrap();
        assert_eq!(p.decisions, 4);
        assert!((p.predicted_distance - 3.5).abs() < 1e-12 && (p.realised_distance - 2.25).abs() < 1e-12 && (p.abs_error - 1.75).abs() < 1e-12);
        assert!((p.skill_eps_rms.unwrap() - 1.75).abs() < 1e-12);
        assert_eq!(PlanCheck::of(&[decision(1.0, None, None)]), None);
        // The choice's goal picks: a rate over the checked decisions, pooled by decision counts.
        let pick = |b: bool| Decision {
            notes: DecisionNotes {
                chose_goal_skills: Some(b),
                choice_rank_correlation: Some(b as u8 as f64),
                goal_best_by_outcome: Some(!b),
                ..DecisionNotes::default()
            },
            ..decision(1.0, Some(1.0), None)
        };
        let c = PlanCheck::of(&[pick(true), pick(false), pick(false), Decision { realised_distance: None, ..pick(true) }]).unwrap();
        assert!((c.goal_skills_rate.unwrap() - 1.0 / 3.0).abs() < 1e-12, "{c:?}");
        let one = PlanCheck::of(&[pick(true)]).unwrap();
        assert!((PlanCheck::pooled([c, one]).unwrap().goal_skills_rate.unwrap() - 0.5).abs() < 1e-12);
        assert!((c.choice_rank_correlation.unwrap() - 1.0 / 3.0).abs() < 1e-12, "{c:?}");
        assert!((PlanCheck::pooled([c, one]).unwrap().choice_rank_correlation.unwrap() - 0.5).abs() < 1e-12);
        assert!((c.goal_best_by_outcome_rate.unwrap() - 2.0 / 3.0).abs() < 1e-12, "{c:?}");
        assert_eq!(a.goal_skills_rate, None, "CEM's decisions make no choice among the data's skills");
        // Prior-skill decisions carry no eps RMS.
        assert_eq!(PlanCheck::of(&[decision(1.0, Some(1.5), None)]).unwrap().skill_eps_rms, None);
    }
}
