//! `stereoct ingest` and `stereoct info`.

use std::path::PathBuf;

use clap::ValueEnum;
use serde_json::{Value, json};
use stereoct_engine::correlate_gpu::GpuWaves;
use stereoct_ingest::pipeline::{self, IngestOptions, Waves};
use stereoct_ingest::surface::resample::Interp;

use crate::correlate_cmd::CorrelateBackend;
use crate::{CmdResult, Failure, progress};

#[derive(Clone, Copy, Debug, ValueEnum)]
enum InterpArg {
    Cubic,
    Linear,
    Nearest,
}

/// An inclusive layer range "A..B" (or one layer "A").
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayerRange(pub u32, pub u32);

impl std::str::FromStr for LayerRange {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let num = |t: &str| {
            t.trim()
                .parse::<u32>()
                .map_err(|_| format!("expected a layer range A..B, got \"{s}\""))
        };
        let r = match s.split_once("..") {
            Some((a, b)) => LayerRange(num(a)?, num(b.trim_start_matches('='))?),
            None => {
                let a = num(s)?;
                LayerRange(a, a)
            }
        };
        if r.0 > r.1 {
            return Err(format!(
                "empty layer range \"{s}\": {} is after {}",
                r.0, r.1
            ));
        }
        Ok(r)
    }
}

#[derive(clap::Args, Debug)]
pub struct IngestArgs {
    /// Build directory holding build.toml and the files it names
    build_dir: PathBuf,
    /// The store to write (a directory, by convention NAME.zarr)
    #[arg(long)]
    out: PathBuf,
    /// Add layers to an existing store (layers already there are replaced)
    #[arg(long)]
    append: bool,
    /// Replace an existing store
    #[arg(long, conflicts_with = "append")]
    force: bool,
    /// Only these layers, e.g. 1..20 (inclusive)
    #[arg(long)]
    layers: Option<LayerRange>,
    /// Interpolation of the point clouds onto the grid
    #[arg(long, value_enum, default_value_t = InterpArg::Cubic)]
    interp: InterpArg,
    /// Gaps in a point cloud wider than this stay "no data" (mm; default 4 grid spacings)
    #[arg(long)]
    max_gap_mm: Option<f64>,
    /// Layers read and resampled at once (memory grows with it)
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=64))]
    batch: u32,
    /// Also write the point clouds correlated from camera images to DIR, as the
    /// Vic-3D-style CSVs `correlate` writes (LAYER-unfused.csv, LAYER-fused.csv)
    #[arg(long, value_name = "DIR")]
    keep_points: Option<PathBuf>,
    /// Resolution levels of the new store, level 0 included (1 = full resolution only;
    /// default: x and y halved down to the first level at most 128 nodes a side)
    #[arg(long, conflicts_with = "append", value_parser = clap::value_parser!(u32).range(1..=40))]
    levels: Option<u32>,
    /// Where a build from camera images matches its propagation waves: `cpu` (the
    /// reference) or `gpu` (as `correlate --backend gpu`; fixed subsets only)
    #[arg(long, value_enum, default_value_t = CorrelateBackend::Cpu)]
    backend: CorrelateBackend,
    /// Print the summary as JSON
    #[arg(long)]
    json: bool,
}

pub fn run_ingest(a: &IngestArgs) -> CmdResult {
    if let Some(g) = a.max_gap_mm
        && !(g.is_finite() && g > 0.0)
    {
        return Err(Failure::Usage(format!(
            "--max-gap-mm must be positive, got {g}"
        )));
    }
    let mut opts = IngestOptions::new(&a.out);
    opts.append = a.append;
    opts.force = a.force;
    opts.layers = a.layers.map(|r| (r.0, r.1));
    opts.interp = match a.interp {
        InterpArg::Cubic => Interp::Cubic,
        InterpArg::Linear => Interp::Linear,
        InterpArg::Nearest => Interp::Nearest,
    };
    opts.max_gap_mm = a.max_gap_mm;
    opts.batch = a.batch as usize;
    opts.keep_points = a.keep_points.clone();
    opts.levels = a.levels.map(|n| n as usize);
    opts.waves = (a.backend == CorrelateBackend::Gpu).then_some(Waves(&GpuWaves));
    let total = a.layers.map_or(0, |r| (r.1 - r.0 + 1) as u64);
    let bar = progress(total, "ingest");
    let t0 = std::time::Instant::now();
    let summary = pipeline::ingest(&a.build_dir, &opts, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    if a.json {
        let mut v = serde_json::to_value(&summary)?;
        v["seconds"] = json!(secs);
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let n = summary.layers_written.len();
        println!(
            "ingested {n} layer{} into {} in {secs:.1} s ({} points read, {} uncorrelated, {} outside the region){}",
            if n == 1 { "" } else { "s" },
            summary.store.display(),
            summary.points_read,
            summary.points_uncorrelated,
            summary.points_outside_region,
            if summary.layers_recomputed.is_empty() {
                String::new()
            } else {
                format!(
                    "; recomputed the metrics of {} layers above",
                    summary.layers_recomputed.len()
                )
            }
        );
    }
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// The store (written by `stereoct ingest`)
    store: PathBuf,
    /// Print as JSON
    #[arg(long)]
    json: bool,
}

pub use stereoct_engine::analysis::info::info_json;

pub fn run_info(a: &InfoArgs) -> CmdResult {
    let store = crate::open_store(&a.store)?;
    let v = info_json(&store);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let h = store.header();
    let g = h.grid;
    let layers = store.layers();
    println!("store       {}", store.path().display());
    if let Some(name) = h.manifest["name"].as_str() {
        println!("build       {name}");
    }
    println!(
        "grid        {} x {} nodes at {:.3} mm, origin ({:.3}, {:.3}) mm; layer spacing {:.3} mm",
        g.nx, g.ny, g.spacing_mm, g.origin_mm[0], g.origin_mm[1], h.layer_spacing_mm
    );
    match (layers.first(), layers.last()) {
        (Some(a), Some(b)) => println!("layers      {} complete ({a}..{b})", layers.len()),
        _ => println!("layers      none complete"),
    }
    let level_list: Vec<String> = v["levels"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|l| {
            let n = |k: usize| l["grid"][k].as_u64().unwrap_or(0);
            let mm = l["spacing_mm"][1].as_f64().unwrap_or(f64::NAN);
            format!("{} x {} at {mm:.3} mm", n(2), n(1))
        })
        .collect();
    println!(
        "levels      {}: {} (format {})",
        level_list.len(),
        level_list.join(", "),
        store.format_version()
    );
    let c = &h.calibration;
    println!(
        "calibration baseline {} mm, focal {} px, distance {} mm, reprojection {} px: z error +-{:.1} um, metric +-{:.1} um",
        c["baseline_mm"],
        c["focal_length_px"],
        c["working_distance_mm"],
        c["reprojection_error_px"],
        c["z_error_um"].as_f64().unwrap_or(f64::NAN),
        c["metric_error_um"].as_f64().unwrap_or(f64::NAN)
    );
    println!(
        "\n{:<16} {:>8} {:>10} {:>9}",
        "channel", "min um", "max um", "no data"
    );
    for ch in v["channels"].as_array().into_iter().flatten() {
        let um = |k: &str| {
            ch[k]
                .as_f64()
                .map_or("-".to_string(), |x| format!("{:.1}", x * 1000.0))
        };
        println!(
            "{:<16} {:>8} {:>10} {:>8.2}%",
            ch["name"].as_str().unwrap_or(""),
            um("min_mm"),
            um("max_mm"),
            ch["nan_fraction"].as_f64().unwrap_or(1.0) * 100.0
        );
    }
    // Widths fit the largest layer number, so the columns line up at any build height.
    let layer_w = v["per_layer"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|r| r["layer"].as_u64())
        .map(|l| l.to_string().len())
        .max()
        .unwrap_or(0)
        .max("layer".len());
    println!(
        "\n{:>layer_w$} {:>7} {:>8} {:>10} {:>8} {:>10}   (means, um)",
        "layer", "parts", "T part", "T powder", "D part", "D powder"
    );
    for r in v["per_layer"].as_array().into_iter().flatten() {
        let f = |x: &Value| x.as_f64().map_or("-".to_string(), |v| format!("{v:.1}"));
        println!(
            "{:>layer_w$} {:>6.1}% {:>8} {:>10} {:>8} {:>10}",
            r["layer"]
                .as_u64()
                .map_or("-".to_string(), |l| l.to_string()),
            r["part_fraction"].as_f64().unwrap_or(0.0) * 100.0,
            f(&r["thickness_mean_um"]["part"]),
            f(&r["thickness_mean_um"]["powder"]),
            f(&r["densification_mean_um"]["part"]),
            f(&r["densification_mean_um"]["powder"]),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layer_ranges() {
        assert_eq!("3..7".parse::<LayerRange>().unwrap(), LayerRange(3, 7));
        assert_eq!("3..=7".parse::<LayerRange>().unwrap(), LayerRange(3, 7));
        assert_eq!("5".parse::<LayerRange>().unwrap(), LayerRange(5, 5));
        assert!(
            "7..3"
                .parse::<LayerRange>()
                .unwrap_err()
                .contains("empty layer range")
        );
        assert!("a..3".parse::<LayerRange>().is_err());
    }
}
