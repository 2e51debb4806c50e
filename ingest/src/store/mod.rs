//! The OME-Zarr (NGFF 0.5, Zarr v3) build-volume store.
//!
//! # Layout
//!
//! ```text
//! STORE.zarr/zarr.json                root group; attributes["stereoct"]: header, layers
//! STORE.zarr/records/<layer>/zarr.json  one group per layer; attributes["stereoct"]: its
//!                                     provenance, statistics and content checksums
//! STORE.zarr/<channel>/zarr.json      one NGFF 0.5 image per channel: attributes["ome"]
//! STORE.zarr/<channel>/0/zarr.json    that image's level 0: a (nz, ny, nx) array
//! STORE.zarr/<channel>/0/c/<z>/<j>/<i>  from format 6, shards of (1, ny, nx) rounded up to
//!                                     whole tiles (up to 4096 a side): one file per
//!                                     layer, holding tiles
//!                                     of (1, 256, 256) nodes, each zstd then a crc32c
//!                                     checksum, and an index with its own crc32c
//!                                     ([`tiles`]); before, unsharded chunks of
//!                                     (1, min(ny, 512), min(nx, 512)), zstd (gzip
//!                                     before format 4) then a crc32c checksum
//! STORE.zarr/<channel>/<l>/...        from format 5, levels l = 1, 2, ...: x and y
//!                                     halved l times, (nz, ceil(ny / 2^l), ceil(nx / 2^l)),
//!                                     chunked and encoded as level 0
//! .STORE.zarr.lock                    beside the store: the one writer's lock
//! ```
//!
//! Channels: `unfused`, `fused`, `thickness`, `densification`, `fused_thickness`, `height`
//! (float32 millimetres, fill NaN = no data) and `geometry` (uint8, fill 0 = powder).
//!
//! Each channel is its own image group because an NGFF `multiscales` entry describes one
//! image and ome-zarr-py (0.21) reads only `multiscales[0]` of a group: seven entries in the
//! root would show one channel. The root carries no `ome` key; open `STORE.zarr/<channel>`
//! with an OME-Zarr reader, or `STORE.zarr/<channel>/0` as a plain Zarr array.
//!
//! # Levels
//!
//! A format-5 store keeps a pyramid per channel ([`levels`]): level `l` is the mean of the
//! finite values of each `2^l x 2^l` block of level 0 (geometry by majority), down to the
//! first level at most 128 nodes a side; its `multiscales` entry lists every level with
//! its scale (the xy spacing doubles per level) and translation (a node at the centre of
//! its block). z is never halved. Each layer's slice of every level is written with the
//! layer, so an append writes that layer's chunks and no other chunk. Stores of formats 1
//! to 4 have level 0 only and keep it so when appended to.
//!
//! # Coordinates
//!
//! Axes `z, y, x` in millimetres, scale `[layer_spacing_mm, spacing_mm, spacing_mm]`.
//! Slice `k` holds layer `first_layer + k`; the z translation is
//! `(first_layer - 1) * layer_spacing_mm`, so a slice sits at the nominal height of the
//! bottom of its layer (layer 1 at z = 0). The y and x translations are the grid origin.
//!
//! # Durability
//!
//! - One writer: every write holds the lock beside the store ([`lock`]).
//! - Every file is replaced atomically (temporary name, fsync, rename; [`fsio`]), so a
//!   reader sees a chunk, record or root either old or new, never torn.
//! - [`Store::write_layer`] writes the layer's chunks first (every level), then its record
//!   (which holds a crc32c of each channel's content at every level), then the root listing
//!   it: a killed writer leaves only complete layers listed. A reader checks every layer it reads against its record; a
//!   layer caught between its new chunks and its new record is read again once the record
//!   lands, so a reader sees the old layer or the new one, never a mix.
//! - Replacing listed layers (a re-ingest, and the recompute of the layers above it) is
//!   announced in the root first ([`Rewrite`]) and cleared when done, so an interrupted
//!   replacement is reported by every reader and resumed by the next ingest.
//! - A new store (and a replacement of a whole store) is built beside its path and moved
//!   into place complete ([`Store::create_staged`], [`Store::commit`]).
//! - Every chunk carries Zarr's `crc32c` codec: a flipped bit is an error, not a value. A
//!   listed layer's missing chunk is an error naming the file, never "no data".
//! - A store in object storage (an `s3://` path, [`backend`]) keeps these rules with
//!   object semantics in place of renames: a PUT replaces an object whole, the lock is an
//!   object created only where none is, and a new store is written in place with its root
//!   last (deleted if the creation fails); a store there is never replaced whole.

pub mod backend;
mod fsio;
pub(crate) use fsio::write_atomic;
pub mod levels;
pub mod lock;
#[cfg(feature = "s3")]
mod s3;
pub mod tiles;
pub mod upgrade;
pub mod verify;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use zarrs::array::codec::{Crc32cCodec, ZstdCodec};
use zarrs::array::{Array, ArrayBuilder, CodecOptions, Element, data_type};
use zarrs::config::global_config;

use crate::surface::grid::{Grid, Map2, Mask2};
use backend::Backend;
pub use backend::is_remote;
pub use lock::{LockHolder, WriteLock};
use tiles::Check;
pub use tiles::{NodeRect, TILE_EDGE, TileSums};

/// The `format_version` this build writes for new stores. It also reads and appends to
/// versions 1 (records in the root, converted to 2 when next written), 2 (no crc32c
/// codec on the chunks; its layers written by this build carry content checksums) and 3
/// (gzip chunks, which appends keep: an array's codecs are part of its metadata) and 4
/// (level 0 only, which appends keep: a level must hold every layer or none) and 5
/// (unsharded chunks of up to 512 x 512 nodes, which appends keep).
pub const FORMAT_VERSION: u32 = 6;

/// The first format version with levels above 0.
const LEVELS_VERSION: u32 = 5;

/// More levels than any grid a `usize` can index could have: a bound on what a damaged
/// root can make a reader open.
const MAX_LEVELS: usize = 40;

/// Largest shard edge in y and x: a layer of any grid up to 4096 nodes a side (the full
/// platform at 144 um is 1410 x 938) is one file per channel and level; a float shard is
/// then at most 64 MiB.
const MAX_SHARD_EDGE: usize = 4096;

/// Arrays a layer write encodes and syncs at once (see [`Store::write_layer_chunks`]).
const WRITER_THREADS: usize = 8;

/// zstd's default level. Float heights barely compress (gzip 5 kept 91 % of the bytes at
/// about 17 MB/s); zstd keeps about as much at several times the speed either way.
const ZSTD_LEVEL: i32 = 3;

/// How long a reader waits for a live writer to finish the layer it caught mid-rewrite.
const READ_RETRY: Duration = Duration::from_secs(20);

/// One quantity stored per layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Channel {
    Unfused,
    Fused,
    Thickness,
    Densification,
    FusedThickness,
    Height,
    Geometry,
}

impl Channel {
    /// Every channel, in storage order.
    pub const ALL: [Channel; 7] = [
        Channel::Unfused,
        Channel::Fused,
        Channel::Thickness,
        Channel::Densification,
        Channel::FusedThickness,
        Channel::Height,
        Channel::Geometry,
    ];

    /// The float32 (millimetre) channels.
    pub const FLOAT: [Channel; 6] = [
        Channel::Unfused,
        Channel::Fused,
        Channel::Thickness,
        Channel::Densification,
        Channel::FusedThickness,
        Channel::Height,
    ];

    /// The name used for the channel's group in the store and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Channel::Unfused => "unfused",
            Channel::Fused => "fused",
            Channel::Thickness => "thickness",
            Channel::Densification => "densification",
            Channel::FusedThickness => "fused_thickness",
            Channel::Height => "height",
            Channel::Geometry => "geometry",
        }
    }

    /// The channel called `s` (as [`Channel::name`] spells it).
    pub fn parse(s: &str) -> Option<Channel> {
        Channel::ALL.into_iter().find(|c| c.name() == s)
    }

    fn index(self) -> usize {
        self as usize
    }
}

impl std::fmt::Display for Channel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Everything stored for one layer, all on the store's grid.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerData {
    pub layer: u32,
    pub unfused: Map2,
    pub fused: Map2,
    pub thickness: Map2,
    pub densification: Map2,
    pub fused_thickness: Map2,
    pub height: Map2,
    pub geometry: Mask2,
}

/// The field of a float channel in a struct with one field per channel (named as the
/// channels are); `None` for [`Channel::Geometry`].
macro_rules! float_field {
    ($s:expr, $channel:expr) => {
        match $channel {
            Channel::Unfused => Some(&$s.unfused),
            Channel::Fused => Some(&$s.fused),
            Channel::Thickness => Some(&$s.thickness),
            Channel::Densification => Some(&$s.densification),
            Channel::FusedThickness => Some(&$s.fused_thickness),
            Channel::Height => Some(&$s.height),
            Channel::Geometry => None,
        }
    };
}

impl LayerData {
    /// The map of a float channel; `None` for [`Channel::Geometry`].
    pub fn map(&self, channel: Channel) -> Option<&Map2> {
        float_field!(self, channel)
    }
}

/// What a store knows before any layer arrives.
#[derive(Debug, Clone, PartialEq)]
pub struct StoreHeader {
    pub grid: Grid,
    /// Nominal z step between slices (the layer thickness), mm.
    pub layer_spacing_mm: f64,
    /// The layer number stored at z index 0.
    pub first_layer: u32,
    /// The build manifest, stored as given.
    pub manifest: Value,
    /// The stereo calibration, stored as given.
    pub calibration: Value,
}

/// Summary of one float channel of one layer. Min, max and mean ignore NaN and are `None`
/// when every value is NaN (JSON has no NaN).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChannelStats {
    pub min: Option<f64>,
    pub max: Option<f64>,
    pub mean: Option<f64>,
    /// Fraction of grid nodes with no data.
    pub nan_fraction: f64,
}

/// Per-layer summary kept in the store's metadata, so a viewer can plot trends without
/// reading chunks. Part means use nodes with geometry != 0, powder means geometry == 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LayerStats {
    pub unfused: ChannelStats,
    pub fused: ChannelStats,
    pub thickness: ChannelStats,
    pub densification: ChannelStats,
    pub fused_thickness: ChannelStats,
    pub height: ChannelStats,
    /// Fraction of grid nodes that are part (geometry != 0).
    pub part_fraction: f64,
    pub thickness_mean_part: Option<f64>,
    pub thickness_mean_powder: Option<f64>,
    pub densification_mean_part: Option<f64>,
    pub densification_mean_powder: Option<f64>,
}

impl LayerStats {
    /// The stats of a float channel; `None` for [`Channel::Geometry`].
    pub fn channel(&self, channel: Channel) -> Option<&ChannelStats> {
        float_field!(self, channel)
    }
}

/// What the store keeps about one completed layer besides its chunks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerRecord {
    /// Where the layer's data came from, stored as the writer gave it.
    pub provenance: Value,
    pub stats: LayerStats,
    /// crc32c (8 hex digits) of each channel's stored values for this layer (little-endian,
    /// row-major on the grid): readers check what they read against it. Absent in layers
    /// written before format 3.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checksums: Option<BTreeMap<Channel, String>>,
    /// The same for each level above 0 (keyed by level): absent in stores without levels.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level_checksums: Option<BTreeMap<u32, BTreeMap<Channel, String>>>,
    /// The same per tile, for region reads ([`tiles`]): absent before format 6.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tiles: Option<TileSums>,
}

impl LayerRecord {
    /// The checksums the record holds for `level`.
    fn checksums_at(&self, level: usize) -> Option<&BTreeMap<Channel, String>> {
        if level == 0 {
            return self.checksums.as_ref();
        }
        self.level_checksums.as_ref()?.get(&(level as u32))
    }
}

/// A replacement of listed layers in progress, recorded in the root before it starts and
/// removed when it ends.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rewrite {
    /// Every layer whose stored content the replacement rewrites, ascending.
    pub layers: Vec<u32>,
    /// Of those, the layers read again from the build's files; the others are recomputed
    /// from their stored surfaces.
    pub from_inputs: Vec<u32>,
    /// The command that started it.
    pub command: String,
}

impl Rewrite {
    /// "layers 4..10" or "layer 4".
    pub fn describe(&self) -> String {
        describe_layers(&self.layers)
    }
}

/// "layer 4", "layers 4..10", or "layers 4, 6, 9" for a non-contiguous list.
pub fn describe_layers(layers: &[u32]) -> String {
    match layers {
        [] => "no layers".to_string(),
        [one] => format!("layer {one}"),
        [a, .., b] if (b - a) as usize + 1 == layers.len() => format!("layers {a}..{b}"),
        _ => {
            let list: Vec<String> = layers.iter().map(u32::to_string).collect();
            format!("layers {}", list.join(", "))
        }
    }
}

/// Why a store operation failed. Every message names the store path, and the file where
/// one file is at fault.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// A file-system operation failed.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The Zarr library refused an operation or could not decode what it read.
    #[error("{}: zarr: {message}", path.display())]
    Zarr { path: PathBuf, message: String },
    /// The path holds no stereoct store, or its metadata is malformed.
    #[error("{}: not a stereoct store: {reason}", path.display())]
    NotAStore { path: PathBuf, reason: String },
    /// A store whose creation was cut short: it has partial files but no root.
    #[error(
        "{}: an unfinished store creation (partial files, no zarr.json); run `stereoct ingest` without --append to replace it",
        path.display()
    )]
    Unfinished { path: PathBuf },
    /// The store was written in a format version this build cannot read.
    #[error(
        "{}: unsupported stereoct store format_version {found} (this build reads 1 to {FORMAT_VERSION})",
        path.display()
    )]
    UnsupportedVersion { path: PathBuf, found: Value },
    /// The layer was never completely written to the store.
    #[error("{}: layer {layer} is not in the store", path.display())]
    LayerNotInStore { path: PathBuf, layer: u32 },
    /// The layer number lies below the store's first layer, so it has no z index.
    #[error("{}: layer {layer} is below the store's first layer {first_layer}", path.display())]
    LayerOutOfRange {
        path: PathBuf,
        layer: u32,
        first_layer: u32,
    },
    /// A listed layer's chunk file is not there.
    #[error("{}: layer {layer}, channel {channel}: chunk file {} is missing", path.display(), file.display())]
    MissingChunk {
        path: PathBuf,
        layer: u32,
        channel: Channel,
        file: PathBuf,
    },
    /// A chunk file could not be decoded (a failed crc32c check among others).
    #[error("{}: layer {layer}, channel {channel}: chunk file {} is damaged: {message}", path.display(), file.display())]
    DamagedChunk {
        path: PathBuf,
        layer: u32,
        channel: Channel,
        file: PathBuf,
        message: String,
    },
    /// What a layer's chunks hold is not what its record says they hold.
    #[error(
        "{}: layer {layer}, channel {channel}: the chunks do not match the layer's record ({detail})",
        path.display()
    )]
    ChecksumMismatch {
        path: PathBuf,
        layer: u32,
        channel: Channel,
        /// The checksums and the likely cause.
        detail: String,
    },
    /// Data or arrays do not match the store's grid.
    #[error("{}: shape mismatch: {what}", path.display())]
    ShapeMismatch { path: PathBuf, what: String },
    /// The header cannot describe a store (empty grid, non-positive spacing).
    #[error("{}: invalid store header: {reason}", path.display())]
    InvalidHeader { path: PathBuf, reason: String },
    /// The path already exists and overwriting was not asked for.
    #[error("{} already exists (overwrite it to replace it)", path.display())]
    Exists { path: PathBuf },
    /// The store has no such resolution level.
    #[error("{}: no level {level} (the store has levels 0 to {})", path.display(), count - 1)]
    NoSuchLevel {
        path: PathBuf,
        level: usize,
        count: usize,
    },
    /// Object storage refused a request or could not be reached.
    #[error("{}: object storage: {message}", path.display())]
    Remote { path: PathBuf, message: String },
    /// Another process is writing the store.
    #[error("{}: the store is being written by {holder}; one writer per store", path.display())]
    Locked { path: PathBuf, holder: String },
}

/// The `stereoct` attributes of the root group, as stored.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StereoctAttrs {
    format_version: u32,
    writer: String,
    grid: Grid,
    layer_spacing_mm: f64,
    first_layer: u32,
    manifest: Value,
    calibration: Value,
    conventions: Value,
    layers: Vec<u32>,
    /// The number of levels, level 0 included; absent before format 5 (level 0 only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    levels: Option<usize>,
    /// A replacement of listed layers that has not finished.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rewrite: Option<Rewrite>,
    /// Format 1 only: the records, keyed by layer ("12").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    layer_records: Option<BTreeMap<u32, LayerRecord>>,
}

/// What lies at a store path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Presence {
    Absent,
    /// A directory with a root `zarr.json` (a store, or at least a Zarr group).
    Store,
    /// A directory with only what an interrupted creation leaves: channel folders, records,
    /// temporary files, but no root `zarr.json`.
    Unfinished,
    /// An empty directory.
    Empty,
    /// Anything else (a file, a directory of other things): never replaced.
    Foreign,
}

/// What is at `path`, without opening it as a store. In object storage there are no
/// empty directories: a prefix with no objects is [`Presence::Absent`], and one that cannot
/// be listed [`Presence::Foreign`] (so nothing replaces it).
pub fn presence(path: &Path) -> Presence {
    presence_checked(path).unwrap_or(Presence::Foreign)
}

/// [`presence`], with the reason a prefix in object storage could not be listed (no such
/// bucket, refused credentials) instead of calling it foreign.
pub fn presence_checked(path: &Path) -> Result<Presence, StoreError> {
    if is_remote(path) {
        let names = Backend::open(path)?.child_names("")?;
        return Ok(if names.is_empty() {
            Presence::Absent
        } else {
            presence_of(&names)
        });
    }
    Ok(local_presence(path))
}

fn local_presence(path: &Path) -> Presence {
    let Ok(meta) = fs::symlink_metadata(path) else {
        return Presence::Absent;
    };
    if !meta.is_dir() {
        return Presence::Foreign;
    }
    if path.join("zarr.json").is_file() {
        return Presence::Store;
    }
    let Ok(entries) = fs::read_dir(path) else {
        return Presence::Foreign;
    };
    let names: Vec<String> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    if names.is_empty() {
        return Presence::Empty;
    }
    presence_of(&names)
}

/// What a directory (or prefix) holding `names`, not empty, is.
fn presence_of(names: &[String]) -> Presence {
    if names.iter().any(|n| n == "zarr.json") {
        return Presence::Store;
    }
    let partial = |n: &String| {
        n == RECORDS
            || Channel::parse(n).is_some()
            || n.starts_with(fsio::TMP_PREFIX)
            || n.starts_with(".zarr.json.tmp")
    };
    if names.iter().all(partial) {
        Presence::Unfinished
    } else {
        Presence::Foreign
    }
}

/// An open build-volume store.
pub struct Store {
    /// Where readers find the store (for a staged store: where it will be moved).
    path: PathBuf,
    /// Where its files are now: `path`, or the staging directory beside it.
    root: PathBuf,
    header: StoreHeader,
    format_version: u32,
    /// Complete layers, ascending.
    layers: Vec<u32>,
    records: BTreeMap<u32, LayerRecord>,
    rewrite: Option<Rewrite>,
    /// False for a format-1 store until its records are written out as files.
    records_on_disk: bool,
    /// A store in object storage that is being created: its root `zarr.json` (which makes
    /// it a store for readers) is written by [`Store::commit`]; dropped before that, its
    /// objects are deleted. Object storage has no rename to stage a whole store with.
    unpublished: bool,
    storage: Arc<Backend>,
    /// Per channel, in [`Channel::ALL`] order, one array per level.
    arrays: Vec<Vec<Array<Backend>>>,
    /// Held by a store opened for writing; taken on the first write otherwise.
    lock: Option<WriteLock>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store")
            .field("path", &self.path)
            .field("header", &self.header)
            .field("layers", &self.layers)
            .finish_non_exhaustive()
    }
}

impl Drop for Store {
    /// A staged store that was never committed (its ingest failed) leaves nothing behind.
    fn drop(&mut self) {
        if self.root != self.path {
            let _ = fs::remove_dir_all(&self.root);
        }
        #[cfg(feature = "s3")]
        if let (true, Backend::S3(s3)) = (self.unpublished, self.storage.as_ref()) {
            let _ = s3.delete_all();
        }
    }
}

/// The values of one channel of one layer at one level, as stored.
enum Slice {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

impl Slice {
    fn crc(&self) -> String {
        match self {
            Slice::F32(v) => crc_f32(v),
            Slice::U8(v) => crc_u8(v),
        }
    }
}

/// One channel at one level over consecutive layers (see [`Store::read_volume_level`]).
#[derive(Debug, Clone, PartialEq)]
pub struct LevelVolume {
    pub channel: Channel,
    pub level: usize,
    /// The level's grid in x and y.
    pub grid: Grid,
    /// The layer of slice 0.
    pub first_layer: u32,
    /// The number of slices (layers).
    pub nz: usize,
    /// `nz * grid.ny * grid.nx` values, x fastest, then y, then z.
    pub values: Vec<f32>,
}

impl Store {
    /// Creates an empty store at `path` atomically: built beside it, then moved into place
    /// (replacing an existing store only if `overwrite`, see [`Store::commit`]).
    pub fn create(path: &Path, header: StoreHeader, overwrite: bool) -> Result<Store, StoreError> {
        let lock = lock::acquire(path, "create")?;
        let mut store = Store::create_staged(path, header, lock, None)?;
        store.commit(overwrite)?;
        Ok(store)
    }

    /// Creates an empty store in a staging directory beside `path` (`.NAME.partial-PID`),
    /// to be filled and then moved into place by [`Store::commit`]. Readers of `path` see
    /// nothing of it until then. `lock` must be the lock of `path`. `level_count` is the
    /// number of resolution levels, level 0 included (see [`levels`]); `None` for the
    /// default, down to the first level at most 128 nodes a side.
    pub fn create_staged(
        path: &Path,
        header: StoreHeader,
        lock: WriteLock,
        level_count: Option<usize>,
    ) -> Result<Store, StoreError> {
        validate_header(path, &header)?;
        let most = levels::max_level_count(&header.grid);
        let level_count = level_count.unwrap_or_else(|| levels::level_count(&header.grid));
        if !(1..=most).contains(&level_count) {
            return Err(StoreError::InvalidHeader {
                path: path.to_path_buf(),
                reason: format!(
                    "{level_count} levels: a {} x {} grid has 1 to {most} (the last 1 node wide)",
                    header.grid.nx, header.grid.ny
                ),
            });
        }
        remove_stale_siblings(path)?;
        let remote = is_remote(path);
        let root = if remote {
            path.to_path_buf()
        } else {
            staging_dir(path)
        };
        if !remote {
            fs::create_dir_all(&root).map_err(io_err(&root))?;
        }
        let storage = Arc::new(Backend::open(&root)?);
        if remote {
            clear_remote_target(path, &storage)?;
        }
        let mut arrays = Vec::with_capacity(Channel::ALL.len());
        for channel in Channel::ALL {
            let mut channel_arrays = Vec::with_capacity(level_count);
            for level in 0..level_count {
                let grid = levels::level_grid(&header.grid, level);
                // A shard holds whole tiles: past the grid's edge, tiles are padded (and
                // tiles of nothing but fill are not written).
                let tile = |n: usize| n.clamp(1, TILE_EDGE);
                let shard =
                    |n: usize| n.max(1).next_multiple_of(tile(n)).min(MAX_SHARD_EDGE) as u64;
                let tiles = vec![1, tile(grid.ny) as u64, tile(grid.nx) as u64];
                let shard = vec![1, shard(grid.ny), shard(grid.nx)];
                let shape = vec![0, grid.ny as u64, grid.nx as u64];
                let mut builder = if channel == Channel::Geometry {
                    ArrayBuilder::new(shape, shard, data_type::uint8(), 0u8)
                } else {
                    ArrayBuilder::new(shape, shard, data_type::float32(), f32::NAN)
                };
                let zstd = ZstdCodec::new(ZSTD_LEVEL, false);
                builder
                    .subchunk_shape(tiles)
                    .bytes_to_bytes_codecs(vec![Arc::new(zstd), Arc::new(Crc32cCodec::new())])
                    .dimension_names(Some(["z", "y", "x"]));
                let array = builder
                    .build(storage.clone(), &array_node_path(channel, level))
                    .map_err(|e| zarr_err(path, e.to_string()))?;
                let array = in_tile_order(array);
                write_array_json(&storage, &array)?;
                channel_arrays.push(array);
            }
            write_group_json(
                &storage,
                channel.name(),
                ome_image_attrs(channel, &header, level_count),
            )?;
            arrays.push(channel_arrays);
        }
        let mut store = Store {
            path: path.to_path_buf(),
            root,
            header,
            format_version: FORMAT_VERSION,
            layers: Vec::new(),
            records: BTreeMap::new(),
            rewrite: None,
            records_on_disk: true,
            unpublished: remote,
            storage,
            arrays,
            lock: Some(lock),
        };
        write_group_json(&store.storage, RECORDS, records_group_attrs())?;
        store.write_root()?;
        Ok(store)
    }

    /// Moves a staged store into place. An existing store (or an empty directory, or what
    /// an interrupted creation left) at the path is replaced only if `overwrite`, by an
    /// atomic exchange where the platform has one; anything else there is never touched.
    /// A no-op for a store that is not staged.
    pub fn commit(&mut self, overwrite: bool) -> Result<(), StoreError> {
        if self.unpublished {
            self.unpublished = false;
            let written = self.write_root();
            self.unpublished = written.is_err();
            return written;
        }
        if self.root == self.path {
            return Ok(());
        }
        let staged = self.root.clone();
        let path = self.path.clone();
        let discard = |e: StoreError| {
            let _ = fs::remove_dir_all(&staged);
            e
        };
        match presence(&path) {
            Presence::Absent => {
                fs::rename(&staged, &path).map_err(|e| discard(io_err(&path)(e)))?;
            }
            Presence::Foreign => {
                return Err(discard(StoreError::NotAStore {
                    path,
                    reason: "refusing to overwrite: not a directory, or a non-empty directory without zarr.json".into(),
                }));
            }
            _ if !overwrite => return Err(discard(StoreError::Exists { path })),
            _ => {
                fsio::exchange(&staged, &path).map_err(|e| discard(io_err(&path)(e)))?;
                // `staged` now holds the old store; a crash here leaves it for the next
                // writer to remove.
                fs::remove_dir_all(&staged).map_err(io_err(&staged))?;
            }
        }
        fsio::sync_dir(&lock::parent_dir(&path)).map_err(io_err(&path))?;
        self.root = path.clone();
        self.storage = Arc::new(Backend::open(&path)?);
        for (channel_arrays, channel) in self.arrays.iter_mut().zip(Channel::ALL) {
            for (level, array) in channel_arrays.iter_mut().enumerate() {
                *array = open_array(&self.storage, channel, level)
                    .map_err(|e| zarr_err(&path, e.to_string()))?;
            }
        }
        Ok(())
    }

    /// Opens an existing store for reading, checking its format version, its channel
    /// groups and array shapes, and that every listed layer has a record.
    pub fn open(path: &Path) -> Result<Store, StoreError> {
        let not_a_store = |reason: String| StoreError::NotAStore {
            path: path.to_path_buf(),
            reason,
        };
        let storage = Arc::new(Backend::open(path)?);
        let Some(bytes) = storage.get_bytes("zarr.json")? else {
            if presence(path) == Presence::Unfinished {
                return Err(StoreError::Unfinished {
                    path: path.to_path_buf(),
                });
            }
            return Err(not_a_store("no zarr.json".to_string()));
        };
        let root: Value = serde_json::from_slice(&bytes)
            .map_err(|e| not_a_store(format!("zarr.json is not JSON: {e}")))?;
        check_group(&root).map_err(|r| not_a_store(format!("zarr.json {r}")))?;
        let attrs = root
            .get("attributes")
            .and_then(|a| a.get("stereoct"))
            .ok_or_else(|| not_a_store("no \"stereoct\" attributes".to_string()))?;
        let found = attrs.get("format_version").cloned().unwrap_or(Value::Null);
        let format_version = found
            .as_u64()
            .filter(|v| (1..=u64::from(FORMAT_VERSION)).contains(v))
            .ok_or_else(|| StoreError::UnsupportedVersion {
                path: path.to_path_buf(),
                found: found.clone(),
            })? as u32;
        let attrs: StereoctAttrs = serde_json::from_value(attrs.clone())
            .map_err(|e| not_a_store(format!("\"stereoct\" attributes: {e}")))?;
        let level_count = match attrs.levels {
            None if format_version < LEVELS_VERSION => 1,
            Some(n) if format_version >= LEVELS_VERSION && (1..=MAX_LEVELS).contains(&n) => n,
            other => {
                return Err(not_a_store(format!(
                    "format {format_version} with levels {other:?} (from format {LEVELS_VERSION} a count of 1 to {MAX_LEVELS}, before it none)"
                )));
            }
        };

        // The arrays' and the records' metadata are read in parallel (an object store
        // answers each in a round trip); errors are reported in order all the same.
        let opened: Vec<Vec<_>> = Channel::ALL
            .par_iter()
            .map(|&channel| {
                (0..level_count)
                    .into_par_iter()
                    .map(|level| open_array(&storage, channel, level))
                    .collect()
            })
            .collect();
        let mut arrays = Vec::with_capacity(Channel::ALL.len());
        for (channel, opened) in Channel::ALL.into_iter().zip(opened) {
            check_channel_group(&storage, channel, level_count).map_err(&not_a_store)?;
            let mut channel_arrays = Vec::with_capacity(level_count);
            for (level, array) in opened.into_iter().enumerate() {
                let array = array
                    .map_err(|e| not_a_store(format!("channel {channel}, level {level}: {e}")))?;
                let grid = levels::level_grid(&attrs.grid, level);
                let shape = array.shape();
                if shape.len() != 3 || shape[1] != grid.ny as u64 || shape[2] != grid.nx as u64 {
                    return Err(StoreError::ShapeMismatch {
                        path: path.to_path_buf(),
                        what: format!(
                            "channel {channel} level {level} has shape {shape:?}, its grid is ny = {}, nx = {}",
                            grid.ny, grid.nx
                        ),
                    });
                }
                channel_arrays.push(array);
            }
            arrays.push(channel_arrays);
        }

        let mut layers = attrs.layers;
        layers.sort_unstable();
        layers.dedup();
        for &layer in &layers {
            let z = u64::from(layer.checked_sub(attrs.first_layer).ok_or_else(|| {
                not_a_store(format!(
                    "layer {layer} is below first_layer {}",
                    attrs.first_layer
                ))
            })?);
            if arrays.iter().flatten().any(|a| a.shape()[0] <= z) {
                return Err(not_a_store(format!(
                    "layer {layer} is listed but lies beyond an array's z extent"
                )));
            }
        }
        let records_on_disk = attrs.layer_records.is_none();
        let mut records = attrs.layer_records.unwrap_or_default();
        records.retain(|layer, _| layers.binary_search(layer).is_ok());
        let read: Vec<_> = if records_on_disk {
            layers
                .par_iter()
                .map(|&layer| read_record(&storage, path, layer))
                .collect()
        } else {
            Vec::new()
        };
        for (k, read) in read.into_iter().enumerate() {
            records.insert(layers[k], read?);
        }
        for &layer in &layers {
            if !records.contains_key(&layer) {
                return Err(not_a_store(format!(
                    "layer {layer} is listed without a record"
                )));
            }
        }

        let header = StoreHeader {
            grid: attrs.grid,
            layer_spacing_mm: attrs.layer_spacing_mm,
            first_layer: attrs.first_layer,
            manifest: attrs.manifest,
            calibration: attrs.calibration,
        };
        validate_header(path, &header)?;
        Ok(Store {
            path: path.to_path_buf(),
            root: path.to_path_buf(),
            header,
            format_version,
            layers,
            records,
            rewrite: attrs.rewrite,
            records_on_disk,
            unpublished: false,
            storage,
            arrays,
            lock: None,
        })
    }

    /// Opens an existing store for writing under `lock` (the lock of `path`), removing what
    /// killed writers left beside it.
    pub fn open_writer(path: &Path, lock: WriteLock) -> Result<Store, StoreError> {
        remove_stale_siblings(path)?;
        let mut store = Store::open(path)?;
        store.lock = Some(lock);
        Ok(store)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn header(&self) -> &StoreHeader {
        &self.header
    }

    /// The format version of the store as it is on disk.
    pub fn format_version(&self) -> u32 {
        self.format_version
    }

    /// The completely written layers, ascending.
    pub fn layers(&self) -> &[u32] {
        &self.layers
    }

    pub fn record(&self, layer: u32) -> Option<&LayerRecord> {
        self.records.get(&layer)
    }

    /// A replacement of listed layers that was started and has not ended: in progress if
    /// [`lock::live_writer`] names a writer, interrupted otherwise.
    pub fn rewrite(&self) -> Option<&Rewrite> {
        self.rewrite.as_ref()
    }

    /// The warning a reader should show for this store, if any: an interrupted (or running)
    /// replacement means listed layers may hold stale metrics.
    pub fn reader_warning(&self) -> Option<String> {
        let r = self.rewrite.as_ref()?;
        Some(match lock::live_writer(&self.path) {
            Some(holder) => format!(
                "{}: {} being rewritten by {holder} ({}); their metrics may change",
                self.path.display(),
                r.describe(),
                r.command
            ),
            None => format!(
                "{}: an interrupted rewrite of {} ({}): their metrics may be stale; the next `stereoct ingest --append` resumes it",
                self.path.display(),
                r.describe(),
                r.command
            ),
        })
    }

    /// Records in the root that `rewrite` is about to replace listed layers.
    pub fn begin_rewrite(&mut self, rewrite: Rewrite) -> Result<(), StoreError> {
        self.rewrite = Some(rewrite);
        self.write_root()
    }

    /// Clears the mark of [`Store::begin_rewrite`].
    pub fn end_rewrite(&mut self) -> Result<(), StoreError> {
        if self.rewrite.take().is_some() {
            self.write_root()?;
        }
        Ok(())
    }

    /// Writes (or replaces) one layer: chunks for every channel at every level first, then
    /// its record, then the root listing it. Writing the same data and provenance again
    /// leaves every file byte-identical.
    pub fn write_layer(&mut self, data: &LayerData, provenance: Value) -> Result<(), StoreError> {
        self.check_layer_data(data)?;
        self.z_of(data.layer)?;
        self.ensure_lock()?;
        let sums = self.write_layer_chunks(data)?;
        let mut by_level = vec![BTreeMap::new(); self.level_count()];
        let mut tiles = TileSums {
            edge: TILE_EDGE,
            levels: BTreeMap::new(),
        };
        for (&channel, channel_sums) in Channel::ALL.iter().zip(sums) {
            for (level, (crc, tile_crcs)) in channel_sums.into_iter().enumerate() {
                by_level[level].insert(channel, crc);
                let at = tiles.levels.entry(level as u32).or_default();
                at.insert(channel, tile_crcs);
            }
        }
        let mut by_level = by_level.into_iter();
        let checksums = by_level.next();
        let upper: BTreeMap<u32, _> = (1..).zip(by_level).collect();
        let record = LayerRecord {
            provenance,
            stats: layer_stats(data),
            checksums,
            level_checksums: (!upper.is_empty()).then_some(upper),
            tiles: Some(tiles),
        };
        self.write_record(data.layer, &record)?;
        if let Err(i) = self.layers.binary_search(&data.layer) {
            self.layers.insert(i, data.layer);
        }
        self.records.insert(data.layer, record);
        self.write_root()
    }

    fn ensure_lock(&mut self) -> Result<(), StoreError> {
        if self.lock.is_none() {
            self.lock = Some(lock::acquire(&self.path, "write")?);
        }
        Ok(())
    }

    fn write_record(&self, layer: u32, record: &LayerRecord) -> Result<(), StoreError> {
        let value = serde_json::to_value(record)
            .map_err(|e| zarr_err(&self.path, format!("serialising layer {layer}: {e}")))?;
        write_group_json(
            &self.storage,
            &record_key(layer),
            json!({ "stereoct": value }),
        )
    }

    /// The number of resolution levels, level 0 included: 1 before format 5.
    pub fn level_count(&self) -> usize {
        self.arrays.first().map_or(1, Vec::len)
    }

    /// The grid of `level` (see [`levels::level_grid`]); `None` past the last level.
    pub fn level_grid(&self, level: usize) -> Option<Grid> {
        (level < self.level_count()).then(|| levels::level_grid(&self.header.grid, level))
    }

    /// A float channel of a stored layer. [`Channel::Geometry`] is also accepted: its bytes
    /// come back converted to f32 (0.0 = powder), which suits exporters that treat every
    /// channel as float.
    pub fn read_map(&self, channel: Channel, layer: u32) -> Result<Map2, StoreError> {
        self.read_map_level(channel, layer, 0)
    }

    /// [`Store::read_map`] at a resolution level: a map on [`Store::level_grid`].
    pub fn read_map_level(
        &self,
        channel: Channel,
        layer: u32,
        level: usize,
    ) -> Result<Map2, StoreError> {
        let grid = self.checked_level_grid(level)?;
        let mut slices = self.read_checked(layer, level, &[channel])?;
        let data = match slices.pop() {
            Some(Slice::F32(v)) => v,
            Some(Slice::U8(v)) => v.into_iter().map(f32::from).collect(),
            None => Vec::new(),
        };
        Ok(Map2 {
            nx: grid.nx,
            ny: grid.ny,
            data,
        })
    }

    /// The geometry mask of a stored layer.
    pub fn read_geometry(&self, layer: u32) -> Result<Mask2, StoreError> {
        self.read_geometry_level(layer, 0)
    }

    /// [`Store::read_geometry`] at a resolution level: a mask on [`Store::level_grid`].
    pub fn read_geometry_level(&self, layer: u32, level: usize) -> Result<Mask2, StoreError> {
        let grid = self.checked_level_grid(level)?;
        let data = match self.read_checked(layer, level, &[Channel::Geometry])?.pop() {
            Some(Slice::U8(v)) => v,
            _ => Vec::new(),
        };
        Ok(Mask2 {
            nx: grid.nx,
            ny: grid.ny,
            data,
        })
    }

    /// One channel of the listed layers `first..=last` at a resolution level, the layers
    /// decoded in parallel; geometry comes as f32 as in [`Store::read_map`]. An unlisted
    /// layer in the range is an error, as in [`Store::read_map`]; of several failing layers
    /// the lowest is the one reported, whatever the threads' timing.
    pub fn read_volume_level(
        &self,
        channel: Channel,
        level: usize,
        (first, last): (u32, u32),
    ) -> Result<LevelVolume, StoreError> {
        use rayon::prelude::*;
        let grid = self.checked_level_grid(level)?;
        let nz = last.saturating_add(1).saturating_sub(first) as usize;
        let mut values = vec![f32::NAN; nz * grid.len()];
        if !values.is_empty() {
            values
                .par_chunks_mut(grid.len())
                .enumerate()
                .map(|(k, slab)| {
                    let map = self.read_map_level(channel, first + k as u32, level)?;
                    slab.copy_from_slice(&map.data);
                    Ok(())
                })
                .collect::<Vec<Result<(), StoreError>>>()
                .into_iter()
                .collect::<Result<(), StoreError>>()?;
        }
        Ok(LevelVolume {
            channel,
            level,
            grid,
            first_layer: first,
            nz,
            values,
        })
    }

    fn checked_level_grid(&self, level: usize) -> Result<Grid, StoreError> {
        self.level_grid(level)
            .ok_or_else(|| StoreError::NoSuchLevel {
                path: self.path.clone(),
                level,
                count: self.level_count(),
            })
    }

    /// Every channel of a stored layer, all of one version of it.
    pub fn read_layer(&self, layer: u32) -> Result<LayerData, StoreError> {
        let grid = self.header.grid;
        let mut slices = self.read_checked(layer, 0, &Channel::ALL)?.into_iter();
        let mut map = || match slices.next() {
            Some(Slice::F32(data)) => Map2 {
                nx: grid.nx,
                ny: grid.ny,
                data,
            },
            _ => Map2::nan(&grid),
        };
        let (unfused, fused, thickness) = (map(), map(), map());
        let (densification, fused_thickness, height) = (map(), map(), map());
        let geometry = match slices.next() {
            Some(Slice::U8(data)) => Mask2 {
                nx: grid.nx,
                ny: grid.ny,
                data,
            },
            _ => Mask2 {
                nx: grid.nx,
                ny: grid.ny,
                data: vec![0; grid.len()],
            },
        };
        Ok(LayerData {
            layer,
            unfused,
            fused,
            thickness,
            densification,
            fused_thickness,
            height,
            geometry,
        })
    }

    /// Reads `channels` of a listed layer at `level` whole, checked against the layer's
    /// record ([`Store::consistent_read`]).
    fn read_checked(
        &self,
        layer: u32,
        level: usize,
        channels: &[Channel],
    ) -> Result<Vec<Slice>, StoreError> {
        let z = self.listed_z(layer)?;
        self.checked_level_grid(level)?;
        self.consistent_read(layer, level, |record| {
            let slices: Vec<Slice> = channels
                .iter()
                .map(|&c| self.read_slice(c, level, layer, z))
                .collect::<Result<_, _>>()?;
            let sums = record.and_then(|r| r.checksums_at(level));
            let bad = channels.iter().zip(&slices).find_map(|(&c, s)| {
                let want = sums?.get(&c)?;
                let got = s.crc();
                (&got != want).then(|| (c, format!("crc32c {got}, recorded {want}")))
            });
            Ok(match bad {
                None => Check::Agrees(slices),
                Some((channel, detail)) => Check::Disagrees { channel, detail },
            })
        })
    }

    /// `s` (one channel of a layer at `level`, read whole) checked against `record`.
    fn check_whole(
        &self,
        record: Option<&LayerRecord>,
        level: usize,
        channel: Channel,
        s: Slice,
    ) -> Check<Slice> {
        let want = record.and_then(|r| r.checksums_at(level)?.get(&channel));
        match want {
            Some(want) if *want != s.crc() => Check::Disagrees {
                channel,
                detail: format!("crc32c {}, recorded {want}", s.crc()),
            },
            _ => Check::Agrees(s),
        }
    }

    /// Runs `attempt` (a read of `layer` at `level`, checked against the record it is
    /// given) until it agrees with the layer's record. A disagreement while a writer runs
    /// means the layer was caught between its new chunks and its new record (or was
    /// replaced since this store was opened): the record is read again and the read with
    /// it, until they agree or [`READ_RETRY`] passes.
    fn consistent_read<T>(
        &self,
        layer: u32,
        level: usize,
        mut attempt: impl FnMut(Option<&LayerRecord>) -> Result<Check<T>, StoreError>,
    ) -> Result<T, StoreError> {
        let mut fresh: Option<LayerRecord> = None;
        let deadline = Instant::now() + READ_RETRY;
        loop {
            let expected = fresh.as_ref().or_else(|| self.records.get(&layer));
            let (channel, detail) = match attempt(expected)? {
                Check::Agrees(v) => return Ok(v),
                Check::Disagrees { channel, detail } => (channel, detail),
            };
            let on_disk = read_record(&self.storage, &self.path, layer)?;
            if Some(&on_disk) != expected {
                fresh = Some(on_disk);
                continue;
            }
            let writer = lock::live_writer(&self.path);
            if writer.is_none() || Instant::now() > deadline {
                let why = match writer {
                    Some(h) => format!("{h} has been rewriting it for too long"),
                    None => "damaged, or partly rewritten by an interrupted writer (run `stereoct verify`; re-ingesting the layer repairs it)".to_string(),
                };
                let at = if level == 0 {
                    String::new()
                } else {
                    format!("level {level}: ")
                };
                return Err(StoreError::ChecksumMismatch {
                    path: self.path.clone(),
                    layer,
                    channel,
                    detail: format!("{at}{detail}: {why}"),
                });
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// One channel of one layer at one level, chunk by chunk; a missing chunk is an error,
    /// never fill.
    fn read_slice(
        &self,
        channel: Channel,
        level: usize,
        layer: u32,
        z: u64,
    ) -> Result<Slice, StoreError> {
        let array = &self.arrays[channel.index()][level];
        let grid = levels::level_grid(&self.header.grid, level);
        let file_of = |indices: &[u64]| self.storage.describe(array.chunk_key(indices).as_str());
        let chunk_err = |indices: &[u64], message: String| StoreError::DamagedChunk {
            path: self.path.clone(),
            layer,
            channel,
            file: file_of(indices),
            message,
        };
        macro_rules! assemble {
            ($t:ty, $fill:expr, $variant:ident) => {{
                let mut out: Vec<$t> = vec![$fill; grid.len()];
                for_each_chunk(array, z, grid, |indices, rect| {
                    let chunk: Option<Vec<$t>> = array
                        .retrieve_chunk_if_exists::<Vec<$t>>(indices)
                        .map_err(|e| chunk_err(indices, e.to_string()))?;
                    match chunk {
                        Some(chunk) => rect.copy_into(&chunk, &mut out, grid.nx),
                        // Before format 3 a chunk of fill values was not written.
                        None if self.format_version < 3 => {}
                        None => {
                            return Err(StoreError::MissingChunk {
                                path: self.path.clone(),
                                layer,
                                channel,
                                file: file_of(indices),
                            });
                        }
                    }
                    Ok(())
                })?;
                Slice::$variant(out)
            }};
        }
        Ok(if channel == Channel::Geometry {
            assemble!(u8, 0u8, U8)
        } else {
            assemble!(f32, f32::NAN, F32)
        })
    }

    /// Grows the arrays to hold `data.layer` and writes its chunks for every channel at
    /// every level, without touching the record or the root; returns the crc32c of each
    /// channel's values at each level, whole and per tile (`[channel][level]`).
    /// Crate-visible so tests can stage an interrupted write.
    pub(crate) fn write_layer_chunks(
        &mut self,
        data: &LayerData,
    ) -> Result<Vec<Vec<LevelSums>>, StoreError> {
        self.check_layer_data(data)?;
        self.ensure_lock()?;
        let z = self.z_of(data.layer)?;
        let grid = self.header.grid;
        let count = self.level_count();
        // Every level of every channel first: under a millisecond a channel.
        let upper: Vec<Slice> = Channel::ALL
            .iter()
            .flat_map(|&c| match data.map(c) {
                Some(m) => levels::float_levels(&m.data, grid.nx, grid.ny, count)
                    .into_iter()
                    .map(Slice::F32)
                    .collect::<Vec<_>>(),
                None => levels::mask_levels(&data.geometry.data, grid.nx, grid.ny, count)
                    .into_iter()
                    .map(Slice::U8)
                    .collect(),
            })
            .collect();
        let values = |channel: Channel, level: usize| match (level, data.map(channel)) {
            (0, Some(m)) => Values::F32(&m.data),
            (0, None) => Values::U8(&data.geometry.data),
            _ => upper[channel.index() * (count - 1) + level - 1].values(),
        };
        // Threads of their own, not rayon tasks: every file is fsynced, so the time goes
        // to waiting on the disk, and overlapping syncs beat two at a time. At most
        // WRITER_THREADS at once: each holds a whole-layer shard while it encodes it, and a
        // thread per array (35 at the full platform) doubled the peak memory.
        let (path, storage) = (&self.path, &self.storage);
        let tasks: Vec<_> = self
            .arrays
            .iter_mut()
            .zip(Channel::ALL)
            .flat_map(|(arrays, channel)| {
                arrays
                    .iter_mut()
                    .enumerate()
                    .map(move |(level, array)| (channel, level, array))
            })
            .enumerate()
            .collect();
        let slots = tasks.len();
        let queue = std::sync::Mutex::new(tasks.into_iter());
        let write = |(channel, level, array): (Channel, usize, &mut Array<Backend>)| {
            let g = levels::level_grid(&grid, level);
            store_level(array, storage, z, values(channel, level), g).map_err(|e| {
                zarr_err(
                    path,
                    format!(
                        "channel {channel}, level {level}, layer {}: {e}",
                        data.layer
                    ),
                )
            })
        };
        let done: Vec<Vec<(usize, Result<LevelSums, StoreError>)>> = std::thread::scope(|scope| {
            let workers: Vec<_> = (0..WRITER_THREADS.min(slots))
                .map(|_| {
                    scope.spawn(|| {
                        let mut out = Vec::new();
                        loop {
                            let next = queue.lock().map(|mut q| q.next()).unwrap_or(None);
                            let Some((k, task)) = next else { break out };
                            out.push((k, write(task)));
                        }
                    })
                })
                .collect();
            workers
                .into_iter()
                .map(|w| w.join().unwrap_or_default())
                .collect()
        });
        let mut results: Vec<Result<LevelSums, StoreError>> = (0..slots)
            .map(|_| {
                Err(zarr_err(
                    path,
                    "a chunk-writing thread panicked".to_string(),
                ))
            })
            .collect();
        for (k, r) in done.into_iter().flatten() {
            results[k] = r;
        }
        let sums: Vec<LevelSums> = results.into_iter().collect::<Result<_, _>>()?;
        Ok(sums.chunks(count).map(<[LevelSums]>::to_vec).collect())
    }

    fn check_layer_data(&self, data: &LayerData) -> Result<(), StoreError> {
        let grid = self.header.grid;
        let mut dims: Vec<(&str, usize, usize, usize)> = Channel::FLOAT
            .iter()
            .filter_map(|&c| data.map(c).map(|m| (c.name(), m.nx, m.ny, m.data.len())))
            .collect();
        let g = &data.geometry;
        dims.push((Channel::Geometry.name(), g.nx, g.ny, g.data.len()));
        for (name, nx, ny, len) in dims {
            if nx != grid.nx || ny != grid.ny || len != grid.len() {
                return Err(StoreError::ShapeMismatch {
                    path: self.path.clone(),
                    what: format!(
                        "layer {} {name} is {nx} x {ny} with {len} values, grid is {} x {}",
                        data.layer, grid.nx, grid.ny
                    ),
                });
            }
        }
        Ok(())
    }

    fn z_of(&self, layer: u32) -> Result<u64, StoreError> {
        layer
            .checked_sub(self.header.first_layer)
            .map(u64::from)
            .ok_or_else(|| StoreError::LayerOutOfRange {
                path: self.path.clone(),
                layer,
                first_layer: self.header.first_layer,
            })
    }

    fn listed_z(&self, layer: u32) -> Result<u64, StoreError> {
        if self.layers.binary_search(&layer).is_err() {
            return Err(StoreError::LayerNotInStore {
                path: self.path.clone(),
                layer,
            });
        }
        self.z_of(layer)
    }

    /// Replaces the root `zarr.json` atomically with the current layers.
    fn write_root(&mut self) -> Result<(), StoreError> {
        self.ensure_lock()?;
        if self.unpublished {
            return Ok(());
        }
        if !self.records_on_disk {
            // A format-1 store: its records move out of the root before the root drops them.
            write_group_json(&self.storage, RECORDS, records_group_attrs())?;
            for (&layer, record) in &self.records {
                self.write_record(layer, record)?;
            }
            self.records_on_disk = true;
            self.format_version = 2;
        }
        let h = &self.header;
        let attrs = StereoctAttrs {
            format_version: self.format_version,
            writer: format!("stereoct {}", env!("CARGO_PKG_VERSION")),
            grid: h.grid,
            layer_spacing_mm: h.layer_spacing_mm,
            first_layer: h.first_layer,
            manifest: h.manifest.clone(),
            calibration: h.calibration.clone(),
            conventions: conventions(),
            layers: self.layers.clone(),
            levels: (self.format_version >= LEVELS_VERSION).then(|| self.level_count()),
            rewrite: self.rewrite.clone(),
            layer_records: None,
        };
        let attrs = serde_json::to_value(&attrs)
            .map_err(|e| zarr_err(&self.path, format!("serialising attributes: {e}")))?;
        write_group_json(&self.storage, "", json!({ "stereoct": attrs }))
    }
}

/// Summary statistics of one layer (see [`LayerStats`]).
pub fn layer_stats(data: &LayerData) -> LayerStats {
    let geometry = &data.geometry.data;
    let part_count = geometry.iter().filter(|&&g| g != 0).count();
    let part_fraction = if geometry.is_empty() {
        0.0
    } else {
        part_count as f64 / geometry.len() as f64
    };
    LayerStats {
        unfused: channel_stats(&data.unfused.data),
        fused: channel_stats(&data.fused.data),
        thickness: channel_stats(&data.thickness.data),
        densification: channel_stats(&data.densification.data),
        fused_thickness: channel_stats(&data.fused_thickness.data),
        height: channel_stats(&data.height.data),
        part_fraction,
        thickness_mean_part: masked_mean(&data.thickness.data, geometry, true),
        thickness_mean_powder: masked_mean(&data.thickness.data, geometry, false),
        densification_mean_part: masked_mean(&data.densification.data, geometry, true),
        densification_mean_powder: masked_mean(&data.densification.data, geometry, false),
    }
}

fn channel_stats(values: &[f32]) -> ChannelStats {
    let mut count = 0usize;
    let mut sum = 0.0f64;
    let mut min = f32::INFINITY;
    let mut max = f32::NEG_INFINITY;
    for &v in values.iter().filter(|v| !v.is_nan()) {
        count += 1;
        sum += f64::from(v);
        min = min.min(v);
        max = max.max(v);
    }
    let nan_fraction = if values.is_empty() {
        0.0
    } else {
        (values.len() - count) as f64 / values.len() as f64
    };
    let some = |v: f64| (count > 0).then_some(v);
    ChannelStats {
        min: some(f64::from(min)),
        max: some(f64::from(max)),
        mean: some(sum / count.max(1) as f64),
        nan_fraction,
    }
}

fn masked_mean(values: &[f32], geometry: &[u8], part: bool) -> Option<f64> {
    let (count, sum) = values
        .iter()
        .zip(geometry)
        .filter(|&(v, &g)| !v.is_nan() && (g != 0) == part)
        .fold((0usize, 0.0f64), |(n, s), (&v, _)| {
            (n + 1, s + f64::from(v))
        });
    (count > 0).then(|| sum / count as f64)
}

/// How values are to be read; stored so that the store explains itself.
fn conventions() -> Value {
    json!({
        "units": "mm",
        "nan": "no data",
        "axes": "z, y, x (x fastest); z index = layer - first_layer",
        "z_translation": "(first_layer - 1) * layer_spacing_mm: a slice sits at the bottom of its layer",
        "geometry": {"0": "powder", "nonzero": "part"},
        "channels": {
            "unfused": "Z of the powder surface after spreading layer N",
            "fused": "Z of the surface after fusing layer N",
            "thickness": "powder layer thickness T_N = Z_unfused,N - Z_fused,N-1 + dZ_platform",
            "densification": "D_N = Z_unfused,N - Z_fused,N",
            "fused_thickness": "F_N = T_N - D_N",
            "height": "incremental build height H_N = sum of F_i, i = 1..N",
            "geometry": "as-built geometry mask from the left-camera fused image"
        }
    })
}

/// The `ome` attributes of a channel's image group: one multiscales whose datasets are the
/// `level_count` levels, finest first, each node at the centre of its level-0 block.
fn ome_image_attrs(channel: Channel, header: &StoreHeader, level_count: usize) -> Value {
    let dz = header.layer_spacing_mm;
    let z0 = (f64::from(header.first_layer) - 1.0) * dz;
    let axis = |name: &str| json!({"name": name, "type": "space", "unit": "millimeter"});
    let datasets: Vec<Value> = (0..level_count)
        .map(|level| {
            let g = levels::level_grid(&header.grid, level);
            json!({
                "path": level.to_string(),
                "coordinateTransformations": [
                    {"type": "scale", "scale": [dz, g.spacing_mm, g.spacing_mm]},
                    {"type": "translation", "translation": [z0, g.origin_mm[1], g.origin_mm[0]]}
                ]
            })
        })
        .collect();
    let mut multiscale = json!({
        "name": channel.name(),
        "axes": [axis("z"), axis("y"), axis("x")],
        "datasets": datasets,
    });
    if level_count > 1 {
        let method = if channel == Channel::Geometry {
            "majority of each 2^l x 2^l block of level 0 (a tie is part), holding the block's largest value"
        } else {
            "mean of the finite values of each 2^l x 2^l block of level 0, NaN where none is finite"
        };
        multiscale["type"] = json!("mean");
        multiscale["metadata"] = json!({"description": method, "z": "not downsampled"});
    }
    json!({ "ome": { "version": "0.5", "multiscales": [multiscale] } })
}

fn validate_header(path: &Path, header: &StoreHeader) -> Result<(), StoreError> {
    let invalid = |reason: String| StoreError::InvalidHeader {
        path: path.to_path_buf(),
        reason,
    };
    let g = &header.grid;
    if g.is_empty() {
        return Err(invalid(format!("grid is {} x {}", g.nx, g.ny)));
    }
    if !(g.spacing_mm.is_finite() && g.spacing_mm > 0.0) {
        return Err(invalid(format!("grid spacing {} mm", g.spacing_mm)));
    }
    if !(g.origin_mm[0].is_finite() && g.origin_mm[1].is_finite()) {
        return Err(invalid(format!("grid origin {:?} mm", g.origin_mm)));
    }
    if !(header.layer_spacing_mm.is_finite() && header.layer_spacing_mm > 0.0) {
        return Err(invalid(format!(
            "layer spacing {} mm",
            header.layer_spacing_mm
        )));
    }
    Ok(())
}

fn array_node_path(channel: Channel, level: usize) -> String {
    format!("/{}/{level}", channel.name())
}

/// Where one chunk of a layer sits on the grid.
struct ChunkRect {
    x0: usize,
    y0: usize,
    /// The part of the chunk inside the grid.
    w: usize,
    h: usize,
    /// The chunk's own shape (edge chunks are padded with the fill value).
    cx: usize,
    cy: usize,
}

impl ChunkRect {
    fn copy_into<T: Copy>(&self, chunk: &[T], out: &mut [T], nx: usize) {
        for r in 0..self.h {
            let dst = (self.y0 + r) * nx + self.x0;
            out[dst..dst + self.w].copy_from_slice(&chunk[r * self.cx..r * self.cx + self.w]);
        }
    }

    fn copy_from<T: Copy>(&self, values: &[T], chunk: &mut [T], nx: usize) {
        for r in 0..self.h {
            let src = (self.y0 + r) * nx + self.x0;
            chunk[r * self.cx..r * self.cx + self.w].copy_from_slice(&values[src..src + self.w]);
        }
    }
}

/// Calls `f` with the indices, rectangle and full size of every chunk of slice `z`.
fn for_each_chunk(
    array: &Array<Backend>,
    z: u64,
    grid: Grid,
    mut f: impl FnMut(&[u64], &ChunkRect) -> Result<(), StoreError>,
) -> Result<(), StoreError> {
    let grid_shape = array.chunk_grid_shape();
    for cj in 0..grid_shape[1] {
        for ci in 0..grid_shape[2] {
            let indices = [z, cj, ci];
            let shape = array
                .chunk_shape_usize(&indices)
                .map_err(|e| zarr_err(Path::new(array.path().as_str()), e.to_string()))?;
            let (cy, cx) = (shape[1], shape[2]);
            let (y0, x0) = (cj as usize * cy, ci as usize * cx);
            let rect = ChunkRect {
                x0,
                y0,
                w: cx.min(grid.nx.saturating_sub(x0)),
                h: cy.min(grid.ny.saturating_sub(y0)),
                cx,
                cy,
            };
            f(&indices, &rect)?;
        }
    }
    Ok(())
}

/// Writes one layer of a channel as whole chunks, padding edge chunks with the fill value,
/// so no chunk is read back and the bytes depend on the input only.
fn store_slice<T: Element + Copy>(
    array: &Array<Backend>,
    z: u64,
    values: &[T],
    grid: Grid,
    fill: T,
) -> Result<(), StoreError> {
    for_each_chunk(array, z, grid, |indices, rect| {
        let mut chunk = vec![fill; rect.cx * rect.cy];
        rect.copy_from(values, &mut chunk, grid.nx);
        // Chunks of fill values too: an absent chunk then always means a lost file.
        let options = CodecOptions::default().with_store_empty_chunks(true);
        array
            .store_chunk_opt(indices, chunk, &options)
            .map_err(|e| zarr_err(Path::new(array.path().as_str()), e.to_string()))
    })
}

/// Borrowed values of one channel of one layer at one level.
#[derive(Clone, Copy)]
enum Values<'a> {
    F32(&'a [f32]),
    U8(&'a [u8]),
}

impl Slice {
    fn values(&self) -> Values<'_> {
        match self {
            Slice::F32(v) => Values::F32(v),
            Slice::U8(v) => Values::U8(v),
        }
    }
}

/// One level of one channel, as [`in_tile_order`].
fn open_array(
    storage: &Arc<Backend>,
    channel: Channel,
    level: usize,
) -> Result<Array<Backend>, zarrs::array::ArrayCreateError> {
    Array::open(storage.clone(), &array_node_path(channel, level)).map(in_tile_order)
}

/// Tiles go into a shard in row-major order, not in the order the threads finish them:
/// the same layer gives the same bytes.
fn in_tile_order(array: Array<Backend>) -> Array<Backend> {
    use zarrs::array::codec::{ShardingCodecOptions, SubchunkWriteOrder};
    let order = ShardingCodecOptions::default().with_subchunk_write_order(SubchunkWriteOrder::C);
    array.with_codec_specific_options(
        &zarrs::array::CodecSpecificOptions::default().with_option(order),
    )
}

/// The crc32c of one level of one channel of a layer: of all its values, and of each tile.
type LevelSums = (String, Vec<String>);

/// Grows `array` (one level of one channel) to hold slice `z` if it does not yet, writes
/// the slice, and returns the crc32c of its values, whole and per tile.
fn store_level(
    array: &mut Array<Backend>,
    storage: &Backend,
    z: u64,
    values: Values<'_>,
    grid: Grid,
) -> Result<LevelSums, StoreError> {
    if array.shape()[0] <= z {
        let mut shape = array.shape().to_vec();
        shape[0] = z + 1;
        array
            .set_shape(shape)
            .map_err(|e| zarr_err(&storage.describe(""), e.to_string()))?;
        write_array_json(storage, array)?;
    }
    let whole = match values {
        Values::F32(v) => store_slice(array, z, v, grid, f32::NAN).map(|()| crc_f32(v)),
        Values::U8(v) => store_slice(array, z, v, grid, 0u8).map(|()| crc_u8(v)),
    }?;
    Ok((whole, tiles::tile_sums(values, &grid, TILE_EDGE)))
}

/// crc32c of the values' little-endian bytes. They go through a buffer a few thousand at a
/// time: a call per value (4 bytes) ran at under 0.5 GB/s and was a tenth of a render's
/// start-up.
fn crc_f32(values: &[f32]) -> String {
    let mut buf = Vec::with_capacity(4 * 4096);
    let crc = values.chunks(4096).fold(0, |c, chunk| {
        buf.clear();
        buf.extend(chunk.iter().flat_map(|x| x.to_le_bytes()));
        crc32c::crc32c_append(c, &buf)
    });
    format!("{crc:08x}")
}

fn crc_u8(values: &[u8]) -> String {
    format!("{:08x}", crc32c::crc32c(values))
}

/// Checks that a parsed `zarr.json` is a Zarr v3 group.
fn check_group(doc: &Value) -> Result<(), String> {
    if doc.get("zarr_format") != Some(&json!(3)) || doc.get("node_type") != Some(&json!("group")) {
        return Err("is not a Zarr v3 group".to_string());
    }
    Ok(())
}

/// Validates a channel's image group: a Zarr v3 group whose NGFF `multiscales` names
/// levels `0` to `level_count - 1` in order, as this store writes it.
fn check_channel_group(
    storage: &Backend,
    channel: Channel,
    level_count: usize,
) -> Result<(), String> {
    let key = format!("{}/zarr.json", channel.name());
    let file = storage.describe(&key);
    let bad = |why: String| format!("{}: {why}", file.display());
    let bytes = match storage.get_bytes(&key) {
        Ok(Some(bytes)) => bytes,
        Ok(None) => return Err(bad("No such file or directory (os error 2)".to_string())),
        Err(e) => return Err(bad(e.to_string())),
    };
    let doc: Value = serde_json::from_slice(&bytes).map_err(|e| bad(format!("not JSON: {e}")))?;
    check_group(&doc).map_err(&bad)?;
    let datasets = &doc["attributes"]["ome"]["multiscales"][0]["datasets"];
    if datasets[0]["path"] != json!("0") {
        return Err(bad(
            "no OME-Zarr multiscales with level \"0\" in attributes[\"ome\"]".to_string(),
        ));
    }
    let paths: Vec<&Value> = datasets
        .as_array()
        .into_iter()
        .flatten()
        .map(|d| &d["path"])
        .collect();
    let want: Vec<Value> = (0..level_count).map(|l| json!(l.to_string())).collect();
    if paths.len() != want.len() || paths.iter().zip(&want).any(|(p, w)| *p != w) {
        return Err(bad(format!(
            "its multiscales lists levels {paths:?}, the store has {level_count}"
        )));
    }
    Ok(())
}

/// The staging directory in which this process builds a store for `path`.
fn staging_dir(path: &Path) -> PathBuf {
    sibling(path, &format!("partial-{}", std::process::id()))
}

/// `.NAME.SUFFIX` beside `path`.
fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "store".to_string());
    lock::parent_dir(path).join(format!(".{name}.{suffix}"))
}

/// Staging directories of killed writers beside `path`.
pub(crate) fn stale_siblings(path: &Path) -> Vec<PathBuf> {
    if is_remote(path) {
        return Vec::new();
    }
    let prefix = sibling(path, "partial-");
    let prefix = prefix.file_name().map(|n| n.to_string_lossy().into_owned());
    let Some(prefix) = prefix else {
        return Vec::new();
    };
    let mine = staging_dir(path);
    let mut found: Vec<PathBuf> = fs::read_dir(lock::parent_dir(path))
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .filter(|p| *p != mine)
        .collect();
    found.sort();
    found
}

/// Makes the prefix of a store in object storage ready to be created in place: nothing
/// there, or what an interrupted creation left (no root, so no reader ever saw it), which
/// is deleted. A store there is never replaced: without a rename it would be gone for the
/// time the new one takes to write.
fn clear_remote_target(path: &Path, storage: &Backend) -> Result<(), StoreError> {
    match presence_checked(path)? {
        Presence::Absent | Presence::Empty => Ok(()),
        Presence::Unfinished => {
            #[cfg(feature = "s3")]
            if let Backend::S3(s3) = storage {
                s3.delete_all()?;
            }
            let _ = storage;
            Ok(())
        }
        Presence::Store => Err(StoreError::Remote {
            path: path.to_path_buf(),
            message: "a store is already there, and a store in object storage is never replaced in place (no rename to swap it by): delete it first, or write to a new path".into(),
        }),
        Presence::Foreign => Err(StoreError::NotAStore {
            path: path.to_path_buf(),
            reason: "refusing to overwrite: objects there that are not a stereoct store".into(),
        }),
    }
}

/// Removes the staging directories killed writers left beside `path`, and the temporary
/// files they left inside it. Only called by a writer holding the lock, so none of them can
/// belong to a live writer. Object storage has neither.
fn remove_stale_siblings(path: &Path) -> Result<(), StoreError> {
    if is_remote(path) {
        return Ok(());
    }
    for dir in stale_siblings(path) {
        eprintln!(
            "note: removing {}, left by an interrupted write of {}",
            dir.display(),
            path.display()
        );
        fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
    }
    for file in verify::temp_files(path) {
        fs::remove_file(&file).map_err(io_err(&file))?;
    }
    Ok(())
}

/// The group holding one child group per layer record.
const RECORDS: &str = "records";

/// Where the record of `layer` lives in the store at `store` (a group whose `zarr.json` is
/// rewritten each time the layer is).
pub fn record_dir(store: &Path, layer: u32) -> PathBuf {
    store.join(record_key(layer))
}

/// The key of [`record_dir`] inside the store.
fn record_key(layer: u32) -> String {
    format!("{RECORDS}/{layer}")
}

fn records_group_attrs() -> Value {
    json!({ "stereoct": { "about": "one child group per layer, named by its number: provenance, statistics and checksums in attributes[\"stereoct\"]" } })
}

fn read_record(storage: &Backend, store: &Path, layer: u32) -> Result<LayerRecord, StoreError> {
    let key = format!("{}/zarr.json", record_key(layer));
    let file = storage.describe(&key);
    let bad = |reason: String| StoreError::NotAStore {
        path: store.to_path_buf(),
        reason,
    };
    let Some(bytes) = storage.get_bytes(&key)? else {
        return Err(bad(format!("layer {layer} is listed without a record")));
    };
    let doc: Value = serde_json::from_slice(&bytes)
        .map_err(|e| bad(format!("{}: not JSON: {e}", file.display())))?;
    let record = doc
        .get("attributes")
        .and_then(|a| a.get("stereoct"))
        .ok_or_else(|| bad(format!("{}: no \"stereoct\" attributes", file.display())))?;
    serde_json::from_value(record.clone())
        .map_err(|e| bad(format!("{}: layer {layer} record: {e}", file.display())))
}

/// Writes a Zarr v3 group `zarr.json` in the node `dir` ("" for the root).
fn write_group_json(storage: &Backend, dir: &str, attributes: Value) -> Result<(), StoreError> {
    let doc = json!({"zarr_format": 3, "node_type": "group", "attributes": attributes});
    write_json(storage, &node_json_key(dir), &doc)
}

fn node_json_key(dir: &str) -> String {
    if dir.is_empty() {
        "zarr.json".to_string()
    } else {
        format!("{dir}/zarr.json")
    }
}

/// Writes an array's `zarr.json`. Done here rather than by zarrs so that it is atomic and
/// carries no zarrs version stamp (which would change the bytes across upgrades).
fn write_array_json(storage: &Backend, array: &Array<Backend>) -> Result<(), StoreError> {
    let options = global_config()
        .array_metadata_options()
        .with_include_zarrs_metadata(false);
    let mut doc = serde_json::to_value(array.metadata_opt(&options)).map_err(|e| {
        zarr_err(
            &storage.describe(""),
            format!("serialising array metadata: {e}"),
        )
    })?;
    // zarrs writes a codec without configuration as {"name": ..} when it builds the array
    // and as a bare name after reading it back; one form keeps the bytes stable.
    if let Some(codecs) = doc.get_mut("codecs").and_then(Value::as_array_mut) {
        for codec in codecs.iter_mut().filter(|c| c.is_string()) {
            *codec = json!({ "name": codec.take() });
        }
    }
    let key = array.path().as_str().trim_start_matches('/');
    write_json(storage, &node_json_key(key), &doc)
}

/// Replaces the JSON document at `key` whole (see [`Backend::put`]).
fn write_json(storage: &Backend, key: &str, doc: &Value) -> Result<(), StoreError> {
    let target = storage.describe(key);
    let mut bytes = serde_json::to_vec_pretty(doc)
        .map_err(|e| zarr_err(&target, format!("serialising {}: {e}", target.display())))?;
    bytes.push(b'\n');
    storage.put(key, bytes)
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn zarr_err(path: &Path, message: String) -> StoreError {
    StoreError::Zarr {
        path: path.to_path_buf(),
        message,
    }
}

#[cfg(test)]
mod tests;
