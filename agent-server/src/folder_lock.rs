//! One server per folder: a server holds an exclusive lock on its checkpoint and replay
//! folders while it runs. Two servers on one run folder (an orphan of a killed sweep and
//! the sweep's resume) would interleave checkpoints and replay segments, and one's start
//! removes the temporary folder the other is saving into.
//!
//! The lock is `flock` on `DIR/LOCK` (`File::try_lock`): the kernel drops it when the
//! process ends, however it ends, so a crash never leaves a stale lock behind. A start
//! waits a while for a holder to let go: a sweep run again right after a Ctrl-C finds
//! the old servers still writing their final checkpoints.
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

const NAME: &str = "LOCK";

/// Held while the folder is in use; dropping it (or exiting) releases the folder.
#[derive(Debug)]
pub struct FolderLock {
    _file: File,
    pub dir: PathBuf,
}

/// Locks `dir` (creating it) for this process, waiting up to `wait` for another holder
/// to let go, else says which process holds it. `None` where the lock file can be neither
/// created nor opened (a read-only folder that never had one): such a server runs
/// unlocked, as it runs on with writes failing.
pub fn acquire(dir: &Path, wait: Duration) -> Result<Option<FolderLock>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join(NAME);
    let opened = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path);
    // flock needs no write access: a read-only folder's lock file still excludes.
    let (mut file, writable) = match opened.map(|f| (f, true)).or_else(|_| File::open(&path).map(|f| (f, false))) {
        Ok(opened) => opened,
        Err(e) => {
            tracing::warn!("cannot lock {}: {e}; a second server on it would not be refused", dir.display());
            return Ok(None);
        }
    };
    let deadline = Instant::now() + wait;
    let mut told = false;
    loop {
        match file.try_lock() {
            Ok(()) => break,
            Err(TryLockError::WouldBlock) => {
                let by = holder(&mut file).map(|pid| format!(" (pid {pid})")).unwrap_or_default();
                if Instant::now() >= deadline {
                    bail!(
                        "{} is in use by another agent-server{by}: stop that one first, or give this one another folder",
                        dir.display()
                    );
                }
                if !told {
                    tracing::warn!(
                        "{} is in use by another agent-server{by}: waiting up to {} s for it to let go",
                        dir.display(),
                        wait.as_secs_f64()
                    );
                    told = true;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(TryLockError::Error(e)) => return Err(e).with_context(|| format!("locking {}", path.display())),
        }
    }
    if writable {
        // For the message above; the lock, not this text, is what excludes (a full disk
        // may refuse the text, and is no reason not to start).
        let _ = file.set_len(0).and_then(|()| file.rewind()).and_then(|()| write!(file, "{}", std::process::id()));
    }
    Ok(Some(FolderLock { _file: file, dir: dir.to_path_buf() }))
}

/// The pid the holder wrote, where it could.
fn holder(file: &mut File) -> Option<String> {
    let mut text = String::new();
    file.rewind().ok()?;
    file.read_to_string(&mut text).ok()?;
    Some(text.trim().to_string()).filter(|t| !t.is_empty())
}

/// Locks each distinct folder of `dirs`. A folder inside another is locked too (the
/// default replay folder, `CHECKPOINT_DIR/replay`): another server may name it alone.
pub fn acquire_all<'a>(dirs: impl IntoIterator<Item = &'a Path>, wait: Duration) -> Result<Vec<FolderLock>> {
    let mut held: Vec<FolderLock> = vec![];
    for dir in dirs {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        // Canonical, so that one folder under two names is locked once, not refused by itself.
        let dir = dir.canonicalize().with_context(|| format!("resolving {}", dir.display()))?;
        if held.iter().any(|lock| lock.dir == dir) {
            continue;
        }
        held.extend(acquire(&dir, wait)?);
    }
    Ok(held)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_until_it_lets_go() {
        let dir = std::env::temp_dir().join(format!("reswm-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let first = acquire(&dir, Duration::ZERO).unwrap().unwrap();
        // flock is per open file: a second open in this process conflicts as another process would.
        let err = format!("{:#}", acquire(&dir, Duration::ZERO).unwrap_err());
        assert!(err.contains("in use by another agent-server"), "{err}");
        assert!(err.contains(&format!("pid {}", std::process::id())), "{err}");
        drop(first);
        let again = acquire(&dir, Duration::ZERO).unwrap().unwrap();
        drop(again);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_start_waits_for_a_holder_that_lets_go_in_time() {
        let dir = std::env::temp_dir().join(format!("reswm-lock-wait-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let first = acquire(&dir, Duration::ZERO).unwrap().unwrap();
        let release = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            drop(first);
        });
        let start = Instant::now();
        let second = acquire(&dir, Duration::from_secs(10)).unwrap().unwrap();
        assert!(start.elapsed() >= Duration::from_millis(250), "{:?}", start.elapsed());
        release.join().unwrap();
        // And one that does not let go in time is named when the wait is over.
        let start = Instant::now();
        let err = format!("{:#}", acquire(&dir, Duration::from_millis(300)).unwrap_err());
        assert!(start.elapsed() >= Duration::from_millis(300) && err.contains("in use"), "{err}");
        drop(second);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn each_folder_is_locked_once_under_any_name_and_a_refusal_lets_go_of_the_rest() {
        let root = std::env::temp_dir().join(format!("reswm-lock-all-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let (ckpt, inner, apart) = (root.join("ckpt"), root.join("ckpt/replay"), root.join("replay"));
        let renamed = root.join("ckpt/../ckpt");
        let held = acquire_all([ckpt.as_path(), inner.as_path(), renamed.as_path()], Duration::ZERO).unwrap();
        assert_eq!(held.len(), 2);
        let err = format!("{:#}", acquire_all([apart.as_path(), inner.as_path()], Duration::ZERO).unwrap_err());
        assert!(err.contains("ckpt/replay is in use"), "{err}");
        // The failed call let go of what it had taken before the refusal.
        drop(acquire(&apart, Duration::ZERO).unwrap().unwrap());
        drop(held);
        std::fs::remove_dir_all(&root).unwrap();
    }
}
