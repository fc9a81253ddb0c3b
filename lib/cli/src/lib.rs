//! # defgrasp-cli
//!
//! Plumbing shared by the stage binaries, so each binary stays a short file:
//! - argument groups for `clap` ([`InputArg`], [`OutputArg`], [`SeedArg`], [`ThreadsArg`],
//!   [`QuietArg`], [`ShardArg`]);
//! - [`run_main`]: prints `<stage>: error: <what>: <cause>` and maps failures to exit statuses
//!   (0 ok, 1 internal failure, 2 bad usage or bad input; a broken pipe exits 0 quietly);
//! - [`progress`]: `indicatif` bars on stderr, hidden off a terminal or with `--quiet`;
//! - [`ensure_torch_env`]: re-executes a libtorch binary with `OMP_WAIT_POLICY=PASSIVE` (and
//!   huge-page tensors) set before libtorch loads.
//!
//! Library crates never depend on this one.

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::Args;
use defgrasp_core::{IoError, Location, Shard};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

pub use anyhow;
pub use clap;
pub use indicatif;

/// `-i/--input PATH` (`-` = Arrow IPC stream on stdin).
#[derive(Debug, Clone, Args)]
pub struct InputArg {
    /// Input table: .parquet, .arrow, a directory of .parquet shards, or - for an Arrow IPC stream on stdin.
    #[arg(short = 'i', long = "input", value_name = "PATH", default_value = "-")]
    pub input: Location,
}

/// `-o/--output PATH` (`-` = Arrow IPC stream on stdout).
#[derive(Debug, Clone, Args)]
pub struct OutputArg {
    /// Output table: .parquet or .arrow (written atomically), or - for an Arrow IPC stream on stdout.
    #[arg(short = 'o', long = "output", value_name = "PATH", default_value = "-")]
    pub output: Location,
}

/// `--seed N`.
#[derive(Debug, Clone, Args)]
pub struct SeedArg {
    /// Seed for every random choice; the same inputs and seed give the same outputs at any thread count.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub seed: u64,
}

/// `-j/--threads N`.
#[derive(Debug, Clone, Args)]
pub struct ThreadsArg {
    /// Worker threads (default: all cores).
    #[arg(short = 'j', long = "threads", value_name = "N")]
    pub threads: Option<usize>,
}

impl ThreadsArg {
    /// Sizes the global rayon pool; call once, before any parallel work.
    pub fn init(&self) -> anyhow::Result<()> {
        if let Some(n) = self.threads {
            if n == 0 {
                return Err(UsageError("-j/--threads must be at least 1".into()).into());
            }
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build_global()
                .map_err(|e| anyhow::anyhow!(e))?;
        }
        Ok(())
    }
}

/// `-q/--quiet`.
#[derive(Debug, Clone, Args)]
pub struct QuietArg {
    /// No progress bar and no summary line on stderr.
    #[arg(short = 'q', long)]
    pub quiet: bool,
}

/// `--shard K/N`.
#[derive(Debug, Clone, Args)]
pub struct ShardArg {
    /// Process only the K-th of N deterministic slices of the rows (round-robin), for cluster job arrays.
    #[arg(long, value_name = "K/N", default_value = "0/1")]
    pub shard: Shard,
}

/// A usage or input error raised by a binary's own checks: exit status 2.
#[derive(Debug)]
pub struct UsageError(pub String);

impl std::error::Error for UsageError {}

impl std::fmt::Display for UsageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Returns a bad-input error (exit status 2) with the message given.
pub fn bad_input(msg: impl Into<String>) -> anyhow::Error {
    UsageError(msg.into()).into()
}

/// How a failure maps to an exit status.
fn classify(e: &anyhow::Error) -> Option<u8> {
    for cause in e.chain() {
        if let Some(io) = cause.downcast_ref::<IoError>() {
            return match io {
                IoError::BrokenPipe => None,
                _ if io.is_bad_input() => Some(2),
                _ => Some(1),
            };
        }
        if cause.downcast_ref::<UsageError>().is_some() {
            return Some(2);
        }
        if let Some(ioe) = cause.downcast_ref::<std::io::Error>()
            && ioe.kind() == std::io::ErrorKind::BrokenPipe
        {
            return None;
        }
    }
    Some(1)
}

/// Runs a stage's `run` and turns its result into an exit status, printing one error line.
pub fn run_main(stage: &str, run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => match classify(&e) {
            None => ExitCode::SUCCESS,
            Some(code) => {
                eprintln!("{stage}: error: {e:#}");
                ExitCode::from(code)
            }
        },
    }
}

/// A progress bar on stderr (hidden when stderr is not a terminal or `quiet`), with rate and ETA.
pub fn progress(len: u64, what: &str, quiet: bool) -> ProgressBar {
    let pb = ProgressBar::new(len);
    if quiet || !std::io::stderr().is_terminal() {
        pb.set_draw_target(ProgressDrawTarget::hidden());
    }
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>10} [{bar:30}] {pos}/{len} {msg} ({per_sec}, ETA {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

/// Prints a summary line on stderr unless quiet.
pub fn summary(stage: &str, quiet: bool, line: impl std::fmt::Display) {
    if !quiet {
        eprintln!("{stage}: {line}");
    }
}

/// Writes a text file (a Markdown report, a list for Makefiles) atomically, as the tables are
/// written ([`defgrasp_core::atomic`]).
pub fn write_text_atomically(path: &std::path::Path, text: &str) -> std::io::Result<()> {
    defgrasp_core::atomic::write_atomically(path, |p| std::fs::write(p, text), |e| e)
}

/// The environment libtorch binaries run best with, each applied only where the user has not set it:
/// - `OMP_WAIT_POLICY=PASSIVE`: libtorch's OpenMP reads it when it loads, before `main` runs;
///   spinning worker threads stall 2-thread runs on virtual machines;
/// - `THP_MEM_ALLOC_ENABLE=1`: libtorch's CPU allocator backs large tensors with transparent huge
///   pages, which halves the page-fault time of a forward pass's short-lived activations.
pub const TORCH_ENV: [(&str, &str); 2] = [
    ("OMP_WAIT_POLICY", "PASSIVE"),
    ("THP_MEM_ALLOC_ENABLE", "1"),
];

/// Re-executes this binary with [`TORCH_ENV`] when any of it is unset (and nothing else
/// changed), since libtorch reads it before `main` runs. Call first thing in `main`.
pub fn ensure_torch_env() {
    let missing: Vec<(&str, &str)> = TORCH_ENV
        .iter()
        .copied()
        .filter(|(k, _)| std::env::var_os(k).is_none())
        .collect();
    if missing.is_empty() {
        return;
    }
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        if let Ok(exe) = std::env::current_exe() {
            let err = std::process::Command::new(exe)
                .args(std::env::args_os().skip(1))
                .envs(missing)
                .exec();
            // exec only returns on failure: carry on with libtorch's defaults.
            eprintln!("warning: could not re-execute with {TORCH_ENV:?}: {err}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_statuses() {
        let bad = anyhow::Error::from(IoError::Read {
            path: "x.parquet".into(),
            cause: "empty".into(),
        });
        assert_eq!(classify(&bad), Some(2));
        assert_eq!(classify(&bad_input("nope")), Some(2));
        assert_eq!(classify(&anyhow::anyhow!("solver exploded")), Some(1));
        assert_eq!(classify(&anyhow::Error::from(IoError::BrokenPipe)), None);
        let ctx = anyhow::Error::from(IoError::Read {
            path: "a".into(),
            cause: "b".into(),
        })
        .context("loading objects");
        assert_eq!(classify(&ctx), Some(2));
    }
}
