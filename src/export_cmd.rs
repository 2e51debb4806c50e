//! `stereoct export`.

use std::path::PathBuf;

use clap::ValueEnum;
use serde_json::json;
use stereoct_engine::export::{self, Dtype, ExportOptions, Format, RangeFrom, ValueMapping};
use stereoct_ingest::store::Channel;

use crate::ingest_cmd::LayerRange;
use crate::{CmdResult, Failure, progress};

#[derive(Clone, Copy, Debug, ValueEnum)]
enum FormatArg {
    /// Drishti .pvl.nc + .pvl.nc.001, one 8/16-bit volume per channel (at most 4)
    Drishti,
    /// VTK XML ImageData .vti, every channel a named array in one file (ParaView, pyvista)
    Vti,
    /// NRRD, .nrrd (attached) or .nhdr + .raw (detached), one channel per file
    Nrrd,
    /// ImageJ/Fiji TIFF stack, one page per layer, one channel per file
    Tiff,
    /// Raw little-endian voxels + PATH.json sidecar, one channel per file
    Raw,
}

impl From<FormatArg> for Format {
    fn from(f: FormatArg) -> Format {
        match f {
            FormatArg::Drishti => Format::Drishti,
            FormatArg::Vti => Format::Vti,
            FormatArg::Nrrd => Format::Nrrd,
            FormatArg::Tiff => Format::Tiff,
            FormatArg::Raw => Format::Raw,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum DtypeArg {
    U8,
    U16,
    F32,
}

impl From<DtypeArg> for Dtype {
    fn from(d: DtypeArg) -> Dtype {
        match d {
            DtypeArg::U8 => Dtype::U8,
            DtypeArg::U16 => Dtype::U16,
            DtypeArg::F32 => Dtype::F32,
        }
    }
}

/// `LO,HI` in micrometres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RangeUm(pub f64, pub f64);

impl std::str::FromStr for RangeUm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("expected LO,HI in micrometres (e.g. -200,200), got \"{s}\"");
        let (a, b) = s.split_once(',').ok_or_else(bad)?;
        let lo: f64 = a.trim().parse().map_err(|_| bad())?;
        let hi: f64 = b.trim().parse().map_err(|_| bad())?;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(format!("--range-um needs finite LO < HI, got \"{s}\""));
        }
        Ok(RangeUm(lo, hi))
    }
}

/// One `--channel` value: a channel, or `all` of them.
#[derive(Clone, Debug)]
struct ChannelSel(Vec<Channel>);

fn parse_channel(s: &str) -> Result<ChannelSel, String> {
    if s == "all" {
        return Ok(ChannelSel(Channel::ALL.to_vec()));
    }
    match Channel::parse(s) {
        Some(c) => Ok(ChannelSel(vec![c])),
        None => {
            let valid: Vec<&str> = Channel::ALL.iter().map(|c| c.name()).collect();
            Err(format!(
                "unknown channel \"{s}\"; valid channels: {}, or all",
                valid.join(", ")
            ))
        }
    }
}

/// Export a store for Drishti, ParaView/VTK, NRRD readers (3D Slicer), Fiji or raw.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Volume: the store's grid in x and y (the nodes inside --crop-mm) and one layer in z (e.g. \
0.24 x 0.24 x 0.06 mm), x fastest, then y, then z; origin = the first exported node, z = \
(first exported layer - 1) x layer spacing.

File names: --out is the file when the export is one file (one channel, or vti). With \
several channels drishti, nrrd, tiff and raw write one file per channel, STEM-CHANNEL.EXT \
beside --out (build.pvl.nc -> build-fused.pvl.nc, build-geometry.pvl.nc, ...).

Values: f32 keeps millimetres and NaN (no data). u8/u16 map [LO, HI] um linearly onto \
1..255 / 1..65535 with 0 reserved for no data; the mapping is recorded in each format's \
metadata (Drishti rawmap/pvlmap and description, NRRD key/values, ImageJ calibration, raw \
sidecar) and printed. Without --range-um [LO, HI] is the data's own span over the exported \
layers (from the store's statistics), rounded outward to a multiple of 10 um, so nothing is \
cut. A --range-um that cuts data is refused (exit 2, with the count) unless --clip clamps \
it; the summary says how many voxels were clamped. The geometry channel is always 8-bit (0 \
powder, 255 part).

Files are written under temporary names (.NAME.partial-PID) and renamed when all are \
complete: a failed export leaves none, and temporary files an interrupted export left are \
removed by the next export of the same name. Bad arguments exit 2, failures while writing \
1.")]
pub struct ExportArgs {
    /// The store (written by `stereoct ingest`)
    store: PathBuf,
    /// Output format
    #[arg(long, value_enum)]
    format: FormatArg,
    /// Output file: NAME.pvl.nc (drishti), NAME.vti, NAME.nrrd or NAME.nhdr, NAME.tif(f),
    /// or any name for raw (its sidecar is NAME.json)
    #[arg(long)]
    out: PathBuf,
    /// Channel to export; repeat or comma-separate [default: every channel (the six float
    /// channels and geometry) for vti, thickness otherwise] [possible values: unfused, fused,
    /// thickness, densification, fused_thickness, height, geometry, all]
    #[arg(long = "channel", value_name = "CHANNEL", value_delimiter = ',', value_parser = parse_channel)]
    channels: Vec<ChannelSel>,
    /// Only these layers, e.g. 1..20 (inclusive) [default: all; every layer of the range
    /// must be in the store]
    #[arg(long)]
    layers: Option<LayerRange>,
    /// Only the grid nodes inside X0,X1,Y0,Y1 mm (as `render --crop-mm`); only the store's
    /// tiles they touch are read
    #[arg(long, value_parser = stereoct_engine::render::query::parse_box, allow_hyphen_values = true)]
    crop_mm: Option<[f64; 4]>,
    /// Stored type of the float channels [default: u8 for drishti, f32 otherwise; vti is
    /// always f32, drishti never]
    #[arg(long, value_enum)]
    dtype: Option<DtypeArg>,
    /// Range LO,HI in micrometres mapped onto u8/u16 (e.g. -200,200) [default: the data's
    /// span, see below]
    #[arg(long, value_name = "LO,HI", allow_hyphen_values = true)]
    range_um: Option<RangeUm>,
    /// Clamp values outside --range-um instead of refusing the export
    #[arg(long)]
    clip: bool,
    /// Replace existing output files
    #[arg(long)]
    force: bool,
    /// Compress: zlib blocks for vti, gzip encoding for nrrd
    #[arg(long)]
    gzip: bool,
    /// Print the summary as JSON
    #[arg(long)]
    json: bool,
}

impl ExportArgs {
    /// The library options these arguments ask for.
    pub fn options(&self) -> ExportOptions {
        let mut o = ExportOptions::new(self.format.into(), &self.out);
        o.channels = self.channels.iter().flat_map(|c| c.0.clone()).collect();
        o.layers = self.layers.map(|r| (r.0, r.1));
        o.crop_mm = self.crop_mm;
        o.dtype = self.dtype.map(Dtype::from);
        o.range_um = self.range_um.map(|r| (r.0, r.1));
        o.clip = self.clip;
        o.force = self.force;
        o.gzip = self.gzip;
        o
    }
}

fn mapping_text(m: &ValueMapping, from: Option<RangeFrom>) -> String {
    let from = match from {
        Some(RangeFrom::Data) => " (the data's span)",
        Some(RangeFrom::ChannelDefault) => " (the channel's default)",
        Some(RangeFrom::Given) | None => "",
    };
    match *m {
        ValueMapping::Identity => "mm, NaN = no data".to_string(),
        ValueMapping::Mask => "0 powder, 255 part".to_string(),
        ValueMapping::Linear {
            lo_mm,
            hi_mm,
            stored_min,
            stored_max,
            no_data,
            ..
        } => format!(
            "{stored_min}..{stored_max} = {:.1}..{:.1} um{from}, {no_data} = no data",
            lo_mm * 1000.0,
            hi_mm * 1000.0
        ),
    }
}

pub fn run_export(a: &ExportArgs) -> CmdResult {
    let store = crate::open_store(&a.store)?;
    let opts = a.options();
    let bar = progress(0, "export");
    let result = export::export_with_progress(&store, &opts, &|done, total| {
        if bar.length() != Some(total) {
            bar.set_length(total);
        }
        bar.set_position(done);
    });
    bar.finish_and_clear();
    let summary = result.map_err(|e| {
        if e.is_usage() {
            Failure::Usage(e.to_string())
        } else {
            Failure::Runtime(e.into())
        }
    })?;
    for p in &summary.stale_removed {
        eprintln!(
            "note: removed {}, left by an interrupted export",
            p.display()
        );
    }
    if a.json {
        let mut v = serde_json::to_value(&summary)?;
        v["mb_per_s"] = json!(summary.voxel_bytes as f64 / 1e6 / summary.seconds.max(1e-9));
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let [nx, ny, nz] = summary.dims;
    println!(
        "exported layers {}..{} ({nx} x {ny} x {nz} voxels) as {} in {:.2} s ({:.1} MB, {:.0} MB/s)",
        summary.layers[0],
        summary.layers[1],
        summary.format,
        summary.seconds,
        summary.bytes as f64 / 1e6,
        summary.voxel_bytes as f64 / 1e6 / summary.seconds.max(1e-9),
    );
    for v in &summary.volumes {
        let mut notes = vec![format!(
            "{} ({})",
            v.dtype,
            mapping_text(&v.mapping, v.range_from)
        )];
        if v.no_data_voxels > 0 {
            notes.push(format!("{} no-data voxels", v.no_data_voxels));
        }
        if v.clipped_voxels > 0 {
            notes.push(format!(
                "{} voxels clipped to the range ends",
                v.clipped_voxels
            ));
        }
        println!(
            "  {:<16} {}  {}",
            v.channel.name(),
            v.file.display(),
            notes.join(", ")
        );
    }
    Ok(())
}
