//! Files written whole or not at all: a crash mid-write leaves the previous file (or none), never
//! a truncated one; and the lock that keeps two processes out of one run folder.

use anyhow::{Context, Result, bail};
use sha2::{Digest, Sha256};
use std::fs::{File, TryLockError};
use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` through a temporary file beside it (named after this process, so two
/// writers never share one) and a rename. A failed write (a full disk) removes its temporary.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    write_via(path, &tmp, |tmp| {
        std::fs::write(tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))
    })
}

/// Runs `write` on `tmp`, then renames `tmp` to `path`; on any failure `tmp` is removed.
pub fn write_via(path: &Path, tmp: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let written = write(tmp).and_then(|()| {
        std::fs::rename(tmp, path)
            .with_context(|| format!("cannot move {} into place", tmp.display()))
    });
    if written.is_err() {
        let _ = std::fs::remove_file(tmp);
    }
    written
}

/// The exclusive right to write one run folder (`tempo STAGE --out DIR`); released on drop or
/// when the process dies.
pub struct FolderLock {
    _file: File,
}

/// Opens (creating) a lock file without touching its content; what every lock of tempo holds.
pub fn open_lock_file(path: &Path) -> Result<File> {
    File::options()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))
}

/// Takes `dir/.lock` without waiting, or says which process holds it.
pub fn lock_folder(dir: &Path) -> Result<FolderLock> {
    let path = dir.join(".lock");
    let mut file = open_lock_file(&path)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(&path).unwrap_or_default();
            bail!(
                "{} is in use by another tempo ({}): wait for it, or choose another --out",
                dir.display(),
                holder.trim()
            )
        }
        Err(TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("cannot lock {}", path.display()));
        }
    }
    file.set_len(0)?;
    write!(file, "pid {}", std::process::id())?;
    Ok(FolderLock { _file: file })
}

/// Copies the folder `from` into `to` (which must not exist), files and subfolders alike; a
/// symbolic link is refused rather than followed, so a copy never reaches outside `from`.
pub fn copy_tree(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir(to).with_context(|| format!("cannot create {}", to.display()))?;
    for entry in
        std::fs::read_dir(from).with_context(|| format!("cannot read {}", from.display()))?
    {
        let entry = entry.with_context(|| format!("cannot read {}", from.display()))?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        let kind = entry.file_type()?;
        if kind.is_dir() {
            copy_tree(&src, &dst)?;
        } else if kind.is_file() {
            std::fs::copy(&src, &dst)
                .with_context(|| format!("cannot copy {} to {}", src.display(), dst.display()))?;
        } else {
            bail!(
                "{} is not a plain file or folder: not copied",
                src.display()
            );
        }
    }
    Ok(())
}

/// SHA-256 of `bytes` in lowercase hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// SHA-256 of the file at `path` in lowercase hex, read in pieces (datasets are megabytes).
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut file = File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher)
        .with_context(|| format!("cannot read {}", path.display()))?;
    Ok(hex(&hasher.finalize()))
}

fn hex(digest: &[u8]) -> String {
    const HEX: &[u8; 16] = b"0123456789abcdef";
    digest
        .iter()
        .flat_map(|b| {
            [
                HEX[(b >> 4) as usize] as char,
                HEX[(b & 15) as usize] as char,
            ]
        })
        .collect()
}
