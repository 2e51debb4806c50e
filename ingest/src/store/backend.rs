//! Where a store's keys live: a directory whose files are replaced atomically ([`fsio`]),
//! or, with the `s3` feature, objects under a prefix of an S3 bucket ([`super::s3`]). A store
//! path that starts with `s3://` names the second; every other path the first.

use std::fs;
use std::path::{Path, PathBuf};

use zarrs::storage::byte_range::ByteRangeIterator;
use zarrs::storage::{
    Bytes, MaybeBytesIterator, OffsetBytesIterator, ReadableStorageTraits, StorageError, StoreKey,
    StorePrefix, WritableStorageTraits,
};

use super::StoreError;
use super::fsio::{self, AtomicFsStore};
#[cfg(feature = "s3")]
use super::s3::S3Prefix;

/// The URL scheme of a store in S3-compatible object storage.
pub const S3_SCHEME: &str = "s3://";

/// Whether `path` names a store in object storage rather than a directory.
pub fn is_remote(path: &Path) -> bool {
    path.to_str().is_some_and(|s| s.starts_with(S3_SCHEME))
}

#[derive(Debug)]
pub(crate) enum Backend {
    Fs(AtomicFsStore),
    #[cfg(feature = "s3")]
    S3(S3Prefix),
}

fn io_err(path: PathBuf) -> impl FnOnce(std::io::Error) -> StoreError {
    move |source| StoreError::Io { path, source }
}

impl Backend {
    /// The keys of the store whose root is `root`.
    pub(crate) fn open(root: &Path) -> Result<Backend, StoreError> {
        if is_remote(root) {
            return open_remote(root);
        }
        AtomicFsStore::new(root)
            .map(Backend::Fs)
            .map_err(|message| StoreError::Zarr {
                path: root.to_path_buf(),
                message,
            })
    }

    /// What a message names for `key`: the file, or the object's URL.
    pub(crate) fn describe(&self, key: &str) -> PathBuf {
        match self {
            Backend::Fs(fs) => fs.base().join(key),
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.describe(key),
        }
    }

    /// The bytes at `key`, or `None` where nothing is there.
    pub(crate) fn get_bytes(&self, key: &str) -> Result<Option<Vec<u8>>, StoreError> {
        match self {
            Backend::Fs(_) => {
                let file = self.describe(key);
                match fs::read(&file) {
                    Ok(bytes) => Ok(Some(bytes)),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                    Err(e) => Err(io_err(file)(e)),
                }
            }
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.get(key),
        }
    }

    /// Whether an object (a file) is at `key`, without reading it.
    pub(crate) fn exists(&self, key: &str) -> Result<bool, StoreError> {
        let store_key = StoreKey::new(key).map_err(|e| StoreError::Zarr {
            path: self.describe(key),
            message: e.to_string(),
        })?;
        self.size_key(&store_key)
            .map(|size| size.is_some())
            .map_err(|e| StoreError::Zarr {
                path: self.describe(key),
                message: e.to_string(),
            })
    }

    /// Replaces the bytes at `key` whole: readers see the old bytes or the new.
    pub(crate) fn put(&self, key: &str, bytes: Vec<u8>) -> Result<(), StoreError> {
        match self {
            Backend::Fs(_) => {
                let file = self.describe(key);
                fsio::write_atomic(&file, &bytes).map_err(io_err(file))
            }
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.put(key, bytes),
        }
    }

    /// The names directly under `dir` (a key prefix without the trailing `/`), sorted; none
    /// where `dir` does not exist.
    pub(crate) fn child_names(&self, dir: &str) -> Result<Vec<String>, StoreError> {
        match self {
            Backend::Fs(_) => {
                let path = self.describe(dir);
                let entries = match fs::read_dir(&path) {
                    Ok(entries) => entries,
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
                    Err(e) => return Err(io_err(path)(e)),
                };
                let mut names: Vec<String> = entries
                    .filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect();
                names.sort();
                Ok(names)
            }
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.child_names(dir),
        }
    }
}

#[cfg(feature = "s3")]
fn open_remote(root: &Path) -> Result<Backend, StoreError> {
    S3Prefix::open(&root.to_string_lossy()).map(Backend::S3)
}

#[cfg(not(feature = "s3"))]
fn open_remote(root: &Path) -> Result<Backend, StoreError> {
    Err(no_object_storage(root))
}

/// The error for an `s3://` path in a build without the `s3` feature.
#[cfg(not(feature = "s3"))]
pub(crate) fn no_object_storage(path: &Path) -> StoreError {
    StoreError::Remote {
        path: path.to_path_buf(),
        message:
            "this build of stereoct has no object-storage support (build it with the `s3` feature)"
                .into(),
    }
}

/// Every Zarr call goes to the store's own backend; S3 objects are whole-object PUTs, so
/// neither backend ever writes part of a chunk.
impl ReadableStorageTraits for Backend {
    fn get_partial_many<'a>(
        &'a self,
        key: &StoreKey,
        byte_ranges: ByteRangeIterator<'a>,
    ) -> Result<MaybeBytesIterator<'a>, StorageError> {
        match self {
            Backend::Fs(fs) => fs.get_partial_many(key, byte_ranges),
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.zarr.get_partial_many(key, byte_ranges),
        }
    }

    fn size_key(&self, key: &StoreKey) -> Result<Option<u64>, StorageError> {
        match self {
            Backend::Fs(fs) => fs.size_key(key),
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.zarr.size_key(key),
        }
    }

    fn supports_get_partial(&self) -> bool {
        match self {
            Backend::Fs(fs) => fs.supports_get_partial(),
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.zarr.supports_get_partial(),
        }
    }
}

impl WritableStorageTraits for Backend {
    fn set(&self, key: &StoreKey, value: Bytes) -> Result<(), StorageError> {
        match self {
            Backend::Fs(fs) => fs.set(key, value),
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.zarr.set(key, value),
        }
    }

    fn set_partial_many(
        &self,
        key: &StoreKey,
        offset_values: OffsetBytesIterator,
    ) -> Result<(), StorageError> {
        match self {
            Backend::Fs(fs) => fs.set_partial_many(key, offset_values),
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.zarr.set_partial_many(key, offset_values),
        }
    }

    fn erase(&self, key: &StoreKey) -> Result<(), StorageError> {
        match self {
            Backend::Fs(fs) => fs.erase(key),
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.zarr.erase(key),
        }
    }

    fn erase_prefix(&self, prefix: &StorePrefix) -> Result<(), StorageError> {
        match self {
            Backend::Fs(fs) => fs.erase_prefix(prefix),
            #[cfg(feature = "s3")]
            Backend::S3(s3) => s3.zarr.erase_prefix(prefix),
        }
    }

    fn supports_set_partial(&self) -> bool {
        // zarrs then writes whole chunks (a partial write would not be atomic).
        false
    }
}
