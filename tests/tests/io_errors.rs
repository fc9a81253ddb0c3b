//! Bad input files get a one-line error naming the file and the column, exit status 2, and no
//! output file — for every stage that reads a table.

mod common;

use std::sync::Arc;

use arrow_array::builder::{Int64Builder, ListBuilder};
use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{Field, Schema};
use common::Workdir;
use defgrasp_core::io::{Location, write_table};
use defgrasp_core::schema::objects::{self, ObjectRow};

fn tiny_object() -> ObjectRow {
    // one tet: enough rows and columns for the schema check
    ObjectRow {
        object_id: "tet".into(),
        category: "cuboid".into(),
        params: "{}".into(),
        vertices: vec![
            [0.0, 0.0, 0.0],
            [0.01, 0.0, 0.0],
            [0.0, 0.01, 0.0],
            [0.0, 0.0, 0.01],
        ],
        tets: vec![[0, 1, 2, 3]],
        surface_faces: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        is_surface: vec![true; 4],
        volume: 1e-6 / 6.0,
        min_dihedral_deg: 54.7,
        max_dihedral_deg: 90.0,
        volume_error: 0.0,
        hausdorff: 0.0,
        edge_length: 0.01,
    }
}

/// The objects table with `tets` rewritten as List<Int64>.
fn wrong_type_objects(w: &Workdir) -> String {
    let good = objects::to_batch(&[tiny_object()]);
    let mut b = ListBuilder::new(Int64Builder::new());
    b.values().append_slice(&[0, 1, 2, 3]);
    b.append(true);
    let tets: ArrayRef = Arc::new(b.finish());
    let mut fields: Vec<Field> = good
        .schema()
        .fields()
        .iter()
        .map(|f| f.as_ref().clone())
        .collect();
    let mut cols: Vec<ArrayRef> = good.columns().to_vec();
    let i = fields.iter().position(|f| f.name() == "tets").unwrap();
    fields[i] = Field::new("tets", tets.data_type().clone(), false);
    cols[i] = tets;
    let bad = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap();
    let path = "wrong.parquet";
    write_table(&Location::Path(w.path(path)), &bad).unwrap();
    path.into()
}

fn truncated_objects(w: &Workdir) -> String {
    let p = w.path("good.parquet");
    write_table(
        &Location::Path(p.clone()),
        &objects::to_batch(&vec![tiny_object(); 200]),
    )
    .unwrap();
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(w.path("truncated.parquet"), &bytes[..bytes.len() * 2 / 3]).unwrap();
    std::fs::remove_file(p).unwrap();
    "truncated.parquet".into()
}

fn check(stage: &str, args_before: &[&str], file: &str, expect: &[&str]) -> Vec<String> {
    let w = Workdir::new();
    let input = match file {
        "wrong" => wrong_type_objects(&w),
        "truncated" => truncated_objects(&w),
        _ => {
            std::fs::write(w.path("empty.parquet"), b"").unwrap();
            "empty.parquet".into()
        }
    };
    let mut args: Vec<&str> = args_before.to_vec();
    args.push(&input);
    args.extend(["-o", "out.parquet"]);
    let run = w.run(stage, &args).status(2);
    let err = run.stderr();
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(
        lines.len(),
        1,
        "{stage}: expected one error line, got:\n{err}"
    );
    assert!(
        lines[0].starts_with(&format!("{stage}: error: ")),
        "{stage}: {err}"
    );
    assert!(
        lines[0].contains(&input),
        "{stage}: error does not name the file: {err}"
    );
    for e in expect {
        assert!(lines[0].contains(e), "{stage}: error lacks {e:?}: {err}");
    }
    assert!(
        !w.files().iter().any(|f| f.contains("out.parquet")),
        "{stage} left an output file: {:?}",
        w.files()
    );
    lines.iter().map(|s| s.to_string()).collect()
}

#[test]
fn objects_readers_reject_bad_files() {
    let (stage, args) = ("antipodal", ["-i"]);
    check(
        stage,
        &args,
        "wrong",
        &["column 'tets' is List<Int64>, expected List<FixedSizeList<UInt32, 4>>"],
    );
    check(stage, &args, "truncated", &["truncated"]);
    check(stage, &args, "empty", &["empty"]);
}
