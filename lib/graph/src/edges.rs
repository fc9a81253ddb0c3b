//! Unique undirected mesh edges of tetrahedra and triangles.
//!
//! Every edge is stored once as `[i, j]` with `i < j`, and the list is sorted (by `i`, then `j`),
//! so two builds of the same mesh give the same list and a consumer that wants both directions
//! (message passing) doubles it itself.

/// The unique edges of a tetrahedral mesh, `(n_edges, 2)`, `i < j`, sorted.
pub fn tet_edges(tets: &[[u32; 4]]) -> Vec<[u32; 2]> {
    const PAIRS: [(usize, usize); 6] = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];
    unique(
        tets.iter()
            .flat_map(|t| PAIRS.iter().map(move |&(a, b)| (t[a], t[b]))),
        tets.len() * 6,
    )
}

/// The unique edges of a triangle mesh, shifted by `offset` (the index of the mesh's first
/// vertex in the graph), `(n_edges, 2)`, `i < j`, sorted.
pub fn triangle_edges(triangles: &[[u32; 3]], offset: u32) -> Vec<[u32; 2]> {
    const PAIRS: [(usize, usize); 3] = [(0, 1), (1, 2), (2, 0)];
    unique(
        triangles.iter().flat_map(|t| {
            PAIRS
                .iter()
                .map(move |&(a, b)| (t[a] + offset, t[b] + offset))
        }),
        triangles.len() * 3,
    )
}

/// Sorts and deduplicates edges as packed `u64` keys (one radix-friendly sort, no hashing).
/// Degenerate pairs (`i == i`) are dropped.
fn unique(pairs: impl Iterator<Item = (u32, u32)>, capacity: usize) -> Vec<[u32; 2]> {
    let mut keys: Vec<u64> = Vec::with_capacity(capacity);
    keys.extend(pairs.filter(|(a, b)| a != b).map(|(a, b)| {
        let (i, j) = if a < b { (a, b) } else { (b, a) };
        ((i as u64) << 32) | j as u64
    }));
    keys.sort_unstable();
    keys.dedup();
    keys.into_iter()
        .map(|k| [(k >> 32) as u32, k as u32])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_tets_sharing_a_face_have_nine_edges() {
        let e = tet_edges(&[[0, 1, 2, 3], [1, 2, 3, 4]]);
        assert_eq!(
            e,
            vec![
                [0, 1],
                [0, 2],
                [0, 3],
                [1, 2],
                [1, 3],
                [1, 4],
                [2, 3],
                [2, 4],
                [3, 4]
            ]
        );
    }

    #[test]
    fn triangle_edges_are_unique_shifted_and_orientation_free() {
        // a quad split into two triangles with opposite windings: 5 edges
        let e = triangle_edges(&[[0, 1, 2], [0, 3, 2]], 10);
        assert_eq!(e, vec![[10, 11], [10, 12], [10, 13], [11, 12], [12, 13]]);
        assert!(triangle_edges(&[], 3).is_empty());
    }

    #[test]
    fn edge_count_of_a_closed_surface_follows_euler() {
        // octahedron: V − E + F = 2 with V = 6, F = 8, so E = 12
        let f = [
            [0, 2, 4],
            [2, 1, 4],
            [1, 3, 4],
            [3, 0, 4],
            [2, 0, 5],
            [1, 2, 5],
            [3, 1, 5],
            [0, 3, 5],
        ];
        assert_eq!(triangle_edges(&f, 0).len(), 12);
    }
}
