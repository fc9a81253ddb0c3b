//! Seconds per grasp (all substeps), Newton iterations per substep of the force ramp and how many
//! of them assembled and factorised a fresh matrix (the rest are quasi-Newton steps), Franka
//! pads, E ∈ {5e4, 5e5, 5e6}, on 1000- and 3000-vertex meshes of each family, with the size and
//! time of one Cholesky factorisation per mesh under both fill-reducing orderings and both
//! precisions; then the speed-up of running grasps in parallel on 1 vs all threads.
//!
//! `cargo bench -p defgrasp-fem --bench femsim`. Environment knobs: FEMSIM_BENCH_SIZES
//! (default "1000,3000"), FEMSIM_BENCH_FAMILIES (default all six primitive families:
//! "cuboid,ellipsoid,cylinder,annulus,prism,cup"),
//! FEMSIM_BENCH_SUBSTEPS (default 50), FEMSIM_BENCH_GRASPS (poses per configuration, default 1),
//! FEMSIM_BENCH_YOUNGS (default "5e4,5e5,5e6"), FEMSIM_BENCH_REPEATS (runs of each grasp, the
//! fastest is reported; default 1), FEMSIM_BENCH_PARALLEL (0 skips the speed-up run),
//! FEMSIM_BENCH_PRECISION ("mixed", the default: f32 factors; "double": f64 factors).

use std::time::Instant;

use defgrasp_fem::sim::{SimParams, Status, simulate_grasp, simulate_grasp_counted};
use defgrasp_fem::system::{Ordering, Precision};
use defgrasp_fem::{FemMesh, LinearSystem};
use defgrasp_geom::{MeshOptions, Shape, mesh_shape};
use defgrasp_grasp::gripper::Pose;
use nalgebra::{Rotation3, Vector3};
use rayon::prelude::*;

/// The number in variable `name`, else `default`.
fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn env_list(name: &str, default: &str) -> Vec<String> {
    std::env::var(name)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}

fn shape(family: &str) -> Shape {
    match family {
        "cuboid" => Shape::Cuboid {
            size: [0.05, 0.04, 0.06],
        },
        "ellipsoid" => Shape::Ellipsoid {
            radii: [0.025, 0.02, 0.03],
        },
        "cylinder" => Shape::Cylinder {
            radius: 0.02,
            height: 0.07,
            fillet: 0.0,
        },
        "annulus" => Shape::Annulus {
            outer: 0.025,
            inner: 0.011,
            height: 0.06,
        },
        "prism" => Shape::Prism {
            sides: 6,
            radius: 0.024,
            height: 0.06,
            fillet: 0.003,
        },
        "cup" => Shape::Cup {
            radius: 0.03,
            height: 0.07,
            wall: 0.015,
        },
        other => panic!("unknown family {other}"),
    }
}

/// Grasp poses: closing axis along the object's y, approach along z, rotated about the
/// approach axis by a few angles.
fn poses(n: usize) -> Vec<Pose> {
    (0..n)
        .map(|k| {
            let r = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.35 * k as f64);
            Pose {
                rotation: r.into_inner(),
                translation: r * Vector3::new(0.0, 0.0, -0.085),
            }
        })
        .collect()
}

fn main() {
    faer::set_global_parallelism(faer::Par::Seq);
    let sizes: Vec<usize> = env_list("FEMSIM_BENCH_SIZES", "1000,3000")
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
    let families = env_list(
        "FEMSIM_BENCH_FAMILIES",
        "cuboid,ellipsoid,cylinder,annulus,prism,cup",
    );
    let substeps = env_usize("FEMSIM_BENCH_SUBSTEPS", 50);
    let ngrasps = env_usize("FEMSIM_BENCH_GRASPS", 1);
    let youngs: Vec<f64> = env_list("FEMSIM_BENCH_YOUNGS", "5e4,5e5,5e6")
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
    let repeats = env_usize("FEMSIM_BENCH_REPEATS", 1).max(1);
    let parallel = std::env::var("FEMSIM_BENCH_PARALLEL").map_or(true, |v| v != "0");
    let precision = match std::env::var("FEMSIM_BENCH_PRECISION").as_deref() {
        Ok("double") => Precision::Double,
        Ok("mixed") | Err(_) => Precision::Mixed,
        Ok(other) => panic!("FEMSIM_BENCH_PRECISION: unknown precision {other}"),
    };
    let single = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    println!(
        "femsim benchmark: one thread, Franka pads, friction 0.7, 15 N, {substeps} substeps, {ngrasps} pose(s) per row, fastest of {repeats} run(s) of each, {precision:?} precision factors"
    );
    println!(
        "{:<10} {:>6} {:>6} {:>8} {:>12} {:>14} {:>10} {:>12}  status",
        "family",
        "verts",
        "tets",
        "E (Pa)",
        "s/grasp",
        "Newton/substep",
        "max/subst",
        "fresh/subst"
    );
    let mut first_mesh = None;
    for family in &families {
        for &n in &sizes {
            let obj = match mesh_shape(
                &shape(family),
                &MeshOptions {
                    target_vertices: n,
                    edge_length: None,
                    ..Default::default()
                },
            ) {
                Ok(o) => o,
                Err(e) => {
                    println!("{family:<10} {n:>6}  meshing failed: {e}");
                    continue;
                }
            };
            let mesh = FemMesh::new(&obj).expect("valid mesh");
            let t0 = Instant::now();
            let mut system = LinearSystem::new(&mesh, &[]);
            system.precision = precision;
            let setup = t0.elapsed().as_secs_f64();
            for &e in &youngs {
                let mut params = SimParams::new(e);
                params.substeps = substeps;
                let (mut secs, mut iters, mut maxit, mut facts) = (0.0, 0usize, 0usize, 0usize);
                let mut statuses = Vec::new();
                for pose in poses(ngrasps) {
                    let mut best = f64::INFINITY;
                    let (mut out, mut fresh) = (Vec::new(), 0);
                    for _ in 0..repeats {
                        let t = Instant::now();
                        let (o, f) = single
                            .install(|| simulate_grasp_counted(&mesh, &system, &pose, &params));
                        best = best.min(t.elapsed().as_secs_f64());
                        (out, fresh) = (o, f);
                    }
                    facts += fresh;
                    secs += best;
                    iters += out.iter().map(|s| s.newton_iters).sum::<usize>();
                    maxit = maxit.max(out.iter().map(|s| s.newton_iters).max().unwrap_or(0));
                    statuses.push(out.last().map_or(Status::Ok, |s| s.status).as_str());
                }
                println!(
                    "{family:<10} {:>6} {:>6} {e:>8.0e} {:>12.3} {:>14.2} {maxit:>10} {:>12.2}  {}",
                    mesh.n_vertices(),
                    mesh.tets.len(),
                    secs / ngrasps as f64,
                    iters as f64 / (ngrasps * substeps) as f64,
                    facts as f64 / (ngrasps * substeps) as f64,
                    statuses.join(",")
                );
            }
            println!(
                "{:<10} {:>6}  (pattern + symbolic Cholesky once per mesh: {setup:.3} s)",
                "",
                mesh.n_vertices()
            );
            // the factorisation alone, rest-state matrix, both orderings and precisions
            let elastic = defgrasp_fem::elastic::Elastic {
                mesh: &mesh,
                material: defgrasp_fem::material::Snh::from_youngs(5e5, 0.3),
            };
            let u0 = vec![0.0; 3 * mesh.n_vertices() + 1];
            let mut amd = LinearSystem::with_ordering(&mesh, &[], Ordering::Amd);
            for (name, sys) in [("nested dissection", &mut system), ("AMD", &mut amd)] {
                let values = {
                    let mut asm = sys.new_assembly();
                    defgrasp_fem::energy::Energy::hessian(&elastic, &u0, false, &mut asm);
                    asm.values
                };
                // large enough for f32 to hold the free body's rigid modes
                let shift = 1e-4 * sys.mean_diagonal(&values);
                let mut times = Vec::new();
                for p in [Precision::Double, Precision::Mixed] {
                    sys.precision = p;
                    let best = (0..20)
                        .map(|_| {
                            let t = Instant::now();
                            let f = sys.factor(&values, shift).expect("SPD");
                            assert_eq!(f.is_single(), p == Precision::Mixed, "f32 factor failed");
                            t.elapsed().as_secs_f64()
                        })
                        .fold(f64::INFINITY, f64::min);
                    times.push(1e3 * best);
                }
                println!(
                    "{:<10} {:>6}  (Cholesky with {name}: {} factor entries, {:.2} ms in f64, {:.2} ms in f32 per factorisation, best of 20)",
                    "",
                    mesh.n_vertices(),
                    sys.factor_nnz(),
                    times[0],
                    times[1]
                );
            }
            system.precision = precision;
            if first_mesh.is_none() {
                first_mesh = Some((family.clone(), mesh, system));
            }
        }
    }
    // parallel speed-up across grasps
    if let Some((family, mesh, system)) = first_mesh.filter(|_| parallel) {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut params = SimParams::new(5e5);
        params.substeps = substeps;
        let batch = poses(8 * threads);
        // one thread, grasp by grasp: the lengths bound what any schedule of whole grasps gets
        let lengths: Vec<f64> = single.install(|| {
            batch
                .iter()
                .map(|p| {
                    let t = Instant::now();
                    let _ = simulate_grasp(&mesh, &system, p, &params);
                    t.elapsed().as_secs_f64()
                })
                .collect()
        });
        let t1: f64 = lengths.iter().sum();
        let longest = lengths.iter().cloned().fold(0.0, f64::max);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let t = Instant::now();
        pool.install(|| {
            batch.par_iter().for_each(|p| {
                let _ = simulate_grasp(&mesh, &system, p, &params);
            })
        });
        let tn = t.elapsed().as_secs_f64();
        let bound = t1 / longest.max(t1 / threads as f64);
        println!(
            "parallel across grasps ({family}, {} vertices, E = 5e5, {} grasps): 1 thread {t1:.2} s, {threads} threads {tn:.2} s, speed-up {:.2}× (at most {bound:.2}× with whole grasps per thread: the longest takes {longest:.2} s)",
            mesh.n_vertices(),
            batch.len(),
            t1 / tn
        );
    }
}
