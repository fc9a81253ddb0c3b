//! Small analytic surface meshes as `objects` rows, for the sampler's tests and benchmarks.
//!
//! Surface only: `tets` is empty, every vertex is a surface vertex, `volume` is the enclosed
//! volume. Objects from `meshgen` carry real tetrahedral meshes; these exist so the sampler can be
//! checked against shapes whose answers are known.

use defgrasp_core::schema::objects::ObjectRow;
use nalgebra::{Point3, Vector3};

use defgrasp_grasp::gripper::{lattice_surface, signed_volume};

fn even(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    (0..=n)
        .map(|i| lo + (hi - lo) * i as f64 / n as f64)
        .collect()
}

fn row(
    object_id: &str,
    category: &str,
    params: String,
    vertices: Vec<Point3<f64>>,
    faces: Vec<[u32; 3]>,
) -> ObjectRow {
    let volume = signed_volume(&vertices, &faces);
    ObjectRow {
        object_id: object_id.to_string(),
        category: category.to_string(),
        params,
        is_surface: vec![true; vertices.len()],
        vertices: vertices.iter().map(|p| [p.x, p.y, p.z]).collect(),
        tets: Vec::new(),
        surface_faces: faces,
        volume,
        min_dihedral_deg: f64::NAN,
        max_dihedral_deg: f64::NAN,
        volume_error: 0.0,
        hausdorff: 0.0,
        edge_length: f64::NAN,
    }
}

/// A box of half extents `half` (m) centred at the origin, its faces gridded at about `spacing`
/// (m): 2(n_x n_y + n_y n_z + n_z n_x) + 2 vertices for n_k = ⌈2·half_k / spacing⌉ segments.
pub fn box_object(object_id: &str, half: [f64; 3], spacing: f64) -> ObjectRow {
    let grids = half.map(|h| even(-h, h, ((2.0 * h / spacing).ceil() as usize).max(1)));
    let (v, f) = lattice_surface(&grids, |q| Point3::from(*q));
    row(
        object_id,
        "cuboid",
        format!("{{\"half\":[{},{},{}]}}", half[0], half[1], half[2]),
        v,
        f,
    )
}

/// An ellipsoid of semi-axes `radii` (m) centred at the origin: a cube lattice of `n` segments
/// per edge projected onto the unit sphere and scaled (6n² + 2 vertices).
pub fn ellipsoid_object(object_id: &str, radii: [f64; 3], n: usize) -> ObjectRow {
    let g = even(-1.0, 1.0, n.max(1));
    let (v, f) = lattice_surface(&[g.clone(), g.clone(), g], |q| {
        let u = q.normalize();
        Point3::from(Vector3::new(u.x * radii[0], u.y * radii[1], u.z * radii[2]))
    });
    row(
        object_id,
        "ellipsoid",
        format!("{{\"radii\":[{},{},{}]}}", radii[0], radii[1], radii[2]),
        v,
        f,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixtures_are_closed_with_the_right_volume() {
        let b = box_object("b", [0.02, 0.015, 0.01], 0.004);
        assert!((b.volume - 0.04 * 0.03 * 0.02).abs() < 1e-15);
        assert_eq!(b.vertices.len(), 2 * (10 * 8 + 8 * 5 + 5 * 10) + 2);
        let e = ellipsoid_object("e", [0.03, 0.02, 0.01], 24);
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 0.03 * 0.02 * 0.01;
        assert!(e.volume > 0.98 * exact && e.volume < exact);
        assert_eq!(e.vertices.len(), 6 * 24 * 24 + 2);
    }
}
