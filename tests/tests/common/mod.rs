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

/// The sorted names of the entries of `dir`.
pub fn names_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Runs `cmd` with the writers' pause-before-rename hook (`defgrasp_core::io`) and SIGKILLs it
/// once it says its table is complete in the temporary file: the worst moment for a kill.
pub fn kill_at_rename_pause(mut cmd: Command) {
    use std::io::BufRead;
    let mut child = cmd
        .env(defgrasp_core::io::PAUSE_BEFORE_RENAME, "1")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {cmd:?}: {e}"));
    let mut err = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut said = String::new();
    loop {
        let mut line = String::new();
        let n = err.read_line(&mut line).unwrap();
        said.push_str(&line);
        assert!(n > 0, "{cmd:?} ended without pausing:\n{said}");
        if line.contains("pausing before the rename") {
            break;
        }
    }
    child.kill().unwrap();
    assert!(!child.wait().unwrap().success(), "{cmd:?} was killed");
}

/// Runs `stage args...` in `dir` writing `target` into `dir/out`, on which a tmpfs of `kib` KiB
/// is mounted in a user and mount namespace of the test's own (`unshare`, as root or not): a
/// full disk without touching the machine's. Asserts a failure with one line of error naming
/// `target` and the cause, and nothing left in `out`.
pub fn expect_full_disk(dir: &Path, kib: u32, stage: &str, args: &[&str], target: &str) {
    let script = format!(
        "mount -t tmpfs -o size={kib}k tmpfs out || exit 99; {} {}; rc=$?; echo left: $(ls -A out); exit $rc",
        bin(stage).display(),
        args.join(" ")
    );
    let out = Command::new("unshare")
        .args(["--map-root-user", "--mount", "sh", "-c", &script])
        .current_dir(dir)
        .output()
        .unwrap_or_else(|e| panic!("running unshare (util-linux): {e}"));
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert_ne!(
        out.status.code(),
        Some(99),
        "could not mount a tmpfs: {stderr}"
    );
    assert!(
        !out.status.success(),
        "{stage} succeeded on a full disk: {stderr}"
    );
    assert!(
        stderr.contains(target) && stderr.contains("No space left on device"),
        "the error names the file and the cause: {stderr}"
    );
    assert_eq!(
        stderr.trim().lines().count(),
        1,
        "one line of error: {stderr}"
    );
    assert_eq!(
        stdout.trim(),
        "left:",
        "nothing left on the full disk: {stdout}"
    );
}

/// `make -C <project> <target> DEMO=<demo> BIN=<built stages> DEMO_BUILD= <vars>` with the
/// caller's make flags removed (a test run under make must not join its job server); panics with
/// the whole log unless it succeeds, else returns it.
pub fn make_demo_target(target: &str, demo: &Path, vars: &[&str]) -> String {
    let out = Command::new("make")
        .arg("-C")
        .arg(manifest_dir().join(".."))
        .arg(target)
        .arg(format!("DEMO={}", demo.display()))
        .arg(format!("BIN={}", bin_dir().display()))
        .arg("DEMO_BUILD=")
        .args(vars)
        .env_remove("MAKEFLAGS")
        .env_remove("MFLAGS")
        .env_remove("MAKELEVEL")
        .output()
        .unwrap();
    let log = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "make {target} failed:\n{log}");
    log
}

/// The Python of the environment `make setup` installs (`$VIRTUAL_ENV`, which the Makefile
/// exports), else `python3`.
pub fn venv_python() -> PathBuf {
    std::env::var_os("VIRTUAL_ENV")
        .map(|v| PathBuf::from(v).join("bin").join("python"))
        .unwrap_or_else(|| "python3".into())
}
