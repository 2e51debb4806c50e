//! File writes that a crash or a concurrent reader never sees half-done.
//!
//! Every file of a store is written to a unique temporary name in its own directory,
//! fsynced, renamed over the target and the directory fsynced: a reader opens the old file or
//! the new one, and after a crash the target is one of the two.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use zarrs::filesystem::FilesystemStore;
use zarrs::storage::byte_range::ByteRangeIterator;
use zarrs::storage::{
    Bytes, MaybeBytesIterator, OffsetBytesIterator, ReadableStorageTraits, StorageError, StoreKey,
    StorePrefix, WritableStorageTraits,
};

/// The prefix of every temporary file a writer leaves while it works; `verify` reports the
/// ones a killed writer left behind, and the next writer removes them.
pub(crate) const TMP_PREFIX: &str = ".tmp-";

/// A temporary name beside `target`, unique within this process and across processes.
fn tmp_path(target: &Path) -> PathBuf {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let dir = target.parent().unwrap_or(Path::new("."));
    dir.join(format!("{TMP_PREFIX}{}-{n}-{name}", std::process::id()))
}

/// Writes `bytes` to `target` atomically (see the module doc), creating its directory.
pub(crate) fn write_atomic(target: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = target.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(dir)?;
    let tmp = tmp_path(target);
    let result = (|| {
        let mut file = fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        drop(file);
        fs::rename(&tmp, target)?;
        sync_dir(dir)
    })();
    if result.is_err() {
        // A full disk must not leave the temporary file taking the space.
        let _ = fs::remove_file(&tmp);
    }
    result
}

#[cfg(unix)]
pub(crate) fn sync_dir(dir: &Path) -> std::io::Result<()> {
    fs::File::open(dir)?.sync_all()
}

#[cfg(not(unix))]
pub(crate) fn sync_dir(_dir: &Path) -> std::io::Result<()> {
    // Directories cannot be opened for fsync here; the rename is still atomic.
    Ok(())
}

/// A Zarr filesystem store whose writes replace whole files atomically. zarrs' own
/// filesystem store truncates and rewrites a chunk in place, so a reader during a re-ingest
/// could read a chunk while it is rewritten; this one never lets it.
#[derive(Debug)]
pub(crate) struct AtomicFsStore {
    inner: FilesystemStore,
    base: PathBuf,
}

impl AtomicFsStore {
    pub(crate) fn new(base: &Path) -> Result<AtomicFsStore, String> {
        FilesystemStore::new(base)
            .map(|inner| AtomicFsStore {
                inner,
                base: base.to_path_buf(),
            })
            .map_err(|e| e.to_string())
    }

    /// The store's directory.
    pub(crate) fn base(&self) -> &Path {
        &self.base
    }

    /// The file that holds `key`.
    pub(crate) fn file_of(&self, key: &StoreKey) -> PathBuf {
        self.inner.key_to_fspath(key)
    }
}

impl ReadableStorageTraits for AtomicFsStore {
    fn get_partial_many<'a>(
        &'a self,
        key: &StoreKey,
        byte_ranges: ByteRangeIterator<'a>,
    ) -> Result<MaybeBytesIterator<'a>, StorageError> {
        self.inner.get_partial_many(key, byte_ranges)
    }

    fn size_key(&self, key: &StoreKey) -> Result<Option<u64>, StorageError> {
        self.inner.size_key(key)
    }

    fn supports_get_partial(&self) -> bool {
        self.inner.supports_get_partial()
    }
}

impl WritableStorageTraits for AtomicFsStore {
    fn set(&self, key: &StoreKey, value: Bytes) -> Result<(), StorageError> {
        write_atomic(&self.file_of(key), &value).map_err(StorageError::from)
    }

    fn set_partial_many(
        &self,
        key: &StoreKey,
        offset_values: OffsetBytesIterator,
    ) -> Result<(), StorageError> {
        // Not reached: `supports_set_partial` is false, so zarrs writes whole chunks.
        self.inner.set_partial_many(key, offset_values)
    }

    fn erase(&self, key: &StoreKey) -> Result<(), StorageError> {
        self.inner.erase(key)
    }

    fn erase_prefix(&self, prefix: &StorePrefix) -> Result<(), StorageError> {
        self.inner.erase_prefix(prefix)
    }

    fn supports_set_partial(&self) -> bool {
        false
    }
}

/// Swaps two directory entries in one step where the platform can (Linux `renameat2` with
/// `RENAME_EXCHANGE`), so a store replaced by `--force` is never absent for a moment.
/// Elsewhere (or on file systems without it) two renames, which leave `b` absent for the
/// instant between them; `a` then holds the old entry.
pub(crate) fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        use rustix::fs::{CWD, RenameFlags, renameat_with};
        match renameat_with(CWD, a, CWD, b, RenameFlags::EXCHANGE) {
            Ok(()) => return Ok(()),
            Err(e) if e == rustix::io::Errno::INVAL || e == rustix::io::Errno::NOSYS => {}
            Err(e) => return Err(e.into()),
        }
    }
    let aside = tmp_path(b);
    fs::rename(b, &aside)?;
    fs::rename(a, b)?;
    fs::rename(&aside, a)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let target = dir.path().join("sub/file.json");
        write_atomic(&target, b"one").expect("write");
        write_atomic(&target, b"two").expect("rewrite");
        assert_eq!(fs::read(&target).expect("read"), b"two");
        let names: Vec<_> = fs::read_dir(dir.path().join("sub"))
            .expect("ls")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("file.json")]);
    }

    #[test]
    fn exchange_swaps_directories() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        fs::create_dir(&a).expect("mkdir");
        fs::create_dir(&b).expect("mkdir");
        fs::write(a.join("x"), "from a").expect("write");
        fs::write(b.join("x"), "from b").expect("write");
        exchange(&a, &b).expect("exchange");
        assert_eq!(fs::read_to_string(b.join("x")).expect("read"), "from a");
        assert_eq!(fs::read_to_string(a.join("x")).expect("read"), "from b");
    }
}
