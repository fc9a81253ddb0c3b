//! Graph building on synthetic data of realistic size: a 1000-vertex tet mesh (10³ lattice
//! cube, 4.5 cm), the default Franka pad mesh at first contact, 50 substeps of targets.
//!
//! `cargo bench -p defgrasp-graph --bench graphify` prints time per graph (object part once
//! per object, pads + contacts per grasp, row assembly with the target copy), the graph sizes,
//! the grid query against all pairs, and the Parquet bytes per row.
//!
//! With `GRAPHIFY_BENCH_OBJECTS=objects.parquet GRAPHIFY_BENCH_GRASPS=grasps.parquet` it also
//! builds the graph of every `ok` grasp of those tables (e.g. `meshgen family` + `antipodal`) and
//! prints their sizes, the time per graph and the Parquet bytes per row with 50 substeps of
//! noise targets (no `sims` needed). `GRAPHIFY_BENCH_SIMS_OUT=DIR` also writes noise `sims`
//! shards for the first `GRAPHIFY_BENCH_SIMS_GRASPS` (default 5) ok grasps of each object (one
//! modulus, 50 substeps, every 7th grasp slipping at its last substep), to time the `graphify`
//! binary at that scale before real simulations exist.

use std::time::Instant;

use defgrasp_core::io::{Location, write_table};
use defgrasp_core::rng::{RngExt, stream};
use defgrasp_core::schema::graphs;
use defgrasp_core::schema::grasps::GraspRow;
use defgrasp_core::schema::sims::SimStatus;
use defgrasp_graph::splits::{RowSplits, Split};
use defgrasp_graph::{
    DEFAULT_CONTACT_RADIUS, ObjectGraph, contact_edges, graph_row, group_sims, place_pads,
};
use defgrasp_grasp::gripper::{
    FIRST_CONTACT_SQUEEZE, PAD_INNER_OPEN, PAD_MESH_SPACING, Pose, pad_surface_mesh,
};
use defgrasp_testkit::lattice::cube_object;
use defgrasp_testkit::sims::ramp_sims;
use nalgebra::{Matrix3, Rotation3, Vector3};

const SUBSTEPS: u16 = 50;

/// Grasps from above (approach −z) with the closing axis turned by `angle` about z; the fingers
/// closed to 0.5 mm inside the cube's support along the closing axis.
fn grasp(half: f64, angle: f64, id: u32) -> GraspRow {
    let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), angle).into_inner() * flip;
    let pose = Pose {
        rotation,
        translation: Vector3::new(0.0, 0.0, 0.0854),
    };
    let y = pose.closing_axis();
    let support = half * (y.x.abs() + y.y.abs());
    let q = PAD_INNER_OPEN - support + FIRST_CONTACT_SQUEEZE;
    GraspRow {
        object_id: "cube".into(),
        grasp_id: id,
        pose: pose.to_row_major(),
        width: 2.0 * support,
        finger_q: [q, q],
        contacts: [0.0; 6],
        status: "ok".into(),
    }
}

fn time<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut out = f();
    let t = Instant::now();
    for _ in 0..reps {
        out = f();
    }
    (t.elapsed().as_secs_f64() / reps as f64, out)
}

fn main() {
    synthetic_cube();
    if let (Ok(o), Ok(g)) = (
        std::env::var("GRAPHIFY_BENCH_OBJECTS"),
        std::env::var("GRAPHIFY_BENCH_GRASPS"),
    ) {
        tables(&o, &g);
    }
}

/// 50 substeps of noise targets (full-entropy mantissas, as simulated fields have) for `n` vertices.
fn noise_group(object_id: &str, grasp_id: u32, n: usize) -> defgrasp_graph::SimGroup {
    let mut group = group_sims(ramp_sims(object_id, grasp_id, 5e5, n, SUBSTEPS))
        .unwrap()
        .remove(0);
    let mut rng = stream(grasp_id as u64, object_id);
    for s in &mut group.sims {
        s.stress
            .iter_mut()
            .for_each(|x| *x = rng.random_range(0.0..2e4));
        s.displacement
            .iter_mut()
            .for_each(|d| *d = [0; 3].map(|_| rng.random_range(-1e-3..1e-3)));
    }
    group
}

fn tables(objects_path: &str, grasps_path: &str) {
    use defgrasp_core::schema::{grasps as gs, objects as os};
    let objs =
        defgrasp_core::io::read_rows(&Location::parse(objects_path), &os::spec(), os::from_batch)
            .unwrap();
    let grs =
        defgrasp_core::io::read_rows(&Location::parse(grasps_path), &gs::spec(), gs::from_batch)
            .unwrap();
    let pad = pad_surface_mesh(PAD_MESH_SPACING);
    let eps = DEFAULT_CONTACT_RADIUS;
    let t0 = Instant::now();
    let mut sizes: Vec<(usize, usize, usize)> = Vec::new();
    let mut sample_rows = Vec::new();
    let mut verts = 0usize;
    for o in &objs {
        let og = ObjectGraph::new(o, eps).unwrap();
        let mut first = true;
        for g in grs
            .iter()
            .filter(|g| g.object_id == o.object_id && g.is_ok())
        {
            let graph = og.with_pads(
                &place_pads(&pad, &Pose::from_row_major(&g.pose), g.finger_q),
                eps,
            );
            sizes.push((
                graph.n_nodes(),
                graph.mesh_edges.len(),
                graph.contact_edges.len(),
            ));
            verts += o.vertices.len();
            if std::mem::take(&mut first) {
                let splits = RowSplits {
                    grasp: Split::Train,
                    modulus: Split::Train,
                    object: Split::Train,
                };
                sample_rows.push(
                    graph_row(
                        o,
                        g,
                        noise_group(&o.object_id, 0, o.vertices.len()),
                        &graph,
                        splits,
                    )
                    .unwrap(),
                );
            }
        }
    }
    let t_graphs = t0.elapsed().as_secs_f64();
    if let Ok(dir) = std::env::var("GRAPHIFY_BENCH_SIMS_OUT") {
        let per: usize = std::env::var("GRAPHIFY_BENCH_SIMS_GRASPS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(5);
        std::fs::create_dir_all(&dir).unwrap();
        let mut n = 0;
        for o in &objs {
            let mut rows = Vec::new();
            for g in grs
                .iter()
                .filter(|g| g.object_id == o.object_id && g.is_ok())
                .take(per)
            {
                let mut sims = noise_group(&o.object_id, g.grasp_id, o.vertices.len()).sims;
                if g.grasp_id % 7 == 3 {
                    sims.last_mut().unwrap().status = SimStatus::Slip;
                }
                rows.extend(sims);
            }
            n += rows.len();
            let path = std::path::Path::new(&dir).join(format!("{}.parquet", o.object_id));
            write_table(
                &Location::Path(path),
                &defgrasp_core::schema::sims::to_batch(&rows),
            )
            .unwrap();
        }
        println!("wrote {n} noise sims rows to {dir}");
    }
    let n = sizes.len().max(1) as f64;
    let contacts: Vec<usize> = sizes.iter().map(|s| s.2).collect();
    println!(
        "
{objects_path} + {grasps_path}: {} objects, {} ok grasps of {}; mean object vertices {:.0}",
        objs.len(),
        sizes.len(),
        grs.len(),
        verts as f64 / n
    );
    println!(
        "per graph: mean {:.0} nodes, {:.0} mesh edges, {:.1} contact edges (min {}, max {}, {} graphs without contact edges); {:.3} ms per graph ({:.2} s for all, one thread)",
        sizes.iter().map(|s| s.0).sum::<usize>() as f64 / n,
        sizes.iter().map(|s| s.1).sum::<usize>() as f64 / n,
        contacts.iter().sum::<usize>() as f64 / n,
        contacts.iter().min().unwrap_or(&0),
        contacts.iter().max().unwrap_or(&0),
        contacts.iter().filter(|&&c| c == 0).count(),
        t_graphs * 1e3 / n,
        t_graphs
    );
    if !sample_rows.is_empty() {
        let path = std::env::temp_dir().join(format!(
            "defgrasp-graph-bench-t-{}.parquet",
            std::process::id()
        ));
        let t = Instant::now();
        write_table(
            &Location::Path(path.clone()),
            &graphs::to_batch(&sample_rows),
        )
        .unwrap();
        let t_write = t.elapsed().as_secs_f64() / sample_rows.len() as f64;
        let bytes = std::fs::metadata(&path).unwrap().len() as f64 / sample_rows.len() as f64;
        let _ = std::fs::remove_file(&path);
        println!(
            "Parquet with {SUBSTEPS} substeps of noise targets (first ok grasp of each object, {} rows): {:.0} kB per row, {:.1} ms per row to write; {} rows per modulus → {:.0} MB per modulus",
            sample_rows.len(),
            bytes / 1e3,
            t_write * 1e3,
            sizes.len(),
            bytes * sizes.len() as f64 / 1e6
        );
    }
}

fn synthetic_cube() {
    let h = 0.005;
    let obj = cube_object("cube", 10, h);
    let half = 4.5 * h;
    let pad = pad_surface_mesh(PAD_MESH_SPACING);
    let eps = DEFAULT_CONTACT_RADIUS;
    let grasps: Vec<GraspRow> = (0..8)
        .map(|i| grasp(half, i as f64 * std::f64::consts::PI / 16.0, i))
        .collect();
    println!(
        "object: {} vertices, {} tets ({} surface); pad mesh {} vertices, {} triangles per pad; {SUBSTEPS} substeps; ε = {eps} m",
        obj.vertices.len(),
        obj.tets.len(),
        obj.is_surface.iter().filter(|&&s| s).count(),
        pad.vertices.len(),
        pad.triangles.len()
    );

    let (t_object, og) = time(50, || ObjectGraph::new(&obj, eps).unwrap());
    println!("\n| step | time | per |\n|---|---|---|");
    println!(
        "| object part (node types, tet edges, surface grid) | {:.3} ms | object |",
        t_object * 1e3
    );

    let mut graphs_built = Vec::new();
    let mut t_pads = 0.0;
    for g in &grasps {
        let pose = Pose::from_row_major(&g.pose);
        let (t, graph) = time(50, || {
            og.with_pads(&place_pads(&pad, &pose, g.finger_q), eps)
        });
        t_pads += t / grasps.len() as f64;
        graphs_built.push(graph);
    }
    println!(
        "| pads placed + pad edges + contact query | {:.3} ms | grasp |",
        t_pads * 1e3
    );

    // row assembly: the targets are moved from the sims rows (each repetition needs a clone,
    // which is included)
    let group = noise_group("cube", 0, obj.vertices.len());
    let splits = RowSplits {
        grasp: Split::Train,
        modulus: Split::Train,
        object: Split::Test,
    };
    let (t_row, row) = time(20, || {
        graph_row(&obj, &grasps[0], group.clone(), &graphs_built[0], splits).unwrap()
    });
    println!(
        "| row assembly (structure copied, targets moved) + a clone of the 50 target frames | {:.3} ms | row |",
        t_row * 1e3
    );

    // Arrow + Parquet
    let rows: Vec<graphs::GraphRow> = graphs_built
        .iter()
        .zip(&grasps)
        .map(|(g, gr)| graph_row(&obj, gr, group.clone(), g, splits).unwrap())
        .collect();
    let (t_batch, batch) = time(5, || graphs::to_batch(&rows));
    println!(
        "| Arrow batch | {:.3} ms | row |",
        t_batch * 1e3 / rows.len() as f64
    );
    let path = std::env::temp_dir().join(format!(
        "defgrasp-graph-bench-{}.parquet",
        std::process::id()
    ));
    let loc = Location::Path(path.clone());
    let (t_write, _) = time(3, || write_table(&loc, &batch).unwrap());
    let bytes = std::fs::metadata(&path).unwrap().len();
    let _ = std::fs::remove_file(&path);
    println!(
        "| Parquet write (snappy) | {:.3} ms | row |",
        t_write * 1e3 / rows.len() as f64
    );

    println!("\n| grasp | nodes | mesh edges | contact edges |\n|---|---|---|---|");
    for (g, gr) in graphs_built.iter().zip(&grasps) {
        println!(
            "| {} (width {:.1} mm) | {} | {} | {} |",
            gr.grasp_id,
            gr.width * 1e3,
            g.n_nodes(),
            g.mesh_edges.len(),
            g.contact_edges.len()
        );
    }
    let mean = |f: fn(&defgrasp_graph::GraspGraph) -> usize| {
        graphs_built.iter().map(f).sum::<usize>() as f64 / graphs_built.len() as f64
    };
    println!(
        "mean: {:.0} nodes, {:.0} mesh edges, {:.1} contact edges",
        mean(|g| g.n_nodes()),
        mean(|g| g.mesh_edges.len()),
        mean(|g| g.contact_edges.len())
    );

    // the contact query against all pairs, same inputs
    let surf: Vec<_> = og
        .surface_nodes()
        .iter()
        .map(|&i| og.positions[i as usize])
        .collect();
    let grip = graphs_built[0].positions[obj.vertices.len()..].to_vec();
    let (t_grid, a) = time(50, || contact_edges(&surf, &grip, eps));
    let (t_brute, b) = time(10, || {
        let mut out = Vec::new();
        for (i, p) in surf.iter().enumerate() {
            for (j, q) in grip.iter().enumerate() {
                if (p - q).norm_squared() < eps * eps {
                    out.push([i as u32, j as u32]);
                }
            }
        }
        out
    });
    assert_eq!(a, b);
    println!(
        "\ncontact query {} surface × {} gripper points: grid (built per call) {:.3} ms, all pairs {:.3} ms",
        surf.len(),
        grip.len(),
        t_grid * 1e3,
        t_brute * 1e3
    );
    println!(
        "\nParquet: {} rows, {:.2} MB, {:.0} kB per row ({} substeps × {} vertices of f32 targets = {:.0} kB raw)",
        rows.len(),
        bytes as f64 / 1e6,
        bytes as f64 / rows.len() as f64 / 1e3,
        SUBSTEPS,
        obj.vertices.len(),
        SUBSTEPS as f64 * obj.vertices.len() as f64 * 16.0 / 1e3
    );
    let _ = row;
}
