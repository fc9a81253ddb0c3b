//! `cargo bench -p defgrasp-grasp --bench antipodal`: time of 100 grasps for ~1000-vertex
//! objects on one core, then grasps found and rejections for the default 60-object family.

use std::time::Instant;

use defgrasp_core::schema::objects::ObjectRow;
use defgrasp_geom::family::{DEFAULT_PER_FAMILY, FAMILIES, family};
use defgrasp_geom::{MeshOptions, Shape, mesh_shape};
use defgrasp_grasp::gripper::{
    PAD_INNER_OPEN, PAD_MESH_SPACING, Pose, pad_box, pad_surface_mesh, signed_volume,
};
use defgrasp_grasp::{Rejection, SamplerConfig, sample_grasps, sample_objects};
use defgrasp_testkit::surfaces::{box_object, ellipsoid_object};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn surface_vertices(o: &ObjectRow) -> usize {
    let mut used = vec![false; o.vertices.len()];
    for f in &o.surface_faces {
        for &i in f {
            used[i as usize] = true;
        }
    }
    used.iter().filter(|&&u| u).count()
}

fn main() {
    println!("## Pad surface mesh\n");
    println!("| spacing mm | vertices | triangles | flat-face vertices | volume error % |");
    println!("|---|---|---|---|---|");
    let pad = pad_box(&Pose::identity(), 0, 0.0);
    for spacing in [0.005, PAD_MESH_SPACING, 0.001] {
        let m = pad_surface_mesh(spacing);
        let flat = m
            .vertices
            .iter()
            .filter(|v| (v.y - PAD_INNER_OPEN).abs() < 1e-12)
            .count();
        let err = (pad.volume() - signed_volume(&m.vertices, &m.triangles)) / pad.volume() * 100.0;
        println!(
            "| {} | {} | {} | {flat} | {err:.2} |",
            spacing * 1e3,
            m.vertices.len(),
            m.triangles.len()
        );
    }
    println!();
    let cfg = SamplerConfig::default();
    println!("## 100 grasps per object, one core (median of 15 runs)\n");
    println!("| object | vertices | surface vertices | grasps | surface points | ms |");
    println!("|---|---|---|---|---|---|");
    let mut objects = vec![
        ellipsoid_object("ellipsoid-fixture-r30x25x20", [0.03, 0.025, 0.02], 13),
        box_object("box-fixture-50x40x30", [0.025, 0.02, 0.015], 0.003),
    ];
    for shape in [
        Shape::Ellipsoid {
            radii: [0.03, 0.025, 0.02],
        },
        Shape::Cuboid {
            size: [0.05, 0.04, 0.03],
        },
        Shape::Cylinder {
            radius: 0.02,
            height: 0.06,
            fillet: 0.0,
        },
    ] {
        match mesh_shape(
            &shape,
            &MeshOptions {
                target_vertices: 1000,
                edge_length: None,
                ..Default::default()
            },
        ) {
            Ok(row) => objects.push(row),
            Err(e) => println!("(meshing {} failed: {e})", shape.id()),
        }
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    for o in &objects {
        let mut times = Vec::new();
        let mut last = None;
        for run in 0..15 {
            let t = Instant::now();
            let r = pool.install(|| sample_grasps(o, &cfg, run));
            times.push(t.elapsed().as_secs_f64() * 1e3);
            last = Some(r);
        }
        let r = last.unwrap();
        println!(
            "| {} | {} | {} | {} | {} | {:.1} |",
            o.object_id,
            o.vertices.len(),
            surface_vertices(o),
            r.found,
            r.points,
            median(times)
        );
    }

    println!(
        "\n## Default family ({} families × {DEFAULT_PER_FAMILY}, seed 0, meshed at 1000 target vertices)\n",
        FAMILIES.len()
    );
    let t = Instant::now();
    let shapes: Vec<Shape> = FAMILIES
        .iter()
        .flat_map(|f| family(f, DEFAULT_PER_FAMILY, 0).unwrap())
        .collect();
    let meshed: Vec<_> = {
        use rayon::prelude::*;
        shapes
            .par_iter()
            .map(|s| (s.id(), mesh_shape(s, &MeshOptions::default())))
            .collect()
    };
    let mut rows = Vec::new();
    for (id, m) in meshed {
        match m {
            Ok(row) => rows.push(row),
            Err(e) => println!("(meshing {id} failed: {e})"),
        }
    }
    println!(
        "meshed {} objects in {:.1} s\n",
        rows.len(),
        t.elapsed().as_secs_f64()
    );
    for depth in [defgrasp_grasp::contact::FACE_CENTER_Z, 0.1] {
        let cfg = SamplerConfig {
            grasp_depth: depth,
            ..cfg.clone()
        };
        println!("\n### grasp depth {depth} m (hand-frame z of the contacts' midpoint)\n");
        let t = Instant::now();
        let results = sample_objects(&rows, &cfg, 0);
        let wall = t.elapsed().as_secs_f64();
        let names: Vec<&str> = Rejection::ALL.iter().map(|r| r.name()).collect();
        println!(
            "| object | vertices | grasps | points | {} |",
            names.join(" | ")
        );
        println!("|---|---|---|---|{}", "---|".repeat(names.len()));
        let mut total = defgrasp_grasp::Rejections::default();
        for (o, r) in rows.iter().zip(&results) {
            total.merge(&r.rejections);
            let counts: Vec<String> = Rejection::ALL
                .iter()
                .map(|&x| r.rejections.get(x).to_string())
                .collect();
            println!(
                "| {} | {} | {} | {} | {} |",
                o.object_id,
                o.vertices.len(),
                r.found,
                r.points,
                counts.join(" | ")
            );
        }
        let found: usize = results.iter().map(|r| r.found).sum();
        let full = results.iter().filter(|r| r.found == cfg.count).count();
        println!(
            "\n{} objects, {found} grasps ({full} objects with all {}), {:.2} s on {} threads; rejected: {}",
            rows.len(),
            cfg.count,
            wall,
            rayon::current_num_threads(),
            total.describe()
        );
    }
}
