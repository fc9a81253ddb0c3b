//! The grasp-planning check of DefGraspNets §VII from `femsim` ground truth: the true Q of the
//! five groups of the paper's box plots (all candidates, low, low refined, high, high refined),
//! the planner metric (the fraction of the predicted low/high grasps that are among the true
//! lowest/highest 30 % of the candidates), and the same metric for a ranking that needs no model,
//! the candidates' antipodal width (narrowest = low), with as many picks per end as the model's
//! low group. A planning model is worth its cost only where it beats that ranking.
//!
//! Q is taken at the last substep (the largest force) of ramps that ended `ok`.

use std::collections::HashMap;
use std::fmt::Write;

use defgrasp_core::schema::grasps::GraspRow;
use defgrasp_core::schema::refined::RefinedRow;
use defgrasp_core::schema::sims::SimRow;
use nalgebra::Point3;

use crate::planner::{PlannerHits, planner_hits};
use crate::rigid::residual_mean;

/// The Q a planning check scores, as `refine --objective` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Objective {
    MeanDeformation,
    MeanResidualDeformation,
    MeanStress,
}

impl Objective {
    pub const NAMES: [&'static str; 3] = [
        "mean-deformation",
        "mean-residual-deformation",
        "mean-stress",
    ];

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "mean-deformation" => Some(Objective::MeanDeformation),
            "mean-residual-deformation" => Some(Objective::MeanResidualDeformation),
            "mean-stress" => Some(Objective::MeanStress),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Objective::MeanDeformation => "mean-deformation",
            Objective::MeanResidualDeformation => "mean-residual-deformation",
            Objective::MeanStress => "mean-stress",
        }
    }

    /// The residual deformation needs the objects' rest positions.
    pub fn needs_objects(self) -> bool {
        self == Objective::MeanResidualDeformation
    }
}

/// True Q per (object, grasp) at the last substep of each ramp that ended `ok`, and how many
/// ramps ended otherwise (a failed ramp's earlier `ok` rows are at smaller forces, and would
/// enter the groups with a smaller Q).
pub struct FinalQ {
    pub q: HashMap<(String, u32), f64>,
    pub failed: usize,
}

/// Errors of the check: an object of the sims missing from the objects table.
#[derive(Debug, thiserror::Error)]
#[error("object '{0}' of the sims is not in the objects table")]
pub struct MissingObject(pub String);

/// Each object's rest positions, for [`final_q`].
pub fn rest_positions(
    objects: &[defgrasp_core::schema::objects::ObjectRow],
) -> HashMap<String, Vec<Point3<f64>>> {
    objects
        .iter()
        .map(|o| {
            let v = o.vertices.iter().map(|&v| Point3::from(v)).collect();
            (o.object_id.clone(), v)
        })
        .collect()
}

/// [`FinalQ`] of a `sims` table; `rest` holds the objects' vertices (needed only by
/// [`Objective::MeanResidualDeformation`]).
pub fn final_q(
    rows: Vec<SimRow>,
    objective: Objective,
    rest: &HashMap<String, Vec<Point3<f64>>>,
) -> Result<FinalQ, MissingObject> {
    let mut last: HashMap<(String, u32), SimRow> = HashMap::new();
    for r in rows {
        let k = (r.object_id.clone(), r.grasp_id);
        if last.get(&k).is_none_or(|o| o.substep < r.substep) {
            last.insert(k, r);
        }
    }
    let failed = last.values().filter(|r| !r.is_ok()).count();
    let mut q = HashMap::new();
    for (k, r) in last.into_iter().filter(|(_, r)| r.is_ok()) {
        let n = r.stress.len() as f64;
        let v = match objective {
            Objective::MeanStress => r.stress.iter().map(|&s| s as f64).sum::<f64>() / n,
            Objective::MeanResidualDeformation => {
                let x = rest
                    .get(&r.object_id)
                    .ok_or_else(|| MissingObject(r.object_id.clone()))?;
                residual_mean(x, r.displacement.as_flattened())
            }
            Objective::MeanDeformation => {
                r.displacement
                    .iter()
                    .map(|d| (d.iter().map(|&x| (x as f64).powi(2)).sum::<f64>()).sqrt())
                    .sum::<f64>()
                    / n
            }
        };
        q.insert(k, v);
    }
    Ok(FinalQ { q, failed })
}

/// The size of the true lowest (highest) 30 % of `n` candidates, at least 1.
fn true_extremes(n: usize) -> usize {
    ((0.3 * n as f64).round() as usize).max(1)
}

/// Min, quartiles and max, interpolated linearly (numpy's default).
fn quantiles(v: &[f64]) -> [f64; 5] {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let at = |p: f64| {
        let x = p * (s.len() - 1) as f64;
        let (i, f) = (x.floor() as usize, x - x.floor());
        s[i] + f * (s[(i + 1).min(s.len() - 1)] - s[i])
    };
    [at(0.0), at(0.25), at(0.5), at(0.75), at(1.0)]
}

/// The check's results.
pub struct PlanningReport {
    /// (name, true Q) of the box plot's groups: all, low, low refined, high, high refined.
    pub groups: Vec<(&'static str, Vec<f64>)>,
    /// (group, mean predicted Q before, after, refined count) of the `after` rows.
    pub predicted: Vec<(&'static str, f64, f64, usize)>,
    /// Planner metric: hits and grasps checked.
    pub hits: usize,
    pub checked: usize,
    /// The width baseline, when the candidates' `grasps` were given.
    pub width: Option<PlannerHits>,
}

/// The planning check: `all` is the true Q of every candidate, `refined_q` that of the rows of
/// `refined` (femsim run on the `refine` output), `candidates` the candidates' `grasps` table
/// for the width baseline.
pub fn planning_report(
    all: &HashMap<(String, u32), f64>,
    refined: &[RefinedRow],
    refined_q: &HashMap<(String, u32), f64>,
    candidates: Option<&[GraspRow]>,
) -> PlanningReport {
    let group = |g: &str, stage: &str| -> Vec<f64> {
        refined
            .iter()
            .filter(|r| r.group == g && r.stage == stage)
            .filter_map(|r| {
                refined_q
                    .get(&(r.grasp.object_id.clone(), r.grasp.grasp_id))
                    .copied()
            })
            .collect()
    };
    let groups = vec![
        ("all", all.values().copied().collect()),
        ("low", group("low", "before")),
        ("low refined", group("low", "after")),
        ("high", group("high", "before")),
        ("high refined", group("high", "after")),
    ];
    let mut predicted = Vec::new();
    for g in ["low", "high", "random"] {
        let v: Vec<&RefinedRow> = refined
            .iter()
            .filter(|r| r.group == g && r.stage == "after")
            .collect();
        if v.is_empty() {
            continue;
        }
        let m =
            |f: &dyn Fn(&RefinedRow) -> f64| v.iter().map(|r| f(r)).sum::<f64>() / v.len() as f64;
        predicted.push((
            g,
            m(&|r| r.q_pred_before),
            m(&|r| r.q_pred_after),
            v.iter().filter(|r| r.refine_status == "refined").count(),
        ));
    }
    // planner metric: predicted extremes among the true lowest / highest 30 % of the candidates
    let mut per_object: HashMap<&str, Vec<f64>> = HashMap::new();
    for ((o, _), q) in all {
        per_object.entry(o.as_str()).or_default().push(*q);
    }
    let (mut hits, mut checked) = (0, 0);
    for r in refined
        .iter()
        .filter(|r| r.stage == "before" && (r.group == "low" || r.group == "high"))
    {
        let Some(v) = per_object.get(r.grasp.object_id.as_str()) else {
            continue;
        };
        let Some(q) = all.get(&(r.grasp.object_id.clone(), r.grasp.grasp_id)) else {
            continue;
        };
        let k = true_extremes(v.len());
        let rank = v.iter().filter(|&&x| x < *q).count();
        let hit = if r.group == "low" {
            rank < k
        } else {
            rank >= v.len() - k
        };
        hits += usize::from(hit);
        checked += 1;
    }
    let width = candidates.map(|candidates| {
        let mut objects: Vec<&str> = per_object.keys().copied().collect();
        objects.sort_unstable();
        let mut total = PlannerHits::default();
        for o in objects {
            // (width, true Q) of the candidates femsim checked
            let (width, q): (Vec<f64>, Vec<f64>) = candidates
                .iter()
                .filter(|g| g.object_id == o)
                .filter_map(|g| Some((g.width, *all.get(&(g.object_id.clone(), g.grasp_id))?)))
                .unzip();
            let k = refined
                .iter()
                .filter(|r| r.grasp.object_id == o && r.group == "low" && r.stage == "before")
                .count();
            total.add(planner_hits(&width, &q, k, true_extremes(q.len())));
        }
        total
    });
    PlanningReport {
        groups,
        predicted,
        hits,
        checked,
        width,
    }
}

impl PlanningReport {
    /// The Markdown table of the groups' true Q and the metric lines.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        s.push_str("| group | n | min | q1 | median | q3 | max | mean |\n");
        s.push_str("|---|---|---|---|---|---|---|---|\n");
        for (name, v) in &self.groups {
            if v.is_empty() {
                let _ = writeln!(s, "| {name} | 0 | | | | | | |");
                continue;
            }
            let q = quantiles(v);
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let _ = writeln!(
                s,
                "| {name} | {} | {:.4e} | {:.4e} | {:.4e} | {:.4e} | {:.4e} | {mean:.4e} |",
                v.len(),
                q[0],
                q[1],
                q[2],
                q[3],
                q[4]
            );
        }
        for (g, before, after, n) in &self.predicted {
            let _ = writeln!(
                s,
                "predicted Q, group {g}: mean before {before:.4e}, after {after:.4e} ({n} refined)"
            );
        }
        let _ = writeln!(
            s,
            "\nplanner metric: {}/{} = {:.0} % of the predicted low/high grasps are among the true lowest/highest 30 % (paper: 88 %)",
            self.hits,
            self.checked,
            100.0 * self.hits as f64 / self.checked.max(1) as f64
        );
        if let Some(total) = &self.width {
            let _ = writeln!(
                s,
                "width baseline: {}/{} = {:.0} % of the narrowest/widest candidates are among the true lowest/highest 30 %",
                total.low + total.high,
                2 * total.k,
                100.0 * total.fraction()
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use defgrasp_core::schema::grasps::GraspRow;

    fn sim(object: &str, grasp: u32, substep: u16, u: f32, status: &str) -> SimRow {
        SimRow {
            object_id: object.into(),
            grasp_id: grasp,
            youngs_modulus: 5e5,
            poisson_ratio: 0.3,
            substep,
            force: substep as f64,
            stress: vec![1000.0 * u; 2],
            displacement: vec![[u, 0.0, 0.0], [0.0, u, 0.0]],
            finger_disp: [0.0; 2],
            finger_force: [0.0; 2],
            strain_energy: 0.0,
            newton_iters: 1,
            status: status.parse().unwrap(),
        }
    }

    fn grasp(object: &str, id: u32, width: f64) -> GraspRow {
        GraspRow {
            object_id: object.into(),
            grasp_id: id,
            pose: [0.0; 16],
            width,
            finger_q: [0.0; 2],
            contacts: [0.0; 6],
            status: "ok".into(),
        }
    }

    fn refined(object: &str, id: u32, group: &str, stage: &str) -> RefinedRow {
        RefinedRow {
            grasp: grasp(object, id, 0.0),
            source_grasp_id: id,
            group: group.into(),
            stage: stage.into(),
            direction: "minimize".into(),
            objective: "mean-deformation".into(),
            force: 15.0,
            youngs_modulus: 5e5,
            q_pred_before: 1.0,
            q_pred_after: if stage == "after" { 0.5 } else { 1.0 },
            q_history: Vec::new(),
            accepted: Vec::new(),
            refine_status: if stage == "after" { "refined" } else { "start" }.into(),
            method: "descend".into(),
            mode: 0,
        }
    }

    #[test]
    fn q_is_the_last_substep_of_ramps_that_ended_ok() {
        let rows = vec![
            sim("a", 0, 1, 1e-3, "ok"),
            sim("a", 0, 2, 2e-3, "ok"),
            sim("a", 1, 1, 1e-3, "ok"),
            sim("a", 1, 2, 5e-3, "slip"),
        ];
        let f = final_q(rows.clone(), Objective::MeanDeformation, &HashMap::new()).unwrap();
        assert_eq!(f.failed, 1);
        assert_eq!(f.q.len(), 1);
        assert!((f.q[&("a".into(), 0)] - 2e-3).abs() < 1e-9);
        let s = final_q(rows.clone(), Objective::MeanStress, &HashMap::new()).unwrap();
        assert!((s.q[&("a".into(), 0)] - 2.0).abs() < 1e-4);
        assert!(final_q(rows, Objective::MeanResidualDeformation, &HashMap::new()).is_err());
    }

    #[test]
    fn the_metric_counts_predicted_extremes_among_the_true_ones() {
        // ten candidates with Q = id; the model picks 0 (truly low) and 5 (not truly high) ...
        let all: HashMap<(String, u32), f64> =
            (0..10).map(|i| (("a".into(), i), i as f64)).collect();
        let rows = vec![
            refined("a", 0, "low", "before"),
            refined("a", 0, "low", "after"),
            refined("a", 5, "high", "before"),
            refined("a", 5, "high", "after"),
        ];
        // ... and the widths rank them exactly
        let cands: Vec<GraspRow> = (0..10).map(|i| grasp("a", i, i as f64)).collect();
        let refined_q: HashMap<(String, u32), f64> =
            [(("a".into(), 0), 0.5), (("a".into(), 5), 4.0)].into();
        let r = planning_report(&all, &rows, &refined_q, Some(&cands));
        assert_eq!((r.hits, r.checked), (1, 2));
        let w = r.width.unwrap();
        assert_eq!((w.low + w.high, 2 * w.k), (2, 2));
        assert_eq!(r.groups[0].1.len(), 10);
        assert_eq!(r.groups[2].1, vec![0.5]);
        let md = r.markdown();
        assert!(
            md.contains(
                "| all | 10 | 0.0000e0 | 2.2500e0 | 4.5000e0 | 6.7500e0 | 9.0000e0 | 4.5000e0 |"
            ),
            "{md}"
        );
        assert!(md.contains("planner metric: 1/2 = 50 %"), "{md}");
        assert!(md.contains("width baseline: 2/2 = 100 %"), "{md}");
    }
}
