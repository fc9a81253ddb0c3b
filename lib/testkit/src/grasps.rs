//! Hand poses for the lattice objects.

use defgrasp_grasp::contact::FACE_CENTER_Z;
use defgrasp_grasp::gripper::Pose;
use nalgebra::{Matrix3, Rotation3, Vector3};

/// A hand approaching a cube centred at the origin from +z with the pads' contact-face centres
/// near the cube's centre, closing along the object's y axis, turned by `tilt` (rad, about the
/// hand's x and z axes) and shifted by `shift` (m, object frame).
pub fn cube_grasp(tilt: [f64; 2], shift: [f64; 3]) -> Pose {
    let base = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    let r = base * Rotation3::from_euler_angles(tilt[0], 0.0, tilt[1]).into_inner();
    let centre = Vector3::from(shift);
    Pose {
        rotation: r,
        translation: centre - r * Vector3::new(0.0, 0.0, FACE_CENTER_Z),
    }
}
