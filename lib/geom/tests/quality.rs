//! Every quality target of the mesher on every instance of every family, for two seeds.

use defgrasp_geom::family::{DEFAULT_PER_FAMILY, FAMILIES, family};
use defgrasp_geom::quality::{
    boundary_faces, check_surface, enclosed_volume, mesh_volume, tet_components, tet_volume,
};
use defgrasp_geom::{MeshOptions, Shape, mesh_shape};

fn check(s: &Shape, opts: &MeshOptions, report: &mut Vec<String>) -> Vec<String> {
    let r = mesh_shape(s, opts).unwrap_or_else(|e| panic!("{}: {e}", s.id()));
    let mut bad = Vec::new();
    let curved = !matches!(s, Shape::Cuboid { .. });
    let h = r.edge_length;
    let line = format!(
        "{:<34} n={:>5} tets={:>6} dih {:>6.2}..{:>6.2} volerr {:.2e} H/h {:.3}",
        r.object_id,
        r.vertices.len(),
        r.tets.len(),
        r.min_dihedral_deg,
        r.max_dihedral_deg,
        r.volume_error,
        r.hausdorff / h
    );
    report.push(line.clone());
    if r.min_dihedral_deg < 10.0 || r.max_dihedral_deg > 165.0 {
        bad.push(format!("angles: {line}"));
    }
    let vmax = if curved { 0.01 } else { 1e-9 };
    if r.volume_error > vmax {
        bad.push(format!("volume: {line}"));
    }
    // Crease points the snapping could not reach are filled by edge splits, so sharp creases
    // meet the same bound as smooth surfaces.
    if r.hausdorff > 0.25 * h + 1e-12 {
        bad.push(format!("hausdorff: {line}"));
    }
    {
        // ±10 %, except that a thin wall may need a finer lattice than the target gives: then
        // the spacing sits at the wall's need and only the lower bound holds.
        let t = opts.target_vertices as f64;
        let n = r.vertices.len() as f64;
        let wall_bound = s
            .min_wall()
            .is_some_and(|w| h <= w / defgrasp_geom::mesher::WALL_CELLS * (1.0 + 1e-9));
        if n < 0.9 * t || (n > 1.1 * t && !wall_bound) {
            bad.push(format!("count: {line}"));
        }
    }
    // Structural checks, recomputed from the row itself.
    assert!(r.tets.iter().all(|t| tet_volume(
        r.vertices[t[0] as usize],
        r.vertices[t[1] as usize],
        r.vertices[t[2] as usize],
        r.vertices[t[3] as usize]
    ) > 0.0));
    assert_eq!(tet_components(&r.tets).1, 1, "{}", r.object_id);
    let mut faces = boundary_faces(&r.tets);
    let mut stored = r.surface_faces.clone();
    faces.sort();
    stored.sort();
    assert_eq!(faces, stored, "{}", r.object_id);
    let c = check_surface(&r.surface_faces);
    assert!(
        c.is_closed_manifold() && c.euler == s.euler_characteristic(),
        "{}: {c:?}",
        r.object_id
    );
    let ev = enclosed_volume(&r.vertices, &r.surface_faces);
    assert!(
        (ev - mesh_volume(&r.vertices, &r.tets)).abs() < 1e-9 * ev && ev > 0.0,
        "outward boundary"
    );
    let cen = [0, 1, 2].map(|d| {
        r.tets
            .iter()
            .map(|t| {
                let p = t.map(|v| r.vertices[v as usize]);
                tet_volume(p[0], p[1], p[2], p[3]) * (p[0][d] + p[1][d] + p[2][d] + p[3][d]) / 4.0
            })
            .sum::<f64>()
            / r.volume
    });
    assert!(
        cen.iter().all(|c| c.abs() < 1e-9),
        "{} centroid {cen:?}",
        r.object_id
    );
    for (v, &f) in r.is_surface.iter().enumerate() {
        assert_eq!(f, r.surface_faces.iter().any(|t| t.contains(&(v as u32))));
    }
    bad
}

fn run_family(name: &str) {
    let mut bad = Vec::new();
    let mut report = Vec::new();
    for target in [1000usize] {
        let opts = MeshOptions {
            target_vertices: target,
            edge_length: None,
            ..Default::default()
        };
        // seed 0 is the default set, 42 the one the pipelines use
        for seed in [0, 42] {
            for s in family(name, DEFAULT_PER_FAMILY, seed).unwrap() {
                bad.extend(check(&s, &opts, &mut report));
            }
        }
    }
    println!("{}", report.join("\n"));
    assert!(bad.is_empty(), "targets missed:\n{}", bad.join("\n"));
}

#[test]
fn cuboid_family_meets_targets() {
    run_family("cuboid");
}
#[test]
fn cylinder_family_meets_targets() {
    run_family("cylinder");
}
#[test]
fn ellipsoid_family_meets_targets() {
    run_family("ellipsoid");
}
#[test]
fn annulus_family_meets_targets() {
    run_family("annulus");
}
#[test]
fn prism_family_meets_targets() {
    run_family("prism");
}
#[test]
fn cup_family_meets_targets() {
    run_family("cup");
}

#[test]
fn every_family_has_a_test() {
    assert_eq!(
        FAMILIES,
        ["cuboid", "cylinder", "ellipsoid", "annulus", "prism", "cup"]
    );
}

#[test]
fn three_thousand_vertices_meet_the_targets_on_one_of_each() {
    let opts = MeshOptions {
        target_vertices: 3000,
        edge_length: None,
        ..Default::default()
    };
    let mut bad = Vec::new();
    let mut report = Vec::new();
    for name in FAMILIES {
        let s = family(name, 1, 0).unwrap()[0];
        bad.extend(check(&s, &opts, &mut report));
    }
    println!("{}", report.join("\n"));
    assert!(bad.is_empty(), "targets missed:\n{}", bad.join("\n"));
}
