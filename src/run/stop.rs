//! A graceful stop of a training run on SIGINT (Ctrl-C) or SIGTERM.
//!
//! While the training loop runs ([`Armed`]), the first signal only raises a flag: the loop
//! finishes the step it is in, all ranks agree on the flag at the next step ([`agreed`], one
//! all-reduce of two counts), and rank 0 writes `last.safetensors` at that position (mid-epoch
//! too) before the command exits with 128 + the signal number (130, 143). An epoch's validation
//! asks the same before each of its batches and stops there; the checkpoint is then at the end
//! of that epoch's training, so that the resumed run validates it. A second signal, or a first
//! one outside the loop (data still loading, the final evaluation), exits at once:
//! a file write in flight is let finish (up to 10 s) and no new one starts, this process's
//! temp files (`.NAME.tmpPID`, see [`crate::files::write_atomic`]) in the run directory are
//! removed, and since every file is written by rename, no file under its final name is ever
//! half-written.
//!
//! The signals are received by a thread (`signal-hook`'s iterator), not in a signal handler,
//! so the cleanup runs as ordinary code.

use crate::dist::Collective;
use anyhow::{Context, Result};
use signal_hook::consts::{SIGINT, SIGTERM};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::sync::{Mutex, OnceLock};

/// The first signal received (0: none).
static PENDING: AtomicI32 = AtomicI32::new(0);
/// The training loop is running: the first signal stops it at the next step.
static ARMED: AtomicBool = AtomicBool::new(false);
/// Folders whose temp files of this process are removed on an immediate exit.
static DIRS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

/// The name of a stop signal.
pub fn signal_name(sig: i32) -> &'static str {
    match sig {
        SIGINT => "SIGINT",
        SIGTERM => "SIGTERM",
        _ => "a signal",
    }
}

/// Start receiving SIGINT and SIGTERM (once per process; later calls do nothing). Before
/// this, the signals keep their default action (the process ends at once).
pub fn install() -> Result<()> {
    static DONE: OnceLock<()> = OnceLock::new();
    if DONE.get().is_some() {
        return Ok(());
    }
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])
        .context("installing the SIGINT/SIGTERM handlers")?;
    std::thread::Builder::new()
        .name("stop-signals".into())
        .spawn(move || {
            for sig in signals.forever() {
                let first = PENDING
                    .compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst)
                    .is_ok();
                if first && ARMED.load(Ordering::SeqCst) {
                    eprintln!(
                        "\n{}: stopping after the current step (or validation batch) and \
                         writing last.safetensors (send it again to exit at once)",
                        signal_name(sig)
                    );
                    continue;
                }
                exit_now(sig);
            }
        })
        .context("starting the signal thread")?;
    let _ = DONE.set(());
    Ok(())
}

/// Remove this process's temp files in the registered folders and exit with 128 + `sig`.
fn exit_now(sig: i32) -> ! {
    // A write in flight finishes first (renamed, or removed on failure) and no new one
    // starts, so the scan below cannot miss a temp file being created.
    let _closed = crate::files::close_writes(std::time::Duration::from_secs(10));
    let pid = std::process::id();
    let dirs = DIRS.lock().map(|d| d.clone()).unwrap_or_default();
    for d in dirs {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if crate::files::temp_file_pid(&name) == Some(pid) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    eprintln!(
        "\n{}: exiting at once (files are written by rename: none is left half-written)",
        signal_name(sig)
    );
    signal_hook::low_level::exit(128 + sig)
}

/// The signal received so far in this process, if any (this rank only).
pub fn pending() -> Option<i32> {
    match PENDING.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// Whether any rank received a stop signal: every rank calls this at the same point of the
/// loop (before each step) and gets the same answer, SIGTERM winning over SIGINT. One
/// all-reduce of two counts with several ranks; nothing with one.
pub fn agreed(coll: &dyn Collective) -> Option<i32> {
    let mine = pending();
    if coll.size() == 1 {
        return mine;
    }
    let mut v = [
        (mine == Some(SIGINT)) as u64,
        (mine == Some(SIGTERM)) as u64,
    ];
    coll.sum_counts(&mut v);
    if v[1] > 0 {
        Some(SIGTERM)
    } else if v[0] > 0 {
        Some(SIGINT)
    } else {
        None
    }
}

/// While alive, the first signal stops the training loop at the next step instead of ending
/// the process; `dir` (the run directory) is cleaned of this process's temp files on an
/// immediate exit.
pub struct Armed {
    dir: PathBuf,
}

impl Armed {
    pub fn new(dir: &Path) -> Armed {
        if let Ok(mut d) = DIRS.lock() {
            d.push(dir.to_path_buf());
        }
        ARMED.store(true, Ordering::SeqCst);
        Armed {
            dir: dir.to_path_buf(),
        }
    }
}

impl Drop for Armed {
    fn drop(&mut self) {
        ARMED.store(false, Ordering::SeqCst);
        if let Ok(mut d) = DIRS.lock() {
            if let Some(i) = d.iter().position(|p| *p == self.dir) {
                d.remove(i);
            }
        }
    }
}

/// The outcome of a command stopped by a signal: its message says where the run stopped and
/// how to continue it; the process exits with [`Stopped::exit_code`].
#[derive(Debug)]
pub struct Stopped {
    pub signal: i32,
    pub message: String,
}

impl Stopped {
    /// 128 + the signal number, as a shell reports a process ended by it (130, 143).
    pub fn exit_code(&self) -> i32 {
        128 + self.signal
    }
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Stopped {}

/// `args` as one shell command line (each argument quoted where the shell would split or
/// expand it).
pub fn shell_command<S: AsRef<str>>(args: &[S]) -> String {
    let quote = |a: &str| {
        let plain = !a.is_empty()
            && a.bytes()
                .all(|b| b.is_ascii_alphanumeric() || b"-_./:=,+@%".contains(&b));
        if plain {
            a.to_string()
        } else {
            format!("'{}'", a.replace('\'', r"'\''"))
        }
    };
    args.iter()
        .map(|a| quote(a.as_ref()))
        .collect::<Vec<_>>()
        .join(" ")
}
