//! An object's boundary as the sampler queries it: area-uniform points, ray casts and collision
//! tests against the gripper's boxes, on a parry3d triangle mesh.

use defgrasp_core::rng::{RngExt, StreamRng};
use defgrasp_core::schema::objects::ObjectRow;
use nalgebra::{Point3, Vector3};
use parry3d_f64::math::{Pose as PPose, Vector as PVec};
use parry3d_f64::query::{self, PointQuery, Ray, RayCast};
use parry3d_f64::shape::{Cuboid, RoundShape, Shape, TriMesh, TriMeshFlags, Triangle};

use crate::gripper::RoundedBox;

/// Why an object's boundary cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SurfaceError {
    #[error("no surface faces")]
    NoFaces,
    #[error("surface face {face} refers to vertex {vertex}, but there are {n_vertices} vertices")]
    BadIndex {
        face: usize,
        vertex: u32,
        n_vertices: usize,
    },
    #[error("vertex {vertex} is not finite")]
    NotFinite { vertex: usize },
    #[error("the surface has zero area")]
    ZeroArea,
    #[error("the surface is not a usable triangle mesh: {0}")]
    Mesh(String),
}

fn pv(p: &Point3<f64>) -> PVec {
    PVec::new(p.x, p.y, p.z)
}

fn vv(v: &Vector3<f64>) -> PVec {
    PVec::new(v.x, v.y, v.z)
}

/// An object's closed boundary surface.
pub struct ObjectSurface {
    /// The vertices the surface faces use, (n, 3), m, object frame.
    pub vertices: Vec<Point3<f64>>,
    /// Outward triangles into `vertices`.
    pub faces: Vec<[u32; 3]>,
    /// Unit outward normal of each face.
    pub normals: Vec<Vector3<f64>>,
    /// Total area (m²).
    pub area: f64,
    /// Length of the bounding-box diagonal (m).
    pub diameter: f64,
    cumulative_area: Vec<f64>,
    mesh: TriMesh,
}

impl ObjectSurface {
    /// The boundary of an `objects` row (its `surface_faces`).
    pub fn from_object(object: &ObjectRow) -> Result<Self, SurfaceError> {
        Self::new(&object.vertices, &object.surface_faces)
    }

    /// A surface from vertex positions (m) and outward triangles; vertices no face uses are dropped.
    pub fn new(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<Self, SurfaceError> {
        if faces.is_empty() {
            return Err(SurfaceError::NoFaces);
        }
        let mut remap = vec![u32::MAX; vertices.len()];
        let mut verts = Vec::new();
        let mut tris = Vec::with_capacity(faces.len());
        for (fi, f) in faces.iter().enumerate() {
            let mut t = [0u32; 3];
            for (k, &v) in f.iter().enumerate() {
                let Some(p) = vertices.get(v as usize) else {
                    return Err(SurfaceError::BadIndex {
                        face: fi,
                        vertex: v,
                        n_vertices: vertices.len(),
                    });
                };
                if !p.iter().all(|x| x.is_finite()) {
                    return Err(SurfaceError::NotFinite { vertex: v as usize });
                }
                if remap[v as usize] == u32::MAX {
                    remap[v as usize] = verts.len() as u32;
                    verts.push(Point3::from(*p));
                }
                t[k] = remap[v as usize];
            }
            tris.push(t);
        }
        let mut cumulative_area = Vec::with_capacity(tris.len());
        let mut normals = Vec::with_capacity(tris.len());
        let mut area = 0.0;
        for t in &tris {
            let [a, b, c] = t.map(|i| verts[i as usize]);
            let n = (b - a).cross(&(c - a));
            let twice = n.norm();
            area += twice / 2.0;
            cumulative_area.push(area);
            normals.push(if twice > 0.0 {
                n / twice
            } else {
                Vector3::zeros()
            });
        }
        if area.is_nan() || area <= 0.0 {
            return Err(SurfaceError::ZeroArea);
        }
        let (lo, hi) = verts
            .iter()
            .fold((verts[0].coords, verts[0].coords), |(lo, hi), p| {
                (lo.inf(&p.coords), hi.sup(&p.coords))
            });
        let mesh = TriMesh::with_flags(
            verts.iter().map(pv).collect(),
            tris.clone(),
            TriMeshFlags::ORIENTED | TriMeshFlags::MERGE_DUPLICATE_VERTICES,
        )
        .map_err(|e| SurfaceError::Mesh(e.to_string()))?;
        Ok(ObjectSurface {
            vertices: verts,
            faces: tris,
            normals,
            area,
            diameter: (hi - lo).norm(),
            cumulative_area,
            mesh,
        })
    }

    /// An area-uniform random point on the surface and its face's outward normal.
    pub fn sample_point(&self, rng: &mut StreamRng) -> (Point3<f64>, Vector3<f64>) {
        let u: f64 = rng.random::<f64>() * self.area;
        let f = self
            .cumulative_area
            .partition_point(|&c| c < u)
            .min(self.faces.len() - 1);
        let (r1, r2): (f64, f64) = (rng.random(), rng.random());
        let s = r1.sqrt();
        let [a, b, c] = self.faces[f].map(|i| self.vertices[i as usize].coords);
        let p = a * (1.0 - s) + b * (s * (1.0 - r2)) + c * (s * r2);
        (Point3::from(p), self.normals[f])
    }

    /// The last point where the ray from `origin` along unit `dir` leaves the surface, found as
    /// the first hit of the reversed ray started beyond the object.
    pub fn last_hit(&self, origin: &Point3<f64>, dir: &Vector3<f64>) -> Option<Point3<f64>> {
        let reach = 2.0 * self.diameter + 1.0;
        let start = origin + dir * reach;
        let ray = Ray::new(pv(&start), vv(&-dir));
        let toi = self.mesh.cast_local_ray(&ray, reach, false)?;
        Some(start - dir * toi)
    }

    /// Whether a point is inside the solid the surface encloses.
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        self.mesh.contains_local_point(pv(p))
    }

    /// Whether the solid object and the solid (rounded) box overlap: the surfaces cross, the
    /// box lies inside the object, or the object lies inside the box.
    ///
    /// The surface test runs in the box's frame: triangles whose box-frame bounds miss the box
    /// are culled (the gripper's boxes are large next to an object, so a world-frame bounding
    /// box of the rotated box would keep most triangles), and the rest go to parry's exact
    /// triangle–box test.
    pub fn intersects(&self, b: &RoundedBox) -> bool {
        let rt = b.axes.transpose();
        let local: Vec<Vector3<f64>> = self.vertices.iter().map(|v| rt * (v - b.center)).collect();
        let reach = b.half.add_scalar(b.radius);
        let cuboid = Cuboid::new(vv(&b.half));
        let round = RoundShape {
            inner_shape: cuboid,
            border_radius: b.radius,
        };
        let shape: &dyn Shape = if b.radius > 0.0 { &round } else { &cuboid };
        let identity = PPose::identity();
        for t in &self.faces {
            let [p, q, r] = t.map(|i| &local[i as usize]);
            let separated = (0..3).any(|k| {
                p[k].min(q[k]).min(r[k]) > reach[k] || p[k].max(q[k]).max(r[k]) < -reach[k]
            });
            if separated {
                continue;
            }
            let tri = Triangle::new(vv(p), vv(q), vv(r));
            // an unsupported pair cannot happen for these shapes; count it as a collision
            if query::intersection_test(&identity, &tri, &identity, shape)
                .map(|i| i.intersecting)
                .unwrap_or(true)
            {
                return true;
            }
        }
        self.contains(&b.center)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    /// A cube of side `2a` centred at the origin, 12 outward triangles.
    pub(crate) fn cube(a: f64) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let v: Vec<[f64; 3]> = (0..8)
            .map(|i| {
                [
                    if i & 1 == 0 { -a } else { a },
                    if i & 2 == 0 { -a } else { a },
                    if i & 4 == 0 { -a } else { a },
                ]
            })
            .collect();
        let f = vec![
            [0, 2, 1],
            [1, 2, 3],
            [4, 5, 6],
            [5, 7, 6],
            [0, 1, 4],
            [1, 5, 4],
            [2, 6, 3],
            [3, 6, 7],
            [0, 4, 2],
            [2, 4, 6],
            [1, 3, 5],
            [3, 7, 5],
        ];
        (v, f)
    }

    #[test]
    fn cube_queries() {
        let (v, f) = cube(0.02);
        let s = ObjectSurface::new(&v, &f).unwrap();
        assert!((s.area - 6.0 * 0.04 * 0.04).abs() < 1e-15);
        for n in &s.normals {
            assert!((n.norm() - 1.0).abs() < 1e-12);
        }
        // outward normals: centroid-to-face direction
        for (t, n) in s.faces.iter().zip(&s.normals) {
            let c = t
                .iter()
                .map(|&i| s.vertices[i as usize].coords)
                .sum::<Vector3<f64>>()
                / 3.0;
            assert!(c.dot(n) > 0.0);
        }
        let hit = s
            .last_hit(&Point3::new(0.0, 0.0, 0.02), &Vector3::new(0.0, 0.0, -1.0))
            .unwrap();
        assert!((hit - Point3::new(0.0, 0.0, -0.02)).norm() < 1e-12);
        assert!(s.contains(&Point3::new(0.01, 0.01, 0.0)));
        assert!(!s.contains(&Point3::new(0.03, 0.0, 0.0)));
        let bx = |c: [f64; 3], h: f64, r: f64| RoundedBox {
            center: Point3::from(c),
            axes: Matrix3::identity(),
            half: Vector3::repeat(h),
            radius: r,
        };
        assert!(s.intersects(&bx([0.03, 0.0, 0.0], 0.005, 0.006))); // crosses a face
        assert!(!s.intersects(&bx([0.03, 0.0, 0.0], 0.005, 0.004))); // 1 mm clear
        assert!(s.intersects(&bx([0.0, 0.0, 0.0], 0.001, 0.0))); // inside the object
        assert!(s.intersects(&bx([0.0, 0.0, 0.0], 0.1, 0.0))); // object inside the box
        let mut rng = defgrasp_core::rng::stream(1, "cube");
        for _ in 0..100 {
            let (p, n) = s.sample_point(&mut rng);
            assert!((p.coords.amax() - 0.02).abs() < 1e-12);
            assert!(n.dot(&p.coords) > 0.0);
        }
    }

    #[test]
    fn bad_surfaces_are_named() {
        let (v, f) = cube(0.01);
        assert_eq!(
            ObjectSurface::new(&v, &[]).err(),
            Some(SurfaceError::NoFaces)
        );
        assert_eq!(
            ObjectSurface::new(&v[..4], &f).err(),
            Some(SurfaceError::BadIndex {
                face: 2,
                vertex: 4,
                n_vertices: 4
            })
        );
    }
}
