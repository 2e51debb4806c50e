//! `stereoct upgrade`: a store of an older format rewritten in place as the current one.
//!
//! The new store is built beside the old one from its layers (each read and checked
//! against its record, so a damaged layer stops the upgrade before anything changes),
//! with the layers' provenance kept, and swapped in by [`Store::commit`]: a killed
//! upgrade leaves the old store as it was (the next writer removes the partial one beside
//! it) or the new one complete.

use std::path::Path;

use super::{FORMAT_VERSION, Store, StoreError, lock};

/// What [`upgrade`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Upgraded {
    /// The format the store had.
    pub from: u32,
    /// The format it has now ([`FORMAT_VERSION`], or `from` when nothing was to be done).
    pub to: u32,
    pub layers: usize,
    pub levels: usize,
}

/// Rewrites the store at `path` as format [`FORMAT_VERSION`] (levels included); a store
/// already at it is left untouched. A store with an unfinished rewrite is refused: the
/// next `ingest --append` resumes that first, from the build's files.
pub fn upgrade(path: &Path) -> Result<Upgraded, StoreError> {
    if super::is_remote(path) {
        return Err(StoreError::Remote {
            path: path.to_path_buf(),
            message: "upgrade swaps a rewritten store in by a rename, which object storage lacks: upgrade a local copy and upload it".into(),
        });
    }
    let lock = lock::acquire(path, "upgrade")?;
    let old = Store::open(path)?;
    let from = old.format_version();
    if from >= FORMAT_VERSION {
        return Ok(Upgraded {
            from,
            to: from,
            layers: old.layers().len(),
            levels: old.level_count(),
        });
    }
    if let Some(r) = old.rewrite() {
        return Err(StoreError::NotAStore {
            path: path.to_path_buf(),
            reason: format!(
                "an interrupted rewrite of {} ({}); resume it with `stereoct ingest --append` before upgrading",
                r.describe(),
                r.command
            ),
        });
    }
    let mut new = Store::create_staged(path, old.header().clone(), lock, None)?;
    for &layer in old.layers() {
        let data = old.read_layer(layer)?;
        let provenance = old
            .record(layer)
            .map(|r| r.provenance.clone())
            .unwrap_or_default();
        new.write_layer(&data, provenance)?;
    }
    drop(old);
    new.commit(true)?;
    Ok(Upgraded {
        from,
        to: new.format_version(),
        layers: new.layers().len(),
        levels: new.level_count(),
    })
}
