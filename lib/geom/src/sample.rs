//! Area-uniform random points on an object's boundary triangles (for Chamfer distances).

use defgrasp_core::rng::{Rng, RngExt};
use defgrasp_core::schema::objects::ObjectRow;

use crate::quality::{cross, norm, sub};

/// `n` points drawn uniformly by area from the boundary triangles of `row` (m, object frame).
/// Empty when the object has no boundary faces.
pub fn sample_surface<R: Rng + ?Sized>(row: &ObjectRow, n: usize, rng: &mut R) -> Vec<[f64; 3]> {
    let tri = |f: &[u32; 3]| f.map(|v| row.vertices[v as usize]);
    let mut cdf = Vec::with_capacity(row.surface_faces.len());
    let mut total = 0.0;
    for f in &row.surface_faces {
        let p = tri(f);
        total += 0.5 * norm(cross(sub(p[1], p[0]), sub(p[2], p[0])));
        cdf.push(total);
    }
    if row.surface_faces.is_empty() || total <= 0.0 {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let u: f64 = rng.random::<f64>() * total;
            let k = cdf.partition_point(|&c| c < u).min(cdf.len() - 1);
            let p = tri(&row.surface_faces[k]);
            let (mut a, mut b): (f64, f64) = (rng.random(), rng.random());
            if a + b > 1.0 {
                a = 1.0 - a;
                b = 1.0 - b;
            }
            [0, 1, 2].map(|d| p[0][d] + a * (p[1][d] - p[0][d]) + b * (p[2][d] - p[0][d]))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{MeshOptions, Shape, mesh_shape};
    use defgrasp_core::rng::stream;

    #[test]
    fn samples_lie_on_the_boundary_uniformly_and_reproducibly() {
        let row = mesh_shape(
            &Shape::Cuboid {
                size: [0.04, 0.02, 0.01],
            },
            &MeshOptions {
                target_vertices: 300,
                edge_length: None,
                ..Default::default()
            },
        )
        .unwrap();
        let pts = sample_surface(&row, 20_000, &mut stream(1, "s"));
        assert_eq!(pts, sample_surface(&row, 20_000, &mut stream(1, "s")));
        let b = [0.02, 0.01, 0.005];
        // On the box surface, and the share on the two 4×2 cm faces is their area share (8/14).
        let on = |p: &[f64; 3]| {
            (0..3).any(|d| (p[d].abs() - b[d]).abs() < 1e-12)
                && (0..3).all(|d| p[d].abs() <= b[d] + 1e-12)
        };
        assert!(pts.iter().all(on));
        let z = pts
            .iter()
            .filter(|p| (p[2].abs() - b[2]).abs() < 1e-12)
            .count() as f64
            / pts.len() as f64;
        assert!((z - 8.0 / 14.0).abs() < 0.02, "{z}");
    }
}
