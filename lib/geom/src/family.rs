//! Reproducible families of primitives in graspable sizes: 3–12 cm overall, at least one
//! dimension under the gripper's 8 cm opening. Dimensions are drawn in whole millimetres from
//! the seeded stream of each (family, index), so ids (which print millimetres) say exactly what
//! each object is and a family does not depend on which other families are requested.

use std::f64::consts::PI;

use defgrasp_core::rng::{RngExt, stream};

use crate::shape::Shape;

/// Every family, in the default order.
pub const FAMILIES: [&str; 6] = ["cuboid", "cylinder", "ellipsoid", "annulus", "prism", "cup"];

/// Objects per family in the default training set.
pub const DEFAULT_PER_FAMILY: usize = 10;

/// `per_family` instances of family `name` under `seed`; `None` for an unknown family.
pub fn family(name: &str, per_family: usize, seed: u64) -> Option<Vec<Shape>> {
    if !FAMILIES.contains(&name) {
        return None;
    }
    // dimensions are whole millimetres, so two draws can coincide: redraw (from a stream of
    // its own) any instance whose id an earlier one already has
    let mut seen = std::collections::HashSet::new();
    Some(
        (0..per_family)
            .map(|i| {
                (0..)
                    .map(|retry| instance(name, i, retry, seed))
                    .find(|s| seen.insert(s.id()))
                    .expect("an unbounded search")
            })
            .collect(),
    )
}

/// The thinnest wall (whole mm, from `want` up to `limit`) that a 1000-vertex lattice resolves
/// with two cells across it, so tubes and cups mesh near the default size.
fn resolvable_wall(want: f64, limit: f64, volume: impl Fn(f64) -> f64) -> f64 {
    let mut t = (want * 1e3).round() * 1e-3;
    while t < limit && t < 2.0 * (2.6 * volume(t) / 1000.0).cbrt() {
        t += 1e-3;
    }
    (t * 1e3).round() * 1e-3
}

/// Instance `i` of family `name` (draw `retry` after id collisions).
fn instance(name: &str, i: usize, retry: usize, seed: u64) -> Shape {
    let key = if retry == 0 {
        format!("family/{name}/{i}")
    } else {
        format!("family/{name}/{i}/retry{retry}")
    };
    let mut rng = stream(seed, &key);
    let mut mm = |lo: u32, hi: u32| rng.random_range(lo..=hi) as f64 * 1e-3;
    match name {
        "cuboid" => {
            let mut size = [mm(30, 120), mm(30, 100), mm(30, 79)];
            // Which axis is the short one varies; the short one stays under 8 cm.
            size.rotate_left(i % 3);
            Shape::Cuboid { size }
        }
        "cylinder" => {
            let (radius, height) = (mm(15, 39), mm(30, 120));
            let fillet = if i % 3 == 2 {
                mm(3, 6).min(0.3 * radius)
            } else {
                0.0
            };
            Shape::Cylinder {
                radius,
                height,
                fillet: (fillet * 1e3).round() * 1e-3,
            }
        }
        "ellipsoid" => {
            if i == 0 {
                Shape::sphere(mm(15, 39))
            } else {
                Shape::Ellipsoid {
                    radii: [mm(15, 60), mm(15, 50), mm(15, 39)],
                }
            }
        }
        "annulus" => {
            let (outer, height) = (mm(20, 39), mm(30, 100));
            let frac = 0.4 + 0.2 * mm(0, 1000);
            let wall = resolvable_wall(outer * frac, outer * 0.7, |t| {
                PI * (outer * outer - (outer - t).powi(2)) * height
            });
            Shape::Annulus {
                outer,
                inner: outer - wall,
                height,
            }
        }
        "prism" => {
            let sides = 3 + (i as u32 % 6);
            let (radius, height) = (mm(18, 39), mm(30, 120));
            let fillet = if i % 4 == 3 { mm(3, 5) } else { 0.0 };
            Shape::Prism {
                sides,
                radius,
                height,
                fillet,
            }
        }
        "cup" => {
            let (radius, height) = (mm(25, 39), mm(40, 110));
            let frac = 0.3 + 0.1 * mm(0, 1000);
            let wall = resolvable_wall(radius * frac, radius * 0.6, |t| {
                PI * radius * radius * height - PI * (radius - t).powi(2) * (height - t)
            });
            Shape::Cup {
                radius,
                height,
                wall,
            }
        }
        _ => unreachable!("checked by family()"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_unique_whatever_the_seed() {
        // seed 42 once drew two identical cups
        for seed in [42, 0, 1, 7] {
            let mut ids = std::collections::HashSet::new();
            for name in FAMILIES {
                for s in family(name, 10, seed).unwrap() {
                    assert!(ids.insert(s.id()), "seed {seed}: {} repeats", s.id());
                }
            }
        }
    }

    #[test]
    fn families_are_seeded_sized_and_distinct() {
        let mut ids = std::collections::HashSet::new();
        for name in FAMILIES {
            let a = family(name, 10, 7).unwrap();
            assert_eq!(a, family(name, 10, 7).unwrap());
            assert_ne!(a, family(name, 10, 8).unwrap());
            for s in &a {
                s.validate().unwrap();
                let e = s.half_extents().map(|x| 2.0 * x);
                let (lo, hi) = (
                    e.iter().copied().fold(1.0, f64::min),
                    e.iter().copied().fold(0.0, f64::max),
                );
                assert!(
                    lo < 0.08 && hi <= 0.12 + 1e-12 && lo >= 0.03 - 1e-12,
                    "{s:?}"
                );
                assert!(ids.insert(s.id()), "duplicate id {}", s.id());
            }
        }
        assert!(family("teapot", 1, 0).is_none());
    }
}

#[cfg(test)]
mod determinism_tests {
    use super::*;
    use crate::{MeshOptions, mesh_shape};

    #[test]
    fn same_seed_same_meshes() {
        let opts = MeshOptions {
            target_vertices: 400,
            edge_length: None,
            ..Default::default()
        };
        for name in FAMILIES {
            let a: Vec<_> = family(name, 2, 11)
                .unwrap()
                .iter()
                .map(|s| mesh_shape(s, &opts).unwrap())
                .collect();
            let b: Vec<_> = family(name, 2, 11)
                .unwrap()
                .iter()
                .map(|s| mesh_shape(s, &opts).unwrap())
                .collect();
            assert_eq!(a, b, "{name}");
        }
    }
}
