//! Writes a synthetic `graphs` table (box objects squeezed by the Franka pads, analytic targets;
//! see `defgrasp_testkit::graphs`) for demos of `train` and `predict` without the physics stages.
//!
//! `cargo run --release -p defgrasp-nn --example synthetic_graphs -- OUT.parquet [GRASPS] [VERTICES] [SUBSTEPS]`

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = args
        .get(1)
        .expect("usage: synthetic_graphs OUT.parquet [GRASPS] [VERTICES] [SUBSTEPS]");
    let grasps: u32 = args
        .get(2)
        .map_or(20, |s| s.parse().expect("GRASPS is a number"));
    let vertices: usize = args
        .get(3)
        .map_or(100, |s| s.parse().expect("VERTICES is a number"));
    let substeps: usize = args
        .get(4)
        .map_or(10, |s| s.parse().expect("SUBSTEPS is a number"));
    let mut rows = Vec::new();
    for e in [2e5, 5e5, 1e6] {
        let mut spec = defgrasp_testkit::graphs::BoxSpec::with_vertices(vertices);
        spec.modulus = e;
        spec.substeps = substeps;
        rows.extend((0..grasps).map(|k| defgrasp_testkit::graphs::box_graph(&spec, k)));
    }
    let batch = defgrasp_core::schema::graphs::to_batch(&rows);
    defgrasp_core::io::write_table(&defgrasp_core::Location::parse(out), &batch)
        .expect("writing the table");
    eprintln!("synthetic_graphs: {} rows → {out}", rows.len());
}
