//! Synthetic `graphs` rows for tests and benchmarks: a lattice box (see [`crate::lattice`]),
//! squeezed along its y axis by the project's two Franka pad meshes (`defgrasp_grasp::gripper`),
//! with smooth analytic targets that grow with the force. The targets are not physics; they give
//! the network something learnable of the right shape.

use defgrasp_core::schema::graphs::{GraphRow, NODE_GRIPPER, NODE_INTERIOR, NODE_SURFACE};
use defgrasp_grasp::gripper;

/// A box object and its grasps.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxSpec {
    /// Grid vertices along x, y, z (each ≥ 2).
    pub n: [usize; 3],
    /// Edge lengths (m); the y extent must fit the gripper (≤ 0.08 m).
    pub size: [f64; 3],
    /// Young's modulus (Pa).
    pub modulus: f64,
    /// Substeps per row; forces ramp linearly up to `max_force` (N).
    pub substeps: usize,
    pub max_force: f64,
    /// Pad surface-mesh vertex spacing (m).
    pub pad_spacing: f64,
    /// Contact-edge radius (m).
    pub contact_radius: f64,
}

impl Default for BoxSpec {
    /// 5 × 4 × 5 = 100 vertices in 5 × 3 × 5 cm, E = 5e5 Pa, 4 substeps to 15 N, coarse pads.
    fn default() -> Self {
        BoxSpec {
            n: [5, 4, 5],
            size: [0.05, 0.03, 0.05],
            modulus: 5e5,
            substeps: 4,
            max_force: 15.0,
            pad_spacing: 0.006,
            contact_radius: 0.005,
        }
    }
}

impl BoxSpec {
    /// A box of about `vertices` grid vertices, 6 × 4 × 6 cm, with the default pad mesh (2.5 mm).
    pub fn with_vertices(vertices: usize) -> Self {
        let s = (vertices as f64 / (1.0 * 0.666 * 1.0)).cbrt();
        let n = [
            s.round() as usize,
            (0.666 * s).round() as usize,
            s.round() as usize,
        ]
        .map(|v| v.max(2));
        BoxSpec {
            n,
            size: [0.06, 0.04, 0.06],
            pad_spacing: gripper::PAD_MESH_SPACING,
            substeps: 50,
            ..BoxSpec::default()
        }
    }
    pub fn n_vertices(&self) -> usize {
        self.n.iter().product()
    }
}

/// The lattice box's nodes (positions, surface or interior) and its undirected tet edges.
fn box_mesh(spec: &BoxSpec) -> (Vec<[f64; 3]>, Vec<u8>, Vec<[u32; 2]>) {
    let o = crate::lattice::box_object("box", spec.size, spec.n);
    let ty = o
        .is_surface
        .iter()
        .map(|&s| if s { NODE_SURFACE } else { NODE_INTERIOR })
        .collect();
    let mut edges = std::collections::BTreeSet::new();
    for t in &o.tets {
        for a in 0..4 {
            for b in a + 1..4 {
                edges.insert([t[a].min(t[b]), t[a].max(t[b])]);
            }
        }
    }
    (o.vertices, ty, edges.into_iter().collect())
}

/// The hand pose of grasp `k`: closing along the box's y axis, rotated about it and shifted in
/// x and z by amounts drawn from `k`.
fn grasp_pose(spec: &BoxSpec, k: u32) -> [f64; 16] {
    use defgrasp_core::rng::RngExt;
    let mut rng = defgrasp_core::rng::stream(k as u64, "synthetic-grasp");
    let th: f64 = if k == 0 {
        0.0
    } else {
        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI)
    };
    let dx: f64 = if k == 0 {
        0.0
    } else {
        rng.random_range(-0.3..0.3) * spec.size[0]
    };
    let dz: f64 = if k == 0 {
        0.0
    } else {
        rng.random_range(-0.3..0.3) * spec.size[2]
    };
    let zc = gripper::PAD_BASE_Z + gripper::PAD_LENGTH / 2.0;
    let (c, s) = (th.cos(), th.sin());
    // R = rotation about y; pad centre (0, 0, zc) in the hand frame lands on (dx, 0, dz)
    let r = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
    let o = [dx - r[0][2] * zc, 0.0, dz - r[2][2] * zc];
    [
        r[0][0], r[0][1], r[0][2], o[0], r[1][0], r[1][1], r[1][2], o[1], r[2][0], r[2][1],
        r[2][2], o[2], 0.0, 0.0, 0.0, 1.0,
    ]
}

/// Row `grasp_id` of the synthetic data set for `spec`.
pub fn box_graph(spec: &BoxSpec, grasp_id: u32) -> GraphRow {
    let (mut position, mut node_type, mut mesh_edges) = box_mesh(spec);
    let no = position.len();
    let mut direction = vec![[0.0f32; 3]; no];
    let pose_rm = grasp_pose(spec, grasp_id);
    let pose = gripper::Pose::from_row_major(&pose_rm);
    let pad = gripper::pad_surface_mesh(spec.pad_spacing);
    let q = gripper::PAD_INNER_OPEN - spec.size[1] / 2.0 + gripper::FIRST_CONTACT_SQUEEZE;
    for finger in 0..2 {
        let off = position.len() as u32;
        let d = gripper::closing_direction(&pose, finger);
        for v in gripper::place_pad(&pad, &pose, finger, q) {
            position.push([v.x, v.y, v.z]);
            node_type.push(NODE_GRIPPER);
            direction.push([d.x as f32, d.y as f32, d.z as f32]);
        }
        let mut tri_edges = std::collections::BTreeSet::new();
        for t in gripper::pad_triangles(&pad, finger) {
            for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
                tri_edges.insert([a.min(b) + off, a.max(b) + off]);
            }
        }
        mesh_edges.extend(tri_edges);
    }
    let r2 = spec.contact_radius * spec.contact_radius;
    let dist2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>();
    let mut contact_edges = Vec::new();
    for i in (0..no).filter(|&i| node_type[i] == NODE_SURFACE) {
        for j in no..position.len() {
            if dist2(&position[i], &position[j]) < r2 {
                contact_edges.push([i as u32, j as u32]);
            }
        }
    }
    // analytic targets: stress decays with the distance to the contacts, displacement squeezes y
    let contacts: Vec<[f64; 3]> = contact_edges
        .iter()
        .map(|e| position[e[1] as usize])
        .collect();
    let half_y = spec.size[1] / 2.0;
    let (mut stress, mut displacement, mut force, mut substep) = (vec![], vec![], vec![], vec![]);
    for s in 1..=spec.substeps {
        let f = spec.max_force * s as f64 / spec.substeps as f64;
        let mut st = Vec::with_capacity(no);
        let mut di = Vec::with_capacity(no);
        for p in &position[..no] {
            let d = contacts
                .iter()
                .map(|c| dist2(p, c))
                .fold(f64::INFINITY, f64::min)
                .sqrt();
            st.push((f * 2000.0 * (-d / 0.01).exp()) as f32);
            let dy = -p[1] / half_y * f / spec.modulus * 50.0;
            di.push([
                (0.2 * dy * p[0] / spec.size[0]) as f32,
                dy as f32,
                (0.1 * dy) as f32,
            ]);
        }
        stress.push(st);
        displacement.push(di);
        force.push(f);
        substep.push(s as u16);
    }
    let split = if grasp_id % 5 == 4 { "test" } else { "train" };
    GraphRow {
        object_id: format!("box-{}x{}x{}", spec.n[0], spec.n[1], spec.n[2]),
        category: "cuboid".into(),
        grasp_id,
        youngs_modulus: spec.modulus,
        poisson_ratio: 0.3,
        pose: pose_rm,
        finger_q: [q, q],
        n_object: no as u32,
        node_type,
        position,
        direction,
        mesh_edges,
        contact_edges,
        substep,
        force,
        stress,
        displacement,
        split_grasp: split.into(),
        split_modulus: "train".into(),
        split_object: "train".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_graph_is_well_formed() {
        let spec = BoxSpec::default();
        for k in 0..3 {
            let g = box_graph(&spec, k);
            assert_eq!(g.n_object as usize, spec.n_vertices());
            assert!(!g.contact_edges.is_empty(), "grasp {k} touches the box");
            assert!(
                g.contact_edges
                    .iter()
                    .all(|e| (e[0] as usize) < spec.n_vertices()
                        && e[1] as usize >= spec.n_vertices())
            );
            let b = defgrasp_core::schema::graphs::to_batch(std::slice::from_ref(&g));
            assert_eq!(defgrasp_core::schema::graphs::from_batch(&b).unwrap()[0], g);
        }
        assert!((BoxSpec::with_vertices(1000).n_vertices() as f64 - 1000.0).abs() < 150.0);
    }
}
