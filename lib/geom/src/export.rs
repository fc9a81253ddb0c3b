//! Mesh files for outside tools: VTU (VTK XML unstructured grid, ASCII; opens in ParaView and
//! meshio) with a per-vertex `is_surface` flag and any extra point fields, and Gmsh MSH 2.2
//! (ASCII; tets as elements of type 4 in physical group 1, boundary triangles of type 2 in
//! physical group 2).

use std::fmt::Write as _;

use std::path::Path;

use defgrasp_core::schema::objects::ObjectRow;

/// Values attached to every vertex of an exported mesh.
#[derive(Debug, Clone, PartialEq)]
pub enum PointField {
    /// One value per vertex (e.g. von Mises stress, Pa).
    Scalar(Vec<f64>),
    /// One 3-vector per vertex (e.g. displacement, m).
    Vector(Vec<[f64; 3]>),
}

impl PointField {
    fn len(&self) -> usize {
        match self {
            PointField::Scalar(v) => v.len(),
            PointField::Vector(v) => v.len(),
        }
    }
}

fn write_atomic(path: &Path, text: &str) -> std::io::Result<()> {
    defgrasp_core::atomic::write_atomically(path, |p| std::fs::write(p, text), |e| e)
}

/// The VTU document for one object with extra point fields.
pub fn vtu_string(row: &ObjectRow, fields: &[(&str, PointField)]) -> Result<String, String> {
    let nv = row.vertices.len();
    for (name, f) in fields {
        if f.len() != nv {
            return Err(format!(
                "field '{name}' has {} values for {nv} vertices",
                f.len()
            ));
        }
    }
    let mut s = String::with_capacity(64 * (nv + row.tets.len()));
    s.push_str("<?xml version=\"1.0\"?>\n<VTKFile type=\"UnstructuredGrid\" version=\"0.1\" byte_order=\"LittleEndian\">\n<UnstructuredGrid>\n");
    let _ = writeln!(
        s,
        "<Piece NumberOfPoints=\"{nv}\" NumberOfCells=\"{}\">",
        row.tets.len()
    );
    s.push_str(
        "<Points>\n<DataArray type=\"Float64\" NumberOfComponents=\"3\" format=\"ascii\">\n",
    );
    for p in &row.vertices {
        let _ = writeln!(s, "{:e} {:e} {:e}", p[0], p[1], p[2]);
    }
    s.push_str("</DataArray>\n</Points>\n<Cells>\n<DataArray type=\"Int64\" Name=\"connectivity\" format=\"ascii\">\n");
    for t in &row.tets {
        let _ = writeln!(s, "{} {} {} {}", t[0], t[1], t[2], t[3]);
    }
    s.push_str("</DataArray>\n<DataArray type=\"Int64\" Name=\"offsets\" format=\"ascii\">\n");
    for i in 0..row.tets.len() {
        let _ = writeln!(s, "{}", 4 * (i + 1));
    }
    s.push_str("</DataArray>\n<DataArray type=\"UInt8\" Name=\"types\" format=\"ascii\">\n");
    for _ in 0..row.tets.len() {
        s.push_str("10\n");
    }
    s.push_str("</DataArray>\n</Cells>\n<PointData Scalars=\"is_surface\">\n<DataArray type=\"UInt8\" Name=\"is_surface\" format=\"ascii\">\n");
    for &b in &row.is_surface {
        s.push_str(if b { "1\n" } else { "0\n" });
    }
    s.push_str("</DataArray>\n");
    for (name, f) in fields {
        match f {
            PointField::Scalar(v) => {
                let _ = writeln!(
                    s,
                    "<DataArray type=\"Float64\" Name=\"{name}\" format=\"ascii\">"
                );
                for x in v {
                    let _ = writeln!(s, "{x:e}");
                }
            }
            PointField::Vector(v) => {
                let _ = writeln!(
                    s,
                    "<DataArray type=\"Float64\" Name=\"{name}\" NumberOfComponents=\"3\" format=\"ascii\">"
                );
                for x in v {
                    let _ = writeln!(s, "{:e} {:e} {:e}", x[0], x[1], x[2]);
                }
            }
        }
        s.push_str("</DataArray>\n");
    }
    s.push_str("</PointData>\n</Piece>\n</UnstructuredGrid>\n</VTKFile>\n");
    Ok(s)
}

/// Writes one object as VTU with extra named point fields (atomically).
pub fn write_vtu(
    path: &Path,
    row: &ObjectRow,
    fields: &[(&str, PointField)],
) -> std::io::Result<()> {
    let s = vtu_string(row, fields).map_err(std::io::Error::other)?;
    write_atomic(path, &s)
}

/// The Gmsh MSH 2.2 document for one object.
pub fn msh_string(row: &ObjectRow) -> String {
    let mut s = String::with_capacity(48 * (row.vertices.len() + row.tets.len()));
    s.push_str("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$PhysicalNames\n2\n2 2 \"surface\"\n3 1 \"solid\"\n$EndPhysicalNames\n$Nodes\n");
    let _ = writeln!(s, "{}", row.vertices.len());
    for (i, p) in row.vertices.iter().enumerate() {
        let _ = writeln!(s, "{} {:e} {:e} {:e}", i + 1, p[0], p[1], p[2]);
    }
    s.push_str("$EndNodes\n$Elements\n");
    let _ = writeln!(s, "{}", row.tets.len() + row.surface_faces.len());
    let mut id = 1;
    for t in &row.tets {
        let _ = writeln!(
            s,
            "{id} 4 2 1 1 {} {} {} {}",
            t[0] + 1,
            t[1] + 1,
            t[2] + 1,
            t[3] + 1
        );
        id += 1;
    }
    for f in &row.surface_faces {
        let _ = writeln!(s, "{id} 2 2 2 2 {} {} {}", f[0] + 1, f[1] + 1, f[2] + 1);
        id += 1;
    }
    s.push_str("$EndElements\n");
    s
}

/// Writes one object as Gmsh MSH 2.2 (atomically).
pub fn write_msh(path: &Path, row: &ObjectRow) -> std::io::Result<()> {
    write_atomic(path, &msh_string(row))
}

/// A file name for an object id (characters outside `[A-Za-z0-9._-]` become `_`).
pub fn file_stem(object_id: &str) -> String {
    object_id
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{MeshOptions, Shape, mesh_shape};

    #[test]
    fn vtu_carries_the_mesh_and_fields() {
        let row = mesh_shape(
            &Shape::sphere(0.02),
            &MeshOptions {
                target_vertices: 200,
                edge_length: None,
                ..Default::default()
            },
        )
        .unwrap();
        let n = row.vertices.len();
        let stress = PointField::Scalar((0..n).map(|i| i as f64).collect());
        let disp = PointField::Vector(row.vertices.clone());
        let s = vtu_string(&row, &[("stress", stress.clone()), ("displacement", disp)]).unwrap();
        assert!(s.contains(&format!("NumberOfPoints=\"{n}\"")));
        assert!(
            s.contains("Name=\"stress\"")
                && s.contains("Name=\"displacement\" NumberOfComponents=\"3\"")
        );
        assert_eq!(s.matches("<DataArray").count(), 1 + 3 + 1 + 2);
        assert_eq!(s.lines().filter(|l| *l == "10").count(), row.tets.len());
        assert!(vtu_string(&row, &[("short", PointField::Scalar(vec![1.0]))]).is_err());
        let dir = std::env::temp_dir().join(format!("defgrasp-geom-vtu-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        write_vtu(&dir.join("a.vtu"), &row, &[("stress", stress)]).unwrap();
        write_msh(&dir.join("a.msh"), &row).unwrap();
        let m = std::fs::read_to_string(dir.join("a.msh")).unwrap();
        assert!(m.contains(&format!("$Nodes\n{n}\n")));
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(file_stem("cup-r0.030/x y"), "cup-r0.030_x_y");
    }
}
