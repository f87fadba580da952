//! File writes that never leave a half-written file under the final name (checkpoints,
//! predictions, weights): the lowest layer, so every module that saves something can use it.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{RwLock, RwLockWriteGuard};
use std::time::{Duration, Instant};

/// Every atomic write holds a read lock from before its temp file exists until it is renamed
/// or removed; [`close_writes`] takes the write lock, so an exit that cleans up temp files
/// never races a write that is creating one.
static WRITES: RwLock<()> = RwLock::new(());
/// Set by [`close_writes`]: later writes are refused.
static CLOSED: AtomicBool = AtomicBool::new(false);

/// Refuse every later [`write_atomic`] and wait up to `wait` for those in flight to finish
/// (renamed or removed). The guard, while held, keeps any write from starting; `None` when
/// the wait ran out (a write is still going: its temp file may remain).
pub fn close_writes(wait: Duration) -> Option<RwLockWriteGuard<'static, ()>> {
    CLOSED.store(true, Ordering::SeqCst);
    let end = Instant::now() + wait;
    loop {
        match WRITES.try_write() {
            Ok(g) => return Some(g),
            Err(std::sync::TryLockError::Poisoned(e)) => return Some(e.into_inner()),
            Err(std::sync::TryLockError::WouldBlock) if Instant::now() < end => {
                std::thread::sleep(Duration::from_millis(2))
            }
            Err(std::sync::TryLockError::WouldBlock) => return None,
        }
    }
}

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
    let _writing = WRITES.read().unwrap_or_else(|e| e.into_inner());
    anyhow::ensure!(
        !CLOSED.load(Ordering::SeqCst),
        "{} was not written: the process is exiting",
        path.display()
    );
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
