//! Meshing speed and quality per family: `cargo bench -p defgrasp-geom --bench meshgen`.
//!
//! For each family at 1000 and 3000 target vertices, over its 10 default instances (seed 0):
//! the median and maximum over instances of the best-of-three time of one mesh on one core,
//! vertex/tet counts (mean), worst dihedral angles, worst volume error and worst Hausdorff/h, and
//! the slowest instance; then the time of the whole 60-object default family on one core and on
//! all cores.

use std::time::Instant;

use defgrasp_geom::family::{DEFAULT_PER_FAMILY, FAMILIES, family};
use defgrasp_geom::{MeshOptions, mesh_shape};

fn main() {
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    println!(
        "{:<10} {:>6} {:>9} {:>9} {:>7} {:>7} {:>8} {:>8} {:>9} {:>7}",
        "family", "target", "ms(med)", "ms(max)", "verts", "tets", "min°", "max°", "vol.err", "H/h"
    );
    let mut slow = Vec::new();
    for target in [1000usize, 3000] {
        for name in FAMILIES {
            let shapes = family(name, DEFAULT_PER_FAMILY, 0).unwrap();
            let opts = MeshOptions {
                target_vertices: target,
                edge_length: None,
                ..Default::default()
            };
            let mut times = Vec::new();
            let mut slowest = (0.0, String::new());
            let (mut nv, mut nt) = (0usize, 0usize);
            let (mut lo, mut hi, mut ve, mut hh) = (180.0f64, 0.0f64, 0.0f64, 0.0f64);
            for s in &shapes {
                // best of three, so a scheduler hiccup does not pass for a slow shape
                let mut best = f64::INFINITY;
                let mut row = None;
                for _ in 0..3 {
                    let t0 = Instant::now();
                    row = Some(
                        one.install(|| mesh_shape(s, &opts))
                            .unwrap_or_else(|e| panic!("{}: {e}", s.id())),
                    );
                    best = best.min(t0.elapsed().as_secs_f64() * 1e3);
                }
                times.push(best);
                if best > slowest.0 {
                    slowest = (best, s.id());
                }
                let row = row.unwrap();
                nv += row.vertices.len();
                nt += row.tets.len();
                lo = lo.min(row.min_dihedral_deg);
                hi = hi.max(row.max_dihedral_deg);
                ve = ve.max(row.volume_error);
                hh = hh.max(row.hausdorff / row.edge_length);
            }
            times.sort_by(f64::total_cmp);
            slow.push(format!(
                "{name} {target}: {} {:.1} ms",
                slowest.1, slowest.0
            ));
            let n = shapes.len();
            println!(
                "{:<10} {:>6} {:>9.1} {:>9.1} {:>7} {:>7} {:>8.2} {:>8.2} {:>9.2e} {:>7.3}",
                name,
                target,
                times[n / 2],
                times[n - 1],
                nv / n,
                nt / n,
                lo,
                hi,
                ve,
                hh
            );
        }
    }
    println!("slowest instance per row: {}", slow.join("; "));
    let all: Vec<_> = FAMILIES
        .iter()
        .flat_map(|f| family(f, DEFAULT_PER_FAMILY, 0).unwrap())
        .collect();
    let opts = MeshOptions::default();
    let t0 = Instant::now();
    one.install(|| all.iter().for_each(|s| drop(mesh_shape(s, &opts).unwrap())));
    let serial = t0.elapsed().as_secs_f64();
    use rayon::prelude::*;
    let t0 = Instant::now();
    let _rows: Vec<_> = all
        .par_iter()
        .map(|s| mesh_shape(s, &opts).unwrap())
        .collect();
    let par = t0.elapsed().as_secs_f64();
    println!(
        "default family ({} objects, 1000 vertices): {:.2} s on 1 core, {:.2} s on {} threads",
        all.len(),
        serial,
        par,
        rayon::current_num_threads()
    );
}
