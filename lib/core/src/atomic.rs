//! Files that appear whole or not at all. Every file a stage writes (tables, models, reports,
//! pictures, meshes) goes through a hidden temporary file beside its target,
//! `.<target name>.<pid>.<random>.partial` (with the target's extension appended where the writer
//! picks its format by it, `….partial.png`), renamed over the target only when complete: an
//! error, a panic or a `kill -9` never leaves a partial file at the target. A temporary file a
//! killed process left behind is removed by the next writer of the same target.

use std::io;
use std::path::{Path, PathBuf};

use tempfile::{NamedTempFile, TempPath};

/// With this environment variable set, a writer stops for good just before it renames its
/// finished temporary file over the target: the worst moment for a `kill -9`, which the crash
/// tests use to show that nothing appears at the target.
pub const PAUSE_BEFORE_RENAME: &str = "DEFGRASP_PAUSE_BEFORE_RENAME";

/// The directory a target path lies in (`.` for a bare name).
pub fn parent_dir(target: &Path) -> PathBuf {
    match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// A new, empty hidden temporary file beside `target` (see the module docs), after removing the
/// stale ones of the same target; with `keep_extension`, its name ends in the target's extension.
pub(crate) fn temp_beside(target: &Path, keep_extension: bool) -> io::Result<NamedTempFile> {
    let dir = parent_dir(target);
    let name = target.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    remove_stale_partials(&dir, Some(name));
    let suffix = match target.extension().and_then(|e| e.to_str()) {
        Some(ext) if keep_extension => format!(".partial.{ext}"),
        _ => ".partial".to_string(),
    };
    tempfile::Builder::new()
        .prefix(&format!(".{name}.{}.", std::process::id()))
        .suffix(&suffix)
        .tempfile_in(&dir)
}

/// Moves a finished temporary file over `target`, with the usual 0644 permissions (temporary
/// files are created 0600; the umask is not knowable without libc, and outputs are not secrets).
pub(crate) fn persist(tmp: TempPath, target: &Path) -> io::Result<()> {
    if std::env::var_os(PAUSE_BEFORE_RENAME).is_some() {
        eprintln!(
            "{PAUSE_BEFORE_RENAME}: '{}' written, pausing before the rename",
            tmp.display()
        );
        loop {
            std::thread::sleep(std::time::Duration::from_secs(1));
        }
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(target).map_err(|e| e.error)
}

/// Writes `target` atomically: `write` writes the file at the path it is given (a hidden
/// temporary file beside `target`, with its extension); the file is renamed over `target` when
/// `write` succeeds and removed when it fails or panics. `io_err` turns a failure to create or
/// rename the temporary file into the caller's error (which names the target its own way).
pub fn write_atomically<E>(
    target: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
    io_err: impl Fn(io::Error) -> E,
) -> Result<(), E> {
    let tmp = temp_beside(target, true).map_err(&io_err)?.into_temp_path();
    write(&tmp)?;
    persist(tmp, target).map_err(io_err)
}

/// Removes the temporary files in `dir` (of the target named `name`, or of any target) whose
/// process no longer runs (Linux, where `/proc` tells; elsewhere nothing is removed).
pub fn remove_stale_partials(dir: &Path, name: Option<&str>) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name();
        let Some(file) = file.to_str() else { continue };
        if let Some(pid) = partial_pid(file, name)
            && pid != std::process::id()
            && !Path::new(&format!("/proc/{pid}")).exists()
        {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// The pid in the name of a temporary file of [`temp_beside`] (of target `name`, if given).
fn partial_pid(file: &str, name: Option<&str>) -> Option<u32> {
    let rest = file.strip_prefix('.')?;
    // `<name>.<pid>.<random>.partial[.<ext>]`
    let (body, tail) = rest.rsplit_once(".partial")?;
    let extension_only = tail
        .strip_prefix('.')
        .is_some_and(|ext| !ext.is_empty() && !ext.contains('.'));
    if !(tail.is_empty() || extension_only) {
        return None;
    }
    let (head, _random) = body.rsplit_once('.')?;
    let (target, pid) = head.rsplit_once('.')?;
    if name.is_some_and(|n| n != target) {
        return None;
    }
    pid.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporary_names_carry_the_target_and_the_pid() {
        assert_eq!(
            partial_pid(".g.parquet.4194304.abc123.partial", Some("g.parquet")),
            Some(4194304)
        );
        assert_eq!(
            partial_pid(".g.parquet.4194304.abc123.partial", None),
            Some(4194304)
        );
        assert_eq!(
            partial_pid(".g.parquet.4194304.abc123.partial", Some("h.parquet")),
            None
        );
        assert_eq!(
            partial_pid(".loss.png.77.x1.partial.png", Some("loss.png")),
            Some(77)
        );
        assert_eq!(partial_pid(".loss.png.77.x1.partial.png.bak", None), None);
        assert_eq!(partial_pid("g.parquet", None), None);
        assert_eq!(partial_pid(".hidden", None), None);
    }

    #[test]
    fn a_failed_write_leaves_nothing_and_a_good_one_the_target_alone() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("report.md");
        let r = write_atomically(
            &target,
            |p| {
                assert_eq!(p.extension().unwrap(), "md");
                std::fs::write(p, "half")?;
                Err(io::Error::other("disk full"))
            },
            |e| e,
        );
        assert!(r.is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        write_atomically(&target, |p| std::fs::write(p, "whole"), |e| e).unwrap();
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("report.md")]);
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "whole");
        // a dead process's partial file of this target goes at the next write
        let stale = dir.path().join(".report.md.4194304.zz.partial.md");
        std::fs::write(&stale, "x").unwrap();
        write_atomically(&target, |p| std::fs::write(p, "again"), |e| e).unwrap();
        assert!(!stale.exists());
    }
}
