//! `cargo bench -p defgrasp-eval --bench evaluate`: the cost of scoring 100k samples the way the
//! `evaluate` binary does (Parquet decode, join, per-sample reduction, grouping, τ, planner metric,
//! metrics rows), plus Kendall τ and Chamfer figures. Prints a table.
//!
//! Scale with `DEFGRASP_BENCH_SAMPLES` (default 100000 = 20 objects × 100 grasps × 50 substeps,
//! one modulus) and `DEFGRASP_BENCH_VERTICES` (default 400 per object).

use std::collections::BTreeMap;
use std::time::Instant;

use defgrasp_core::io::{IoError, Location, stream_batches, write_table};
use defgrasp_core::rng::{RngExt, stream};
use defgrasp_core::schema::keys::sample_keys;
use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_core::schema::preds::{self, PredRow};
use defgrasp_core::schema::sims::{self, SimRow};
use defgrasp_eval::Scorer;
use defgrasp_eval::chamfer::{self, Cloud};
use defgrasp_eval::fields::FieldColumns;
use defgrasp_eval::kendall::{kendall_counts_naive, kendall_tau_b};
use defgrasp_eval::report::LevelReport;
use defgrasp_eval::score::{PredBatch, STRESS_MASK_PA};
use defgrasp_eval::table::Options;

fn env_usize(k: &str, default: usize) -> usize {
    std::env::var(k)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn rows(samples: usize, n_vertices: usize) -> (Vec<PredRow>, Vec<SimRow>) {
    let (objects, substeps) = (20usize, 50usize);
    let grasps = samples.div_ceil(objects * substeps).max(1);
    let mut p = Vec::with_capacity(samples);
    let mut t = Vec::with_capacity(samples);
    'outer: for o in 0..objects {
        for g in 0..grasps {
            let mut rng = stream(0, &format!("bench-{o}-{g}"));
            let k: f32 = 0.5 + rng.random::<f32>();
            for s in 1..=substeps {
                if t.len() == samples {
                    break 'outer;
                }
                let f = s as f32 / substeps as f32;
                let stress: Vec<f32> = (0..n_vertices)
                    .map(|v| 2000.0 * k * f * (1.0 + 0.5 * ((v as f32) * 0.37).sin()))
                    .collect();
                let disp: Vec<[f32; 3]> = (0..n_vertices)
                    .map(|v| [1e-3 * k * f, 2e-4 * ((v as f32) * 0.11).cos(), 0.0])
                    .collect();
                let noise = 1.0 + 0.2 * (rng.random::<f32>() - 0.5);
                let id = format!("object-{o:02}");
                p.push(PredRow {
                    object_id: id.clone(),
                    grasp_id: g as u32,
                    youngs_modulus: 5e5,
                    substep: s as u16,
                    split: "test".into(),
                    stress: stress.iter().map(|x| x * noise).collect(),
                    displacement: disp.iter().map(|u| u.map(|c| c * noise)).collect(),
                });
                t.push(SimRow {
                    object_id: id,
                    grasp_id: g as u32,
                    youngs_modulus: 5e5,
                    poisson_ratio: 0.3,
                    substep: s as u16,
                    force: 15.0 * f as f64,
                    stress,
                    displacement: disp,
                    finger_disp: [0.0; 2],
                    finger_force: [7.5 * f as f64; 2],
                    strain_energy: 0.0,
                    newton_iters: 3,
                    status: defgrasp_core::schema::sims::SimStatus::Ok,
                });
            }
        }
    }
    (p, t)
}

fn cube(id: &str, size: f64) -> ObjectRow {
    let vertices: Vec<[f64; 3]> = (0..8u32)
        .map(|i| {
            [(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64].map(|c| (c - 0.5) * size)
        })
        .collect();
    let q = |a: u32, b: u32, c: u32, d: u32| [[a, b, c], [a, c, d]];
    ObjectRow {
        object_id: id.into(),
        category: "cuboid".into(),
        params: "{}".into(),
        vertices,
        tets: vec![
            [0, 1, 3, 7],
            [0, 3, 2, 7],
            [0, 2, 6, 7],
            [0, 6, 4, 7],
            [0, 4, 5, 7],
            [0, 5, 1, 7],
        ],
        surface_faces: [
            q(0, 2, 3, 1),
            q(4, 5, 7, 6),
            q(0, 1, 5, 4),
            q(2, 6, 7, 3),
            q(0, 4, 6, 2),
            q(1, 3, 7, 5),
        ]
        .concat(),
        is_surface: vec![true; 8],
        volume: size.powi(3),
        min_dihedral_deg: 0.0,
        max_dihedral_deg: 0.0,
        volume_error: 0.0,
        hausdorff: 0.0,
        edge_length: size,
    }
}

fn main() {
    let samples = env_usize("DEFGRASP_BENCH_SAMPLES", 100_000);
    let n_vertices = env_usize("DEFGRASP_BENCH_VERTICES", 400);
    println!(
        "evaluate benchmark: {samples} samples × {n_vertices} vertices, {} threads",
        rayon::current_num_threads()
    );
    println!("{:<52} {:>10} {:>14}", "phase", "seconds", "rate");

    let dir = tempfile::tempdir().expect("temp dir");
    // shards of 8192 rows, as a sharded `predict` / `femsim` run writes them
    let (pl, tl) = (
        Location::Path(dir.path().join("preds")),
        Location::Path(dir.path().join("sims")),
    );
    {
        let (p, t) = rows(samples, n_vertices);
        for d in ["preds", "sims"] {
            std::fs::create_dir_all(dir.path().join(d)).unwrap();
        }
        for (k, chunk) in p.chunks(8192).enumerate() {
            write_table(
                &Location::Path(
                    dir.path()
                        .join("preds")
                        .join(format!("part-{k:04}.parquet")),
                ),
                &preds::to_batch(chunk),
            )
            .unwrap();
        }
        for (k, chunk) in t.chunks(8192).enumerate() {
            write_table(
                &Location::Path(dir.path().join("sims").join(format!("part-{k:04}.parquet"))),
                &sims::to_batch(chunk),
            )
            .unwrap();
        }
    }
    let values = (samples * n_vertices * 4 * 2) as f64;
    let line = |what: &str, secs: f64, rate: String| println!("{what:<52} {secs:>10.3} {rate:>14}");

    // as the binary does it: stream both tables, fields scored in place in the Arrow buffers
    let t0 = Instant::now();
    let mut scorer = Scorer::empty(STRESS_MASK_PA);
    stream_batches(
        &pl,
        Some(&preds::spec()),
        None,
        |b| -> Result<(), IoError> {
            scorer
                .add_preds(PredBatch::from_batch(&b).unwrap(), |_| true)
                .unwrap();
            Ok(())
        },
    )
    .unwrap();
    let t_index = t0.elapsed().as_secs_f64();
    line(
        "preds: decode, index by key",
        t_index,
        format!("{:.0} Mval/s", values / 2.0 / t_index / 1e6),
    );

    let columns = [
        "object_id",
        "grasp_id",
        "youngs_modulus",
        "substep",
        "stress",
        "displacement",
    ];
    let td = Instant::now();
    stream_batches(
        &tl,
        Some(&sims::spec()),
        Some(&columns),
        |_| -> Result<(), IoError> { Ok(()) },
    )
    .unwrap();
    let t_decode = td.elapsed().as_secs_f64();

    let t2 = Instant::now();
    stream_batches(
        &tl,
        Some(&sims::spec()),
        Some(&columns),
        |b| -> Result<(), IoError> {
            scorer
                .add_truth_fields(
                    &sample_keys(&b).unwrap(),
                    &FieldColumns::from_batch(&b).unwrap(),
                )
                .unwrap();
            Ok(())
        },
    )
    .unwrap();
    let scores = scorer.finish().unwrap();
    let t_join = t2.elapsed().as_secs_f64();
    line(
        "truth: decode, join, per-sample reduction",
        t_join,
        format!("{:.0} Mval/s", values / 2.0 / t_join / 1e6),
    );
    line(
        "  (truth Parquet decode alone, not in the total)",
        t_decode,
        String::new(),
    );
    assert_eq!(scores.len(), samples);

    let t3 = Instant::now();
    let report = LevelReport::new(
        "split_grasp",
        &scores,
        &Options::default(),
        &BTreeMap::new(),
        0,
    );
    let rows = report.metric_rows();
    let t_agg = t3.elapsed().as_secs_f64();
    line(
        &format!(
            "group τ ({} groups), pooled τ, MAE, planner, rows",
            report.all.groups
        ),
        t_agg,
        format!("{} rows", rows.len()),
    );
    let total = t_index + t_join + t_agg;
    line(
        "total: 100k-sample scoring as `evaluate` does it",
        total,
        format!("{:.0} k/s", samples as f64 / total / 1e3),
    );
    println!(
        "  (τ_s {:.3}, τ_d {:.3}, MAE {:.4} mm)",
        report.all.tau_stress.value,
        report.all.tau_deformation.value,
        report.all.mae_deformation_mm.value
    );

    println!();
    let mut rng = stream(1, "bench-kendall");
    let x: Vec<f64> = (0..1_000_000)
        .map(|_| (rng.random::<f64>() * 1000.0).floor())
        .collect();
    let y: Vec<f64> = x
        .iter()
        .map(|v| v + (rng.random::<f64>() * 300.0).floor())
        .collect();
    let t = Instant::now();
    let tau = kendall_tau_b(&x, &y);
    line(
        "Kendall τ-b, n = 1e6 with ties (Knight)",
        t.elapsed().as_secs_f64(),
        format!("τ = {tau:.3}"),
    );
    let n = 20_000;
    let t = Instant::now();
    let fast = kendall_tau_b(&x[..n], &y[..n]);
    let tf = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let slow = kendall_counts_naive(&x[..n], &y[..n]).unwrap().tau_b();
    let ts = t.elapsed().as_secs_f64();
    assert_eq!(fast, slow);
    line("Kendall τ-b, n = 2e4: Knight", tf, String::new());
    line(
        "Kendall τ-b, n = 2e4: O(n²) pairs",
        ts,
        format!("{:.0}× slower", ts / tf),
    );

    println!();
    for samples in [2_000usize, 10_000, 50_000] {
        let (a, b) = (cube("a", 0.05), cube("b", 0.06));
        let t = Instant::now();
        let (ca, cb) = (Cloud::new(&a, samples, 0), Cloud::new(&b, samples, 0));
        let tb = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let d = ca.chamfer(&cb).sum();
        let tq = t.elapsed().as_secs_f64();
        line(
            &format!("Chamfer, {samples} samples: sample + k-d trees"),
            tb,
            String::new(),
        );
        line(
            &format!("Chamfer, {samples} samples: 2 × {samples} queries"),
            tq,
            format!("d_C {:.2} mm", d * 1e3),
        );
        let floor = chamfer::sampling_floor(&a, samples, 0);
        println!(
            "{:<52} {:>10} {:>14}",
            format!("  floor (50 mm cube vs itself, {samples} samples)"),
            "",
            format!("{:.2} mm", floor * 1e3)
        );
    }
}
