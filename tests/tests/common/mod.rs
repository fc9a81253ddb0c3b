//! Shared helpers for the end-to-end tests: a fresh work directory per test and a command runner
//! that dumps argv, status, stdout and stderr loudly on failure.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

/// The `tests` package directory: cargo's run-time `CARGO_MANIFEST_DIR` (it sets it for tests),
/// else the compile-time one. A test binary reused from a checkout at another path keeps that
/// path in its compile-time value.
pub fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}

/// `target/<profile>/` of the running test executable (`target/<profile>/deps/<test>`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>")
        .to_path_buf()
}

/// Path of a stage binary; panics with a hint when it has not been built.
pub fn bin(stage: &str) -> PathBuf {
    let p = bin_dir().join(stage);
    assert!(
        p.exists(),
        "{} is not built: run `cargo build --release --bins` (make test does)",
        p.display()
    );
    p
}

/// A fresh temporary directory that commands run in.
pub struct Workdir {
    pub dir: tempfile::TempDir,
}

/// What a command did, printed in full when an expectation fails.
pub struct Run {
    pub argv: String,
    pub output: Output,
}

impl Run {
    pub fn stdout(&self) -> String {
        String::from_utf8_lossy(&self.output.stdout).into_owned()
    }
    pub fn stderr(&self) -> String {
        String::from_utf8_lossy(&self.output.stderr).into_owned()
    }
    pub fn code(&self) -> Option<i32> {
        self.output.status.code()
    }
    fn dump(&self) -> String {
        format!(
            "\n=== argv: {}\n=== status: {:?}\n=== stdout ({} bytes):\n{}\n=== stderr:\n{}\n",
            self.argv,
            self.output.status,
            self.output.stdout.len(),
            if self.output.stdout.len() > 4000 {
                "<binary or long>".into()
            } else {
                self.stdout()
            },
            self.stderr()
        )
    }
    /// Asserts exit status 0.
    pub fn ok(self) -> Self {
        assert!(
            self.output.status.success(),
            "command failed:{}",
            self.dump()
        );
        self
    }
    /// Asserts a specific exit status.
    pub fn status(self, code: i32) -> Self {
        assert_eq!(
            self.code(),
            Some(code),
            "unexpected exit status:{}",
            self.dump()
        );
        self
    }
    /// Asserts that stderr contains `needle`.
    pub fn stderr_has(self, needle: &str) -> Self {
        assert!(
            self.stderr().contains(needle),
            "stderr lacks {needle:?}:{}",
            self.dump()
        );
        self
    }
}

impl Workdir {
    pub fn new() -> Self {
        Workdir {
            dir: tempfile::tempdir().expect("temp dir"),
        }
    }
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }
    /// Runs `stage args...` in the work dir with an empty environment apart from PATH and HOME
    /// (so the binaries must not need LD_LIBRARY_PATH or anything else).
    pub fn run(&self, stage: &str, args: &[&str]) -> Run {
        self.run_with_stdin(stage, args, None)
    }
    pub fn run_with_stdin(&self, stage: &str, args: &[&str], stdin: Option<&Path>) -> Run {
        let mut cmd = Command::new(bin(stage));
        cmd.args(args).current_dir(self.dir.path()).env_clear();
        for k in ["PATH", "HOME"] {
            if let Some(v) = std::env::var_os(k) {
                cmd.env(k, v);
            }
        }
        cmd.stdin(match stdin {
            Some(p) => {
                Stdio::from(std::fs::File::open(self.dir.path().join(p)).expect("stdin file"))
            }
            None => Stdio::null(),
        });
        let argv = format!("{stage} {}", args.join(" "));
        let output = cmd
            .output()
            .unwrap_or_else(|e| panic!("running {argv}: {e}"));
        Run { argv, output }
    }
    /// Starts `stage args...` as [`Workdir::run`] would, without waiting (stdout and stderr
    /// discarded), for tests that kill it.
    pub fn spawn(&self, stage: &str, args: &[&str]) -> std::process::Child {
        let mut cmd = Command::new(bin(stage));
        cmd.args(args).current_dir(self.dir.path()).env_clear();
        for k in ["PATH", "HOME"] {
            if let Some(v) = std::env::var_os(k) {
                cmd.env(k, v);
            }
        }
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {stage}: {e}"))
    }
    /// Runs `a | b` (both with their args), returning b's result.
    pub fn pipe(&self, a: (&str, &[&str]), b: (&str, &[&str])) -> Run {
        let first = self.run(a.0, a.1).ok();
        let tmp = self.path(".pipe.arrows");
        std::fs::write(&tmp, &first.output.stdout).unwrap();
        self.run_with_stdin(b.0, b.1, Some(Path::new(".pipe.arrows")))
    }
    /// The names of the files in the work dir (sorted).
    pub fn files(&self) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(self.dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }
}
