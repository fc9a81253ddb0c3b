//! Fixtures for the workspace's tests and benchmarks, in one place. Every crate takes it as a
//! dev-dependency only; no stage binary links it.
//!
//! - [`lattice`]: the Kuhn lattice (a structured grid, each cell split into 6 tets around its main
//!   diagonal), as a box, a cube and a ball mapped from a cube grid, and the `objects` row of any
//!   vertices and tets.
//! - [`sims`]: `sims` rows of a force ramp whose targets say where they came from.
//! - [`graphs`]: `graphs` rows of a lattice box squeezed by the Franka pads, with smooth analytic
//!   targets that grow with the force.
//! - [`grasps`]: a hand pose grasping the lattice cube.
//! - [`surfaces`]: analytic surface meshes (boxes, ellipsoids) for the grasp sampler.
//!
//! ```
//! let cube = defgrasp_testkit::lattice::cube_object("cube", 3, 0.01); // 27 vertices, 2 cm cube
//! assert_eq!((cube.vertices.len(), cube.tets.len()), (27, 48));
//! ```

pub mod graphs;
pub mod grasps;
pub mod lattice;
pub mod sims;
pub mod surfaces;
