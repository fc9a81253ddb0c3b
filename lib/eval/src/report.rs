//! One generalisation level's results: `metrics` rows, the paper's Tables I and II in Markdown,
//! and the PNG charts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use defgrasp_core::schema::metrics::MetricRow;

use crate::DEFINITIONS;
use crate::chamfer::NearestTrain;
use crate::planner::PlannerHits;
use crate::plot::{self, PlotError};
use crate::score::SampleScore;
use crate::table::{self, Counted, Options, Summary};

/// The paper's Table I, by split column: (what it tests, τ_s, τ_d).
pub const PAPER_TABLE_I: [(&str, &str, f64, f64); 3] = [
    ("split_grasp", "unseen grasps, same object", 0.78, 0.66),
    ("split_modulus", "unseen elastic moduli", 0.81, 0.72),
    ("split_object", "unseen objects, same category", 0.48, 0.54),
];

/// The paper's Table II, "All 15" training set: test object → (d_C mm, deformation MAE mm, τ_d,
/// stress MAE kPa, τ_s).
pub const PAPER_TABLE_II: [(&str, [f64; 5]); 3] = [
    ("mustard", [5.57, 0.73, 0.60, 3.66, 0.56]),
    ("lemon", [3.30, 3.98, 0.43, 1.36, 0.43]),
    ("strawberry", [2.46, 0.30, 0.39, 2.68, 0.66]),
];

/// The split column a level name stands for (`grasp` → `split_grasp`; other names unchanged).
pub fn canonical_level(name: &str) -> String {
    match name {
        "grasp" | "grasps" => "split_grasp".into(),
        "modulus" | "moduli" => "split_modulus".into(),
        "object" | "objects" => "split_object".into(),
        other => other.to_string(),
    }
}

/// Whether a level's test rows are of objects that training saw (the unseen-grasp and
/// unseen-modulus levels: their Chamfer distance to the training objects is zero), rather than
/// of held-out objects.
pub fn tests_seen_objects(level: &str) -> bool {
    matches!(
        canonical_level(level).as_str(),
        "split_grasp" | "split_modulus"
    )
}

/// What a level tests, in the paper's words where it has them.
pub fn level_label(level: &str) -> String {
    PAPER_TABLE_I
        .iter()
        .find(|p| p.0 == level)
        .map(|p| p.1.to_string())
        .unwrap_or_else(|| {
            if level.contains("real") || level.contains("scan") {
                "unseen real objects".into()
            } else {
                level.to_string()
            }
        })
}

/// The paper's (τ_s, τ_d) for a level, where Table I has them.
pub fn paper_taus(level: &str) -> Option<(f64, f64)> {
    PAPER_TABLE_I
        .iter()
        .find(|p| p.0 == level)
        .map(|p| (p.2, p.3))
}

/// The paper's Table II row for a test object whose id names one of its objects.
pub fn paper_object(object_id: &str) -> Option<(&'static str, [f64; 5])> {
    let id = object_id.to_ascii_lowercase();
    PAPER_TABLE_II.iter().find(|p| id.contains(p.0)).copied()
}

/// One test object of a level.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectReport {
    pub object_id: String,
    pub summary: Summary,
    pub chamfer: Option<NearestTrain>,
}

/// One generalisation level: the summary over all its test samples and per test object.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelReport {
    /// Split column or level name (`split_grasp`, …): the `split` column of the metrics rows.
    pub level: String,
    pub all: Summary,
    pub objects: Vec<ObjectReport>,
    /// Surface samples per object behind the Chamfer distances (0 when none were computed).
    pub chamfer_samples: usize,
    pub train_objects: Vec<String>,
    /// The same metrics with every predicted Q replaced by the grasp's antipodal width (a model
    /// that ranks narrow grasps low): the baseline a network must beat. `None` without grasps.
    pub width_baseline: Option<Summary>,
}

impl LevelReport {
    /// Summaries of a level's scores; `chamfer` maps test object ids to their nearest training object.
    pub fn new(
        level: &str,
        scores: &[SampleScore],
        opts: &Options,
        chamfer: &BTreeMap<String, NearestTrain>,
        chamfer_samples: usize,
    ) -> Self {
        let refs: Vec<&SampleScore> = scores.iter().collect();
        let objects = table::by_object(scores)
            .into_iter()
            .map(|(id, v)| ObjectReport {
                object_id: id.to_string(),
                summary: table::summarize(&v, opts),
                chamfer: chamfer.get(id).cloned(),
            })
            .collect();
        LevelReport {
            level: level.to_string(),
            all: table::summarize(&refs, opts),
            objects,
            chamfer_samples,
            train_objects: Vec::new(),
            width_baseline: None,
        }
    }

    /// Adds the width baseline over the same samples (`width` per (object, grasp), m); samples
    /// whose grasp has no width are left out of it.
    pub fn with_width_baseline(
        mut self,
        scores: &[SampleScore],
        width: &BTreeMap<(String, u32), f64>,
        opts: &Options,
    ) -> Self {
        let base = table::width_baseline(scores, width);
        let refs: Vec<&SampleScore> = base.iter().collect();
        self.width_baseline = Some(table::summarize(&refs, opts));
        self
    }

    fn chamfer_mean(&self, f: fn(&NearestTrain) -> f64) -> Counted {
        Counted::mean_of(
            self.objects
                .iter()
                .filter_map(|o| o.chamfer.as_ref().map(|c| f(c) * 1e3)),
        )
    }

    /// The `metrics` rows: group `all`, then one group per test object.
    pub fn metric_rows(&self) -> Vec<MetricRow> {
        let mut rows = Vec::new();
        let mut push = |group: &str, metric: &str, value: f64, n: usize| {
            rows.push(MetricRow {
                split: self.level.clone(),
                group: group.into(),
                metric: metric.into(),
                value,
                n: n.min(u32::MAX as usize) as u32,
            });
        };
        let summary_rows =
            |group: &str, s: &Summary, push: &mut dyn FnMut(&str, &str, f64, usize)| {
                push(group, "samples", s.samples as f64, s.samples);
                push(
                    group,
                    "kendall_tau_stress",
                    s.tau_stress.value,
                    s.tau_stress.n,
                );
                push(
                    group,
                    "kendall_tau_deformation",
                    s.tau_deformation.value,
                    s.tau_deformation.n,
                );
                push(group, "kendall_groups", s.groups_ranked as f64, s.groups);
                push(
                    group,
                    "kendall_groups_skipped",
                    (s.groups - s.groups_ranked) as f64,
                    s.groups,
                );
                push(
                    group,
                    "kendall_tau_stress_pooled",
                    s.tau_stress_pooled.value,
                    s.tau_stress_pooled.n,
                );
                push(
                    group,
                    "kendall_tau_deformation_pooled",
                    s.tau_deformation_pooled.value,
                    s.tau_deformation_pooled.n,
                );
                push(
                    group,
                    "kendall_tau_residual",
                    s.tau_residual.value,
                    s.tau_residual.n,
                );
                push(
                    group,
                    "kendall_tau_residual_pooled",
                    s.tau_residual_pooled.value,
                    s.tau_residual_pooled.n,
                );
                push(
                    group,
                    "mae_deformation_mm",
                    s.mae_deformation_mm.value,
                    s.mae_deformation_mm.n,
                );
                push(
                    group,
                    "mae_stress_kpa",
                    s.mae_stress_kpa.value,
                    s.mae_stress_kpa.n,
                );
                let hit = |h: &PlannerHits| (h.fraction(), 2 * h.k);
                let (v, n) = hit(&s.planner_stress);
                push(group, "planner_hit_rate_stress", v, n);
                let (v, n) = hit(&s.planner_deformation);
                push(group, "planner_hit_rate_deformation", v, n);
            };
        summary_rows("all", &self.all, &mut push);
        if let Some(b) = &self.width_baseline {
            summary_rows("baseline_width", b, &mut push);
        }
        if self.chamfer_samples > 0 {
            let (d, f) = (self.chamfer_mean(|c| c.d_c), self.chamfer_mean(|c| c.floor));
            push("all", "chamfer_mm", d.value, d.n);
            push("all", "chamfer_floor_mm", f.value, f.n);
        }
        for o in &self.objects {
            summary_rows(&o.object_id, &o.summary, &mut push);
            if let Some(c) = &o.chamfer {
                push(
                    &o.object_id,
                    "chamfer_mm",
                    c.d_c * 1e3,
                    self.chamfer_samples,
                );
                push(
                    &o.object_id,
                    "chamfer_floor_mm",
                    c.floor * 1e3,
                    self.chamfer_samples,
                );
            }
        }
        rows
    }
}

fn f2(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.2}")
    } else {
        "–".into()
    }
}

fn opt2(v: Option<f64>) -> String {
    v.map_or("–".into(), f2)
}

fn pct(h: &PlannerHits) -> String {
    if h.k == 0 {
        "–".into()
    } else {
        format!("{:.0} %", 100.0 * h.fraction())
    }
}

/// One Table I row. `paper`: the model's row, with the paper's τ where it has them (`Some(None)`
/// prints "–"); `None`: a baseline's row, without the paper's values and the MAE, which are the
/// model's.
fn table1_row(label: &str, level: &str, s: &Summary, paper: Option<Option<(f64, f64)>>) -> String {
    let model = paper.is_some();
    let paper_cell = |f: fn((f64, f64)) -> f64| match paper {
        Some(p) => opt2(p.map(f)),
        None => String::new(),
    };
    let mae = |c: &Counted| if model { f2(c.value) } else { String::new() };
    let cells = [
        label.to_string(),
        format!("`{level}`"),
        f2(s.tau_stress.value),
        paper_cell(|p| p.0),
        f2(s.tau_deformation.value),
        paper_cell(|p| p.1),
        f2(s.tau_residual.value),
        format!("{} ({})", s.groups_ranked, s.groups - s.groups_ranked),
        f2(s.tau_stress_pooled.value),
        f2(s.tau_deformation_pooled.value),
        f2(s.tau_residual_pooled.value),
        s.tau_deformation_pooled.n.to_string(),
        mae(&s.mae_deformation_mm),
        mae(&s.mae_stress_kpa),
        format!(
            "{} / {}",
            pct(&s.planner_stress),
            pct(&s.planner_deformation)
        ),
    ];
    // an empty cell is "| |", as Markdown tables are usually written
    let mut row = String::new();
    for c in cells {
        row.push_str("| ");
        if !c.is_empty() {
            row.push_str(&c);
            row.push(' ');
        }
    }
    row.push_str("|\n");
    row
}

/// Tables I and II for the levels given,/// Tables I and II for the levels given, with the paper's values beside ours and the definitions
/// as captions.
pub fn markdown(levels: &[LevelReport], opts: &Options) -> String {
    let mut md = String::from("# Evaluation\n\n");
    md.push_str("## Table I: Kendall τ per generalisation level\n\n");
    md.push_str("| generalisation level | split | τ_s | τ_s paper | τ_d | τ_d paper | τ_r | groups ranked (skipped) | τ_s pooled | τ_d pooled | τ_r pooled | trajectories | deformation MAE (mm) | stress MAE (kPa) | planner hits σ / u (paper 88 %) |\n");
    md.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for l in levels {
        md.push_str(&table1_row(
            &level_label(&l.level),
            &l.level,
            &l.all,
            Some(paper_taus(&l.level)),
        ));
        if let Some(b) = &l.width_baseline {
            md.push_str(&table1_row("↳ width baseline", &l.level, b, None));
        }
    }
    md.push_str(&format!(
        "\n*Table I.* τ_s, τ_d: mean over (object, modulus, substep) groups with at least {} grasps of the Kendall τ-b between predicted and \
         true Q over the group's grasps (groups where τ is undefined, a constant Q, are left out). Planner hits: per (object, modulus) at \
         the largest substep, the predicted {} lowest and highest per 100 grasps against the true {} lowest and highest. \
         τ_r: the same τ for the residual deformation Q_res, the mean displacement left after the best rigid fit of the object's \
         motion (deformation alone; the paper's Q_def counts the object's rigid turn and shift too). The width baseline ranks \
         every grasp by its antipodal width (narrowest = lowest Q) on the same samples: a network must beat it to be worth \
         running. The paper's values are its Table I (unseen real objects: see Table II).\n\n",
        opts.min_grasps, opts.planner_k, opts.planner_m
    ));
    md.push_str(&definitions_block());

    for l in levels {
        md.push_str(&format!(
            "\n## Table II: per test object, {} (`{}`)\n\n",
            level_label(&l.level),
            l.level
        ));
        md.push_str("| test object | nearest training object | d_C (mm) | d_C floor (mm) | deformation MAE (mm) | τ_d | stress MAE (kPa) | τ_s | samples | paper (All 15): d_C, MAE_u, τ_d, MAE_σ, τ_s |\n");
        md.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
        for o in &l.objects {
            let s = &o.summary;
            let (near, dc, floor) = match &o.chamfer {
                Some(c) => (
                    format!("`{}`", c.nearest),
                    f2(c.d_c * 1e3),
                    f2(c.floor * 1e3),
                ),
                None => ("–".into(), "–".into(), "–".into()),
            };
            let paper = paper_object(&o.object_id).map_or("–".into(), |(name, v)| {
                format!(
                    "{name}: {}",
                    v.iter()
                        .map(|x| format!("{x:.2}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            });
            md.push_str(&format!(
                "| `{}` | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                o.object_id,
                near,
                dc,
                floor,
                f2(s.mae_deformation_mm.value),
                f2(s.tau_deformation.value),
                f2(s.mae_stress_kpa.value),
                f2(s.tau_stress.value),
                s.samples,
                paper
            ));
        }
        let chamfer_note = if l.chamfer_samples > 0 {
            format!(
                "d_C: the smallest symmetric Chamfer distance from the test object to any of the {} training objects, over {} area-uniform \
                 surface samples per object, objects in their centroid frames without rotation (0 when the test object was itself trained on). \
                 d_C floor: the same distance between two independent samplings of the test object, the estimator's bias.",
                l.train_objects.len(),
                l.chamfer_samples
            )
        } else {
            "d_C: not computed (no training objects).".into()
        };
        md.push_str(&format!(
            "\n*Table II.* Per test object: MAE and per-group τ as in Table I, over that object's samples. {chamfer_note} \
             The paper's values are its Table II row \"All 15\" for the object of the same name.\n"
        ));
    }
    md.push_str(&table2_by_training_set(levels));
    md
}

/// The paper's layout of Table II when every level scores the same test objects (one model per
/// training set, e.g. the `evaluate groups` groups): a row per level, five columns per test object.
fn table2_by_training_set(levels: &[LevelReport]) -> String {
    let scored: Vec<&LevelReport> = levels.iter().filter(|l| !l.objects.is_empty()).collect();
    if scored.len() < 2 {
        return String::new();
    }
    let set = |l: &LevelReport| -> std::collections::BTreeSet<String> {
        l.objects.iter().map(|o| o.object_id.clone()).collect()
    };
    let first = set(scored[0]);
    if scored.iter().any(|l| set(l) != first) {
        return String::new();
    }
    let ids: Vec<&str> = first.iter().map(String::as_str).collect();
    let mut md = String::from("\n## Table II by training set\n\n| training set | objects |");
    for id in &ids {
        md.push_str(&format!(
            " `{id}` d_C (mm) | MAE_u (mm) | τ_d | MAE_σ (kPa) | τ_s |"
        ));
    }
    md.push_str("\n|---|---|");
    md.push_str(&"---|".repeat(5 * ids.len()));
    md.push('\n');
    for l in &scored {
        md.push_str(&format!("| {} | {} |", l.level, l.train_objects.len()));
        for id in &ids {
            match l.objects.iter().find(|o| o.object_id == **id) {
                Some(o) => {
                    let s = &o.summary;
                    md.push_str(&format!(
                        " {} | {} | {} | {} | {} |",
                        o.chamfer.as_ref().map_or("–".into(), |c| f2(c.d_c * 1e3)),
                        f2(s.mae_deformation_mm.value),
                        f2(s.tau_deformation.value),
                        f2(s.mae_stress_kpa.value),
                        f2(s.tau_stress.value)
                    ));
                }
                None => md.push_str(&" – |".repeat(5)),
            }
        }
        md.push('\n');
    }
    md.push_str(
        "\n*Table II by training set.* One model per row, trained on that set's objects only; \
         d_C is the test object's smallest Chamfer distance to the set. Columns as in the per-level tables above.\n",
    );
    md
}

fn definitions_block() -> String {
    let mut s = String::from("Definitions:\n\n");
    for line in DEFINITIONS.lines() {
        s.push_str(&format!("> {line}\n"));
    }
    s
}

/// File-name-safe form of a level or object id.
fn file_stem(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The charts of one level: predicted vs true Q scatter (stress, deformation; at most
/// `max_points` samples, evenly strided) and per-object τ bars. Returns the files written.
pub fn write_plots(
    dir: &Path,
    report: &LevelReport,
    scores: &[SampleScore],
    max_points: usize,
) -> Result<Vec<PathBuf>, PlotError> {
    let stem = file_stem(&report.level);
    let stride = scores.len().div_ceil(max_points.max(1)).max(1);
    let label = level_label(&report.level);
    // one colour per test object while they are few enough to tell apart, else one series
    let by_object = report.objects.len() <= 8;
    let series = |f: fn(&SampleScore) -> (f64, f64)| -> Vec<(&str, Vec<(f64, f64)>)> {
        let mut m: BTreeMap<&str, Vec<(f64, f64)>> = BTreeMap::new();
        for s in scores.iter().step_by(stride) {
            m.entry(if by_object {
                s.key.object_id.as_str()
            } else {
                report.level.as_str()
            })
            .or_default()
            .push(f(s));
        }
        m.into_iter().collect()
    };
    let mut files = Vec::new();

    let p = dir.join(format!("{stem}_q_stress.png"));
    plot::scatter_plot(
        &p,
        &format!(
            "Q_stress, {label}: τ_s = {}",
            f2(report.all.tau_stress.value)
        ),
        "true mean von Mises stress (kPa)",
        "predicted (kPa)",
        &series(|s| (s.true_stress_mean * 1e-3, s.pred_stress_mean * 1e-3)),
        true,
    )?;
    files.push(p);

    let p = dir.join(format!("{stem}_q_deformation.png"));
    plot::scatter_plot(
        &p,
        &format!(
            "Q_def, {label}: τ_d = {}",
            f2(report.all.tau_deformation.value)
        ),
        "true mean displacement norm (mm)",
        "predicted (mm)",
        &series(|s| (s.true_def_mean * 1e3, s.pred_def_mean * 1e3)),
        true,
    )?;
    files.push(p);

    let p = dir.join(format!("{stem}_tau_per_object.png"));
    let names: Vec<&str> = report
        .objects
        .iter()
        .map(|o| o.object_id.as_str())
        .collect();
    plot::bar_plot(
        &p,
        &format!("Kendall τ per test object, {label}"),
        "mean τ-b over (modulus, substep) groups",
        &names,
        &[
            (
                "τ_s",
                report
                    .objects
                    .iter()
                    .map(|o| o.summary.tau_stress.value)
                    .collect(),
            ),
            (
                "τ_d",
                report
                    .objects
                    .iter()
                    .map(|o| o.summary.tau_deformation.value)
                    .collect(),
            ),
        ],
    )?;
    files.push(p);
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_of_seen_objects_are_the_grasp_and_modulus_ones_by_any_name() {
        for l in ["split_grasp", "grasp", "moduli", "split_modulus"] {
            assert!(tests_seen_objects(l), "{l}");
        }
        for l in ["split_object", "objects", "split_real", "table2"] {
            assert!(!tests_seen_objects(l), "{l}");
        }
    }

    #[test]
    fn levels_and_paper_values() {
        assert_eq!(canonical_level("grasp"), "split_grasp");
        assert_eq!(canonical_level("split_real"), "split_real");
        assert_eq!(level_label("split_modulus"), "unseen elastic moduli");
        assert_eq!(level_label("split_real"), "unseen real objects");
        assert_eq!(paper_taus("split_object"), Some((0.48, 0.54)));
        assert_eq!(paper_taus("split_real"), None);
        assert_eq!(paper_object("scan-Lemon-02").map(|p| p.1[0]), Some(3.30));
        assert_eq!(paper_object("cuboid-01"), None);
        assert_eq!(file_stem("split grasp/x"), "split_grasp_x");
    }

    #[test]
    fn empty_level_gives_nan_rows_not_a_panic() {
        let r = LevelReport::new("split_grasp", &[], &Options::default(), &BTreeMap::new(), 0);
        let rows = r.metric_rows();
        let tau = rows
            .iter()
            .find(|r| r.metric == "kendall_tau_stress")
            .unwrap();
        assert!(tau.value.is_nan() && tau.n == 0);
        assert!(markdown(&[r], &Options::default()).contains("| – | 0.78 |"));
    }
}
