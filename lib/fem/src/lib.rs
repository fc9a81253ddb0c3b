//! defgrasp-fem: quasi-static FEM of a force-controlled parallel-jaw squeeze.
//! (Crate docs are completed below.)

pub mod contact;
pub mod elastic;
pub mod energy;
pub mod material;
pub mod mesh;
pub mod sim;
pub mod solver;
pub mod system;

pub use mesh::{FemMesh, MeshError};
pub use sim::{Gripper, SimParams, Status, StepOutput, simulate_grasp};
pub use system::LinearSystem;
