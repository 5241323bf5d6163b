//! `cari::data::inspect`: the quantiles `cari inspect` prints beside min, mean and max.

use cari::data::inspect::quantile;

#[test]
fn quantiles_match_numpys_linear_rule() {
    // numpy.quantile(np.arange(1000), [0.001, 0.999]) == [0.999, 998.001].
    let mut v: Vec<f64> = (0..1000).rev().map(f64::from).collect();
    assert!((quantile(&mut v, 0.001) - 0.999).abs() < 1e-9);
    assert!((quantile(&mut v, 0.999) - 998.001).abs() < 1e-9);
    assert_eq!(quantile(&mut v, 0.0), 0.0);
    assert_eq!(quantile(&mut v, 1.0), 999.0);
    assert_eq!(quantile(&mut [5.0], 0.999), 5.0);
    assert_eq!(quantile(&mut [2.0, 1.0], 0.5), 1.5);
    assert_eq!(quantile(&mut [3.0, 3.0, 3.0], 0.3), 3.0);
}

#[test]
fn one_far_value_moves_the_extreme_not_the_quantile() {
    // 10 000 rewards in [0, 1) and one drifted rollout's -2 000: the 0.1 % quantile stays in the bulk.
    let mut v: Vec<f64> = (0..10_000).map(|i| f64::from(i) / 10_000.0).collect();
    v.push(-2000.0);
    let p = quantile(&mut v, 0.001);
    assert!((0.0..0.01).contains(&p), "{p}");
}
