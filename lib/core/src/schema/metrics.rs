//! `metrics`: long-format scores (written by `evaluate`).

use arrow_array::RecordBatch;
use arrow_schema::DataType::{Float64, UInt32, Utf8};

use super::access::{self, AccessError};
use super::{TableSpec, build, col};

pub fn spec() -> TableSpec {
    TableSpec {
        name: "metrics",
        doc: "One row per (split, group, metric): long format, ready for a pivot in Polars or DuckDB. Written by `evaluate`.",
        columns: vec![
            col(
                "split",
                Utf8,
                "-",
                "generalisation level / split column the predictions were scored on (e.g. `split_grasp`)",
            ),
            col("group", Utf8, "-", "object id, or `all`"),
            col(
                "metric",
                Utf8,
                "-",
                "metric name (`kendall_tau_stress`, `mae_deformation_mm`, `chamfer_mm`, …)",
            ),
            col(
                "value",
                Float64,
                "metric's own",
                "the score (NaN where undefined, e.g. τ of a constant ranking)",
            ),
            col(
                "n",
                UInt32,
                "-",
                "how many samples or groups the value is computed over",
            ),
        ],
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct MetricRow {
    pub split: String,
    pub group: String,
    pub metric: String,
    pub value: f64,
    pub n: u32,
}

pub fn to_batch(rows: &[MetricRow]) -> RecordBatch {
    RecordBatch::try_new(
        spec().schema(),
        vec![
            build::strings(&rows.iter().map(|r| r.split.as_str()).collect::<Vec<_>>()),
            build::strings(&rows.iter().map(|r| r.group.as_str()).collect::<Vec<_>>()),
            build::strings(&rows.iter().map(|r| r.metric.as_str()).collect::<Vec<_>>()),
            build::f64s(&rows.iter().map(|r| r.value).collect::<Vec<_>>()),
            build::u32s(&rows.iter().map(|r| r.n).collect::<Vec<_>>()),
        ],
    )
    .expect("metrics columns match the metrics schema")
}

pub fn from_batch(b: &RecordBatch) -> Result<Vec<MetricRow>, AccessError> {
    let split = access::strings(b, "split")?;
    let group = access::strings(b, "group")?;
    let metric = access::strings(b, "metric")?;
    let value = access::f64s(b, "value")?;
    let n = access::u32s(b, "n")?;
    Ok((0..split.len())
        .map(|i| MetricRow {
            split: split[i].clone(),
            group: group[i].clone(),
            metric: metric[i].clone(),
            value: value[i],
            n: n[i],
        })
        .collect())
}
