//! `evaluate planning`: the grasp-planning check of the paper's §VII from femsim's truth.

use std::collections::HashMap;
use std::path::PathBuf;

use clap::Parser;
use defgrasp_cli::anyhow::{self, Context};
use defgrasp_cli::bad_input;
use defgrasp_core::io::{Location, read_rows};
use defgrasp_core::schema::{grasps, objects, refined, sims};
use defgrasp_eval::planning::{FinalQ, Objective, final_q, planning_report, rest_positions};
use defgrasp_eval::plot::box_plot_labeled;

const EXAMPLES: &str = "\
Examples:
  # the candidates' truth, refine's output and femsim run on it; the width baseline from the candidates
  evaluate planning --truth lemon-sims.parquet --refined refined.parquet \\
           --refined-truth refined-sims.parquet --grasps lemon-grasps.parquet --plot boxplot.png > table.md
  evaluate planning --truth sims.parquet --refined refined.parquet --refined-truth refined-sims.parquet \\
           --objective mean-residual-deformation --objects objects.parquet";

/// The grasp-planning check (DefGraspNets §VII) from femsim's ground truth: the true Q of all
/// candidates and of refine's low/high groups before and after refinement (a Markdown table on
/// stdout, and a box plot), and the planner metric: the fraction of the predicted low/high grasps
/// that are among the true lowest/highest 30 % of the candidates (paper: 88 %). With --grasps,
/// also the metric of ranking the candidates by antipodal width alone (narrowest = low), with as
/// many picks per end as the model's low group. Q is taken at the last substep (the largest
/// force) of ramps that ended `ok`; the others are left out and counted on stderr.
#[derive(Parser, Debug)]
#[command(name = "evaluate planning", version, after_help = EXAMPLES)]
pub struct PlanningArgs {
    /// `sims` of every candidate grasp (femsim on the candidates refine ranked).
    #[arg(long, value_name = "PATH")]
    truth: Location,

    /// `refined` table, the output of refine.
    #[arg(long, value_name = "PATH")]
    refined: Location,

    /// `sims` of the refined table (femsim run on refine's output).
    #[arg(long, value_name = "PATH")]
    refined_truth: Location,

    /// The Q to score, as refine's --objective names it.
    #[arg(long, value_name = "NAME", default_value = "mean-deformation", value_parser = Objective::NAMES)]
    objective: String,

    /// `grasps` table of the candidates: adds the width baseline.
    #[arg(long, value_name = "PATH")]
    grasps: Option<Location>,

    /// `objects` table: the rest positions mean-residual-deformation needs.
    #[arg(long, value_name = "PATH")]
    objects: Option<Location>,

    /// Also draw the groups' true Q as a PNG box plot here.
    #[arg(long, value_name = "PNG")]
    plot: Option<PathBuf>,
}

pub fn run(args: PlanningArgs) -> anyhow::Result<()> {
    let objective = Objective::parse(&args.objective).expect("clap checked the name");
    let rest = match &args.objects {
        Some(loc) => rest_positions(&read_rows(loc, &objects::spec(), objects::from_batch)?),
        None if objective.needs_objects() => {
            return Err(bad_input(format!(
                "--objective {} needs --objects (the rest positions)",
                objective.name()
            )));
        }
        None => HashMap::new(),
    };
    let truth = |loc: &Location| -> anyhow::Result<FinalQ> {
        let rows = read_rows(loc, &sims::spec(), sims::from_batch)?;
        let f = final_q(rows, objective, &rest).map_err(|e| bad_input(format!("{loc}: {e}")))?;
        if f.failed > 0 {
            eprintln!(
                "{loc}: {} grasps left out, their ramps did not end `ok`",
                f.failed
            );
        }
        Ok(f)
    };
    let all = truth(&args.truth)?;
    let refined_q = truth(&args.refined_truth)?;
    let refined = read_rows(&args.refined, &refined::spec(), refined::from_batch)?;
    let candidates = match &args.grasps {
        Some(loc) => Some(read_rows(loc, &grasps::spec(), grasps::from_batch)?),
        None => None,
    };
    let report = planning_report(&all.q, &refined, &refined_q.q, candidates.as_deref());
    print!("{}", report.markdown());
    if let Some(png) = &args.plot {
        let title = format!("ground-truth {} (femsim) by group", objective.name());
        let y = if objective == Objective::MeanStress {
            "Q (Pa)"
        } else {
            "Q (m)"
        };
        box_plot_labeled(png, &title, y, &report.groups)
            .with_context(|| format!("writing {}", png.display()))?;
        println!("box plot: {}", png.display());
    }
    Ok(())
}
