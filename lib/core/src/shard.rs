//! `--shard K/N`: deterministic slices of a row set for cluster job arrays.
//!
//! Row `i` (in input order) belongs to shard `i mod N`: round-robin spreads expensive rows (big
//! meshes, slow solves) evenly, and the N shards together cover each row exactly once.

use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The whole table (shard 0 of 1).
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    pub fn contains(&self, row: usize) -> bool {
        row % self.count == self.index
    }

    /// The rows of `0..n` in this shard, in order.
    pub fn rows(&self, n: usize) -> impl Iterator<Item = usize> + '_ {
        (self.index..n).step_by(self.count)
    }

    /// Keeps the items of this shard.
    pub fn select<T>(&self, items: Vec<T>) -> Vec<T> {
        items
            .into_iter()
            .enumerate()
            .filter(|(i, _)| self.contains(*i))
            .map(|(_, x)| x)
            .collect()
    }
}

impl Default for Shard {
    fn default() -> Self {
        Shard::ALL
    }
}

impl FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (k, n) = s
            .split_once('/')
            .ok_or_else(|| format!("shard '{s}' is not K/N (e.g. 0/4)"))?;
        let index: usize = k
            .trim()
            .parse()
            .map_err(|_| format!("shard index '{k}' is not a number"))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("shard count '{n}' is not a number"))?;
        if count == 0 || index >= count {
            return Err(format!("shard '{s}': need 0 <= K < N"));
        }
        Ok(Shard { index, count })
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_shards_cover_each_row_exactly_once() {
        for n in [0usize, 1, 2, 3, 10, 101] {
            let mut seen = vec![0u32; n];
            for k in 0..3 {
                let s: Shard = format!("{k}/3").parse().unwrap();
                for i in s.rows(n) {
                    seen[i] += 1;
                    assert!(s.contains(i));
                }
                assert_eq!(s.select((0..n).collect()), s.rows(n).collect::<Vec<_>>());
            }
            assert!(seen.iter().all(|&c| c == 1), "n = {n}: {seen:?}");
        }
    }

    #[test]
    fn bad_shards_are_refused() {
        for s in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(s.parse::<Shard>().is_err(), "{s}");
        }
        assert_eq!("2/5".parse::<Shard>().unwrap().to_string(), "2/5");
    }
}
