//! End-to-end tests of `antipodal` on small hand-made surface meshes (build the binary first:
//! `cargo build --release -p antipodal`).

mod common;

use std::collections::HashMap;

use common::Workdir;
use defgrasp_core::io::{Location, read_table, write_table};
use defgrasp_core::schema::grasps::{self, GraspRow};
use defgrasp_core::schema::objects::{self, ObjectRow};

/// The surface of a box of half extents `half` (m), each face an n × n grid, outward triangles.
fn box_object(id: &str, half: [f64; 3], n: usize) -> ObjectRow {
    let mut index: HashMap<[usize; 3], u32> = HashMap::new();
    let mut vertices = Vec::new();
    let mut vertex = |i: [usize; 3]| -> u32 {
        *index.entry(i).or_insert_with(|| {
            vertices.push([0, 1, 2].map(|k| -half[k] + 2.0 * half[k] * i[k] as f64 / n as f64));
            (vertices.len() - 1) as u32
        })
    };
    let mut faces = Vec::new();
    for k in 0..3 {
        let (u, v) = ((k + 1) % 3, (k + 2) % 3);
        for side in [0, n] {
            for a in 0..n {
                for b in 0..n {
                    let at = |da: usize, db: usize| {
                        let mut i = [0; 3];
                        i[k] = side;
                        i[u] = a + da;
                        i[v] = b + db;
                        i
                    };
                    let (p00, p10, p11, p01) = (
                        vertex(at(0, 0)),
                        vertex(at(1, 0)),
                        vertex(at(1, 1)),
                        vertex(at(0, 1)),
                    );
                    if side == n {
                        faces.extend([[p00, p10, p11], [p00, p11, p01]]);
                    } else {
                        faces.extend([[p00, p11, p10], [p00, p01, p11]]);
                    }
                }
            }
        }
    }
    let n_vertices = vertices.len();
    ObjectRow {
        object_id: id.into(),
        category: "cuboid".into(),
        params: "{}".into(),
        vertices,
        tets: vec![],
        surface_faces: faces,
        is_surface: vec![true; n_vertices],
        volume: 8.0 * half[0] * half[1] * half[2],
        min_dihedral_deg: f64::NAN,
        max_dihedral_deg: f64::NAN,
        volume_error: 0.0,
        hausdorff: 0.0,
        edge_length: 2.0 * half[0] / n as f64,
    }
}

fn write_objects(w: &Workdir, name: &str, rows: &[ObjectRow]) {
    write_table(&Location::Path(w.path(name)), &objects::to_batch(rows)).unwrap();
}

fn read_grasps(w: &Workdir, name: &str) -> Vec<GraspRow> {
    read_table(&Location::Path(w.path(name)), Some(&grasps::spec()))
        .unwrap()
        .rows(grasps::from_batch)
        .unwrap()
}

fn two_boxes() -> Vec<ObjectRow> {
    vec![
        box_object("box-40x30x20", [0.02, 0.015, 0.01], 12),
        box_object("box-30x30x30", [0.015, 0.015, 0.015], 10),
    ]
}

#[test]
fn help_names_every_flag_with_units() {
    let w = Workdir::new();
    let out = w.run("antipodal", &["--help"]).ok().stdout();
    for needle in [
        "--count",
        "--rotations",
        "--friction-cone <DEG>",
        "--seed",
        "--shard <K/N>",
        "--grasp-depth <M>",
        "-i, --input",
        "-o, --output",
        "Examples:",
    ] {
        assert!(out.contains(needle), "--help lacks {needle}:\n{out}");
    }
}

#[test]
fn samples_grasps_for_every_object() {
    let w = Workdir::new();
    write_objects(&w, "objects.parquet", &two_boxes());
    let run = w
        .run(
            "antipodal",
            &[
                "-i",
                "objects.parquet",
                "--count",
                "50",
                "--seed",
                "3",
                "-o",
                "grasps.parquet",
            ],
        )
        .ok();
    run.stderr_has("antipodal: 2 objects → 100 grasps (per object: min 50, median 50, max 50; 0 short of 50); rejected:");
    let rows = read_grasps(&w, "grasps.parquet");
    assert_eq!(rows.len(), 100);
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r.status, "ok");
        assert_eq!(
            r.object_id,
            if i < 50 {
                "box-40x30x20"
            } else {
                "box-30x30x30"
            }
        );
        assert_eq!(r.grasp_id as usize, i % 50);
        assert!(r.width > 0.0 && r.width <= 0.0889);
        assert!(r.finger_q.iter().all(|&q| q > 0.0 && q <= 0.04));
        // closing axis (column 1 of the rotation) parallel to the contact-to-contact vector
        let y = [r.pose[1], r.pose[5], r.pose[9]];
        let d: Vec<f64> = (0..3).map(|k| r.contacts[3 + k] - r.contacts[k]).collect();
        let len = d.iter().map(|x| x * x).sum::<f64>().sqrt();
        let dot: f64 = (0..3).map(|k| y[k] * d[k] / len).sum();
        assert!((dot - 1.0).abs() < 1e-9);
    }
    let t = read_table(&Location::Path(w.path("grasps.parquet")), None).unwrap();
    assert_eq!(
        t.metadata.get("defgrasp.stage").map(String::as_str),
        Some("antipodal")
    );
    assert_eq!(
        t.metadata.get("defgrasp.seed").map(String::as_str),
        Some("3")
    );
}

#[test]
fn same_seed_same_table_any_thread_count_and_shards_cover_it() {
    let w = Workdir::new();
    let mut objs = two_boxes();
    objs.push(box_object("box-50x20x20", [0.025, 0.01, 0.01], 10));
    write_objects(&w, "objects.parquet", &objs);
    let args = |threads: &'static str, seed: &'static str, out: &'static str| {
        [
            "-i",
            "objects.parquet",
            "--count",
            "30",
            "-j",
            threads,
            "--seed",
            seed,
            "-o",
            out,
        ]
    };
    w.run("antipodal", &args("1", "9", "a.parquet")).ok();
    w.run("antipodal", &args("2", "9", "b.parquet")).ok();
    w.run("antipodal", &args("2", "10", "c.parquet")).ok();
    let (a, b, c) = (
        read_grasps(&w, "a.parquet"),
        read_grasps(&w, "b.parquet"),
        read_grasps(&w, "c.parquet"),
    );
    assert_eq!(a.len(), 90);
    assert_eq!(a, b);
    assert_ne!(a, c);
    std::fs::create_dir(w.path("shards")).unwrap();
    for k in ["0/2", "1/2"] {
        let out = format!("shards/part-{}.parquet", &k[..1]);
        w.run(
            "antipodal",
            &[
                "-i",
                "objects.parquet",
                "--count",
                "30",
                "--seed",
                "9",
                "--shard",
                k,
                "-o",
                &out,
            ],
        )
        .ok();
    }
    let mut sharded = read_table(&Location::Path(w.path("shards")), Some(&grasps::spec()))
        .unwrap()
        .rows(grasps::from_batch)
        .unwrap();
    let key = |r: &GraspRow| (r.object_id.clone(), r.grasp_id);
    sharded.sort_by_key(key);
    let mut whole = a.clone();
    whole.sort_by_key(key);
    assert_eq!(sharded, whole);
}

#[test]
fn stdout_is_an_arrow_stream() {
    let w = Workdir::new();
    write_objects(&w, "objects.parquet", &two_boxes()[..1]);
    let run = w
        .run(
            "antipodal",
            &["-i", "objects.parquet", "--count", "8", "-q", "-o", "-"],
        )
        .ok();
    assert!(run.stderr().is_empty(), "-q printed: {}", run.stderr());
    std::fs::write(w.path("g.arrow"), &run.output.stdout).unwrap();
    assert_eq!(read_grasps(&w, "g.arrow").len(), 8);
}

#[test]
fn an_object_too_wide_everywhere_gets_a_status_row() {
    let w = Workdir::new();
    let mut objs = two_boxes();
    objs.push(box_object("box-100x100x100", [0.05, 0.05, 0.05], 6));
    write_objects(&w, "objects.parquet", &objs);
    let run = w
        .run(
            "antipodal",
            &[
                "-i",
                "objects.parquet",
                "--count",
                "20",
                "--max-points",
                "100",
                "-o",
                "grasps.parquet",
            ],
        )
        .ok();
    run.stderr_has(
        "box-100x100x100: too_few: 0 of 20 grasps after 100 surface points; rejected: too_wide 100",
    )
    .stderr_has("3 objects → 40 grasps (per object: min 0, median 20, max 20; 1 short of 20)");
    let rows = read_grasps(&w, "grasps.parquet");
    assert_eq!(rows.len(), 41);
    let last = rows.last().unwrap();
    assert_eq!(last.object_id, "box-100x100x100");
    assert!(last.status.starts_with("too_few: 0 of 20"));
    assert!(last.width.is_nan());
}

#[test]
fn bad_input_is_named_and_exits_2() {
    let w = Workdir::new();
    write_objects(&w, "objects.parquet", &two_boxes());
    // a grasps table is not an objects table
    write_table(
        &Location::Path(w.path("grasps.parquet")),
        &grasps::to_batch(&[]),
    )
    .unwrap();
    w.run("antipodal", &["-i", "grasps.parquet", "-o", "out.parquet"])
        .status(2)
        .stderr_has("antipodal: error: reading 'grasps.parquet'");
    w.run(
        "antipodal",
        &[
            "-i",
            "objects.parquet",
            "--rotations",
            "0",
            "-o",
            "out.parquet",
        ],
    )
    .status(2)
    .stderr_has("--rotations must be at least 1");
    w.run(
        "antipodal",
        &[
            "-i",
            "objects.parquet",
            "--friction-cone",
            "95",
            "-o",
            "out.parquet",
        ],
    )
    .status(2)
    .stderr_has("--friction-cone");
    w.run(
        "antipodal",
        &[
            "-i",
            "objects.parquet",
            "--grasp-depth",
            "0.2",
            "-o",
            "out.parquet",
        ],
    )
    .status(2)
    .stderr_has("--grasp-depth");
    let dup = vec![two_boxes()[0].clone(), two_boxes()[0].clone()];
    write_objects(&w, "dup.parquet", &dup);
    w.run("antipodal", &["-i", "dup.parquet", "-o", "out.parquet"])
        .status(2)
        .stderr_has("column 'object_id' row 1: 'box-40x30x20' repeats row 0");
    assert!(!w.path("out.parquet").exists(), "no output on bad input");
    // stdin that is not an Arrow IPC stream
    w.run_with_stdin(
        "antipodal",
        &["-i", "-", "-o", "out.parquet"],
        Some(std::path::Path::new("objects.parquet")),
    )
    .status(2)
    .stderr_has("not an Arrow IPC stream");
}
