//! # defgrasp-grasp
//!
//! The Franka Emika hand and the antipodal grasp sampler, shared by `antipodal`, `femsim`,
//! `graphify` and `refine`:
//! - [`gripper`]: every hand dimension, named; [`gripper::Pose`]; the pads as exact rounded
//!   boxes ([`gripper::pad_box`]) and as triangle meshes ([`gripper::pad_surface_mesh`],
//!   [`gripper::place_pad`]); the palm box;
//! - [`contact`]: first-contact finger positions ([`contact::first_contact`], the paper's p_g);
//! - [`surface`]: an object's boundary for ray casts and collision tests (parry3d);
//! - [`sampler`]: the antipodal sampler ([`sampler::sample_grasps`]) writing `grasps` rows.
//!
//! ```
//! use defgrasp_grasp::gripper::{pad_surface_mesh, place_pad, Pose, PAD_MESH_SPACING};
//! let mesh = pad_surface_mesh(PAD_MESH_SPACING);
//! let finger1 = place_pad(&mesh, &Pose::identity(), 1, 0.01);
//! assert_eq!(finger1.len(), mesh.vertices.len());
//! ```
//!
//! It does no physics: the squeeze itself is `femsim`'s.

pub mod contact;
pub mod gripper;
pub mod sampler;
pub mod surface;

pub use contact::{ContactError, contact_width, first_contact};
pub use gripper::{PadMesh, Pose, pad_surface_mesh, pad_triangles, place_pad};
pub use sampler::{
    Rejection, Rejections, SampleResult, SamplerConfig, sample_grasps, sample_objects,
};
