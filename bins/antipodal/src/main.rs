//! `antipodal`: objects → candidate antipodal grasps for the Franka hand.
//!
//! Reads `objects` (a file, a directory of shards, or - for stdin), writes `grasps`: per object
//! up to `--count` collision-free antipodal grasps (status `ok`), plus one row whose `status`
//! says why when fewer exist or the mesh is unusable. The sampler (Eppner et al. 2019, as used
//! for DefGraspNets) lives in `defgrasp_grasp::sampler`.
//!
//! Cost grows with objects × surface points drawn × (one ray cast + rotations × collision tests
//! and a pass over the object's surface vertices for first contact); about 100 grasps of a
//! 1000-vertex object per few milliseconds on one core. Objects run in parallel.

use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use defgrasp_cli::{
    InputArg, OutputArg, QuietArg, SeedArg, ShardArg, ThreadsArg, anyhow, bad_input,
};
use defgrasp_core::Provenance;
use defgrasp_core::io;
use defgrasp_core::schema::{grasps, objects};
use defgrasp_grasp::{Rejections, SamplerConfig, sample_grasps};
use rayon::prelude::*;

const EXAMPLES: &str = "Examples:
  antipodal -i objects.parquet -o grasps.parquet
  antipodal -i objects.parquet --count 100 --rotations 4 --seed 1 -o grasps.parquet
  antipodal -i objects.parquet --friction-cone 10 -o grasps.parquet     # axes up to 10° off normal
  meshgen shape ellipsoid --radii 0.03,0.03,0.03 -o - | antipodal -i - -o grasps.parquet
  antipodal -i objects/ --shard 3/8 -o grasps/part-003.parquet           # one job of an array";

/// Sample antipodal grasps of every object for the Franka hand: area-uniform surface points, the
/// grasp axis along the inward normal, the opposite contact by ray cast, evenly spaced rotations
/// about the axis, kept when the open gripper is collision-free and both pads touch the object
/// within their 40 mm travel.
#[derive(Debug, Parser)]
#[command(name = "antipodal", version, after_help = EXAMPLES)]
struct Args {
    #[command(flatten)]
    input: InputArg,
    /// Grasps per object.
    #[arg(long, value_name = "N", default_value_t = 100)]
    count: usize,
    /// Poses per grasp axis, evenly spaced about it (4 gives −180°, −90°, 0°, 90°).
    #[arg(long, value_name = "N", default_value_t = 4)]
    rotations: usize,
    /// Half-angle in degrees of the cone about the inward normal that the grasp axis is drawn
    /// from uniformly (0 = along the normal).
    #[arg(long = "friction-cone", value_name = "DEG", default_value_t = 0.0)]
    friction_cone: f64,
    /// Surface points to draw per object before giving up and reporting why fewer grasps exist.
    #[arg(long, value_name = "N", default_value_t = SamplerConfig::default().max_points)]
    max_points: usize,
    /// Height in metres along the approach axis, in the hand frame, at which the grasp axis
    /// crosses the pads' flat contact faces (default: 0.1, the original sampler's standoff, near
    /// the fingertips; 0.0854 is the faces' centre, which leaves less room before the palm).
    #[arg(long, value_name = "M", default_value_t = defgrasp_grasp::gripper::DEFAULT_GRASP_DEPTH)]
    grasp_depth: f64,
    #[command(flatten)]
    seed: SeedArg,
    #[command(flatten)]
    shard: ShardArg,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
    #[command(flatten)]
    output: OutputArg,
}

fn main() -> ExitCode {
    defgrasp_cli::run_main("antipodal", || run(Args::parse()))
}

fn check(args: &Args) -> anyhow::Result<()> {
    if args.count == 0 {
        return Err(bad_input("--count must be at least 1"));
    }
    if args.rotations == 0 {
        return Err(bad_input("--rotations must be at least 1"));
    }
    if !(0.0..90.0).contains(&args.friction_cone) {
        return Err(bad_input(format!(
            "--friction-cone must be in [0, 90) degrees, got {}",
            args.friction_cone
        )));
    }
    if args.max_points == 0 {
        return Err(bad_input("--max-points must be at least 1"));
    }
    let [lo, hi] = defgrasp_grasp::contact::FACE_Z;
    if !(lo..=hi).contains(&args.grasp_depth) {
        return Err(bad_input(format!(
            "--grasp-depth must lie on the pads' flat faces, in [{lo:.4}, {hi:.4}] m, got {}",
            args.grasp_depth
        )));
    }
    Ok(())
}

/// The summary line: objects, grasps found per object, shortfalls, rejections, time.
fn summary_line(
    args: &Args,
    objects: usize,
    per_object: &[usize],
    short: usize,
    rejections: &Rejections,
    start: Instant,
) -> String {
    let found: usize = per_object.iter().sum();
    let mut sorted = per_object.to_vec();
    sorted.sort_unstable();
    let spread = if sorted.is_empty() {
        "none".to_string()
    } else {
        format!(
            "min {}, median {}, max {}",
            sorted[0],
            sorted[sorted.len() / 2],
            sorted[sorted.len() - 1]
        )
    };
    format!(
        "{} objects → {found} grasps (per object: {spread}; {} short of {}); rejected: {}; {:.2} s → {}",
        objects,
        short,
        args.count,
        rejections.describe(),
        start.elapsed().as_secs_f64(),
        args.output.output
    )
}

fn run(args: Args) -> anyhow::Result<()> {
    let start = Instant::now();
    args.threads.init()?;
    check(&args)?;
    let quiet = args.quiet.quiet;
    let mut prov = Provenance::new("antipodal", env!("CARGO_PKG_VERSION")).seed(args.seed.seed);
    let table = io::read_table(&args.input.input, Some(&objects::spec()))?;
    prov.input(&table);
    let rows = table.rows(objects::from_batch)?;
    let mut seen = std::collections::HashMap::new();
    for (i, o) in rows.iter().enumerate() {
        if let Some(first) = seen.insert(o.object_id.as_str(), i) {
            return Err(bad_input(format!(
                "reading '{}': column 'object_id' row {i}: '{}' repeats row {first}",
                args.input.input, o.object_id
            )));
        }
    }
    let objects = args.shard.shard.select(rows);

    let cfg = SamplerConfig {
        count: args.count,
        rotations: args.rotations,
        friction_cone_deg: args.friction_cone,
        max_points: args.max_points,
        grasp_depth: args.grasp_depth,
    };
    let pb = defgrasp_cli::progress(objects.len() as u64, "objects", quiet);
    let results: Vec<_> = objects
        .par_iter()
        .map(|o| {
            let r = sample_grasps(o, &cfg, args.seed.seed);
            pb.inc(1);
            r
        })
        .collect();
    pb.finish_and_clear();

    let mut out = Vec::new();
    let mut rejections = Rejections::default();
    let mut per_object: Vec<usize> = Vec::with_capacity(results.len());
    let mut short = Vec::new();
    for (o, r) in objects.iter().zip(&results) {
        rejections.merge(&r.rejections);
        per_object.push(r.found);
        if let Some(last) = r.rows.last().filter(|row| !row.is_ok()) {
            short.push(format!("{}: {}", o.object_id, last.status));
        }
        out.extend(r.rows.iter().cloned());
    }
    let batch = io::with_metadata(grasps::to_batch(&out), prov.to_metadata());
    io::write_table(&args.output.output, &batch)?;

    for line in &short {
        defgrasp_cli::summary("antipodal", quiet, line);
    }
    defgrasp_cli::summary(
        "antipodal",
        quiet,
        summary_line(
            &args,
            objects.len(),
            &per_object,
            short.len(),
            &rejections,
            start,
        ),
    );
    Ok(())
}
