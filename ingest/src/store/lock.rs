//! One writer per store: an advisory lock beside the store.
//!
//! The lock is `flock` on `.NAME.lock` in the store's parent directory (beside, not inside,
//! so that it also covers creating a store and swapping in a replacement). The file holds the
//! holder's pid, host, command and start time while it is held and is removed on release;
//! the operating system drops the lock when its holder dies, so a lock file that still names
//! a holder but is not locked was left by a killed writer (a stale lock), which the next
//! writer takes over and reports.
//!
//! A store in object storage has its lock object beside it (`s3://B/DIR/.NAME.lock`),
//! created only where none is (a conditional PUT) and deleted on release. Nothing drops it
//! when its holder dies: a lock naming a process of this host that no longer runs is taken
//! over, one naming another host is reported with the object to delete if that writer is
//! gone.

use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::StoreError;

/// Who holds (or held) a store's write lock.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LockHolder {
    pub pid: u32,
    pub host: String,
    pub command: String,
    /// Seconds since the Unix epoch when the lock was taken.
    pub since_unix_s: u64,
}

impl std::fmt::Display for LockHolder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "pid {} on host {} ({}, since {} s after the epoch)",
            self.pid, self.host, self.command, self.since_unix_s
        )
    }
}

/// A held write lock; released when dropped.
#[derive(Debug)]
pub struct WriteLock {
    held: Held,
    path: PathBuf,
    /// The holder of a stale lock that this one took over, for the caller to report.
    pub took_over: Option<LockHolder>,
}

#[derive(Debug)]
enum Held {
    File {
        file: File,
        /// False for a lock on a file that a releasing holder already removed from the path.
        owns_path: bool,
    },
    /// The lock object at the lock's path, which this process created.
    #[cfg(feature = "s3")]
    Object,
}

impl WriteLock {
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for WriteLock {
    fn drop(&mut self) {
        match &mut self.held {
            // Removed while still locked: a clean release leaves no file, so a file that
            // names a holder is always a killed writer's. The flock goes with the descriptor.
            Held::File { file, owns_path } => {
                if *owns_path && fs::remove_file(&self.path).is_err() {
                    let _ = file.set_len(0);
                }
            }
            #[cfg(feature = "s3")]
            Held::Object => {
                if let Ok((dir, name)) = super::s3::parent_and_name(&self.path) {
                    let _ = dir.delete(&name);
                }
            }
        }
    }
}

/// The lock file of the store at `store`.
pub fn lock_path(store: &Path) -> PathBuf {
    let name = store
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "store".to_string());
    parent_dir(store).join(format!(".{name}.lock"))
}

/// The directory that holds `store` ("." for a bare name).
pub(crate) fn parent_dir(store: &Path) -> PathBuf {
    match store.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Takes the write lock of `store` for `command`, or fails at once naming the holder.
pub fn acquire(store: &Path, command: &str) -> Result<WriteLock, StoreError> {
    if super::is_remote(store) {
        return acquire_object(store, command);
    }
    // A releasing holder removes the file: a lock taken on a file that is no longer at the
    // path locks nothing, so it is taken again on the file that is.
    for _ in 0..16 {
        let (file, path, took_over) = acquire_once(store, command)?;
        let owns_path = same_file(&file, &path);
        let lock = WriteLock {
            held: Held::File { file, owns_path },
            path,
            took_over,
        };
        if owns_path {
            return Ok(lock);
        }
    }
    Err(StoreError::Locked {
        path: store.to_path_buf(),
        holder: "writers that keep replacing the lock file".to_string(),
    })
}

#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_file: &File, path: &Path) -> bool {
    path.exists()
}

/// The flock on the lock file at its path, with the stale holder it names if any.
fn acquire_once(
    store: &Path,
    command: &str,
) -> Result<(File, PathBuf, Option<LockHolder>), StoreError> {
    let path = lock_path(store);
    let io = |source| StoreError::Io {
        path: path.clone(),
        source,
    };
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            return Err(StoreError::Locked {
                path: store.to_path_buf(),
                holder: read_holder(&mut file).map_or_else(
                    || "another process (its lock file names no holder yet)".to_string(),
                    |h| h.to_string(),
                ),
            });
        }
        Err(TryLockError::Error(e)) => return Err(io(e)),
    }
    let took_over = read_holder(&mut file);
    let bytes = me(command);
    file.set_len(0).map_err(io)?;
    file.seek(SeekFrom::Start(0)).map_err(io)?;
    file.write_all(&bytes).map_err(io)?;
    file.sync_all().map_err(io)?;
    Ok((file, path, took_over))
}

/// This process as a lock holder, serialised.
fn me(command: &str) -> Vec<u8> {
    let me = LockHolder {
        pid: std::process::id(),
        host: host_name(),
        command: command.to_string(),
        since_unix_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
    };
    serde_json::to_vec(&me).unwrap_or_default()
}

/// The lock of a store in object storage: its lock object, created if none is there, or
/// taken over from a holder of this host that is gone.
#[cfg(feature = "s3")]
fn acquire_object(store: &Path, command: &str) -> Result<WriteLock, StoreError> {
    let path = lock_path(store);
    let (dir, name) = super::s3::parent_and_name(&path)?;
    let mut took_over = None;
    // Two tries: the second after deleting a stale holder's object.
    for _ in 0..2 {
        if dir.create(&name, me(command))? {
            return Ok(WriteLock {
                held: Held::Object,
                path,
                took_over,
            });
        }
        let holder = dir
            .get(&name)?
            .and_then(|b| serde_json::from_slice::<LockHolder>(&b).ok());
        match holder {
            Some(h) if h.host == host_name() && !process_alive(h.pid) => {
                dir.delete(&name)?;
                took_over = Some(h);
            }
            // Released between the two requests: try again.
            None if dir.get(&name)?.is_none() => {}
            other => {
                let who = other.map_or_else(
                    || "a writer whose lock object names no holder".to_string(),
                    |h| h.to_string(),
                );
                return Err(StoreError::Locked {
                    path: store.to_path_buf(),
                    holder: format!(
                        "{who} (if that writer is gone, delete {} to release it)",
                        path.display()
                    ),
                });
            }
        }
    }
    Err(StoreError::Locked {
        path: store.to_path_buf(),
        holder: "writers that keep taking its lock object".to_string(),
    })
}

#[cfg(not(feature = "s3"))]
fn acquire_object(store: &Path, _command: &str) -> Result<WriteLock, StoreError> {
    Err(super::backend::no_object_storage(store))
}

/// The live writer of `store`, if any, without touching the lock (a reader's probe must
/// never make a starting writer fail). Live means the lock file names a process of this
/// host that still runs; holders on other hosts are reported as live.
pub fn live_writer(store: &Path) -> Option<LockHolder> {
    let holder = if super::is_remote(store) {
        remote_holder(store)?
    } else {
        read_holder(&mut File::open(lock_path(store)).ok()?)?
    };
    if holder.host == host_name() && !process_alive(holder.pid) {
        return None;
    }
    Some(holder)
}

#[cfg(feature = "s3")]
fn remote_holder(store: &Path) -> Option<LockHolder> {
    let (dir, name) = super::s3::parent_and_name(&lock_path(store)).ok()?;
    serde_json::from_slice(&dir.get(&name).ok()??).ok()
}

#[cfg(not(feature = "s3"))]
fn remote_holder(_store: &Path) -> Option<LockHolder> {
    None
}

fn read_holder(file: &mut File) -> Option<LockHolder> {
    let mut text = String::new();
    file.seek(SeekFrom::Start(0)).ok()?;
    file.read_to_string(&mut text).ok()?;
    serde_json::from_str(&text).ok()
}

pub(crate) fn process_alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new(&format!("/proc/{pid}")).exists()
    } else {
        true
    }
}

fn host_name() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| fs::read_to_string("/etc/hostname"))
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn second_writer_is_refused_and_release_frees_it() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = dir.path().join("b.zarr");
        let first = acquire(&store, "ingest").expect("first");
        assert!(first.took_over.is_none());
        assert_eq!(first.path(), dir.path().join(".b.zarr.lock"));
        let err = acquire(&store, "watch").expect_err("second");
        let msg = err.to_string();
        assert!(matches!(err, StoreError::Locked { .. }), "{msg}");
        assert!(
            msg.contains("b.zarr") && msg.contains(&format!("pid {}", std::process::id())),
            "{msg}"
        );
        assert!(msg.contains("ingest"), "{msg}");
        assert_eq!(
            live_writer(&store).map(|h| h.command),
            Some("ingest".into())
        );
        drop(first);
        assert!(live_writer(&store).is_none());
        assert!(
            !lock_path(&store).exists(),
            "a clean release leaves no file"
        );
        let again = acquire(&store, "watch").expect("after release");
        assert!(again.took_over.is_none(), "a clean release is not stale");
    }

    #[test]
    fn a_dead_holder_is_reported_as_stale() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = dir.path().join("s.zarr");
        // What a killed writer leaves: its record, and no flock.
        let dead = LockHolder {
            pid: u32::MAX - 1,
            host: host_name(),
            command: "ingest".into(),
            since_unix_s: 1,
        };
        fs::write(lock_path(&store), serde_json::to_vec(&dead).expect("json")).expect("write");
        assert!(live_writer(&store).is_none());
        let lock = acquire(&store, "ingest").expect("take over");
        assert_eq!(lock.took_over.as_ref(), Some(&dead));
    }
}
