//! Symmetric Chamfer distance between object surfaces: the paper's d_C (Table II).
//!
//! d_C(A, B) = (1/|A|) Σ_{a∈A} min_{b∈B} ‖a − b‖ + (1/|B|) Σ_{b∈B} min_{a∈A} ‖b − a‖,
//! Euclidean (not squared) distances, the sum (not the average) of the two one-sided means, over
//! point samples A, B of the two boundary surfaces. Samples are area-uniform over an object's
//! `surface_faces` (face chosen with probability ∝ area, then a uniform point in it), drawn from a
//! seeded stream per object id, so d_C is reproducible. Objects are compared in their centroid
//! frames (each cloud is translated by its mesh's volume centroid, from the tets; area centroid
//! when there are none), without any rotation.
//!
//! The estimate has a floor: two independent samplings of the same surface are at a mean
//! nearest-neighbour distance of about ½ √(area / samples) from each other, each way.
//! [`sampling_floor`] measures it for one object so a table can state it.
//! Nearest neighbours come from the exact k-d tree in [`crate::kdtree`].

use std::collections::BTreeMap;

use defgrasp_core::rng::{RngExt, StreamRng, stream};
use defgrasp_core::schema::objects::ObjectRow;
use rayon::prelude::*;

use crate::kdtree::KdTree;

/// One-sided means and their combinations for two point clouds (units of the input).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chamfer {
    pub mean_a_to_b: f64,
    pub mean_b_to_a: f64,
    /// The largest nearest-neighbour distance either way.
    pub hausdorff: f64,
}

impl Chamfer {
    /// Sum of the two one-sided means: the d_C this crate reports.
    pub fn sum(&self) -> f64 {
        self.mean_a_to_b + self.mean_b_to_a
    }
}

/// Distance from every point of `from` to its nearest point of `to` (one query per point).
pub fn nearest_distances(from: &[[f64; 3]], to: &KdTree) -> Vec<f64> {
    from.par_iter()
        .map(|&p| to.nearest(p).map_or(f64::INFINITY, |(_, d2)| d2.sqrt()))
        .collect()
}

/// Chamfer distance between two clouds whose k-d trees are built already.
pub fn chamfer_trees(a: &[[f64; 3]], ta: &KdTree, b: &[[f64; 3]], tb: &KdTree) -> Chamfer {
    let ab = nearest_distances(a, tb);
    let ba = nearest_distances(b, ta);
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let hausdorff = ab.iter().chain(&ba).copied().fold(0.0, f64::max);
    Chamfer {
        mean_a_to_b: mean(&ab),
        mean_b_to_a: mean(&ba),
        hausdorff,
    }
}

/// Chamfer distance between two point clouds (NaN means if either is empty).
pub fn chamfer(a: &[[f64; 3]], b: &[[f64; 3]]) -> Chamfer {
    chamfer_trees(a, &KdTree::new(a), b, &KdTree::new(b))
}

/// Volume centroid of a tet mesh (area centroid of its boundary when it has no tets), m.
pub fn centroid(object: &ObjectRow) -> [f64; 3] {
    let v = &object.vertices;
    let mut acc = [0.0; 3];
    let mut w = 0.0;
    for t in &object.tets {
        let [a, b, c, d] = t.map(|i| v[i as usize]);
        let vol = signed_volume(a, b, c, d).abs();
        for k in 0..3 {
            acc[k] += vol * (a[k] + b[k] + c[k] + d[k]) / 4.0;
        }
        w += vol;
    }
    if w <= 0.0 {
        for f in &object.surface_faces {
            let [a, b, c] = f.map(|i| v[i as usize]);
            let area = triangle_area(a, b, c);
            for k in 0..3 {
                acc[k] += area * (a[k] + b[k] + c[k]) / 3.0;
            }
            w += area;
        }
    }
    if w > 0.0 {
        acc.map(|s| s / w)
    } else {
        [0.0; 3]
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn signed_volume(a: [f64; 3], b: [f64; 3], c: [f64; 3], d: [f64; 3]) -> f64 {
    let (u, v, w) = (sub(b, a), sub(c, a), sub(d, a));
    let x = cross(v, w);
    (u[0] * x[0] + u[1] * x[1] + u[2] * x[2]) / 6.0
}

fn triangle_area(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    let x = cross(sub(b, a), sub(c, a));
    0.5 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
}

/// `n` area-uniform samples of the triangles `faces` over `vertices`, translated by `-origin`.
/// Empty when the faces have no area.
pub fn sample_surface(
    vertices: &[[f64; 3]],
    faces: &[[u32; 3]],
    n: usize,
    origin: [f64; 3],
    rng: &mut StreamRng,
) -> Vec<[f64; 3]> {
    let mut cum = Vec::with_capacity(faces.len());
    let mut total = 0.0;
    for f in faces {
        let [a, b, c] = f.map(|i| vertices[i as usize]);
        total += triangle_area(a, b, c);
        cum.push(total);
    }
    if total.is_nan() || total <= 0.0 {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let u = rng.random::<f64>() * total;
            let k = cum.partition_point(|&c| c <= u).min(faces.len() - 1);
            let [a, b, c] = faces[k].map(|i| vertices[i as usize]);
            // uniform in the triangle: √r₁ picks the distance from a, r₂ the position across
            let s = rng.random::<f64>().sqrt();
            let r2 = rng.random::<f64>();
            let (wa, wb, wc) = (1.0 - s, s * (1.0 - r2), s * r2);
            std::array::from_fn(|j| wa * a[j] + wb * b[j] + wc * c[j] - origin[j])
        })
        .collect()
}

/// The surface cloud of one object in its centroid frame, m: `n` samples from the stream
/// (seed, object id, `draw`). `draw` tells independent samplings of the same object apart.
pub fn object_cloud(object: &ObjectRow, n: usize, seed: u64, draw: u32) -> Vec<[f64; 3]> {
    let mut rng = stream(
        seed,
        &format!("chamfer\u{1f}{}\u{1f}{draw}", object.object_id),
    );
    sample_surface(
        &object.vertices,
        &object.surface_faces,
        n,
        centroid(object),
        &mut rng,
    )
}

/// A sampled object ready for repeated Chamfer queries.
pub struct Cloud {
    pub object_id: String,
    pub points: Vec<[f64; 3]>,
    pub tree: KdTree,
}

impl Cloud {
    pub fn new(object: &ObjectRow, samples: usize, seed: u64) -> Self {
        let points = object_cloud(object, samples, seed, 0);
        let tree = KdTree::new(&points);
        Cloud {
            object_id: object.object_id.clone(),
            points,
            tree,
        }
    }

    pub fn chamfer(&self, other: &Cloud) -> Chamfer {
        chamfer_trees(&self.points, &self.tree, &other.points, &other.tree)
    }
}

/// d_C of a test object: the smallest Chamfer distance (m) to any training object, and which.
/// `None` when there is no training object with a surface.
pub fn nearest_object<'a>(test: &Cloud, train: &'a [Cloud]) -> Option<(&'a str, f64)> {
    train
        .iter()
        .filter(|c| !c.points.is_empty())
        .map(|c| {
            (
                c.object_id.as_str(),
                if c.object_id == test.object_id {
                    0.0
                } else {
                    test.chamfer(c).sum()
                },
            )
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// A test object's nearest training object by Chamfer distance.
#[derive(Debug, Clone, PartialEq)]
pub struct NearestTrain {
    pub nearest: String,
    /// d_C to `nearest`, m (0 when the test object is itself a training object).
    pub d_c: f64,
    /// [`sampling_floor`] of the test object, m.
    pub floor: f64,
}

/// d_C of every test object against the training objects, with `samples` points per surface.
/// Test objects without a surface, or with no training object to compare, are left out.
pub fn nearest_train(
    test: &[&ObjectRow],
    train: &[&ObjectRow],
    samples: usize,
    seed: u64,
) -> BTreeMap<String, NearestTrain> {
    let train_clouds: Vec<Cloud> = train
        .par_iter()
        .map(|o| Cloud::new(o, samples, seed))
        .collect();
    test.iter()
        .filter_map(|o| {
            let cloud = Cloud::new(o, samples, seed);
            if cloud.points.is_empty() {
                return None;
            }
            let (nearest, d_c) = nearest_object(&cloud, &train_clouds)?;
            Some((
                o.object_id.clone(),
                NearestTrain {
                    nearest: nearest.to_string(),
                    d_c,
                    floor: sampling_floor(o, samples, seed),
                },
            ))
        })
        .collect()
}

/// Chamfer distance (m) between two independent samplings of the same object: the estimator's floor.
pub fn sampling_floor(object: &ObjectRow, samples: usize, seed: u64) -> f64 {
    chamfer(
        &object_cloud(object, samples, seed, 0),
        &object_cloud(object, samples, seed, 1),
    )
    .sum()
}

/// One training group of [`groups_by_distance`].
#[derive(Debug, Clone, PartialEq)]
pub struct DistanceGroup {
    /// `group1`, `group2`, …, or `all`.
    pub name: String,
    pub object_ids: Vec<String>,
    /// Mean over the group's objects of their mean d_C to the test objects (m).
    pub mean_distance: f64,
}

/// Training groups for unseen test objects by Chamfer distance (the paper's Table II): the
/// objects other than `test_ids` ranked by their mean d_C (on `samples` surface points each) to
/// the test objects; group 1 takes the nearest `size`, group 2 the next, and so on, then `all`
/// is their union. The message of an error names the column.
pub fn groups_by_distance(
    rows: &[ObjectRow],
    test_ids: &[String],
    groups: usize,
    size: usize,
    samples: usize,
    seed: u64,
) -> Result<Vec<DistanceGroup>, String> {
    let mut test = Vec::new();
    for id in test_ids {
        let row = rows
            .iter()
            .find(|r| &r.object_id == id)
            .ok_or_else(|| format!("column object_id: no object '{id}' (from --test-objects)"))?;
        test.push(row);
    }
    let others: Vec<&ObjectRow> = rows
        .iter()
        .filter(|r| !test_ids.contains(&r.object_id))
        .collect();
    if others.len() < groups * size {
        return Err(format!(
            "{} object(s) besides the test objects, fewer than {groups} group(s) of {size}",
            others.len()
        ));
    }
    let test_clouds: Vec<Cloud> = test
        .par_iter()
        .map(|o| Cloud::new(o, samples, seed))
        .collect();
    let mut ranked: Vec<(f64, String)> = others
        .par_iter()
        .map(|o| {
            let c = Cloud::new(o, samples, seed);
            let mean = test_clouds.iter().map(|t| t.chamfer(&c).sum()).sum::<f64>()
                / test_clouds.len() as f64;
            (mean, o.object_id.clone())
        })
        .collect();
    ranked.sort_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
    let group = |name: String, part: &[(f64, String)]| DistanceGroup {
        name,
        object_ids: part.iter().map(|(_, id)| id.clone()).collect(),
        mean_distance: part.iter().map(|(d, _)| d).sum::<f64>() / part.len() as f64,
    };
    let mut out: Vec<DistanceGroup> = (0..groups)
        .map(|g| group(format!("group{}", g + 1), &ranked[g * size..(g + 1) * size]))
        .collect();
    out.push(group("all".into(), &ranked[..groups * size]));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pts(v: &serde_json::Value) -> Vec<[f64; 3]> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|p| {
                let c: Vec<f64> = p
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                // 2-D cases lie in the z = 0 plane
                [c[0], c[1], c.get(2).copied().unwrap_or(0.0)]
            })
            .collect()
    }

    #[test]
    fn matches_numpy_reference_vectors() {
        let path = crate::fixtures_dir()
            .expect("fixtures directory")
            .join("chamfer_vectors.json");
        let fx: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).expect("chamfer_vectors.json"))
                .unwrap();
        let cases = fx["cases"].as_array().unwrap();
        assert!(!cases.is_empty());
        for case in cases {
            let name = case["name"].as_str().unwrap();
            let (a, b) = (pts(&case["A"]), pts(&case["B"]));
            let f = |k: &str| case[k].as_f64().unwrap();
            let tol = 1e-12 * (1.0 + f("cd_l2_sum").abs());
            let c = chamfer(&a, &b);
            assert!(
                (c.sum() - f("cd_l2_sum")).abs() <= tol,
                "{name}: {} vs {}",
                c.sum(),
                f("cd_l2_sum")
            );
            assert!((c.mean_a_to_b - f("mean_A_to_B")).abs() <= tol, "{name}");
            assert!((c.mean_b_to_a - f("mean_B_to_A")).abs() <= tol, "{name}");
            assert!((c.hausdorff - f("hausdorff")).abs() <= tol, "{name}");
            let want: Vec<f64> = case["nn_dist_A_to_B"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            let got = nearest_distances(&a, &KdTree::new(&b));
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= tol, "{name}: nn {g} vs {w}");
            }
        }
    }

    /// A cube of edge `size` with its corner 000 at `shift`: one lattice cell (12 outward
    /// triangles, 6 tets).
    fn cube(id: &str, size: f64, shift: [f64; 3]) -> ObjectRow {
        let mut o = defgrasp_testkit::lattice::cube_object(id, 2, size);
        for v in &mut o.vertices {
            *v = std::array::from_fn(|a| v[a] + size / 2.0 + shift[a]);
        }
        o
    }

    #[test]
    fn samples_are_area_uniform_on_the_surface() {
        let c = cube("c", 1.0, [0.0; 3]);
        assert!(
            centroid(&c).iter().all(|v| (v - 0.5).abs() < 1e-14),
            "{:?}",
            centroid(&c)
        );
        let cloud = object_cloud(&c, 60_000, 3, 0);
        // every sample on a face of the centred cube
        assert!(
            cloud
                .iter()
                .all(|p| p.iter().any(|v| (v.abs() - 0.5).abs() < 1e-12)
                    && p.iter().all(|v| v.abs() <= 0.5 + 1e-12))
        );
        // each of the six faces gets a sixth of the samples (± 4σ)
        for axis in 0..3 {
            for side in [-0.5, 0.5] {
                let k = cloud
                    .iter()
                    .filter(|p| (p[axis] - side).abs() < 1e-12)
                    .count() as f64;
                let (mu, sd) = (
                    60_000.0 / 6.0,
                    (60_000.0f64 * (1.0 / 6.0) * (5.0 / 6.0)).sqrt(),
                );
                assert!((k - mu).abs() < 4.0 * sd, "face {axis} {side}: {k}");
            }
        }
    }

    #[test]
    fn centroid_frames_remove_translation_and_floor_shrinks_with_samples() {
        let a = cube("a", 0.05, [0.0; 3]);
        let b = cube("b", 0.05, [0.3, -0.2, 1.0]);
        let (ca, cb) = (Cloud::new(&a, 4000, 0), Cloud::new(&b, 4000, 0));
        // same shape, only translated: d_C is the sampling floor, far below the 0.05 m size
        let d = ca.chamfer(&cb).sum();
        let floor = sampling_floor(&a, 4000, 0);
        assert!(d < 3.0 * floor && d < 0.004, "{d} vs floor {floor}");
        // floor ≈ 2 × ½ √(area / n) for a Poisson sampling (area 0.015 m²)
        let expect = (0.015f64 / 4000.0).sqrt();
        assert!(
            floor > 0.5 * expect && floor < 1.5 * expect,
            "{floor} vs {expect}"
        );
        assert!(sampling_floor(&a, 16_000, 0) < 0.6 * floor);
        // a bigger cube is further away; its own id gives 0
        let big = Cloud::new(&cube("big", 0.08, [0.0; 3]), 4000, 0);
        assert!(ca.chamfer(&big).sum() > 0.02);
        let train = [big, Cloud::new(&b, 4000, 0)];
        let (id, dc) = nearest_object(&ca, &train).unwrap();
        assert_eq!(id, "b");
        assert!((dc - d).abs() < 1e-15);
        let with_self = [Cloud::new(&a, 100, 0)];
        assert_eq!(nearest_object(&ca, &with_self), Some(("a", 0.0)));
    }
}
