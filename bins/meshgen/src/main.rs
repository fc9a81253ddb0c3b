//! `meshgen`: primitive families and imported surface meshes → quality tetrahedral meshes.
//!
//! Writes the `objects` table (one row per mesh, with its quality report); `export` reads it and
//! writes one VTU or MSH file per object. Meshing cost grows with the vertex count (linearly) and,
//! for imports, with log(triangles) per inside/outside query.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args as ClapArgs, Parser, Subcommand, ValueEnum};
use defgrasp_cli::anyhow::{self, Context};
use defgrasp_cli::{
    InputArg, OutputArg, QuietArg, SeedArg, ThreadsArg, bad_input, progress, summary,
};
use defgrasp_core::schema::objects::{self, ObjectRow};
use defgrasp_core::{Provenance, io};
use defgrasp_geom::family::{DEFAULT_PER_FAMILY, FAMILIES, family};
use defgrasp_geom::{
    DEFAULT_GRADING, MeshError, MeshOptions, Refinement, Shape, export, mesh_file, mesh_shape,
};
use rayon::prelude::*;

const AFTER_HELP: &str = "\
Examples:
  meshgen shape cuboid --size 0.04,0.04,0.04 -o cube.parquet
  meshgen shape ellipsoid --radii 0.025,0.025,0.025 --target-vertices 3000 -o sphere.parquet
  meshgen shape ellipsoid --radii 0.025,0.025,0.025 --refine-at 0,0,0.025:0.0005 \
      --refine-at 0,0,-0.025:0.0005 -o ball.parquet      # graded towards two poles
  meshgen shape cylinder --radius 0.02 --height 0.08 --fillet 0.003 -o - | antipodal -i - -o grasps.parquet
  meshgen family -o objects.parquet                      # the default 60 training objects
  meshgen family --families cup,annulus --per-family 4 --seed 3 -o tubes.parquet
  meshgen import scan.stl --scale 0.001 --id pear -o pear.parquet
  meshgen export -i objects.parquet --format vtu --dir meshes/";

/// Primitive families and imported scans → quality tetrahedral meshes (isosurface stuffing on a
/// body-centred cubic lattice). All lengths in metres; every object is centred on its centroid.
#[derive(Parser)]
#[command(name = "meshgen", version, after_help = AFTER_HELP)]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Mesh one primitive.
    Shape {
        #[command(subcommand)]
        shape: ShapeCmd,
    },
    /// Mesh a reproducible set of primitives per family (default: 60 objects, 10 per family).
    Family {
        /// Families to generate (comma-separated): cuboid, cylinder, ellipsoid, annulus, prism, cup.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "cuboid,cylinder,ellipsoid,annulus,prism,cup"
        )]
        families: Vec<String>,
        /// Objects per family.
        #[arg(long, value_name = "N", default_value_t = DEFAULT_PER_FAMILY)]
        per_family: usize,
        #[command(flatten)]
        seed: SeedArg,
        #[command(flatten)]
        threads: ThreadsArg,
        #[command(flatten)]
        common: Common,
    },
    /// Mesh a surface mesh file (.obj, .stl or .ply): welds vertices, drops degenerate and
    /// duplicate faces, and decides inside/outside by the generalized winding number, so small
    /// holes, flipped faces and overlapping shells are tolerated.
    Import {
        /// Surface mesh file.
        file: PathBuf,
        /// Factor from file units to metres (0.001 for millimetres).
        #[arg(long, value_name = "S", default_value_t = 1.0)]
        scale: f64,
        /// Object id (default: scan-<file stem>).
        #[arg(long, value_name = "NAME")]
        id: Option<String>,
        #[command(flatten)]
        common: Common,
    },
    /// Write each object of an objects table as a mesh file (VTU with a per-vertex is_surface
    /// flag, or Gmsh MSH 2.2) named <object_id>.<format>.
    Export {
        #[command(flatten)]
        input: InputArg,
        /// File format.
        #[arg(long, value_enum)]
        format: Format,
        /// Directory to write into (created if missing).
        #[arg(long, value_name = "DIR")]
        dir: PathBuf,
        #[command(flatten)]
        quiet: QuietArg,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Vtu,
    Msh,
}

#[derive(Subcommand)]
enum ShapeCmd {
    /// Box; sharp edges unless --fillet rounds them.
    Cuboid {
        /// Edge lengths X,Y,Z (m).
        #[arg(long, value_name = "X,Y,Z", value_delimiter = ',', required = true)]
        size: Vec<f64>,
        /// Radius rounding every edge and corner (m); 0 keeps them sharp.
        #[arg(long, value_name = "R", default_value_t = 0.0)]
        fillet: f64,
        #[command(flatten)]
        common: Common,
    },
    /// Solid cylinder along z.
    Cylinder {
        /// Radius (m).
        #[arg(long, value_name = "R")]
        radius: f64,
        /// Height (m).
        #[arg(long, value_name = "H")]
        height: f64,
        /// Radius rounding both rims (m); 0 keeps them sharp.
        #[arg(long, value_name = "R", default_value_t = 0.0)]
        fillet: f64,
        #[command(flatten)]
        common: Common,
    },
    /// Ellipsoid (a sphere when the three radii are equal).
    Ellipsoid {
        /// Semi-axes A,B,C (m).
        #[arg(long, value_name = "A,B,C", value_delimiter = ',', required = true)]
        radii: Vec<f64>,
        #[command(flatten)]
        common: Common,
    },
    /// Tube along z.
    Annulus {
        /// Outer radius (m).
        #[arg(long, value_name = "R")]
        outer_radius: f64,
        /// Inner radius (m).
        #[arg(long, value_name = "R")]
        inner_radius: f64,
        /// Height (m).
        #[arg(long, value_name = "H")]
        height: f64,
        #[command(flatten)]
        common: Common,
    },
    /// Right prism along z over a regular polygon.
    Prism {
        /// Number of sides (≥ 3).
        #[arg(long, value_name = "N")]
        sides: u32,
        /// Circumradius of the polygon (m).
        #[arg(long, value_name = "R")]
        radius: f64,
        /// Height (m).
        #[arg(long, value_name = "H")]
        height: f64,
        /// Radius rounding every edge (m); 0 keeps them sharp.
        #[arg(long, value_name = "R", default_value_t = 0.0)]
        fillet: f64,
        #[command(flatten)]
        common: Common,
    },
    /// Cylindrical cup along z: open top, closed bottom, wall and bottom of thickness --wall.
    Cup {
        /// Outer radius (m).
        #[arg(long, value_name = "R")]
        radius: f64,
        /// Height (m).
        #[arg(long, value_name = "H")]
        height: f64,
        /// Wall and bottom thickness (m).
        #[arg(long, value_name = "T")]
        wall: f64,
        #[command(flatten)]
        common: Common,
    },
}

/// Resolution and output, shared by the meshing subcommands.
#[derive(ClapArgs, Clone)]
struct Common {
    /// Vertices to aim for per mesh (met within ±10 %; thin walls may need more).
    #[arg(long, value_name = "N", default_value_t = 1000)]
    target_vertices: usize,
    /// Lattice edge length (m); overrides --target-vertices.
    #[arg(long, value_name = "H")]
    edge_length: Option<f64>,
    /// Grade the mesh towards a point (x,y,z in metres, in the output's frame, which is centred
    /// on the volume centroid) with edges of SIZE metres there, e.g. at the two contacts of a
    /// grasp; repeatable. The lattice is still chosen by --target-vertices or --edge-length and
    /// refined by longest-edge bisection, so the vertex count grows beyond the target.
    #[arg(long, value_name = "X,Y,Z:SIZE", value_parser = parse_refinement)]
    refine_at: Vec<Refinement>,
    /// How fast the wanted edge length grows away from a --refine-at point (metres per metre).
    #[arg(long, value_name = "G", default_value_t = DEFAULT_GRADING)]
    refine_grading: f64,
    #[command(flatten)]
    output: OutputArg,
    #[command(flatten)]
    quiet: QuietArg,
}

impl Common {
    fn options(&self) -> MeshOptions {
        MeshOptions {
            target_vertices: self.target_vertices,
            edge_length: self.edge_length,
            refine: self.refine_at.clone(),
            grading: self.refine_grading,
        }
    }
}

/// `X,Y,Z:SIZE`, e.g. `0,0,0.025:0.0005`.
fn parse_refinement(s: &str) -> Result<Refinement, String> {
    let err = || format!("'{s}' is not X,Y,Z:SIZE (metres), e.g. 0,0,0.025:0.0005");
    let (point, size) = s.split_once(':').ok_or_else(err)?;
    let xyz: Vec<f64> = point
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| err())?;
    let size: f64 = size.trim().parse().map_err(|_| err())?;
    match xyz[..] {
        [x, y, z] if [x, y, z, size].iter().all(|v| v.is_finite()) && size > 0.0 => {
            Ok(Refinement {
                center: [x, y, z],
                size,
            })
        }
        _ => Err(err()),
    }
}

fn main() -> ExitCode {
    defgrasp_cli::run_main("meshgen", || run(Args::parse()))
}

/// Bad shapes, options and input files are the user's to fix (exit 2); anything else is ours.
fn mesh_err(what: &str, e: MeshError) -> anyhow::Error {
    match e {
        MeshError::Topology(_) => anyhow::anyhow!("{what}: {e}"),
        e => bad_input(format!("{what}: {e}")),
    }
}

fn write(common: &Common, rows: &[ObjectRow], prov: Provenance) -> anyhow::Result<()> {
    let batch = io::with_metadata(objects::to_batch(rows), prov.to_metadata());
    io::write_table(&common.output.output, &batch)?;
    let worst = |f: fn(&ObjectRow) -> f64, max: bool| {
        rows.iter().map(f).fold(
            if max {
                f64::NEG_INFINITY
            } else {
                f64::INFINITY
            },
            |a, b| if max { a.max(b) } else { a.min(b) },
        )
    };
    let line = format!(
        "{} object(s), {} vertices, {} tets; dihedral {:.1}°..{:.1}°, volume error ≤ {:.2e}, Hausdorff ≤ {:.3} h → {}",
        rows.len(),
        rows.iter().map(|r| r.vertices.len()).sum::<usize>(),
        rows.iter().map(|r| r.tets.len()).sum::<usize>(),
        worst(|r| r.min_dihedral_deg, false),
        worst(|r| r.max_dihedral_deg, true),
        worst(|r| r.volume_error, true),
        worst(|r| r.hausdorff / r.edge_length, true),
        common.output.output
    );
    summary("meshgen", common.quiet.quiet, line);
    if common.edge_length.is_none() && common.refine_at.is_empty() && !common.quiet.quiet {
        for r in rows {
            let ratio = r.vertices.len() as f64 / common.target_vertices as f64;
            if ratio > 1.1 {
                eprintln!(
                    "meshgen: note: '{}' has {} vertices, {ratio:.1}× the target of {}: a thin wall needs two lattice cells across and the lattice is uniform, so the whole shape is meshed at the wall's spacing ({:.1} mm); a thicker wall gives fewer",
                    r.object_id,
                    r.vertices.len(),
                    common.target_vertices,
                    1e3 * r.edge_length
                );
            } else if ratio < 0.9 {
                eprintln!(
                    "meshgen: note: '{}' has {} vertices, {ratio:.2}× the target of {}",
                    r.object_id,
                    r.vertices.len(),
                    common.target_vertices
                );
            }
        }
    }
    Ok(())
}

fn three(v: &[f64], flag: &str) -> anyhow::Result<[f64; 3]> {
    match v {
        [a, b, c] => Ok([*a, *b, *c]),
        _ => Err(bad_input(format!(
            "{flag} needs three comma-separated values, got {}",
            v.len()
        ))),
    }
}

fn shape_of(cmd: &ShapeCmd) -> anyhow::Result<(Shape, &Common)> {
    Ok(match cmd {
        ShapeCmd::Cuboid {
            size,
            fillet,
            common,
        } => {
            let size = three(size, "--size")?;
            (
                if *fillet > 0.0 {
                    Shape::RoundedCuboid {
                        size,
                        fillet: *fillet,
                    }
                } else {
                    Shape::Cuboid { size }
                },
                common,
            )
        }
        ShapeCmd::Cylinder {
            radius,
            height,
            fillet,
            common,
        } => (
            Shape::Cylinder {
                radius: *radius,
                height: *height,
                fillet: *fillet,
            },
            common,
        ),
        ShapeCmd::Ellipsoid { radii, common } => (
            Shape::Ellipsoid {
                radii: three(radii, "--radii")?,
            },
            common,
        ),
        ShapeCmd::Annulus {
            outer_radius,
            inner_radius,
            height,
            common,
        } => (
            Shape::Annulus {
                outer: *outer_radius,
                inner: *inner_radius,
                height: *height,
            },
            common,
        ),
        ShapeCmd::Prism {
            sides,
            radius,
            height,
            fillet,
            common,
        } => (
            Shape::Prism {
                sides: *sides,
                radius: *radius,
                height: *height,
                fillet: *fillet,
            },
            common,
        ),
        ShapeCmd::Cup {
            radius,
            height,
            wall,
            common,
        } => (
            Shape::Cup {
                radius: *radius,
                height: *height,
                wall: *wall,
            },
            common,
        ),
    })
}

fn run(args: Args) -> anyhow::Result<()> {
    let prov = Provenance::new("meshgen", env!("CARGO_PKG_VERSION"));
    match args.cmd {
        Cmd::Shape { shape } => {
            let (s, common) = shape_of(&shape)?;
            let row = mesh_shape(&s, &common.options()).map_err(|e| mesh_err(&s.id(), e))?;
            write(common, &[row], prov)
        }
        Cmd::Family {
            families,
            per_family,
            seed,
            threads,
            common,
        } => {
            threads.init()?;
            let rows = mesh_families(&families, per_family, seed.seed, &common)?;
            write(&common, &rows, prov.seed(seed.seed))
        }
        Cmd::Import {
            file,
            scale,
            id,
            common,
        } => {
            let row = mesh_file(&file, scale, id.as_deref(), &common.options())
                .map_err(|e| mesh_err("import", e))?;
            write(&common, &[row], prov)
        }
        Cmd::Export {
            input,
            format,
            dir,
            quiet,
        } => export_meshes(&input, format, &dir, quiet.quiet),
    }
}

/// The meshes of `per_family` shapes of each family, meshed in parallel.
fn mesh_families(
    families: &[String],
    per_family: usize,
    seed: u64,
    common: &Common,
) -> anyhow::Result<Vec<ObjectRow>> {
    let mut shapes = Vec::new();
    for name in families {
        let name = name.trim();
        let list = family(name, per_family, seed).ok_or_else(|| {
            bad_input(format!(
                "unknown family '{name}' (known: {})",
                FAMILIES.join(", ")
            ))
        })?;
        shapes.extend(list);
    }
    let pb = progress(shapes.len() as u64, "meshgen", common.quiet.quiet);
    let opts = common.options();
    let rows: Vec<Result<ObjectRow, anyhow::Error>> = shapes
        .par_iter()
        .map(|s| {
            let r = mesh_shape(s, &opts).map_err(|e| mesh_err(&s.id(), e));
            pb.inc(1);
            r
        })
        .collect();
    pb.finish_and_clear();
    rows.into_iter().collect()
}

/// `meshgen export`: one mesh file per object.
fn export_meshes(input: &InputArg, format: Format, dir: &Path, quiet: bool) -> anyhow::Result<()> {
    let rows = io::read_rows(&input.input, &objects::spec(), objects::from_batch)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating '{}'", dir.display()))?;
    let ext = match format {
        Format::Vtu => "vtu",
        Format::Msh => "msh",
    };
    for r in &rows {
        let path = dir.join(format!("{}.{ext}", export::file_stem(&r.object_id)));
        match format {
            Format::Vtu => export::write_vtu(&path, r, &[]),
            Format::Msh => export::write_msh(&path, r),
        }
        .with_context(|| format!("writing '{}'", path.display()))?;
    }
    summary(
        "meshgen",
        quiet,
        format!("{} {ext} file(s) → {}", rows.len(), dir.display()),
    );
    Ok(())
}
