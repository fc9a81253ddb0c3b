//! The Franka Emika hand: every dimension in one place, named, in the hand frame.
//!
//! Hand frame (DESIGN.md §1): closing axis +y (fingers close towards the y = 0 plane), approach
//! axis +z, origin at the hand flange. Finger 0 sits on the +y side and closes along −y; finger 1
//! sits on the −y side and closes along +y.
//!
//! Finger pads follow the DefGraspNets finger files (`finger1_face_uniform.stl`): a filleted box
//! 10.2 mm thick (along y) × 21 mm wide (along x) × 54 mm long (along z), starting 58.4 mm from
//! the flange; inner faces at |y| = 44.442 mm when open (88.9 mm gap); each finger travels
//! 0–40 mm. Modelled as a rounded box (core box ⊕ ball of radius [`PAD_FILLET`]), whose flat inner
//! face is 13 mm × 46 mm (the STL's flat face: 12.6 mm × 46.3 mm).
//!
//! Hand body: the Franka Hand's published outer envelope, about 204 mm wide (along the closing
//! axis) × 63 mm deep (along x) × 58.4 mm tall from flange to finger base, as one box.

use nalgebra::{Matrix3, Matrix4, Point3, Vector3};

/// |y| of each pad's inner face when fully open (m).
pub const PAD_INNER_OPEN: f64 = 0.044442;
/// Pad thickness along the closing axis (m).
pub const PAD_THICKNESS: f64 = 0.010169;
/// Pad width along the hand's x axis (m).
pub const PAD_WIDTH: f64 = 0.021;
/// Pad length along the approach axis (m).
pub const PAD_LENGTH: f64 = 0.054;
/// Distance from the flange to the pad's base along the approach axis (m).
pub const PAD_BASE_Z: f64 = 0.0584;
/// Fillet radius of the pad's edges (m).
pub const PAD_FILLET: f64 = 0.004;
/// Travel of each finger from fully open (m).
pub const FINGER_TRAVEL: f64 = 0.04;
/// Extra squeeze added to the first-contact finger positions (the paper's p_g offset, m).
pub const FIRST_CONTACT_SQUEEZE: f64 = 0.0005;
/// Hand height (m, along the approach axis) at which the sampler puts the grasp axis: the
/// original sampler's fingertip standoff (0.1 m), 14.6 mm nearer the fingertips than the flat
/// faces' centre, which leaves room between the object and the palm.
pub const DEFAULT_GRASP_DEPTH: f64 = 0.1;
/// Largest antipodal width the sampler keeps (m).
pub const MAX_GRASP_WIDTH: f64 = 0.08;
/// Hand body (palm) half extents (m) and centre in the hand frame.
pub const PALM_HALF: [f64; 3] = [0.0315, 0.102, 0.0292];
pub const PALM_CENTER: [f64; 3] = [0.0, 0.0, 0.0292];
/// The closing region that must touch the object: 0.01 (x) × 0.08 (y) × 0.04 (z) m box at z = 0.09 m.
pub const CLOSING_REGION_HALF: [f64; 3] = [0.005, 0.04, 0.02];
pub const CLOSING_REGION_CENTER: [f64; 3] = [0.0, 0.0, 0.09];

/// A rigid grasp pose: the hand frame in the object frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Pose {
    pub fn identity() -> Self {
        Pose {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// From the `grasps.pose` column (row-major 4×4).
    pub fn from_row_major(m: &[f64; 16]) -> Self {
        Pose {
            rotation: Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]),
            translation: Vector3::new(m[3], m[7], m[11]),
        }
    }

    /// To the `grasps.pose` column (row-major 4×4).
    pub fn to_row_major(&self) -> [f64; 16] {
        let r = &self.rotation;
        let t = &self.translation;
        [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t.x,
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t.y,
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t.z,
            0.0,
            0.0,
            0.0,
            1.0,
        ]
    }

    pub fn to_matrix(&self) -> Matrix4<f64> {
        Matrix4::from_row_slice(&self.to_row_major())
    }

    /// A hand-frame point in the object frame.
    pub fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation * p.coords + self.translation)
    }

    /// An object-frame point in the hand frame.
    pub fn inverse_apply(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation.transpose() * (p.coords - self.translation))
    }

    /// The closing axis (hand +y) in the object frame.
    pub fn closing_axis(&self) -> Vector3<f64> {
        self.rotation.column(1).into_owned()
    }

    /// The approach axis (hand +z) in the object frame.
    pub fn approach_axis(&self) -> Vector3<f64> {
        self.rotation.column(2).into_owned()
    }
}

/// A box with rounded edges: the points within `radius` of the core box `|q_k| ≤ half_k` (in its
/// own frame). Its signed distance is exact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoundedBox {
    /// Centre in the object frame.
    pub center: Point3<f64>,
    /// Columns: the box axes in the object frame.
    pub axes: Matrix3<f64>,
    /// Core half extents (outer half extents minus the radius), m.
    pub half: Vector3<f64>,
    pub radius: f64,
}

impl RoundedBox {
    /// Signed distance (m, positive outside) and its gradient (unit outward normal).
    pub fn sdf(&self, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        let q = self.axes.transpose() * (p - self.center);
        let d = q.abs() - self.half;
        let outside = d.map(|x| x.max(0.0));
        let out_len = outside.norm();
        if out_len > 0.0 {
            let local = Vector3::new(
                outside.x * q.x.signum(),
                outside.y * q.y.signum(),
                outside.z * q.z.signum(),
            ) / out_len;
            (out_len - self.radius, self.axes * local)
        } else {
            // inside the core box: nearest face
            let k = if d.x >= d.y && d.x >= d.z {
                0
            } else if d.y >= d.z {
                1
            } else {
                2
            };
            let mut local = Vector3::zeros();
            local[k] = q[k].signum();
            (d[k] - self.radius, self.axes * local)
        }
    }
}

/// Finger index: 0 on the hand's +y side, 1 on the −y side.
pub fn finger_sign(finger: usize) -> f64 {
    if finger == 0 { 1.0 } else { -1.0 }
}

/// The hand-frame inner-face |y| of a finger closed by `q` from fully open.
pub fn inner_face_y(q: f64) -> f64 {
    PAD_INNER_OPEN - q
}

/// The pad of `finger` closed by `q` (m from fully open), in the object frame.
pub fn pad_box(pose: &Pose, finger: usize, q: f64) -> RoundedBox {
    let s = finger_sign(finger);
    let center_hand = Point3::new(
        0.0,
        s * (inner_face_y(q) + PAD_THICKNESS / 2.0),
        PAD_BASE_Z + PAD_LENGTH / 2.0,
    );
    let outer_half = Vector3::new(PAD_WIDTH / 2.0, PAD_THICKNESS / 2.0, PAD_LENGTH / 2.0);
    RoundedBox {
        center: pose.apply(&center_hand),
        axes: pose.rotation,
        half: outer_half.map(|h| h - PAD_FILLET),
        radius: PAD_FILLET,
    }
}

/// The unit closing direction of `finger` in the object frame (towards the other finger).
pub fn closing_direction(pose: &Pose, finger: usize) -> Vector3<f64> {
    -finger_sign(finger) * pose.closing_axis()
}

/// The palm (hand body) box in the object frame (radius 0).
pub fn palm_box(pose: &Pose) -> RoundedBox {
    RoundedBox {
        center: pose.apply(&Point3::from(Vector3::from(PALM_CENTER))),
        axes: pose.rotation,
        half: Vector3::from(PALM_HALF),
        radius: 0.0,
    }
}

/// Default vertex spacing of the pad surface mesh (m).
pub const PAD_MESH_SPACING: f64 = 0.0025;

/// A triangulated closed surface of one finger pad: finger 0, fully open (q = 0), in the hand
/// frame. Triangles are counter-clockwise seen from outside (outward normals).
#[derive(Debug, Clone, PartialEq)]
pub struct PadMesh {
    /// (n_vertices, 3), m, hand frame.
    pub vertices: Vec<Point3<f64>>,
    /// (n_triangles, 3) vertex indices, outward.
    pub triangles: Vec<[u32; 3]>,
}

/// Grid coordinates along one pad axis, from −outer to +outer half extent: `n_flat` even
/// segments over the flat part |u| ≤ core, and on each side the fillet split into segments of
/// equal angle (the gnomonic positions core + r·tan θ, θ = 0 … π/4 in `n_fillet` steps). Mapped
/// onto the rounded box, each half of a 90° fillet arc is then split into equal-angle pieces.
fn axis_grid(core: f64, radius: f64, spacing: f64) -> Vec<f64> {
    let n_flat = ((2.0 * core / spacing).ceil() as usize).max(1);
    let n_fillet = ((radius * std::f64::consts::FRAC_PI_4 / spacing).ceil() as usize).max(1);
    let fillet: Vec<f64> = (1..=n_fillet)
        .map(|j| radius * (std::f64::consts::FRAC_PI_4 * j as f64 / n_fillet as f64).tan())
        .collect();
    let mut u: Vec<f64> = fillet.iter().rev().map(|s| -core - s).collect();
    u.extend((0..=n_flat).map(|i| -core + 2.0 * core * i as f64 / n_flat as f64));
    u.extend(fillet.iter().map(|s| core + s));
    u
}

/// The pad surface as a triangle mesh with about `spacing` (m) between neighbouring vertices
/// (finer on the fillets, which are split into at least two segments per 45°). At the default
/// 2.5 mm it has 792 vertices and 1580 triangles (the authors' pad mesh: 590 vertices, 1176
/// triangles); its flat inner face is a 7 × 20 vertex grid.
///
/// Built as a lattice on the surface of the outer box, each lattice point mapped onto the
/// rounded box (nearest core-box point + radius × unit offset): lattice points shared by two
/// faces are one vertex, so the surface is closed by construction.
pub fn pad_surface_mesh(spacing: f64) -> PadMesh {
    assert!(
        spacing > 0.0 && spacing.is_finite(),
        "pad mesh spacing must be positive, got {spacing}"
    );
    let pad = pad_box(&Pose::identity(), 0, 0.0);
    let (h, r) = (pad.half, pad.radius);
    let grids = [
        axis_grid(h.x, r, spacing),
        axis_grid(h.y, r, spacing),
        axis_grid(h.z, r, spacing),
    ];
    let (vertices, triangles) = lattice_surface(&grids, |q| {
        let core = Vector3::new(
            q.x.clamp(-h.x, h.x),
            q.y.clamp(-h.y, h.y),
            q.z.clamp(-h.z, h.z),
        );
        let off = q - core;
        pad.center + core + off * (r / off.norm())
    });
    PadMesh {
        vertices,
        triangles,
    }
}

/// The closed surface of the box lattice `grids[0] × grids[1] × grids[2]` (each axis's sorted
/// coordinates), its points moved by `map`, with outward triangles (for a `map` that keeps the
/// box's orientation). Lattice points shared by faces are one vertex, so the surface is closed.
pub fn lattice_surface(
    grids: &[Vec<f64>; 3],
    map: impl Fn(&Vector3<f64>) -> Point3<f64>,
) -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
    let n = [grids[0].len(), grids[1].len(), grids[2].len()];
    assert!(
        n.iter().all(|&k| k >= 2),
        "a box lattice needs at least two coordinates per axis"
    );
    let on_boundary = |i: [usize; 3]| (0..3).any(|k| i[k] == 0 || i[k] == n[k] - 1);
    // lattice index -> vertex index, for boundary lattice points only
    let mut index = vec![u32::MAX; n[0] * n[1] * n[2]];
    let lin = |i: [usize; 3]| (i[0] * n[1] + i[1]) * n[2] + i[2];
    let mut vertices = Vec::new();
    for a in 0..n[0] {
        for b in 0..n[1] {
            for c in 0..n[2] {
                let i = [a, b, c];
                if !on_boundary(i) {
                    continue;
                }
                index[lin(i)] = vertices.len() as u32;
                vertices.push(map(&Vector3::new(grids[0][a], grids[1][b], grids[2][c])));
            }
        }
    }
    let mut triangles = Vec::new();
    // each face: normal axis k at side 0 (−) or 1 (+); (u, v) = the other two axes in the
    // right-handed order (k+1, k+2), so e_u × e_v = e_k
    for k in 0..3 {
        let (ua, va) = ((k + 1) % 3, (k + 2) % 3);
        for side in 0..2 {
            let fixed = if side == 0 { 0 } else { n[k] - 1 };
            let at = |u: usize, v: usize| {
                let mut i = [0usize; 3];
                i[k] = fixed;
                i[ua] = u;
                i[va] = v;
                index[lin(i)]
            };
            for u in 0..n[ua] - 1 {
                for v in 0..n[va] - 1 {
                    let (p00, p10, p11, p01) =
                        (at(u, v), at(u + 1, v), at(u + 1, v + 1), at(u, v + 1));
                    if side == 1 {
                        triangles.push([p00, p10, p11]);
                        triangles.push([p00, p11, p01]);
                    } else {
                        triangles.push([p00, p11, p10]);
                        triangles.push([p00, p01, p11]);
                    }
                }
            }
        }
    }
    (vertices, triangles)
}

/// A hand-frame pad vertex of finger 0 at q = 0 moved to `finger` closed by `q`, in the hand
/// frame. Finger 1 is the mirror image through the hand's y = 0 plane.
pub fn pad_vertex_in_hand(v: &Point3<f64>, finger: usize, q: f64) -> Point3<f64> {
    let s = finger_sign(finger);
    Point3::new(v.x, s * (v.y - q), v.z)
}

/// Object-frame vertex positions of `finger`'s pad closed by `q` (m from fully open) at `pose`.
/// Vertex order is the mesh's; use [`pad_triangles`] for the matching outward triangles.
pub fn place_pad(mesh: &PadMesh, pose: &Pose, finger: usize, q: f64) -> Vec<Point3<f64>> {
    mesh.vertices
        .iter()
        .map(|v| pose.apply(&pad_vertex_in_hand(v, finger, q)))
        .collect()
}

/// The outward triangles of `finger`'s pad: the mesh's for finger 0; reversed for finger 1, whose
/// vertices are mirrored.
pub fn pad_triangles(mesh: &PadMesh, finger: usize) -> Vec<[u32; 3]> {
    if finger == 0 {
        mesh.triangles.clone()
    } else {
        mesh.triangles.iter().map(|t| [t[0], t[2], t[1]]).collect()
    }
}

/// Enclosed volume of a closed triangle surface (m³; positive when the triangles face outward).
pub fn signed_volume(vertices: &[Point3<f64>], triangles: &[[u32; 3]]) -> f64 {
    triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| vertices[i as usize].coords);
            a.dot(&b.cross(&c)) / 6.0
        })
        .sum()
}

impl RoundedBox {
    /// Exact volume (m³): core box ⊕ ball.
    pub fn volume(&self) -> f64 {
        let [a, b, c] = [2.0 * self.half.x, 2.0 * self.half.y, 2.0 * self.half.z];
        let r = self.radius;
        let pi = std::f64::consts::PI;
        a * b * c
            + 2.0 * r * (a * b + b * c + c * a)
            + pi * r * r * (a + b + c)
            + 4.0 / 3.0 * pi * r.powi(3)
    }
}

#[cfg(test)]
mod tests {
    fn assert_closed_outward(verts: &[Point3<f64>], tris: &[[u32; 3]]) {
        use std::collections::HashMap;
        let mut edges: HashMap<(u32, u32), i32> = HashMap::new();
        for t in tris {
            for e in 0..3 {
                let (a, b) = (t[e], t[(e + 1) % 3]);
                assert_ne!(a, b, "degenerate triangle {t:?}");
                *edges.entry((a, b)).or_default() += 1;
            }
        }
        for (&(a, b), &k) in &edges {
            assert_eq!(k, 1, "directed edge ({a}, {b}) used {k} times");
            assert_eq!(
                edges.get(&(b, a)),
                Some(&1),
                "edge ({a}, {b}) has no opposite half-edge"
            );
        }
        // Euler characteristic of a sphere
        let v = verts.len() as i64;
        assert_eq!(v - (edges.len() / 2) as i64 + tris.len() as i64, 2);
        for t in tris {
            let [a, b, c] = t.map(|i| verts[i as usize]);
            assert!((b - a).cross(&(c - a)).norm() > 1e-12, "zero-area triangle");
        }
    }

    #[test]
    fn pad_mesh_is_a_closed_outward_surface_of_the_rounded_box() {
        let mut last_error = f64::INFINITY;
        for spacing in [0.005, PAD_MESH_SPACING, 0.001] {
            let mesh = pad_surface_mesh(spacing);
            let pad = pad_box(&Pose::identity(), 0, 0.0);
            for v in &mesh.vertices {
                assert!(
                    pad.sdf(v).0.abs() < 1e-12,
                    "vertex {v:?} off the pad surface by {}",
                    pad.sdf(v).0
                );
            }
            assert_closed_outward(&mesh.vertices, &mesh.triangles);
            let vol = signed_volume(&mesh.vertices, &mesh.triangles);
            // inscribed polygonal fillets lose a little volume, less at finer spacing
            assert!(vol > 0.0 && vol < pad.volume());
            let error = (pad.volume() - vol) / pad.volume();
            assert!(
                error < last_error && error < 0.05,
                "spacing {spacing}: {vol} vs {}",
                pad.volume()
            );
            if spacing == PAD_MESH_SPACING {
                assert!(error < 0.01, "volume error {error} at the default spacing");
            }
            last_error = error;
            // every edge is at most about the spacing
            for t in &mesh.triangles {
                for e in 0..3 {
                    let d = (mesh.vertices[t[e] as usize] - mesh.vertices[t[(e + 1) % 3] as usize])
                        .norm();
                    assert!(d <= 1.5 * spacing, "edge {d} at spacing {spacing}");
                }
            }
        }
        let mesh = pad_surface_mesh(PAD_MESH_SPACING);
        assert_eq!((mesh.vertices.len(), mesh.triangles.len()), (792, 1580));
        // the inner contact face is a flat grid at y = PAD_INNER_OPEN
        let flat = mesh
            .vertices
            .iter()
            .filter(|v| (v.y - PAD_INNER_OPEN).abs() < 1e-12)
            .count();
        assert_eq!(flat, 7 * 20);
    }

    #[test]
    fn placed_pads_follow_pad_box_and_stay_outward() {
        let mesh = pad_surface_mesh(PAD_MESH_SPACING);
        let r = nalgebra::Rotation3::from_euler_angles(0.7, -0.4, 2.0).into_inner();
        let pose = Pose {
            rotation: r,
            translation: Vector3::new(0.02, -0.01, 0.05),
        };
        for finger in 0..2 {
            for q in [0.0, 0.013, FINGER_TRAVEL] {
                let placed = place_pad(&mesh, &pose, finger, q);
                let pad = pad_box(&pose, finger, q);
                for v in &placed {
                    assert!(pad.sdf(v).0.abs() < 1e-12);
                }
                let tris = pad_triangles(&mesh, finger);
                assert_closed_outward(&placed, &tris);
                let vol = signed_volume(&placed, &tris);
                assert!((vol - signed_volume(&mesh.vertices, &mesh.triangles)).abs() < 1e-15);
                assert!(vol > 0.0);
            }
        }
    }

    use super::*;

    #[test]
    fn pads_have_the_franka_dimensions() {
        let pose = Pose::identity();
        for f in 0..2 {
            let pad = pad_box(&pose, f, 0.0);
            let s = finger_sign(f);
            // inner face centre is on the surface, open gap 88.9 mm
            let inner = Point3::new(0.0, s * PAD_INNER_OPEN, PAD_BASE_Z + PAD_LENGTH / 2.0);
            assert!(pad.sdf(&inner).0.abs() < 1e-12);
            assert!((pad.sdf(&inner).1 - Vector3::new(0.0, -s, 0.0)).norm() < 1e-12);
            assert!(pad.sdf(&Point3::new(0.0, 0.0, 0.08)).0 > 0.044);
        }
        assert!((2.0 * PAD_INNER_OPEN - 0.0889).abs() < 1e-4);
        // closing by the full travel brings the inner faces to |y| = 4.4 mm
        let closed = pad_box(&pose, 0, FINGER_TRAVEL);
        assert!(closed.sdf(&Point3::new(0.0, 0.004442, 0.08)).0.abs() < 1e-12);
    }

    #[test]
    fn pose_round_trips_row_major() {
        let r = nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 1.1).into_inner();
        let p = Pose {
            rotation: r,
            translation: Vector3::new(0.01, -0.02, 0.1),
        };
        assert_eq!(Pose::from_row_major(&p.to_row_major()), p);
        let x = Point3::new(0.1, 0.2, 0.3);
        assert!((p.inverse_apply(&p.apply(&x)) - x).norm() < 1e-15);
    }

    #[test]
    fn rounded_box_distance_is_exact_at_corners() {
        let b = RoundedBox {
            center: Point3::origin(),
            axes: Matrix3::identity(),
            half: Vector3::new(1.0, 1.0, 1.0),
            radius: 0.5,
        };
        let (d, n) = b.sdf(&Point3::new(2.0, 2.0, 1.0));
        assert!((d - (2f64.sqrt() - 0.5)).abs() < 1e-12);
        assert!((n - Vector3::new(1.0, 1.0, 0.0).normalize()).norm() < 1e-12);
        assert!((b.sdf(&Point3::origin()).0 + 1.5).abs() < 1e-12);
    }
}
