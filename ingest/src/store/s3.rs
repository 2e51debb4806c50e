//! Stores in S3-compatible object storage (`s3://BUCKET/PREFIX`), through `object_store`.
//!
//! The client is configured from the standard variables: `AWS_ACCESS_KEY_ID`,
//! `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`, `AWS_ENDPOINT_URL` (a local or non-AWS server) and
//! `AWS_ALLOW_HTTP=true` (plain HTTP, for a server on this machine).
//!
//! What the file-system store gets from renames it gets here from the object semantics:
//! a PUT replaces an object whole (a reader gets the old bytes or the new), and a PUT with
//! `If-None-Match: *` creates an object only if none is there, which makes the write lock.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use object_store::aws::{AmazonS3, AmazonS3Builder};
use object_store::path::Path as ObjectPath;
use object_store::prefix::PrefixStore;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};
use zarrs::storage::storage_adapter::async_to_sync::{
    AsyncToSyncBlockOn, AsyncToSyncStorageAdapter,
};
use zarrs_object_store::AsyncObjectStore;

use super::StoreError;

/// Every call blocks on one runtime shared by the process (store calls are synchronous).
fn runtime() -> Result<&'static tokio::runtime::Runtime, String> {
    static RUNTIME: OnceLock<Result<tokio::runtime::Runtime, String>> = OnceLock::new();
    RUNTIME
        .get_or_init(|| {
            // reqwest is built without a default TLS provider (see Cargo.toml); a second
            // install (another library did it first) is fine. ring rather than aws-lc
            // (which rustls now prefers) keeps a C build of minutes out of the tree.
            #[allow(deprecated)]
            let _ = rustls::crypto::ring::default_provider().install_default();
            tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .thread_name("s3")
                .enable_all()
                .build()
                .map_err(|e| format!("cannot start the object-storage runtime: {e}"))
        })
        .as_ref()
        .map_err(Clone::clone)
}

#[derive(Clone, Copy)]
pub(crate) struct BlockOn(&'static tokio::runtime::Runtime);

impl AsyncToSyncBlockOn for BlockOn {
    fn block_on<F: core::future::Future>(&self, future: F) -> F::Output {
        self.0.block_on(future)
    }
}

type Prefixed = PrefixStore<Arc<AmazonS3>>;

/// The keys of one store: objects under `s3://bucket/prefix/`.
pub(crate) struct S3Prefix {
    /// `s3://bucket/prefix`, no trailing slash.
    url: String,
    objects: Arc<Prefixed>,
    /// The same objects as a synchronous Zarr store.
    pub(crate) zarr: AsyncToSyncStorageAdapter<AsyncObjectStore<Arc<Prefixed>>, BlockOn>,
    block_on: BlockOn,
}

impl std::fmt::Debug for S3Prefix {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("S3Prefix").field("url", &self.url).finish()
    }
}

/// `s3://bucket/a/b/` as ("bucket", "a/b"); an error for a URL without a bucket.
pub(crate) fn split_url(url: &str) -> Result<(String, String), String> {
    let rest = url
        .strip_prefix(super::backend::S3_SCHEME)
        .ok_or_else(|| format!("{url}: not an s3:// URL"))?;
    let (bucket, key) = rest.split_once('/').unwrap_or((rest, ""));
    if bucket.is_empty() {
        return Err(format!("{url}: no bucket (write s3://BUCKET/PATH)"));
    }
    let key = key.trim_matches('/');
    if key
        .split('/')
        .any(|part| part.is_empty() || part == "." || part == "..")
        && !key.is_empty()
    {
        return Err(format!("{url}: empty, '.' or '..' path segments"));
    }
    Ok((bucket.to_string(), key.to_string()))
}

fn client(bucket: &str) -> Result<Arc<AmazonS3>, String> {
    // object_store's own error for this is "builder error", which names neither cause.
    let endpoint = std::env::var("AWS_ENDPOINT_URL").unwrap_or_default();
    let allow_http = std::env::var("AWS_ALLOW_HTTP").is_ok_and(|v| v.eq_ignore_ascii_case("true"));
    if endpoint.starts_with("http://") && !allow_http {
        return Err(format!(
            "AWS_ENDPOINT_URL {endpoint} is plain HTTP; set AWS_ALLOW_HTTP=true to use it"
        ));
    }
    AmazonS3Builder::from_env()
        .with_bucket_name(bucket)
        .build()
        .map(Arc::new)
        .map_err(|e| format!("object storage: {e}"))
}

fn remote_err(url: &str, message: impl std::fmt::Display) -> StoreError {
    StoreError::Remote {
        path: PathBuf::from(url),
        message: message.to_string(),
    }
}

impl S3Prefix {
    pub(crate) fn open(url: &str) -> Result<S3Prefix, StoreError> {
        let (bucket, prefix) = split_url(url).map_err(|e| remote_err(url, e))?;
        let rt = runtime().map_err(|e| remote_err(url, e))?;
        let objects = Arc::new(PrefixStore::new(
            client(&bucket).map_err(|e| remote_err(url, e))?,
            prefix.as_str(),
        ));
        let block_on = BlockOn(rt);
        let zarr = AsyncToSyncStorageAdapter::new(
            Arc::new(AsyncObjectStore::new(objects.clone())),
            block_on,
        );
        let url = if prefix.is_empty() {
            format!("s3://{bucket}")
        } else {
            format!("s3://{bucket}/{prefix}")
        };
        Ok(S3Prefix {
            url,
            objects,
            zarr,
            block_on,
        })
    }

    /// What a message names for `key`: its full URL.
    pub(crate) fn describe(&self, key: &str) -> PathBuf {
        PathBuf::from(format!("{}/{key}", self.url))
    }

    fn err(&self, key: &str, e: impl std::fmt::Display) -> StoreError {
        StoreError::Remote {
            path: self.describe(key),
            message: e.to_string(),
        }
    }

    /// The object at `key`, or `None` where there is none.
    pub(crate) fn get(&self, key: &str) -> Result<Option<Vec<u8>>, StoreError> {
        let location = ObjectPath::from(key);
        let got = self.block_on.0.block_on(async {
            match self.objects.get(&location).await {
                Ok(r) => r.bytes().await.map(Some),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(e),
            }
        });
        got.map(|b| b.map(|b| b.to_vec()))
            .map_err(|e| self.err(key, e))
    }

    /// Replaces (or creates) the object at `key` whole.
    pub(crate) fn put(&self, key: &str, bytes: Vec<u8>) -> Result<(), StoreError> {
        let location = ObjectPath::from(key);
        self.block_on
            .0
            .block_on(self.objects.put(&location, PutPayload::from(bytes)))
            .map(|_| ())
            .map_err(|e| self.err(key, e))
    }

    /// Creates the object at `key` only if there is none: `Ok(false)` if one is there.
    pub(crate) fn create(&self, key: &str, bytes: Vec<u8>) -> Result<bool, StoreError> {
        let location = ObjectPath::from(key);
        let opts = PutOptions {
            mode: PutMode::Create,
            ..PutOptions::default()
        };
        let put = self.block_on.0.block_on(self.objects.put_opts(
            &location,
            PutPayload::from(bytes),
            opts,
        ));
        match put {
            Ok(_) => Ok(true),
            Err(object_store::Error::AlreadyExists { .. })
            | Err(object_store::Error::Precondition { .. }) => Ok(false),
            Err(e) => Err(self.err(key, e)),
        }
    }

    pub(crate) fn delete(&self, key: &str) -> Result<(), StoreError> {
        let location = ObjectPath::from(key);
        match self.block_on.0.block_on(self.objects.delete(&location)) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.err(key, e)),
        }
    }

    /// The names directly under `dir` ("" for the top), objects and common prefixes alike.
    pub(crate) fn child_names(&self, dir: &str) -> Result<Vec<String>, StoreError> {
        let location = (!dir.is_empty()).then(|| ObjectPath::from(dir));
        let listed = self
            .block_on
            .0
            .block_on(self.objects.list_with_delimiter(location.as_ref()))
            .map_err(|e| self.err(dir, e))?;
        let mut names: Vec<String> = listed
            .common_prefixes
            .iter()
            .chain(listed.objects.iter().map(|o| &o.location))
            .filter_map(|p| p.filename().map(str::to_string))
            .collect();
        names.sort();
        names.dedup();
        Ok(names)
    }

    /// Deletes every object of the store.
    pub(crate) fn delete_all(&self) -> Result<(), StoreError> {
        use futures::{StreamExt, TryStreamExt};
        let objects = self.objects.clone();
        self.block_on
            .0
            .block_on(async move {
                let locations = objects.list(None).map_ok(|m| m.location).boxed();
                objects
                    .delete_stream(locations)
                    .try_collect::<Vec<_>>()
                    .await
            })
            .map(|_| ())
            .map_err(|e| self.err("", e))
    }
}

/// The prefix holding the object at `url` and the object's name: for the lock beside a
/// store, `s3://b/dir/x.zarr` gives the prefix `s3://b/dir` and `x.zarr`.
pub(crate) fn parent_and_name(url: &Path) -> Result<(S3Prefix, String), StoreError> {
    let text = url.to_string_lossy();
    let (bucket, key) = split_url(&text).map_err(|e| remote_err(&text, e))?;
    let (dir, name) = key.rsplit_once('/').unwrap_or(("", key.as_str()));
    if name.is_empty() {
        return Err(remote_err(
            &text,
            "a store needs a name inside the bucket (s3://BUCKET/NAME.zarr)",
        ));
    }
    let parent = if dir.is_empty() {
        format!("s3://{bucket}")
    } else {
        format!("s3://{bucket}/{dir}")
    };
    Ok((S3Prefix::open(&parent)?, name.to_string()))
}

#[cfg(test)]
mod tests {
    use super::split_url;

    #[test]
    fn urls_split_into_bucket_and_prefix() {
        let s = |u: &str| split_url(u).map(|(b, p)| format!("{b}|{p}"));
        assert_eq!(
            s("s3://builds/site/b.zarr"),
            Ok("builds|site/b.zarr".into())
        );
        assert_eq!(s("s3://builds/b.zarr/"), Ok("builds|b.zarr".into()));
        assert_eq!(s("s3://builds"), Ok("builds|".into()));
        assert!(s("s3:///b.zarr").unwrap_err().contains("no bucket"));
        assert!(s("s3://b/x//y").unwrap_err().contains("segments"));
        assert!(s("s3://b/../y").unwrap_err().contains("segments"));
    }
}
