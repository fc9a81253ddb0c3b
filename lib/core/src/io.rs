//! Reading and writing tables: Parquet, Arrow IPC files, Arrow IPC streams on stdin/stdout, and
//! directories of Parquet shards read as one table.
//!
//! A location is a path whose extension picks the format (`.parquet`, `.arrow`/`.ipc`), `-` for an
//! Arrow IPC *stream* on stdin/stdout (so stages pipe), or (for reading) a directory of shards.
//! Writes to a path are atomic ([`crate::atomic`]): a hidden temporary file beside the target,
//! renamed over it only when the table is complete.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_ipc::reader::{FileReader, StreamReader};
use arrow_ipc::writer::{FileWriter, StreamWriter};
use arrow_schema::{DataType, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ParquetRecordBatchReaderBuilder};
use parquet::basic::Compression;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;
use rayon::prelude::*;

use crate::schema::TableSpec;
use crate::schema::access::AccessError;

/// Where a table comes from or goes to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// `-`: an Arrow IPC stream on stdin (reading) or stdout (writing).
    Stdio,
    Path(PathBuf),
}

impl Location {
    pub fn parse(s: &str) -> Self {
        if s == "-" {
            Location::Stdio
        } else {
            Location::Path(PathBuf::from(s))
        }
    }
    /// How the location is named in messages.
    pub fn display(&self) -> String {
        match self {
            Location::Stdio => "-".to_string(),
            Location::Path(p) => p.display().to_string(),
        }
    }
}

impl std::str::FromStr for Location {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Location::parse(s))
    }
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.display())
    }
}

/// An I/O failure, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error("reading '{path}': {cause}")]
    Read { path: String, cause: String },
    #[error("writing '{path}': {cause}")]
    Write { path: String, cause: String },
    /// The reader of our stdout went away (`| head`): not an error for a Unix filter.
    #[error("broken pipe")]
    BrokenPipe,
}

impl IoError {
    fn read(path: &str, cause: impl std::fmt::Display) -> Self {
        IoError::Read {
            path: path.to_string(),
            cause: cause.to_string(),
        }
    }
    fn write(path: &str, cause: impl std::fmt::Display) -> Self {
        IoError::Write {
            path: path.to_string(),
            cause: cause.to_string(),
        }
    }
    /// Whether this is a bad-input error (exit status 2) rather than an internal failure.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, IoError::Read { .. })
    }
}

/// A table read from one location: its schema, batches and file-level metadata (provenance).
#[derive(Debug, Clone)]
pub struct Table {
    pub source: Location,
    pub schema: SchemaRef,
    pub batches: Vec<RecordBatch>,
    pub metadata: HashMap<String, String>,
}

impl Table {
    pub fn num_rows(&self) -> usize {
        self.batches.iter().map(|b| b.num_rows()).sum()
    }

    /// All rows as one batch.
    pub fn concat(&self) -> RecordBatch {
        arrow_select::concat::concat_batches(&self.schema, &self.batches)
            .expect("batches share the table schema")
    }

    /// Converts the rows with a table module's `from_batch`, naming the file in any error.
    pub fn rows<T>(
        &self,
        from_batch: impl Fn(&RecordBatch) -> Result<Vec<T>, AccessError>,
    ) -> Result<Vec<T>, IoError> {
        from_batch(&self.concat()).map_err(|e| IoError::read(&self.source.display(), e))
    }
}

/// Reads a whole table and, when `spec` is given, checks its schema first: [`stream_batches`]
/// with every batch kept.
pub fn read_table(location: &Location, spec: Option<&TableSpec>) -> Result<Table, IoError> {
    let mut batches = Vec::new();
    let mut table = stream_batches(location, spec, None, |b| {
        batches.push(b);
        Ok::<(), IoError>(())
    })?;
    // Batches carry the table's fields and no metadata (the metadata of a directory's shards may
    // differ; the table's is in `Table::metadata`), so that they can go to any writer.
    let fields = Arc::new(arrow_schema::Schema::new(table.schema.fields().clone()));
    table.batches = batches
        .into_iter()
        .map(|b| RecordBatch::try_new(fields.clone(), b.columns().to_vec()).expect("same fields"))
        .collect();
    Ok(table)
}

/// Reads a table and converts it to typed rows.
pub fn read_rows<T>(
    location: &Location,
    spec: &TableSpec,
    from_batch: impl Fn(&RecordBatch) -> Result<Vec<T>, AccessError>,
) -> Result<Vec<T>, IoError> {
    read_table(location, Some(spec))?.rows(from_batch)
}

/// The table files of a shard directory, in name order (hidden and temporary files skipped).
pub fn shard_files(dir: &Path) -> Result<Vec<PathBuf>, IoError> {
    let name = dir.display().to_string();
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| IoError::read(&name, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let hidden = p
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with('.'));
            !hidden && p.is_file() && Format::of(p).is_some()
        })
        .collect();
    files.sort();
    Ok(files)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    Parquet,
    Ipc,
}

impl Format {
    fn of(p: &Path) -> Option<Self> {
        match p
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("parquet" | "pq") => Some(Format::Parquet),
            Some("arrow" | "ipc" | "feather") => Some(Format::Ipc),
            _ => None,
        }
    }
}

enum Sink {
    Parquet(ArrowWriter<BufWriter<File>>),
    Ipc(FileWriter<BufWriter<File>>),
    Stream(StreamWriter<BufWriter<std::io::Stdout>>),
}

/// A table being written. Rows can be appended batch by batch (`femsim` writes rows as they
/// finish); the target path only appears when [`TableWriter::finish`] succeeds.
pub struct TableWriter {
    sink: Option<Sink>,
    schema: SchemaRef,
    target: Location,
    tmp: Option<tempfile::TempPath>,
}

fn write_err(target: &Location, e: impl std::fmt::Display) -> IoError {
    let msg = e.to_string();
    if target == &Location::Stdio && (msg.contains("Broken pipe") || msg.contains("broken pipe")) {
        return IoError::BrokenPipe;
    }
    IoError::write(&target.display(), msg)
}

impl TableWriter {
    /// Opens a writer for `schema` (its metadata, e.g. provenance, is stored in the file).
    pub fn create(target: &Location, schema: SchemaRef) -> Result<Self, IoError> {
        let name = target.display();
        match target {
            Location::Stdio => {
                let stdout = std::io::stdout();
                if stdout.is_terminal() {
                    return Err(IoError::write(
                        "-",
                        "refusing to write binary Arrow data to a terminal; pipe it into the next stage or pass -o FILE.parquet",
                    ));
                }
                let w = StreamWriter::try_new(BufWriter::new(stdout), &schema)
                    .map_err(|e| write_err(target, e))?;
                Ok(TableWriter {
                    sink: Some(Sink::Stream(w)),
                    schema,
                    target: target.clone(),
                    tmp: None,
                })
            }
            Location::Path(p) => {
                let format = Format::of(p).ok_or_else(|| {
                    IoError::write(
                        &name,
                        "unknown table format: name the output .parquet or .arrow, or - for stdout",
                    )
                })?;
                if p.is_dir() {
                    return Err(IoError::write(
                        &name,
                        "is a directory; name a .parquet file inside it",
                    ));
                }
                let dir = match p.parent() {
                    Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
                    _ => PathBuf::from("."),
                };
                if !dir.is_dir() {
                    return Err(IoError::write(
                        &name,
                        format!("directory '{}' does not exist", dir.display()),
                    ));
                }
                let tmp =
                    crate::atomic::temp_beside(p, false).map_err(|e| IoError::write(&name, e))?;
                let (file, tmp_path) = tmp.into_parts();
                let w = BufWriter::new(file);
                let sink = match format {
                    Format::Parquet => {
                        let kv: Vec<KeyValue> = schema
                            .metadata()
                            .iter()
                            .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
                            .collect();
                        // Dictionary pages only for the text columns (ids, statuses, splits): the
                        // float columns' values are nearly all distinct, and a dictionary made a
                        // sims table about half again as large as its data
                        let mut props = WriterProperties::builder()
                            .set_compression(Compression::SNAPPY)
                            .set_dictionary_enabled(false)
                            .set_key_value_metadata(if kv.is_empty() { None } else { Some(kv) });
                        for f in schema.fields() {
                            if matches!(f.data_type(), DataType::Utf8 | DataType::LargeUtf8) {
                                props = props.set_column_dictionary_enabled(
                                    ColumnPath::from(f.name().as_str()),
                                    true,
                                );
                            }
                        }
                        let props = props.build();
                        Sink::Parquet(
                            ArrowWriter::try_new(w, schema.clone(), Some(props))
                                .map_err(|e| write_err(target, e))?,
                        )
                    }
                    Format::Ipc => Sink::Ipc(
                        FileWriter::try_new(w, &schema).map_err(|e| write_err(target, e))?,
                    ),
                };
                Ok(TableWriter {
                    sink: Some(sink),
                    schema,
                    target: target.clone(),
                    tmp: Some(tmp_path),
                })
            }
        }
    }

    pub fn schema(&self) -> &SchemaRef {
        &self.schema
    }

    /// Appends rows. The batch must have this table's columns (its own metadata is ignored).
    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), IoError> {
        let batch = batch
            .clone()
            .with_schema(self.schema.clone())
            .map_err(|e| write_err(&self.target, e))?;
        let target = self.target.clone();
        match self.sink.as_mut().expect("writer not finished") {
            Sink::Parquet(w) => {
                w.write(&batch).map_err(|e| write_err(&target, e))?;
                // One row group per written batch keeps memory flat for long runs.
                w.flush().map_err(|e| write_err(&target, e))
            }
            Sink::Ipc(w) => w.write(&batch).map_err(|e| write_err(&target, e)),
            Sink::Stream(w) => {
                w.write(&batch).map_err(|e| write_err(&target, e))?;
                w.get_mut().flush().map_err(|e| write_err(&target, e))
            }
        }
    }

    /// Completes the file and moves it to the target path.
    pub fn finish(mut self) -> Result<(), IoError> {
        let target = self.target.clone();
        match self.sink.take().expect("writer not finished") {
            Sink::Parquet(w) => {
                let mut inner = w.into_inner().map_err(|e| write_err(&target, e))?;
                inner.flush().map_err(|e| write_err(&target, e))?;
                inner
                    .get_ref()
                    .sync_all()
                    .map_err(|e| write_err(&target, e))?;
            }
            Sink::Ipc(mut w) => {
                w.finish().map_err(|e| write_err(&target, e))?;
                let mut inner = w.into_inner().map_err(|e| write_err(&target, e))?;
                inner.flush().map_err(|e| write_err(&target, e))?;
                inner
                    .get_ref()
                    .sync_all()
                    .map_err(|e| write_err(&target, e))?;
            }
            Sink::Stream(mut w) => {
                w.finish().map_err(|e| write_err(&target, e))?;
                w.get_mut().flush().map_err(|e| write_err(&target, e))?;
            }
        }
        if let (Some(tmp), Location::Path(p)) = (self.tmp.take(), &target) {
            crate::atomic::persist(tmp, p).map_err(|e| write_err(&target, e))?;
        }
        Ok(())
    }
}

pub use crate::atomic::PAUSE_BEFORE_RENAME;

/// Writes one batch as a complete table (atomically, for paths).
pub fn write_table(target: &Location, batch: &RecordBatch) -> Result<(), IoError> {
    let mut w = TableWriter::create(target, batch.schema())?;
    w.write(batch)?;
    w.finish()
}

/// Attaches metadata (e.g. provenance) to a batch's schema.
pub fn with_metadata(batch: RecordBatch, metadata: HashMap<String, String>) -> RecordBatch {
    let schema = Arc::new(batch.schema().as_ref().clone().with_metadata(metadata));
    batch.with_schema(schema).expect("same fields")
}

/// Column check of one file: the indices of the requested columns (None: all).
type ColumnCheck<'a> = dyn Fn(&str, &SchemaRef) -> Result<Option<Vec<usize>>, IoError> + Sync + 'a;

/// [`stream_batches`] over Parquet files: metadata and schema checks first, file by file, then
/// the row groups decoded up to one per rayon thread at a time and handed to `f` in order.
fn stream_parquet<E: From<IoError>>(
    name: &str,
    files: &[PathBuf],
    check: &ColumnCheck,
    f: &mut dyn FnMut(RecordBatch) -> Result<(), E>,
) -> Result<SchemaRef, E> {
    struct Opened {
        path: String,
        meta: ArrowReaderMetadata,
        mask: Option<parquet::arrow::ProjectionMask>,
        order: Option<Vec<usize>>,
    }
    let mut opened = Vec::with_capacity(files.len());
    let mut first: Option<SchemaRef> = None;
    let mut units: Vec<(usize, usize)> = Vec::new();
    for (k, p) in files.iter().enumerate() {
        let pname = p.display().to_string();
        let file = File::open(p).map_err(|e| IoError::read(&pname, e))?;
        if file.metadata().map_err(|e| IoError::read(&pname, e))?.len() == 0 {
            return Err(IoError::read(&pname, "file is empty (0 bytes)").into());
        }
        let meta = ArrowReaderMetadata::load(&file, Default::default()).map_err(|e| {
            IoError::read(
                &pname,
                format!("not a valid Parquet file: truncated or corrupt ({e})"),
            )
        })?;
        let schema = meta.schema().clone();
        let idx = check(&pname, &schema)?;
        match &first {
            None => first = Some(schema.clone()),
            Some(fs) if fs.fields() != schema.fields() => {
                return Err(IoError::read(
                    &pname,
                    format!("shard's columns differ from the first shard of '{name}'"),
                )
                .into());
            }
            Some(_) => {}
        }
        // ProjectionMask keeps file order: decode the columns, then reorder
        let mask = idx.as_ref().map(|i| {
            parquet::arrow::ProjectionMask::roots(
                meta.metadata().file_metadata().schema_descr(),
                i.iter().copied(),
            )
        });
        let order: Option<Vec<usize>> = idx.as_ref().map(|i| {
            let mut sorted = i.clone();
            sorted.sort_unstable();
            i.iter()
                .map(|c| sorted.iter().position(|s| s == c).expect("projected"))
                .collect()
        });
        units.extend((0..meta.metadata().num_row_groups()).map(|g| (k, g)));
        opened.push(Opened {
            path: pname,
            meta,
            mask,
            order,
        });
    }
    let decode = |&(k, g): &(usize, usize)| -> Result<Vec<RecordBatch>, IoError> {
        let o = &opened[k];
        // a file handle of its own: clones of one would share the read offset
        let file = File::open(&files[k]).map_err(|e| IoError::read(&o.path, e))?;
        let mut b = ParquetRecordBatchReaderBuilder::new_with_metadata(file, o.meta.clone())
            .with_row_groups(vec![g])
            .with_batch_size(1024);
        if let Some(m) = &o.mask {
            b = b.with_projection(m.clone());
        }
        let reader = b.build().map_err(|e| IoError::read(&o.path, e))?;
        reader
            .map(|b| {
                let b = b.map_err(|e| {
                    IoError::read(&o.path, format!("truncated or corrupt data ({e})"))
                })?;
                match &o.order {
                    Some(i) => b.project(i).map_err(|e| IoError::read(&o.path, e)),
                    None => Ok(b),
                }
            })
            .collect()
    };
    let threads = rayon::current_num_threads().max(1);
    for window in units.chunks(threads) {
        let decoded: Vec<Result<Vec<RecordBatch>, IoError>> = if window.len() == 1 {
            vec![decode(&window[0])]
        } else {
            window.par_iter().map(decode).collect()
        };
        for batches in decoded {
            for b in batches? {
                f(b)?;
            }
        }
    }
    Ok(first.expect("at least one file"))
}

/// Reads a table batch by batch, handing each to `f` and keeping none, so memory stays at a few
/// row groups whatever the table's size (stages that pass over large tables, e.g. `graphify` over
/// `sims`, twice). Parquet row groups (of one file or of every shard of a directory) are decoded
/// up to one per rayon thread at a time and handed over in file and row-group order, so `f` sees
/// the same sequence at any thread count. The schema is checked against `spec` first (for each
/// shard of a directory).
/// With `columns`, batches hold only those top-level columns, in that order; Parquet files then
/// decode nothing else. Returns the table's full schema and metadata (no batches).
pub fn stream_batches<E: From<IoError>>(
    location: &Location,
    spec: Option<&TableSpec>,
    columns: Option<&[&str]>,
    mut f: impl FnMut(RecordBatch) -> Result<(), E>,
) -> Result<Table, E> {
    let name = location.display();
    let check = |name: &str, schema: &SchemaRef| -> Result<Option<Vec<usize>>, IoError> {
        if let Some(spec) = spec {
            spec.check(schema).map_err(|e| IoError::read(name, e))?;
        }
        columns
            .map(|cols| {
                cols.iter()
                    .map(|c| {
                        schema
                            .index_of(c)
                            .map_err(|_| IoError::read(name, format!("missing column '{c}'")))
                    })
                    .collect::<Result<Vec<_>, _>>()
            })
            .transpose()
    };
    let project =
        |name: &str, b: RecordBatch, idx: &Option<Vec<usize>>| -> Result<RecordBatch, IoError> {
            match idx {
                Some(i) => b.project(i).map_err(|e| IoError::read(name, e)),
                None => Ok(b),
            }
        };
    let each_file = |p: &Path,
                     f: &mut dyn FnMut(RecordBatch) -> Result<(), E>|
     -> Result<SchemaRef, E> {
        if let Some(Format::Parquet) = Format::of(p) {
            return stream_parquet(&name, std::slice::from_ref(&p.to_path_buf()), &check, f);
        }
        let pname = p.display().to_string();
        let file = File::open(p).map_err(|e| IoError::read(&pname, e))?;
        if file.metadata().map_err(|e| IoError::read(&pname, e))?.len() == 0 {
            return Err(IoError::read(&pname, "file is empty (0 bytes)").into());
        }
        match Format::of(p) {
            Some(Format::Ipc) => {
                let ipc_file = FileReader::try_new(BufReader::new(file), None);
                let (schema, batches): (SchemaRef, Box<dyn Iterator<Item = Result<RecordBatch, arrow_schema::ArrowError>>>) =
                    match ipc_file {
                        Ok(r) => (r.schema(), Box::new(r)),
                        Err(_) => {
                            let file = File::open(p).map_err(|e| IoError::read(&pname, e))?;
                            let r = StreamReader::try_new(BufReader::new(file), None).map_err(|e| {
                                IoError::read(&pname, format!("not a valid Arrow IPC file: truncated or corrupt ({e})"))
                            })?;
                            (r.schema(), Box::new(r))
                        }
                    };
                let idx = check(&pname, &schema)?;
                for b in batches {
                    let b = b.map_err(|e| IoError::read(&pname, format!("truncated or corrupt data ({e})")))?;
                    f(project(&pname, b, &idx)?)?;
                }
                Ok(schema)
            }
            // (Parquet returned above)
            _ => Err(IoError::read(
                &pname,
                "unknown table format: use a .parquet or .arrow file, a directory of .parquet shards, or - for stdin",
            )
            .into()),
        }
    };
    let schema = match location {
        Location::Stdio => {
            let stdin = std::io::stdin();
            if stdin.is_terminal() {
                return Err(IoError::read(
                    "-",
                    "standard input is a terminal; pipe an Arrow IPC stream into it or pass a file",
                )
                .into());
            }
            let reader = StreamReader::try_new(BufReader::new(stdin.lock()), None)
                .map_err(|e| IoError::read("-", format!("not an Arrow IPC stream ({e})")))?;
            let schema = reader.schema();
            let idx = check("-", &schema)?;
            for b in reader {
                let b =
                    b.map_err(|e| IoError::read("-", format!("truncated or corrupt data ({e})")))?;
                f(project("-", b, &idx)?)?;
            }
            schema
        }
        Location::Path(p) if p.is_dir() => {
            let files = shard_files(p)?;
            if files.is_empty() {
                return Err(
                    IoError::read(&name, "directory holds no .parquet or .arrow shards").into(),
                );
            }
            // all Parquet: row groups of every shard share the decode window
            if files
                .iter()
                .all(|f| matches!(Format::of(f), Some(Format::Parquet)))
            {
                return Ok(table_of(
                    location,
                    stream_parquet(&name, &files, &check, &mut f)?,
                ));
            }
            let mut first: Option<SchemaRef> = None;
            for file in files {
                let s = each_file(&file, &mut f)?;
                match &first {
                    None => first = Some(s),
                    Some(fs) if fs.fields() != s.fields() => {
                        return Err(IoError::read(
                            &file.display().to_string(),
                            format!("shard's columns differ from the first shard of '{name}'"),
                        )
                        .into());
                    }
                    Some(_) => {}
                }
            }
            first.expect("at least one shard")
        }
        Location::Path(p) => each_file(p, &mut f)?,
    };
    Ok(table_of(location, schema))
}

/// The batch-less [`Table`] that [`stream_batches`] returns.
fn table_of(location: &Location, schema: SchemaRef) -> Table {
    let metadata = schema.metadata().clone();
    Table {
        source: location.clone(),
        schema,
        batches: Vec::new(),
        metadata: metadata.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::grasps::{self, GraspRow};

    fn sample(n: u32) -> Vec<GraspRow> {
        (0..n)
            .map(|i| GraspRow {
                object_id: format!("obj-{}", i % 3),
                grasp_id: i,
                pose: std::array::from_fn(|k| (k as f64) * 0.1 + i as f64),
                width: 0.05,
                finger_q: [0.01, 0.02],
                contacts: [0.0, 0.025, 0.0, 0.0, -0.025, 0.0],
                status: "ok".into(),
            })
            .collect()
    }

    #[test]
    fn a_writer_removes_the_partial_files_of_dead_writers_of_its_target() {
        let dir = tempfile::tempdir().unwrap();
        let put = |name: &str| std::fs::write(dir.path().join(name), b"junk").unwrap();
        // pid 4194304 is above Linux's largest (2^22): never a live process
        let dead = ".g.parquet.4194304.abc123.partial";
        let mine = format!(".g.parquet.{}.def456.partial", std::process::id());
        let other_table = ".h.parquet.4194304.abc123.partial";
        let not_ours = ".g.parquet.notes";
        for n in [dead, mine.as_str(), other_table, not_ours] {
            put(n);
        }
        write_table(
            &Location::Path(dir.path().join("g.parquet")),
            &grasps::to_batch(&sample(3)),
        )
        .unwrap();
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        let mut want = vec![
            mine.clone(),
            other_table.to_string(),
            not_ours.to_string(),
            "g.parquet".to_string(),
        ];
        if !Path::new("/proc/self").exists() {
            want.push(dead.to_string()); // nothing is removed where /proc cannot tell
        }
        want.sort();
        assert_eq!(left, want);
    }

    #[test]
    fn parquet_and_ipc_round_trip_with_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let rows = sample(7);
        let meta: HashMap<String, String> =
            [("defgrasp.stage".to_string(), "test".to_string())].into();
        let batch = with_metadata(grasps::to_batch(&rows), meta);
        for name in ["g.parquet", "g.arrow"] {
            let loc = Location::Path(dir.path().join(name));
            write_table(&loc, &batch).unwrap();
            #[cfg(unix)]
            {
                use std::os::unix::fs::PermissionsExt;
                let mode = std::fs::metadata(dir.path().join(name))
                    .unwrap()
                    .permissions()
                    .mode()
                    & 0o777;
                assert_eq!(mode, 0o644, "{name}: finished tables are world-readable");
            }
            let t = read_table(&loc, Some(&grasps::spec())).unwrap();
            assert_eq!(
                t.metadata.get("defgrasp.stage").map(String::as_str),
                Some("test"),
                "{name}"
            );
            assert_eq!(t.rows(grasps::from_batch).unwrap(), rows, "{name}");
        }
        // no temporary files are left behind
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left.len(), 2, "{left:?}");
    }

    #[test]
    fn shard_directory_reads_as_one_table() {
        let dir = tempfile::tempdir().unwrap();
        let rows = sample(9);
        for (k, chunk) in rows.chunks(4).enumerate() {
            write_table(
                &Location::Path(dir.path().join(format!("part-{k:03}.parquet"))),
                &grasps::to_batch(chunk),
            )
            .unwrap();
        }
        std::fs::write(dir.path().join(".part-999.parquet.partial"), b"junk").unwrap();
        let t = read_table(
            &Location::Path(dir.path().to_path_buf()),
            Some(&grasps::spec()),
        )
        .unwrap();
        assert_eq!(t.rows(grasps::from_batch).unwrap(), rows);
    }

    #[test]
    fn row_groups_of_every_shard_stream_in_order_at_any_thread_count() {
        let dir = tempfile::tempdir().unwrap();
        let rows = sample(23);
        // two shards of several row groups each (one per written batch)
        for (k, half) in rows.chunks(12).enumerate() {
            let loc = Location::Path(dir.path().join(format!("part-{k}.parquet")));
            let mut w = TableWriter::create(&loc, grasps::to_batch(&half[..1]).schema()).unwrap();
            for chunk in half.chunks(5) {
                w.write(&grasps::to_batch(chunk)).unwrap();
            }
            w.finish().unwrap();
        }
        let loc = Location::Path(dir.path().to_path_buf());
        let read = |threads: usize| -> Vec<(u32, String)> {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut out = Vec::new();
                stream_batches(
                    &loc,
                    Some(&grasps::spec()),
                    Some(&["grasp_id", "object_id"]),
                    |b| -> Result<(), IoError> {
                        assert_eq!(b.schema().field(0).name(), "grasp_id");
                        let ids = crate::schema::access::u32s(&b, "grasp_id").unwrap();
                        let obj = crate::schema::access::strings(&b, "object_id").unwrap();
                        out.extend(ids.iter().copied().zip(obj.iter().map(|s| s.to_string())));
                        Ok(())
                    },
                )
                .unwrap();
                out
            })
        };
        let want: Vec<(u32, String)> = rows
            .iter()
            .map(|r| (r.grasp_id, r.object_id.clone()))
            .collect();
        for threads in [1, 2, 3] {
            assert_eq!(read(threads), want, "{threads} threads");
        }
    }

    #[test]
    fn empty_truncated_and_wrong_files_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty.parquet");
        std::fs::write(&empty, b"").unwrap();
        let e = read_table(&Location::Path(empty.clone()), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("empty.parquet") && e.contains("empty"), "{e}");

        let good = dir.path().join("good.parquet");
        write_table(
            &Location::Path(good.clone()),
            &grasps::to_batch(&sample(50)),
        )
        .unwrap();
        let bytes = std::fs::read(&good).unwrap();
        let cut = dir.path().join("cut.parquet");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = read_table(&Location::Path(cut), None).unwrap_err();
        assert!(e.is_bad_input());
        assert!(
            e.to_string().starts_with("reading '") && e.to_string().contains("cut.parquet"),
            "{e}"
        );

        let e = read_table(&Location::Path(good), Some(&crate::schema::objects::spec()))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("good.parquet") && e.contains("missing column 'category'"),
            "{e}"
        );
    }

    #[test]
    fn streamed_batches_match_the_table_with_and_without_projection() {
        let dir = tempfile::tempdir().unwrap();
        let rows = sample(9);
        for (k, chunk) in rows.chunks(4).enumerate() {
            let ext = if k == 1 { "arrow" } else { "parquet" };
            write_table(
                &Location::Path(dir.path().join(format!("part-{k:03}.{ext}"))),
                &grasps::to_batch(chunk),
            )
            .unwrap();
        }
        let loc = Location::Path(dir.path().to_path_buf());
        let mut seen = Vec::new();
        let t = stream_batches::<IoError>(&loc, Some(&grasps::spec()), None, |b| {
            seen.extend(grasps::from_batch(&b).unwrap());
            Ok(())
        })
        .unwrap();
        assert_eq!(seen, rows);
        assert!(t.batches.is_empty() && t.schema.field_with_name("pose").is_ok());
        // projection: only the columns asked for, in the order asked for
        let mut keys = Vec::new();
        stream_batches::<IoError>(&loc, None, Some(&["status", "grasp_id"]), |b| {
            assert_eq!(b.num_columns(), 2);
            assert_eq!(b.schema().field(0).name(), "status");
            keys.extend(crate::schema::access::u32s(&b, "grasp_id").unwrap());
            Ok(())
        })
        .unwrap();
        assert_eq!(keys, (0..9).collect::<Vec<u32>>());
        let e = stream_batches::<IoError>(&loc, None, Some(&["nope"]), |_| Ok(()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing column 'nope'"), "{e}");
    }

    #[test]
    fn failed_write_leaves_no_target() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.parquet");
        {
            let mut w =
                TableWriter::create(&Location::Path(target.clone()), grasps::spec().schema())
                    .unwrap();
            w.write(&grasps::to_batch(&sample(3))).unwrap();
            // dropped without finish(): as on an error path
        }
        assert!(!target.exists());
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "temporary file removed on drop"
        );
    }
}
