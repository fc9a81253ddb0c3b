//! `graphify`: simulations → the DefGraspNets multigraph learning problem.
//!
//! Reads `objects`, `grasps` and `sims` (any may be a directory of shards or `-`), writes
//! `graphs`: one row per (object, grasp, Young's modulus) whose simulations are all `ok`, with
//! the first-contact multigraph (object tet-mesh nodes, both pads' surface-mesh nodes, mesh and
//! contact edges), forces and targets per substep, and the three split columns. Unstable grasps
//! are counted, not written.
//!
//! Cost grows with rows × (object vertices + pad vertices) for the graphs, plus rows × substeps
//! × object vertices for decoding, copying and writing targets (which dominates at 50
//! substeps); contact edges use a grid, not all pairs. `sims` is read twice: first only its key
//! columns (to draw the splits over the whole input and count exclusions), then streamed, each
//! (grasp, modulus) built as soon as all its substeps have arrived, so memory holds only the
//! incomplete groups (a few when `sims` is written grasp by grasp). `--sims -` is read once,
//! whole, into memory. Rows are written in the order their groups complete.

use std::collections::BTreeMap;
use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use defgrasp_cli::{QuietArg, SeedArg, ShardArg, ThreadsArg, anyhow, bad_input};
use defgrasp_core::Provenance;
use defgrasp_core::io::{self, Location, TableWriter};
use defgrasp_core::schema::access::AccessError;
use defgrasp_core::schema::keys::sim_keys;
use defgrasp_core::schema::{graphs, grasps, objects, sims};
use defgrasp_graph::{
    Assembler, Config, GraphError, Graphify, GroupInfo, META_CONTACT_RADIUS, META_PAD_SPACING,
    SIM_KEY_COLUMNS, SimGroup, SplitCounts, group_sims, summarize,
};
use rayon::prelude::*;

const EXAMPLES: &str = "Examples:
  graphify --objects objects.parquet --grasps grasps.parquet --sims sims/ -o graphs.parquet
  graphify --objects o.parquet --grasps g.parquet --sims s.parquet --contact-radius 0.003 -o -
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
    /// Keep every K-th substep of each ramp, counted back from its last (so the full force
    /// stays): a lighter table (the targets, about 16 bytes per vertex and substep, are most of
    /// a row), for a planner's model or a large data set. 1 keeps them all.
    #[arg(long = "every-substep", value_name = "K", default_value_t = 1)]
    every_substep: u16,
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

/// Rows built and written per batch (one Parquet row group), at most: bounds memory to a few
/// dozen rows...
const CHUNK: usize = 32;
/// ...or to this many bytes of targets (rows of large meshes), whichever comes first.
const CHUNK_BYTES: usize = 64 << 20;

fn target_bytes(g: &SimGroup) -> usize {
    g.sims
        .iter()
        .map(|s| s.stress.len() * 4 + s.displacement.len() * 12)
        .sum()
}

fn main() -> ExitCode {
    defgrasp_cli::run_main("graphify", || run(Args::parse()))
}

/// Groups in a `sims` table, planned from its key columns (first pass), so that the targets are
/// decoded only once, in the second pass, and held only until their group is complete. Stdin
/// cannot be read twice: it is read whole, and its groups are returned with the plan. Also the
/// table's row count.
fn plan_sims(
    args: &Args,
    prov: &mut Provenance,
) -> anyhow::Result<(Vec<GroupInfo>, Option<Vec<SimGroup>>, usize)> {
    let n_sim_rows;
    let (infos, in_memory) = if args.sims == Location::Stdio {
        let mut rows = Vec::new();
        let t = io::stream_batches(&args.sims, Some(&sims::spec()), None, |b| {
            rows.extend(sims::from_batch(&b).map_err(|e| sims_error(args, e))?);
            anyhow::Ok(())
        })?;
        prov.input(&t);
        n_sim_rows = rows.len();
        let groups = group_sims(rows).map_err(|e| input_error(args, e))?;
        (
            groups.iter().map(SimGroup::info).collect::<Vec<_>>(),
            Some(groups),
        )
    } else {
        let mut keys = Vec::new();
        let t = io::stream_batches(
            &args.sims,
            Some(&sims::spec()),
            Some(&SIM_KEY_COLUMNS),
            |b| {
                keys.extend(sim_keys(&b).map_err(|e| sims_error(args, e))?);
                anyhow::Ok(())
            },
        )?;
        prov.input(&t);
        n_sim_rows = keys.len();
        (summarize(keys).map_err(|e| input_error(args, e))?, None)
    };
    Ok((infos, in_memory, n_sim_rows))
}

/// Hands every wanted group, complete, to `f`: from memory (stdin), or streamed from the second
/// pass over `sims`, each group as soon as its last substep has arrived.
fn each_group(
    args: &Args,
    in_memory: Option<Vec<SimGroup>>,
    wanted: &[GroupInfo],
    mut f: impl FnMut(SimGroup) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    if let Some(groups) = in_memory {
        let key = |o: &str, g: u32, e: f64, nu: f64| (o.to_string(), g, e.to_bits(), nu.to_bits());
        let keep: std::collections::HashSet<_> = wanted
            .iter()
            .map(|g| key(&g.object_id, g.grasp_id, g.youngs_modulus, g.poisson_ratio))
            .collect();
        return groups
            .into_iter()
            .filter(|g| {
                keep.contains(&key(
                    &g.object_id,
                    g.grasp_id,
                    g.youngs_modulus,
                    g.poisson_ratio,
                ))
            })
            .try_for_each(f);
    }
    let mut asm = Assembler::new(wanted);
    io::stream_batches(&args.sims, Some(&sims::spec()), None, |b| {
        for row in sims::from_batch(&b).map_err(|e| sims_error(args, e))? {
            if let Some(g) = asm.push(row) {
                f(g)?;
            }
        }
        anyhow::Ok(())
    })?;
    if asm.incomplete() > 0 {
        return Err(bad_input(format!(
            "reading '{}': {} (grasp, modulus) groups were incomplete on the second pass: did the table change while graphify ran?",
            args.sims.display(),
            asm.incomplete()
        )));
    }
    Ok(())
}

/// Complete groups waiting to be built and written as one row group: at most [`CHUNK`] of them
/// or [`CHUNK_BYTES`] of targets.
#[derive(Default)]
struct Chunk {
    groups: Vec<SimGroup>,
    bytes: usize,
}

impl Chunk {
    /// Adds a group; returns the chunk's groups when it is full.
    fn push(&mut self, g: SimGroup) -> Option<Vec<SimGroup>> {
        self.bytes += target_bytes(&g);
        self.groups.push(g);
        (self.groups.len() >= CHUNK || self.bytes >= CHUNK_BYTES).then(|| self.take())
    }
    fn take(&mut self) -> Vec<SimGroup> {
        self.bytes = 0;
        std::mem::take(&mut self.groups)
    }
}

/// A graph-building error as a bad-input error naming the table it comes from.
fn input_error(args: &Args, e: GraphError) -> anyhow::Error {
    let path = match &e {
        GraphError::Mesh { .. }
        | GraphError::Duplicate {
            table: "objects", ..
        } => Some(&args.objects),
        GraphError::Duplicate { .. } => Some(&args.grasps),
        GraphError::UnknownTestObject { .. } | GraphError::Config(_) => None,
        _ => Some(&args.sims),
    };
    match path {
        Some(p) => bad_input(format!("reading '{}': {e}", p.display())),
        None => bad_input(e.to_string()),
    }
}

/// A `sims` decoding error, naming the table.
fn sims_error(args: &Args, e: AccessError) -> anyhow::Error {
    anyhow::Error::from(io::IoError::Read {
        path: args.sims.display(),
        cause: e.to_string(),
    })
}

fn check_args(args: &Args) -> anyhow::Result<()> {
    let stdin_inputs = [&args.objects, &args.grasps, &args.sims]
        .iter()
        .filter(|l| ***l == Location::Stdio)
        .count();
    if stdin_inputs > 1 {
        return Err(bad_input(
            "only one of --objects, --grasps, --sims can be - (stdin)",
        ));
    }
    if args.every_substep == 0 {
        return Err(bad_input("--every-substep must be at least 1"));
    }
    if args
        .test_objects
        .iter()
        .flatten()
        .any(|s| s.trim().is_empty())
    {
        return Err(bad_input("--test-objects: empty object id in the list"));
    }
    Ok(())
}

/// The output table, its schema carrying the provenance and graphify's settings as metadata.
fn create_writer(args: &Args, prov: &Provenance) -> anyhow::Result<TableWriter> {
    let mut meta = prov.to_metadata();
    meta.insert(META_CONTACT_RADIUS.into(), args.contact_radius.to_string());
    meta.insert(META_PAD_SPACING.into(), args.pad_spacing.to_string());
    meta.insert(
        "defgrasp.graphify.every_substep".into(),
        args.every_substep.to_string(),
    );
    let schema = std::sync::Arc::new(graphs::spec().schema().as_ref().clone().with_metadata(meta));
    Ok(TableWriter::create(&args.output, schema)?)
}

/// The summary line: rows, exclusions, graph sizes, splits, output size and time.
fn summary_line(
    args: &Args,
    stats: &Stats,
    gf: &Graphify,
    excluded: &BTreeMap<String, usize>,
    n_sim_rows: usize,
    start: Instant,
) -> String {
    let n_excluded: usize = excluded.values().sum();
    let reasons = if excluded.is_empty() {
        String::new()
    } else {
        format!(
            ": {}",
            excluded
                .iter()
                .map(|(r, n)| format!("{n} {r}"))
                .collect::<Vec<_>>()
                .join(", ")
        )
    };
    let size = match &args.output {
        Location::Path(p) => std::fs::metadata(p)
            .map(|m| format!(", {:.1} MB", m.len() as f64 / 1e6))
            .unwrap_or_default(),
        Location::Stdio => String::new(),
    };
    let per = |x: usize| {
        if stats.rows == 0 {
            0.0
        } else {
            x as f64 / stats.rows as f64
        }
    };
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
    )
}

fn run(args: Args) -> anyhow::Result<()> {
    let start = Instant::now();
    args.threads.init()?;
    check_args(&args)?;
    let quiet = args.quiet.quiet;
    let mut prov = Provenance::new("graphify", env!("CARGO_PKG_VERSION")).seed(args.seed.seed);

    let t = io::read_table(&args.objects, Some(&objects::spec()))?;
    prov.input(&t);
    let object_rows = t.rows(objects::from_batch)?;
    let t = io::read_table(&args.grasps, Some(&grasps::spec()))?;
    prov.input(&t);
    let grasp_rows = t.rows(grasps::from_batch)?;
    let (infos, in_memory, n_sim_rows) = plan_sims(&args, &mut prov)?;
    let config = Config {
        contact_radius: args.contact_radius,
        pad_spacing: args.pad_spacing,
        seed: args.seed.seed,
        test_objects: args.test_objects.clone(),
    };
    let gf = Graphify::new(object_rows, grasp_rows, &infos, config)
        .map_err(|e| input_error(&args, e))?;
    let mut excluded: BTreeMap<String, usize> = BTreeMap::new();
    let mut wanted = Vec::new();
    for info in args.shard.shard.select(infos) {
        match gf.exclusion(&info) {
            Some(reason) => *excluded.entry(reason).or_default() += 1,
            None => wanted.push(info),
        }
    }

    let mut writer = create_writer(&args, &prov)?;
    let bar = defgrasp_cli::progress(wanted.len() as u64, "graphify", quiet);
    let mut stats = Stats::default();
    // builds a chunk of complete groups in parallel and writes it as one row group
    let mut flush = |chunk: Vec<SimGroup>| -> anyhow::Result<()> {
        if chunk.is_empty() {
            return Ok(());
        }
        let n = chunk.len() as u64;
        let rows: Vec<graphs::GraphRow> = chunk
            .into_par_iter()
            .map(|mut g| {
                keep_every(&mut g, args.every_substep);
                gf.row(g)
            })
            .collect::<Result<_, _>>()
            .map_err(|e| input_error(&args, e))?;
        for r in &rows {
            stats.add(r, &gf);
        }
        writer.write(&graphs::to_batch(&rows))?;
        bar.inc(n);
        Ok(())
    };
    let mut chunk = Chunk::default();
    each_group(&args, in_memory, &wanted, |g| match chunk.push(g) {
        Some(full) => flush(full),
        None => Ok(()),
    })?;
    flush(chunk.take())?;
    bar.finish_and_clear();
    writer.finish()?;

    let line = summary_line(&args, &stats, &gf, &excluded, n_sim_rows, start);
    defgrasp_cli::summary("graphify", quiet, line);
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
        self.splits
            .add(&gf.splits.of(&r.object_id, r.grasp_id, r.youngs_modulus));
    }
}

/// Keeps the substeps of `g` that are a multiple of `k` steps before its last one.
fn keep_every(g: &mut defgrasp_graph::dataset::SimGroup, k: u16) {
    if let Some(last) = g.sims.last().map(|r| r.substep) {
        g.sims.retain(|r| (last - r.substep) % k == 0);
    }
}
