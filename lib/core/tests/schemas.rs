//! `schemas/` is generated from the table specs in code; this test fails when it is stale.
//! Regenerate with `make schemas` (sets DEFGRASP_UPDATE_SCHEMAS=1).

use std::path::PathBuf;

use defgrasp_core::schema::{self, TableSpec};

fn schemas_dir() -> PathBuf {
    manifest_dir().join("../../schemas")
}

fn index(tables: &[TableSpec]) -> String {
    let mut s = String::from(
        "# Tables\n\nThe Arrow schemas that flow between the stages, generated from `lib/core/src/schema/` by `make schemas`.\n\
         Every reader checks a file against these and names the first missing or mistyped column.\n\
         List children are compared by type only, so Polars (`element`) and pyarrow (`item`) files read the same.\n\n\
         | table | written by | columns |\n|---|---|---|\n",
    );
    for t in tables {
        s.push_str(&format!(
            "| [`{0}`]({0}.md) | {1} | {2} |\n",
            t.name,
            writer(t.name),
            t.columns.len()
        ));
    }
    s
}

fn writer(table: &str) -> &'static str {
    match table {
        "objects" => "`meshgen`",
        "grasps" => "`antipodal`, `refine`",
        "sims" => "`femsim`",
        "graphs" => "`graphify`",
        "preds" => "`predict`",
        "metrics" => "`evaluate`",
        "refined" => "`refine`",
        _ => "",
    }
}

#[test]
fn schema_docs_are_up_to_date() {
    let dir = schemas_dir();
    let tables = schema::all_tables();
    let mut files: Vec<(PathBuf, String)> = vec![(dir.join("README.md"), index(&tables))];
    for t in &tables {
        files.push((dir.join(format!("{}.md", t.name)), schema::to_markdown(t)));
        files.push((
            dir.join(format!("{}.json", t.name)),
            serde_json::to_string_pretty(&schema::to_json(t)).unwrap() + "\n",
        ));
    }
    if std::env::var_os("DEFGRASP_UPDATE_SCHEMAS").is_some() {
        std::fs::create_dir_all(&dir).unwrap();
        for (p, s) in &files {
            std::fs::write(p, s).unwrap();
        }
        return;
    }
    let stale: Vec<String> = files
        .iter()
        .filter(|(p, s)| std::fs::read_to_string(p).ok().as_deref() != Some(s.as_str()))
        .map(|(p, _)| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert!(
        stale.is_empty(),
        "schemas/ is stale ({}); run `make schemas`",
        stale.join(", ")
    );
}

/// This package's directory: cargo's run-time `CARGO_MANIFEST_DIR` (it sets it for tests and
/// benches), else the compile-time one. A test binary reused from a checkout at another path
/// keeps that path in its compile-time value.
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}
