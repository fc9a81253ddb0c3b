//! The grasp-planning check of DefGraspNets §VII from `femsim` ground truth: ground-truth Q of
//! the five groups of the paper's box plots (all candidates, low, low refined, high, high
//! refined) as a Markdown table and a PNG box plot, and the planner metric (the fraction of the
//! predicted low/high grasps that are among the true lowest/highest 30 % of the candidates).
//!
//! `cargo run --release -p refine --example planner_table -- ALL_SIMS REFINED REFINED_SIMS OBJECTIVE OUT.png [GRASPS [OBJECTS]]`
//! with ALL_SIMS the `sims` of every candidate, REFINED the output of `refine`, REFINED_SIMS
//! `femsim` run on it, OBJECTIVE `mean-deformation`, `mean-residual-deformation` (which needs
//! OBJECTS, the `objects` table, for the rest positions) or `mean-stress`. Q is taken at the last
//! substep (the largest force). With GRASPS, the candidates' `grasps` table, it also prints the
//! metric of a baseline that needs no model: the candidates ranked by their antipodal width
//! (narrowest = low), with as many picks per end as the model's low group. A planning model is
//! worth its cost only where it beats that ranking.

use std::collections::HashMap;

use defgrasp_core::io::{Location, read_rows};
use defgrasp_core::schema::grasps::{self, GraspRow};
use defgrasp_core::schema::objects;
use defgrasp_core::schema::refined::{self, RefinedRow};
use defgrasp_core::schema::sims::{self, SimRow};
use defgrasp_eval::planner::{PlannerHits, planner_hits};
use defgrasp_eval::rigid::residual_mean;
use nalgebra::Point3;
use plotters::prelude::*;

fn truth(
    path: &str,
    objective: &str,
    rest: &HashMap<String, Vec<Point3<f64>>>,
) -> HashMap<(String, u32), f64> {
    let rows: Vec<SimRow> =
        read_rows(&Location::parse(path), &sims::spec(), sims::from_batch).expect("sims");
    let mut last: HashMap<(String, u32), SimRow> = HashMap::new();
    for r in rows {
        let k = (r.object_id.clone(), r.grasp_id);
        if last.get(&k).is_none_or(|o| o.substep < r.substep) {
            last.insert(k, r);
        }
    }
    // a ramp that failed (slip, lost contact, ...) is not a grasp at the full force: its earlier
    // substeps are `ok` rows at smaller forces, and would enter the groups with a smaller Q
    let failed = last.values().filter(|r| r.status != "ok").count();
    if failed > 0 {
        eprintln!("{path}: {failed} grasps left out, their ramps did not end `ok`");
    }
    last.into_iter()
        .filter(|(_, r)| r.status == "ok")
        .map(|(k, r)| {
            let n = r.stress.len() as f64;
            let q = match objective {
                "mean-stress" => r.stress.iter().map(|&s| s as f64).sum::<f64>() / n,
                "mean-residual-deformation" => {
                    let x = rest
                        .get(&r.object_id)
                        .expect("OBJECTS holds every object of the sims");
                    residual_mean(x, r.displacement.as_flattened())
                }
                _ => {
                    r.displacement
                        .iter()
                        .map(|d| (d.iter().map(|&x| (x as f64).powi(2)).sum::<f64>()).sqrt())
                        .sum::<f64>()
                        / n
                }
            };
            (k, q)
        })
        .collect()
}

/// The size of the true lowest (highest) 30 % of `n` candidates, at least 1.
fn true_extremes(n: usize) -> usize {
    ((0.3 * n as f64).round() as usize).max(1)
}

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

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (all_path, refined_path, rsims_path, objective, png) =
        (&a[1], &a[2], &a[3], a[4].as_str(), &a[5]);
    let rest: HashMap<String, Vec<Point3<f64>>> = match a.get(7) {
        Some(p) => read_rows(&Location::parse(p), &objects::spec(), objects::from_batch)
            .expect("objects")
            .into_iter()
            .map(|o| {
                let v = o.vertices.iter().map(|&v| Point3::from(v)).collect();
                (o.object_id, v)
            })
            .collect(),
        None => {
            assert!(
                objective != "mean-residual-deformation",
                "mean-residual-deformation needs the objects table (7th argument)"
            );
            HashMap::new()
        }
    };
    let all = truth(all_path, objective, &rest);
    let rsims = truth(rsims_path, objective, &rest);
    let rows: Vec<RefinedRow> = read_rows(
        &Location::parse(refined_path),
        &refined::spec(),
        refined::from_batch,
    )
    .expect("refined");
    let group = |g: &str, stage: &str| -> Vec<f64> {
        rows.iter()
            .filter(|r| r.group == g && r.stage == stage)
            .filter_map(|r| {
                rsims
                    .get(&(r.grasp.object_id.clone(), r.grasp.grasp_id))
                    .copied()
            })
            .collect()
    };
    let all_q: Vec<f64> = all.values().copied().collect();
    let groups = [
        ("all", all_q.clone()),
        ("low", group("low", "before")),
        ("low refined", group("low", "after")),
        ("high", group("high", "before")),
        ("high refined", group("high", "after")),
    ];
    println!("| group | n | min | q1 | median | q3 | max | mean |");
    println!("|---|---|---|---|---|---|---|---|");
    for (name, v) in &groups {
        if v.is_empty() {
            println!("| {name} | 0 | | | | | | |");
            continue;
        }
        let q = quantiles(v);
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        println!(
            "| {name} | {} | {:.4e} | {:.4e} | {:.4e} | {:.4e} | {:.4e} | {mean:.4e} |",
            v.len(),
            q[0],
            q[1],
            q[2],
            q[3],
            q[4]
        );
    }
    for g in ["low", "high", "random"] {
        let v: Vec<&RefinedRow> = rows
            .iter()
            .filter(|r| r.group == g && r.stage == "after")
            .collect();
        if v.is_empty() {
            continue;
        }
        let m =
            |f: &dyn Fn(&RefinedRow) -> f64| v.iter().map(|r| f(r)).sum::<f64>() / v.len() as f64;
        println!(
            "predicted Q, group {g}: mean before {:.4e}, after {:.4e} ({} refined)",
            m(&|r| r.q_pred_before),
            m(&|r| r.q_pred_after),
            v.iter().filter(|r| r.refine_status == "refined").count()
        );
    }
    // planner metric: predicted extremes among the true lowest / highest 30 % of the candidates
    let mut per_object: HashMap<&str, Vec<f64>> = HashMap::new();
    for ((o, _), q) in &all {
        per_object.entry(o.as_str()).or_default().push(*q);
    }
    let (mut hits, mut n) = (0, 0);
    for r in rows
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
        n += 1;
    }
    println!(
        "\nplanner metric: {hits}/{n} = {:.0} % of the predicted low/high grasps are among the true lowest/highest 30 % (paper: 88 %)",
        100.0 * hits as f64 / n.max(1) as f64
    );
    if let Some(path) = a.get(6) {
        let candidates: Vec<GraspRow> =
            read_rows(&Location::parse(path), &grasps::spec(), grasps::from_batch).expect("grasps");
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
            let k = rows
                .iter()
                .filter(|r| r.grasp.object_id == o && r.group == "low" && r.stage == "before")
                .count();
            let m = true_extremes(q.len());
            total.add(planner_hits(&width, &q, k, m));
        }
        println!(
            "width baseline: {}/{} = {:.0} % of the narrowest/widest candidates are among the true lowest/highest 30 %",
            total.low + total.high,
            2 * total.k,
            100.0 * total.fraction()
        );
    }

    let lo = groups
        .iter()
        .flat_map(|g| g.1.iter())
        .copied()
        .fold(f64::INFINITY, f64::min);
    let hi = groups
        .iter()
        .flat_map(|g| g.1.iter())
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    let root = BitMapBackend::new(png, (800, 500)).into_drawing_area();
    root.fill(&WHITE).unwrap();
    let labels: Vec<&str> = groups.iter().map(|g| g.0).collect();
    let pad = 0.05 * (hi - lo).max(1e-12);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("ground-truth {objective} (femsim) by group"),
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(80)
        .build_cartesian_2d(
            labels.into_segmented(),
            (lo - pad) as f32..(hi + pad) as f32,
        )
        .unwrap();
    chart
        .configure_mesh()
        .x_label_formatter(&|x| match x {
            SegmentValue::CenterOf(s) | SegmentValue::Exact(s) => s.to_string(),
            SegmentValue::Last => String::new(),
        })
        .y_desc(if objective == "mean-stress" {
            "Q (Pa)"
        } else {
            "Q (m)"
        })
        .draw()
        .unwrap();
    for (name, v) in groups.iter() {
        if v.is_empty() {
            continue;
        }
        let vals: Vec<f32> = v.iter().map(|&x| x as f32).collect();
        let quart = Quartiles::new(&vals);
        chart
            .draw_series(std::iter::once(Boxplot::new_vertical(
                SegmentValue::CenterOf(name),
                &quart,
            )))
            .unwrap();
    }
    root.present().unwrap();
    println!("box plot: {png}");
}
