//! `make demo-ceiling` at a tiny scale: femsim scored against itself (`pipelines/jitter.py`). At
//! zero shift every τ is 1 and every error 0; a shift moves each grasp by exactly that distance
//! across its closing axis and leaves its rotation; bad input is one line and exit status 2.

mod common;

use std::path::Path;
use std::process::Command;

use defgrasp_core::io::{Location, read_rows};
use defgrasp_core::schema::grasps::{self, GraspRow};
use defgrasp_core::schema::metrics::{self, MetricRow};

fn jitter(args: &[&str]) -> std::process::Output {
    let script = common::manifest_dir()
        .join("..")
        .join("pipelines")
        .join("jitter.py");
    let python = common::venv_python();
    Command::new(&python)
        .arg(script)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{} did not start ({e}): run make setup", python.display()))
}

fn read_grasps(path: &Path) -> Vec<GraspRow> {
    read_rows(
        &Location::Path(path.to_path_buf()),
        &grasps::spec(),
        grasps::from_batch,
    )
    .unwrap()
}

#[test]
fn demo_ceiling_at_zero_shift_is_femsim_itself_and_a_shift_moves_grasps_across_the_closing_axis() {
    for stage in ["meshgen", "antipodal", "femsim", "evaluate"] {
        common::bin(stage);
    }
    let dir = tempfile::tempdir().unwrap();
    let demo = dir.path().join("demo");
    let log = common::make_demo_target(
        "demo-ceiling",
        &demo,
        &[
            "DEMO_FAMILIES=cuboid,ellipsoid",
            "DEMO_PER_FAMILY=1",
            "DEMO_VERTICES=200",
            "DEMO_FRESH_GRASPS=6",
            "DEMO_FRESH_SUBSTEPS=3",
            "DEMO_YOUNGS=5e5",
            "DEMO_CEILING_SHIFT=0",
        ],
    );
    let rows: Vec<MetricRow> = read_rows(
        &Location::Path(demo.join("ceiling").join("metrics.parquet")),
        &metrics::spec(),
        metrics::from_batch,
    )
    .unwrap();
    let all = |m: &str| {
        rows.iter()
            .find(|r| r.group == "all" && r.metric == m)
            .unwrap_or_else(|| panic!("no metric {m} in:\n{log}"))
    };
    // τ as scipy computes it is 1 − 1 ulp for a perfect ranking
    for m in [
        "kendall_tau_stress",
        "kendall_tau_deformation",
        "kendall_tau_residual",
        "kendall_tau_deformation_pooled",
    ] {
        assert!((all(m).value - 1.0).abs() < 1e-12, "{m} = {}", all(m).value);
    }
    assert_eq!(all("mae_deformation_mm").value, 0.0);
    assert_eq!(all("mae_stress_kpa").value, 0.0);
    assert!(all("kendall_tau_stress").n >= 2, "groups ranked");

    // a shift moves every pose by exactly that distance, across the closing axis (the hand's y,
    // column 1 of the row-major rotation), with the rotation unchanged
    let fresh = demo.join("fresh").join("grasps.parquet");
    let moved = dir.path().join("moved.parquet");
    let run = jitter(&[
        "grasps",
        fresh.to_str().unwrap(),
        moved.to_str().unwrap(),
        "--shift",
        "0.001",
        "--seed",
        "3",
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let (a, b) = (read_grasps(&fresh), read_grasps(&moved));
    assert_eq!(a.len(), b.len());
    for (a, b) in a.iter().zip(&b) {
        assert_eq!((&a.object_id, a.grasp_id), (&b.object_id, b.grasp_id));
        for r in 0..3 {
            for c in 0..3 {
                assert_eq!(a.pose[4 * r + c], b.pose[4 * r + c], "rotation of {a:?}");
            }
        }
        let d: Vec<f64> = (0..3)
            .map(|r| b.pose[4 * r + 3] - a.pose[4 * r + 3])
            .collect();
        let len = d.iter().map(|x| x * x).sum::<f64>().sqrt();
        let along_y: f64 = (0..3).map(|r| d[r] * a.pose[4 * r + 1]).sum();
        assert!((len - 0.001).abs() < 1e-12, "moved {len} m");
        assert!(along_y.abs() < 1e-12, "{along_y} m along the closing axis");
    }

    // bad input: one line naming the file, status 2, no output
    let missing = dir.path().join("missing.parquet");
    let out = dir.path().join("never.parquet");
    let run = jitter(&[
        "grasps",
        missing.to_str().unwrap(),
        out.to_str().unwrap(),
        "--shift",
        "0.001",
    ]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(
        err.contains("missing.parquet") && err.trim().lines().count() == 1,
        "{err}"
    );
    let run = jitter(&[
        "grasps",
        fresh.to_str().unwrap(),
        out.to_str().unwrap(),
        "--shift",
        "-0.001",
    ]);
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("--shift"));
    // a sims table without the status column is not a sims table
    let run = jitter(&["as-preds", fresh.to_str().unwrap(), out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(err.contains("missing column"), "{err}");
    assert!(!out.exists());
}
