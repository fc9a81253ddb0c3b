//! End-to-end tests of `meshgen` (build it first: `cargo build --release -p meshgen`).

mod common;

use common::Workdir;
use defgrasp_core::io::{Location, read_rows};
use defgrasp_core::schema::objects::{self, ObjectRow};

fn rows(w: &Workdir, name: &str) -> Vec<ObjectRow> {
    read_rows(
        &Location::Path(w.path(name)),
        &objects::spec(),
        objects::from_batch,
    )
    .expect("objects table")
}

#[test]
fn help_lists_the_subcommands_and_units() {
    let w = Workdir::new();
    let out = w.run("meshgen", &["--help"]).ok().stdout();
    for s in ["shape", "family", "import", "export", "Examples:"] {
        assert!(out.contains(s), "help lacks {s}:\n{out}");
    }
    let out = w
        .run("meshgen", &["shape", "cylinder", "--help"])
        .ok()
        .stdout();
    assert!(
        out.contains("(m)") && out.contains("--target-vertices") && out.contains("--edge-length"),
        "{out}"
    );
}

#[test]
fn every_shape_subcommand_writes_one_checked_row() {
    let w = Workdir::new();
    let cases: [(&str, &[&str]); 7] = [
        ("cuboid", &["--size", "0.04,0.03,0.05"]),
        ("cuboid", &["--size", "0.04,0.03,0.05", "--fillet", "0.005"]),
        ("cylinder", &["--radius", "0.02", "--height", "0.06"]),
        ("ellipsoid", &["--radii", "0.03,0.02,0.025"]),
        (
            "annulus",
            &[
                "--outer-radius",
                "0.03",
                "--inner-radius",
                "0.015",
                "--height",
                "0.05",
            ],
        ),
        (
            "prism",
            &["--sides", "6", "--radius", "0.025", "--height", "0.05"],
        ),
        (
            "cup",
            &["--radius", "0.03", "--height", "0.06", "--wall", "0.012"],
        ),
    ];
    for (i, (kind, args)) in cases.iter().enumerate() {
        let out = format!("s{i}.parquet");
        let mut argv = vec!["shape", kind];
        argv.extend_from_slice(args);
        argv.extend_from_slice(&["-o", &out]);
        w.run("meshgen", &argv).ok();
        let r = rows(&w, &out);
        assert_eq!(r.len(), 1);
        let r = &r[0];
        assert_eq!(&r.category, kind);
        assert!(r.object_id.starts_with(kind), "{}", r.object_id);
        assert!(
            r.min_dihedral_deg >= 10.0 && r.max_dihedral_deg <= 165.0,
            "{}: {} {}",
            r.object_id,
            r.min_dihedral_deg,
            r.max_dihedral_deg
        );
        assert!(r.volume_error < 0.01, "{}", r.object_id);
        assert!(r.params.contains("\"family\""), "{}", r.params);
    }
    // --edge-length overrides the target; a cube is exact.
    w.run(
        "meshgen",
        &[
            "shape",
            "cuboid",
            "--size",
            "0.04,0.04,0.04",
            "--edge-length",
            "0.005",
            "-o",
            "e.parquet",
        ],
    )
    .ok();
    let r = &rows(&w, "e.parquet")[0];
    assert!((r.edge_length - 0.005).abs() < 1e-12 && r.volume_error < 1e-9);
    assert_eq!(r.vertices.len(), 9 * 9 * 9 + 8 * 8 * 8 + 6 * 64);
    // a thin wall that the target cannot meet is said on stderr, with the count and the spacing
    let cup = [
        "shape",
        "cup",
        "--radius",
        "0.03",
        "--height",
        "0.07",
        "--wall",
        "0.006",
        "--target-vertices",
        "1000",
        "-o",
        "thin.parquet",
    ];
    let run = w.run("meshgen", &cup).ok();
    let n = rows(&w, "thin.parquet")[0].vertices.len();
    assert!(n > 1100, "{n}");
    let err = run.stderr();
    assert!(
        err.contains(&format!("has {n} vertices")) && err.contains("the target of 1000"),
        "{err}"
    );
    assert!(err.contains("thin wall"), "{err}");
}

#[test]
fn stdout_is_an_arrow_stream_that_export_reads_from_stdin() {
    let w = Workdir::new();
    let run = w
        .run(
            "meshgen",
            &[
                "shape",
                "ellipsoid",
                "--radii",
                "0.025,0.025,0.025",
                "--target-vertices",
                "500",
            ],
        )
        .ok();
    assert!(!run.output.stdout.is_empty());
    std::fs::write(w.path("s.arrows"), &run.output.stdout).unwrap();
    let out = w
        .run_with_stdin(
            "meshgen",
            &["export", "-i", "-", "--format", "msh", "--dir", "m"],
            Some(std::path::Path::new("s.arrows")),
        )
        .ok();
    assert!(out.stderr().contains("1 msh"), "{}", out.stderr());
    let msh = std::fs::read_to_string(w.path("m").join("sphere-r0.025.msh")).unwrap();
    let nodes: usize = msh
        .lines()
        .skip_while(|l| *l != "$Nodes")
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    assert!((nodes as f64 - 500.0).abs() <= 50.0, "{nodes}");
}

#[test]
fn family_default_is_sixty_objects_and_seeded() {
    let w = Workdir::new();
    w.run("meshgen", &["family", "-o", "a.parquet", "-q"]).ok();
    w.run("meshgen", &["family", "-o", "b.parquet", "-q", "-j", "1"])
        .ok();
    let (a, b) = (rows(&w, "a.parquet"), rows(&w, "b.parquet"));
    assert_eq!(a.len(), 60);
    assert_eq!(a, b, "same seed, different thread count: identical tables");
    let ids: std::collections::HashSet<_> = a.iter().map(|r| r.object_id.clone()).collect();
    assert_eq!(ids.len(), 60);
    for fam in ["cuboid", "cylinder", "ellipsoid", "annulus", "prism", "cup"] {
        assert_eq!(a.iter().filter(|r| r.category == fam).count(), 10, "{fam}");
    }
    w.run(
        "meshgen",
        &[
            "family",
            "--families",
            "cup,prism",
            "--per-family",
            "2",
            "--seed",
            "5",
            "-o",
            "c.parquet",
            "-q",
        ],
    )
    .ok();
    let c = rows(&w, "c.parquet");
    assert_eq!(c.len(), 4);
    assert_ne!(
        c.iter().map(|r| &r.object_id).collect::<Vec<_>>(),
        a.iter()
            .filter(|r| r.category == "cup")
            .take(2)
            .map(|r| &r.object_id)
            .collect::<Vec<_>>()
    );
    w.run(
        "meshgen",
        &["family", "--families", "teapot", "-o", "d.parquet"],
    )
    .status(2)
    .stderr_has("unknown family 'teapot'");
    assert!(!w.path("d.parquet").exists());
}

#[test]
fn bad_shapes_and_inputs_exit_2_without_output() {
    let w = Workdir::new();
    w.run(
        "meshgen",
        &[
            "shape",
            "annulus",
            "--outer-radius",
            "0.01",
            "--inner-radius",
            "0.02",
            "--height",
            "0.05",
            "-o",
            "x.parquet",
        ],
    )
    .status(2)
    .stderr_has("inner radius");
    w.run(
        "meshgen",
        &["shape", "cuboid", "--size", "0.04,0.04", "-o", "x.parquet"],
    )
    .status(2)
    .stderr_has("three");
    w.run(
        "meshgen",
        &[
            "shape",
            "cup",
            "--radius",
            "0.03",
            "--height",
            "0.06",
            "--wall",
            "0.0005",
            "-o",
            "x.parquet",
        ],
    )
    .status(2)
    .stderr_has("--edge-length");
    std::fs::write(w.path("garbage.stl"), b"this is not a mesh").unwrap();
    w.run("meshgen", &["import", "garbage.stl", "-o", "x.parquet"])
        .status(2)
        .stderr_has("garbage.stl");
    w.run("meshgen", &["import", "missing.obj", "-o", "x.parquet"])
        .status(2)
        .stderr_has("missing.obj");
    // A 4 m object: millimetres read as metres.
    std::fs::write(
        w.path("big.obj"),
        "v 0 0 0\nv 4 0 0\nv 0 4 0\nv 0 0 4\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
    )
    .unwrap();
    w.run("meshgen", &["import", "big.obj", "-o", "x.parquet"])
        .status(2)
        .stderr_has("--scale");
    std::fs::write(
        w.path("sheet.obj"),
        "v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 3\n",
    )
    .unwrap();
    w.run("meshgen", &["import", "sheet.obj", "-o", "x.parquet"])
        .status(2)
        .stderr_has("volume");
    assert!(!w.path("x.parquet").exists());
}

/// An icosphere-like UV sphere in millimetres as OBJ text.
fn sphere_obj(r: f64, nu: usize, nv: usize, hole: bool) -> String {
    use std::f64::consts::PI;
    let mut s = String::new();
    s.push_str(&format!("v 0 0 {r}\n"));
    for i in 1..nv {
        let th = PI * i as f64 / nv as f64;
        for j in 0..nu {
            let ph = 2.0 * PI * j as f64 / nu as f64;
            s.push_str(&format!(
                "v {} {} {}\n",
                r * th.sin() * ph.cos(),
                r * th.sin() * ph.sin(),
                r * th.cos()
            ));
        }
    }
    s.push_str(&format!("v 0 0 {}\n", -r));
    let ring = |i: usize, j: usize| 2 + (i - 1) * nu + j % nu;
    let south = 2 + (nv - 1) * nu;
    for j in 0..nu {
        if !hole {
            s.push_str(&format!("f 1 {} {}\n", ring(1, j), ring(1, j + 1)));
        }
        s.push_str(&format!(
            "f {south} {} {}\n",
            ring(nv - 1, j + 1),
            ring(nv - 1, j)
        ));
    }
    for i in 1..nv - 1 {
        for j in 0..nu {
            s.push_str(&format!(
                "f {} {} {}\n",
                ring(i, j),
                ring(i + 1, j),
                ring(i + 1, j + 1)
            ));
            s.push_str(&format!(
                "f {} {} {}\n",
                ring(i, j),
                ring(i + 1, j + 1),
                ring(i, j + 1)
            ));
        }
    }
    s
}

#[test]
fn import_scales_and_tolerates_a_hole() {
    let w = Workdir::new();
    std::fs::write(w.path("ball.obj"), sphere_obj(30.0, 40, 20, true)).unwrap();
    w.run(
        "meshgen",
        &[
            "import",
            "ball.obj",
            "--scale",
            "0.001",
            "--id",
            "ball",
            "-o",
            "b.parquet",
        ],
    )
    .ok();
    let r = &rows(&w, "b.parquet")[0];
    assert_eq!(r.object_id, "ball");
    assert_eq!(r.category, "scan");
    let sphere = 4.0 / 3.0 * std::f64::consts::PI * 0.03f64.powi(3);
    assert!((r.volume - sphere).abs() / sphere < 0.03, "{}", r.volume);
    assert!(r.min_dihedral_deg >= 10.0);
}

#[test]
fn export_writes_vtu_and_msh_per_object() {
    let w = Workdir::new();
    w.run(
        "meshgen",
        &[
            "family",
            "--families",
            "cuboid,ellipsoid",
            "--per-family",
            "1",
            "--target-vertices",
            "300",
            "-o",
            "o.parquet",
            "-q",
        ],
    )
    .ok();
    w.run(
        "meshgen",
        &[
            "export",
            "-i",
            "o.parquet",
            "--format",
            "vtu",
            "--dir",
            "vtu",
        ],
    )
    .ok();
    w.run(
        "meshgen",
        &[
            "export",
            "-i",
            "o.parquet",
            "--format",
            "msh",
            "--dir",
            "msh",
        ],
    )
    .ok();
    let r = rows(&w, "o.parquet");
    for row in &r {
        let vtu =
            std::fs::read_to_string(w.path("vtu").join(format!("{}.vtu", row.object_id))).unwrap();
        assert!(vtu.contains(&format!("NumberOfPoints=\"{}\"", row.vertices.len())));
        assert!(vtu.contains(&format!("NumberOfCells=\"{}\"", row.tets.len())));
        assert!(vtu.contains("Name=\"is_surface\""));
        let msh =
            std::fs::read_to_string(w.path("msh").join(format!("{}.msh", row.object_id))).unwrap();
        assert!(msh.starts_with("$MeshFormat\n2.2 0 8"));
        assert!(msh.contains(&format!(
            "$Elements\n{}\n",
            row.tets.len() + row.surface_faces.len()
        )));
    }
    w.run(
        "meshgen",
        &[
            "export",
            "-i",
            "nope.parquet",
            "--format",
            "vtu",
            "--dir",
            "v2",
        ],
    )
    .status(2);
}

#[test]
fn refine_at_grades_the_mesh_towards_a_point_and_rejects_bad_points() {
    let w = Workdir::new();
    let ball = |extra: &[&str], out: &str| {
        let mut a = vec![
            "shape",
            "ellipsoid",
            "--radii",
            "0.02,0.02,0.02",
            "--target-vertices",
            "500",
            "-o",
            out,
        ];
        a.extend_from_slice(extra);
        w.run("meshgen", &a)
    };
    ball(&["-q"], "u.parquet").ok();
    ball(&["--refine-at", "0,0,0.02:0.0008"], "g.parquet")
        .ok()
        .stderr_has("vertices");
    let (u, g) = (&rows(&w, "u.parquet")[0], &rows(&w, "g.parquet")[0]);
    assert_eq!(u.object_id, g.object_id);
    // the extra vertices sit near the point
    let near = |r: &ObjectRow| {
        r.vertices
            .iter()
            .filter(|p| (p[0] * p[0] + p[1] * p[1] + (p[2] - 0.02) * (p[2] - 0.02)).sqrt() < 0.004)
            .count()
    };
    assert!(g.vertices.len() > u.vertices.len());
    assert!(near(g) > 5 * near(u), "{} against {}", near(g), near(u));
    assert!(g.min_dihedral_deg > 15.0);
    for bad in ["0,0:0.001", "0,0,0.02", "0,0,0.02:-1", "a,b,c:0.001"] {
        ball(&["--refine-at", bad], "x.parquet")
            .status(2)
            .stderr_has("X,Y,Z:SIZE");
    }
    ball(
        &["--refine-at", "0,0,0.02:0.001", "--refine-grading", "0"],
        "x.parquet",
    )
    .status(2)
    .stderr_has("grading");
    assert!(!w.path("x.parquet").exists());
}
