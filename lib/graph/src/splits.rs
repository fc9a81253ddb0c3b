//! The paper's generalisation splits, as three independent `train`/`test` columns.
//!
//! - **grasp** (`split_grasp`): within each object, 20 % of its grasps are test grasps (every
//!   modulus of a test grasp is test);
//! - **modulus** (`split_modulus`): 30 % of the unique Young's moduli are test moduli (7/3);
//! - **object** (`split_object`): within each category, one object in six is a test object
//!   (5/1); `--test-objects` replaces this draw by an explicit list (e.g. held-out real objects).
//!
//! Rule for the size of a held-out set of n items at fraction f: `round(n·f)` clamped to
//! `1..=n−1` when n ≥ 2, and 0 when n < 2 (a single grasp, modulus or object per category stays
//! in training). So every group of two or more items has at least one test item and at least one
//! training item: 100 grasps → 20 test, 3 moduli → 1, 2 moduli → 1, 6 objects of a category →
//! 1, 12 → 2, 3 → 1.
//!
//! Which items are held out is seeded and independent of input order and sharding: each item
//! gets a key from its own random stream (`defgrasp_core::rng::stream_of(seed, [level, group,
//! item])`) and the items with the smallest keys are held out. The items are those present in
//! the kept (stable) rows of the whole input, so every shard of `graphify --shard K/N` computes
//! the same split.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use defgrasp_core::rng::{RngExt, stream_of};

/// Fraction of each object's grasps held out.
pub const GRASP_TEST_FRACTION: f64 = 0.2;
/// Fraction of the unique moduli held out.
pub const MODULUS_TEST_FRACTION: f64 = 0.3;
/// Fraction of each category's objects held out.
pub const OBJECT_TEST_FRACTION: f64 = 1.0 / 6.0;

pub const TRAIN: &str = "train";
pub const TEST: &str = "test";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Split {
    Train,
    Test,
}

impl Split {
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => TRAIN,
            Split::Test => TEST,
        }
    }
    fn test_if(b: bool) -> Self {
        if b { Split::Test } else { Split::Train }
    }
}

/// How many of `n` items are held out at `fraction` (see the module docs).
pub fn n_held_out(n: usize, fraction: f64) -> usize {
    if n < 2 {
        0
    } else {
        ((n as f64 * fraction).round() as usize).clamp(1, n - 1)
    }
}

/// The items of one group to hold out: `n_held_out(n, fraction)` of its n distinct items, those with
/// the smallest keys drawn from `stream_of(seed, [level, group, item])`. Returns them sorted.
pub fn held_out(
    items: &[String],
    fraction: f64,
    seed: u64,
    level: &str,
    group: &str,
) -> Vec<String> {
    let unique: BTreeSet<&String> = items.iter().collect();
    let mut keyed: Vec<(u64, &String)> = unique
        .iter()
        .map(|&it| (stream_of(seed, &[&level, &group, it]).random::<u64>(), it))
        .collect();
    keyed.sort();
    let mut out: Vec<String> = keyed
        .into_iter()
        .take(n_held_out(unique.len(), fraction))
        .map(|(_, s)| s.clone())
        .collect();
    out.sort();
    out
}

/// The key of a modulus in split streams and messages: the shortest round-trip exponent form
/// (`5e5`, `1.5e4`).
pub fn modulus_key(e: f64) -> String {
    format!("{e:e}")
}

/// What a row is keyed by for the splits.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitItem {
    pub object_id: String,
    pub category: String,
    pub grasp_id: u32,
    pub youngs_modulus: f64,
}

/// The three split columns of one row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowSplits {
    pub grasp: Split,
    pub modulus: Split,
    pub object: Split,
}

/// The held-out sets of all three levels.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Splits {
    /// object id → its test grasp ids.
    pub test_grasps: BTreeMap<String, BTreeSet<u32>>,
    /// Test moduli, as [`modulus_key`] strings.
    pub test_moduli: BTreeSet<String>,
    pub test_objects: BTreeSet<String>,
    /// Whether `test_objects` came from an explicit list rather than the per-category draw.
    pub objects_given: bool,
    /// Item counts per level: (train, test).
    pub grasps_count: (usize, usize),
    pub moduli_count: (usize, usize),
    pub objects_count: (usize, usize),
}

impl Splits {
    /// Draws the splits over `items` (one per kept row; repeated keys are fine). With
    /// `test_objects`, those objects are the object-level test set instead of the draw.
    pub fn draw(items: &[SplitItem], seed: u64, test_objects: Option<&[String]>) -> Splits {
        let mut grasps: BTreeMap<&str, BTreeSet<u32>> = BTreeMap::new();
        let mut moduli: BTreeSet<String> = BTreeSet::new();
        let mut categories: BTreeMap<&str, BTreeSet<&str>> = BTreeMap::new();
        for it in items {
            grasps.entry(&it.object_id).or_default().insert(it.grasp_id);
            moduli.insert(modulus_key(it.youngs_modulus));
            categories
                .entry(&it.category)
                .or_default()
                .insert(&it.object_id);
        }
        let mut s = Splits::default();
        let mut n_grasps = 0;
        for (obj, ids) in &grasps {
            let keys: Vec<String> = ids.iter().map(|g| g.to_string()).collect();
            n_grasps += keys.len();
            let test: BTreeSet<u32> =
                held_out(&keys, GRASP_TEST_FRACTION, seed, "split_grasp", obj)
                    .iter()
                    .map(|k| k.parse().expect("u32 key"))
                    .collect();
            if !test.is_empty() {
                s.test_grasps.insert(obj.to_string(), test);
            }
        }
        let n_test_grasps: usize = s.test_grasps.values().map(|t| t.len()).sum();
        s.grasps_count = (n_grasps - n_test_grasps, n_test_grasps);

        let moduli: Vec<String> = moduli.into_iter().collect();
        s.test_moduli = held_out(&moduli, MODULUS_TEST_FRACTION, seed, "split_modulus", "")
            .into_iter()
            .collect();
        s.moduli_count = (moduli.len() - s.test_moduli.len(), s.test_moduli.len());

        let n_objects: usize = categories.values().map(|o| o.len()).sum();
        match test_objects {
            Some(list) => {
                s.objects_given = true;
                s.test_objects = list.iter().cloned().collect();
                let present = categories
                    .values()
                    .flatten()
                    .filter(|o| s.test_objects.contains(**o))
                    .count();
                s.objects_count = (n_objects - present, present);
            }
            None => {
                for (cat, objs) in &categories {
                    let objs: Vec<String> = objs.iter().map(|o| o.to_string()).collect();
                    s.test_objects.extend(held_out(
                        &objs,
                        OBJECT_TEST_FRACTION,
                        seed,
                        "split_object",
                        cat,
                    ));
                }
                s.objects_count = (n_objects - s.test_objects.len(), s.test_objects.len());
            }
        }
        s
    }

    /// The split columns of the row of (object, grasp, modulus).
    pub fn of(&self, object_id: &str, grasp_id: u32, youngs_modulus: f64) -> RowSplits {
        RowSplits {
            grasp: Split::test_if(
                self.test_grasps
                    .get(object_id)
                    .is_some_and(|t| t.contains(&grasp_id)),
            ),
            modulus: Split::test_if(self.test_moduli.contains(&modulus_key(youngs_modulus))),
            object: Split::test_if(self.test_objects.contains(object_id)),
        }
    }
}

impl fmt::Display for Splits {
    /// `grasps 80/20, moduli 2/1 (test E 5e6), objects 5/1 (test: a)` (train/test items).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let list =
            |s: &BTreeSet<String>| s.iter().map(String::as_str).collect::<Vec<_>>().join(", ");
        write!(
            f,
            "grasps {}/{}, moduli {}/{} (test E: {}), objects {}/{} ({}test: {})",
            self.grasps_count.0,
            self.grasps_count.1,
            self.moduli_count.0,
            self.moduli_count.1,
            if self.test_moduli.is_empty() {
                "none".into()
            } else {
                list(&self.test_moduli)
            },
            self.objects_count.0,
            self.objects_count.1,
            if self.objects_given { "given, " } else { "" },
            if self.test_objects.is_empty() {
                "none".into()
            } else {
                list(&self.test_objects)
            },
        )
    }
}

/// Rows per (level, split): train/test row counts of the three columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SplitCounts {
    pub grasp: [usize; 2],
    pub modulus: [usize; 2],
    pub object: [usize; 2],
}

impl SplitCounts {
    pub fn add(&mut self, s: &RowSplits) {
        self.grasp[(s.grasp == Split::Test) as usize] += 1;
        self.modulus[(s.modulus == Split::Test) as usize] += 1;
        self.object[(s.object == Split::Test) as usize] += 1;
    }
}

impl fmt::Display for SplitCounts {
    /// `grasp 80/20, modulus 70/30, object 83/17` (train/test rows).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "grasp {}/{}, modulus {}/{}, object {}/{}",
            self.grasp[0],
            self.grasp[1],
            self.modulus[0],
            self.modulus[1],
            self.object[0],
            self.object[1]
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn items() -> Vec<SplitItem> {
        let mut v = Vec::new();
        for (cat, n_obj) in [("cuboid", 6), ("cylinder", 12), ("annulus", 3), ("scan", 1)] {
            for o in 0..n_obj {
                for g in 0..10u32 {
                    for e in [5e4, 5e5, 5e6] {
                        v.push(SplitItem {
                            object_id: format!("{cat}-{o}"),
                            category: cat.into(),
                            grasp_id: g,
                            youngs_modulus: e,
                        });
                    }
                }
            }
        }
        v
    }

    #[test]
    fn held_out_sizes_follow_the_rule() {
        assert_eq!(
            [0, 1, 2, 3, 5, 10, 100].map(|n| n_held_out(n, 0.2)),
            [0, 0, 1, 1, 1, 2, 20]
        );
        assert_eq!(
            [1, 2, 3, 7, 10].map(|n| n_held_out(n, 0.3)),
            [0, 1, 1, 2, 3]
        );
        assert_eq!(
            [1, 2, 3, 6, 12, 13].map(|n| n_held_out(n, 1.0 / 6.0)),
            [0, 1, 1, 1, 2, 2]
        );
    }

    #[test]
    fn splits_are_reproducible_order_free_and_seeded() {
        let it = items();
        let a = Splits::draw(&it, 7, None);
        let mut rev = it.clone();
        rev.reverse();
        assert_eq!(
            Splits::draw(&rev, 7, None),
            a,
            "input order does not matter"
        );
        assert_ne!(Splits::draw(&it, 8, None), a, "the seed matters");
        // sizes: 2 of 10 grasps per object, 1 of 3 moduli, 1 + 2 + 1 + 0 objects
        assert!(a.test_grasps.values().all(|t| t.len() == 2));
        assert_eq!(a.test_grasps.len(), 22);
        assert_eq!(a.test_moduli.len(), 1);
        assert_eq!(a.objects_count, (22 - 4, 4));
        for cat in ["cuboid", "annulus"] {
            assert_eq!(
                a.test_objects.iter().filter(|o| o.starts_with(cat)).count(),
                1,
                "{cat}"
            );
        }
        assert_eq!(
            a.test_objects
                .iter()
                .filter(|o| o.starts_with("cylinder"))
                .count(),
            2
        );
        assert!(
            !a.test_objects.contains("scan-0"),
            "a lone object stays in training"
        );
    }

    #[test]
    fn train_and_test_are_disjoint_and_cover_every_row() {
        let it = items();
        let s = Splits::draw(&it, 1, None);
        let mut counts = SplitCounts::default();
        for i in &it {
            let r = s.of(&i.object_id, i.grasp_id, i.youngs_modulus);
            counts.add(&r);
            // each level's test membership is a function of that level's key only
            assert_eq!(
                r.modulus == Split::Test,
                s.test_moduli.contains(&modulus_key(i.youngs_modulus))
            );
            assert_eq!(
                r.object == Split::Test,
                s.test_objects.contains(&i.object_id)
            );
        }
        assert_eq!(counts.grasp, [it.len() * 8 / 10, it.len() * 2 / 10]);
        assert_eq!(counts.modulus, [it.len() * 2 / 3, it.len() / 3]);
        assert_eq!(counts.object[0] + counts.object[1], it.len());
        assert_eq!(counts.object[1], 4 * 30);
    }

    #[test]
    fn explicit_test_objects_replace_the_draw() {
        let it = items();
        let given = vec!["scan-0".to_string(), "cuboid-3".to_string()];
        let s = Splits::draw(&it, 1, Some(&given));
        assert!(s.objects_given);
        assert_eq!(s.test_objects, given.iter().cloned().collect());
        assert_eq!(s.objects_count, (20, 2));
        assert_eq!(s.of("scan-0", 0, 5e5).object, Split::Test);
        assert_eq!(s.of("cuboid-0", 0, 5e5).object, Split::Train);
        // the other levels are unchanged by the override
        let d = Splits::draw(&it, 1, None);
        assert_eq!(
            (s.test_grasps.clone(), s.test_moduli.clone()),
            (d.test_grasps, d.test_moduli)
        );
        assert!(
            s.to_string().contains("given, test: cuboid-3, scan-0"),
            "{s}"
        );
    }

    #[test]
    fn modulus_keys_round_trip() {
        for e in [5e5, 1.5e4, 1e7, 123456.789] {
            assert_eq!(modulus_key(e).parse::<f64>().unwrap(), e);
        }
        assert_eq!(modulus_key(5e5), "5e5");
    }
}
