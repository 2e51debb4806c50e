//! Exports of a store for the tools reviewers already use: Drishti (`.pvl.nc`), VTK and
//! ParaView (`.vti`), NRRD readers such as 3D Slicer and pynrrd (`.nrrd` / `.nhdr`), Fiji and
//! ImageJ (TIFF stack), and anything else (raw voxels with a JSON sidecar).
//!
//! # The exported volume
//!
//! Layers `A..=B` of the store become `nz = B - A + 1` slices on the store's grid: `nx` by
//! `ny` voxels of `spacing_mm` in x and y, `layer_spacing_mm` in z. Voxels are written z-major,
//! then y, with x fastest, exactly as the store keeps its layer maps. The origin is the grid
//! origin in x and y and `(A - 1) * layer_spacing_mm` in z, so a slice sits at the nominal
//! height of the bottom of its layer, as in the store's own NGFF coordinates. Every layer of
//! the range must be in the store; a gap is refused rather than filled. A crop (`crop_mm`,
//! as `render --crop-mm`) keeps the grid nodes inside it, the origin moving to its first
//! node; only the store's tiles it touches are read.
//!
//! # Values
//!
//! * `f32`: millimetres as stored; NaN stays NaN ("no data").
//! * `u8` / `u16`: a linear map of `[lo, hi]` mm onto the stored integers `1..=255` (or
//!   `1..=65535`), `stored = 1 + round((v - lo) / step)` with `step = (hi - lo) / 254` (or
//!   `/ 65534`), so `v = lo + (stored - 1) * step` within half a step. `0` is reserved for NaN.
//!   Values outside `[lo, hi]` are refused unless clipping was asked for; then they are clamped
//!   to the nearest end. The mapping is written into every format's own metadata.
//! * The geometry mask is always written as 8-bit as stored: `0` powder, `255` part.
//!
//! Default `[lo, hi]`: the span of the exported layers' data, from the store's per-layer
//! statistics, rounded outward to whole multiples of [`RANGE_ROUND_UM`] (so nothing is cut
//! and the numbers in the headers are round). Only a channel without statistics falls back
//! to a fixed range (um): thickness `[-100, 300]`, height `[-200, dz B + 200]` (with `B` the
//! last exported layer and `dz` the layer spacing in um), every other channel `[-200, 200]`.
//! A range given explicitly that cuts data is refused unless clipping was asked for.
//!
//! # Writing
//!
//! Streams one layer at a time: a layer map is read, converted, written, dropped; several
//! channels are written one after the other, reading the store once per channel. Every file
//! is written under a temporary name (`.NAME.partial-PID`) in its destination directory,
//! fsynced, and renamed into place only when every file of the export is complete: data files
//! first, headers last. A failed export removes its temporary files and leaves no file that
//! looks complete; an existing output is replaced only with `force`. Temporary files that an
//! interrupted export left behind (their process is gone) are removed by the next export of
//! the same name, which lists them in [`ExportSummary::stale_removed`].
//!
//! # File names
//!
//! `out` names the file when the export is one file (one channel, or vti with any number).
//! With several channels in a per-channel format (drishti, nrrd, tiff, raw) each channel goes
//! to `STEM-CHANNEL.EXT` beside `out`, e.g. `build.pvl.nc` -> `build-fused.pvl.nc`.

mod drishti;
mod imagej;
mod nrrd;
mod raw;
pub(crate) mod stage;
mod vti;

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;
use stereoct_ingest::store::{Channel, NodeRect, Store, StoreError};

use stage::Staging;

/// An output format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// Drishti's `.pvl.nc` XML header and `.pvl.nc.001` voxels, one volume per channel.
    Drishti,
    /// VTK XML ImageData with every channel as a named point-data array.
    Vti,
    /// NRRD, attached (`.nrrd`) or detached (`.nhdr` + `.raw`), one channel per file.
    Nrrd,
    /// ImageJ/Fiji TIFF stack, one page per layer, one channel per file.
    Tiff,
    /// Raw voxels plus a `PATH.json` sidecar, one channel per file.
    Raw,
}

impl Format {
    pub const ALL: [Format; 5] = [
        Format::Drishti,
        Format::Vti,
        Format::Nrrd,
        Format::Tiff,
        Format::Raw,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Format::Drishti => "drishti",
            Format::Vti => "vti",
            Format::Nrrd => "nrrd",
            Format::Tiff => "tiff",
            Format::Raw => "raw",
        }
    }

    pub fn parse(s: &str) -> Option<Format> {
        Format::ALL.into_iter().find(|f| f.name() == s)
    }

    /// `u8` for Drishti (it has no float volumes), `f32` for the others.
    pub fn default_dtype(self) -> Dtype {
        match self {
            Format::Drishti => Dtype::U8,
            _ => Dtype::F32,
        }
    }

    /// Every channel for vti (one file holds them all), thickness for the others.
    pub fn default_channels(self) -> Vec<Channel> {
        match self {
            Format::Vti => Channel::ALL.to_vec(),
            _ => vec![Channel::Thickness],
        }
    }

    /// File name endings the format accepts for `out` (lower case).
    pub fn extensions(self) -> &'static [&'static str] {
        match self {
            Format::Drishti => &[".pvl.nc"],
            Format::Vti => &[".vti"],
            Format::Nrrd => &[".nrrd", ".nhdr"],
            Format::Tiff => &[".tif", ".tiff"],
            Format::Raw => &[".raw"],
        }
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The stored type of the float channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Dtype {
    U8,
    U16,
    F32,
}

impl Dtype {
    pub fn name(self) -> &'static str {
        match self {
            Dtype::U8 => "u8",
            Dtype::U16 => "u16",
            Dtype::F32 => "f32",
        }
    }

    pub fn parse(s: &str) -> Option<Dtype> {
        [Dtype::U8, Dtype::U16, Dtype::F32]
            .into_iter()
            .find(|d| d.name() == s)
    }
}

/// What to export and where.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub format: Format,
    /// The output file. With several channels (not vti) each goes to `STEM-CHANNEL.EXT`
    /// beside it (see the module documentation).
    pub out: PathBuf,
    /// Channels in order; empty means [`Format::default_channels`]. Repeats are dropped.
    pub channels: Vec<Channel>,
    /// Inclusive layer range; `None` means every layer of the store.
    pub layers: Option<(u32, u32)>,
    /// XY crop `[x0, x1, y0, y1]` in mm; `None` means the whole grid.
    pub crop_mm: Option<[f64; 4]>,
    /// `None` means [`Format::default_dtype`].
    pub dtype: Option<Dtype>,
    /// `[lo, hi]` in micrometres mapped onto the integer range (u8/u16 only); `None` means
    /// the data's own span (see the module documentation).
    pub range_um: Option<(f64, f64)>,
    /// Clamp values outside the range instead of refusing the export.
    pub clip: bool,
    /// Replace existing output files.
    pub force: bool,
    /// Compress: zlib blocks for vti, `encoding: gzip` for NRRD.
    pub gzip: bool,
}

impl ExportOptions {
    pub fn new(format: Format, out: impl Into<PathBuf>) -> ExportOptions {
        ExportOptions {
            format,
            out: out.into(),
            channels: Vec::new(),
            layers: None,
            crop_mm: None,
            dtype: None,
            range_um: None,
            clip: false,
            force: false,
            gzip: false,
        }
    }
}

/// How stored numbers relate to the data.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ValueMapping {
    /// Float32 millimetres as stored; NaN = no data.
    Identity,
    /// The geometry mask as stored (uint8): 0 = powder, 255 = part.
    Mask,
    /// `v_mm = lo_mm + (stored - stored_min) * step_mm` for `stored` in
    /// `stored_min..=stored_max`; `no_data` (0) marks NaN.
    Linear {
        lo_mm: f64,
        hi_mm: f64,
        stored_min: u32,
        stored_max: u32,
        step_mm: f64,
        no_data: u32,
    },
}

impl ValueMapping {
    /// The data value (mm, or the mask value) of a stored number; NaN for "no data".
    pub fn decode(&self, stored: f64) -> f64 {
        match *self {
            ValueMapping::Identity | ValueMapping::Mask => stored,
            ValueMapping::Linear {
                lo_mm,
                stored_min,
                step_mm,
                no_data,
                ..
            } => {
                if stored == f64::from(no_data) {
                    f64::NAN
                } else {
                    lo_mm + (stored - f64::from(stored_min)) * step_mm
                }
            }
        }
    }
}

/// Where the `[lo, hi]` of an integer mapping came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RangeFrom {
    /// Given by the caller (`--range-um`).
    Given,
    /// The exported layers' data span from the store's statistics, rounded outward.
    Data,
    /// The channel's fixed range: the store has no statistics of it.
    ChannelDefault,
}

impl RangeFrom {
    /// A few words for messages.
    pub fn describe(self) -> &'static str {
        match self {
            RangeFrom::Given => "as given",
            RangeFrom::Data => "the data's span, rounded outward",
            RangeFrom::ChannelDefault => "the channel's default: the store has no statistics",
        }
    }
}

/// One exported channel.
#[derive(Debug, Clone, Serialize)]
pub struct VolumeSummary {
    pub channel: Channel,
    /// The file a viewer opens (`.pvl.nc`, `.vti`, `.nrrd` / `.nhdr`, `.tif`, `.raw`).
    pub file: PathBuf,
    /// `float32`, `uint8` or `uint16`.
    pub dtype: &'static str,
    pub mapping: ValueMapping,
    /// Where an integer mapping's range came from (`None` for float32 and the mask).
    pub range_from: Option<RangeFrom>,
    /// Voxels without data (NaN; stored as 0 in integer types).
    pub no_data_voxels: u64,
    /// Voxels clamped to the range ends (only with clipping).
    pub clipped_voxels: u64,
}

/// What an export wrote.
#[derive(Debug, Clone, Serialize)]
pub struct ExportSummary {
    pub format: Format,
    pub store: PathBuf,
    /// First and last exported layer.
    pub layers: [u32; 2],
    /// `[nx, ny, nz]`.
    pub dims: [usize; 3],
    /// `[x, y, z]`.
    pub spacing_mm: [f64; 3],
    /// `[x, y, z]` of voxel (0, 0, 0).
    pub origin_mm: [f64; 3],
    pub volumes: Vec<VolumeSummary>,
    /// Every file written, in the order they were moved into place.
    pub files: Vec<PathBuf>,
    /// Total size of `files`.
    pub bytes: u64,
    /// Uncompressed voxel bytes over all volumes.
    pub voxel_bytes: u64,
    pub seconds: f64,
    /// Temporary files of interrupted exports of the same names (their process is gone),
    /// removed before writing.
    pub stale_removed: Vec<PathBuf>,
}

/// Why an export failed. Every message names a file: the output, or the store.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The options cannot describe an export of this store.
    #[error("{}: {message}", path.display())]
    Usage { path: PathBuf, message: String },
    /// The integer mapping range cuts data and clipping was not asked for.
    #[error(
        "{}: {outside} of {total} voxels of {channel} (layers {first}..{last}) lie outside the \
         mapped range [{lo}, {hi}] um ({origin}; the data span {span}); widen it with \
         --range-um LO,HI or pass --clip to clamp them",
        path.display(),
        span = span_text(*.data_min_um, *.data_max_um),
        lo = num(*.lo_um),
        hi = num(*.hi_um),
        origin = .range_from.describe(),
    )]
    RangeCutsData {
        path: PathBuf,
        channel: Channel,
        first: u32,
        last: u32,
        outside: u64,
        total: u64,
        lo_um: f64,
        hi_um: f64,
        range_from: RangeFrom,
        data_min_um: Option<f64>,
        data_max_um: Option<f64>,
    },
    /// The output exists and replacing it was not asked for.
    #[error("{} already exists (pass --force to replace it)", path.display())]
    Exists { path: PathBuf },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Reading the store failed while writing `path`.
    #[error("{}: {source}", path.display())]
    Store {
        path: PathBuf,
        #[source]
        source: StoreError,
    },
    /// The TIFF encoder refused.
    #[error("{}: tiff: {message}", path.display())]
    Tiff { path: PathBuf, message: String },
    /// The volume does not fit the format.
    #[error("{}: too large for {format}: {what}", path.display())]
    TooLarge {
        path: PathBuf,
        format: Format,
        what: String,
    },
}

impl ExportError {
    /// Errors in what was asked for (the CLI exits 2), as opposed to failures while writing.
    pub fn is_usage(&self) -> bool {
        matches!(
            self,
            ExportError::Usage { .. }
                | ExportError::RangeCutsData { .. }
                | ExportError::TooLarge { .. }
        )
    }

    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            ExportError::Usage { path, .. }
            | ExportError::RangeCutsData { path, .. }
            | ExportError::Exists { path }
            | ExportError::Io { path, .. }
            | ExportError::Store { path, .. }
            | ExportError::Tiff { path, .. }
            | ExportError::TooLarge { path, .. } => path,
        }
    }
}

fn span_text(lo: Option<f64>, hi: Option<f64>) -> String {
    match (lo, hi) {
        (Some(lo), Some(hi)) => format!("{lo:.1} to {hi:.1} um"),
        _ => "is unknown".to_string(),
    }
}

/// Ranges taken from the data are rounded outward to whole multiples of this (um).
pub const RANGE_ROUND_UM: f64 = 10.0;

/// `[min, max]` mm rounded outward to whole multiples of [`RANGE_ROUND_UM`], in um; at least
/// one multiple wide, so a constant channel still gets a range.
pub fn rounded_span_um(min_mm: f64, max_mm: f64) -> (f64, f64) {
    let lo = (min_mm * 1000.0 / RANGE_ROUND_UM).floor() * RANGE_ROUND_UM;
    let hi = (max_mm * 1000.0 / RANGE_ROUND_UM).ceil() * RANGE_ROUND_UM;
    (lo, if hi > lo { hi } else { lo + RANGE_ROUND_UM })
}

/// The fixed `[lo, hi]` in micrometres of a float channel's integer mapping when the store
/// has no statistics of it and `last` is the last exported layer (see the module
/// documentation).
pub fn default_range_um(channel: Channel, last: u32, layer_spacing_mm: f64) -> (f64, f64) {
    match channel {
        Channel::Thickness => (-100.0, 300.0),
        Channel::Height => (-200.0, f64::from(last) * layer_spacing_mm * 1000.0 + 200.0),
        _ => (-200.0, 200.0),
    }
}

/// Exports `store` as `opts` says.
pub fn export(store: &Store, opts: &ExportOptions) -> Result<ExportSummary, ExportError> {
    export_with_progress(store, opts, &|_, _| {})
}

/// [`export`], calling `progress(done, total)` after each layer of each channel.
pub fn export_with_progress(
    store: &Store,
    opts: &ExportOptions,
    progress: &dyn Fn(u64, u64),
) -> Result<ExportSummary, ExportError> {
    let t0 = Instant::now();
    let format = opts.format;
    let out = &opts.out;
    let usage = |message: String| ExportError::Usage {
        path: out.clone(),
        message,
    };
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        return Err(ExportError::Io {
            path: dir.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "the output directory does not exist (create it first)",
            ),
        });
    }

    // Channels, dtype and the other switches.
    let mut channels: Vec<Channel> = Vec::new();
    let requested = if opts.channels.is_empty() {
        format.default_channels()
    } else {
        opts.channels.clone()
    };
    for c in requested {
        if !channels.contains(&c) {
            channels.push(c);
        }
    }
    let dtype = opts.dtype.unwrap_or(format.default_dtype());
    match (format, dtype) {
        (Format::Drishti, Dtype::F32) => {
            return Err(usage(
                "Drishti volumes are 8- or 16-bit: use --dtype u8 or u16 (f32 is not a pvl \
                 voxel type)"
                    .to_string(),
            ));
        }
        (Format::Vti, Dtype::U8 | Dtype::U16) => {
            return Err(usage(
                "vti exports float32 millimetres (and the geometry as UInt8): --dtype must be \
                 f32; use drishti, nrrd, tiff or raw for u8/u16"
                    .to_string(),
            ));
        }
        _ => {}
    }
    if format == Format::Drishti && channels.len() > 4 {
        return Err(usage(format!(
            "Drishti loads at most 4 volumes together; {} channels were asked for ({})",
            channels.len(),
            names(&channels)
        )));
    }
    if opts.gzip && !matches!(format, Format::Vti | Format::Nrrd) {
        return Err(usage(format!(
            "--gzip applies to vti and nrrd only, not {format}"
        )));
    }
    if dtype == Dtype::F32 && (opts.range_um.is_some() || opts.clip) {
        return Err(usage(
            "--range-um and --clip apply to u8/u16 exports only; f32 keeps the values as they \
             are"
            .to_string(),
        ));
    }
    if let Some((lo, hi)) = opts.range_um
        && !(lo.is_finite() && hi.is_finite() && lo < hi)
    {
        return Err(usage(format!(
            "--range-um needs finite LO < HI, got {lo},{hi}"
        )));
    }

    // Layers and the grid.
    let (first, last) = resolve_layers(store.layers(), opts.layers).map_err(&usage)?;
    let header = store.header();
    let grid = header.grid;
    let dz = header.layer_spacing_mm;
    let rect = crop_rect(&grid, opts.crop_mm).map_err(&usage)?;
    let (nx, ny) = (rect.width(), rect.height());
    let nz = (last - first) as usize + 1;
    let ctx = Ctx {
        store,
        first,
        last,
        rect,
        nx,
        ny,
        nz,
        spacing_mm: [grid.spacing_mm, grid.spacing_mm, dz],
        origin_mm: [
            grid.origin_mm[0] + rect.i0 as f64 * grid.spacing_mm,
            grid.origin_mm[1] + rect.j0 as f64 * grid.spacing_mm,
            (f64::from(first) - 1.0) * dz,
        ],
        gzip: opts.gzip,
        clip: opts.clip,
        total_ticks: (channels.len() * nz) as u64,
        ticks: std::cell::Cell::new(0),
        progress,
    };

    // What each channel becomes and where it goes.
    let files = plan_files(format, out, &channels, opts.gzip).map_err(&usage)?;
    let mut vols: Vec<Volume> = Vec::with_capacity(channels.len());
    for (&channel, (file, extra)) in channels.iter().zip(files) {
        let data_range_mm = ctx.data_range_mm(channel);
        let (enc, range) = if channel == Channel::Geometry {
            (Encoding::Mask, None)
        } else {
            match dtype {
                Dtype::F32 => (Encoding::F32, None),
                Dtype::U8 | Dtype::U16 => {
                    let ((lo, hi), from) = match (opts.range_um, data_range_mm) {
                        (Some(r), _) => (r, RangeFrom::Given),
                        (None, Some((a, b))) => (rounded_span_um(a, b), RangeFrom::Data),
                        (None, None) => (
                            default_range_um(channel, last, dz),
                            RangeFrom::ChannelDefault,
                        ),
                    };
                    let max = if dtype == Dtype::U8 { 255 } else { 65535 };
                    (
                        Encoding::quant(lo / 1000.0, hi / 1000.0, max),
                        Some(((lo, hi), from)),
                    )
                }
            }
        };
        vols.push(Volume {
            channel,
            enc,
            file,
            extra,
            range_um: range.map(|r| r.0),
            range_from: range.map_or(RangeFrom::Given, |r| r.1),
            data_range_mm,
            counts: Counts::default(),
        });
    }

    // Refuse to overwrite, and refuse ranges that cut data, before writing anything.
    if !opts.force {
        for v in &vols {
            for p in std::iter::once(&v.file).chain(v.extra.as_ref()) {
                if std::fs::symlink_metadata(p).is_ok() {
                    return Err(ExportError::Exists { path: p.clone() });
                }
            }
        }
    }
    if !opts.clip {
        for v in &vols {
            ctx.check_range(v)?;
        }
    }

    let stale_removed = stage::remove_stale(
        vols.iter()
            .flat_map(|v| std::iter::once(v.file.as_path()).chain(v.extra.as_deref())),
    );
    let mut stage = Staging::default();
    // VTK puts every channel in one file; the others write one file (or a file and its
    // companion) per volume.
    type PerVolume = fn(&Ctx, &mut Volume, &mut Staging) -> Result<(), ExportError>;
    let per_volume: Option<PerVolume> = match format {
        Format::Vti => None,
        Format::Drishti => Some(drishti::write),
        Format::Nrrd => Some(nrrd::write),
        Format::Tiff => Some(imagej::write),
        Format::Raw => Some(raw::write),
    };
    match per_volume {
        None => vti::write(&ctx, &mut vols, &mut stage)?,
        Some(write) => {
            for vol in vols.iter_mut() {
                write(&ctx, vol, &mut stage)?;
            }
        }
    }
    let files = stage.commit()?;
    let mut bytes = 0;
    for f in &files {
        bytes += std::fs::metadata(f)
            .map_err(|source| ExportError::Io {
                path: f.clone(),
                source,
            })?
            .len();
    }
    let voxel_bytes = vols
        .iter()
        .map(|v| (nx * ny * nz * v.enc.bytes()) as u64)
        .sum();
    Ok(ExportSummary {
        format,
        store: store.path().to_path_buf(),
        layers: [first, last],
        dims: [nx, ny, nz],
        spacing_mm: ctx.spacing_mm,
        origin_mm: ctx.origin_mm,
        volumes: vols
            .iter()
            .map(|v| VolumeSummary {
                channel: v.channel,
                file: v.file.clone(),
                dtype: v.enc.type_name(),
                mapping: v.enc.mapping(),
                range_from: v.range_um.map(|_| v.range_from),
                no_data_voxels: v.counts.no_data,
                clipped_voxels: v.counts.outside,
            })
            .collect(),
        files,
        bytes,
        voxel_bytes,
        seconds: t0.elapsed().as_secs_f64(),
        stale_removed,
    })
}

fn names(channels: &[Channel]) -> String {
    channels
        .iter()
        .map(|c| c.name())
        .collect::<Vec<_>>()
        .join(", ")
}

/// `1..3, 5, 7..9`.
fn ranges_text(ranges: &[(u64, u64)]) -> String {
    let shown: Vec<String> = ranges
        .iter()
        .take(8)
        .map(|&(a, b)| {
            if a == b {
                a.to_string()
            } else {
                format!("{a}..{b}")
            }
        })
        .collect();
    let more = if ranges.len() > 8 { ", ..." } else { "" };
    format!("{}{more}", shown.join(", "))
}

fn runs(layers: &[u32]) -> Vec<(u64, u64)> {
    let mut out: Vec<(u64, u64)> = Vec::new();
    for &l in layers {
        let l = u64::from(l);
        match out.last_mut() {
            Some(r) if r.1 + 1 == l => r.1 = l,
            _ => out.push((l, l)),
        }
    }
    out
}

/// The inclusive layer range to export: `requested`, or all of `have` (ascending); every
/// layer in it must be in `have`.
fn resolve_layers(have: &[u32], requested: Option<(u32, u32)>) -> Result<(u32, u32), String> {
    let (Some(&lowest), Some(&highest)) = (have.first(), have.last()) else {
        return Err("the store holds no complete layers".to_string());
    };
    let (a, b) = requested.unwrap_or((lowest, highest));
    if a > b {
        return Err(format!("empty layer range {a}..{b}: {a} is after {b}"));
    }
    let mut missing: Vec<(u64, u64)> = Vec::new();
    let mut next = u64::from(a);
    for &l in have.iter().filter(|&&l| l >= a && l <= b) {
        let l = u64::from(l);
        if l > next {
            missing.push((next, l - 1));
        }
        next = l + 1;
    }
    if next <= u64::from(b) {
        missing.push((next, u64::from(b)));
    }
    if missing.is_empty() {
        return Ok((a, b));
    }
    let count: u64 = missing.iter().map(|(x, y)| y - x + 1).sum();
    Err(format!(
        "layer{} {} of {a}..{b} {} not in the store, which holds {}; pass --layers with a \
         range the store holds completely",
        if count == 1 { "" } else { "s" },
        ranges_text(&missing),
        if count == 1 { "is" } else { "are" },
        ranges_text(&runs(have)),
    ))
}

/// Splits `name` into its stem and one of `exts` (matched case-insensitively).
fn split_ext<'a>(name: &'a str, exts: &[&str]) -> Option<(&'a str, &'a str)> {
    let lower = name.to_ascii_lowercase();
    exts.iter().find_map(|e| {
        (lower.ends_with(e) && name.len() > e.len()).then(|| name.split_at(name.len() - e.len()))
    })
}

/// Per channel: the main file and the companion file (Drishti's `.001`, NRRD's detached
/// data, raw's JSON sidecar).
type Planned = Vec<(PathBuf, Option<PathBuf>)>;

fn plan_files(
    format: Format,
    out: &Path,
    channels: &[Channel],
    gzip: bool,
) -> Result<Planned, String> {
    let name = out
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| "the output must be a file name in UTF-8".to_string())?;
    let dir = out.parent().unwrap_or(Path::new(""));
    let exts = format.extensions();
    let (stem, ext) = match (format, split_ext(name, exts)) {
        (_, Some(split)) => split,
        (Format::Raw, None) => (name, ""),
        (_, None) => {
            return Err(format!(
                "a {format} export needs a file name ending in {}",
                exts.join(" or ")
            ));
        }
    };
    let multi = channels.len() > 1 && format != Format::Vti;
    let main_for = |c: Channel| -> PathBuf {
        if multi {
            dir.join(format!("{stem}-{}{ext}", c.name()))
        } else {
            out.to_path_buf()
        }
    };
    let with_suffix = |p: &Path, suffix: &str| -> PathBuf {
        let mut s = p.as_os_str().to_os_string();
        s.push(suffix);
        PathBuf::from(s)
    };
    let mut planned = Vec::with_capacity(channels.len());
    for (k, &c) in channels.iter().enumerate() {
        if format == Format::Vti && k > 0 {
            planned.push((out.to_path_buf(), None));
            continue;
        }
        let main = main_for(c);
        let extra = match format {
            Format::Drishti => Some(with_suffix(&main, ".001")),
            Format::Nrrd if ext.eq_ignore_ascii_case(".nhdr") => {
                let main_name = main.file_name().and_then(|n| n.to_str()).unwrap_or(name);
                let data_stem = &main_name[..main_name.len() - ext.len()];
                let data_ext = if gzip { ".raw.gz" } else { ".raw" };
                Some(dir.join(format!("{data_stem}{data_ext}")))
            }
            Format::Raw => Some(with_suffix(&main, ".json")),
            _ => None,
        };
        planned.push((main, extra));
    }
    Ok(planned)
}

/// How a channel's values become stored numbers.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Encoding {
    F32,
    Mask,
    Quant {
        lo_mm: f64,
        hi_mm: f64,
        /// 255 or 65535.
        max: u32,
        /// Stored steps per millimetre.
        scale: f64,
    },
}

impl Encoding {
    fn quant(lo_mm: f64, hi_mm: f64, max: u32) -> Encoding {
        Encoding::Quant {
            lo_mm,
            hi_mm,
            max,
            scale: f64::from(max - 1) / (hi_mm - lo_mm),
        }
    }

    pub(crate) fn bytes(self) -> usize {
        match self {
            Encoding::F32 => 4,
            Encoding::Mask => 1,
            Encoding::Quant { max, .. } => {
                if max > 255 {
                    2
                } else {
                    1
                }
            }
        }
    }

    pub(crate) fn type_name(self) -> &'static str {
        match self.bytes() {
            4 => "float32",
            2 => "uint16",
            _ => "uint8",
        }
    }

    pub(crate) fn mapping(self) -> ValueMapping {
        match self {
            Encoding::F32 => ValueMapping::Identity,
            Encoding::Mask => ValueMapping::Mask,
            Encoding::Quant {
                lo_mm,
                hi_mm,
                max,
                scale,
            } => ValueMapping::Linear {
                lo_mm,
                hi_mm,
                stored_min: 1,
                stored_max: max,
                step_mm: 1.0 / scale,
                no_data: 0,
            },
        }
    }

    /// One sentence on what the stored numbers mean.
    pub(crate) fn describe(self) -> String {
        match self {
            Encoding::F32 => "float32 millimetres; NaN = no data".to_string(),
            Encoding::Mask => "uint8 geometry mask: 0 = powder, 255 = part".to_string(),
            Encoding::Quant {
                lo_mm,
                hi_mm,
                max,
                scale,
            } => format!(
                "{}: stored p = 1..{max} maps linearly to {}..{} mm, v = {} + (p - 1) * {} \
                 mm; 0 = no data (NaN)",
                self.type_name(),
                num(lo_mm),
                num(hi_mm),
                num(lo_mm),
                num(1.0 / scale),
            ),
        }
    }

    /// Stored integer of `v`; counts NaN and out-of-range values.
    fn code(self, v: f32, counts: &mut Counts) -> u32 {
        match self {
            Encoding::Quant {
                lo_mm,
                hi_mm,
                max,
                scale,
            } => {
                if v.is_nan() {
                    counts.no_data += 1;
                    return 0;
                }
                if is_outside(v, lo_mm, hi_mm) {
                    counts.outside += 1;
                }
                (1.0 + (f64::from(v) - lo_mm) * scale)
                    .round()
                    .clamp(1.0, f64::from(max)) as u32
            }
            // Not used for these encodings.
            Encoding::F32 | Encoding::Mask => 0,
        }
    }
}

/// Whether a stored f32 lies outside `[lo, hi]`, the ends taken as the f32 nearest them (a
/// value stored as -0.2 is inside a range that starts at -0.2).
fn is_outside(v: f32, lo_mm: f64, hi_mm: f64) -> bool {
    v < lo_mm as f32 || v > hi_mm as f32
}

#[derive(Debug, Default, Clone, Copy)]
pub(crate) struct Counts {
    pub no_data: u64,
    pub outside: u64,
}

/// One channel being exported.
pub(crate) struct Volume {
    pub channel: Channel,
    pub enc: Encoding,
    /// The file a viewer opens.
    pub file: PathBuf,
    /// Drishti's `.001`, NRRD's detached data, raw's sidecar.
    pub extra: Option<PathBuf>,
    /// `[lo, hi]` um of an integer mapping.
    pub range_um: Option<(f64, f64)>,
    pub range_from: RangeFrom,
    /// Min and max over the exported layers (from the store's layer records).
    pub data_range_mm: Option<(f64, f64)>,
    pub counts: Counts,
}

/// Layers read ahead at most (each one layer of one channel).
const PREFETCH: usize = 4;

/// One layer as read from the store.
enum Slice {
    Float(Vec<f32>),
    Mask(Vec<u8>),
}

/// The nodes of `grid` inside `crop_mm` (all of them without one), or why that is not a
/// volume.
fn crop_rect(grid: &stereoct_ingest::Grid, crop_mm: Option<[f64; 4]>) -> Result<NodeRect, String> {
    let Some(crop) = crop_mm else {
        return Ok(NodeRect::whole(grid));
    };
    let [x0, x1, y0, y1] = crop;
    if !(crop.iter().all(|v| v.is_finite()) && x0 < x1 && y0 < y1) {
        return Err(format!(
            "--crop-mm needs finite X0 < X1 and Y0 < Y1, got {x0},{x1},{y0},{y1}"
        ));
    }
    let [i0, i1, j0, j1] = crate::render::volume::crop_nodes(grid, crop_mm);
    let rect = NodeRect { i0, i1, j0, j1 };
    if rect.width() == 0 || rect.height() == 0 {
        return Err(crate::render::volume::empty_crop(grid, crop));
    }
    Ok(rect)
}

/// One layer of `channel` as stored, the nodes of `rect` only.
fn read_layer(
    store: &Store,
    channel: Channel,
    enc: Encoding,
    layer: u32,
    rect: NodeRect,
) -> Result<Slice, StoreError> {
    Ok(match enc {
        Encoding::Mask => Slice::Mask(store.read_geometry_region(layer, 0, rect)?.data),
        Encoding::F32 | Encoding::Quant { .. } => {
            Slice::Float(store.read_map_region(channel, layer, 0, rect)?.data)
        }
    })
}

/// Byte order of the encoded samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Order {
    Little,
    /// The machine's (TIFF files declare theirs in the header).
    Native,
}

/// The exported volume's geometry and the store it comes from.
pub(crate) struct Ctx<'a> {
    pub store: &'a Store,
    pub first: u32,
    pub last: u32,
    /// The grid nodes exported.
    pub rect: NodeRect,
    pub nx: usize,
    pub ny: usize,
    pub nz: usize,
    /// `[x, y, z]`.
    pub spacing_mm: [f64; 3],
    /// `[x, y, z]`.
    pub origin_mm: [f64; 3],
    pub gzip: bool,
    pub clip: bool,
    total_ticks: u64,
    ticks: std::cell::Cell<u64>,
    progress: &'a dyn Fn(u64, u64),
}

impl Ctx<'_> {
    pub(crate) fn layers(&self) -> std::ops::RangeInclusive<u32> {
        self.first..=self.last
    }

    /// Voxels of one layer's bytes in `vol`'s encoding.
    pub(crate) fn layer_bytes(&self, vol: &Volume) -> usize {
        self.nx * self.ny * vol.enc.bytes()
    }

    fn store_err(&self, file: &Path) -> impl Fn(StoreError) -> ExportError + '_ {
        let file = file.to_path_buf();
        move |source| ExportError::Store {
            path: file.clone(),
            source,
        }
    }

    /// Streams `vol` layer by layer, first to last: each layer is read, encoded in `order`
    /// and handed to `sink`. A reader thread decompresses up to [`PREFETCH`] layers at once
    /// on the rayon pool while this thread encodes and writes; at most about twice that many
    /// layers are in memory.
    pub(crate) fn stream(
        &self,
        vol: &mut Volume,
        order: Order,
        file: &Path,
        mut sink: impl FnMut(&[u8]) -> Result<(), ExportError>,
    ) -> Result<(), ExportError> {
        let store = self.store;
        let (channel, enc, rect) = (vol.channel, vol.enc, self.rect);
        let layers: Vec<u32> = self.layers().collect();
        let batch = rayon::current_num_threads().clamp(1, PREFETCH);
        let mut buf = Vec::with_capacity(self.layer_bytes(vol));
        let mut counts = vol.counts;
        let vol_ref: &Volume = vol;
        let result = std::thread::scope(|scope| -> Result<(), ExportError> {
            let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Slice, StoreError>>(batch);
            let layers = &layers;
            scope.spawn(move || {
                for ls in layers.chunks(batch) {
                    let slices: Vec<Result<Slice, StoreError>> = ls
                        .par_iter()
                        .map(|&l| read_layer(store, channel, enc, l, rect))
                        .collect();
                    for slice in slices {
                        let failed = slice.is_err();
                        // A closed channel means the writer stopped: so does the reader.
                        if tx.send(slice).is_err() || failed {
                            return;
                        }
                    }
                }
            });
            for _ in 0..layers.len() {
                let slice = rx.recv().map_err(|_| ExportError::Io {
                    path: file.to_path_buf(),
                    source: std::io::Error::other("the store reader stopped"),
                })?;
                let slice = slice.map_err(self.store_err(file))?;
                self.encode(enc, &slice, order, &mut buf, &mut counts);
                if counts.outside > 0 && !self.clip {
                    return Err(self.cut_error(vol_ref, counts.outside, file));
                }
                sink(&buf)?;
                let done = self.ticks.get() + 1;
                self.ticks.set(done);
                (self.progress)(done, self.total_ticks);
            }
            Ok(())
        });
        vol.counts = counts;
        result
    }

    /// Encodes one layer into `buf` (replacing its contents), counting into `counts`.
    fn encode(
        &self,
        enc: Encoding,
        slice: &Slice,
        order: Order,
        buf: &mut Vec<u8>,
        counts: &mut Counts,
    ) {
        buf.clear();
        let little = match order {
            Order::Little => true,
            Order::Native => cfg!(target_endian = "little"),
        };
        match (enc, slice) {
            (_, Slice::Mask(bytes)) => buf.extend_from_slice(bytes),
            (Encoding::Quant { max, .. }, Slice::Float(values)) if max > 255 => {
                for &v in values {
                    let c = enc.code(v, counts) as u16;
                    buf.extend_from_slice(&if little {
                        c.to_le_bytes()
                    } else {
                        c.to_be_bytes()
                    });
                }
            }
            (Encoding::Quant { .. }, Slice::Float(values)) => {
                buf.extend(values.iter().map(|&v| enc.code(v, counts) as u8));
            }
            (_, Slice::Float(values)) => {
                for &v in values {
                    if v.is_nan() {
                        counts.no_data += 1;
                    }
                    buf.extend_from_slice(&if little {
                        v.to_le_bytes()
                    } else {
                        v.to_be_bytes()
                    });
                }
            }
        }
    }

    fn cut_error(&self, vol: &Volume, outside: u64, file: &Path) -> ExportError {
        let (lo_um, hi_um) = vol.range_um.unwrap_or((f64::NAN, f64::NAN));
        ExportError::RangeCutsData {
            path: file.to_path_buf(),
            channel: vol.channel,
            first: self.first,
            last: self.last,
            outside,
            total: (self.nx * self.ny * self.nz) as u64,
            lo_um,
            hi_um,
            range_from: vol.range_from,
            data_min_um: vol.data_range_mm.map(|r| r.0 * 1000.0),
            data_max_um: vol.data_range_mm.map(|r| r.1 * 1000.0),
        }
    }

    /// Min and max of a float channel over the exported layers, from the layer records.
    fn data_range_mm(&self, channel: Channel) -> Option<(f64, f64)> {
        let mut range: Option<(f64, f64)> = None;
        for layer in self.layers() {
            let Some(s) = self
                .store
                .record(layer)
                .and_then(|r| r.stats.channel(channel))
            else {
                continue;
            };
            if let (Some(lo), Some(hi)) = (s.min, s.max) {
                range = Some(match range {
                    Some((a, b)) => (a.min(lo), b.max(hi)),
                    None => (lo, hi),
                });
            }
        }
        range
    }

    /// Refuses an integer mapping that cuts data: layers whose recorded min/max leave the
    /// range are read and their outside voxels counted.
    fn check_range(&self, vol: &Volume) -> Result<(), ExportError> {
        let Encoding::Quant { lo_mm, hi_mm, .. } = vol.enc else {
            return Ok(());
        };
        let mut outside = 0u64;
        for layer in self.layers() {
            let stats = self
                .store
                .record(layer)
                .and_then(|r| r.stats.channel(vol.channel));
            let inside = stats.is_some_and(|s| match (s.min, s.max) {
                (Some(a), Some(b)) => {
                    !is_outside(a as f32, lo_mm, hi_mm) && !is_outside(b as f32, lo_mm, hi_mm)
                }
                _ => s.nan_fraction >= 1.0,
            });
            if inside {
                continue;
            }
            let map = self
                .store
                .read_map_region(vol.channel, layer, 0, self.rect)
                .map_err(self.store_err(&vol.file))?;
            outside += map
                .data
                .iter()
                .filter(|&&v| is_outside(v, lo_mm, hi_mm))
                .count() as u64;
        }
        if outside > 0 {
            return Err(self.cut_error(vol, outside, &vol.file));
        }
        Ok(())
    }
}

/// A short decimal for headers: at most 12 significant digits, no `-0`.
pub(crate) fn num(x: f64) -> String {
    if !x.is_finite() {
        return format!("{x}");
    }
    let r: f64 = format!("{x:.11e}").parse().unwrap_or(x);
    if r == 0.0 {
        "0".to_string()
    } else {
        format!("{r}")
    }
}

/// Escapes text for XML element content and attribute values.
pub(crate) fn xml_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

/// What a channel holds, in a few words.
pub(crate) fn channel_meaning(channel: Channel) -> &'static str {
    match channel {
        Channel::Unfused => "powder surface height Z_unfused",
        Channel::Fused => "fused surface height Z_fused",
        Channel::Thickness => "powder layer thickness T",
        Channel::Densification => "material densification D",
        Channel::FusedThickness => "fused layer thickness F",
        Channel::Height => "incremental build height H",
        Channel::Geometry => "as-built geometry mask",
    }
}

pub(crate) fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ExportError + '_ {
    move |source| ExportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;
    use stereoct_ingest::store::{LayerData, StoreHeader};
    use stereoct_ingest::{Grid, Map2, Mask2};

    // A tiny store shared by the format tests: 4 x 3 nodes, layers 3 and 4, so nx, ny and
    // nz all differ and an axis swap changes the bytes.
    pub(super) const NX: usize = 4;
    pub(super) const NY: usize = 3;
    pub(super) const NZ: usize = 2;
    pub(super) const FIRST: u32 = 3;
    /// The thickness voxel without data.
    pub(super) const HOLE: (usize, usize, usize) = (2, 1, 1);

    /// `1 + x + 10 y + 100 z`: distinct for every voxel, and readable in the bytes.
    pub(super) fn k(x: usize, y: usize, z: usize) -> u32 {
        (1 + x + 10 * y + 100 * z) as u32
    }

    /// The test store's value: thickness `k` um, the other float channels offset by a
    /// channel's own amount so arrays cannot be mixed up; geometry a checkerboard.
    pub(super) fn value(ch: Channel, x: usize, y: usize, z: usize) -> f32 {
        let k = f64::from(k(x, y, z)) * 0.001;
        let v = match ch {
            Channel::Thickness if (x, y, z) == HOLE => f64::NAN,
            Channel::Thickness => k,
            Channel::Unfused => k + 1.0,
            Channel::Fused => k + 2.0,
            Channel::Densification => k + 3.0,
            Channel::FusedThickness => k + 4.0,
            Channel::Height => k + 5.0,
            Channel::Geometry => {
                return if (x + y + z).is_multiple_of(2) {
                    255.0
                } else {
                    0.0
                };
            }
        };
        v as f32
    }

    /// Index of voxel (x, y, z) in z-major, x-fastest order.
    pub(super) fn idx(x: usize, y: usize, z: usize) -> usize {
        (z * NY + y) * NX + x
    }

    pub(super) struct Fx {
        pub dir: tempfile::TempDir,
        pub store: Store,
    }

    pub(super) fn fixture() -> Fx {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.zarr");
        let header = StoreHeader {
            grid: Grid {
                origin_mm: [1.5, -2.25],
                spacing_mm: 0.24,
                nx: NX,
                ny: NY,
            },
            layer_spacing_mm: 0.06,
            first_layer: FIRST,
            manifest: json!({}),
            calibration: json!({}),
        };
        let mut store = Store::create(&path, header, false).unwrap();
        for z in 0..NZ {
            let map = |ch: Channel| Map2 {
                nx: NX,
                ny: NY,
                data: (0..NY)
                    .flat_map(|y| (0..NX).map(move |x| value(ch, x, y, z)))
                    .collect(),
            };
            let data = LayerData {
                layer: FIRST + z as u32,
                unfused: map(Channel::Unfused),
                fused: map(Channel::Fused),
                thickness: map(Channel::Thickness),
                densification: map(Channel::Densification),
                fused_thickness: map(Channel::FusedThickness),
                height: map(Channel::Height),
                geometry: Mask2 {
                    nx: NX,
                    ny: NY,
                    data: map(Channel::Geometry)
                        .data
                        .iter()
                        .map(|&v| v as u8)
                        .collect(),
                },
            };
            store.write_layer(&data, json!({})).unwrap();
        }
        let store = Store::open(&path).unwrap();
        Fx { dir, store }
    }

    impl Fx {
        /// Exports to `name` beside the store with `set` applied to the options.
        pub(super) fn export(
            &self,
            format: Format,
            name: &str,
            set: impl FnOnce(&mut ExportOptions),
        ) -> (ExportSummary, PathBuf) {
            let out = self.dir.path().join(name);
            let mut o = ExportOptions::new(format, &out);
            set(&mut o);
            (export(&self.store, &o).unwrap(), out)
        }

        pub(super) fn path(&self, name: &str) -> PathBuf {
            self.dir.path().join(name)
        }
    }

    pub(super) fn le_f32(b: &[u8], at: usize) -> f32 {
        f32::from_le_bytes(b[at..at + 4].try_into().unwrap())
    }

    pub(super) fn le_u16(b: &[u8], at: usize) -> u16 {
        u16::from_le_bytes(b[at..at + 2].try_into().unwrap())
    }

    /// Checks little-endian float32 thickness voxels, NaN at the hole.
    pub(super) fn assert_thickness_f32(b: &[u8]) {
        assert_eq!(b.len(), NX * NY * NZ * 4);
        for z in 0..NZ {
            for y in 0..NY {
                for x in 0..NX {
                    let got = le_f32(b, 4 * idx(x, y, z));
                    if (x, y, z) == HOLE {
                        assert!(got.is_nan(), "hole stored as {got}");
                    } else {
                        let want = (f64::from(k(x, y, z)) * 0.001) as f32;
                        assert_eq!(got.to_bits(), want.to_bits(), "({x},{y},{z})");
                    }
                }
            }
        }
    }

    #[test]
    fn layer_ranges_must_be_in_the_store() {
        assert_eq!(resolve_layers(&[1, 2, 3], None), Ok((1, 3)));
        assert_eq!(resolve_layers(&[1, 2, 3], Some((2, 3))), Ok((2, 3)));
        let e = resolve_layers(&[1, 2, 4, 5], None).unwrap_err();
        assert!(e.contains("layer 3 of 1..5 is not in the store"), "{e}");
        assert!(e.contains("holds 1..2, 4..5"), "{e}");
        let e = resolve_layers(&[1, 2], Some((2, 6))).unwrap_err();
        assert!(e.contains("layers 3..6"), "{e}");
        assert!(
            resolve_layers(&[1, 2], Some((2, 1)))
                .unwrap_err()
                .contains("empty")
        );
        assert!(
            resolve_layers(&[], None)
                .unwrap_err()
                .contains("no complete")
        );
        assert!(resolve_layers(&[5], Some((u32::MAX - 1, u32::MAX))).is_err());
    }

    #[test]
    fn file_names_per_format() {
        let p = |f, out: &str, ch: &[Channel], gz| plan_files(f, Path::new(out), ch, gz);
        let one = [Channel::Thickness];
        let two = [Channel::Thickness, Channel::Geometry];
        assert_eq!(
            p(Format::Drishti, "d/v.pvl.nc", &one, false).unwrap(),
            vec![("d/v.pvl.nc".into(), Some("d/v.pvl.nc.001".into()))]
        );
        assert_eq!(
            p(Format::Drishti, "d/v.pvl.nc", &two, false).unwrap()[1],
            (
                "d/v-geometry.pvl.nc".into(),
                Some("d/v-geometry.pvl.nc.001".into())
            )
        );
        assert_eq!(
            p(Format::Nrrd, "v.nhdr", &two, true).unwrap()[0],
            ("v-thickness.nhdr".into(), Some("v-thickness.raw.gz".into()))
        );
        assert_eq!(p(Format::Nrrd, "v.NRRD", &one, false).unwrap()[0].1, None);
        assert_eq!(
            p(Format::Raw, "v", &two, false).unwrap()[1],
            ("v-geometry".into(), Some("v-geometry.json".into()))
        );
        assert_eq!(
            p(Format::Vti, "v.vti", &two, false).unwrap(),
            vec![("v.vti".into(), None), ("v.vti".into(), None)]
        );
        assert!(
            p(Format::Tiff, "v.png", &one, false)
                .unwrap_err()
                .contains(".tif")
        );
        assert!(p(Format::Drishti, ".pvl.nc", &one, false).is_err());
    }

    #[test]
    fn quantisation_round_trips_within_half_a_step() {
        let enc = Encoding::quant(-0.2, 0.2, 255);
        let map = enc.mapping();
        let mut c = Counts::default();
        for k in 0..=4000 {
            let v = -0.2 + 0.4 * f64::from(k) / 4000.0;
            let code = enc.code(v as f32, &mut c);
            assert!((1..=255).contains(&code));
            let back = map.decode(f64::from(code));
            assert!((back - v).abs() <= 0.4 / 254.0 / 2.0 + 1e-7, "{v} {back}");
        }
        assert_eq!(c.outside, 0);
        assert_eq!(enc.code(f32::NAN, &mut c), 0);
        assert_eq!(enc.code(-0.2, &mut c), 1);
        assert_eq!(enc.code(0.2, &mut c), 255);
        assert_eq!(enc.code(5.0, &mut c), 255);
        assert_eq!(enc.code(f32::NEG_INFINITY, &mut c), 1);
        assert_eq!((c.no_data, c.outside), (1, 2));
        assert!(map.decode(0.0).is_nan());
    }

    #[test]
    fn summary_geometry_origin_and_counts() {
        let fx = fixture();
        let (s, _) = fx.export(Format::Raw, "v.raw", |_| {});
        assert_eq!(s.dims, [NX, NY, NZ]);
        assert_eq!(s.layers, [3, 4]);
        assert_eq!(s.spacing_mm, [0.24, 0.24, 0.06]);
        // z of layer 3 is (3 - 1) * 0.06: the bottom of the layer, not its middle.
        assert_eq!(s.origin_mm[..2], [1.5, -2.25]);
        assert!((s.origin_mm[2] - 0.12).abs() < 1e-12, "{:?}", s.origin_mm);
        assert_eq!(s.volumes.len(), 1);
        assert_eq!(s.volumes[0].dtype, "float32");
        assert_eq!(s.volumes[0].no_data_voxels, 1);
        assert_eq!(s.voxel_bytes, (NX * NY * NZ * 4) as u64);
    }

    #[test]
    fn a_crop_moves_the_origin_to_its_first_node() {
        let fx = fixture();
        // x 1.7..2.3 mm is nodes 1..3 (1.5 + 0.24 = 1.74), y -2.3..-1.6 nodes 0..3.
        let (s, out) = fx.export(Format::Raw, "c.raw", |o| {
            o.crop_mm = Some([1.7, 2.3, -2.3, -1.6]);
            o.layers = Some((4, 4));
        });
        assert_eq!(s.dims, [2, 3, 1]);
        assert!((s.origin_mm[0] - 1.74).abs() < 1e-12, "{:?}", s.origin_mm);
        assert!((s.origin_mm[1] + 2.25).abs() < 1e-12, "{:?}", s.origin_mm);
        assert!((s.origin_mm[2] - 0.18).abs() < 1e-12, "{:?}", s.origin_mm);
        let b = std::fs::read(out).unwrap();
        let got: Vec<u32> = (0..6)
            .map(|i| (f64::from(le_f32(&b, 4 * i)) * 1000.0).round() as u32)
            .collect();
        // Layer 4 is z = 1; (2, 1) is the hole (NaN, which rounds to 0 as u32).
        assert_eq!(
            got,
            [
                k(1, 0, 1),
                k(2, 0, 1),
                k(1, 1, 1),
                0,
                k(1, 2, 1),
                k(2, 2, 1)
            ]
        );
        assert!(le_f32(&b, 12).is_nan());
    }

    #[test]
    fn an_integer_range_defaults_to_the_data_span_rounded_outward() {
        let fx = fixture();
        let (s, out) = fx.export(Format::Raw, "d.raw", |o| o.dtype = Some(Dtype::U8));
        let v = &s.volumes[0];
        assert_eq!(v.range_from, Some(RangeFrom::Data));
        // Data 1..124 um, the hole skipped: 0..130 um.
        let ValueMapping::Linear {
            lo_mm,
            hi_mm,
            stored_min,
            stored_max,
            step_mm,
            no_data,
        } = v.mapping
        else {
            panic!("{:?}", v.mapping);
        };
        assert_eq!((lo_mm, hi_mm), (0.0, 0.13));
        assert_eq!((stored_min, stored_max, no_data), (1, 255, 0));
        assert!((step_mm - 0.13 / 254.0).abs() < 1e-15);
        let b = std::fs::read(out).unwrap();
        assert_eq!(b.len(), NX * NY * NZ);
        // 124 um is 1 + round(0.124 / (0.13 / 254)) = 1 + round(242.28) = 243.
        assert_eq!(b[idx(3, 2, 1)], 243);
        assert_eq!(b[idx(HOLE.0, HOLE.1, HOLE.2)], 0);
        assert_eq!(v.no_data_voxels, 1);
    }

    #[test]
    fn a_range_that_cuts_data_is_refused_and_ends_count_as_inside() {
        let fx = fixture();
        let out = fx.path("r.raw");
        let mut o = ExportOptions::new(Format::Raw, &out);
        o.dtype = Some(Dtype::U8);
        // Exactly the data's span: nothing is cut.
        o.range_um = Some((1.0, 124.0));
        let s = export(&fx.store, &o).unwrap();
        assert_eq!(s.volumes[0].clipped_voxels, 0);
        let b = std::fs::read(&out).unwrap();
        assert_eq!((b[idx(0, 0, 0)], b[idx(3, 2, 1)]), (1, 255));
        // 0..50 um cuts layer 4 (101..124 um), 11 voxels with data.
        o.range_um = Some((0.0, 50.0));
        o.force = true;
        match export(&fx.store, &o).unwrap_err() {
            ExportError::RangeCutsData {
                outside,
                total,
                first,
                last,
                ..
            } => assert_eq!((outside, total, first, last), (11, 24, 3, 4)),
            e => panic!("{e}"),
        }
        o.clip = true;
        let s = export(&fx.store, &o).unwrap();
        assert_eq!(s.volumes[0].clipped_voxels, 11);
        let b = std::fs::read(&out).unwrap();
        assert_eq!(b[idx(0, 0, 1)], 255, "clamped to the top");
        // 1 um is 1 + round(1 / (50 / 254)) = 1 + round(5.08).
        assert_eq!(b[idx(0, 0, 0)], 6);
    }

    #[test]
    fn rounded_and_default_ranges() {
        assert_eq!(rounded_span_um(0.001, 0.124), (0.0, 130.0));
        assert_eq!(rounded_span_um(-0.0035, 0.02), (-10.0, 20.0));
        assert_eq!(rounded_span_um(0.05, 0.05), (50.0, 60.0));
        assert_eq!(
            default_range_um(Channel::Thickness, 9, 0.06),
            (-100.0, 300.0)
        );
        let (lo, hi) = default_range_um(Channel::Height, 5, 0.06);
        assert_eq!(lo, -200.0);
        assert!((hi - 500.0).abs() < 1e-9, "{hi}");
        assert_eq!(default_range_um(Channel::Fused, 5, 0.06), (-200.0, 200.0));
    }

    #[test]
    fn mappings_and_their_text() {
        let enc = Encoding::quant(0.0, 0.254, 255);
        assert_eq!((enc.bytes(), enc.type_name()), (1, "uint8"));
        assert_eq!(
            enc.describe(),
            "uint8: stored p = 1..255 maps linearly to 0..0.254 mm, v = 0 + (p - 1) * 0.001 \
             mm; 0 = no data (NaN)"
        );
        let m = enc.mapping();
        assert!((m.decode(11.0) - 0.01).abs() < 1e-12);
        let wide = Encoding::quant(0.0, 0.65534, 65535);
        assert_eq!((wide.bytes(), wide.type_name()), (2, "uint16"));
        assert!((wide.mapping().decode(101.0) - 0.001).abs() < 1e-12);
        assert_eq!(
            (Encoding::F32.bytes(), Encoding::F32.type_name()),
            (4, "float32")
        );
        assert_eq!(
            (Encoding::Mask.bytes(), Encoding::Mask.type_name()),
            (1, "uint8")
        );
        assert_eq!(xml_escape("a<b>&\"'"), "a&lt;b&gt;&amp;&quot;&apos;");
    }

    #[test]
    fn short_numbers() {
        assert_eq!(num(0.24), "0.24");
        assert_eq!(num(3.0 * 0.06), "0.18");
        assert_eq!(num(-0.0), "0");
        assert_eq!(num(-200.0), "-200");
        assert_eq!(num(0.4 / 254.0), "0.00157480314961");
    }
}
