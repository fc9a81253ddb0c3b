//! `render`: pictures (PNG) and ParaView files (VTU) of the stress and deformation fields of one
//! grasp, true beside predicted beside their error, in the spirit of the paper's Fig. 3.
//!
//! Reads `objects`, `sims` and optionally `preds`; writes `<stem>-stress.png`,
//! `<stem>-deformation.png` and `<stem>.vtu` into `--out-dir`. Cost: reading the tables, then
//! milliseconds per picture.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use defgrasp_cli::bad_input;
use defgrasp_core::io::{Location, read_rows};
use defgrasp_core::schema::objects::{self, ObjectRow};
use defgrasp_core::schema::preds::{self, PredRow};
use defgrasp_core::schema::sims::{self, SimRow};
use defgrasp_geom::export::{PointField, write_vtu};
use defgrasp_render::{Panel, View, render_panels};

/// Draw the true (and predicted) stress and deformation fields of one grasp on its object.
///
/// Stress is von Mises in kPa; deformation is the displacement norm in mm. Each field is drawn
/// on the deformed surface (displacements scaled by --deform-scale); the error panel is drawn on
/// the rest shape. The VTU holds the tet mesh at rest with every field as point data, for ParaView.
#[derive(Debug, Parser)]
#[command(
    version,
    after_help = "Examples:
  render --objects objects.parquet --truth sims.parquet --preds preds.parquet --out-dir fields
  render --objects objects.parquet --truth sims.parquet --object cylinder-03 --grasp 7 --substep 50 --out-dir fields"
)]
struct Args {
    /// `objects` table.
    #[arg(long, value_name = "PATH")]
    objects: Location,
    /// `sims` table (ground truth).
    #[arg(long, value_name = "PATH")]
    truth: Location,
    /// `preds` table; without it only the true fields are drawn.
    #[arg(long, value_name = "PATH")]
    preds: Option<Location>,
    /// Object to draw (default: the first one with predictions, else with simulations).
    #[arg(long)]
    object: Option<String>,
    /// Grasp to draw (default: the first of the object).
    #[arg(long)]
    grasp: Option<u32>,
    /// Young's modulus of the simulation to draw, Pa (default: the first present).
    #[arg(long, value_name = "PA")]
    youngs: Option<f64>,
    /// Substep to draw (default: the last one, at the full force).
    #[arg(long)]
    substep: Option<u16>,
    /// Scale applied to displacements when drawing the deformed shape (1 = true scale).
    #[arg(long, default_value_t = 1.0)]
    deform_scale: f64,
    /// Directory for the pictures and the VTU (created if missing).
    #[arg(long, value_name = "DIR")]
    out_dir: PathBuf,
    #[command(flatten)]
    quiet: defgrasp_cli::QuietArg,
}

fn main() -> ExitCode {
    defgrasp_cli::run_main("render", || run(Args::parse()))
}

/// The true field (and, with a prediction, the predicted one and the error) of stress and of
/// deformation on the deformed object, one PNG per field.
fn draw_fields(
    args: &Args,
    obj: &ObjectRow,
    t: &SimRow,
    p: Option<&PredRow>,
    stem: &str,
) -> anyhow::Result<()> {
    let (oid, gid, e, sub) = (&t.object_id, t.grasp_id, t.youngs_modulus, t.substep);
    let deformed = |u: &[[f32; 3]]| -> Vec<[f64; 3]> {
        obj.vertices
            .iter()
            .zip(u)
            .map(|(x, d)| std::array::from_fn(|k| x[k] + args.deform_scale * d[k] as f64))
            .collect()
    };
    let norm_mm = |u: &[[f32; 3]]| -> Vec<f64> {
        u.iter()
            .map(|d| 1e3 * d.iter().map(|&c| (c as f64).powi(2)).sum::<f64>().sqrt())
            .collect()
    };
    let kpa = |s: &[f32]| -> Vec<f64> { s.iter().map(|&v| v as f64 / 1e3).collect() };
    let faces = &obj.surface_faces;
    let view = View::default();
    let title = format!(
        "{oid}, grasp {gid}, E = {e:.1e} Pa, substep {sub}, F = {:.2} N",
        t.force
    );
    for (field, unit, tv, pv, err) in [
        (
            "stress",
            "kPa",
            kpa(&t.stress),
            p.map(|p| kpa(&p.stress)),
            p.map(|p| {
                p.stress
                    .iter()
                    .zip(&t.stress)
                    .map(|(a, b)| (a - b).abs() as f64 / 1e3)
                    .collect::<Vec<_>>()
            }),
        ),
        (
            "deformation",
            "mm",
            norm_mm(&t.displacement),
            p.map(|p| norm_mm(&p.displacement)),
            p.map(|p| {
                p.displacement
                    .iter()
                    .zip(&t.displacement)
                    .map(|(a, b)| {
                        1e3 * (0..3)
                            .map(|k| ((a[k] - b[k]) as f64).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .collect::<Vec<_>>()
            }),
        ),
    ] {
        // true and predicted share one colour range so they compare
        let hi = tv
            .iter()
            .chain(pv.iter().flatten())
            .copied()
            .fold(0.0f64, f64::max);
        let mut panels = vec![
            Panel::new(
                &format!("true {field} ({unit})"),
                &deformed(&t.displacement),
                faces,
                tv,
            )
            .with_range(0.0, hi),
        ];
        if let (Some(p), Some(pv), Some(err)) = (p, pv, err) {
            panels.push(
                Panel::new(
                    &format!("predicted {field} ({unit})"),
                    &deformed(&p.displacement),
                    faces,
                    pv,
                )
                .with_range(0.0, hi),
            );
            panels.push(Panel::new(
                &format!("|error| ({unit})"),
                &obj.vertices,
                faces,
                err,
            ));
        }
        let png = args.out_dir.join(format!("{stem}-{field}.png"));
        render_panels(&png, &title, &panels, &view)?;
    }
    Ok(())
}

/// The VTU point fields: true stress and displacement, and with a prediction the predicted ones
/// and their errors.
fn vtu_fields(t: &SimRow, p: Option<&PredRow>) -> Vec<(&'static str, PointField)> {
    let to64 = |u: &[[f32; 3]]| {
        u.iter()
            .map(|d| d.map(|c| c as f64))
            .collect::<Vec<[f64; 3]>>()
    };
    let mut fields = vec![
        (
            "stress_true",
            PointField::Scalar(t.stress.iter().map(|&v| v as f64).collect()),
        ),
        (
            "displacement_true",
            PointField::Vector(to64(&t.displacement)),
        ),
    ];
    if let Some(p) = p {
        fields.push((
            "stress_pred",
            PointField::Scalar(p.stress.iter().map(|&v| v as f64).collect()),
        ));
        fields.push((
            "displacement_pred",
            PointField::Vector(to64(&p.displacement)),
        ));
        fields.push((
            "stress_error",
            PointField::Scalar(
                p.stress
                    .iter()
                    .zip(&t.stress)
                    .map(|(a, b)| (a - b) as f64)
                    .collect(),
            ),
        ));
        fields.push((
            "displacement_error",
            PointField::Vector(
                p.displacement
                    .iter()
                    .zip(&t.displacement)
                    .map(|(a, b)| std::array::from_fn(|k| (a[k] - b[k]) as f64))
                    .collect(),
            ),
        ));
    }
    fields
}

fn run(args: Args) -> anyhow::Result<()> {
    let objects = read_rows(&args.objects, &objects::spec(), objects::from_batch)?;
    let truth = read_rows(&args.truth, &sims::spec(), sims::from_batch)?;
    let preds = match &args.preds {
        Some(p) => read_rows(p, &preds::spec(), preds::from_batch)?,
        None => Vec::new(),
    };
    let matches = |o: &str, g: u32, e: f64, s: u16| {
        args.object.as_deref().is_none_or(|x| x == o)
            && args.grasp.is_none_or(|x| x == g)
            && args.youngs.is_none_or(|x| (x - e).abs() <= 1e-9 * x.abs())
            && args.substep.is_none_or(|x| x == s)
    };
    // The sample: predicted rows choose it when present, else simulated ones; latest substep wins.
    let key = if preds.is_empty() {
        truth
            .iter()
            .filter(|r| r.is_ok() && matches(&r.object_id, r.grasp_id, r.youngs_modulus, r.substep))
            .map(|r| (r.object_id.clone(), r.grasp_id, r.youngs_modulus, r.substep))
            .fold(None, pick)
    } else {
        preds
            .iter()
            .filter(|r| matches(&r.object_id, r.grasp_id, r.youngs_modulus, r.substep))
            .map(|r| (r.object_id.clone(), r.grasp_id, r.youngs_modulus, r.substep))
            .fold(None, pick)
    };
    let (oid, gid, e, sub) = key.ok_or_else(|| {
        bad_input("no simulated (or predicted) sample matches --object/--grasp/--youngs/--substep")
    })?;
    let obj = objects
        .iter()
        .find(|o| o.object_id == oid)
        .ok_or_else(|| bad_input(format!("reading '{}': no object '{oid}'", args.objects)))?;
    let t = truth
        .iter()
        .find(|r| {
            r.object_id == oid && r.grasp_id == gid && r.youngs_modulus == e && r.substep == sub
        })
        .ok_or_else(|| {
            bad_input(format!(
                "reading '{}': no simulation of object '{oid}' grasp {gid} E {e} substep {sub}",
                args.truth
            ))
        })?;
    let n = obj.vertices.len();
    if t.stress.len() != n {
        return Err(bad_input(format!(
            "reading '{}': object '{oid}' grasp {gid}: {} stresses for {n} vertices",
            args.truth,
            t.stress.len()
        )));
    }
    let p = preds.iter().find(|r| {
        r.object_id == oid && r.grasp_id == gid && r.youngs_modulus == e && r.substep == sub
    });
    if let Some(p) = p
        && (p.stress.len() != n || p.displacement.len() != n)
    {
        return Err(bad_input(format!(
            "reading preds: object '{oid}' grasp {gid}: {} values for {n} vertices",
            p.stress.len()
        )));
    }
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("creating '{}'", args.out_dir.display()))?;
    let stem = format!(
        "{}-g{gid}-E{e:.0e}-s{sub}",
        defgrasp_geom::export::file_stem(&oid)
    );
    draw_fields(&args, obj, t, p, &stem)?;
    let fields = vtu_fields(t, p);
    let vtu = args.out_dir.join(format!("{stem}.vtu"));
    write_vtu(&vtu, obj, &fields).with_context(|| format!("writing '{}'", vtu.display()))?;
    defgrasp_cli::summary(
        "render",
        args.quiet.quiet,
        format!(
            "{oid} grasp {gid} substep {sub} → {}/{stem}-*.png, .vtu",
            args.out_dir.display()
        ),
    );
    Ok(())
}

/// Keeps the first (object, grasp, E) in order and, within it, the largest substep.
fn pick(
    best: Option<(String, u32, f64, u16)>,
    k: (String, u32, f64, u16),
) -> Option<(String, u32, f64, u16)> {
    match best {
        None => Some(k),
        Some(b) => {
            let same = b.0 == k.0 && b.1 == k.1 && b.2 == k.2;
            let earlier = (k.0.as_str(), k.1, k.2) < (b.0.as_str(), b.1, b.2);
            if (same && k.3 > b.3) || (!same && earlier) {
                Some(k)
            } else {
                Some(b)
            }
        }
    }
}
