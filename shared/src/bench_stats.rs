//! Medians and paired ratios: the summaries of benchmark rounds (`salt bench`), and the
//! learner's median weights-publish time.

/// The median (the mean of the middle two for an even count); NaN for no values.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => v[n / 2],
        _ => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// The median of the values that are present; None if none is (the other side of a benchmark
/// was never timed).
pub fn median_of_present(values: impl IntoIterator<Item = Option<f64>>) -> Option<f64> {
    let v: Vec<f64> = values.into_iter().flatten().collect();
    (!v.is_empty()).then(|| median(v))
}

/// The median of the per-round ratios `ours / theirs` over the rounds where the other side was
/// timed, so both sides of each ratio saw the same state of the machine; None without any.
pub fn paired_ratio(rounds: impl IntoIterator<Item = (f64, Option<f64>)>) -> Option<f64> {
    median_of_present(rounds.into_iter().map(|(ours, theirs)| theirs.map(|t| ours / t)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn medians_and_paired_ratios() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(vec![]).is_nan());
        // The ratio pairs each round with its own partner, not medians with medians: here the
        // medians' ratio would be 5 / 10 = 0.5, the per-round ratios are 0.4, 0.6 and 0.8.
        let rounds = [(4.0, Some(10.0)), (6.0, Some(10.0)), (8.0, Some(10.0)), (5.0, None)];
        assert!((paired_ratio(rounds).unwrap() - 0.6).abs() < 1e-12);
        assert_eq!(paired_ratio([(1.0, None)]), None);
        assert_eq!(median_of_present([Some(3.0), None, Some(1.0), Some(2.0)]), Some(2.0));
        assert_eq!(median_of_present([None]), None);
    }
}
