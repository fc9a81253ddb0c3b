//! # defgrasp-geom
//!
//! Tetrahedral meshes of the objects every other stage works on:
//! - [`Shape`]: primitive families (cuboid, cylinder, ellipsoid, annulus, prism, cup) as implicit
//!   solids with analytic volumes and crease curves;
//! - [`mesh_shape`]: isosurface stuffing on a body-centred cubic lattice (Labelle & Shewchuk
//!   2007), lattice-aligned for planar faces, with crease snapping and guarded smoothing, giving an
//!   `objects` row with its quality report (dihedral angles, volume error, Hausdorff distance);
//! - [`quality`]: volumes, dihedral angles, boundary extraction, manifold checks.
//!
//! ```
//! use defgrasp_geom::{mesh_shape, MeshOptions, Shape};
//! let row = mesh_shape(&Shape::Cuboid { size: [0.04, 0.04, 0.04] }, &MeshOptions::default()).unwrap();
//! assert!(row.volume_error < 1e-9);
//! ```
//!
//! It does not mesh with grading (uniform lattices only) and does not repair self-intersecting
//! input beyond what the winding-number inside test tolerates.

pub mod family;
pub mod mesher;
pub mod quality;
pub mod shape;
pub mod stuffing;

pub use mesher::{MeshError, MeshOptions, mesh_shape};
pub use shape::{Crease, Shape};
