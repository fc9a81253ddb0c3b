//! A writer killed with SIGKILL mid-table leaves nothing at the target path.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn example(name: &str) -> PathBuf {
    // target/<profile>/deps/kill-<hash> → target/<profile>/examples/<name>
    let exe = std::env::current_exe().unwrap();
    exe.parent()
        .unwrap()
        .parent()
        .unwrap()
        .join("examples")
        .join(name)
}

#[test]
fn sigkill_while_writing_leaves_no_output() {
    let bin = example("slow_write");
    assert!(
        bin.exists(),
        "{} not built (cargo test builds examples)",
        bin.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("out.parquet");
    let mut child = Command::new(&bin)
        .args([target.to_str().unwrap(), "1000", "50"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // wait until it has written at least a few batches
    let start = Instant::now();
    loop {
        let partial = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .any(|e| {
                e.file_name().to_string_lossy().ends_with(".partial")
                    && e.metadata().map(|m| m.len() > 10_000).unwrap_or(false)
            });
        if partial || start.elapsed() > Duration::from_secs(30) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(
        !target.exists(),
        "a killed writer left a file at the target path"
    );
    // whatever it left is a hidden partial file, which readers of a shard directory skip
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        left.iter()
            .all(|n| n.starts_with('.') && n.ends_with(".partial")),
        "{left:?}"
    );
    assert!(!left.is_empty(), "the writer never started writing");
}
