//! The table work: grouping per-sample scores and aggregating them into the paper's metrics.
//!
//! Everything a data-frame library would do here (group by, mean, join) is done with `BTreeMap`s
//! keyed by (object, grasp, modulus, substep) or a prefix of it, in this one module, so the order
//! of groups (and therefore every output) is deterministic.
//!
//! Definitions (also in [`crate::DEFINITIONS`]):
//! - per-group τ: over the grasps of one (object, modulus, substep), τ-b between predicted and
//!   true Q; groups with fewer than `min_grasps` grasps are skipped and counted; the reported
//!   value is the mean over groups where τ is defined (NaN groups, a constant Q, are left out of
//!   the mean and show up as the gap between `kendall_groups` and the τ row's `n`);
//! - pooled τ: one τ-b over all trajectories (object, grasp, modulus), each reduced to the mean
//!   over its substeps of Q; for stress, Q averages only the vertices whose true stress exceeds
//!   the mask (500 Pa), substeps where no vertex does are left out of the trajectory's mean, and
//!   trajectories with no such substep are left out of the τ;
//! - MAE: mean over samples of the per-sample mean vertex error;
//! - planner hit rate: per (object, modulus), at the largest substep present, the predicted
//!   lowest and highest k grasps against the true lowest and highest m (k, m per 100 grasps,
//!   scaled to the group's size), hits summed over groups.

use std::collections::BTreeMap;

use crate::kendall::kendall_tau_b;
use crate::planner::{PlannerHits, planner_hits, scaled_counts};
use crate::score::SampleScore;

/// Aggregation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    /// Smallest number of grasps for a (object, modulus, substep) group to be ranked.
    pub min_grasps: usize,
    /// Predicted extremes checked per 100 grasps (paper: 10).
    pub planner_k: usize,
    /// Size of the true extreme sets per 100 grasps (paper: 30).
    pub planner_m: usize,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            min_grasps: 3,
            planner_k: 10,
            planner_m: 30,
        }
    }
}

/// A value and how many groups / samples it is computed over.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Counted {
    pub value: f64,
    pub n: usize,
}

impl Counted {
    /// Mean of the finite values (NaN and n = 0 when there is none).
    pub fn mean_of(values: impl IntoIterator<Item = f64>) -> Self {
        let (mut s, mut n) = (0.0, 0usize);
        for v in values.into_iter().filter(|v| v.is_finite()) {
            s += v;
            n += 1;
        }
        Counted {
            value: if n > 0 { s / n as f64 } else { f64::NAN },
            n,
        }
    }
}

/// τ of one (object, modulus, substep) group.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupTau {
    pub object_id: String,
    pub youngs_modulus: f64,
    pub substep: u16,
    pub grasps: usize,
    pub tau_stress: f64,
    pub tau_deformation: f64,
    /// τ of the residual deformation Q_res (NaN without rest positions).
    pub tau_residual: f64,
}

/// One (object, grasp, modulus) trajectory reduced over its substeps.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub object_id: String,
    pub grasp_id: u32,
    pub youngs_modulus: f64,
    pub substeps: usize,
    /// Mean over substeps of the masked stress mean (Pa); `None` where no substep had a vertex above the mask.
    pub pred_stress: Option<f64>,
    pub true_stress: Option<f64>,
    /// Mean over substeps of the mean displacement norm, m.
    pub pred_deformation: f64,
    pub true_deformation: f64,
    /// Mean over substeps of Q_res, m (NaN without rest positions).
    pub pred_residual: f64,
    pub true_residual: f64,
}

/// All metrics of one set of samples (a level, or one object of it).
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub samples: usize,
    /// (object, modulus, substep) groups, all of them.
    pub groups: usize,
    /// Groups with at least `min_grasps` grasps (the ones ranked).
    pub groups_ranked: usize,
    pub tau_stress: Counted,
    pub tau_deformation: Counted,
    pub tau_stress_pooled: Counted,
    pub tau_deformation_pooled: Counted,
    /// Per-group and pooled τ of the residual deformation Q_res (n = 0 without rest positions).
    pub tau_residual: Counted,
    pub tau_residual_pooled: Counted,
    /// Mean over samples of the mean vertex ‖u_pred − u_true‖, mm.
    pub mae_deformation_mm: Counted,
    /// Mean over samples of the mean vertex |σ_pred − σ_true|, kPa.
    pub mae_stress_kpa: Counted,
    pub planner_stress: PlannerHits,
    pub planner_deformation: PlannerHits,
}

/// Scores grouped by object id.
pub fn by_object(scores: &[SampleScore]) -> BTreeMap<&str, Vec<&SampleScore>> {
    let mut m: BTreeMap<&str, Vec<&SampleScore>> = BTreeMap::new();
    for s in scores {
        m.entry(s.key.object_id.as_str()).or_default().push(s);
    }
    m
}

/// Scores grouped by (object, modulus, substep), each group's grasps in grasp-id order.
pub fn by_object_modulus_substep<'a>(
    scores: &[&'a SampleScore],
) -> BTreeMap<(&'a str, u64, u16), Vec<&'a SampleScore>> {
    let mut m: BTreeMap<(&str, u64, u16), Vec<&SampleScore>> = BTreeMap::new();
    for s in scores {
        m.entry((s.key.object_id.as_str(), s.key.modulus_bits, s.key.substep))
            .or_default()
            .push(s);
    }
    for v in m.values_mut() {
        v.sort_by_key(|s| s.key.grasp_id);
    }
    m
}

/// τ per (object, modulus, substep) group; groups with fewer than `min_grasps` grasps are not returned.
pub fn group_taus(scores: &[&SampleScore], min_grasps: usize) -> (Vec<GroupTau>, usize) {
    let groups = by_object_modulus_substep(scores);
    let total = groups.len();
    let taus = groups
        .into_iter()
        .filter(|(_, g)| g.len() >= min_grasps.max(2))
        .map(|((obj, e, sub), g)| {
            let col = |f: fn(&SampleScore) -> f64| g.iter().map(|s| f(s)).collect::<Vec<f64>>();
            GroupTau {
                object_id: obj.to_string(),
                youngs_modulus: f64::from_bits(e),
                substep: sub,
                grasps: g.len(),
                tau_stress: kendall_tau_b(
                    &col(|s| s.pred_stress_mean),
                    &col(|s| s.true_stress_mean),
                ),
                tau_deformation: kendall_tau_b(
                    &col(|s| s.pred_def_mean),
                    &col(|s| s.true_def_mean),
                ),
                tau_residual: kendall_tau_b(&col(|s| s.pred_res_mean), &col(|s| s.true_res_mean)),
            }
        })
        .collect();
    (taus, total)
}

/// Trajectories (object, grasp, modulus), reduced over their substeps.
pub fn trajectories(scores: &[&SampleScore]) -> Vec<Trajectory> {
    let mut m: BTreeMap<(&str, u32, u64), Vec<&SampleScore>> = BTreeMap::new();
    for s in scores {
        m.entry((s.key.object_id.as_str(), s.key.grasp_id, s.key.modulus_bits))
            .or_default()
            .push(s);
    }
    m.into_iter()
        .map(|((obj, g, e), steps)| {
            let masked: Vec<(f64, f64)> = steps
                .iter()
                .filter_map(|s| Some((s.pred_stress_masked?, s.true_stress_masked?)))
                .collect();
            let k = masked.len() as f64;
            let n = steps.len() as f64;
            Trajectory {
                object_id: obj.to_string(),
                grasp_id: g,
                youngs_modulus: f64::from_bits(e),
                substeps: steps.len(),
                pred_stress: (!masked.is_empty())
                    .then(|| masked.iter().map(|p| p.0).sum::<f64>() / k),
                true_stress: (!masked.is_empty())
                    .then(|| masked.iter().map(|p| p.1).sum::<f64>() / k),
                pred_deformation: steps.iter().map(|s| s.pred_def_mean).sum::<f64>() / n,
                true_deformation: steps.iter().map(|s| s.true_def_mean).sum::<f64>() / n,
                pred_residual: steps.iter().map(|s| s.pred_res_mean).sum::<f64>() / n,
                true_residual: steps.iter().map(|s| s.true_res_mean).sum::<f64>() / n,
            }
        })
        .collect()
}

/// Planner hits per (object, modulus) at its largest substep, summed over those groups:
/// (stress, deformation).
pub fn planner(scores: &[&SampleScore], opts: &Options) -> (PlannerHits, PlannerHits) {
    let mut last: BTreeMap<(&str, u64), (u16, Vec<&SampleScore>)> = BTreeMap::new();
    for s in scores {
        let e = last
            .entry((s.key.object_id.as_str(), s.key.modulus_bits))
            .or_insert((s.key.substep, Vec::new()));
        if s.key.substep > e.0 {
            *e = (s.key.substep, Vec::new());
        }
        if s.key.substep == e.0 {
            e.1.push(s);
        }
    }
    let (mut hs, mut hd) = (PlannerHits::default(), PlannerHits::default());
    for (_, (_, mut g)) in last {
        if g.len() < opts.min_grasps.max(2) {
            continue;
        }
        g.sort_by_key(|s| s.key.grasp_id);
        let (k, m) = scaled_counts(opts.planner_k, opts.planner_m, g.len());
        let col = |f: fn(&SampleScore) -> f64| g.iter().map(|s| f(s)).collect::<Vec<f64>>();
        hs.add(planner_hits(
            &col(|s| s.pred_stress_mean),
            &col(|s| s.true_stress_mean),
            k,
            m,
        ));
        hd.add(planner_hits(
            &col(|s| s.pred_def_mean),
            &col(|s| s.true_def_mean),
            k,
            m,
        ));
    }
    (hs, hd)
}

/// The scores with every predicted Q replaced by the grasp's antipodal width (`width` per
/// (object, grasp)), for the width baseline; samples of a grasp without a width are left out.
pub fn width_baseline(
    scores: &[SampleScore],
    width: &BTreeMap<(String, u32), f64>,
) -> Vec<SampleScore> {
    scores
        .iter()
        .filter_map(|s| {
            let w = *width.get(&(s.key.object_id.clone(), s.key.grasp_id))?;
            let mut b = s.clone();
            b.pred_stress_mean = w;
            b.pred_def_mean = w;
            b.pred_res_mean = if s.true_res_mean.is_finite() {
                w
            } else {
                f64::NAN
            };
            b.pred_stress_masked = s.true_stress_masked.map(|_| w);
            Some(b)
        })
        .collect()
}

/// Every metric over a set of samples.
pub fn summarize(scores: &[&SampleScore], opts: &Options) -> Summary {
    let (taus, groups) = group_taus(scores, opts.min_grasps);
    let traj = trajectories(scores);
    let stress_pairs: Vec<(f64, f64)> = traj
        .iter()
        .filter_map(|t| Some((t.pred_stress?, t.true_stress?)))
        .collect();
    let def_pairs: Vec<(f64, f64)> = traj
        .iter()
        .map(|t| (t.pred_deformation, t.true_deformation))
        .collect();
    let res_pairs: Vec<(f64, f64)> = traj
        .iter()
        .map(|t| (t.pred_residual, t.true_residual))
        .filter(|(p, t)| p.is_finite() && t.is_finite())
        .collect();
    let pooled = |pairs: &[(f64, f64)]| {
        let (p, t): (Vec<f64>, Vec<f64>) = pairs.iter().copied().unzip();
        Counted {
            value: kendall_tau_b(&p, &t),
            n: pairs.len(),
        }
    };
    let (planner_stress, planner_deformation) = planner(scores, opts);
    Summary {
        samples: scores.len(),
        groups,
        groups_ranked: taus.len(),
        tau_stress: Counted::mean_of(taus.iter().map(|g| g.tau_stress)),
        tau_deformation: Counted::mean_of(taus.iter().map(|g| g.tau_deformation)),
        tau_stress_pooled: pooled(&stress_pairs),
        tau_deformation_pooled: pooled(&def_pairs),
        tau_residual: Counted::mean_of(taus.iter().map(|g| g.tau_residual)),
        tau_residual_pooled: pooled(&res_pairs),
        mae_deformation_mm: Counted::mean_of(scores.iter().map(|s| s.mae_def * 1e3)),
        mae_stress_kpa: Counted::mean_of(scores.iter().map(|s| s.mae_stress * 1e-3)),
        planner_stress,
        planner_deformation,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::score::SampleKey;

    /// A score with given predicted and true Q (stress Pa, deformation m) and zero errors.
    #[allow(clippy::too_many_arguments)]
    fn s(obj: &str, g: u32, e: f64, sub: u16, ps: f64, ts: f64, pd: f64, td: f64) -> SampleScore {
        SampleScore {
            key: SampleKey::new(obj, g, e, sub),
            split: "test".into(),
            n_vertices: 10,
            pred_stress_mean: ps,
            true_stress_mean: ts,
            pred_def_mean: pd,
            true_def_mean: td,
            pred_res_mean: f64::NAN,
            true_res_mean: f64::NAN,
            pred_stress_masked: (ts > 500.0).then_some(ps),
            true_stress_masked: (ts > 500.0).then_some(ts),
            mae_def: (pd - td).abs(),
            mae_stress: (ps - ts).abs(),
        }
    }

    #[test]
    fn per_group_tau_skips_and_counts_small_groups() {
        let mut v = Vec::new();
        // object a, E 1e5, substep 1: 4 grasps, stress ranked perfectly, deformation reversed
        for g in 0..4u32 {
            v.push(s(
                "a",
                g,
                1e5,
                1,
                1000.0 + g as f64,
                900.0 + 10.0 * g as f64,
                1.0 - g as f64 * 0.1,
                g as f64,
            ));
        }
        // substep 2: 3 grasps, stress one swap (τ = 1/3), deformation perfect
        for (g, ps) in [(0u32, 1.0), (1, 3.0), (2, 2.0)] {
            v.push(s(
                "a",
                g,
                1e5,
                2,
                ps * 1000.0,
                (g + 1) as f64 * 1000.0,
                g as f64,
                g as f64,
            ));
        }
        // object b: only 2 grasps → skipped
        for g in 0..2u32 {
            v.push(s("b", g, 1e5, 1, g as f64, g as f64, g as f64, g as f64));
        }
        // object c: 3 grasps with constant true stress → τ_s undefined, left out of the mean
        for g in 0..3u32 {
            v.push(s("c", g, 1e6, 1, g as f64, 7.0, g as f64, g as f64));
        }
        let refs: Vec<&SampleScore> = v.iter().collect();
        let sum = summarize(&refs, &Options::default());
        assert_eq!(sum.samples, 12);
        assert_eq!((sum.groups, sum.groups_ranked), (4, 3));
        assert_eq!(sum.tau_stress.n, 2);
        assert!(
            (sum.tau_stress.value - (1.0 + 1.0 / 3.0) / 2.0).abs() < 1e-12,
            "{:?}",
            sum.tau_stress
        );
        assert_eq!(sum.tau_deformation.n, 3);
        assert!((sum.tau_deformation.value - (-1.0 + 1.0 + 1.0) / 3.0).abs() < 1e-12);
        let (mae, _) = (sum.mae_stress_kpa, ());
        assert_eq!(mae.n, 12);
    }

    #[test]
    fn pooled_tau_uses_trajectory_means_and_the_stress_mask() {
        let mut v = Vec::new();
        // three trajectories of object a; trajectory 2 never exceeds 500 Pa → out of the stress τ
        for sub in 1..=3u16 {
            let f = sub as f64;
            v.push(s(
                "a",
                0,
                1e5,
                sub,
                1000.0 * f,
                1000.0 * f,
                0.1 * f,
                0.1 * f,
            ));
            v.push(s(
                "a",
                1,
                1e5,
                sub,
                3000.0 * f,
                2000.0 * f,
                0.3 * f,
                0.2 * f,
            ));
            v.push(s("a", 2, 1e5, sub, 100.0, 100.0, 0.01, 0.3 * f));
        }
        let refs: Vec<&SampleScore> = v.iter().collect();
        let traj = trajectories(&refs);
        assert_eq!(traj.len(), 3);
        assert_eq!(traj[2].true_stress, None);
        assert!((traj[1].true_stress.unwrap() - 4000.0).abs() < 1e-9);
        let sum = summarize(&refs, &Options::default());
        assert_eq!(sum.tau_stress_pooled.n, 2);
        assert_eq!(sum.tau_stress_pooled.value, 1.0);
        // deformation: predicted order 2 < 0 < 1, true order 0 < 1 < 2: τ = (1 − 2)/3
        assert_eq!(sum.tau_deformation_pooled.n, 3);
        assert!((sum.tau_deformation_pooled.value + 1.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn planner_uses_the_last_substep_of_each_object_modulus() {
        let mut v = Vec::new();
        for g in 0..10u32 {
            // at substep 1 the prediction is reversed, at substep 5 (the last) it is right
            v.push(s(
                "a",
                g,
                1e5,
                1,
                -(g as f64),
                g as f64,
                -(g as f64),
                g as f64,
            ));
            v.push(s("a", g, 1e5, 5, g as f64, g as f64, g as f64, g as f64));
        }
        let refs: Vec<&SampleScore> = v.iter().collect();
        let (hs, hd) = planner(&refs, &Options::default());
        assert_eq!((hs.k, hs.m, hs.fraction()), (1, 3, 1.0));
        assert_eq!(hd.fraction(), 1.0);
    }
}
