//! # defgrasp-geom
//!
//! Tetrahedral meshes of the objects every other stage works on:
//! - [`Shape`]: primitive families (cuboid, cylinder, ellipsoid, annulus, prism, cup) as implicit
//!   solids with analytic volumes and crease curves;
//! - [`mesh_shape`]: isosurface stuffing on a body-centred cubic lattice (Labelle & Shewchuk
//!   2007), lattice-aligned for planar faces, with crease snapping and guarded smoothing, giving an
//!   `objects` row with its quality report (dihedral angles, volume error, Hausdorff distance);
//! - [`family`]: the seeded default families (`meshgen family`);
//! - [`import`]: OBJ/STL/PLY reading, welding, orientation repair, fast generalized winding
//!   number inside test, [`mesh_file`];
//! - [`export`]: VTU (with extra point fields, [`write_vtu`]) and Gmsh MSH 2.2;
//! - [`quality`]: volumes, dihedral angles, boundary extraction, manifold checks.
//!
//! Boundary vertices on curved patches sit about half a chord sagitta outside the true surface
//! (so the mesh volume matches the analytic one); vertices on planar faces and creases lie on
//! them exactly.
//!
//! ```
//! use defgrasp_geom::{mesh_shape, MeshOptions, Shape};
//! let row = mesh_shape(&Shape::Cuboid { size: [0.04, 0.04, 0.04] }, &MeshOptions::default()).unwrap();
//! assert!(row.volume_error < 1e-9);
//! ```
//!
//! Meshes are uniform unless [`MeshOptions::refine`] names points to grade towards: the finished
//! mesh is then refined there by conforming longest-edge bisection ([`grading`]), e.g. at the
//! contacts of a Hertz validation. It does not repair self-intersecting input beyond what the
//! winding-number inside test tolerates.

pub mod export;
pub mod family;
pub mod grading;
pub mod import;
pub mod mesher;
pub mod quality;
pub mod shape;
pub mod stuffing;

pub use export::{PointField, write_msh, write_vtu};
pub use grading::Refinement;
pub use import::{mesh_file, mesh_surface, read_surface};
pub use mesher::{DEFAULT_GRADING, MeshError, MeshOptions, mesh_shape};
pub use shape::{Crease, Shape};
