//! The planner metric (paper §VII): of the k grasps a model predicts lowest (highest) in Q, the
//! fraction that are among the m truly lowest (highest). The paper takes k = 10 and m = 30 of 100
//! sampled grasps and reports 88 %.
//!
//! Ties are broken by position (a stable sort), so the result is deterministic.

/// Hits of the predicted extremes among the true extremes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PlannerHits {
    /// Predicted-lowest grasps that are among the true lowest m.
    pub low: usize,
    /// Predicted-highest grasps that are among the true highest m.
    pub high: usize,
    /// Grasps checked at each end.
    pub k: usize,
    /// Size of the true extreme sets.
    pub m: usize,
}

impl PlannerHits {
    /// (low + high) / 2k; NaN when nothing was checked.
    pub fn fraction(&self) -> f64 {
        if self.k == 0 {
            f64::NAN
        } else {
            (self.low + self.high) as f64 / (2 * self.k) as f64
        }
    }

    /// Sums hits over groups (each group's own k and m are added up).
    pub fn add(&mut self, other: PlannerHits) {
        self.low += other.low;
        self.high += other.high;
        self.k += other.k;
        self.m += other.m;
    }
}

fn ascending(q: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..q.len()).collect();
    order.sort_by(|&i, &j| q[i].total_cmp(&q[j]));
    order
}

/// Planner hits for one set of candidate grasps, `pred[i]` and `truth[i]` being grasp i's
/// predicted and true Q. `k` and `m` are clamped to the number of grasps; with a NaN Q nothing
/// is checked (k = 0).
pub fn planner_hits(pred: &[f64], truth: &[f64], k: usize, m: usize) -> PlannerHits {
    assert_eq!(
        pred.len(),
        truth.len(),
        "one predicted and one true Q per grasp"
    );
    let n = pred.len();
    if pred.iter().chain(truth).any(|q| q.is_nan()) {
        // a field the model does not predict (a single-head ablation): nothing to check
        return PlannerHits {
            low: 0,
            high: 0,
            k: 0,
            m: 0,
        };
    }
    let (k, m) = (k.min(n), m.min(n));
    let (p, t) = (ascending(pred), ascending(truth));
    let mut true_low = vec![false; n];
    let mut true_high = vec![false; n];
    for &i in &t[..m] {
        true_low[i] = true;
    }
    for &i in &t[n - m..] {
        true_high[i] = true;
    }
    let low = p[..k].iter().filter(|&&i| true_low[i]).count();
    let high = p[n - k..].iter().filter(|&&i| true_high[i]).count();
    PlannerHits { low, high, k, m }
}

/// The paper's k and m (per 100 grasps) scaled to a group of `n` grasps, at least 1 each.
pub fn scaled_counts(k_per_100: usize, m_per_100: usize, n: usize) -> (usize, usize) {
    let scale = |c: usize| (((c * n) as f64 / 100.0).round() as usize).clamp(1, n.max(1));
    let k = scale(k_per_100);
    (k, scale(m_per_100).max(k))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nan_q_checks_nothing() {
        let h = planner_hits(&[1.0, f64::NAN, 3.0], &[1.0, 2.0, 3.0], 1, 1);
        assert_eq!(h.k, 0);
        assert!(h.fraction().is_nan());
    }

    #[test]
    fn perfect_and_reversed_rankings() {
        let truth: Vec<f64> = (0..100).map(|i| i as f64).collect();
        let h = planner_hits(&truth, &truth, 10, 30);
        assert_eq!((h.low, h.high, h.fraction()), (10, 10, 1.0));
        let rev: Vec<f64> = truth.iter().map(|v| -v).collect();
        assert_eq!(planner_hits(&rev, &truth, 10, 30).fraction(), 0.0);
    }

    #[test]
    fn counts_by_hand() {
        // truth order: 0 1 2 3 4 5; predicted lowest two are grasps 4 and 0, highest two 5 and 1
        let truth = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0];
        let pred = [0.1, 0.9, 0.5, 0.6, 0.0, 1.0];
        let h = planner_hits(&pred, &truth, 2, 3);
        // true low {0,1,2}: 4 no, 0 yes → 1; true high {3,4,5}: 5 yes, 1 no → 1
        assert_eq!((h.low, h.high), (1, 1));
        assert_eq!(h.fraction(), 0.5);
        assert_eq!(scaled_counts(10, 30, 100), (10, 30));
        assert_eq!(scaled_counts(10, 30, 20), (2, 6));
        assert_eq!(scaled_counts(10, 30, 3), (1, 1));
    }
}
