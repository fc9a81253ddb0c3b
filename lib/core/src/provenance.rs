//! Provenance stored in every output file's metadata: which stage and version wrote it, with
//! which seed and command line, from which inputs (their paths and the tables they held).
//!
//! Keys (schema metadata in Arrow IPC, and also key-value metadata in Parquet, so
//! `pyarrow.parquet.read_metadata(path).metadata` shows them):
//! `defgrasp.stage`, `defgrasp.version`, `defgrasp.seed`, `defgrasp.command`, `defgrasp.inputs`.

use std::collections::HashMap;

use crate::io::Table;

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Provenance {
    pub stage: String,
    pub version: String,
    pub seed: Option<u64>,
    /// argv, as given.
    pub command: Vec<String>,
    /// (location, columns) of each input table.
    pub inputs: Vec<(String, Vec<String>)>,
}

impl Provenance {
    /// Provenance of the running process for `stage` (argv from the environment).
    pub fn new(stage: &str, version: &str) -> Self {
        Provenance {
            stage: stage.into(),
            version: version.into(),
            command: std::env::args().collect(),
            ..Default::default()
        }
    }

    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = Some(seed);
        self
    }

    /// Records an input table (its location and its columns).
    pub fn input(&mut self, table: &Table) {
        self.inputs.push((
            table.source.display(),
            table
                .schema
                .fields()
                .iter()
                .map(|f| f.name().clone())
                .collect(),
        ));
    }

    pub fn to_metadata(&self) -> HashMap<String, String> {
        let mut m = HashMap::new();
        m.insert("defgrasp.stage".into(), self.stage.clone());
        m.insert("defgrasp.version".into(), self.version.clone());
        if let Some(s) = self.seed {
            m.insert("defgrasp.seed".into(), s.to_string());
        }
        m.insert(
            "defgrasp.command".into(),
            serde_json::to_string(&self.command).expect("strings serialise"),
        );
        let inputs: Vec<_> = self
            .inputs
            .iter()
            .map(|(p, c)| serde_json::json!({"path": p, "columns": c}))
            .collect();
        m.insert(
            "defgrasp.inputs".into(),
            serde_json::Value::Array(inputs).to_string(),
        );
        m
    }

    pub fn from_metadata(m: &HashMap<String, String>) -> Option<Self> {
        let stage = m.get("defgrasp.stage")?.clone();
        let inputs = m
            .get("defgrasp.inputs")
            .and_then(|s| serde_json::from_str::<serde_json::Value>(s).ok())
            .and_then(|v| v.as_array().cloned())
            .unwrap_or_default()
            .into_iter()
            .map(|v| {
                let p = v["path"].as_str().unwrap_or_default().to_string();
                let c = v["columns"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .filter_map(|x| x.as_str().map(String::from))
                    .collect();
                (p, c)
            })
            .collect();
        Some(Provenance {
            stage,
            version: m.get("defgrasp.version").cloned().unwrap_or_default(),
            seed: m.get("defgrasp.seed").and_then(|s| s.parse().ok()),
            command: m
                .get("defgrasp.command")
                .and_then(|s| serde_json::from_str(s).ok())
                .unwrap_or_default(),
            inputs,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_through_metadata() {
        let p = Provenance {
            stage: "antipodal".into(),
            version: "0.1.0".into(),
            seed: Some(7),
            command: vec!["antipodal".into(), "-i".into(), "o.parquet".into()],
            inputs: vec![("o.parquet".into(), vec!["object_id".into(), "tets".into()])],
        };
        assert_eq!(Provenance::from_metadata(&p.to_metadata()), Some(p));
    }
}
