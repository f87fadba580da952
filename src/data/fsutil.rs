//! Opening input files: only regular files are read. A FIFO, socket or device given as a data
//! or map file would block the loader forever (or stream without end), so every reader of the
//! data module opens its files through these helpers, which refuse such paths by name.

use anyhow::{bail, Context, Result};
use std::fs::{File, Metadata};
use std::io::Read;
use std::path::Path;

/// What a non-regular file is, for the error message.
fn kind_of(md: &Metadata) -> &'static str {
    let ft = md.file_type();
    if ft.is_dir() {
        return "a directory";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() {
            return "a FIFO";
        }
        if ft.is_socket() {
            return "a socket";
        }
        if ft.is_char_device() {
            return "a character device";
        }
        if ft.is_block_device() {
            return "a block device";
        }
    }
    "not a plain file"
}

/// Fails unless `path` (symbolic links followed) is a regular file.
pub fn check_regular(path: &Path) -> Result<()> {
    let md = std::fs::metadata(path).with_context(|| format!("reading {}", path.display()))?;
    if !md.is_file() {
        bail!("{}: not a regular file ({})", path.display(), kind_of(&md));
    }
    Ok(())
}

/// True when `path` (symbolic links followed) is a regular file.
pub fn is_regular(path: &Path) -> bool {
    std::fs::metadata(path).is_ok_and(|m| m.is_file())
}

/// Opens a regular file for reading; anything else is refused before it is opened (opening a
/// FIFO blocks until a writer appears). Checked again on the open handle, in case the path was
/// replaced in between.
pub fn open_regular(path: &Path) -> Result<File> {
    check_regular(path)?;
    let f = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let md = f
        .metadata()
        .with_context(|| format!("reading {}", path.display()))?;
    if !md.is_file() {
        bail!("{}: not a regular file ({})", path.display(), kind_of(&md));
    }
    Ok(f)
}

/// The bytes of a regular file.
pub fn read_regular(path: &Path) -> Result<Vec<u8>> {
    let mut f = open_regular(path)?;
    let mut v = Vec::new();
    f.read_to_end(&mut v)
        .with_context(|| format!("reading {}", path.display()))?;
    Ok(v)
}

/// The UTF-8 text of a regular file.
pub fn read_regular_to_string(path: &Path) -> Result<String> {
    let mut f = open_regular(path)?;
    let mut s = String::new();
    f.read_to_string(&mut s)
        .with_context(|| format!("reading {}", path.display()))?;
    Ok(s)
}
