//! `stereoct ingest`: a build directory -> the build-volume store.
//!
//! Layers are read and resampled a few at a time in parallel (memory stays bounded by a
//! few layers, not the build), then their metrics are computed in layer order, since each
//! layer's thickness and height need the layer below, and written to the store.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

use crate::error::{IngestError, Limits, Result};
use crate::formats::outliers;
use crate::formats::tiffio;
use crate::formats::vic3d::{self, PointRules, ReadOptions, ZRange};
use crate::manifest::{Manifest, OutlierPolicy, Source, SpikePolicy, State};
use crate::matching::{CameraGeometry, PairMatch};
use crate::store::{
    self, Channel, LayerData, Presence, Rewrite, Store, StoreError, StoreHeader, WriteLock,
};
use crate::surface::metrics::{self, Below};
use crate::surface::resample::{self, Interp, ResampleParams};
use crate::{Map2, Mask2};
use stereoct_stereo::StereoError;
use stereoct_stereo::camera::StereoPair;
use stereoct_stereo::correlate::{self, CorrelateParams, WaveSolverFactory};
use stereoct_stereo::image::GrayImage;

/// How to ingest.
#[derive(Debug, Clone)]
pub struct IngestOptions {
    pub out: PathBuf,
    /// Add to (or replace layers in) an existing store.
    pub append: bool,
    /// Replace an existing store.
    pub force: bool,
    /// Only these layers (inclusive); the manifest's range when `None`.
    pub layers: Option<(u32, u32)>,
    pub interp: Interp,
    /// Grid nodes under a gap in the point cloud wider than this stay NaN; 4 grid spacings
    /// when `None`.
    pub max_gap_mm: Option<f64>,
    /// Layers read and resampled at once.
    pub batch: usize,
    /// Where the point clouds correlated from camera images are also written, as the
    /// Vic-3D-style CSVs `stereoct correlate` writes (`{layer:04}-unfused.csv`, ...).
    pub keep_points: Option<PathBuf>,
    pub limits: Limits,
    /// Resolution levels of a new store, level 0 included; the store's default when
    /// `None` (an existing store keeps its own).
    pub levels: Option<usize>,
    /// Where the propagation waves of each pair's correlation are matched (`ingest
    /// --backend gpu`); on the CPU when `None`.
    pub waves: Option<Waves>,
}

/// A [`WaveSolverFactory`] shared by the layers correlated at once.
#[derive(Clone, Copy)]
pub struct Waves(pub &'static (dyn WaveSolverFactory + Sync));

impl std::fmt::Debug for Waves {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Waves")
    }
}

impl IngestOptions {
    pub fn new(out: impl Into<PathBuf>) -> IngestOptions {
        IngestOptions {
            out: out.into(),
            append: false,
            force: false,
            layers: None,
            interp: Interp::Cubic,
            max_gap_mm: None,
            batch: 2,
            keep_points: None,
            levels: None,
            limits: Limits::default(),
            waves: None,
        }
    }
}

/// What an ingest did.
#[derive(Debug, Clone, Serialize)]
pub struct IngestSummary {
    pub store: PathBuf,
    pub layers_written: Vec<u32>,
    /// Layers above the written ones whose metrics were recomputed (re-ingest in the middle).
    pub layers_recomputed: Vec<u32>,
    /// The run finished a rewrite that an earlier, interrupted run had started.
    pub resumed: bool,
    pub points_read: usize,
    pub points_uncorrelated: usize,
    pub points_outside_region: usize,
}

/// One layer read from the build and resampled onto the grid.
struct Resampled {
    layer: u32,
    unfused: Map2,
    fused: Map2,
    geometry: Mask2,
    thickness: Option<Map2>,
    provenance: Value,
    counts: [usize; 3],
}

fn file_record(path: &Path, build_dir: &Path, bytes: &[u8]) -> Value {
    let name = path.strip_prefix(build_dir).unwrap_or(path);
    json!({
        "file": name.display().to_string(),
        "bytes": bytes.len(),
        "sha256": format!("{:x}", Sha256::digest(bytes)),
    })
}

/// A `.tif`/`.tiff` surface is a height map on the grid; anything else a point-cloud export.
fn is_point_cloud(path: &Path) -> bool {
    !path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("tif") || e.eq_ignore_ascii_case("tiff"))
}

/// A surface, read as a point cloud and resampled, or as a gridded map. With `image`, the
/// camera image is registered through the same control points (appendix D) and comes
/// back as a second map of intensities.
struct Surface {
    map: Map2,
    intensity: Option<Map2>,
    record: Value,
    counts: [usize; 3],
}

/// What a surface is read from: a file of the build, or a stereo pair to correlate.
enum Input {
    File(PathBuf),
    Images { left: PathBuf, right: PathBuf },
}

/// What the layers of one run share: the cameras (when the manifest gives images), how
/// they are correlated, and where the correlated points are kept.
struct Stereo<'a> {
    pair: Option<StereoPair>,
    params: CorrelateParams,
    /// `correlation.mask`: its path and image.
    mask: Option<(PathBuf, GrayImage)>,
    /// The calibration's geometry over the middle of the region, for the record.
    cameras: Option<CameraGeometry>,
    /// The manifest, which errors about `correlation.roi` point into.
    manifest_path: PathBuf,
    keep_points: Option<&'a Path>,
    waves: Option<Waves>,
}

/// A stereo library error as an ingest error naming the file (`left` for what concerns
/// the pair as a whole).
fn stereo_err(e: StereoError, left: &Path, right: &Path) -> IngestError {
    match e {
        StereoError::Io { path, source } => IngestError::io(path, source),
        StereoError::Calibration { path, msg }
        | StereoError::Image { path, msg }
        | StereoError::Target { path, msg } => IngestError::format(path, msg),
        StereoError::Input(msg) | StereoError::Usage(msg) => {
            IngestError::format(left, format!("{msg} (with {})", right.display()))
        }
        // The GPU, not the pair: which pair it was on is context only.
        StereoError::Solver(msg) => IngestError::Device(format!(
            "{msg} (correlating {} with {})",
            left.display(),
            right.display()
        )),
    }
}

/// Correlates one stereo pair into the Vic-3D-style CSV `stereoct correlate` writes, so
/// the points take the same path into the grid as an exported CSV's (and `--keep-points`
/// files re-ingest to the same values). Returns the name the points go by in messages, the
/// CSV and the record of what was read.
fn correlate_pair(
    left: &Path,
    right: &Path,
    name: &str,
    build_dir: &Path,
    stereo: &Stereo,
    limits: &Limits,
) -> Result<(PathBuf, Vec<u8>, Value)> {
    let Some(pair) = &stereo.pair else {
        return Err(IngestError::Usage(
            "camera images need [calibration] file in build.toml".into(),
        ));
    };
    let err = |e| stereo_err(e, left, right);
    let (l, r) = rayon::join(|| GrayImage::read(left), || GrayImage::read(right));
    let (l, r) = (l.map_err(err)?, r.map_err(err)?);
    let mut record = json!({
        "left": file_record(left, build_dir, &limits.read_file(left)?),
        "right": file_record(right, build_dir, &limits.read_file(right)?),
    });
    check_area(stereo, left, &l)?;
    let mask = stereo.mask.as_ref().map(|(_, m)| m);
    let waves = stereo.waves.map(|w| w.0 as &dyn WaveSolverFactory);
    let c =
        correlate::correlate_with(pair, &l, &r, &stereo.params, mask, None, waves).map_err(err)?;
    let mut csv = Vec::with_capacity(c.points.len() * 64 + 64);
    correlate::write_vic3d_csv(&mut csv, &c.points).map_err(|e| IngestError::io(left, e))?;
    let area = stereo.params.roi.is_some() || stereo.mask.is_some();
    record["correlation"] = json!(PairMatch {
        subset_px: stereo.params.subset_px,
        step_px: stereo.params.step_px,
        lattice: c.lattice,
        matched: c.matched,
        failed: c.failed,
        seeds: c.seeds,
        median_sigma_px: Some(c.median_sigma_px).filter(|v| v.is_finite()),
        roi: stereo.params.roi,
        mask: match &stereo.mask {
            Some((p, _)) => Some(file_record(p, build_dir, &limits.read_file(p)?)),
            None => None,
        },
        masked: area.then_some(c.masked),
        informed: stereo.params.informed.map(|i| json!({
            "min_px": i.min_px,
            "target_sigma_px": i.target_sigma_px,
            "subset_px_used": c.subset_px,
            "clipped": c.clipped,
        })),
    });
    let path = match stereo.keep_points {
        Some(dir) => {
            let kept = dir.join(name);
            crate::store::write_atomic(&kept, &csv).map_err(|e| IngestError::io(&kept, e))?;
            record["kept"] = json!(kept.display().to_string());
            kept
        }
        // Lines and columns of a point the checks refuse are counted in this CSV.
        None => PathBuf::from(format!(
            "{} (correlated with {})",
            left.display(),
            right.display()
        )),
    };
    Ok((path, csv, record))
}

/// Refuses an area of interest that does not fit the left image `img` (read from `left`):
/// a ROI reaching outside it names the manifest's key, a mask of another size the mask.
fn check_area(stereo: &Stereo, left: &Path, img: &GrayImage) -> Result<()> {
    let (w, h) = (img.width, img.height);
    if let Some(r @ [_, _, x1, y1]) = stereo.params.roi
        && (x1 >= w || y1 >= h)
    {
        return Err(crate::manifest::key_error(
            &stereo.manifest_path,
            "correlation",
            "roi",
            format!(
                "correlation.roi = {r:?} is not inside the {w} x {h} px left image {} (pixels 0..={} and 0..={})",
                left.display(),
                w - 1,
                h - 1
            ),
        ));
    }
    if let Some((p, m)) = &stereo.mask
        && (m.width, m.height) != (w, h)
    {
        return Err(IngestError::format(
            p,
            format!(
                "the correlation mask is {} x {} px, the left image {} is {w} x {h} px; it must be the left image's size",
                m.width,
                m.height,
                left.display()
            ),
        ));
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn read_surface(
    input: Input,
    name: &str,
    build_dir: &Path,
    m: &Manifest,
    stereo: &Stereo,
    image: Option<&tiffio::Gray8>,
    image_path: Option<&Path>,
    params: &ResampleParams,
    limits: &Limits,
) -> Result<Surface> {
    let grid = m.grid();
    let rules = m.point_rules();
    let (path, bytes, mut record) = match input {
        Input::File(path) => {
            let bytes = limits.read_file(&path)?;
            let mut record = file_record(&path, build_dir, &bytes);
            if !is_point_cloud(&path) {
                drop(bytes);
                let mut map = tiffio::read_f32_map(&path, &grid, limits)?;
                record["outliers_dropped"] = json!(check_map(&path, &mut map, &rules)?);
                return Ok(Surface {
                    map,
                    intensity: None,
                    record,
                    counts: [grid.len(), 0, 0],
                });
            }
            (path, bytes, record)
        }
        Input::Images { left, right } => {
            correlate_pair(&left, &right, name, build_dir, stereo, limits)?
        }
    };
    let path = path.as_path();
    // Points a little beyond the region still shape the interpolant at its border.
    let pad = 3.0 * grid.spacing_mm;
    let [x0, x1, y0, y1] = grid.node_bounds_mm();
    let opts = ReadOptions {
        keep_mm: Some([x0 - pad, x1 + pad, y0 - pad, y1 + pad]),
        need_pixels: image.is_some(),
    };
    let mut cloud = vic3d::parse_points(path, &bytes, &opts, &rules)?;
    drop(bytes);
    let spikes_dropped = match m.files.spikes {
        SpikePolicy::Drop => {
            let spikes = outliers::spikes(&cloud.xy, &cloud.z);
            cloud.drop_points(&spikes);
            spikes.iter().filter(|&&d| d).count()
        }
        SpikePolicy::Keep => 0,
    };
    let resample_err = |e: resample::ResampleError| IngestError::format(path, e.to_string());
    let counts = [cloud.rows, cloud.uncorrelated, cloud.outside];
    record["points"] = json!({
        "format": cloud.format, "rows": cloud.rows, "uncorrelated": cloud.uncorrelated,
        "outside_region": cloud.outside, "outliers_dropped": cloud.outliers,
        "spikes_dropped": spikes_dropped, "used": cloud.xy.len(),
    });
    match (image, cloud.pixel.as_ref()) {
        (Some(img), Some(px)) => {
            let ipath = image_path.unwrap_or(path);
            let mut intensity = Vec::with_capacity(px.len());
            for p in px {
                // appendix D samples the image at the control point's own pixel
                let (u, v) = (p[0].round(), p[1].round());
                if !(u >= 0.0 && v >= 0.0 && (u as usize) < img.width && (v as usize) < img.height)
                {
                    return Err(IngestError::format(
                        path,
                        format!(
                            "control point pixel ({}, {}) lies outside the {} x {} image {}",
                            vic3d::num(p[0]),
                            vic3d::num(p[1]),
                            img.width,
                            img.height,
                            ipath.display()
                        ),
                    ));
                }
                intensity.push(img.data[v as usize * img.width + u as usize] as f64);
            }
            let mut maps =
                resample::resample_many(&cloud.xy, &[&cloud.z, &intensity], &grid, params)
                    .map_err(resample_err)?;
            let intensity = maps.pop();
            let map = maps.pop().unwrap_or_else(|| Map2::nan(&grid));
            Ok(Surface {
                map,
                intensity,
                record,
                counts,
            })
        }
        _ => Ok(Surface {
            map: resample::resample(&cloud.xy, &cloud.z, &grid, params).map_err(resample_err)?,
            intensity: None,
            record,
            counts,
        }),
    }
}

/// A height map's infinite and implausible values: an error, or "no data" and counted
/// (`files.outliers`). NaN is "no data" already.
fn check_map(path: &Path, map: &mut Map2, rules: &PointRules) -> Result<usize> {
    let [lo, hi] = match rules.z_range {
        ZRange::Within(r) => r,
        ZRange::AboutMedian(half) => {
            let mut finite: Vec<f64> = map
                .data
                .iter()
                .filter(|v| v.is_finite())
                .map(|&v| v as f64)
                .collect();
            let m = vic3d::median(&mut finite);
            [m - half, m + half]
        }
    };
    let mut dropped = 0;
    for (k, v) in map.data.iter_mut().enumerate() {
        if v.is_nan() || (*v as f64 >= lo && *v as f64 <= hi) {
            continue;
        }
        if rules.outliers == OutlierPolicy::Drop {
            *v = f32::NAN;
            dropped += 1;
            continue;
        }
        return Err(IngestError::format(
            path,
            format!(
                "value {} mm at pixel ({}, {}) is outside the plausible heights [{}, {}] mm; set files.plausible_z_mm, or files.outliers = \"drop\" to drop such values",
                vic3d::num(*v as f64),
                k % map.nx,
                k / map.nx,
                vic3d::num(lo),
                vic3d::num(hi)
            ),
        ));
    }
    Ok(dropped)
}

/// Otsu's threshold on the finite values (0-255) of a registered image.
pub fn otsu_threshold(values: &[f32]) -> f64 {
    let mut hist = [0u64; 256];
    for &v in values.iter().filter(|v| v.is_finite()) {
        hist[v.round().clamp(0.0, 255.0) as usize] += 1;
    }
    let total: u64 = hist.iter().sum();
    if total == 0 {
        return 128.0;
    }
    let sum_all: f64 = hist
        .iter()
        .enumerate()
        .map(|(k, &c)| k as f64 * c as f64)
        .sum();
    let (mut w0, mut sum0, mut best, mut best_t) = (0.0, 0.0, -1.0, 128.0);
    for (t, &c) in hist.iter().enumerate() {
        w0 += c as f64;
        sum0 += t as f64 * c as f64;
        let w1 = total as f64 - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let (m0, m1) = (sum0 / w0, (sum_all - sum0) / w1);
        let between = w0 * w1 * (m0 - m1) * (m0 - m1);
        if between > best {
            best = between;
            best_t = t as f64 + 0.5;
        }
    }
    best_t
}

/// Where layer `layer`'s `state` surface comes from.
fn input_of(m: &Manifest, build_dir: &Path, layer: u32, state: State) -> Input {
    let path_of = |pattern: &str| Manifest::layer_path(build_dir, pattern, layer);
    match m.files.source(state) {
        Source::Surface(p) => Input::File(path_of(p)),
        Source::Images { left, right } => Input::Images {
            left: path_of(left),
            right: path_of(right),
        },
    }
}

fn read_layer(
    m: &Manifest,
    build_dir: &Path,
    layer: u32,
    stereo: &Stereo,
    params: &ResampleParams,
    limits: &Limits,
) -> Result<Resampled> {
    let grid = m.grid();
    let path_of = |pattern: &str| Manifest::layer_path(build_dir, pattern, layer);
    let unfused_in = input_of(m, build_dir, layer, State::Unfused);
    let fused_in = input_of(m, build_dir, layer, State::Fused);
    let mask_path = m.files.mask.as_deref().map(path_of);
    let image_path = if mask_path.is_none() {
        m.files.image.as_deref().map(path_of)
    } else {
        None
    };
    let image = match &image_path {
        Some(p) => {
            if let Input::File(fused_path) = &fused_in
                && !is_point_cloud(fused_path)
            {
                return Err(IngestError::format(
                    fused_path,
                    "files.image needs the fused surface as a point cloud (its control points register the image); give files.mask instead",
                ));
            }
            Some(tiffio::read_gray8(p, limits)?)
        }
        None => None,
    };
    let kept_name = |state: State| format!("{layer:04}-{}.csv", state.name());
    let (unfused, fused) = rayon::join(
        || {
            let name = kept_name(State::Unfused);
            read_surface(
                unfused_in, &name, build_dir, m, stereo, None, None, params, limits,
            )
        },
        || {
            read_surface(
                fused_in,
                &kept_name(State::Fused),
                build_dir,
                m,
                stereo,
                image.as_ref(),
                image_path.as_deref(),
                params,
                limits,
            )
        },
    );
    let (unfused, fused) = (unfused?, fused?);
    let mut files = json!({ "unfused": unfused.record, "fused": fused.record });
    if let Some(p) = m.calibration_path(build_dir)
        && stereo.pair.is_some()
    {
        files["calibration"] = file_record(&p, build_dir, &limits.read_file(&p)?);
        files["calibration"]["cameras"] = json!(stereo.cameras);
    }
    let geometry = if let Some(p) = &mask_path {
        let mask = tiffio::read_mask(p, &grid, limits)?;
        let bytes = limits.read_file(p)?;
        files["mask"] = file_record(p, build_dir, &bytes);
        Mask2 {
            nx: mask.nx,
            ny: mask.ny,
            data: mask
                .data
                .iter()
                .map(|&v| if v != 0 { 255 } else { 0 })
                .collect(),
        }
    } else if let (Some(intensity), Some(p)) = (&fused.intensity, &image_path) {
        let bytes = limits.read_file(p)?;
        files["image"] = file_record(p, build_dir, &bytes);
        let threshold = m
            .files
            .image_threshold
            .unwrap_or_else(|| otsu_threshold(&intensity.data));
        files["image"]["threshold"] = json!(threshold);
        Mask2 {
            nx: grid.nx,
            ny: grid.ny,
            data: intensity
                .data
                .iter()
                .map(|&v| if v as f64 >= threshold { 255 } else { 0 })
                .collect(),
        }
    } else {
        Mask2 {
            nx: grid.nx,
            ny: grid.ny,
            data: vec![0; grid.len()],
        }
    };
    let thickness = match m.files.thickness.as_deref().map(path_of) {
        Some(p) => {
            let map = tiffio::read_f32_map(&p, &grid, limits)?;
            let bytes = limits.read_file(&p)?;
            files["thickness"] = file_record(&p, build_dir, &bytes);
            Some(map)
        }
        None => None,
    };
    let counts = [
        unfused.counts[0] + fused.counts[0],
        unfused.counts[1] + fused.counts[1],
        unfused.counts[2] + fused.counts[2],
    ];
    Ok(Resampled {
        layer,
        unfused: unfused.map,
        fused: fused.map,
        geometry,
        provenance: json!({
            "files": files,
            "interp": params.interp,
            "max_gap_mm": params.max_edge_mm,
            "thickness_measured": thickness.is_some(),
            "spread_direction": m.spread_dir(layer).label(),
        }),
        thickness,
        counts,
    })
}

/// The files layer `layer` is read from, with what each one is.
pub fn required_files(m: &Manifest, build_dir: &Path, layer: u32) -> Vec<(PathBuf, &'static str)> {
    let f = &m.files;
    let mut v = Vec::new();
    for state in State::BOTH {
        let fused = state == State::Fused;
        match input_of(m, build_dir, layer, state) {
            Input::File(p) => v.push((
                p,
                if fused {
                    "fused surface"
                } else {
                    "unfused surface"
                },
            )),
            Input::Images { left, right } => {
                let [l, r] = if fused {
                    ["fused left image", "fused right image"]
                } else {
                    ["unfused left image", "unfused right image"]
                };
                v.push((left, l));
                v.push((right, r));
            }
        }
    }
    if f.has_images()
        && let Some(p) = m.calibration_path(build_dir)
    {
        v.push((p, "stereo calibration"));
    }
    if let Some(p) = &f.mask {
        v.push((Manifest::layer_path(build_dir, p, layer), "geometry mask"));
    } else if let Some(p) = &f.image {
        v.push((Manifest::layer_path(build_dir, p, layer), "camera image"));
    }
    if let Some(p) = &f.thickness {
        v.push((
            Manifest::layer_path(build_dir, p, layer),
            "powder thickness",
        ));
    }
    v
}

fn store_err(e: StoreError) -> IngestError {
    IngestError::Store(e)
}

/// The build's manifest, and the inclusive layer range to ingest, checked against it.
fn plan(build_dir: &Path, opts: &IngestOptions) -> Result<(Manifest, u32, u32)> {
    let manifest_path = build_dir.join("build.toml");
    let m = load_manifest(build_dir)?;
    let grid = m.grid();
    let (first, last) = opts.layers.unwrap_or((m.first_layer, m.last_layer));
    if first > last {
        return Err(IngestError::Usage(format!(
            "empty layer range {first}..{last}"
        )));
    }
    if first < m.first_layer || last > m.last_layer {
        return Err(IngestError::Usage(format!(
            "layers {first}..{last} are outside the build's {}..{} ({})",
            m.first_layer,
            m.last_layer,
            manifest_path.display()
        )));
    }
    if last - first >= opts.limits.max_layers {
        return Err(IngestError::Limits {
            path: manifest_path,
            msg: format!("{} layers asked for", last - first + 1),
        });
    }
    // The sides first: a product of two absurd sides would overflow.
    if grid.nx > opts.limits.max_side
        || grid.ny > opts.limits.max_side
        || grid.len() > opts.limits.max_samples
    {
        return Err(IngestError::Limits {
            path: manifest_path,
            msg: format!("a {} x {} grid", grid.nx, grid.ny),
        });
    }
    Ok((m, first, last))
}

/// Every file of layers `first..=last` must be there before anything is written.
fn check_inputs(m: &Manifest, build_dir: &Path, first: u32, last: u32) -> Result<()> {
    for layer in first..=last {
        for (path, role) in required_files(m, build_dir, layer) {
            if !path.is_file() {
                return Err(IngestError::MissingFile { path, layer, role });
            }
        }
    }
    Ok(())
}

/// The store header a build's manifest describes.
fn store_header(m: &Manifest) -> StoreHeader {
    let manifest_json = serde_json::to_value(m).unwrap_or(Value::Null);
    let mut calibration = serde_json::to_value(&m.calibration).unwrap_or(Value::Null);
    let z_error_um = m.calibration.z_error_um();
    calibration["z_error_um"] = json!(z_error_um);
    calibration["metric_error_um"] = json!(2.0 * z_error_um);
    calibration["metric_error_with_platform_um"] =
        json!(2.0 * z_error_um + 0.002 * m.platform_drop_um);
    StoreHeader {
        grid: m.grid(),
        layer_spacing_mm: m.layer_spacing_mm(),
        first_layer: m.first_layer,
        manifest: manifest_json,
        calibration,
    }
}

/// The store to write, under `lock`: the existing one for `--append`, otherwise a new one
/// staged beside the path (moved into place by [`Store::commit`] when the ingest is done,
/// so a failed or killed ingest leaves whatever was there before). Returns it with the
/// `overwrite` flag its commit needs.
fn open_target(m: &Manifest, opts: &IngestOptions, lock: WriteLock) -> Result<(Store, bool)> {
    let out = &opts.out;
    let overwrite = match store::presence_checked(out).map_err(store_err)? {
        Presence::Store if opts.append => {
            let s = Store::open_writer(out, lock).map_err(store_err)?;
            check_same_grid(&s, m, out)?;
            return Ok((s, false));
        }
        Presence::Store if opts.force => true,
        Presence::Store => {
            return Err(IngestError::format(
                out,
                "already exists; use --append to add layers to it or --force to replace it",
            ));
        }
        Presence::Foreign => {
            return Err(IngestError::format(
                out,
                "exists and is not a stereoct store (a file, or a directory of other files); refusing to replace it",
            ));
        }
        Presence::Unfinished => {
            eprintln!(
                "note: {} is an unfinished store creation (no zarr.json); replacing it",
                out.display()
            );
            true
        }
        Presence::Empty => true,
        Presence::Absent => false,
    };
    let s = Store::create_staged(out, store_header(m), lock, opts.levels).map_err(store_err)?;
    Ok((s, overwrite))
}

fn check_same_grid(s: &Store, m: &Manifest, out: &Path) -> Result<()> {
    let (h, grid) = (s.header(), m.grid());
    if h.grid == grid && h.first_layer == m.first_layer {
        return Ok(());
    }
    Err(IngestError::format(
        out,
        format!(
            "the store's grid ({} x {} at {} mm from {:?}, first layer {}) differs from the build's ({} x {} at {} mm from {:?}, first layer {})",
            h.grid.nx,
            h.grid.ny,
            h.grid.spacing_mm,
            h.grid.origin_mm,
            h.first_layer,
            grid.nx,
            grid.ny,
            grid.spacing_mm,
            grid.origin_mm,
            m.first_layer
        ),
    ))
}

/// The listed layers from `from` upward, contiguous, below `stop`: the layers whose
/// metrics build on a replaced layer. Past a gap, layers wait for their own re-ingest.
fn contiguous_from(store: &Store, from: u32, stop: u32) -> Vec<u32> {
    store
        .layers()
        .iter()
        .copied()
        .filter(|&l| l >= from && l < stop)
        .zip(from..)
        .take_while(|(l, expect)| l == expect)
        .map(|(l, _)| l)
        .collect()
}

/// The fused surface and height a layer builds on.
fn below_of(store: &Store, m: &Manifest, platform: &Map2, layer: u32) -> Result<Below> {
    if layer == m.first_layer {
        let grid = m.grid();
        return Ok(Below {
            fused: platform.clone(),
            height: Map2::filled(grid.nx, grid.ny, 0.0),
        });
    }
    Ok(Below {
        fused: store
            .read_map(Channel::Fused, layer - 1)
            .map_err(store_err)?,
        height: store
            .read_map(Channel::Height, layer - 1)
            .map_err(store_err)?,
    })
}

/// What one ingest run writes, in order: layers recomputed from stored surfaces before the
/// range (resuming an interrupted recompute), the range itself, then the listed layers
/// above it whose metrics build on it.
struct Work {
    first: u32,
    last: u32,
    before: Vec<u32>,
    above: Vec<u32>,
    /// The range includes layers of an interrupted re-ingest.
    resumed: bool,
}

fn plan_work(store: &Store, m: &Manifest, first: u32, last: u32) -> Result<Work> {
    let (mut first, mut last, mut resumed) = (first, last, false);
    let mut recompute_from = None;
    if let Some(r) = store.rewrite() {
        resumed = true;
        if let (Some(&a), Some(&b)) = (r.from_inputs.first(), r.from_inputs.last()) {
            first = first.min(a);
            last = last.max(b);
        }
        recompute_from = r.layers.first().copied();
        eprintln!(
            "note: resuming the interrupted rewrite of {} ({})",
            r.describe(),
            r.command
        );
    }
    if last > m.last_layer {
        return Err(IngestError::Usage(format!(
            "the store's interrupted re-ingest covers layers up to {last}, beyond the build's last layer {}",
            m.last_layer
        )));
    }
    let before = match recompute_from {
        Some(from) if from < first => contiguous_from(store, from, first),
        _ => Vec::new(),
    };
    let above = contiguous_from(store, last + 1, u32::MAX);
    Ok(Work {
        first,
        last,
        before,
        above,
        resumed,
    })
}

/// Ingests `build_dir` (which holds `build.toml`) into the store `opts.out`.
/// `tick` is called once a layer.
pub fn ingest(
    build_dir: &Path,
    opts: &IngestOptions,
    tick: &(dyn Fn() + Sync),
) -> Result<IngestSummary> {
    let (m, first, last) = plan(build_dir, opts)?;
    let lock = take_lock(&opts.out, "ingest")?;
    let (mut store, overwrite) = open_target(&m, opts, lock)?;
    let summary = ingest_into(&mut store, &m, build_dir, (first, last), opts, tick, None)?;
    store.commit(overwrite).map_err(store_err)?;
    Ok(summary)
}

/// The build's manifest, with the path it was read from.
pub fn load_manifest(build_dir: &Path) -> Result<Manifest> {
    let manifest_path = build_dir.join("build.toml");
    if !manifest_path.exists() {
        return Err(IngestError::format(
            &manifest_path,
            "no build manifest here (a build directory holds build.toml; see README)",
        ));
    }
    Manifest::load(&manifest_path)
}

/// The writer lock of `store`, noting a stale one taken over.
pub fn take_lock(store: &Path, command: &str) -> Result<WriteLock> {
    let lock = store::lock::acquire(store, command).map_err(store_err)?;
    if let Some(stale) = &lock.took_over {
        eprintln!(
            "note: {}: took over a stale lock of {stale}, whose writer is gone",
            store.display()
        );
    }
    Ok(lock)
}

/// Opens the store at `path` for appending under `lock`, or creates an empty one for the
/// build `m` (moved into place at once) when there is none. What a killed creation left is
/// replaced; anything that is not a store is refused.
pub fn open_or_create(path: &Path, m: &Manifest, lock: WriteLock) -> Result<Store> {
    let mut opts = IngestOptions::new(path);
    opts.append = true;
    let (mut store, overwrite) = open_target(m, &opts, lock)?;
    store.commit(overwrite).map_err(store_err)?;
    Ok(store)
}

/// A layer read from its files and resampled onto the grid, not yet stored: `watch` reads
/// a layer while its files settle and stores it with [`ingest_into`] once they have.
pub struct Prepared {
    read: Resampled,
}

impl Prepared {
    pub fn layer(&self) -> u32 {
        self.read.layer
    }
}

/// Reads layer `layer` of the build `m` as [`ingest_into`] would with `opts`.
pub fn prepare_layer(
    m: &Manifest,
    build_dir: &Path,
    layer: u32,
    opts: &IngestOptions,
) -> Result<Prepared> {
    let stereo = stereo_of(m, build_dir, opts)?;
    let params = resample_params(m, opts);
    let read = read_layer(m, build_dir, layer, &stereo, &params, &opts.limits)?;
    Ok(Prepared { read })
}

fn stereo_of<'a>(m: &Manifest, build_dir: &Path, opts: &'a IngestOptions) -> Result<Stereo<'a>> {
    let pair = match m.calibration_path(build_dir) {
        Some(p) if m.files.has_images() => Some(
            stereoct_stereo::calib_file::read_calibration(&p).map_err(|e| stereo_err(e, &p, &p))?,
        ),
        _ => None,
    };
    if opts.waves.is_some() && m.files.has_images() && m.correlate_params().informed.is_some() {
        return Err(IngestError::Usage(
            "[correlation.informed] subsets are matched on the CPU only: ingest this build without --backend gpu".into(),
        ));
    }
    let [x0, x1, y0, y1] = m.grid().node_bounds_mm();
    Ok(Stereo {
        cameras: pair
            .as_ref()
            .map(|p| CameraGeometry::of(p, [(x0 + x1) / 2.0, (y0 + y1) / 2.0])),
        pair,
        params: m.correlate_params(),
        mask: match m.correlation_mask_path(build_dir) {
            Some(p) if m.files.has_images() => {
                let img = GrayImage::read_any(&p).map_err(|e| stereo_err(e, &p, &p))?;
                Some((p, img))
            }
            _ => None,
        },
        manifest_path: build_dir.join("build.toml"),
        keep_points: opts.keep_points.as_deref(),
        waves: opts.waves,
    })
}

fn resample_params(m: &Manifest, opts: &IngestOptions) -> ResampleParams {
    ResampleParams {
        interp: opts.interp,
        max_edge_mm: opts.max_gap_mm.unwrap_or(4.0 * m.grid().spacing_mm),
    }
}

/// Ingests layers `range` (inclusive) of the build `m` in `build_dir` into `store`, which
/// the caller holds open for writing: replaced layers are marked for rewrite first, the
/// layers above them are recomputed after, and an interrupted rewrite is resumed. A
/// `prepared` layer in the range is stored as it was read instead of being read again.
pub fn ingest_into(
    store: &mut Store,
    m: &Manifest,
    build_dir: &Path,
    range: (u32, u32),
    opts: &IngestOptions,
    tick: &(dyn Fn() + Sync),
    mut prepared: Option<Prepared>,
) -> Result<IngestSummary> {
    let grid = m.grid();
    let work = plan_work(store, m, range.0, range.1)?;
    let (first, last) = (work.first, work.last);
    check_inputs(m, build_dir, first, last)?;
    let platform = match &m.files.platform {
        Some(p) => tiffio::read_f32_map(&build_dir.join(p), &grid, &opts.limits)?,
        None => Map2::filled(grid.nx, grid.ny, 0.0),
    };
    let stereo = stereo_of(m, build_dir, opts)?;
    let start = work.before.first().copied().unwrap_or(first);
    check_below(store, m, start, opts.append)?;
    begin_rewrite(store, &work)?;

    let params = resample_params(m, opts);
    let drop_mm = m.platform_drop_um / 1000.0;
    let mut summary = IngestSummary {
        store: store.path().to_path_buf(),
        layers_written: Vec::new(),
        layers_recomputed: Vec::new(),
        resumed: work.resumed,
        points_read: 0,
        points_uncorrelated: 0,
        points_outside_region: 0,
    };
    let mut below = below_of(store, m, &platform, start)?;
    recompute(store, &work.before, drop_mm, &mut below, &mut summary)?;
    let layers: Vec<u32> = (first..=last).collect();
    for batch in layers.chunks(opts.batch.max(1)) {
        // Collect every result before looking at errors: rayon's short-circuiting collect
        // reports whichever failure finishes first, and the error must not depend on timing.
        let is_prepared = |layer: u32| prepared.as_ref().is_some_and(|p| p.read.layer == layer);
        let read: Vec<Option<Result<Resampled>>> = batch
            .par_iter()
            .map(|&layer| {
                (!is_prepared(layer))
                    .then(|| read_layer(m, build_dir, layer, &stereo, &params, &opts.limits))
            })
            .collect();
        let read: Vec<Resampled> = read
            .into_iter()
            .map(|r| r.unwrap_or_else(|| Ok(prepared.take().expect("prepared layer").read)))
            .collect::<Result<_>>()?;
        for r in read {
            below = write_measured(store, r, &below, drop_mm, &mut summary)?;
            tick();
        }
    }
    recompute(store, &work.above, drop_mm, &mut below, &mut summary)?;
    store.end_rewrite().map_err(store_err)?;
    Ok(summary)
}

/// A layer's metrics need the layer below in the store (or written first in this run).
fn check_below(store: &Store, m: &Manifest, start: u32, append: bool) -> Result<()> {
    if start == m.first_layer || store.layers().contains(&(start - 1)) {
        return Ok(());
    }
    let hint = if append {
        format!("ingest layer {} first", start - 1)
    } else {
        format!(
            "ingest from layer {}, or --append to a store that has it",
            m.first_layer
        )
    };
    Err(IngestError::Usage(format!(
        "layer {start} needs layer {} in the store (thickness and height build on the layer below); {hint}",
        start - 1
    )))
}

/// Marks the layers `work` replaces or recomputes in the store's root before any is
/// written, so an interrupted run is reported and resumed.
fn begin_rewrite(store: &mut Store, work: &Work) -> Result<()> {
    let replaced: Vec<u32> = store
        .layers()
        .iter()
        .copied()
        .filter(|l| (work.first..=work.last).contains(l))
        .collect();
    let mut rewritten: Vec<u32> = work.before.clone();
    rewritten.extend(&replaced);
    rewritten.extend(&work.above);
    if rewritten.is_empty() {
        return Ok(());
    }
    store
        .begin_rewrite(Rewrite {
            layers: rewritten,
            from_inputs: replaced,
            command: format!("ingest --layers {}..{}", work.first, work.last),
        })
        .map_err(store_err)
}

/// Computes the metrics of a layer read from its inputs on `below`, and writes it.
/// Returns what the next layer builds on.
fn write_measured(
    store: &mut Store,
    r: Resampled,
    below: &Below,
    drop_mm: f64,
    summary: &mut IngestSummary,
) -> Result<Below> {
    let met = metrics::compute(&r.unfused, &r.fused, below, drop_mm, r.thickness.as_ref());
    let data = LayerData {
        layer: r.layer,
        unfused: r.unfused,
        fused: r.fused,
        thickness: met.thickness,
        densification: met.densification,
        fused_thickness: met.fused_thickness,
        height: met.height,
        geometry: r.geometry,
    };
    store.write_layer(&data, r.provenance).map_err(store_err)?;
    summary.layers_written.push(r.layer);
    summary.points_read += r.counts[0];
    summary.points_uncorrelated += r.counts[1];
    summary.points_outside_region += r.counts[2];
    Ok(Below {
        fused: data.fused,
        height: data.height,
    })
}

/// Recomputes the metrics of stored `layers` (ascending, contiguous, the first one on
/// `below`) from their stored surfaces, after a layer they build on was replaced.
fn recompute(
    store: &mut Store,
    layers: &[u32],
    drop_mm: f64,
    below: &mut Below,
    summary: &mut IngestSummary,
) -> Result<()> {
    for &layer in layers {
        let stored = store.read_layer(layer).map_err(store_err)?;
        let provenance = store
            .record(layer)
            .map(|r| r.provenance.clone())
            .unwrap_or(Value::Null);
        let measured = provenance["thickness_measured"].as_bool() == Some(true);
        let stored_t = measured.then_some(&stored.thickness);
        let met = metrics::compute(&stored.unfused, &stored.fused, below, drop_mm, stored_t);
        let data = LayerData {
            thickness: met.thickness,
            densification: met.densification,
            fused_thickness: met.fused_thickness,
            height: met.height,
            ..stored
        };
        store.write_layer(&data, provenance).map_err(store_err)?;
        summary.layers_recomputed.push(layer);
        *below = Below {
            fused: data.fused,
            height: data.height,
        };
    }
    Ok(())
}
