//! Kendall's τ-b rank correlation, with ties handled exactly as `scipy.stats.kendalltau`
//! (its default `variant='b'`).
//!
//! τ-b = (C − D) / √((n₀ − n₁)(n₀ − n₂)), with n₀ = n(n−1)/2 pairs, n₁ the pairs tied in x
//! (including those tied in both), n₂ the pairs tied in y (likewise), C and D the concordant and
//! discordant pairs. It is undefined (NaN, as in scipy) when x or y is constant, when fewer than two
//! values are given, or when any value is NaN.
//!
//! Knight's algorithm (1966), O(n log n): sort the pairs by (x, y); count ties in x and joint ties
//! from the runs of that order; then a stable merge sort of the y sequence counts the exchanges it
//! makes, which are exactly the discordant pairs (pairs tied in x are already in y order, and equal
//! y values are never exchanged); the sorted y gives the ties in y. The last step computes
//! τ as scipy does, `(C − D) / √(n₀ − n₁) / √(n₀ − n₂)` clamped to [−1, 1], so results agree to the
//! last bit on the reference vectors.

use std::cmp::Ordering;

/// Pair counts behind τ-b (the same breakdown as the reference fixtures).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KendallCounts {
    pub n: u64,
    pub concordant: u64,
    pub discordant: u64,
    /// Pairs tied in x but not in y.
    pub ties_x_only: u64,
    /// Pairs tied in y but not in x.
    pub ties_y_only: u64,
    /// Pairs tied in both.
    pub ties_both: u64,
}

impl KendallCounts {
    pub fn pairs(&self) -> u64 {
        self.n * self.n.saturating_sub(1) / 2
    }

    /// τ-b; NaN when x or y is constant (every pair tied in one of them) or n < 2.
    pub fn tau_b(&self) -> f64 {
        let tot = self.pairs();
        let xtie = self.ties_x_only + self.ties_both;
        let ytie = self.ties_y_only + self.ties_both;
        if self.n < 2 || xtie == tot || ytie == tot {
            return f64::NAN;
        }
        let c_minus_d = self.concordant as f64 - self.discordant as f64;
        let tau = c_minus_d / ((tot - xtie) as f64).sqrt() / ((tot - ytie) as f64).sqrt();
        tau.clamp(-1.0, 1.0)
    }
}

fn cmp(a: f64, b: f64) -> Ordering {
    // Callers reject NaN first; partial_cmp treats −0.0 and 0.0 as tied, as numpy does.
    a.partial_cmp(&b).expect("no NaN here")
}

/// Pair counts in O(n log n). `None` when the lengths differ or a value is NaN.
pub fn kendall_counts(x: &[f64], y: &[f64]) -> Option<KendallCounts> {
    if x.len() != y.len() || x.iter().chain(y).any(|v| v.is_nan()) {
        return None;
    }
    let n = x.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_unstable_by(|&i, &j| cmp(x[i], x[j]).then(cmp(y[i], y[j])));

    let run_pairs = |len: u64| len * len.saturating_sub(1) / 2;
    let (mut xtie, mut ntie) = (0u64, 0u64);
    let (mut run_x, mut run_xy) = (1u64, 1u64);
    for w in order.windows(2) {
        let (i, j) = (w[0], w[1]);
        if x[i] == x[j] {
            run_x += 1;
            if y[i] == y[j] {
                run_xy += 1;
            } else {
                ntie += run_pairs(run_xy);
                run_xy = 1;
            }
        } else {
            xtie += run_pairs(run_x);
            ntie += run_pairs(run_xy);
            run_x = 1;
            run_xy = 1;
        }
    }
    if n > 0 {
        xtie += run_pairs(run_x);
        ntie += run_pairs(run_xy);
    }

    let mut ys: Vec<f64> = order.iter().map(|&i| y[i]).collect();
    let dis = merge_sort_exchanges(&mut ys);

    let mut ytie = 0u64;
    let mut run_y = 1u64;
    for w in ys.windows(2) {
        if w[0] == w[1] {
            run_y += 1;
        } else {
            ytie += run_pairs(run_y);
            run_y = 1;
        }
    }
    if n > 0 {
        ytie += run_pairs(run_y);
    }

    let tot = run_pairs(n as u64);
    // tot = C + D + (xtie − ntie) + (ytie − ntie) + ntie
    let concordant = tot + ntie - xtie - ytie - dis;
    Some(KendallCounts {
        n: n as u64,
        concordant,
        discordant: dis,
        ties_x_only: xtie - ntie,
        ties_y_only: ytie - ntie,
        ties_both: ntie,
    })
}

/// Sorts `v` ascending (stable, bottom-up merge sort) and returns the number of pairs i < j with
/// v[i] > v[j] it had to exchange.
fn merge_sort_exchanges(v: &mut [f64]) -> u64 {
    let n = v.len();
    let mut buf = v.to_vec();
    let mut exchanges = 0u64;
    let mut width = 1;
    // `src` alternates between v and buf; track which holds the current data.
    let mut in_v = true;
    while width < n {
        {
            let (src, dst): (&[f64], &mut [f64]) = if in_v {
                (&*v, &mut buf[..])
            } else {
                (&buf[..], &mut *v)
            };
            let mut lo = 0;
            while lo < n {
                let mid = (lo + width).min(n);
                let hi = (lo + 2 * width).min(n);
                let (mut i, mut j, mut k) = (lo, mid, lo);
                while i < mid && j < hi {
                    if src[j] < src[i] {
                        // src[j] jumps over every remaining element of the left run.
                        exchanges += (mid - i) as u64;
                        dst[k] = src[j];
                        j += 1;
                    } else {
                        dst[k] = src[i];
                        i += 1;
                    }
                    k += 1;
                }
                dst[k..k + (mid - i)].copy_from_slice(&src[i..mid]);
                k += mid - i;
                dst[k..k + (hi - j)].copy_from_slice(&src[j..hi]);
                lo = hi;
            }
        }
        in_v = !in_v;
        width *= 2;
    }
    if !in_v {
        v.copy_from_slice(&buf);
    }
    exchanges
}

/// Kendall's τ-b between `x` and `y` (scipy's `kendalltau`), O(n log n).
/// NaN when the lengths differ, a value is NaN, n < 2, or either input is constant.
pub fn kendall_tau_b(x: &[f64], y: &[f64]) -> f64 {
    kendall_counts(x, y).map_or(f64::NAN, |c| c.tau_b())
}

/// The O(n²) definition, pair by pair: the reference the fast version is tested and timed against.
pub fn kendall_counts_naive(x: &[f64], y: &[f64]) -> Option<KendallCounts> {
    if x.len() != y.len() || x.iter().chain(y).any(|v| v.is_nan()) {
        return None;
    }
    let n = x.len();
    let mut c = KendallCounts {
        n: n as u64,
        concordant: 0,
        discordant: 0,
        ties_x_only: 0,
        ties_y_only: 0,
        ties_both: 0,
    };
    for i in 0..n {
        for j in i + 1..n {
            let sx = cmp(x[i], x[j]);
            let sy = cmp(y[i], y[j]);
            match (sx, sy) {
                (Ordering::Equal, Ordering::Equal) => c.ties_both += 1,
                (Ordering::Equal, _) => c.ties_x_only += 1,
                (_, Ordering::Equal) => c.ties_y_only += 1,
                (a, b) if a == b => c.concordant += 1,
                _ => c.discordant += 1,
            }
        }
    }
    Some(c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_core::rng::{RngExt, stream};

    fn fixtures() -> Option<serde_json::Value> {
        let path = crate::fixtures_dir()?.join("kendall_vectors.json");
        Some(serde_json::from_str(&std::fs::read_to_string(path).ok()?).expect("valid JSON"))
    }

    #[test]
    fn matches_scipy_reference_vectors() {
        let Some(fx) = fixtures() else {
            panic!("kendall_vectors.json not found in datasets/fixtures (or $DEFGRASP_FIXTURES)");
        };
        let cases = fx["cases"].as_array().unwrap();
        assert!(cases.len() >= 10);
        for case in cases {
            let name = case["name"].as_str().unwrap();
            let v = |k: &str| {
                case[k]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect::<Vec<_>>()
            };
            let (x, y) = (v("x"), v("y"));
            let c = kendall_counts(&x, &y).unwrap();
            let u = |k: &str| case[k].as_u64().unwrap();
            assert_eq!(
                (
                    c.concordant,
                    c.discordant,
                    c.ties_x_only,
                    c.ties_y_only,
                    c.ties_both
                ),
                (
                    u("concordant"),
                    u("discordant"),
                    u("ties_x_only"),
                    u("ties_y_only"),
                    u("ties_both")
                ),
                "{name}: counts"
            );
            let tau = kendall_tau_b(&x, &y);
            match case["tau_b"].as_f64() {
                None => assert!(tau.is_nan(), "{name}: expected NaN, got {tau}"),
                Some(want) => assert!(
                    (tau - want).abs() <= 1e-15,
                    "{name}: τ-b {tau} vs scipy {want}"
                ),
            }
        }
    }

    #[test]
    fn agrees_with_brute_force_on_random_inputs_with_ties() {
        for trial in 0..200u64 {
            let mut rng = stream(trial, "kendall");
            let n = rng.random_range(2..120usize);
            // few distinct levels → many ties in x, y and both
            let lx = rng.random_range(1..12u32);
            let ly = rng.random_range(1..12u32);
            let x: Vec<f64> = (0..n)
                .map(|_| rng.random_range(0..lx) as f64 * 0.5)
                .collect();
            let y: Vec<f64> = (0..n)
                .map(|i| {
                    if i % 3 == 0 {
                        x[i]
                    } else {
                        -(rng.random_range(0..ly) as f64)
                    }
                })
                .collect();
            let fast = kendall_counts(&x, &y).unwrap();
            let slow = kendall_counts_naive(&x, &y).unwrap();
            assert_eq!(fast, slow, "trial {trial}: n {n}");
            let (a, b) = (fast.tau_b(), slow.tau_b());
            assert!(a.is_nan() && b.is_nan() || a == b, "trial {trial}");
        }
    }

    #[test]
    fn continuous_random_inputs_and_large_n() {
        let mut rng = stream(9, "kendall-large");
        let n = 3000;
        let x: Vec<f64> = (0..n).map(|_| rng.random::<f64>()).collect();
        let y: Vec<f64> = x.iter().map(|v| v + 0.3 * rng.random::<f64>()).collect();
        let fast = kendall_counts(&x, &y).unwrap();
        assert_eq!(fast, kendall_counts_naive(&x, &y).unwrap());
        assert!(fast.tau_b() > 0.5);
    }

    #[test]
    fn undefined_cases_are_nan() {
        assert!(kendall_tau_b(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]).is_nan());
        assert!(kendall_tau_b(&[1.0, 2.0, 3.0], &[4.0, 4.0, 4.0]).is_nan());
        assert!(kendall_tau_b(&[1.0], &[2.0]).is_nan());
        assert!(kendall_tau_b(&[], &[]).is_nan());
        assert!(kendall_tau_b(&[1.0, f64::NAN, 3.0], &[1.0, 2.0, 3.0]).is_nan());
        assert!(kendall_tau_b(&[1.0, 2.0], &[1.0]).is_nan());
        // −0.0 and 0.0 are one value, as in numpy
        assert!(kendall_tau_b(&[0.0, -0.0], &[1.0, 2.0]).is_nan());
    }

    #[test]
    fn merge_sort_counts_inversions() {
        let mut v = vec![3.0, 1.0, 2.0, 2.0, 0.0];
        // inversions: (3,1),(3,2),(3,2),(3,0),(1,0),(2,0),(2,0) = 7
        assert_eq!(merge_sort_exchanges(&mut v), 7);
        assert_eq!(v, vec![0.0, 1.0, 2.0, 2.0, 3.0]);
    }
}
