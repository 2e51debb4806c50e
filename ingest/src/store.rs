//! The OME-Zarr (NGFF 0.5, Zarr v3) build-volume store.
//!
//! # Layout
//!
//! ```text
//! STORE.zarr/zarr.json                root group; attributes["stereoct"]: header, layers
//! STORE.zarr/records/<layer>/zarr.json  one group per layer; attributes["stereoct"]: its
//!                                     provenance and statistics
//! STORE.zarr/<channel>/zarr.json      one NGFF 0.5 image per channel: attributes["ome"]
//! STORE.zarr/<channel>/0/zarr.json    that image's only level: a (nz, ny, nx) array
//! STORE.zarr/<channel>/0/c/<z>/<j>/<i>  gzip chunks of shape (1, min(ny, 512), min(nx, 512))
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
//! # Coordinates
//!
//! Axes `z, y, x` in millimetres, scale `[layer_spacing_mm, spacing_mm, spacing_mm]`.
//! Slice `k` holds layer `first_layer + k`; the z translation is
//! `(first_layer - 1) * layer_spacing_mm`, so a slice sits at the nominal height of the
//! bottom of its layer (layer 1 at z = 0). The y and x translations are the grid origin.
//!
//! # Write order
//!
//! [`Store::write_layer`] writes the layer's chunks for every channel first (each chunk file
//! is fsynced by the filesystem store), then its record, and only then replaces the root
//! `zarr.json` (temp file, fsync, rename) with the layer added to `layers`. Records live in
//! their own files so that appending a layer rewrites a root of a few bytes per layer rather
//! than every record so far. A reader, or a writer that was killed,
//! therefore only ever sees complete layers listed. The arrays grow along z before their
//! chunks are written; their `zarr.json` files are replaced the same atomic way.
//!
//! One writer per store at a time; any number of readers.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use zarrs::array::codec::GzipCodec;
use zarrs::array::{Array, ArrayBuilder, Element, data_type};
use zarrs::config::global_config;
use zarrs::filesystem::FilesystemStore;

use crate::grid::{Grid, Map2, Mask2};

/// The `format_version` this build writes; it also reads version 1, which kept the records
/// in the root (converted when such a store is next written).
pub const FORMAT_VERSION: u32 = 2;

/// Largest chunk edge in y and x: one layer of the 425 x 316 sample grid is one chunk.
const MAX_CHUNK_EDGE: usize = 512;

/// Moderate gzip: most of the size gain of level 9 at a fraction of its time.
const GZIP_LEVEL: u32 = 5;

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

impl LayerData {
    /// The map of a float channel; `None` for [`Channel::Geometry`].
    pub fn map(&self, channel: Channel) -> Option<&Map2> {
        match channel {
            Channel::Unfused => Some(&self.unfused),
            Channel::Fused => Some(&self.fused),
            Channel::Thickness => Some(&self.thickness),
            Channel::Densification => Some(&self.densification),
            Channel::FusedThickness => Some(&self.fused_thickness),
            Channel::Height => Some(&self.height),
            Channel::Geometry => None,
        }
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
        match channel {
            Channel::Unfused => Some(&self.unfused),
            Channel::Fused => Some(&self.fused),
            Channel::Thickness => Some(&self.thickness),
            Channel::Densification => Some(&self.densification),
            Channel::FusedThickness => Some(&self.fused_thickness),
            Channel::Height => Some(&self.height),
            Channel::Geometry => None,
        }
    }
}

/// What the store keeps about one completed layer besides its chunks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerRecord {
    /// Where the layer's data came from, stored as the writer gave it.
    pub provenance: Value,
    pub stats: LayerStats,
}

/// Why a store operation failed. Every message names the store path.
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
    /// The store was written in a format version this build cannot read.
    #[error(
        "{}: unsupported stereoct store format_version {found} (this build reads 1 and {FORMAT_VERSION})",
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
    /// Data or arrays do not match the store's grid.
    #[error("{}: shape mismatch: {what}", path.display())]
    ShapeMismatch { path: PathBuf, what: String },
    /// The header cannot describe a store (empty grid, non-positive spacing).
    #[error("{}: invalid store header: {reason}", path.display())]
    InvalidHeader { path: PathBuf, reason: String },
    /// The path already exists and overwriting was not asked for.
    #[error("{} already exists (overwrite it to replace it)", path.display())]
    Exists { path: PathBuf },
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
    /// Format 1 only: the records, keyed by layer ("12").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    layer_records: Option<BTreeMap<u32, LayerRecord>>,
}

/// An open build-volume store.
pub struct Store {
    path: PathBuf,
    header: StoreHeader,
    /// Complete layers, ascending.
    layers: Vec<u32>,
    records: BTreeMap<u32, LayerRecord>,
    /// False for a format-1 store until its records are written out as files.
    records_on_disk: bool,
    /// One array per channel, in [`Channel::ALL`] order.
    arrays: Vec<Array<FilesystemStore>>,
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

impl Store {
    /// Creates an empty store at `path`. An existing path is an error unless `overwrite`;
    /// then it is removed first, but only if it is a Zarr directory (has `zarr.json`) or an
    /// empty directory, so a mistyped path cannot delete unrelated files.
    pub fn create(path: &Path, header: StoreHeader, overwrite: bool) -> Result<Store, StoreError> {
        validate_header(path, &header)?;
        if fs::symlink_metadata(path).is_ok() {
            if !overwrite {
                return Err(StoreError::Exists {
                    path: path.to_path_buf(),
                });
            }
            remove_existing(path)?;
        }
        fs::create_dir_all(path).map_err(io_err(path))?;
        let storage =
            Arc::new(FilesystemStore::new(path).map_err(|e| zarr_err(path, e.to_string()))?);

        let grid = header.grid;
        let chunk = [
            1,
            grid.ny.min(MAX_CHUNK_EDGE) as u64,
            grid.nx.min(MAX_CHUNK_EDGE) as u64,
        ];
        let image_attrs_for = |channel: Channel| ome_image_attrs(channel, &header);
        let mut arrays = Vec::with_capacity(Channel::ALL.len());
        for channel in Channel::ALL {
            let mut builder = if channel == Channel::Geometry {
                ArrayBuilder::new(
                    vec![0, grid.ny as u64, grid.nx as u64],
                    chunk.to_vec(),
                    data_type::uint8(),
                    0u8,
                )
            } else {
                ArrayBuilder::new(
                    vec![0, grid.ny as u64, grid.nx as u64],
                    chunk.to_vec(),
                    data_type::float32(),
                    f32::NAN,
                )
            };
            let gzip = GzipCodec::new(GZIP_LEVEL).map_err(|e| zarr_err(path, e.to_string()))?;
            builder
                .bytes_to_bytes_codecs(vec![Arc::new(gzip)])
                .dimension_names(Some(["z", "y", "x"]));
            let array = builder
                .build(storage.clone(), &array_node_path(channel))
                .map_err(|e| zarr_err(path, e.to_string()))?;
            write_group_json(path, &path.join(channel.name()), image_attrs_for(channel))?;
            write_array_json(path, &array)?;
            arrays.push(array);
        }

        let mut store = Store {
            path: path.to_path_buf(),
            header,
            layers: Vec::new(),
            records: BTreeMap::new(),
            records_on_disk: true,
            arrays,
        };
        write_group_json(path, &path.join(RECORDS), records_group_attrs())?;
        // The root metadata goes last: a store whose creation was cut short fails `open`.
        store.write_root()?;
        Ok(store)
    }

    /// Opens an existing store, checking its format version and array shapes.
    pub fn open(path: &Path) -> Result<Store, StoreError> {
        let not_a_store = |reason: String| StoreError::NotAStore {
            path: path.to_path_buf(),
            reason,
        };
        let root_json = path.join("zarr.json");
        let bytes = match fs::read(&root_json) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(not_a_store("no zarr.json".to_string()));
            }
            Err(e) => return Err(io_err(&root_json)(e)),
        };
        let root: Value = serde_json::from_slice(&bytes)
            .map_err(|e| not_a_store(format!("zarr.json is not JSON: {e}")))?;
        if root.get("zarr_format") != Some(&json!(3))
            || root.get("node_type") != Some(&json!("group"))
        {
            return Err(not_a_store("zarr.json is not a Zarr v3 group".to_string()));
        }
        let attrs = root
            .get("attributes")
            .and_then(|a| a.get("stereoct"))
            .ok_or_else(|| not_a_store("no \"stereoct\" attributes".to_string()))?;
        let found = attrs.get("format_version").cloned().unwrap_or(Value::Null);
        if found != json!(FORMAT_VERSION) && found != json!(1) {
            return Err(StoreError::UnsupportedVersion {
                path: path.to_path_buf(),
                found,
            });
        }
        let attrs: StereoctAttrs = serde_json::from_value(attrs.clone())
            .map_err(|e| not_a_store(format!("\"stereoct\" attributes: {e}")))?;

        let storage =
            Arc::new(FilesystemStore::new(path).map_err(|e| zarr_err(path, e.to_string()))?);
        let mut arrays = Vec::with_capacity(Channel::ALL.len());
        for channel in Channel::ALL {
            let array = Array::open(storage.clone(), &array_node_path(channel))
                .map_err(|e| not_a_store(format!("channel {channel}: {e}")))?;
            let shape = array.shape();
            if shape.len() != 3
                || shape[1] != attrs.grid.ny as u64
                || shape[2] != attrs.grid.nx as u64
            {
                return Err(StoreError::ShapeMismatch {
                    path: path.to_path_buf(),
                    what: format!(
                        "channel {channel} has shape {shape:?}, grid is ny = {}, nx = {}",
                        attrs.grid.ny, attrs.grid.nx
                    ),
                });
            }
            arrays.push(array);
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
            if arrays.iter().any(|a| a.shape()[0] <= z) {
                return Err(not_a_store(format!(
                    "layer {layer} is listed but lies beyond an array's z extent"
                )));
            }
        }
        let records_on_disk = attrs.layer_records.is_none();
        let mut records = attrs.layer_records.unwrap_or_default();
        records.retain(|layer, _| layers.binary_search(layer).is_ok());
        for &layer in &layers {
            if records_on_disk {
                records.insert(layer, read_record(path, layer)?);
            } else if !records.contains_key(&layer) {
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
            header,
            layers,
            records,
            records_on_disk,
            arrays,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn header(&self) -> &StoreHeader {
        &self.header
    }

    /// The completely written layers, ascending.
    pub fn layers(&self) -> &[u32] {
        &self.layers
    }

    pub fn record(&self, layer: u32) -> Option<&LayerRecord> {
        self.records.get(&layer)
    }

    /// Writes (or replaces) one layer: chunks for every channel first, then the root
    /// metadata listing it. Writing the same data and provenance again leaves every file
    /// byte-identical.
    pub fn write_layer(&mut self, data: &LayerData, provenance: Value) -> Result<(), StoreError> {
        self.check_layer_data(data)?;
        // A replaced layer is unlisted while its chunks are in flux, so an interruption
        // never leaves a listed layer mixing old and new chunks.
        if let Ok(i) = self.layers.binary_search(&data.layer) {
            self.layers.remove(i);
            self.records.remove(&data.layer);
            self.write_root()?;
        }
        self.write_layer_chunks(data)?;
        let record = LayerRecord {
            provenance,
            stats: layer_stats(data),
        };
        self.write_record(data.layer, &record)?;
        if let Err(i) = self.layers.binary_search(&data.layer) {
            self.layers.insert(i, data.layer);
        }
        self.records.insert(data.layer, record);
        self.write_root()
    }

    fn write_record(&self, layer: u32, record: &LayerRecord) -> Result<(), StoreError> {
        let value = serde_json::to_value(record)
            .map_err(|e| zarr_err(&self.path, format!("serialising layer {layer}: {e}")))?;
        write_group_json(
            &self.path,
            &record_dir(&self.path, layer),
            json!({ "stereoct": value }),
        )
    }

    /// A float channel of a stored layer. [`Channel::Geometry`] is also accepted: its bytes
    /// come back converted to f32 (0.0 = powder), which suits exporters that treat every
    /// channel as float.
    pub fn read_map(&self, channel: Channel, layer: u32) -> Result<Map2, StoreError> {
        let z = self.listed_z(layer)?;
        let grid = self.header.grid;
        let data: Vec<f32> = if channel == Channel::Geometry {
            self.read_slice::<u8>(channel, z)?
                .into_iter()
                .map(f32::from)
                .collect()
        } else {
            self.read_slice::<f32>(channel, z)?
        };
        Ok(Map2 {
            nx: grid.nx,
            ny: grid.ny,
            data,
        })
    }

    /// The geometry mask of a stored layer.
    pub fn read_geometry(&self, layer: u32) -> Result<Mask2, StoreError> {
        let z = self.listed_z(layer)?;
        let grid = self.header.grid;
        Ok(Mask2 {
            nx: grid.nx,
            ny: grid.ny,
            data: self.read_slice::<u8>(Channel::Geometry, z)?,
        })
    }

    /// Grows the arrays to hold `data.layer` and writes its chunks for every channel,
    /// without touching the root metadata. Crate-visible so tests can stage an interrupted
    /// write.
    pub(crate) fn write_layer_chunks(&mut self, data: &LayerData) -> Result<(), StoreError> {
        self.check_layer_data(data)?;
        let z = self.z_of(data.layer)?;
        let path = self.path.clone();
        let grid = self.header.grid;
        for array in &mut self.arrays {
            if array.shape()[0] <= z {
                array
                    .set_shape(vec![z + 1, grid.ny as u64, grid.nx as u64])
                    .map_err(|e| zarr_err(&path, e.to_string()))?;
                write_array_json(&path, array)?;
            }
        }
        // One thread per channel, not a rayon task: the store fsyncs every chunk, so the
        // time goes to waiting on the disk, and seven overlapping syncs beat two.
        let arrays = &self.arrays;
        let results: Vec<Result<(), StoreError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = Channel::ALL
                .iter()
                .map(|&channel| {
                    let path = &path;
                    scope.spawn(move || {
                        let array = &arrays[channel.index()];
                        let result = match data.map(channel) {
                            Some(map) => store_slice(array, z, &map.data, grid, f32::NAN),
                            None => store_slice(array, z, &data.geometry.data, grid, 0u8),
                        };
                        result.map_err(|e| {
                            zarr_err(
                                path,
                                format!("channel {channel}, layer {}: {e}", data.layer),
                            )
                        })
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(zarr_err(
                            &path,
                            "a chunk-writing thread panicked".to_string(),
                        ))
                    })
                })
                .collect()
        });
        results.into_iter().collect()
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

    fn read_slice<T: zarrs::array::ElementOwned>(
        &self,
        channel: Channel,
        z: u64,
    ) -> Result<Vec<T>, StoreError> {
        let grid = self.header.grid;
        let subset = [z..z + 1, 0..grid.ny as u64, 0..grid.nx as u64];
        self.arrays[channel.index()]
            .retrieve_array_subset::<Vec<T>>(&subset)
            .map_err(|e| zarr_err(&self.path, format!("channel {channel}, z {z}: {e}")))
    }

    /// Replaces the root `zarr.json` atomically with the current layers.
    fn write_root(&mut self) -> Result<(), StoreError> {
        if !self.records_on_disk {
            // A format-1 store: its records move out of the root before the root drops them.
            write_group_json(&self.path, &self.path.join(RECORDS), records_group_attrs())?;
            for (&layer, record) in &self.records {
                self.write_record(layer, record)?;
            }
            self.records_on_disk = true;
        }
        let h = &self.header;
        let attrs = StereoctAttrs {
            format_version: FORMAT_VERSION,
            writer: format!("stereoct {}", env!("CARGO_PKG_VERSION")),
            grid: h.grid,
            layer_spacing_mm: h.layer_spacing_mm,
            first_layer: h.first_layer,
            manifest: h.manifest.clone(),
            calibration: h.calibration.clone(),
            conventions: conventions(),
            layers: self.layers.clone(),
            layer_records: None,
        };
        let attrs = serde_json::to_value(&attrs)
            .map_err(|e| zarr_err(&self.path, format!("serialising attributes: {e}")))?;
        write_group_json(&self.path, &self.path, json!({ "stereoct": attrs }))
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

/// The `ome` attributes of a channel's image group: one multiscales with one level.
fn ome_image_attrs(channel: Channel, header: &StoreHeader) -> Value {
    let g = &header.grid;
    let dz = header.layer_spacing_mm;
    let z0 = (f64::from(header.first_layer) - 1.0) * dz;
    let axis = |name: &str| json!({"name": name, "type": "space", "unit": "millimeter"});
    json!({
        "ome": {
            "version": "0.5",
            "multiscales": [{
                "name": channel.name(),
                "axes": [axis("z"), axis("y"), axis("x")],
                "datasets": [{
                    "path": "0",
                    "coordinateTransformations": [
                        {"type": "scale", "scale": [dz, g.spacing_mm, g.spacing_mm]},
                        {"type": "translation", "translation": [z0, g.origin_mm[1], g.origin_mm[0]]}
                    ]
                }]
            }]
        }
    })
}

fn array_node_path(channel: Channel) -> String {
    format!("/{}/0", channel.name())
}

/// Writes one layer of a channel as whole chunks, padding edge chunks with the fill value,
/// so no chunk is read back and the bytes depend on the input only.
fn store_slice<T: Element + Copy>(
    array: &Array<FilesystemStore>,
    z: u64,
    values: &[T],
    grid: Grid,
    fill: T,
) -> Result<(), zarrs::array::ArrayError> {
    let (nx, ny) = (grid.nx, grid.ny);
    let grid_shape = array.chunk_grid_shape();
    let (ncy, ncx) = (grid_shape[1], grid_shape[2]);
    for cj in 0..ncy {
        for ci in 0..ncx {
            let indices = [z, cj, ci];
            let shape = array.chunk_shape_usize(&indices)?;
            let (cy, cx) = (shape[1], shape[2]);
            let (y0, x0) = (cj as usize * cy, ci as usize * cx);
            let h = cy.min(ny.saturating_sub(y0));
            let w = cx.min(nx.saturating_sub(x0));
            let mut chunk = vec![fill; cy * cx];
            for r in 0..h {
                let src = (y0 + r) * nx + x0;
                chunk[r * cx..r * cx + w].copy_from_slice(&values[src..src + w]);
            }
            array.store_chunk(&indices, chunk)?;
        }
    }
    Ok(())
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

/// Removes what `create(.., overwrite = true)` may replace: a Zarr directory or an empty one.
fn remove_existing(path: &Path) -> Result<(), StoreError> {
    let meta = fs::symlink_metadata(path).map_err(io_err(path))?;
    let refuse = |reason: &str| StoreError::NotAStore {
        path: path.to_path_buf(),
        reason: format!("refusing to overwrite: {reason}"),
    };
    if !meta.is_dir() {
        return Err(refuse("not a directory"));
    }
    let empty = fs::read_dir(path).map_err(io_err(path))?.next().is_none();
    if !empty && !path.join("zarr.json").is_file() {
        return Err(refuse("a non-empty directory without zarr.json"));
    }
    fs::remove_dir_all(path).map_err(io_err(path))
}

/// Writes a Zarr v3 group `zarr.json` in `dir`.
/// The group holding one child group per layer record.
const RECORDS: &str = "records";

fn record_dir(store: &Path, layer: u32) -> PathBuf {
    store.join(RECORDS).join(layer.to_string())
}

fn records_group_attrs() -> Value {
    json!({ "stereoct": { "about": "one child group per layer, named by its number: provenance and statistics in attributes[\"stereoct\"]" } })
}

fn read_record(store: &Path, layer: u32) -> Result<LayerRecord, StoreError> {
    let file = record_dir(store, layer).join("zarr.json");
    let bad = |reason: String| StoreError::NotAStore {
        path: store.to_path_buf(),
        reason,
    };
    let bytes = match fs::read(&file) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(bad(format!("layer {layer} is listed without a record")));
        }
        Err(e) => return Err(io_err(&file)(e)),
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

fn write_group_json(store: &Path, dir: &Path, attributes: Value) -> Result<(), StoreError> {
    let doc = json!({"zarr_format": 3, "node_type": "group", "attributes": attributes});
    write_json_atomic(store, &dir.join("zarr.json"), &doc)
}

/// Writes an array's `zarr.json`. Done here rather than by zarrs so that it is atomic and
/// carries no zarrs version stamp (which would change the bytes across upgrades).
fn write_array_json(store: &Path, array: &Array<FilesystemStore>) -> Result<(), StoreError> {
    let options = global_config()
        .array_metadata_options()
        .with_include_zarrs_metadata(false);
    let doc = serde_json::to_value(array.metadata_opt(&options))
        .map_err(|e| zarr_err(store, format!("serialising array metadata: {e}")))?;
    let key = array.path().as_str().trim_start_matches('/');
    write_json_atomic(store, &store.join(key).join("zarr.json"), &doc)
}

/// Temp file, fsync, rename, fsync of the directory: readers see the old or the new file,
/// never a torn one, and the rename survives a crash.
fn write_json_atomic(store: &Path, target: &Path, doc: &Value) -> Result<(), StoreError> {
    let mut bytes = serde_json::to_vec_pretty(doc)
        .map_err(|e| zarr_err(store, format!("serialising {}: {e}", target.display())))?;
    bytes.push(b'\n');
    let dir = target.parent().unwrap_or(store);
    fs::create_dir_all(dir).map_err(io_err(dir))?;
    let tmp = dir.join(".zarr.json.tmp");
    let mut file = fs::File::create(&tmp).map_err(io_err(&tmp))?;
    file.write_all(&bytes).map_err(io_err(&tmp))?;
    file.sync_all().map_err(io_err(&tmp))?;
    drop(file);
    fs::rename(&tmp, target).map_err(io_err(target))?;
    sync_dir(dir)
}

#[cfg(unix)]
fn sync_dir(dir: &Path) -> Result<(), StoreError> {
    fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err(dir))
}

#[cfg(not(unix))]
fn sync_dir(_dir: &Path) -> Result<(), StoreError> {
    // Directories cannot be opened for fsync here; the rename is still atomic.
    Ok(())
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
mod tests {
    use super::*;

    fn header(grid: Grid, first_layer: u32) -> StoreHeader {
        StoreHeader {
            grid,
            layer_spacing_mm: 0.060,
            first_layer,
            manifest: json!({"build": "test", "layers": {"nominal_um": 60}}),
            calibration: json!({"baseline_mm": 687.0}),
        }
    }

    fn small_grid() -> Grid {
        Grid {
            origin_mm: [1.0, 2.0],
            spacing_mm: 0.24,
            nx: 13,
            ny: 7,
        }
    }

    /// Distinct values per layer and channel, NaN at a layer-dependent pattern, a NaN with
    /// a payload and a negative zero so the round trip must be bit-exact.
    fn sample(grid: Grid, layer: u32) -> LayerData {
        let (nx, ny) = (grid.nx, grid.ny);
        let l = layer as f32;
        let field = |k: f32| {
            let mut m = Map2::filled(nx, ny, 0.0);
            for j in 0..ny {
                for i in 0..nx {
                    let v = if (i + 2 * j + layer as usize).is_multiple_of(7) {
                        f32::NAN
                    } else {
                        0.001 * i as f32 - 0.002 * j as f32 + 0.01 * l + k
                    };
                    m.set(i, j, v);
                }
            }
            m
        };
        let mut unfused = field(0.0);
        unfused.data[1] = f32::from_bits(0x7fc0_1234);
        unfused.data[2] = -0.0;
        let mut geometry = Mask2 {
            nx,
            ny,
            data: vec![0; nx * ny],
        };
        for j in 2..ny.min(5) {
            for i in 3..nx.min(9) {
                geometry.data[j * nx + i] = 255;
            }
        }
        geometry.data[0] = (layer % 251) as u8;
        LayerData {
            layer,
            unfused,
            fused: field(-0.05),
            thickness: field(0.06),
            densification: field(0.1),
            fused_thickness: field(-0.04),
            height: Map2::nan(&grid),
            geometry,
        }
    }

    fn bits(m: &Map2) -> Vec<u32> {
        m.data.iter().map(|v| v.to_bits()).collect()
    }

    fn assert_layer_eq(store: &Store, want: &LayerData) {
        for c in Channel::FLOAT {
            let got = store.read_map(c, want.layer).expect("read_map");
            let w = want.map(c).expect("float channel");
            assert_eq!((got.nx, got.ny), (w.nx, w.ny), "{c}");
            assert_eq!(bits(&got), bits(w), "channel {c} layer {}", want.layer);
        }
        let g = store.read_geometry(want.layer).expect("read_geometry");
        assert_eq!(g, want.geometry, "geometry layer {}", want.layer);
    }

    /// Every file under `root`, relative path -> bytes.
    fn snapshot(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
        fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
            for entry in fs::read_dir(dir).expect("read_dir") {
                let p = entry.expect("entry").path();
                if p.is_dir() {
                    walk(root, &p, out);
                } else {
                    let rel = p.strip_prefix(root).expect("prefix").to_path_buf();
                    out.insert(rel, fs::read(&p).expect("read"));
                }
            }
        }
        let mut out = BTreeMap::new();
        walk(root, root, &mut out);
        out
    }

    #[test]
    fn round_trip_is_bit_exact_including_nan() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("s.zarr");
        // nx > 512 gives two chunks in x, the second padded.
        let grids = [
            small_grid(),
            Grid {
                nx: 600,
                ny: 3,
                ..small_grid()
            },
        ];
        for grid in grids {
            let mut store = Store::create(&path, header(grid, 1), true).expect("create");
            let data: Vec<LayerData> = (1..=2).map(|l| sample(grid, l)).collect();
            for d in &data {
                store
                    .write_layer(d, json!({"source": format!("layer{}.csv", d.layer)}))
                    .expect("write");
            }
            for d in &data {
                assert_layer_eq(&store, d);
            }
            let reopened = Store::open(&path).expect("open");
            assert_eq!(reopened.header(), store.header());
            assert_eq!(reopened.layers(), &[1, 2]);
            for d in &data {
                assert_layer_eq(&reopened, d);
            }
            let rec = reopened.record(2).expect("record");
            assert_eq!(rec.provenance, json!({"source": "layer2.csv"}));
            assert_eq!(rec.stats, layer_stats(&data[1]));
            assert!(rec.stats.height.mean.is_none());
            assert_eq!(rec.stats.height.nan_fraction, 1.0);
        }
    }

    #[test]
    fn out_of_order_layers_grow_the_arrays() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("s.zarr");
        let grid = small_grid();
        let mut store = Store::create(&path, header(grid, 10), false).expect("create");
        for layer in [12, 10, 15, 11] {
            store
                .write_layer(&sample(grid, layer), json!(layer))
                .expect("write");
        }
        assert_eq!(store.layers(), &[10, 11, 12, 15]);
        let store = Store::open(&path).expect("open");
        assert_eq!(store.layers(), &[10, 11, 12, 15]);
        for layer in [10, 11, 12, 15] {
            assert_layer_eq(&store, &sample(grid, layer));
            assert_eq!(
                store.record(layer).map(|r| &r.provenance),
                Some(&json!(layer))
            );
        }
        for missing in [13, 14, 16] {
            let err = store
                .read_map(Channel::Fused, missing)
                .expect_err("missing layer");
            assert!(matches!(err, StoreError::LayerNotInStore { layer, .. } if layer == missing));
        }
        let shape = store.arrays[Channel::Height.index()].shape().to_vec();
        assert_eq!(shape, vec![6, 7, 13]);

        let mut store = store;
        let err = store
            .write_layer(&sample(grid, 9), json!(null))
            .expect_err("below first");
        assert!(matches!(
            err,
            StoreError::LayerOutOfRange {
                layer: 9,
                first_layer: 10,
                ..
            }
        ));
    }

    #[test]
    fn rewriting_a_layer_is_byte_identical() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("s.zarr");
        let grid = small_grid();
        let mut store = Store::create(&path, header(grid, 1), false).expect("create");
        for layer in 1..=3 {
            store
                .write_layer(&sample(grid, layer), json!({"n": layer}))
                .expect("write");
        }
        let before = snapshot(&path);
        store
            .write_layer(&sample(grid, 2), json!({"n": 2}))
            .expect("rewrite");
        assert_eq!(snapshot(&path), before);
        // Through a reopen too: the metadata survives a JSON round trip unchanged.
        let mut store = Store::open(&path).expect("open");
        store
            .write_layer(&sample(grid, 3), json!({"n": 3}))
            .expect("rewrite");
        assert_eq!(snapshot(&path), before);

        // Different data does change it, and reads back.
        let mut other = sample(grid, 3);
        other.geometry.data.fill(0);
        store.write_layer(&other, json!({"n": 3})).expect("rewrite");
        assert_ne!(snapshot(&path), before);
        assert_layer_eq(&store, &other);
    }

    #[test]
    fn interrupted_write_lists_only_complete_layers() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("s.zarr");
        let grid = small_grid();
        let mut store = Store::create(&path, header(grid, 1), false).expect("create");
        for layer in 1..=2 {
            store
                .write_layer(&sample(grid, layer), json!(layer))
                .expect("write");
        }
        // Chunks of layer 4 land (and grow the arrays) but the root metadata never does.
        store.write_layer_chunks(&sample(grid, 4)).expect("chunks");
        drop(store);

        let mut store = Store::open(&path).expect("open");
        assert_eq!(store.layers(), &[1, 2]);
        assert!(store.record(4).is_none());
        assert_layer_eq(&store, &sample(grid, 1));
        assert_layer_eq(&store, &sample(grid, 2));
        assert!(matches!(
            store.read_geometry(4),
            Err(StoreError::LayerNotInStore { layer: 4, .. })
        ));
        // Resuming completes it.
        store
            .write_layer(&sample(grid, 4), json!(4))
            .expect("write");
        assert_eq!(Store::open(&path).expect("open").layers(), &[1, 2, 4]);
    }

    #[test]
    fn open_of_a_non_store_names_the_path() {
        let dir = tempfile::tempdir().expect("tempdir");
        let missing = dir.path().join("nothing-here.zarr");
        let err = Store::open(&missing).expect_err("missing");
        assert!(matches!(err, StoreError::NotAStore { .. }));
        assert!(err.to_string().contains("nothing-here.zarr"), "{err}");

        // A plain Zarr group without our attributes.
        let plain = dir.path().join("plain.zarr");
        fs::create_dir(&plain).expect("mkdir");
        fs::write(
            plain.join("zarr.json"),
            r#"{"zarr_format": 3, "node_type": "group", "attributes": {}}"#,
        )
        .expect("write");
        let err = Store::open(&plain).expect_err("plain group");
        assert!(matches!(err, StoreError::NotAStore { .. }));
        assert!(err.to_string().contains("plain.zarr"), "{err}");
    }

    #[test]
    fn wrong_format_version_is_rejected() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("v.zarr");
        Store::create(&path, header(small_grid(), 1), false).expect("create");
        let root = path.join("zarr.json");
        let mut doc: Value = serde_json::from_slice(&fs::read(&root).expect("read")).expect("json");
        doc["attributes"]["stereoct"]["format_version"] = json!(99);
        fs::write(&root, serde_json::to_vec(&doc).expect("ser")).expect("write");
        let err = Store::open(&path).expect_err("version");
        assert!(matches!(err, StoreError::UnsupportedVersion { .. }));
        let msg = err.to_string();
        assert!(msg.contains("v.zarr") && msg.contains("99"), "{msg}");
    }

    #[test]
    fn records_live_beside_the_root_and_format_1_converts() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("r.zarr");
        let grid = small_grid();
        let mut store = Store::create(&path, header(grid, 1), false).expect("create");
        for layer in 1..=3 {
            store
                .write_layer(&sample(grid, layer), json!({ "layer": layer }))
                .expect("write");
        }
        let root = path.join("zarr.json");
        let read = |p: &Path| -> Value {
            serde_json::from_slice(&fs::read(p).expect("read")).expect("json")
        };
        let doc = read(&root);
        let attrs = &doc["attributes"]["stereoct"];
        assert_eq!(attrs["format_version"], json!(2));
        assert!(attrs.get("layer_records").is_none());
        let rec = read(&path.join("records/2/zarr.json"));
        assert_eq!(
            rec["attributes"]["stereoct"]["provenance"],
            json!({ "layer": 2 })
        );
        // A missing record is named.
        let moved = path.join("records/2.bak");
        fs::rename(path.join("records/2"), &moved).expect("mv");
        let err = Store::open(&path).expect_err("no record");
        assert!(
            err.to_string()
                .contains("layer 2 is listed without a record"),
            "{err}"
        );
        fs::rename(&moved, path.join("records/2")).expect("mv back");
        // Rewrite as format 1 (records in the root, no records group): it opens, and the
        // next write moves the records out.
        let mut v1 = doc.clone();
        let mut records = serde_json::Map::new();
        for layer in 1..=3 {
            let r = read(&path.join(format!("records/{layer}/zarr.json")));
            records.insert(layer.to_string(), r["attributes"]["stereoct"].clone());
        }
        v1["attributes"]["stereoct"]["format_version"] = json!(1);
        v1["attributes"]["stereoct"]["layer_records"] = Value::Object(records);
        fs::write(&root, serde_json::to_vec(&v1).expect("ser")).expect("write");
        fs::remove_dir_all(path.join("records")).expect("rm");
        let mut old = Store::open(&path).expect("open format 1");
        assert_eq!(
            old.record(3).expect("record").provenance,
            json!({ "layer": 3 })
        );
        old.write_layer(&sample(grid, 4), json!({ "layer": 4 }))
            .expect("append");
        let doc = read(&root);
        assert_eq!(doc["attributes"]["stereoct"]["format_version"], json!(2));
        assert!(doc["attributes"]["stereoct"].get("layer_records").is_none());
        let back = Store::open(&path).expect("reopen");
        for layer in 1..=4 {
            assert_eq!(
                back.record(layer).expect("record").provenance,
                json!({ "layer": layer })
            );
        }
    }

    #[test]
    fn create_refuses_existing_unless_overwrite() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("e.zarr");
        let grid = small_grid();
        let mut store = Store::create(&path, header(grid, 1), false).expect("create");
        store
            .write_layer(&sample(grid, 1), json!(1))
            .expect("write");
        let err = Store::create(&path, header(grid, 1), false).expect_err("exists");
        assert!(matches!(err, StoreError::Exists { .. }));
        assert!(err.to_string().contains("e.zarr"));
        let store = Store::create(&path, header(grid, 1), true).expect("overwrite");
        assert!(store.layers().is_empty());
        assert!(Store::open(&path).expect("open").layers().is_empty());

        // A directory that is not a Zarr store is never deleted.
        let precious = dir.path().join("precious");
        fs::create_dir(&precious).expect("mkdir");
        fs::write(precious.join("notes.txt"), "keep").expect("write");
        assert!(Store::create(&precious, header(grid, 1), true).is_err());
        assert!(precious.join("notes.txt").exists());
    }

    #[test]
    fn wrong_map_size_is_a_shape_mismatch() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("m.zarr");
        let grid = small_grid();
        let mut store = Store::create(&path, header(grid, 1), false).expect("create");
        let mut d = sample(grid, 1);
        d.thickness = Map2::filled(grid.nx - 1, grid.ny, 0.0);
        let err = store.write_layer(&d, json!(null)).expect_err("mismatch");
        assert!(matches!(err, StoreError::ShapeMismatch { .. }));
        assert!(err.to_string().contains("thickness"), "{err}");
        assert!(store.layers().is_empty());
    }

    #[test]
    fn stats_ignore_nan_and_split_part_and_powder() {
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 1.0,
            nx: 4,
            ny: 1,
        };
        let map = |v: [f32; 4]| Map2 {
            nx: 4,
            ny: 1,
            data: v.to_vec(),
        };
        let d = LayerData {
            layer: 1,
            unfused: map([1.0, f32::NAN, -3.0, 5.0]),
            fused: Map2::nan(&grid),
            thickness: map([0.1, 0.2, 0.3, f32::NAN]),
            densification: map([1.0, 2.0, 4.0, 8.0]),
            fused_thickness: map([0.0; 4]),
            height: map([0.5; 4]),
            geometry: Mask2 {
                nx: 4,
                ny: 1,
                data: vec![0, 255, 1, 0],
            },
        };
        let s = layer_stats(&d);
        assert_eq!(s.unfused.min, Some(-3.0));
        assert_eq!(s.unfused.max, Some(5.0));
        assert_eq!(s.unfused.mean, Some(1.0));
        assert_eq!(s.unfused.nan_fraction, 0.25);
        assert_eq!(s.fused.mean, None);
        assert_eq!(s.fused.nan_fraction, 1.0);
        assert_eq!(s.part_fraction, 0.5);
        let close = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() < 1e-6);
        assert!(close(s.thickness_mean_part, 0.25), "{s:?}");
        assert!(close(s.thickness_mean_powder, 0.1), "{s:?}");
        assert_eq!(s.densification_mean_part, Some(3.0));
        assert_eq!(s.densification_mean_powder, Some(4.5));
        // JSON keeps None as null and reads back equal.
        let back: LayerStats =
            serde_json::from_str(&serde_json::to_string(&s).expect("ser")).expect("de");
        assert_eq!(back, s);
    }

    #[test]
    fn channel_names_parse_back() {
        for c in Channel::ALL {
            assert_eq!(Channel::parse(c.name()), Some(c));
            assert_eq!(serde_json::to_value(c).expect("ser"), json!(c.name()));
        }
        assert_eq!(Channel::parse("nope"), None);
        assert!(!Channel::FLOAT.contains(&Channel::Geometry));
    }

    #[test]
    fn channel_groups_carry_ngff_multiscales() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("o.zarr");
        Store::create(&path, header(small_grid(), 3), false).expect("create");
        let doc: Value =
            serde_json::from_slice(&fs::read(path.join("thickness/zarr.json")).expect("read"))
                .expect("json");
        let ms = &doc["attributes"]["ome"]["multiscales"][0];
        assert_eq!(doc["attributes"]["ome"]["version"], json!("0.5"));
        assert_eq!(ms["datasets"][0]["path"], json!("0"));
        let ct = &ms["datasets"][0]["coordinateTransformations"];
        assert_eq!(ct[0]["scale"], json!([0.06, 0.24, 0.24]));
        let t = ct[1]["translation"].as_array().expect("translation");
        assert!((t[0].as_f64().expect("z") - 0.12).abs() < 1e-12);
        assert_eq!(&t[1..], &[json!(2.0), json!(1.0)]);
        let arr: Value =
            serde_json::from_slice(&fs::read(path.join("thickness/0/zarr.json")).expect("read"))
                .expect("json");
        assert_eq!(arr["dimension_names"], json!(["z", "y", "x"]));
        assert_eq!(arr["shape"], json!([0, 7, 13]));
        assert!(arr["attributes"].get("_zarrs").is_none());
    }
}
