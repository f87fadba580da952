//! File writes that never leave a half-written file under the final name (checkpoints,
//! predictions, weights): the lowest layer, so every module that saves something can use it.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;

/// The pid in a temp file name of [`write_atomic`] (`.NAME.tmpPID`), if `name` is one.
pub fn temp_file_pid(name: &str) -> Option<u32> {
    let rest = name.strip_prefix('.')?;
    let (stem, pid) = rest.rsplit_once(".tmp")?;
    if stem.is_empty() || pid.is_empty() || !pid.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    pid.parse().ok()
}

/// Write a file atomically: temp file in the same folder, fsync, rename over the target.
/// When any step fails (disk full, a directory in the way) the temp file is removed and the
/// target is left as it was.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |tmp| {
        let mut f =
            std::fs::File::create(tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("writing {}", tmp.display()))?;
        f.sync_all()
            .with_context(|| format!("syncing {}", tmp.display()))
    })
}

/// [`write_atomic`] for writers that create the file themselves (the HDF5 library): `write`
/// creates and completes the temp file at the path it is given, which is then renamed over
/// `path`; on any failure the temp file is removed and `path` is untouched.
pub fn write_atomic_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("out"),
        std::process::id()
    ));
    let done = write(&tmp).and_then(|_| {
        std::fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
    });
    if let Err(e) = done {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.context(format!(
            "{} was not written (left as it was)",
            path.display()
        )));
    }
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}
