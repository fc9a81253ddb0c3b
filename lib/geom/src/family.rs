//! Reproducible families of primitives in graspable sizes: 3–12 cm overall, at least one
//! dimension under the gripper's 8 cm opening. Dimensions are drawn in whole millimetres from
//! the seeded stream of each (family, index), so ids (which print millimetres) say exactly what
//! each object is and a family does not depend on which other families are requested.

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
    Some((0..per_family).map(|i| instance(name, i, seed)).collect())
}

/// Instance `i` of family `name`.
fn instance(name: &str, i: usize, seed: u64) -> Shape {
    let mut rng = stream(seed, &format!("family/{name}/{i}"));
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
            let fillet = if i % 3 == 2 { mm(3, 6).min(0.3 * radius) } else { 0.0 };
            Shape::Cylinder { radius, height, fillet: (fillet * 1e3).round() * 1e-3 }
        }
        "ellipsoid" => {
            if i == 0 {
                Shape::sphere(mm(15, 39))
            } else {
                Shape::Ellipsoid { radii: [mm(15, 60), mm(15, 50), mm(15, 39)] }
            }
        }
        "annulus" => {
            let outer = mm(20, 39);
            let wall = (outer * 1e3 * (0.4 + 0.2 * mm(0, 1000))).round() * 1e-3;
            Shape::Annulus { outer, inner: outer - wall, height: mm(30, 100) }
        }
        "prism" => {
            let sides = 3 + (i as u32 % 6);
            let (radius, height) = (mm(18, 39), mm(30, 120));
            let fillet = if i % 4 == 3 { mm(3, 5) } else { 0.0 };
            Shape::Prism { sides, radius, height, fillet }
        }
        "cup" => {
            let radius = mm(25, 39);
            let wall = (radius * 1e3 * (0.3 + 0.1 * mm(0, 1000))).round() * 1e-3;
            Shape::Cup { radius, height: mm(40, 110), wall }
        }
        _ => unreachable!("checked by family()"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
                let (lo, hi) = (e.iter().copied().fold(1.0, f64::min), e.iter().copied().fold(0.0, f64::max));
                assert!(lo < 0.08 && hi <= 0.12 + 1e-12 && lo >= 0.03 - 1e-12, "{s:?}");
                assert!(ids.insert(s.id()), "duplicate id {}", s.id());
            }
        }
        assert!(family("teapot", 1, 0).is_none());
    }
}
