//! `evaluate groups`: training groups for unseen test objects by Chamfer distance (Table II).

use std::path::PathBuf;

use clap::Parser;
use defgrasp_cli::anyhow::{self, Context};
use defgrasp_cli::{InputArg, QuietArg, SeedArg, ThreadsArg, bad_input, summary};
use defgrasp_core::io;
use defgrasp_core::schema::objects;
use defgrasp_eval::chamfer::groups_by_distance;

const EXAMPLES: &str = "\
Examples:
  evaluate groups -i objects/ --test-objects lemon,strawberry --groups 3 --size 5 -o groups.txt
  evaluate groups -i objects.parquet --test-objects mug --groups 1 --size 10   # to stdout";

/// Training groups for unseen test objects by Chamfer distance (the paper's Table II): the other
/// objects are ranked by their mean Chamfer distance d_C to the test objects; group 1 takes the
/// nearest --size, group 2 the next, and so on. Prints one line per group, `groupK id,id,...`,
/// then `all` with every grouped object; d_C per group goes to stderr.
#[derive(Parser, Debug)]
#[command(name = "evaluate groups", version, after_help = EXAMPLES)]
pub struct GroupsArgs {
    #[command(flatten)]
    input: InputArg,
    /// Test object ids (comma-separated); they are never grouped.
    #[arg(
        long = "test-objects",
        value_name = "IDS",
        value_delimiter = ',',
        required = true
    )]
    test_objects: Vec<String>,
    /// Number of groups.
    #[arg(long, value_name = "N", default_value_t = 3)]
    groups: usize,
    /// Objects per group.
    #[arg(long, value_name = "N", default_value_t = 5)]
    size: usize,
    /// Surface samples per object for d_C (count).
    #[arg(long, value_name = "N", default_value_t = 10_000)]
    samples: usize,
    /// Text file to write the groups to (written atomically), or - for stdout.
    #[arg(short = 'o', long = "output", value_name = "PATH", default_value = "-")]
    output: PathBuf,
    #[command(flatten)]
    seed: SeedArg,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
}

pub fn run(args: GroupsArgs) -> anyhow::Result<()> {
    args.threads.init()?;
    if args.groups == 0 || args.size == 0 || args.samples == 0 {
        return Err(bad_input(
            "--groups, --size and --samples must be at least 1",
        ));
    }
    let rows = io::read_rows(&args.input.input, &objects::spec(), objects::from_batch)?;
    let groups = groups_by_distance(
        &rows,
        &args.test_objects,
        args.groups,
        args.size,
        args.samples,
        args.seed.seed,
    )
    .map_err(|e| bad_input(format!("reading '{}': {e}", args.input.input)))?;
    let mut lines = String::new();
    for g in &groups {
        lines.push_str(&format!("{} {}\n", g.name, g.object_ids.join(",")));
        summary(
            "evaluate groups",
            args.quiet.quiet,
            format!(
                "{}: {} object(s), mean d_C to the test objects {:.2} mm",
                g.name,
                g.object_ids.len(),
                g.mean_distance * 1e3
            ),
        );
    }
    if args.output.as_os_str() == "-" {
        print!("{lines}");
    } else {
        defgrasp_cli::write_text_atomically(&args.output, &lines)
            .with_context(|| format!("writing '{}'", args.output.display()))?;
    }
    Ok(())
}
