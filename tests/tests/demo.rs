//! The demo pipeline at a tiny scale, end to end: every stage runs through `make demo`, and the
//! report exists with numeric Kendall τ values, and every table and mesh it wrote reads in Polars,
//! pyarrow, DuckDB and meshio (`tests/python/read_outputs.py`).

mod common;

use std::process::Command;

#[test]
fn tiny_demo_pipeline_writes_a_report_with_numeric_taus() {
    let root = common::manifest_dir().join("..");
    for stage in [
        "meshgen",
        "antipodal",
        "femsim",
        "graphify",
        "train",
        "predict",
        "evaluate",
        "render",
        "refine",
    ] {
        common::bin(stage);
    }
    let dir = tempfile::tempdir().unwrap();
    let demo = dir.path().join("demo");
    let log = common::make_demo_target(
        "demo",
        &demo,
        &[
            "DEMO_FAMILIES=cuboid,ellipsoid,cylinder",
            "DEMO_PER_FAMILY=1",
            "DEMO_VERTICES=200",
            "DEMO_GRASPS=8",
            "DEMO_YOUNGS=5e5",
            "DEMO_SUBSTEPS=10",
            "DEMO_EPOCHS=1",
            "DEMO_MAX_SAMPLES=60",
            "DEMO_MAX_VAL_SAMPLES=30",
            "DEMO_HELDOUT_GRASPS=8",
            "DEMO_REFINE_SELECT=low:1,high:1,random:1",
            "DEMO_REFINE_STEPS=2",
        ],
    );
    let report = std::fs::read_to_string(demo.join("REPORT.md"))
        .unwrap_or_else(|e| panic!("no REPORT.md ({e}):\n{log}"));
    // Table I: the unseen-grasp row's pooled τ_s and τ_d (ours, not the paper's) are numbers in [-1, 1]
    let cells = |l: &str| {
        l.trim()
            .trim_matches('|')
            .split('|')
            .map(|c| c.trim().to_string())
            .collect::<Vec<_>>()
    };
    let header = report
        .lines()
        .find(|l| l.starts_with("| generalisation level"))
        .unwrap_or_else(|| panic!("no Table I header:\n{report}"));
    let header = cells(header);
    let row = report
        .lines()
        .find(|l| l.contains("`split_grasp`") && l.starts_with("| unseen grasps"))
        .unwrap_or_else(|| panic!("no Table I row for the grasp level:\n{report}"));
    let row = cells(row);
    for col in ["τ_s pooled", "τ_d pooled"] {
        let i = header
            .iter()
            .position(|h| h == col)
            .unwrap_or_else(|| panic!("no column {col}: {header:?}"));
        let tau: f64 = row[i]
            .parse()
            .unwrap_or_else(|_| panic!("{col} is {:?}, not a number: {row:?}", row[i]));
        assert!((-1.0..=1.0).contains(&tau), "{col} = {tau}");
    }
    for png in ["plots", "fields", "refine"] {
        let n = std::fs::read_dir(demo.join(png))
            .map(|d| {
                d.filter(|e| {
                    e.as_ref()
                        .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "png"))
                })
                .count()
            })
            .unwrap_or(0);
        assert!(n > 0, "no PNG under {png}/:\n{report}");
    }
    assert!(demo.join("model").join("config.json").exists());
    assert!(
        report.contains("](model/loss.png)"),
        "the report shows the loss curve:\n{report}"
    );
    // the planning check (`evaluate planning`) with its width baseline
    assert!(
        report.contains("planner metric: ") && report.contains("width baseline: "),
        "no planning check in the report:\n{report}"
    );
    // Every table and mesh written, read by the tools users open them in (installed by make setup)
    let python = common::venv_python();
    let read = Command::new(&python)
        .arg(root.join("tests").join("python").join("read_outputs.py"))
        .arg(&demo)
        .args([
            "--objects",
            "3",
            "--grasps",
            "8",
            "--substeps",
            "10",
            "--moduli",
            "1",
        ])
        .output()
        .unwrap_or_else(|e| panic!("{} did not start ({e}): run make setup", python.display()));
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&read.stdout),
        String::from_utf8_lossy(&read.stderr)
    );
    assert!(
        read.status.success(),
        "reading the demo's outputs failed:\n{said}"
    );
    assert!(
        said.contains("stress_true = sims.parquet"),
        "no VTU checked:\n{said}"
    );
    eprintln!("{said}");
}
