//! Outputs written atomically: under a temporary name in the destination folder, renamed
//! when complete. Every command that writes a file goes through here, for three rules:
//!
//! - the output gets the mode an ordinary file gets (`0666` minus the umask; folders
//!   `0777` minus the umask), not the owner-only mode of a private temporary;
//! - the writer holds an exclusive `flock` on its temporary for as long as it writes
//!   (the lock dies with the process, however it ends);
//! - before creating one, a writer removes the temporaries of the same kind that no live
//!   process holds: what a killed run left. A temporary so new that its writer may not
//!   have locked it yet (empty, younger than [`NEW_GRACE`]) is left alone.

use std::fs::{File, Permissions};
use std::io;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

pub use tempfile::NamedTempFile;

/// How long an empty, unlocked temporary counts as just created (its writer may be
/// between creating and locking it).
pub const NEW_GRACE: Duration = Duration::from_secs(60);

fn lock(f: &File) -> io::Result<()> {
    match f.lock() {
        Ok(()) => Ok(()),
        // A filesystem without flock: write unlocked; a sweeper there cannot lock either,
        // so it leaves the file alone.
        Err(e) if e.kind() == io::ErrorKind::Unsupported => Ok(()),
        Err(e) => Err(e),
    }
}

/// A locked temporary file `<dir>/<prefix>XXXXXX<suffix>` (mode `0666` minus the umask),
/// after removing the dead ones of the same prefix and suffix. `persist` renames it.
pub fn temp_file(dir: &Path, prefix: &str, suffix: &str) -> io::Result<NamedTempFile> {
    sweep(dir, prefix, suffix);
    let tmp = tempfile::Builder::new()
        .prefix(prefix)
        .suffix(suffix)
        .permissions(Permissions::from_mode(0o666))
        .tempfile_in(dir)?;
    lock(tmp.as_file())?;
    Ok(tmp)
}

/// A locked temporary folder (mode `0777` minus the umask), removed when dropped unless
/// kept. For outputs that other libraries write by path (HDF5 locks the files it
/// writes), and for folder outputs.
pub struct TempDir {
    dir: tempfile::TempDir,
    lock: File,
}

impl TempDir {
    pub fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Gives every file and folder below this one the ordinary mode: libraries that
    /// write through private temporaries of their own (safetensors does) leave `0600`.
    pub fn ordinary_modes(&self) -> io::Result<()> {
        fn walk(dir: &Path, dir_mode: u32) -> io::Result<()> {
            for e in std::fs::read_dir(dir)? {
                let e = e?;
                let t = e.file_type()?;
                if t.is_dir() {
                    std::fs::set_permissions(e.path(), Permissions::from_mode(dir_mode))?;
                    walk(&e.path(), dir_mode)?;
                } else if t.is_file() {
                    std::fs::set_permissions(e.path(), Permissions::from_mode(dir_mode & 0o666))?;
                }
            }
            Ok(())
        }
        // The folder was created with 0777 minus the umask.
        let dir_mode = std::fs::metadata(self.path())?.permissions().mode() & 0o777;
        walk(self.path(), dir_mode)
    }

    /// Keeps the folder: its path, and the lock to hold until it is renamed into place.
    pub fn keep(self) -> (PathBuf, File) {
        (self.dir.keep(), self.lock)
    }
}

/// A locked temporary folder `<dir>/<prefix>XXXXXX<suffix>`, after removing the dead ones
/// of the same prefix and suffix.
pub fn temp_dir(dir: &Path, prefix: &str, suffix: &str) -> io::Result<TempDir> {
    sweep(dir, prefix, suffix);
    let tmp = tempfile::Builder::new()
        .prefix(prefix)
        .suffix(suffix)
        .permissions(Permissions::from_mode(0o777))
        .tempdir_in(dir)?;
    let lock_file = File::open(tmp.path())?;
    lock(&lock_file)?;
    Ok(TempDir { dir: tmp, lock: lock_file })
}

/// Writes `bytes` to `path` through a locked temporary in its folder: the one atomic
/// write of a whole file held in memory.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    use std::io::Write;
    let dir = parent_dir(path);
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let mut tmp = temp_file(dir, &format!(".{name}."), ".tmp")?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// The folder a path's temporaries go in (`.` for a bare file name).
pub fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Removes the temporaries `<dir>/<prefix>*<suffix>` that no live process holds; returns
/// what it removed. Best effort: an entry it cannot open, lock or remove is left as is.
pub fn sweep(dir: &Path, prefix: &str, suffix: &str) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else { return removed };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if !(name.starts_with(prefix) && name.ends_with(suffix) && name.len() > prefix.len() + suffix.len()) {
            continue;
        }
        let path = entry.path();
        // Not following links: a link with a temporary's name is not ours.
        let Ok(meta) = std::fs::symlink_metadata(&path) else { continue };
        if !(meta.is_file() || meta.is_dir()) {
            continue;
        }
        let Ok(f) = File::open(&path) else { continue };
        // Held by a live writer (or no flock here): leave it.
        if f.try_lock().is_err() {
            continue;
        }
        let empty = if meta.is_dir() {
            std::fs::read_dir(&path).map(|mut d| d.next().is_none()).unwrap_or(false)
        } else {
            meta.len() == 0
        };
        let young = meta
            .modified()
            .ok()
            .and_then(|m| SystemTime::now().duration_since(m).ok())
            .is_none_or(|age| age < NEW_GRACE);
        if empty && young {
            continue;
        }
        let gone = if meta.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
        if gone.is_ok() {
            removed.push(path);
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn umask() -> u32 {
        let status = std::fs::read_to_string("/proc/self/status").unwrap();
        let line = status.lines().find(|l| l.starts_with("Umask:")).unwrap();
        u32::from_str_radix(line.split_whitespace().nth(1).unwrap(), 8).unwrap()
    }

    fn mode(p: &Path) -> u32 {
        std::fs::metadata(p).unwrap().permissions().mode() & 0o7777
    }

    #[test]
    fn outputs_get_the_ordinary_mode() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("a.json");
        write_atomic(&out, b"{}").unwrap();
        assert_eq!(mode(&out), 0o666 & !umask());
        let t = temp_dir(d.path(), ".x.", ".tmp").unwrap();
        let private = t.path().join("w.safetensors");
        std::fs::write(&private, b"x").unwrap();
        std::fs::set_permissions(&private, Permissions::from_mode(0o600)).unwrap();
        t.ordinary_modes().unwrap();
        assert_eq!(mode(&private), 0o666 & !umask());
        let (p, _lock) = t.keep();
        assert_eq!(mode(&p), 0o777 & !umask());
    }

    #[test]
    fn sweep_removes_dead_temporaries_and_keeps_live_and_new_ones() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path();
        // A live writer's temporary, with content.
        let mut live = temp_file(dir, ".dmpel-convert-", ".mcap.tmp").unwrap();
        std::io::Write::write_all(&mut live, b"being written").unwrap();
        // What a killed run leaves: a temporary with content, no process holding it.
        std::fs::write(dir.join(".dmpel-convert-dead01.mcap.tmp"), b"partial").unwrap();
        std::fs::create_dir(dir.join(".ck.dead02.tmp")).unwrap();
        std::fs::write(dir.join(".ck.dead02.tmp/model.safetensors"), b"partial").unwrap();
        // Just created, not locked yet: empty and new.
        std::fs::write(dir.join(".dmpel-convert-new003.mcap.tmp"), b"").unwrap();
        // Other names are never touched.
        std::fs::write(dir.join("task.mcap"), b"output").unwrap();
        std::fs::write(dir.join(".dmpel-convert-.mcap.tmp"), b"not a temporary name").unwrap();

        let removed = sweep(dir, ".dmpel-convert-", ".mcap.tmp");
        assert_eq!(removed, vec![dir.join(".dmpel-convert-dead01.mcap.tmp")]);
        assert!(live.path().exists());
        assert!(dir.join(".dmpel-convert-new003.mcap.tmp").exists());
        assert!(dir.join("task.mcap").exists());
        assert!(dir.join(".dmpel-convert-.mcap.tmp").exists());
        // Creating a temporary folder sweeps the dead folders of its kind.
        let _t = temp_dir(dir, ".ck.", ".tmp").unwrap();
        assert!(!dir.join(".ck.dead02.tmp").exists());
        // Once its writer is gone, the live one is dead too.
        let live_path = live.path().to_path_buf();
        let (f, _keep) = live.keep().unwrap();
        drop(f);
        assert_eq!(sweep(dir, ".dmpel-convert-", ".mcap.tmp"), vec![live_path]);
    }
}
