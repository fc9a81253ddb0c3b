//! # defgrasp-core
//!
//! What every stage shares:
//! - [`schema`]: the pipeline's tables (`objects`, `grasps`, `sims`, `graphs`, `preds`,
//!   `metrics`) as Arrow schemas with typed rows, and a check that names the first missing or
//!   mistyped column;
//! - [`io`]: [`io::read_table`] / [`io::TableWriter`] over Parquet, Arrow IPC files, Arrow IPC
//!   streams on stdin/stdout (`-`) and directories of Parquet shards, with atomic writes;
//! - [`provenance`]: stage, version, seed, command line and inputs in each file's metadata;
//! - [`rng`]: seeded random streams derived from (seed, row key);
//! - [`shard`]: `--shard K/N` slices.
//!
//! ```
//! use defgrasp_core::{io, schema::grasps};
//! let dir = tempfile::tempdir().unwrap();
//! let out = io::Location::Path(dir.path().join("g.parquet"));
//! io::write_table(&out, &grasps::to_batch(&[])).unwrap();
//! let rows = io::read_rows(&out, &grasps::spec(), grasps::from_batch).unwrap();
//! assert!(rows.is_empty());
//! ```
//!
//! It does no geometry, physics or learning, and has no command-line code.

pub mod atomic;
pub mod io;
pub mod parts;
pub mod provenance;
pub mod rng;
pub mod schema;
pub mod shard;

pub use io::{IoError, Location, Table, TableWriter};
pub use provenance::Provenance;
pub use shard::Shard;
