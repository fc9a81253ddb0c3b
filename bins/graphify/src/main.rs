//! `graphify`: simulations → the DefGraspNets multigraph learning problem.
//!
//! Reads `objects`, `grasps` and `sims` (any may be a directory of shards or `-`), writes
//! `graphs`: one row per (object, grasp, Young's modulus) whose simulations are all `ok`, with
//! the first-contact multigraph (object tet-mesh nodes, both pads' surface-mesh nodes, mesh and
//! contact edges), forces and targets per substep, and the three split columns. Unstable grasps
//! are counted, not written.
//!
//! Cost grows with rows × (object vertices + pad vertices) for the graphs, plus rows × substeps
//! × object vertices for copying targets (which dominates at 50 substeps); contact edges use a
//! grid, not all pairs. Memory holds the whole `sims` table once.

use std::collections::BTreeMap;
use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use defgrasp_cli::{QuietArg, SeedArg, ShardArg, ThreadsArg, anyhow, bad_input};
use defgrasp_core::io::{self, Location, TableWriter};
use defgrasp_core::schema::{graphs, grasps, objects, sims};
use defgrasp_core::Provenance;
use defgrasp_graph::{Config, GraphError, Graphify, META_CONTACT_RADIUS, META_PAD_SPACING, SplitCounts, group_sims};
use rayon::prelude::*;

const EXAMPLES: &str = "Examples:
  graphify --objects objects.parquet --grasps grasps.parquet --sims sims/ -o graphs.parquet
  graphify --objects o.parquet --grasps g.parquet --sims s.parquet --contact-radius 0.003 -o graphs.parquet
  graphify ... --test-objects mustard,lemon,strawberry -o graphs.parquet   # held-out real objects
  graphify ... --shard 3/8 -o graphs/part-003.parquet                      # one job of an array";

/// Turn simulations into DefGraspNets training graphs: per (grasp, Young's modulus) the
/// first-contact multigraph, per-substep force and stress/displacement targets, and the
/// grasp / modulus / object train-test splits.
#[derive(Debug, Parser)]
#[command(name = "graphify", version, after_help = EXAMPLES)]
struct Args {
    /// `objects` table (tet meshes): .parquet, .arrow, a shard directory, or - for stdin.
    #[arg(long, value_name = "PATH")]
    objects: Location,
    /// `grasps` table (poses and first-contact finger closures).
    #[arg(long, value_name = "PATH")]
    grasps: Location,
    /// `sims` table (one row per grasp, modulus and substep); usually a directory of shards.
    #[arg(long, value_name = "PATH")]
    sims: Location,
    /// Contact radius ε in metres: object-surface and gripper nodes closer than this are joined
    /// by a contact edge.
    #[arg(long, value_name = "M", default_value_t = defgrasp_graph::DEFAULT_CONTACT_RADIUS)]
    contact_radius: f64,
    /// Vertex spacing of the finger-pad surface mesh, in metres (2.5 mm gives 792 vertices per pad).
    #[arg(long, value_name = "M", default_value_t = defgrasp_grasp::gripper::PAD_MESH_SPACING)]
    pad_spacing: f64,
    /// Comma-separated object ids forming the object-level test set, replacing the
    /// one-in-six-per-category draw.
    #[arg(long, value_name = "IDS", value_delimiter = ',')]
    test_objects: Option<Vec<String>>,
    #[command(flatten)]
    seed: SeedArg,
    #[command(flatten)]
    shard: ShardArg,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
    /// Output `graphs` table: .parquet or .arrow (written atomically), or - for an Arrow IPC stream on stdout.
    #[arg(short = 'o', long = "output", value_name = "PATH")]
    output: Location,
}

/// Rows built and written per batch (one Parquet row group): bounds memory to a few dozen rows.
const CHUNK: usize = 32;

fn main() -> ExitCode {
    defgrasp_cli::run_main("graphify", || run(Args::parse()))
}

fn run(args: Args) -> anyhow::Result<()> {
    let start = Instant::now();
    args.threads.init()?;
    let stdin_inputs = [&args.objects, &args.grasps, &args.sims].iter().filter(|l| ***l == Location::Stdio).count();
    if stdin_inputs > 1 {
        return Err(bad_input("only one of --objects, --grasps, --sims can be - (stdin)"));
    }
    if let Some(ids) = &args.test_objects {
        if ids.iter().any(|s| s.trim().is_empty()) {
            return Err(bad_input("--test-objects: empty object id in the list"));
        }
    }
    let quiet = args.quiet.quiet;
    let mut prov = Provenance::new("graphify", env!("CARGO_PKG_VERSION")).seed(args.seed.seed);

    let t = io::read_table(&args.objects, Some(&objects::spec()))?;
    prov.input(&t);
    let object_rows = t.rows(objects::from_batch)?;
    let t = io::read_table(&args.grasps, Some(&grasps::spec()))?;
    prov.input(&t);
    let grasp_rows = t.rows(grasps::from_batch)?;
    let mut t = io::read_table(&args.sims, Some(&sims::spec()))?;
    prov.input(&t);
    // convert batch by batch, releasing each Arrow batch as its rows are made
    let mut sim_rows = Vec::new();
    for b in std::mem::take(&mut t.batches) {
        sim_rows.extend(sims::from_batch(&b).map_err(|e| io::IoError::Read { path: args.sims.display(), cause: e.to_string() })?);
    }
    let n_sim_rows = sim_rows.len();

    let input_error = |e: GraphError| {
        let path = match &e {
            GraphError::Mesh { .. } | GraphError::Duplicate { table: "objects", .. } => Some(&args.objects),
            GraphError::Duplicate { .. } => Some(&args.grasps),
            GraphError::UnknownTestObject { .. } | GraphError::Config(_) => None,
            _ => Some(&args.sims),
        };
        match path {
            Some(p) => bad_input(format!("reading '{}': {e}", p.display())),
            None => bad_input(e.to_string()),
        }
    };
    let groups = group_sims(sim_rows).map_err(input_error)?;
    let config = Config {
        contact_radius: args.contact_radius,
        pad_spacing: args.pad_spacing,
        seed: args.seed.seed,
        test_objects: args.test_objects.clone(),
    };
    let gf = Graphify::new(object_rows, grasp_rows, &groups, config).map_err(input_error)?;
    let groups = args.shard.shard.select(groups);

    let mut meta = prov.to_metadata();
    meta.insert(META_CONTACT_RADIUS.into(), args.contact_radius.to_string());
    meta.insert(META_PAD_SPACING.into(), args.pad_spacing.to_string());
    let schema = std::sync::Arc::new(graphs::spec().schema().as_ref().clone().with_metadata(meta));
    let mut writer = TableWriter::create(&args.output, schema)?;

    let bar = defgrasp_cli::progress(groups.len() as u64, "graphify", quiet);
    let mut excluded: BTreeMap<String, usize> = BTreeMap::new();
    let mut stats = Stats::default();
    let mut rest = groups.into_iter();
    loop {
        let chunk: Vec<_> = rest.by_ref().take(CHUNK).collect();
        if chunk.is_empty() {
            break;
        }
        let n = chunk.len() as u64;
        let built: Vec<Result<graphs::GraphRow, String>> = chunk
            .into_par_iter()
            .map(|g| match gf.exclusion(&g) {
                Some(reason) => Ok(Err(reason)),
                None => gf.row(g).map(Ok),
            })
            .collect::<Result<_, _>>()
            .map_err(input_error)?;
        let mut rows = Vec::with_capacity(built.len());
        for r in built {
            match r {
                Ok(row) => {
                    stats.add(&row, &gf);
                    rows.push(row);
                }
                Err(reason) => *excluded.entry(reason).or_default() += 1,
            }
        }
        if !rows.is_empty() {
            writer.write(&graphs::to_batch(&rows))?;
        }
        bar.inc(n);
    }
    bar.finish_and_clear();
    writer.finish()?;

    let n_excluded: usize = excluded.values().sum();
    let reasons = if excluded.is_empty() {
        String::new()
    } else {
        format!(": {}", excluded.iter().map(|(r, n)| format!("{n} {r}")).collect::<Vec<_>>().join(", "))
    };
    let size = match &args.output {
        Location::Path(p) => std::fs::metadata(p).map(|m| format!(", {:.1} MB", m.len() as f64 / 1e6)).unwrap_or_default(),
        Location::Stdio => String::new(),
    };
    let per = |x: usize| if stats.rows == 0 { 0.0 } else { x as f64 / stats.rows as f64 };
    defgrasp_cli::summary(
        "graphify",
        quiet,
        format!(
            "{} rows from {n_sim_rows} sims rows, {n_excluded} excluded{reasons}; per graph mean {:.0} nodes, {:.0} mesh edges, {:.1} contact edges; {} graphs without contact edges; split rows train/test: {}; split items train/test: {}; wrote {}{size} in {:.1} s",
            stats.rows,
            per(stats.nodes),
            per(stats.mesh_edges),
            per(stats.contact_edges),
            stats.no_contact,
            stats.splits,
            gf.splits,
            args.output.display(),
            start.elapsed().as_secs_f64()
        ),
    );
    Ok(())
}

#[derive(Default)]
struct Stats {
    rows: usize,
    nodes: usize,
    mesh_edges: usize,
    contact_edges: usize,
    no_contact: usize,
    splits: SplitCounts,
}

impl Stats {
    fn add(&mut self, r: &graphs::GraphRow, gf: &Graphify) {
        self.rows += 1;
        self.nodes += r.node_type.len();
        self.mesh_edges += r.mesh_edges.len();
        self.contact_edges += r.contact_edges.len();
        self.no_contact += r.contact_edges.is_empty() as usize;
        self.splits.add(&gf.splits.of(&r.object_id, r.grasp_id, r.youngs_modulus));
    }
}
