//! Primitive families as implicit solids: exact zero sets, analytic volumes, crease curves.
//!
//! Every shape is described in its own frame with the bounding box centred on the origin and the
//! axis of revolution (cylinder, annulus, prism, cup) along z. The mesher recentres the final mesh
//! on its volume centroid (this only moves the cup, whose closed bottom makes it bottom-heavy).

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

use crate::stuffing::Implicit;

/// A primitive solid. All lengths in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "family", rename_all = "lowercase")]
pub enum Shape {
    /// Box with edge lengths `size` (sharp edges).
    Cuboid { size: [f64; 3] },
    /// Box with edge lengths `size` whose edges and corners are rounded with radius `fillet`.
    RoundedCuboid { size: [f64; 3], fillet: f64 },
    /// Solid cylinder along z; `fillet` > 0 rounds both rims.
    Cylinder {
        radius: f64,
        height: f64,
        fillet: f64,
    },
    /// Ellipsoid with semi-axes `radii` (a sphere when all three are equal).
    Ellipsoid { radii: [f64; 3] },
    /// Tube along z between radii `inner` and `outer`.
    Annulus { outer: f64, inner: f64, height: f64 },
    /// Right prism along z over a regular polygon with `sides` sides and circumradius `radius`;
    /// `fillet` > 0 rounds every edge.
    Prism {
        sides: u32,
        radius: f64,
        height: f64,
        fillet: f64,
    },
    /// Cylindrical cup along z of outer radius `radius`: open top, closed bottom, side wall and
    /// bottom both `wall` thick.
    Cup { radius: f64, height: f64, wall: f64 },
}

/// A sharp crease of a primitive: where two smooth surface patches meet at an angle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Crease {
    /// Circle of radius `r` in the plane z = `z`, centred on the z axis.
    Circle { z: f64, r: f64 },
    /// Straight segment a–b.
    Segment { a: [f64; 3], b: [f64; 3] },
}

impl Crease {
    /// Closest point on the crease to `p`.
    pub fn closest(&self, p: [f64; 3]) -> [f64; 3] {
        match *self {
            Crease::Circle { z, r } => {
                let rho = (p[0] * p[0] + p[1] * p[1]).sqrt();
                if rho < 1e-15 {
                    [r, 0.0, z]
                } else {
                    [p[0] * r / rho, p[1] * r / rho, z]
                }
            }
            Crease::Segment { a, b } => {
                let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                let l2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                let t = (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1] + (p[2] - a[2]) * d[2]) / l2)
                    .clamp(0.0, 1.0);
                [a[0] + t * d[0], a[1] + t * d[1], a[2] + t * d[2]]
            }
        }
    }

    /// Points along the crease at most `spacing` apart (ends included).
    pub fn samples(&self, spacing: f64) -> Vec<[f64; 3]> {
        match *self {
            Crease::Circle { z, r } => {
                let n = ((2.0 * PI * r / spacing).ceil() as usize).max(8);
                (0..n)
                    .map(|i| {
                        let t = 2.0 * PI * i as f64 / n as f64;
                        [r * t.cos(), r * t.sin(), z]
                    })
                    .collect()
            }
            Crease::Segment { a, b } => {
                let l =
                    ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
                let n = ((l / spacing).ceil() as usize).max(1);
                (0..=n)
                    .map(|i| {
                        let t = i as f64 / n as f64;
                        [0, 1, 2].map(|d| a[d] + t * (b[d] - a[d]))
                    })
                    .collect()
            }
        }
    }
}

/// Exact signed distance to the axis-aligned box of half extents `b` (2-D or 3-D via slices).
fn box_sdf(q: &[f64]) -> f64 {
    let out: f64 = q.iter().map(|x| x.max(0.0).powi(2)).sum::<f64>().sqrt();
    let inside = q.iter().copied().fold(f64::NEG_INFINITY, f64::max).min(0.0);
    out + inside
}

/// Vertices of the regular polygon with `n` sides and circumradius `r` (one vertex on +x).
fn polygon(n: u32, r: f64) -> Vec<[f64; 2]> {
    (0..n)
        .map(|k| {
            let t = 2.0 * PI * k as f64 / n as f64;
            [r * t.cos(), r * t.sin()]
        })
        .collect()
}

/// Exact signed distance to a convex polygon (counter-clockwise vertices); the reference for
/// [`regular_polygon_sdf`].
#[cfg(test)]
fn polygon_sdf(poly: &[[f64; 2]], p: [f64; 2]) -> f64 {
    let n = poly.len();
    let mut inside = f64::NEG_INFINITY;
    let mut outside = f64::INFINITY;
    for k in 0..n {
        let a = poly[k];
        let b = poly[(k + 1) % n];
        let e = [b[0] - a[0], b[1] - a[1]];
        let l = (e[0] * e[0] + e[1] * e[1]).sqrt();
        let nrm = [e[1] / l, -e[0] / l];
        inside = inside.max((p[0] - a[0]) * nrm[0] + (p[1] - a[1]) * nrm[1]);
        let t = (((p[0] - a[0]) * e[0] + (p[1] - a[1]) * e[1]) / (l * l)).clamp(0.0, 1.0);
        let c = [a[0] + t * e[0] - p[0], a[1] + t * e[1] - p[1]];
        outside = outside.min((c[0] * c[0] + c[1] * c[1]).sqrt());
    }
    if inside <= 0.0 { inside } else { outside }
}

/// Exact signed distance to the regular polygon with `n` sides, apothem `a` and a vertex on +x:
/// fold `p` into the sector of its nearest edge, where the edge is the vertical segment x = a,
/// |y| ≤ a tan(π/n).
fn regular_polygon_sdf(n: u32, a: f64, p: [f64; 2]) -> f64 {
    let sector = 2.0 * PI / n as f64;
    let phi = p[1].atan2(p[0]).rem_euclid(2.0 * PI);
    let k = (phi / sector).floor();
    let (s, c) = (-(k + 0.5) * sector).sin_cos();
    let (x, y) = (c * p[0] - s * p[1], (s * p[0] + c * p[1]).abs());
    let half = a * (PI / n as f64).tan();
    if y <= half {
        x - a
    } else {
        ((x - a).powi(2) + (y - half).powi(2)).sqrt()
    }
}

fn fmt(x: f64) -> String {
    format!("{x:.3}")
}

impl Shape {
    /// A sphere of radius `r`.
    pub fn sphere(r: f64) -> Shape {
        Shape::Ellipsoid { radii: [r; 3] }
    }

    /// Family name (the `category` column).
    pub fn category(&self) -> &'static str {
        match self {
            Shape::Cuboid { .. } | Shape::RoundedCuboid { .. } => "cuboid",
            Shape::Cylinder { .. } => "cylinder",
            Shape::Ellipsoid { .. } => "ellipsoid",
            Shape::Annulus { .. } => "annulus",
            Shape::Prism { .. } => "prism",
            Shape::Cup { .. } => "cup",
        }
    }

    /// An id that says what the object is, e.g. `cylinder-r0.020-h0.080`.
    pub fn id(&self) -> String {
        let fil = |f: f64| {
            if f > 0.0 {
                format!("-f{}", fmt(f))
            } else {
                String::new()
            }
        };
        match *self {
            Shape::Cuboid { size: s } => {
                format!("cuboid-{}x{}x{}", fmt(s[0]), fmt(s[1]), fmt(s[2]))
            }
            Shape::RoundedCuboid { size: s, fillet } => format!(
                "cuboid-{}x{}x{}{}",
                fmt(s[0]),
                fmt(s[1]),
                fmt(s[2]),
                fil(fillet)
            ),
            Shape::Cylinder {
                radius,
                height,
                fillet,
            } => format!("cylinder-r{}-h{}{}", fmt(radius), fmt(height), fil(fillet)),
            Shape::Ellipsoid { radii: a } => {
                if a[0] == a[1] && a[1] == a[2] {
                    format!("sphere-r{}", fmt(a[0]))
                } else {
                    format!("ellipsoid-{}x{}x{}", fmt(a[0]), fmt(a[1]), fmt(a[2]))
                }
            }
            Shape::Annulus {
                outer,
                inner,
                height,
            } => format!("annulus-ro{}-ri{}-h{}", fmt(outer), fmt(inner), fmt(height)),
            Shape::Prism {
                sides,
                radius,
                height,
                fillet,
            } => format!(
                "prism{sides}-r{}-h{}{}",
                fmt(radius),
                fmt(height),
                fil(fillet)
            ),
            Shape::Cup {
                radius,
                height,
                wall,
            } => format!("cup-r{}-h{}-w{}", fmt(radius), fmt(height), fmt(wall)),
        }
    }

    /// The parameters as JSON (the `params` column).
    pub fn params_json(&self) -> String {
        serde_json::to_string(self).expect("shape parameters serialise")
    }

    /// Checks the parameters describe a solid; the message says which one is wrong.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |name: &str, x: f64| {
            if x.is_finite() && x > 0.0 {
                Ok(())
            } else {
                Err(format!("{name} must be positive, got {x}"))
            }
        };
        let fil = |f: f64, limit: f64| {
            if !(f.is_finite() && f >= 0.0) {
                Err(format!("fillet must be non-negative, got {f}"))
            } else if f >= limit {
                Err(format!(
                    "fillet {f} m must be smaller than {limit} m (half the smallest dimension)"
                ))
            } else {
                Ok(())
            }
        };
        match *self {
            Shape::Cuboid { size } => size.iter().try_for_each(|&x| pos("size", x)),
            Shape::RoundedCuboid { size, fillet } => {
                size.iter().try_for_each(|&x| pos("size", x))?;
                fil(
                    fillet,
                    0.5 * size.iter().copied().fold(f64::INFINITY, f64::min),
                )
            }
            Shape::Cylinder {
                radius,
                height,
                fillet,
            } => {
                pos("radius", radius)?;
                pos("height", height)?;
                fil(fillet, radius.min(0.5 * height))
            }
            Shape::Ellipsoid { radii } => radii.iter().try_for_each(|&x| pos("radius", x)),
            Shape::Annulus {
                outer,
                inner,
                height,
            } => {
                pos("outer radius", outer)?;
                pos("inner radius", inner)?;
                pos("height", height)?;
                if inner >= outer {
                    return Err(format!(
                        "inner radius {inner} m must be smaller than the outer radius {outer} m"
                    ));
                }
                Ok(())
            }
            Shape::Prism {
                sides,
                radius,
                height,
                fillet,
            } => {
                if sides < 3 {
                    return Err(format!("a prism needs at least 3 sides, got {sides}"));
                }
                pos("radius", radius)?;
                pos("height", height)?;
                fil(
                    fillet,
                    (radius * (PI / sides as f64).cos()).min(0.5 * height),
                )
            }
            Shape::Cup {
                radius,
                height,
                wall,
            } => {
                pos("radius", radius)?;
                pos("height", height)?;
                pos("wall", wall)?;
                if wall >= radius || wall >= height {
                    return Err(format!(
                        "wall {wall} m must be thinner than the radius {radius} m and the height {height} m"
                    ));
                }
                Ok(())
            }
        }
    }

    /// Half extents of the bounding box (centred on the origin), m.
    pub fn half_extents(&self) -> [f64; 3] {
        match *self {
            Shape::Cuboid { size } | Shape::RoundedCuboid { size, .. } => size.map(|x| 0.5 * x),
            Shape::Cylinder { radius, height, .. } | Shape::Cup { radius, height, .. } => {
                [radius, radius, 0.5 * height]
            }
            Shape::Annulus { outer, height, .. } => [outer, outer, 0.5 * height],
            Shape::Prism { radius, height, .. } => [radius, radius, 0.5 * height],
            Shape::Ellipsoid { radii } => radii,
        }
    }

    /// Analytic volume, m³ (rounded shapes by Steiner's formula for the Minkowski sum of the
    /// shrunk polytope or cylinder with a ball of the fillet radius).
    pub fn volume(&self) -> f64 {
        match *self {
            Shape::Cuboid { size } => size[0] * size[1] * size[2],
            Shape::RoundedCuboid { size, fillet: f } => {
                let [a, b, c] = size.map(|x| x - 2.0 * f);
                a * b * c
                    + 2.0 * (a * b + b * c + c * a) * f
                    + PI * (a + b + c) * f * f
                    + 4.0 / 3.0 * PI * f.powi(3)
            }
            Shape::Cylinder {
                radius,
                height,
                fillet: f,
            } => {
                let (r, h) = (radius - f, height - 2.0 * f);
                let (area, perim) = (PI * r * r, 2.0 * PI * r);
                area * h
                    + (2.0 * area + perim * h) * f
                    + (PI * h + PI * perim / 2.0) * f * f
                    + 4.0 / 3.0 * PI * f.powi(3)
            }
            Shape::Ellipsoid { radii: a } => 4.0 / 3.0 * PI * a[0] * a[1] * a[2],
            Shape::Annulus {
                outer,
                inner,
                height,
            } => PI * (outer * outer - inner * inner) * height,
            Shape::Prism {
                sides,
                radius,
                height,
                fillet: f,
            } => {
                let n = sides as f64;
                let apothem = radius * (PI / n).cos() - f;
                let side = 2.0 * apothem * (PI / n).tan();
                let (area, perim) = (0.5 * n * side * apothem, n * side);
                let h = height - 2.0 * f;
                area * h
                    + (2.0 * area + perim * h) * f
                    + (PI * h + PI * perim / 2.0) * f * f
                    + 4.0 / 3.0 * PI * f.powi(3)
            }
            Shape::Cup {
                radius,
                height,
                wall,
            } => PI * radius * radius * height - PI * (radius - wall).powi(2) * (height - wall),
        }
    }

    /// Signed distance (exact, or a first-order estimate for ellipsoids), negative inside, m.
    pub fn sdf(&self, p: [f64; 3]) -> f64 {
        let rho = (p[0] * p[0] + p[1] * p[1]).sqrt();
        match *self {
            Shape::Cuboid { size } => box_sdf(&[
                p[0].abs() - 0.5 * size[0],
                p[1].abs() - 0.5 * size[1],
                p[2].abs() - 0.5 * size[2],
            ]),
            Shape::RoundedCuboid { size, fillet: f } => {
                box_sdf(&[0, 1, 2].map(|d| p[d].abs() - (0.5 * size[d] - f))) - f
            }
            Shape::Cylinder {
                radius,
                height,
                fillet: f,
            } => box_sdf(&[rho - (radius - f), p[2].abs() - (0.5 * height - f)]) - f,
            Shape::Ellipsoid { radii: a } => {
                let k0 = (0..3).map(|d| (p[d] / a[d]).powi(2)).sum::<f64>().sqrt();
                let k1 = (0..3)
                    .map(|d| (p[d] / (a[d] * a[d])).powi(2))
                    .sum::<f64>()
                    .sqrt();
                if k1 < 1e-300 {
                    -a.iter().copied().fold(f64::INFINITY, f64::min)
                } else {
                    k0 * (k0 - 1.0) / k1
                }
            }
            Shape::Annulus {
                outer,
                inner,
                height,
            } => box_sdf(&[
                (rho - 0.5 * (outer + inner)).abs() - 0.5 * (outer - inner),
                p[2].abs() - 0.5 * height,
            ]),
            Shape::Prism {
                sides,
                radius,
                height,
                fillet: f,
            } => {
                let apothem = radius * (PI / sides as f64).cos() - f;
                box_sdf(&[
                    regular_polygon_sdf(sides, apothem, [p[0], p[1]]),
                    p[2].abs() - (0.5 * height - f),
                ]) - f
            }
            Shape::Cup {
                radius,
                height,
                wall,
            } => {
                let outer = box_sdf(&[rho - radius, p[2].abs() - 0.5 * height]);
                let cavity = box_sdf(&[rho - (radius - wall), (-0.5 * height + wall) - p[2]]);
                outer.max(-cavity)
            }
        }
    }

    /// Axes along which the lattice is aligned so that planar faces lie on lattice planes: the
    /// face planes are at ±half extent on those axes.
    pub fn aligned_axes(&self) -> [bool; 3] {
        match self {
            Shape::Cuboid { .. } => [true; 3],
            Shape::Cylinder { fillet, .. } | Shape::Prism { fillet, .. } if *fillet > 0.0 => {
                [false; 3]
            }
            Shape::Cylinder { .. }
            | Shape::Annulus { .. }
            | Shape::Prism { .. }
            | Shape::Cup { .. } => [false, false, true],
            Shape::RoundedCuboid { .. } | Shape::Ellipsoid { .. } => [false; 3],
        }
    }

    /// Sharp creases of the surface (empty for smooth shapes).
    pub fn creases(&self) -> Vec<Crease> {
        match *self {
            Shape::Cuboid { size } => {
                let b = size.map(|x| 0.5 * x);
                let mut v = Vec::new();
                for axis in 0..3 {
                    let (u, w) = ((axis + 1) % 3, (axis + 2) % 3);
                    for su in [-1.0, 1.0] {
                        for sw in [-1.0, 1.0] {
                            let mut a = [0.0; 3];
                            a[u] = su * b[u];
                            a[w] = sw * b[w];
                            let mut c = a;
                            a[axis] = -b[axis];
                            c[axis] = b[axis];
                            v.push(Crease::Segment { a, b: c });
                        }
                    }
                }
                v
            }
            Shape::Cylinder {
                radius,
                height,
                fillet: 0.0,
            } => {
                vec![
                    Crease::Circle {
                        z: 0.5 * height,
                        r: radius,
                    },
                    Crease::Circle {
                        z: -0.5 * height,
                        r: radius,
                    },
                ]
            }
            Shape::Annulus {
                outer,
                inner,
                height,
            } => [outer, inner]
                .iter()
                .flat_map(|&r| {
                    [
                        Crease::Circle { z: 0.5 * height, r },
                        Crease::Circle {
                            z: -0.5 * height,
                            r,
                        },
                    ]
                })
                .collect(),
            Shape::Prism {
                sides,
                radius,
                height,
                fillet: 0.0,
            } => {
                let poly = polygon(sides, radius);
                let hz = 0.5 * height;
                let mut v = Vec::new();
                for k in 0..poly.len() {
                    let (a, b) = (poly[k], poly[(k + 1) % poly.len()]);
                    v.push(Crease::Segment {
                        a: [a[0], a[1], -hz],
                        b: [a[0], a[1], hz],
                    });
                    for z in [-hz, hz] {
                        v.push(Crease::Segment {
                            a: [a[0], a[1], z],
                            b: [b[0], b[1], z],
                        });
                    }
                }
                v
            }
            Shape::Cup {
                radius,
                height,
                wall,
            } => vec![
                Crease::Circle {
                    z: 0.5 * height,
                    r: radius,
                },
                Crease::Circle {
                    z: -0.5 * height,
                    r: radius,
                },
                Crease::Circle {
                    z: 0.5 * height,
                    r: radius - wall,
                },
                Crease::Circle {
                    z: -0.5 * height + wall,
                    r: radius - wall,
                },
            ],
            _ => Vec::new(),
        }
    }

    /// Thinnest wall (annulus, cup), m: the lattice must resolve it.
    pub fn min_wall(&self) -> Option<f64> {
        match *self {
            Shape::Annulus { outer, inner, .. } => Some(outer - inner),
            Shape::Cup { wall, .. } => Some(wall),
            _ => None,
        }
    }

    /// Euler characteristic of the boundary surface: 0 for the tube, 2 otherwise.
    pub fn euler_characteristic(&self) -> i64 {
        if matches!(self, Shape::Annulus { .. }) {
            0
        } else {
            2
        }
    }

    /// Projects `p` onto the surface (Newton steps along the gradient of the signed distance).
    pub fn project(&self, p: [f64; 3]) -> [f64; 3] {
        let scale = self.half_extents().iter().copied().fold(0.0, f64::max);
        let eps = 1e-7 * scale;
        let mut q = p;
        for _ in 0..6 {
            let f = self.sdf(q);
            if f.abs() < 1e-12 * scale {
                break;
            }
            let g = [0, 1, 2].map(|d| {
                let mut a = q;
                a[d] += eps;
                (self.sdf(a) - f) / eps
            });
            let g2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
            if g2 < 1e-20 {
                break;
            }
            q = [0, 1, 2].map(|d| q[d] - f * g[d] / g2);
        }
        q
    }
}

impl Implicit for Shape {
    fn value(&self, p: [f64; 3]) -> f64 {
        self.sdf(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Monte-Carlo volume of the zero sublevel set against the analytic volume.
    fn mc_volume(s: &Shape) -> f64 {
        let b = s.half_extents();
        let mut x: u64 = 12345;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let n = 400_000;
        let mut inside = 0;
        for _ in 0..n {
            let p = [0, 1, 2].map(|d| (2.0 * next() - 1.0) * b[d]);
            if s.sdf(p) < 0.0 {
                inside += 1;
            }
        }
        8.0 * b[0] * b[1] * b[2] * inside as f64 / n as f64
    }

    #[test]
    fn analytic_volumes_match_the_implicits() {
        let shapes = [
            Shape::Cuboid {
                size: [0.05, 0.04, 0.03],
            },
            Shape::RoundedCuboid {
                size: [0.05, 0.04, 0.03],
                fillet: 0.006,
            },
            Shape::Cylinder {
                radius: 0.02,
                height: 0.06,
                fillet: 0.0,
            },
            Shape::Cylinder {
                radius: 0.02,
                height: 0.06,
                fillet: 0.005,
            },
            Shape::Ellipsoid {
                radii: [0.03, 0.02, 0.025],
            },
            Shape::Annulus {
                outer: 0.03,
                inner: 0.015,
                height: 0.05,
            },
            Shape::Prism {
                sides: 6,
                radius: 0.025,
                height: 0.05,
                fillet: 0.0,
            },
            Shape::Prism {
                sides: 5,
                radius: 0.025,
                height: 0.05,
                fillet: 0.004,
            },
            Shape::Cup {
                radius: 0.03,
                height: 0.06,
                wall: 0.008,
            },
        ];
        for s in shapes {
            let (a, m) = (s.volume(), mc_volume(&s));
            assert!(
                (a - m).abs() / a < 0.01,
                "{s:?}: analytic {a} vs sampled {m}"
            );
        }
    }

    #[test]
    fn regular_polygon_distance_matches_the_general_one() {
        for n in 3..9u32 {
            let poly = polygon(n, 0.02);
            let a = 0.02 * (PI / n as f64).cos();
            for i in 0..400 {
                let t = i as f64 * 0.7;
                let r = 0.001 + 0.04 * ((i * 37 % 101) as f64 / 101.0);
                let p = [r * t.cos(), r * t.sin()];
                assert!(
                    (regular_polygon_sdf(n, a, p) - polygon_sdf(&poly, p)).abs() < 1e-12,
                    "{n} {p:?}"
                );
            }
        }
    }

    #[test]
    fn creases_lie_on_the_surface() {
        let shapes = [
            Shape::Cuboid {
                size: [0.05, 0.04, 0.03],
            },
            Shape::Cylinder {
                radius: 0.02,
                height: 0.06,
                fillet: 0.0,
            },
            Shape::Annulus {
                outer: 0.03,
                inner: 0.015,
                height: 0.05,
            },
            Shape::Prism {
                sides: 6,
                radius: 0.025,
                height: 0.05,
                fillet: 0.0,
            },
            Shape::Cup {
                radius: 0.03,
                height: 0.06,
                wall: 0.008,
            },
        ];
        for s in shapes {
            for c in s.creases() {
                for p in c.samples(0.005) {
                    assert!(s.sdf(p).abs() < 1e-12, "{s:?} {p:?}");
                }
            }
        }
    }
}
