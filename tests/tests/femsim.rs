//! End-to-end tests of `femsim` on small structured tet meshes (build the binary first:
//! `cargo build --release -p femsim`).

mod common;

use common::Workdir;
use defgrasp_core::io::{Location, read_table, write_table};
use defgrasp_core::schema::grasps::{self, GraspRow};
use defgrasp_core::schema::objects::{self, ObjectRow};
use defgrasp_core::schema::sims::{self, SimRow, SimStatus};

/// The lattice box of edge `l` (m) with `n` nodes per axis.
fn box_object(id: &str, l: f64, n: usize) -> ObjectRow {
    defgrasp_testkit::lattice::box_object(id, [l; 3], [n; 3])
}

fn grasp(object: &str, id: u32, t: [f64; 3], status: &str) -> GraspRow {
    GraspRow {
        object_id: object.into(),
        grasp_id: id,
        pose: [
            1.0, 0.0, 0.0, t[0], 0.0, 1.0, 0.0, t[1], 0.0, 0.0, 1.0, t[2], 0.0, 0.0, 0.0, 1.0,
        ],
        width: 0.03,
        finger_q: [0.0; 2],
        contacts: [0.0; 6],
        status: status.into(),
    }
}

/// One 3 cm box, three grasps: centred, far off to the side (pads miss), and one marked unusable.
fn setup(w: &Workdir) {
    let obj = box_object("box", 0.03, 4);
    write_table(
        &Location::Path(w.path("objects.parquet")),
        &objects::to_batch(&[obj]),
    )
    .unwrap();
    let g = vec![
        grasp("box", 0, [0.001, 0.0, -0.085], "ok"),
        grasp("box", 1, [0.2, 0.0, -0.085], "ok"),
        grasp("box", 2, [0.0, 0.0, -0.085], "collision"),
    ];
    write_table(
        &Location::Path(w.path("grasps.parquet")),
        &grasps::to_batch(&g),
    )
    .unwrap();
}

fn read_sims(w: &Workdir, name: &str) -> Vec<SimRow> {
    read_table(&Location::Path(w.path(name)), Some(&sims::spec()))
        .unwrap()
        .rows(sims::from_batch)
        .unwrap()
}

const BASE: [&str; 6] = [
    "--objects",
    "objects.parquet",
    "--grasps",
    "grasps.parquet",
    "--substeps",
    "5",
];

fn args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    let mut v: Vec<&str> = BASE.to_vec();
    v.extend_from_slice(extra);
    v
}

#[test]
fn help_lists_flags_with_units_and_examples() {
    let w = Workdir::new();
    let r = w.run("femsim", &["--help"]).ok();
    let out = r.stdout();
    for s in [
        "--youngs",
        "(Pa)",
        "--max-force",
        "(N)",
        "--resume",
        "--shard",
        "--gripper",
        "Examples:",
    ] {
        assert!(out.contains(s), "help lacks {s}:\n{out}");
    }
}

#[test]
fn squeezes_grasps_and_flags_misses() {
    let w = Workdir::new();
    setup(&w);
    let r = w
        .run(
            "femsim",
            &args(&["--youngs", "5e5,5e4", "-o", "sims.parquet"]),
        )
        .ok();
    assert!(r.stderr().contains("4 ramps simulated"), "{}", r.stderr());
    let rows = read_sims(&w, "sims.parquet");
    assert_eq!(rows.len(), 2 * 2 * 5);
    assert!(
        !w.files().iter().any(|f| f.contains(".parts")),
        "parts directory left behind: {:?}",
        w.files()
    );
    for r in &rows {
        assert_eq!(r.stress.len(), 64);
        if r.grasp_id == 0 {
            assert_eq!(r.status, SimStatus::Ok, "{r:?}");
            assert!((r.finger_force[0] - r.force / 2.0).abs() <= 0.02 * r.force);
            assert!(r.newton_iters > 0 && r.strain_energy > 0.0);
        } else {
            assert_eq!(r.status, SimStatus::NoContact);
        }
    }
    // softer material deforms more at the same force
    let last = |e: f64| {
        rows.iter()
            .find(|r| r.grasp_id == 0 && r.youngs_modulus == e && r.substep == 5)
            .unwrap()
            .finger_disp[0]
    };
    assert!(last(5e4) > 5.0 * last(5e5));
}

#[test]
fn thread_count_does_not_change_the_output() {
    let w = Workdir::new();
    setup(&w);
    w.run("femsim", &args(&["-j", "1", "-o", "a.parquet"])).ok();
    w.run("femsim", &args(&["-j", "2", "-o", "b.parquet"])).ok();
    assert_eq!(read_sims(&w, "a.parquet"), read_sims(&w, "b.parquet"));
}

#[test]
fn resume_skips_finished_ramps() {
    let w = Workdir::new();
    setup(&w);
    w.run("femsim", &args(&["--youngs", "5e5", "-o", "sims.parquet"]))
        .ok();
    let r = w
        .run(
            "femsim",
            &args(&["--youngs", "5e5,5e4", "--resume", "-o", "sims.parquet"]),
        )
        .ok();
    assert!(
        r.stderr().contains("2 ramps simulated (2 resumed"),
        "{}",
        r.stderr()
    );
    let rows = read_sims(&w, "sims.parquet");
    assert_eq!(rows.len(), 2 * 2 * 5);
    let full = Workdir::new();
    setup(&full);
    full.run(
        "femsim",
        &args(&["--youngs", "5e5,5e4", "-o", "sims.parquet"]),
    )
    .ok();
    let mut a = rows;
    let mut b = read_sims(&full, "sims.parquet");
    let key = |r: &SimRow| (r.grasp_id, r.youngs_modulus.to_bits(), r.substep);
    a.sort_by_key(key);
    b.sort_by_key(key);
    assert_eq!(a, b);
}

#[test]
fn writes_a_stream_to_stdout_and_plates_work() {
    let w = Workdir::new();
    setup(&w);
    let r = w
        .run(
            "femsim",
            &args(&["--gripper", "plates", "--friction", "0", "-o", "-"]),
        )
        .ok();
    std::fs::write(w.path("out.arrows"), &r.output.stdout).unwrap();
    let t = read_table(&Location::Path(w.path("out.arrows")), Some(&sims::spec()));
    // the IPC stream reader is chosen by content for .arrow files; fall back to naming it so
    let rows = match t {
        Ok(t) => t.rows(sims::from_batch).unwrap(),
        Err(_) => {
            std::fs::rename(w.path("out.arrows"), w.path("out.arrow")).unwrap();
            read_table(&Location::Path(w.path("out.arrow")), Some(&sims::spec()))
                .unwrap()
                .rows(sims::from_batch)
                .unwrap()
        }
    };
    assert_eq!(rows.len(), 2 * 5);
    // infinite plates reach the object even from the side pose
    assert!(
        rows.iter().all(|r| r.status == SimStatus::Ok),
        "{:?}",
        rows.iter().map(|r| &r.status).collect::<Vec<_>>()
    );
}

/// `count` antipodal grasps (seed 0) of the objects in `input`, into `g.parquet`.
fn antipodal_grasps(w: &Workdir, input: &str, count: usize) {
    let count = count.to_string();
    w.run(
        "antipodal",
        &[
            "-i",
            input,
            "--count",
            &count,
            "--seed",
            "0",
            "-q",
            "-o",
            "g.parquet",
        ],
    )
    .ok();
}

/// femsim of `ball.parquet` under `g.parquet` between frictionless plates at E = 1e6 Pa, 10
/// substeps, into `s.parquet` (the Hertz set-up).
fn squeeze_between_frictionless_plates(w: &Workdir) {
    w.run(
        "femsim",
        &[
            "--objects",
            "ball.parquet",
            "--grasps",
            "g.parquet",
            "--gripper",
            "plates",
            "--friction",
            "0",
            "--youngs",
            "1e6",
            "--substeps",
            "10",
            "-q",
            "-o",
            "s.parquet",
        ],
    )
    .ok();
}

#[test]
fn a_frictionless_squeeze_of_a_ball_runs_to_the_full_force() {
    // between frictionless plates the ball's drift along them is a free rigid motion, not a
    // slip: every substep ends `ok` up to the full force
    let w = Workdir::new();
    w.run(
        "meshgen",
        &[
            "shape",
            "ellipsoid",
            "--radii",
            "0.025,0.025,0.025",
            "--target-vertices",
            "800",
            "-q",
            "-o",
            "ball.parquet",
        ],
    )
    .ok();
    antipodal_grasps(&w, "ball.parquet", 2);
    squeeze_between_frictionless_plates(&w);
    let rows = read_sims(&w, "s.parquet");
    assert_eq!(rows.len(), 2 * 10);
    assert!(
        rows.iter().all(|r| r.status == SimStatus::Ok),
        "{:?}",
        rows.iter().map(|r| &r.status).collect::<Vec<_>>()
    );
    assert!(rows.iter().any(|r| (r.force - 15.0).abs() < 1e-9));
}

#[test]
fn unknown_object_is_bad_input() {
    let w = Workdir::new();
    setup(&w);
    write_table(
        &Location::Path(w.path("grasps.parquet")),
        &grasps::to_batch(&[grasp("nope", 0, [0.0; 3], "ok")]),
    )
    .unwrap();
    w.run("femsim", &args(&["-o", "sims.parquet"]))
        .status(2)
        .stderr_has("'nope'");
    assert!(!w.path("sims.parquet").exists());
}

#[test]
fn shard_takes_its_slice_of_the_grasps() {
    let w = Workdir::new();
    setup(&w);
    w.run("femsim", &args(&["--shard", "1/2", "-o", "s1.parquet"]))
        .ok();
    let rows = read_sims(&w, "s1.parquet");
    assert!(
        !rows.is_empty() && rows.iter().all(|r| r.grasp_id == 1),
        "{:?}",
        rows.iter().map(|r| r.grasp_id).collect::<Vec<_>>()
    );
}

#[test]
fn wrong_table_is_bad_input_naming_the_column() {
    let w = Workdir::new();
    setup(&w);
    let r = w
        .run(
            "femsim",
            &[
                "--objects",
                "grasps.parquet",
                "--grasps",
                "grasps.parquet",
                "-o",
                "sims.parquet",
            ],
        )
        .status(2);
    assert!(
        r.stderr().contains("grasps.parquet") && r.stderr().contains("column"),
        "{}",
        r.stderr()
    );
    assert!(!w.path("sims.parquet").exists());
}

#[test]
fn the_stroke_end_is_force_not_reached_and_a_squeeze_past_a_side_face_runs_on() {
    // two ramps of the demo (E = 5e4, 50 substeps) in tests/fixtures/stroke-and-stall:
    // - prism3 grasp 0 leaves each finger 1.2 mm of stroke at first contact: the fingers reach
    //   the end of their travel while both pads still press (once read as `lost_contact`);
    // - cuboid grasp 4 squeezes a vertex of a side face (no pad-facing area) against a pad's
    //   rounded edge: with no barrier weight it stopped every step there (`solver_failure` at
    //   substep 28); every face now carries some weight, and the ramp reaches 15 N
    let w = Workdir::new();
    let fx = common::manifest_dir()
        .join("fixtures")
        .join("stroke-and-stall");
    let arg = |f: &str| fx.join(f).display().to_string();
    let (objects, grasps) = (arg("objects.parquet"), arg("grasps.parquet"));
    w.run(
        "femsim",
        &[
            "--objects",
            &objects,
            "--grasps",
            &grasps,
            "--youngs",
            "5e4",
            "--substeps",
            "50",
            "-q",
            "-o",
            "s.parquet",
        ],
    )
    .ok();
    let rows = read_sims(&w, "s.parquet");
    let ramp = |id: &str| -> Vec<&str> {
        rows.iter()
            .filter(|r| r.object_id.starts_with(id))
            .map(|r| r.status.as_str())
            .collect()
    };
    let prism = ramp("prism3");
    assert_eq!(prism.len(), 50);
    assert_eq!(
        prism.iter().find(|s| **s != "ok"),
        Some(&"force_not_reached"),
        "{prism:?}"
    );
    let cuboid = ramp("cuboid");
    assert_eq!(cuboid.len(), 50);
    assert!(cuboid.iter().all(|s| *s == "ok"), "{cuboid:?}");
}

#[test]
fn a_ball_graded_towards_its_contacts_follows_hertz_between_frictionless_plates() {
    // Hertz: each pad's approach δ = (3F / (4 E* √R))^(2/3); a uniform 1000-vertex mesh is 15–20 %
    // too stiff at small δ/R, one graded towards the two contacts is within 10 %
    let (r, e, nu) = (0.025, 1e6, 0.3);
    let w = Workdir::new();
    let ball = |extra: &[&str], out: &str| {
        let mut a = vec![
            "shape",
            "ellipsoid",
            "--radii",
            "0.025,0.025,0.025",
            "--target-vertices",
            "1000",
            "-q",
            "-o",
            out,
        ];
        a.extend_from_slice(extra);
        w.run("meshgen", &a).ok();
    };
    ball(&[], "coarse.parquet");
    antipodal_grasps(&w, "coarse.parquet", 1);
    let grasp: GraspRow = read_table(&Location::Path(w.path("g.parquet")), Some(&grasps::spec()))
        .unwrap()
        .rows(grasps::from_batch)
        .unwrap()
        .remove(0);
    let at = |c: &[f64]| format!("--refine-at={},{},{}:0.0006", c[0], c[1], c[2]);
    let (a, b) = (at(&grasp.contacts[..3]), at(&grasp.contacts[3..]));
    ball(&[&a, &b], "ball.parquet");
    let obj: ObjectRow = read_table(
        &Location::Path(w.path("ball.parquet")),
        Some(&objects::spec()),
    )
    .unwrap()
    .rows(objects::from_batch)
    .unwrap()
    .remove(0);
    assert!(
        obj.vertices.len() > 3000,
        "{} vertices: not graded",
        obj.vertices.len()
    );
    squeeze_between_frictionless_plates(&w);
    let mut rows = read_sims(&w, "s.parquet");
    rows.sort_by_key(|s| s.substep);
    assert_eq!(rows.len(), 10);
    // the ball may turn freely between frictionless plates: measure its extents along the
    // closing axis from the vertices' mean, not one vertex's displacement
    let n = [grasp.pose[1], grasp.pose[5], grasp.pose[9]];
    let extents = |x: &[[f64; 3]]| {
        let along: Vec<f64> = x
            .iter()
            .map(|p| p[0] * n[0] + p[1] * n[1] + p[2] * n[2])
            .collect();
        let centre = along.iter().sum::<f64>() / along.len() as f64;
        let (lo, hi) = along
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &a| {
                (lo.min(a), hi.max(a))
            });
        (hi - centre, centre - lo)
    };
    let (top0, bottom0) = extents(&obj.vertices);
    assert!((0.5 * (top0 + bottom0) / r - 1.0).abs() < 0.01);
    let e_star = e / (1.0 - nu * nu);
    let mut compared = 0;
    for s in &rows {
        assert_eq!(s.status, SimStatus::Ok, "substep {}", s.substep);
        let x: Vec<[f64; 3]> = obj
            .vertices
            .iter()
            .zip(&s.displacement)
            .map(|(p, u)| [0, 1, 2].map(|d| p[d] + u[d] as f64))
            .collect();
        let (top, bottom) = extents(&x);
        let approach = 0.5 * ((top0 - top) + (bottom0 - bottom));
        let force = 0.5 * (s.finger_force[0] + s.finger_force[1]);
        let hertz = (3.0 * force / (4.0 * e_star * r.sqrt())).powf(2.0 / 3.0);
        if approach / r <= 0.05 {
            compared += 1;
            let err = approach / hertz - 1.0;
            assert!(
                err.abs() < 0.10,
                "substep {}: approach {approach:e} m against Hertz's {hertz:e} m ({:+.1} %)",
                s.substep,
                100.0 * err
            );
        }
    }
    assert!(compared >= 8, "only {compared} substeps at δ/R ≤ 5 %");
}
