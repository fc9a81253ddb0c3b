//! The Slurm recipe: a dry run prints the job array of femsim shards and the dependent graphify
//! job; a submission through a stand-in `sbatch` passes the same commands.

mod common;

use std::path::PathBuf;
use std::process::Command;

fn script() -> PathBuf {
    common::manifest_dir().join("../pipelines/slurm/submit.sh")
}

#[test]
fn dry_run_prints_the_array_and_the_dependent_graphify() {
    let out = Command::new("bash")
        .arg(script())
        .args([
            "--dry-run",
            "--shards",
            "8",
            "--youngs",
            "5e4,5e5",
            "objects.parquet",
            "grasps.parquet",
            "/scratch/run",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 3, "{stdout}");
    assert!(
        lines[1].starts_with("sbatch ")
            && lines[1].contains("--array 0-7")
            && lines[1].contains("femsim.sbatch"),
        "{stdout}"
    );
    assert!(
        lines[1].contains("5e4\\,5e5"),
        "moduli passed as one argument: {stdout}"
    );
    assert!(
        lines[2].contains("--dependency afterok:")
            && lines[2].contains("graphify")
            && lines[2].contains("/scratch/run/sims"),
        "{stdout}"
    );
}

#[test]
fn cpus_memory_and_time_per_task_are_options() {
    let run = |extra: &[&str]| {
        let mut a = vec!["--dry-run", "--shards", "2"];
        a.extend_from_slice(extra);
        a.extend(["o.parquet", "g.parquet", "/scratch/run"]);
        Command::new("bash")
            .arg(script())
            .args(&a)
            .output()
            .unwrap()
    };
    let out = run(&[
        "--cpus-per-task",
        "1",
        "--mem",
        "2G",
        "--time-femsim",
        "00:30:00",
        "--time-graphify",
        "00:10:00",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    let lines: Vec<&str> = stdout.lines().collect();
    for (l, time) in [(lines[1], "00:30:00"), (lines[2], "00:10:00")] {
        assert!(
            l.contains("--cpus-per-task 1") && l.contains("--mem 2G"),
            "{l}"
        );
        assert!(l.contains(&format!("--time {time}")), "{l}");
    }
    // by default the CPUs fit this machine (at most 4)
    let out = run(&[]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let n = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(4);
    assert!(
        stdout.contains(&format!("--cpus-per-task {n} ")),
        "{stdout}"
    );
    // a bad count is refused
    let out = run(&["--cpus-per-task", "zero"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--cpus-per-task"));
}

#[test]
fn submission_goes_through_sbatch() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("sbatch.log");
    let fake = dir.path().join("sbatch");
    std::fs::write(
        &fake,
        format!(
            "#!/usr/bin/env bash\necho \"$@\" >> {}\necho 4242\n",
            log.display()
        ),
    )
    .unwrap();
    Command::new("chmod").arg("+x").arg(&fake).status().unwrap();
    for f in ["objects.parquet", "grasps.parquet"] {
        std::fs::write(dir.path().join(f), b"x").unwrap();
    }
    let path = format!(
        "{}:{}",
        dir.path().display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let out = Command::new("bash")
        .arg(script())
        .args(["--shards", "3", "objects.parquet", "grasps.parquet", "run"])
        .current_dir(dir.path())
        .env("PATH", path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let calls = std::fs::read_to_string(&log).unwrap();
    let calls: Vec<&str> = calls.lines().collect();
    assert_eq!(calls.len(), 2, "{calls:?}");
    assert!(calls[0].contains("--array 0-2"));
    assert!(
        calls[1].contains("--dependency afterok:4242"),
        "graphify waits for the array job: {calls:?}"
    );
    assert!(dir.path().join("run/sims").is_dir() && dir.path().join("run/logs").is_dir());
    // bad usage: exit 2
    let bad = Command::new("bash")
        .arg(script())
        .args(["--shards", "0", "a", "b", "c"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
}
