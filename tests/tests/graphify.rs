//! End-to-end tests of `graphify` on small hand-made tables (build the binary first:
//! `cargo build --release -p graphify`).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use defgrasp_core::io::{Location, read_table, write_table};
use defgrasp_core::schema::graphs::{self, GraphRow};
use defgrasp_core::schema::grasps::{self, GraspRow};
use defgrasp_core::schema::objects::{self, ObjectRow};
use defgrasp_core::schema::sims::{self, SimRow, SimStatus};

fn bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().parent().unwrap();
    let p = dir.join("graphify");
    assert!(
        p.exists(),
        "{} not built: run `cargo build --release -p graphify`",
        p.display()
    );
    p
}

fn run(dir: &Path, args: &[&str]) -> Output {
    let out = Command::new(bin())
        .current_dir(dir)
        .args(args)
        .output()
        .unwrap();
    eprintln!(
        "argv: graphify {}\nstatus: {}\nstderr:\n{}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn ok(dir: &Path, args: &[&str]) -> String {
    let out = run(dir, args);
    assert!(out.status.success(), "graphify failed");
    String::from_utf8(out.stderr).unwrap()
}

/// The lattice cube of n³ vertices, spacing h, centred at the origin, filed under `category`.
fn cube(id: &str, category: &str, n: usize, h: f64) -> ObjectRow {
    let mut o = defgrasp_testkit::lattice::cube_object(id, n, h);
    o.category = category.into();
    o
}

/// A grasp of a cube of half size `half` from above (approach −z, closing along the object y),
/// pads 0.5 mm inside the faces; `turn` rotates the hand about the approach axis by 90°.
fn grasp(id: &str, grasp_id: u32, half: f64, turn: bool, status: &str) -> GraspRow {
    // columns: hand x, y, z in the object frame
    let (x, y) = if turn {
        ([0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    } else {
        ([1.0, 0.0, 0.0], [0.0, -1.0, 0.0])
    };
    let z = [0.0, 0.0, -1.0];
    let t = [0.0, 0.0, 0.0854];
    let pose = [
        x[0], y[0], z[0], t[0], x[1], y[1], z[1], t[1], x[2], y[2], z[2], t[2], 0.0, 0.0, 0.0, 1.0,
    ];
    let q = 0.044442 - half + 0.0005;
    GraspRow {
        object_id: id.into(),
        grasp_id,
        pose,
        width: 2.0 * half,
        finger_q: [q, q],
        contacts: [0.0; 6],
        status: status.into(),
    }
}

/// A ramp of `defgrasp_testkit::sims::ramp_sims` whose last substep has `status`.
fn ramp(
    id: &str,
    grasp_id: u32,
    e: f64,
    n_vertices: usize,
    n_substeps: u16,
    status: SimStatus,
) -> Vec<SimRow> {
    let mut rows = defgrasp_testkit::sims::ramp_sims(id, grasp_id, e, n_vertices, n_substeps);
    rows.last_mut().expect("at least one substep").status = status;
    rows
}

/// objects.parquet, grasps.parquet and sims/ (two shards): 3 cubes in 2 categories, 4 grasps
/// each, 2 moduli, 5 substeps; grasp 3 of `c0` slips at its last substep under E = 5e6.
fn fixture(dir: &Path) {
    let objs = vec![
        cube("c0", "cuboid", 7, 0.005),
        cube("c1", "cuboid", 5, 0.0075),
        cube("s0", "sphere", 6, 0.006),
    ];
    let mut gr = vec![];
    let mut sm = vec![];
    for o in &objs {
        let half = o.vertices.iter().map(|v| v[0]).fold(0.0, f64::max);
        for g in 0..4 {
            gr.push(grasp(&o.object_id, g, half, g % 2 == 1, "ok"));
            for e in [5e5, 5e6] {
                let status = if o.object_id == "c0" && g == 3 && e == 5e6 {
                    SimStatus::Slip
                } else {
                    SimStatus::Ok
                };
                sm.extend(ramp(&o.object_id, g, e, o.vertices.len(), 5, status));
            }
        }
    }
    write_table(
        &Location::Path(dir.join("objects.parquet")),
        &objects::to_batch(&objs),
    )
    .unwrap();
    write_table(
        &Location::Path(dir.join("grasps.parquet")),
        &grasps::to_batch(&gr),
    )
    .unwrap();
    std::fs::create_dir(dir.join("sims")).unwrap();
    let half = sm.len() / 2;
    write_table(
        &Location::Path(dir.join("sims/part-000.parquet")),
        &sims::to_batch(&sm[..half]),
    )
    .unwrap();
    write_table(
        &Location::Path(dir.join("sims/part-001.parquet")),
        &sims::to_batch(&sm[half..]),
    )
    .unwrap();
}

const INPUTS: [&str; 6] = [
    "--objects",
    "objects.parquet",
    "--grasps",
    "grasps.parquet",
    "--sims",
    "sims",
];

fn args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    INPUTS
        .iter()
        .copied()
        .chain(extra.iter().copied())
        .collect()
}

fn rows(path: &Path) -> Vec<GraphRow> {
    read_table(&Location::Path(path.to_path_buf()), Some(&graphs::spec()))
        .unwrap()
        .rows(graphs::from_batch)
        .unwrap()
}

#[test]
fn help_names_units_and_examples() {
    let dir = tempfile::tempdir().unwrap();
    let help = String::from_utf8(run(dir.path(), &["--help"]).stdout).unwrap();
    for s in [
        "--contact-radius",
        "metres",
        "--pad-spacing",
        "--test-objects",
        "--shard",
        "--seed",
        "Examples:",
    ] {
        assert!(help.contains(s), "help lacks '{s}':\n{help}");
    }
}

#[test]
fn builds_graphs_excludes_unstable_rows_and_writes_metadata() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    let err = ok(dir.path(), &args(&["-o", "graphs.parquet", "--seed", "3"]));
    assert!(
        err.contains("graphify: 23 rows from 120 sims rows, 1 excluded: 1 slip"),
        "{err}"
    );
    assert!(err.contains("split rows train/test"), "{err}");
    let r = rows(&dir.path().join("graphs.parquet"));
    assert_eq!(r.len(), 23);
    assert!(
        !r.iter()
            .any(|r| r.object_id == "c0" && r.grasp_id == 3 && r.youngs_modulus == 5e6)
    );
    for row in &r {
        let n = row.n_object as usize;
        assert_eq!(
            row.node_type.len(),
            n + 2 * 792,
            "default pad mesh: 792 vertices per pad"
        );
        assert!(
            !row.contact_edges.is_empty(),
            "pads 0.5 mm inside the faces touch the cube"
        );
        assert!(
            row.contact_edges
                .iter()
                .all(|e| (e[0] as usize) < n && e[1] as usize >= n)
        );
        assert_eq!(row.substep, vec![1, 2, 3, 4, 5]);
        assert_eq!(row.stress[2][n - 1], 3000.0 + (n - 1) as f32);
    }
    let t = read_table(&Location::Path(dir.path().join("graphs.parquet")), None).unwrap();
    assert_eq!(
        t.metadata.get("defgrasp.stage").map(String::as_str),
        Some("graphify")
    );
    assert_eq!(
        t.metadata.get("defgrasp.seed").map(String::as_str),
        Some("3")
    );
    assert_eq!(
        t.metadata
            .get("defgrasp.graphify.contact_radius")
            .map(String::as_str),
        Some("0.005")
    );
}

#[test]
fn same_seed_same_rows_and_stdout_streams() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    ok(dir.path(), &args(&["-o", "a.parquet"]));
    let out = run(dir.path(), &args(&["-o", "-", "-q"]));
    assert!(out.status.success());
    assert!(out.stderr.is_empty(), "--quiet prints nothing");
    std::fs::write(dir.path().join("b.arrow"), &out.stdout).unwrap();
    assert_eq!(
        rows(&dir.path().join("a.parquet")),
        rows(&dir.path().join("b.arrow"))
    );
    ok(
        dir.path(),
        &args(&["-o", "c.parquet", "--seed", "9", "-j", "1"]),
    );
    let (a, c) = (
        rows(&dir.path().join("a.parquet")),
        rows(&dir.path().join("c.parquet")),
    );
    let key = |r: &GraphRow| {
        (
            r.split_grasp.clone(),
            r.split_modulus.clone(),
            r.split_object.clone(),
        )
    };
    assert_ne!(
        a.iter().map(key).collect::<Vec<_>>(),
        c.iter().map(key).collect::<Vec<_>>(),
        "another seed, other splits"
    );
}

#[test]
fn sims_from_stdin_give_the_same_rows() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    ok(dir.path(), &args(&["-o", "files.parquet"]));
    // one .arrow file of all sims; the IPC file format is the stream format between a header
    // (magic, zero padding) and a footer, so dropping the header gives the stream stdin expects
    let t = read_table(&Location::Path(dir.path().join("sims")), None).unwrap();
    write_table(&Location::Path(dir.path().join("all.arrow")), &t.concat()).unwrap();
    let bytes = std::fs::read(dir.path().join("all.arrow")).unwrap();
    assert_eq!(&bytes[..6], b"ARROW1");
    let header = 6 + bytes[6..].iter().position(|&b| b != 0).unwrap();
    let mut child = Command::new(bin())
        .current_dir(dir.path())
        .args([
            "--objects",
            "objects.parquet",
            "--grasps",
            "grasps.parquet",
            "--sims",
            "-",
            "-o",
            "stdin.parquet",
        ])
        .stdin(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    let _ = child.stdin.take().unwrap().write_all(&bytes[header..]); // a failure shows in stderr below
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("23 rows from 120 sims rows, 1 excluded"),
        "{err}"
    );
    let k = |r: &GraphRow| (r.object_id.clone(), r.grasp_id, r.youngs_modulus.to_bits());
    let mut a = rows(&dir.path().join("files.parquet"));
    let mut b = rows(&dir.path().join("stdin.parquet"));
    a.sort_by_key(k);
    b.sort_by_key(k);
    assert_eq!(a, b);
}

#[test]
fn shards_partition_the_rows_and_agree_on_splits() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    ok(dir.path(), &args(&["-o", "all.parquet"]));
    std::fs::create_dir(dir.path().join("out")).unwrap();
    ok(
        dir.path(),
        &args(&["-o", "out/part-0.parquet", "--shard", "0/2"]),
    );
    ok(
        dir.path(),
        &args(&["-o", "out/part-1.parquet", "--shard", "1/2"]),
    );
    let mut all = rows(&dir.path().join("all.parquet"));
    let mut parts = rows(&dir.path().join("out"));
    let k = |r: &GraphRow| (r.object_id.clone(), r.grasp_id, r.youngs_modulus.to_bits());
    all.sort_by_key(k);
    parts.sort_by_key(k);
    assert_eq!(parts, all);
}

#[test]
fn test_objects_override_the_object_split() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    let err = ok(
        dir.path(),
        &args(&["-o", "g.parquet", "--test-objects", "s0,c1"]),
    );
    assert!(err.contains("given, test: c1, s0"), "{err}");
    for r in rows(&dir.path().join("g.parquet")) {
        assert_eq!(
            r.split_object == "test",
            r.object_id != "c0",
            "{}",
            r.object_id
        );
    }
    let out = run(
        dir.path(),
        &args(&["-o", "h.parquet", "--test-objects", "nope"]),
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("test object 'nope' is not in objects"));
    assert!(!dir.path().join("h.parquet").exists());
}

#[test]
fn bad_inputs_exit_2_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    // sims of an object the objects table lacks
    write_table(
        &Location::Path(dir.path().join("one.parquet")),
        &objects::to_batch(&[cube("c0", "cuboid", 7, 0.005)]),
    )
    .unwrap();
    let out = run(
        dir.path(),
        &[
            "--objects",
            "one.parquet",
            "--grasps",
            "grasps.parquet",
            "--sims",
            "sims",
            "-o",
            "x.parquet",
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("reading 'sims'")
            && e.contains("object 'c1'")
            && e.contains("no row in objects"),
        "{e}"
    );
    // a grasps table given as sims: the first missing column is named
    let out = run(
        dir.path(),
        &[
            "--objects",
            "objects.parquet",
            "--grasps",
            "grasps.parquet",
            "--sims",
            "grasps.parquet",
            "-o",
            "x.parquet",
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("grasps.parquet") && e.contains("missing column 'youngs_modulus'"),
        "{e}"
    );
    assert!(!dir.path().join("x.parquet").exists());
}

/// The names in `dir` that start with `prefix`.
fn names_with(dir: &Path, prefix: &str) -> Vec<String> {
    common::names_in(dir)
        .into_iter()
        .filter(|n| n.starts_with(prefix))
        .collect()
}

#[test]
fn killed_with_its_table_unrenamed_graphify_leaves_no_output() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    let mut cmd = Command::new(bin());
    cmd.current_dir(dir.path()).args(args(&["-o", "g.parquet"]));
    common::kill_at_rename_pause(cmd);
    assert!(
        !dir.path().join("g.parquet").exists(),
        "a killed graphify left g.parquet"
    );
    let left = names_with(dir.path(), ".g.parquet.");
    assert_eq!(left.len(), 1, "the killed run's temporary file: {left:?}");
    assert!(left[0].ends_with(".partial"), "{left:?}");
    // the next run writes the table and removes what the killed one left
    ok(dir.path(), &args(&["-o", "g.parquet"]));
    assert_eq!(rows(&dir.path().join("g.parquet")).len(), 23);
    assert_eq!(names_with(dir.path(), ".g.parquet."), Vec::<String>::new());
}

#[test]
fn a_full_disk_is_a_clear_error_and_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    std::fs::create_dir(dir.path().join("out")).unwrap();
    common::expect_full_disk(
        dir.path(),
        64,
        "graphify",
        &args(&["-o", "out/g.parquet"]),
        "out/g.parquet",
    );
}

#[test]
fn every_substep_keeps_the_last_and_every_kth_before_it() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    ok(dir.path(), &args(&["-o", "all.parquet"]));
    ok(
        dir.path(),
        &args(&["-o", "thin.parquet", "--every-substep", "2"]),
    );
    let (all, thin) = (
        rows(&dir.path().join("all.parquet")),
        rows(&dir.path().join("thin.parquet")),
    );
    assert_eq!(all.len(), thin.len());
    for (a, t) in all.iter().zip(&thin) {
        assert_eq!(a.substep, vec![1, 2, 3, 4, 5]);
        assert_eq!(t.substep, vec![1, 3, 5]);
        for (j, &k) in [0usize, 2, 4].iter().enumerate() {
            assert_eq!(t.force[j], a.force[k]);
            assert_eq!(t.stress[j], a.stress[k]);
            assert_eq!(t.displacement[j], a.displacement[k]);
        }
        assert_eq!(t.position, a.position, "the graph itself is the same");
    }
    let size = |f: &str| std::fs::metadata(dir.path().join(f)).unwrap().len();
    assert!(size("thin.parquet") < size("all.parquet"));
    let out = run(
        dir.path(),
        &args(&["-o", "x.parquet", "--every-substep", "0"]),
    );
    assert_eq!(out.status.code(), Some(2));
}
