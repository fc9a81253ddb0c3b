//! First-contact finger positions (the paper's p_g).
//!
//! As in the authors' code (`gripper_pos_at_first_contact`): with the hand fully open, take the
//! object surface vertices whose projection along the closing axis falls on a pad's flat contact
//! face (the rectangle |x| ≤ [`FACE_HALF_X`], [`FACE_Z`] in the hand frame), and per finger the
//! smallest gap d between that face and those vertices along the finger's closing direction. The
//! finger position is q = d + [`FIRST_CONTACT_SQUEEZE`]: closed until it touches the nearest
//! vertex, then 0.5 mm further, so that vertex overlaps the pad by exactly 0.5 mm.
//!
//! (The authors' `p = 0.04 − d + 0.0005` measures d from a reference vertex of their pad mesh
//! whose position is not published; the squeeze is taken here as the schema defines it: 0.5 mm
//! of overlap.)

use nalgebra::Point3;

use crate::gripper::{
    FINGER_TRAVEL, FIRST_CONTACT_SQUEEZE, PAD_BASE_Z, PAD_FILLET, PAD_INNER_OPEN, PAD_LENGTH,
    PAD_THICKNESS, PAD_WIDTH, Pose, finger_sign,
};

/// Half width of the flat contact face along the hand's x axis (m): the pad's core box.
pub const FACE_HALF_X: f64 = PAD_WIDTH / 2.0 - PAD_FILLET;
/// Extent of the flat contact face along the approach axis (m, hand frame).
pub const FACE_Z: [f64; 2] = [
    PAD_BASE_Z + PAD_FILLET,
    PAD_BASE_Z + PAD_LENGTH - PAD_FILLET,
];
/// The centre of the flat contact faces along the approach axis (m, hand frame).
pub const FACE_CENTER_Z: f64 = PAD_BASE_Z + PAD_LENGTH / 2.0;

/// Why first-contact positions could not be found.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ContactError {
    #[error("no object surface vertex lies under the contact face of finger {finger}")]
    NothingUnderPad { finger: usize },
    #[error("finger {finger} would travel {travel:.4} m to touch the object (at most {max} m)")]
    TravelExceeded {
        finger: usize,
        travel: f64,
        max: f64,
    },
    #[error("the open pad of finger {finger} already penetrates the object by {depth:.4} m")]
    OpenPadPenetrates { finger: usize, depth: f64 },
}

/// Whether a hand-frame point projects onto the flat contact face of the pads.
pub fn under_contact_face(p: &Point3<f64>) -> bool {
    p.x.abs() <= FACE_HALF_X && p.z >= FACE_Z[0] && p.z <= FACE_Z[1]
}

/// The gap (m) from the open contact face of each finger to the nearest object surface vertex
/// under it, along the finger's closing direction; `None` where no vertex is under the face.
/// Vertices behind a pad's back face are ignored; vertices inside the open pad give a negative gap.
pub fn open_gaps(surface_vertices: &[Point3<f64>], pose: &Pose) -> [Option<f64>; 2] {
    let mut gap = [None::<f64>; 2];
    for v in surface_vertices {
        let p = pose.inverse_apply(v);
        if !under_contact_face(&p) {
            continue;
        }
        for (f, g) in gap.iter_mut().enumerate() {
            // distance still to close: positive while the vertex is in front of the face
            let d = PAD_INNER_OPEN - finger_sign(f) * p.y;
            if d < -PAD_THICKNESS {
                continue;
            }
            *g = Some(g.map_or(d, |g| g.min(d)));
        }
    }
    gap
}

/// How far each finger closes from fully open (m) until it touches the object surface, plus
/// [`FIRST_CONTACT_SQUEEZE`]: `[q0, q1]`, finger 0 on the hand's +y side.
///
/// `surface_vertices` are the object's surface vertices in the object frame; `pose` is the hand
/// frame in the object frame. Fails when no vertex lies under a pad's contact face, when a finger
/// would have to travel more than [`FINGER_TRAVEL`], or when the open pad already penetrates.
pub fn first_contact(
    surface_vertices: &[Point3<f64>],
    pose: &Pose,
) -> Result<[f64; 2], ContactError> {
    let gaps = open_gaps(surface_vertices, pose);
    let mut q = [0.0; 2];
    for f in 0..2 {
        let d = gaps[f].ok_or(ContactError::NothingUnderPad { finger: f })?;
        if d < 0.0 {
            return Err(ContactError::OpenPadPenetrates {
                finger: f,
                depth: -d,
            });
        }
        q[f] = d + FIRST_CONTACT_SQUEEZE;
        if q[f] > FINGER_TRAVEL {
            return Err(ContactError::TravelExceeded {
                finger: f,
                travel: q[f],
                max: FINGER_TRAVEL,
            });
        }
    }
    Ok(q)
}

/// Separation of the two inner contact faces (m) when each finger just touches the object, i.e.
/// at the first-contact positions `q` without the squeeze: 2·[`PAD_INNER_OPEN`] − Σ (q_i − squeeze).
/// This is the `grasps.width` column.
pub fn contact_width(q: &[f64; 2]) -> f64 {
    2.0 * PAD_INNER_OPEN - (q[0] - FIRST_CONTACT_SQUEEZE) - (q[1] - FIRST_CONTACT_SQUEEZE)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gripper::{inner_face_y, pad_box};
    use nalgebra::{Rotation3, Vector3};

    fn slab_vertices() -> Vec<Point3<f64>> {
        // two parallel 3 × 3 vertex grids at y = ±0.015 (hand frame), one shifted point on each
        let mut v = Vec::new();
        for i in -1..=1 {
            for k in -1..=1 {
                let (x, z) = (0.004 * i as f64, FACE_CENTER_Z + 0.01 * k as f64);
                v.push(Point3::new(x, 0.015, z));
                v.push(Point3::new(x, -0.015, z));
            }
        }
        v.push(Point3::new(0.002, 0.018, FACE_CENTER_Z + 0.003)); // nearest to finger 0
        v.push(Point3::new(0.0, -0.021, FACE_CENTER_Z)); // nearer to finger 1
        v.push(Point3::new(0.0, 0.03, FACE_CENTER_Z + 0.04)); // beyond the face's z range
        v
    }

    #[test]
    fn first_contact_leaves_exactly_the_squeeze_of_overlap() {
        let pose = Pose {
            rotation: Rotation3::from_euler_angles(0.4, 1.1, -0.3).into_inner(),
            translation: Vector3::new(0.1, 0.02, -0.05),
        };
        let verts: Vec<_> = slab_vertices().iter().map(|p| pose.apply(p)).collect();
        let q = first_contact(&verts, &pose).unwrap();
        assert!((q[0] - (PAD_INNER_OPEN - 0.018 + FIRST_CONTACT_SQUEEZE)).abs() < 1e-12);
        assert!((q[1] - (PAD_INNER_OPEN - 0.021 + FIRST_CONTACT_SQUEEZE)).abs() < 1e-12);
        for (f, &qf) in q.iter().enumerate() {
            // overlap along the closing axis of the nearest vertex under the face, in the hand frame
            let overlap = verts
                .iter()
                .map(|v| pose.inverse_apply(v))
                .filter(under_contact_face)
                .map(|p| finger_sign(f) * p.y - inner_face_y(qf))
                .fold(f64::NEG_INFINITY, f64::max);
            assert!(
                (overlap - FIRST_CONTACT_SQUEEZE).abs() < 1e-12,
                "finger {f}: overlap {overlap}"
            );
            // and the pad's exact shape agrees: that vertex is 0.5 mm inside the closed pad
            let pad = pad_box(&pose, f, qf);
            let depth = verts
                .iter()
                .map(|v| pad.sdf(v).0)
                .fold(f64::INFINITY, f64::min);
            assert!(
                (depth + FIRST_CONTACT_SQUEEZE).abs() < 1e-12,
                "finger {f}: depth {depth}"
            );
        }
        assert!((contact_width(&q) - 0.039).abs() < 1e-12);
    }

    #[test]
    fn first_contact_fails_clearly() {
        let pose = Pose::identity();
        // nothing under the faces
        let off = [Point3::new(0.02, 0.0, FACE_CENTER_Z)];
        assert_eq!(
            first_contact(&off, &pose),
            Err(ContactError::NothingUnderPad { finger: 0 })
        );
        // a thin object: both fingers travel more than 40 mm
        let thin = [
            Point3::new(0.0, 0.001, FACE_CENTER_Z),
            Point3::new(0.0, -0.001, FACE_CENTER_Z),
        ];
        assert!(matches!(
            first_contact(&thin, &pose),
            Err(ContactError::TravelExceeded { finger: 0, .. })
        ));
        // an object reaching into the open pad of finger 1
        let into = [
            Point3::new(0.0, 0.02, FACE_CENTER_Z),
            Point3::new(0.0, -0.046, FACE_CENTER_Z),
        ];
        match first_contact(&into, &pose) {
            Err(ContactError::OpenPadPenetrates { finger: 1, depth }) => {
                assert!((depth - (0.046 - PAD_INNER_OPEN)).abs() < 1e-12)
            }
            other => panic!("{other:?}"),
        }
        // a vertex behind the pad's back face is ignored
        let behind = [
            Point3::new(0.0, 0.02, FACE_CENTER_Z),
            Point3::new(0.0, -0.02, FACE_CENTER_Z),
            Point3::new(0.0, 0.06, FACE_CENTER_Z),
        ];
        assert!(first_contact(&behind, &pose).is_ok());
    }
}
