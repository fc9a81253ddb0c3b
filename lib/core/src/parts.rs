//! A resumable writer for tables made of independent units computed in any order (a ramp of
//! `femsim`, one per grasp and modulus): each finished unit is written at once as its own part
//! file in a hidden directory beside the output (`.NAME.parts/`), so a killed run loses only the
//! units in flight and `--resume` skips the others; [`PartWriter::finish`] merges everything into
//! the output in the order the caller gives, whatever order the units finished in, and removes
//! the parts. For stdout (`-`) there is nothing to resume: units are streamed in their given
//! order as soon as all earlier ones are done.

use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;

use arrow_array::RecordBatch;
use arrow_schema::SchemaRef;

use crate::io::{IoError, Location, Table, TableWriter, read_table, with_metadata, write_table};
use crate::schema::TableSpec;
use crate::schema::access::AccessError;

/// See the module docs.
pub struct PartWriter {
    output: Location,
    spec: TableSpec,
    /// The output's schema, with the run's metadata.
    schema: SchemaRef,
    /// Where the parts go (file outputs only).
    dir: Option<PathBuf>,
    /// Units whose part is in the directory (resume).
    parted: HashSet<String>,
    /// Units whose rows are in the existing output (resume).
    in_output: HashSet<String>,
    existing: Option<Table>,
    /// Stdout: the stream, the units not yet written and the order to write them in.
    stream: Option<TableWriter>,
    pending: BTreeMap<usize, RecordBatch>,
    order: Vec<usize>,
    next: usize,
    rows: usize,
}

fn dir_error(dir: &std::path::Path, what: &str, e: std::io::Error) -> IoError {
    IoError::Write {
        path: dir.display().to_string(),
        cause: format!("{what} the parts directory: {e}"),
    }
}

impl PartWriter {
    /// Opens the output. Without `resume` an old parts directory is removed; with it, the units
    /// already in the directory or (by `key_of` over its batches, one key per row) in an existing
    /// output file of `spec` count as done.
    pub fn open(
        output: &Location,
        spec: &TableSpec,
        schema: SchemaRef,
        resume: bool,
        key_of: impl Fn(&RecordBatch) -> Result<Vec<String>, AccessError>,
    ) -> Result<Self, IoError> {
        let mut w = PartWriter {
            output: output.clone(),
            spec: spec.clone(),
            schema,
            dir: None,
            parted: HashSet::new(),
            in_output: HashSet::new(),
            existing: None,
            stream: None,
            pending: BTreeMap::new(),
            order: Vec::new(),
            next: 0,
            rows: 0,
        };
        let Location::Path(p) = output else {
            w.stream = Some(TableWriter::create(output, w.schema.clone())?);
            return Ok(w);
        };
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("table");
        let dir = p.with_file_name(format!(".{name}.parts"));
        if dir.is_dir() && !resume {
            std::fs::remove_dir_all(&dir).map_err(|e| dir_error(&dir, "removing", e))?;
        }
        std::fs::create_dir_all(&dir).map_err(|e| dir_error(&dir, "creating", e))?;
        if resume {
            for e in std::fs::read_dir(&dir).map_err(|e| dir_error(&dir, "reading", e))? {
                let name = e
                    .map_err(|e| dir_error(&dir, "reading", e))?
                    .file_name()
                    .to_string_lossy()
                    .to_string();
                if let Some(key) = name.strip_suffix(".arrow") {
                    w.parted.insert(key.to_string());
                }
            }
            if p.is_file() {
                let t = read_table(output, Some(spec))?;
                for b in &t.batches {
                    w.in_output.extend(key_of(b).map_err(|e| IoError::Read {
                        path: output.display(),
                        cause: e.to_string(),
                    })?);
                }
                w.existing = Some(t);
            }
        }
        w.dir = Some(dir);
        Ok(w)
    }

    /// Whether unit `key` is already written (resume).
    pub fn is_done(&self, key: &str) -> bool {
        self.parted.contains(key) || self.in_output.contains(key)
    }

    /// The order in which units are streamed to stdout, by the indices [`PartWriter::write`]
    /// is given (ignored for file outputs).
    pub fn stream_order(&mut self, order: Vec<usize>) {
        self.order = order;
    }

    /// Writes unit `key` (its part), or on stdout unit `index` and whatever units are now due.
    pub fn write(&mut self, index: usize, key: &str, batch: RecordBatch) -> Result<(), IoError> {
        match &self.dir {
            Some(dir) => write_table(&Location::Path(dir.join(format!("{key}.arrow"))), &batch),
            None => {
                self.pending.insert(index, batch);
                let stream = self.stream.as_mut().expect("stdout has a stream");
                while let Some(&k) = self.order.get(self.next) {
                    let Some(b) = self.pending.remove(&k) else {
                        break;
                    };
                    self.rows += b.num_rows();
                    stream.write(&b)?;
                    self.next += 1;
                }
                Ok(())
            }
        }
    }

    /// Completes the output: an existing output's rows first (resume), then the part of every
    /// unit of `keys` in that order (units whose rows the existing output holds are not copied
    /// twice); removes the parts. Returns the rows written.
    pub fn finish(self, keys: impl IntoIterator<Item = String>) -> Result<usize, IoError> {
        let Some(dir) = &self.dir else {
            self.stream.expect("stdout has a stream").finish()?;
            return Ok(self.rows);
        };
        let mut rows = 0;
        let mut w = TableWriter::create(&self.output, self.schema.clone())?;
        if let Some(t) = &self.existing {
            for b in &t.batches {
                rows += b.num_rows();
                w.write(b)?;
            }
        }
        let metadata: std::collections::HashMap<String, String> =
            self.schema.metadata().clone().into_iter().collect();
        for key in keys {
            let path = dir.join(format!("{key}.arrow"));
            if path.is_file() && !self.in_output.contains(&key) {
                let t = read_table(&Location::Path(path), Some(&self.spec))?;
                for b in &t.batches {
                    rows += b.num_rows();
                    w.write(&with_metadata(b.clone(), metadata.clone()))?;
                }
            }
        }
        w.finish()?;
        let _ = std::fs::remove_dir_all(dir);
        Ok(rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::access;
    use crate::schema::grasps::{self, GraspRow};

    fn unit(id: u32) -> RecordBatch {
        grasps::to_batch(&[GraspRow {
            object_id: "a".into(),
            grasp_id: id,
            pose: [0.0; 16],
            width: 0.01 * id as f64,
            finger_q: [0.0; 2],
            contacts: [0.0; 6],
            status: "ok".into(),
        }])
    }

    fn key_of(b: &RecordBatch) -> Result<Vec<String>, AccessError> {
        Ok(access::u32s(b, "grasp_id")?
            .iter()
            .map(|g| format!("g{g}"))
            .collect())
    }

    fn ids(out: &Location) -> Vec<u32> {
        read_table(out, Some(&grasps::spec()))
            .unwrap()
            .rows(grasps::from_batch)
            .unwrap()
            .iter()
            .map(|g| g.grasp_id)
            .collect()
    }

    #[test]
    fn units_written_in_any_order_merge_in_the_given_order_and_resume() {
        let dir = tempfile::tempdir().unwrap();
        let out = Location::Path(dir.path().join("g.parquet"));
        let spec = grasps::spec();
        let open = |resume| PartWriter::open(&out, &spec, spec.schema(), resume, key_of).unwrap();
        // a run that writes units 2 and 0, then dies before finishing
        let mut w = open(false);
        w.write(2, "g2", unit(2)).unwrap();
        w.write(0, "g0", unit(0)).unwrap();
        drop(w);
        assert!(!dir.path().join("g.parquet").exists());
        // resumed: 0 and 2 are done, 1 and 3 are computed, the output is in key order
        let mut w = open(true);
        let todo: Vec<u32> = (0..4).filter(|i| !w.is_done(&format!("g{i}"))).collect();
        assert_eq!(todo, [1, 3]);
        for i in todo {
            w.write(i as usize, &format!("g{i}"), unit(i)).unwrap();
        }
        assert_eq!(w.finish((0..4).map(|i| format!("g{i}"))).unwrap(), 4);
        assert_eq!(ids(&out), [0, 1, 2, 3]);
        assert!(!dir.path().join(".g.parquet.parts").exists());
        // resumed again over the finished output: its rows count as done and are kept once
        let mut w = open(true);
        assert!((0..4).all(|i| w.is_done(&format!("g{i}"))));
        w.write(4, "g4", unit(4)).unwrap();
        assert_eq!(w.finish((0..5).map(|i| format!("g{i}"))).unwrap(), 5);
        assert_eq!(ids(&out), [0, 1, 2, 3, 4]);
        // without --resume an old parts directory is cleared
        let mut w = open(false);
        w.write(7, "g7", unit(7)).unwrap();
        drop(w);
        let part = dir.path().join(".g.parquet.parts").join("g7.arrow");
        assert!(part.exists());
        let _w = open(false);
        assert!(!part.exists());
    }
}
