//! The tables that flow between stages, as Arrow schemas in code (one file per table).
//!
//! Each table module exposes a [`TableSpec`] (`objects::SPEC`-style functions), typed rows and the
//! conversions between rows and Arrow [`RecordBatch`]es. Every reader calls [`TableSpec::check`]
//! first, so a wrong file fails with the first missing or mistyped column named, for example
//! `column 'tets' is List<Int64>, expected List<FixedSizeList<UInt32, 4>>`.
//!
//! Type comparison is structural: names and nullability of list children are ignored, so tables
//! written by Polars (`element`) or pyarrow (`item`) are accepted as long as the shapes agree.

pub mod access;
pub mod build;
pub mod graphs;
pub mod grasps;
pub mod keys;
pub mod metrics;
pub mod objects;
pub mod preds;
pub mod refined;
pub mod sims;

use std::fmt;
use std::sync::Arc;

/// The `status` of a row that was processed (a grasp found, a ramp substep converged); any other
/// value says why not.
pub const STATUS_OK: &str = "ok";

use arrow_schema::{DataType, Field, Schema, SchemaRef};

/// One column of a table: its name, Arrow type, unit and meaning (the meaning feeds `schemas/`).
#[derive(Debug, Clone)]
pub struct ColumnSpec {
    pub name: &'static str,
    pub data_type: DataType,
    pub nullable: bool,
    /// SI unit, or `-` for dimensionless / categorical values.
    pub unit: &'static str,
    pub doc: &'static str,
}

/// A table: its name, a one-paragraph description and its columns in order.
#[derive(Debug, Clone)]
pub struct TableSpec {
    pub name: &'static str,
    pub doc: &'static str,
    pub columns: Vec<ColumnSpec>,
}

/// The first disagreement between a table's expected schema and a file's schema.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SchemaError {
    #[error("missing column '{column}' (a '{table}' table needs: {expected})")]
    Missing {
        table: &'static str,
        column: &'static str,
        expected: String,
    },
    #[error("column '{column}' is {found}, expected {expected}")]
    WrongType {
        column: &'static str,
        found: String,
        expected: String,
    },
}

impl TableSpec {
    /// The Arrow schema this table is written with.
    pub fn schema(&self) -> SchemaRef {
        Arc::new(Schema::new(
            self.columns
                .iter()
                .map(|c| Field::new(c.name, c.data_type.clone(), c.nullable))
                .collect::<Vec<_>>(),
        ))
    }

    pub fn column(&self, name: &str) -> Option<&ColumnSpec> {
        self.columns.iter().find(|c| c.name == name)
    }

    /// Checks that `schema` has every column of this table with a structurally equal type.
    /// Extra columns are allowed (they are carried along by stages that pass rows through).
    pub fn check(&self, schema: &Schema) -> Result<(), SchemaError> {
        for col in &self.columns {
            match schema.field_with_name(col.name) {
                Err(_) => {
                    return Err(SchemaError::Missing {
                        table: self.name,
                        column: col.name,
                        expected: self
                            .columns
                            .iter()
                            .map(|c| c.name)
                            .collect::<Vec<_>>()
                            .join(", "),
                    });
                }
                Ok(field) => {
                    if !same_shape(field.data_type(), &col.data_type) {
                        return Err(SchemaError::WrongType {
                            column: col.name,
                            found: TypeName(field.data_type()).to_string(),
                            expected: TypeName(&col.data_type).to_string(),
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

/// Structural type equality: list children compared by type only (not name or nullability);
/// `List` and `LargeList` are treated as the same logical type, as are `Utf8` and `LargeUtf8`/`Utf8View`.
pub fn same_shape(a: &DataType, b: &DataType) -> bool {
    use DataType::*;
    match (a, b) {
        (List(x) | LargeList(x), List(y) | LargeList(y)) => {
            same_shape(x.data_type(), y.data_type())
        }
        (FixedSizeList(x, n), FixedSizeList(y, m)) => {
            n == m && same_shape(x.data_type(), y.data_type())
        }
        (Utf8 | LargeUtf8 | Utf8View, Utf8 | LargeUtf8 | Utf8View) => true,
        _ => a == b,
    }
}

/// Displays an Arrow type the way users read it in errors: `List<FixedSizeList<UInt32, 4>>`.
pub struct TypeName<'a>(pub &'a DataType);

impl fmt::Display for TypeName<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use DataType::*;
        match self.0 {
            List(x) => write!(f, "List<{}>", TypeName(x.data_type())),
            LargeList(x) => write!(f, "LargeList<{}>", TypeName(x.data_type())),
            FixedSizeList(x, n) => write!(f, "FixedSizeList<{}, {n}>", TypeName(x.data_type())),
            other => write!(f, "{other:?}"),
        }
    }
}

/// `List<T>` with the conventional child field (`item`, nullable), as arrow-rs builders produce.
pub fn list_of(dt: DataType) -> DataType {
    DataType::List(Arc::new(Field::new_list_field(dt, true)))
}

/// `FixedSizeList<T, n>` with the conventional child field.
pub fn fixed_of(dt: DataType, n: i32) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new_list_field(dt, true)), n)
}

/// Shorthand used by the table modules.
pub(crate) fn col(
    name: &'static str,
    data_type: DataType,
    unit: &'static str,
    doc: &'static str,
) -> ColumnSpec {
    ColumnSpec {
        name,
        data_type,
        nullable: false,
        unit,
        doc,
    }
}

/// Every table of the pipeline, in pipeline order (used to generate `schemas/`).
pub fn all_tables() -> Vec<TableSpec> {
    vec![
        objects::spec(),
        grasps::spec(),
        sims::spec(),
        graphs::spec(),
        preds::spec(),
        metrics::spec(),
        refined::spec(),
    ]
}

/// Markdown documentation of one table, as written to `schemas/<table>.md`.
pub fn to_markdown(spec: &TableSpec) -> String {
    let mut s = format!(
        "# `{}`\n\n{}\n\n| column | Arrow type | unit | meaning |\n|---|---|---|---|\n",
        spec.name, spec.doc
    );
    for c in &spec.columns {
        s.push_str(&format!(
            "| `{}` | `{}` | {} | {} |\n",
            c.name,
            TypeName(&c.data_type),
            c.unit,
            c.doc
        ));
    }
    s.push_str("\nGenerated from `lib/core/src/schema/` by `make schemas`; do not edit by hand.\n");
    s
}

/// JSON description of one table, as written to `schemas/<table>.json`.
pub fn to_json(spec: &TableSpec) -> serde_json::Value {
    serde_json::json!({
        "table": spec.name,
        "doc": spec.doc,
        "columns": spec.columns.iter().map(|c| serde_json::json!({
            "name": c.name,
            "type": TypeName(&c.data_type).to_string(),
            "nullable": c.nullable,
            "unit": c.unit,
            "doc": c.doc,
        })).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrong_type_names_column_and_both_types() {
        let spec = objects::spec();
        let mut fields: Vec<Field> = spec
            .schema()
            .fields()
            .iter()
            .map(|f| f.as_ref().clone())
            .collect();
        let i = fields.iter().position(|f| f.name() == "tets").unwrap();
        fields[i] = Field::new("tets", list_of(DataType::Int64), false);
        let err = spec.check(&Schema::new(fields)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "column 'tets' is List<Int64>, expected List<FixedSizeList<UInt32, 4>>"
        );
    }

    #[test]
    fn missing_column_is_named() {
        let spec = grasps::spec();
        let fields: Vec<Field> = spec
            .schema()
            .fields()
            .iter()
            .filter(|f| f.name() != "pose")
            .map(|f| f.as_ref().clone())
            .collect();
        let err = spec.check(&Schema::new(fields)).unwrap_err();
        assert!(
            err.to_string().starts_with("missing column 'pose'"),
            "{err}"
        );
    }

    #[test]
    fn child_names_and_large_lists_are_accepted() {
        let polars_style = DataType::LargeList(Arc::new(Field::new(
            "element",
            DataType::FixedSizeList(Arc::new(Field::new("element", DataType::UInt32, false)), 4),
            false,
        )));
        assert!(same_shape(
            &polars_style,
            &list_of(fixed_of(DataType::UInt32, 4))
        ));
        assert!(!same_shape(
            &list_of(fixed_of(DataType::UInt32, 3)),
            &list_of(fixed_of(DataType::UInt32, 4))
        ));
    }

    #[test]
    fn every_table_has_unique_documented_columns() {
        for t in all_tables() {
            let mut names: Vec<_> = t.columns.iter().map(|c| c.name).collect();
            names.sort();
            names.dedup();
            assert_eq!(
                names.len(),
                t.columns.len(),
                "duplicate column in {}",
                t.name
            );
            assert!(
                t.columns.iter().all(|c| !c.doc.is_empty()),
                "undocumented column in {}",
                t.name
            );
        }
    }
}
