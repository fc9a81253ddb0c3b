//! `femsim`: force-controlled quasi-static FEM squeeze of every grasp, the ground truth.
//!
//! Reads `objects` (tet meshes) and `grasps` (hand poses); writes `sims`, one row per (grasp,
//! Young's modulus, substep) with per-vertex displacement and von Mises stress. Cost grows with
//! grasps × moduli × substeps × Newton iterations, each a sparse Cholesky of 3 × vertices DOFs
//! (about vertices^1.5); grasps run in parallel, one per thread.
//!
//! Rows are written as each ramp finishes into `.<output>.parts/` beside the output, and merged
//! atomically at the end, so an interrupted run loses only the ramps in flight; `--resume` skips
//! ramps already in the parts directory or in an existing output.

use std::collections::{BTreeMap, HashMap};
use std::process::ExitCode;
use std::sync::{Arc, mpsc};
use std::time::Instant;

use anyhow::Result;
use clap::Parser;
use defgrasp_cli::{QuietArg, ShardArg, ThreadsArg, bad_input};
use defgrasp_core::io::{Location, read_table};
use defgrasp_core::parts::PartWriter;
use defgrasp_core::provenance::Provenance;
use defgrasp_core::schema::{grasps, objects, sims};
use defgrasp_fem::ramps::Ramps;
use defgrasp_fem::{Gripper, SimParams, Status};
use rayon::prelude::*;

#[derive(Parser, Debug)]
#[command(
    name = "femsim",
    version,
    about = "Quasi-static FEM ground truth: squeeze each grasp with a force ramp and record stress and deformation fields",
    after_help = "Examples:
  femsim --objects objects.parquet --grasps grasps.parquet -o sims.parquet
  femsim --objects o.parquet --grasps g.parquet --youngs 5e4,5e5,5e6 --shard 3/8 -j 4 -o sims/part-3.parquet
  femsim --objects o.parquet --grasps g.parquet --gripper plates --friction 0 -o press.parquet
  femsim --objects o.parquet --grasps g.parquet --resume -o sims.parquet    # continue an interrupted run"
)]
struct Args {
    /// The `objects` table (tet meshes).
    #[arg(long, value_name = "PATH")]
    objects: Location,
    /// The `grasps` table (poses); grasps whose status is not `ok` are skipped.
    #[arg(long, value_name = "PATH")]
    grasps: Location,
    /// Young's moduli E (Pa), comma-separated: one ramp per grasp and modulus.
    #[arg(
        long,
        value_name = "PA[,PA...]",
        value_delimiter = ',',
        default_value = "5e5"
    )]
    youngs: Vec<f64>,
    /// Poisson ratio ν (−).
    #[arg(long, value_name = "NU", default_value_t = 0.3)]
    poisson: f64,
    /// Coulomb friction coefficient between pads and object (−, 0 allowed).
    #[arg(long, value_name = "MU", default_value_t = 0.7)]
    friction: f64,
    /// Total grasp force F_left + F_right at the last substep (N).
    #[arg(long, value_name = "N", default_value_t = 15.0)]
    max_force: f64,
    /// Load steps of the linear force ramp (count).
    #[arg(long, value_name = "COUNT", default_value_t = 50)]
    substeps: usize,
    /// Pads: `franka` (filleted Franka finger pads) or `plates` (two infinite flat plates).
    #[arg(long, value_name = "KIND", default_value = "franka")]
    gripper: GripperArg,
    /// Skip ramps already written (in the parts directory or in an existing output).
    #[arg(long)]
    resume: bool,
    #[command(flatten)]
    shard: ShardArg,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
    /// Output `sims` table: .parquet or .arrow (written atomically), or - for an Arrow IPC stream on stdout.
    #[arg(short = 'o', long = "output", value_name = "PATH")]
    output: Location,
}

/// `--gripper`: the pads [`Gripper`] names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum GripperArg {
    Franka,
    Plates,
}

fn main() -> ExitCode {
    defgrasp_cli::run_main("femsim", || run(Args::parse()))
}

/// One ramp to run: grasp row, modulus index.
#[derive(Clone, Copy)]
struct Item {
    grasp: usize,
    object: usize,
    youngs: usize,
}

/// File name of a ramp's part: object ids may hold any character, so parts are named by an
/// FNV-1a hash of the id, the grasp id and the modulus bits.
fn part_name(object_id: &str, grasp_id: u32, e: f64) -> String {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in object_id.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100000001b3);
    }
    format!("{h:016x}-{grasp_id}-{:016x}", e.to_bits())
}

/// The numeric arguments' ranges.
fn check(args: &Args) -> Result<()> {
    if args.youngs.is_empty() || args.youngs.iter().any(|&e| !(e > 0.0 && e.is_finite())) {
        return Err(bad_input(
            "--youngs: every modulus must be a positive number of pascals",
        ));
    }
    if !(args.poisson > -1.0 && args.poisson < 0.5) {
        return Err(bad_input("--poisson must lie in (−1, 0.5)"));
    }
    // NaN fails these checks too
    if args.friction.is_nan()
        || args.friction < 0.0
        || args.max_force.is_nan()
        || args.max_force <= 0.0
        || args.substeps == 0
    {
        return Err(bad_input(
            "--friction must be ≥ 0, --max-force > 0 and --substeps ≥ 1",
        ));
    }
    Ok(())
}

/// The ramps of this shard's `ok` grasps at every modulus, in input order, and how many grasps
/// were skipped as not `ok`.
fn ramps_to_run(
    args: &Args,
    objs: &[objects::ObjectRow],
    grs: &[grasps::GraspRow],
) -> Result<(Vec<Item>, usize)> {
    let by_id: HashMap<&str, usize> = objs
        .iter()
        .enumerate()
        .map(|(i, o)| (o.object_id.as_str(), i))
        .collect();
    let mut items = Vec::new();
    let mut skipped = 0usize;
    for g in args.shard.shard.rows(grs.len()) {
        let gr = &grs[g];
        let Some(&o) = by_id.get(gr.object_id.as_str()) else {
            return Err(bad_input(format!(
                "{}: row {g}: column 'object_id': '{}' is not in {}",
                args.grasps, gr.object_id, args.objects
            )));
        };
        if !gr.is_ok() {
            skipped += 1;
            continue;
        }
        for y in 0..args.youngs.len() {
            items.push(Item {
                grasp: g,
                object: o,
                youngs: y,
            });
        }
    }
    Ok((items, skipped))
}

/// The output: a part per ramp beside a file (resumable), in-order streaming to stdout.
fn open_output(args: &Args, prov: &Provenance) -> Result<PartWriter> {
    let schema = Arc::new(
        sims::spec()
            .schema()
            .as_ref()
            .clone()
            .with_metadata(prov.to_metadata()),
    );
    Ok(PartWriter::open(
        &args.output,
        &sims::spec(),
        schema,
        args.resume,
        |b| {
            let ids = defgrasp_core::schema::access::strings(b, "object_id")?;
            let gid = defgrasp_core::schema::access::u32s(b, "grasp_id")?;
            let e = defgrasp_core::schema::access::f64s(b, "youngs_modulus")?;
            Ok((0..ids.len())
                .map(|i| part_name(&ids[i], gid[i], e[i]))
                .collect())
        },
    )?)
}

/// Runs the ramps `todo` (index into the items, item) on the rayon pool and writes each as it
/// finishes, under the part name `key`; returns the count of each final status.
fn simulate(
    todo: &[(usize, Item)],
    run_one: &(dyn Fn(&Item) -> (Vec<sims::SimRow>, Status) + Sync),
    key: &dyn Fn(usize) -> String,
    out: &mut PartWriter,
    quiet: bool,
) -> Result<BTreeMap<String, usize>> {
    let pb = defgrasp_cli::progress(todo.len() as u64, "femsim", quiet);
    let (tx, rx) = mpsc::channel::<(usize, Vec<sims::SimRow>, Status)>();
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    let mut write_err: Option<anyhow::Error> = None;
    std::thread::scope(|scope| {
        scope.spawn(move || {
            todo.par_iter().for_each_with(tx, |tx, (k, it)| {
                let (rows, status) = run_one(it);
                let _ = tx.send((*k, rows, status));
            });
        });
        for (k, rows, status) in rx {
            *counts.entry(status.as_str().to_string()).or_default() += 1;
            pb.inc(1);
            if write_err.is_none()
                && let Err(e) = out.write(k, &key(k), sims::to_batch(&rows))
            {
                write_err = Some(e.into());
            }
        }
    });
    pb.finish_and_clear();
    match write_err {
        Some(e) => Err(e),
        None => Ok(counts),
    }
}

fn run(args: Args) -> Result<()> {
    args.threads.init()?;
    faer::set_global_parallelism(faer::Par::Seq);
    check(&args)?;
    let gripper = match args.gripper {
        GripperArg::Franka => Gripper::Franka,
        GripperArg::Plates => Gripper::Plates,
    };
    let start = Instant::now();
    let otable = read_table(&args.objects, Some(&objects::spec()))?;
    let gtable = read_table(&args.grasps, Some(&grasps::spec()))?;
    let objs = otable.rows(objects::from_batch)?;
    let grs = gtable.rows(grasps::from_batch)?;
    let (items, skipped) = ramps_to_run(&args, &objs, &grs)?;
    let params_for = |y: usize| SimParams {
        poisson: args.poisson,
        friction: args.friction,
        max_force: args.max_force,
        substeps: args.substeps,
        gripper,
        ..SimParams::new(args.youngs[y])
    };
    let key = |it: &Item| {
        let g = &grs[it.grasp];
        part_name(&g.object_id, g.grasp_id, args.youngs[it.youngs])
    };
    let mut prov = Provenance::new("femsim", env!("CARGO_PKG_VERSION"));
    prov.input(&otable);
    prov.input(&gtable);
    let mut out = open_output(&args, &prov)?;
    let todo: Vec<(usize, Item)> = items
        .iter()
        .copied()
        .enumerate()
        .filter(|(_, it)| !out.is_done(&key(it)))
        .collect();
    let resumed = items.len() - todo.len();
    out.stream_order(todo.iter().map(|(k, _)| *k).collect());

    let ramps = Ramps::new(&objs);
    let run_one = |it: &Item| ramps.run(it.object, &grs[it.grasp], &params_for(it.youngs));
    let counts = simulate(
        &todo,
        &run_one,
        &|k| key(&items[k]),
        &mut out,
        args.quiet.quiet,
    )?;
    let rows_out = out.finish(items.iter().map(key))?;
    let secs = start.elapsed().as_secs_f64();
    let by_status: Vec<String> = counts.iter().map(|(k, v)| format!("{k} {v}")).collect();
    defgrasp_cli::summary(
        "femsim",
        args.quiet.quiet,
        format!(
            "{} ramps simulated ({} resumed, {} grasps skipped as not ok), {rows_out} rows to {} in {secs:.1} s; final status: {}",
            todo.len(),
            resumed,
            skipped,
            args.output,
            if by_status.is_empty() {
                "-".into()
            } else {
                by_status.join(", ")
            }
        ),
    );
    Ok(())
}
