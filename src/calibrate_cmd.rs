//! `stereoct calibrate`: stereo pairs of a planar target (`*_0.tif` left, `*_1.tif` right)
//! to a stereo calibration, with its quality report.

use std::path::{Path, PathBuf};

use anyhow::{Context, anyhow};
use rayon::prelude::*;
use stereoct_ingest::uncertainty::{DEFAULT_INTERPOLATION_ERROR_PX, StereoSetup};
use stereoct_stereo::calib_file::{to_toml, to_vic3d_xml};
use stereoct_stereo::calibrate::{
    CalibrateOptions, Calibration, PlatformFit, ViewFeatures, calibrate, level_on_platform,
};
use stereoct_stereo::correlate::CorrelateParams;
use stereoct_stereo::detect::detect;
use stereoct_stereo::image::GrayImage;
use stereoct_stereo::target::TargetSpec;
use stereoct_stereo::target_set::{TargetSetParams, synth_target_set, write_target_set};

use crate::{CmdResult, Failure};

#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    /// Directory of stereo target images: NAME_0.tif (left) and NAME_1.tif (right)
    images_dir: PathBuf,
    /// Target file (TOML: kind, rows, cols, pitch_mm, dots and markers)
    #[arg(long, value_name = "TARGET.toml")]
    target: PathBuf,
    /// Output calibration: .toml (stereoct) or .xml (Vic-3D cal.xml, no tangential terms)
    #[arg(long, value_name = "CAL.toml")]
    out: PathBuf,
    /// Left image of the bare platform (its right NAME_1.tif beside it): the world gets
    /// Z = 0 on the platform's plane, X along the first pose's target X laid onto it
    #[arg(long, value_name = "NAME_0.tif")]
    platform: Option<PathBuf>,
    /// Hold the radial k3 at 0 (a narrow field cannot measure it)
    #[arg(long)]
    fix_k3: bool,
    /// Print the report as JSON
    #[arg(long)]
    json: bool,
}

/// Output format from the extension.
#[derive(Clone, Copy, PartialEq, Eq)]
enum OutFormat {
    Toml,
    Vic3dXml,
}

fn out_format(path: &Path) -> Result<OutFormat, Failure> {
    match path.extension().and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("toml") => Ok(OutFormat::Toml),
        Some(e) if e.eq_ignore_ascii_case("xml") => Ok(OutFormat::Vic3dXml),
        _ => Err(Failure::Usage(format!(
            "--out {}: the calibration is written as .toml (stereoct) or .xml (Vic-3D)",
            path.display()
        ))),
    }
}

/// The `NAME_0.tif` / `NAME_1.tif` pairs of a directory, by name.
fn image_pairs(dir: &Path) -> anyhow::Result<Vec<(String, PathBuf, PathBuf)>> {
    let entries = std::fs::read_dir(dir).with_context(|| format!("{}", dir.display()))?;
    let mut pairs = Vec::new();
    for e in entries {
        let e = e.with_context(|| format!("{}", dir.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let Some((stem, ext)) = name.rsplit_once('.') else {
            continue;
        };
        if !(ext.eq_ignore_ascii_case("tif") || ext.eq_ignore_ascii_case("tiff")) {
            continue;
        }
        let Some(base) = stem.strip_suffix("_0") else {
            continue;
        };
        let right = ["tif", "tiff", "TIF", "TIFF"]
            .iter()
            .map(|x| dir.join(format!("{base}_1.{x}")))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                anyhow!(
                    "{}: no right image {base}_1.tif beside it",
                    e.path().display()
                )
            })?;
        pairs.push((base.to_string(), e.path(), right));
    }
    pairs.sort();
    if pairs.is_empty() {
        return Err(anyhow!(
            "{}: no stereo image pairs (NAME_0.tif left, NAME_1.tif right)",
            dir.display()
        ));
    }
    Ok(pairs)
}

/// The platform pair from its left image's name.
fn platform_pair(left: &Path) -> Result<(PathBuf, PathBuf), Failure> {
    let name = left.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let right = name
        .rsplit_once('.')
        .and_then(|(stem, ext)| Some(format!("{}_1.{ext}", stem.strip_suffix("_0")?)))
        .ok_or_else(|| {
            Failure::Usage(format!(
                "--platform {}: takes the left image of the pair, NAME_0.tif",
                left.display()
            ))
        })?;
    Ok((left.to_path_buf(), left.with_file_name(right)))
}

/// Correlates the bare platform with the new calibration and levels the world on it.
fn platform_levelling(
    cal: &Calibration,
    left: &Path,
    right: &Path,
) -> anyhow::Result<(stereoct_stereo::camera::StereoPair, PlatformFit)> {
    let l = GrayImage::read(left)?;
    let r = GrayImage::read(right)?;
    let size = cal.pair.image_size.unwrap_or([0, 0]);
    for (img, p) in [(&l, left), (&r, right)] {
        if [img.width as u32, img.height as u32] != size {
            return Err(anyhow!(
                "{}: {} x {} px, but the target images are {} x {} px",
                p.display(),
                img.width,
                img.height,
                size[0],
                size[1]
            ));
        }
    }
    level_on_platform(&cal.pair, &l, &r, &CorrelateParams::default())
        .with_context(|| format!("levelling on the platform {}", left.display()))
}

/// One pose's detections, and why a camera's were rejected.
struct Detected {
    view: ViewFeatures,
    skipped: Vec<(PathBuf, String)>,
}

/// Reads and checks the pair, then finds the target in both images.
fn detect_pair(
    spec: &TargetSpec,
    (name, left, right): &(String, PathBuf, PathBuf),
) -> anyhow::Result<(Detected, [u32; 2])> {
    let l = GrayImage::read(left)?;
    let r = GrayImage::read(right)?;
    if (l.width, l.height) != (r.width, r.height) {
        return Err(anyhow!(
            "{}: the right image is {} x {} px, the left {} is {} x {} px",
            right.display(),
            r.width,
            r.height,
            left.display(),
            l.width,
            l.height
        ));
    }
    let mut skipped = Vec::new();
    let cameras = [(&l, left), (&r, right)].map(|(img, path)| match detect(img, spec) {
        Ok(f) => Some(f),
        Err(why) => {
            skipped.push((path.clone(), why));
            None
        }
    });
    Ok((
        Detected {
            view: ViewFeatures {
                name: name.clone(),
                cameras,
            },
            skipped,
        },
        [l.width as u32, l.height as u32],
    ))
}

#[derive(serde::Serialize)]
struct Report<'a> {
    out: &'a Path,
    pairs: usize,
    poses_used: usize,
    skipped: Vec<Skipped>,
    reprojection_error_px: f64,
    views: &'a [stereoct_stereo::calibrate::ViewResult],
    baseline_mm: f64,
    camera_angle_deg: f64,
    working_distance_mm: f64,
    focal_length_px: [f64; 2],
    coverage: [f64; 2],
    z_uncertainty_um: f64,
    interpolation_error_px: f64,
    warnings: Vec<String>,
    /// The platform plane the world was levelled on (`--platform`).
    #[serde(skip_serializing_if = "Option::is_none")]
    platform: Option<PlatformFit>,
}

#[derive(serde::Serialize)]
pub struct Skipped {
    pub image: PathBuf,
    pub reason: String,
}

/// Writes `text` beside `out` and renames it into place, so a failure leaves no partial
/// calibration.
pub(crate) fn write_atomically(out: &Path, text: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let dir = out
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let ctx = || format!("{}", out.display());
    let mut tmp = tempfile::Builder::new()
        .prefix(".calibrate-")
        .tempfile_in(dir)
        .with_context(ctx)?;
    tmp.write_all(text.as_bytes()).with_context(ctx)?;
    tmp.persist(out).map_err(|e| e.error).with_context(ctx)?;
    Ok(())
}

/// A calibration from a directory of target images, and what was left out.
pub struct Calibrated {
    pub cal: Calibration,
    /// Stereo pairs found.
    pub pairs: usize,
    /// Images where the target was not found (also reported on stderr).
    pub skipped: Vec<Skipped>,
}

/// Finds the target `spec` in every `NAME_0.tif` / `NAME_1.tif` pair of `dir` (but
/// `exclude`, the left image of a pair that shows no target) and calibrates the pair.
pub fn calibrate_dir(
    dir: &Path,
    spec: &TargetSpec,
    exclude: Option<&Path>,
    opts: &CalibrateOptions,
) -> Result<Calibrated, Failure> {
    let mut pairs = image_pairs(dir)?;
    if let Some(l) = exclude {
        let same = |p: &Path| p.canonicalize().ok() == l.canonicalize().ok();
        pairs.retain(|(_, left, _)| !same(left));
    }
    if pairs.is_empty() {
        return Err(Failure::Runtime(anyhow!(
            "{}: no stereo image pairs of the target",
            dir.display()
        )));
    }
    let detected: Vec<(Detected, [u32; 2])> = pairs
        .par_iter()
        .map(|p| detect_pair(spec, p))
        .collect::<anyhow::Result<_>>()?;
    let size = detected[0].1;
    if let Some((i, (_, s))) = detected.iter().enumerate().find(|(_, d)| d.1 != size) {
        return Err(Failure::Runtime(anyhow!(
            "{}: {} x {} px, but {} is {} x {} px",
            pairs[i].1.display(),
            s[0],
            s[1],
            pairs[0].1.display(),
            size[0],
            size[1]
        )));
    }
    let skipped: Vec<Skipped> = detected
        .iter()
        .flat_map(|(d, _)| &d.skipped)
        .map(|(p, why)| Skipped {
            image: p.clone(),
            reason: format!("target not found: {why}"),
        })
        .collect();
    for s in &skipped {
        eprintln!("skipped {}: {}", s.image.display(), s.reason);
    }
    let views: Vec<ViewFeatures> = detected.into_iter().map(|(d, _)| d.view).collect();
    let cal = calibrate(&views, size, opts).map_err(|e| {
        Failure::Runtime(anyhow!(
            "{}: {e} ({} of {} images skipped: see above)",
            dir.display(),
            skipped.len(),
            2 * pairs.len()
        ))
    })?;
    Ok(Calibrated {
        cal,
        pairs: pairs.len(),
        skipped,
    })
}

/// The pointwise z uncertainty `calibrate` predicts for `cal` (its working distance,
/// baseline, mean focal length and reprojection error; the default interpolation error).
pub fn predicted_z_error_um(cal: &Calibration) -> f64 {
    let [l, r] = &cal.pair.cameras;
    let focal = [l, r].map(|c| (c.intrinsics.fx + c.intrinsics.fy) / 2.0);
    StereoSetup {
        working_distance_mm: cal.working_distance_mm,
        baseline_mm: cal.pair.baseline_mm(),
        focal_length_px: (focal[0] + focal[1]) / 2.0,
        reprojection_error_px: cal.rms_px,
        interpolation_error_px: DEFAULT_INTERPOLATION_ERROR_PX,
    }
    .z_error_um()
}

pub fn run_calibrate(a: &CalibrateArgs) -> CmdResult {
    let format = out_format(&a.out)?;
    let spec = TargetSpec::read(&a.target)?;
    let platform = a.platform.as_deref().map(platform_pair).transpose()?;
    let opts = CalibrateOptions {
        fix_tangential: format == OutFormat::Vic3dXml,
        fix_k3: a.fix_k3,
    };
    // The platform's pair may sit among the target images; it shows no target.
    let exclude = platform.as_ref().map(|(l, _)| l.as_path());
    let Calibrated {
        mut cal,
        pairs,
        skipped,
    } = calibrate_dir(&a.images_dir, &spec, exclude, &opts)?;
    let levelled = match &platform {
        Some((l, r)) => {
            let (pair, fit) = platform_levelling(&cal, l, r)?;
            cal.pair = pair;
            Some(fit)
        }
        None => None,
    };
    let text = match format {
        OutFormat::Toml => to_toml(&cal.pair),
        OutFormat::Vic3dXml => to_vic3d_xml(&cal.pair)?,
    };
    write_atomically(&a.out, &text)?;
    let mut report = report(a, &cal, pairs, skipped);
    report.platform = levelled;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_report(&report);
    }
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }
    Ok(())
}

fn report<'a>(
    a: &'a CalibrateArgs,
    cal: &'a Calibration,
    pairs: usize,
    skipped: Vec<Skipped>,
) -> Report<'a> {
    let [l, r] = &cal.pair.cameras;
    let focal = [l, r].map(|c| (c.intrinsics.fx + c.intrinsics.fy) / 2.0);
    Report {
        out: &a.out,
        pairs,
        poses_used: cal.stereo_views,
        skipped,
        reprojection_error_px: cal.rms_px,
        views: &cal.views,
        baseline_mm: cal.pair.baseline_mm(),
        camera_angle_deg: cal.camera_angle_deg(),
        working_distance_mm: cal.working_distance_mm,
        focal_length_px: focal,
        coverage: cal.coverage,
        z_uncertainty_um: predicted_z_error_um(cal),
        interpolation_error_px: DEFAULT_INTERPOLATION_ERROR_PX,
        warnings: cal.warnings(),
        platform: None,
    }
}

fn print_report(r: &Report) {
    println!(
        "{:<24} {:>14} {:>14}",
        "pose", "left px (pts)", "right px (pts)"
    );
    let cell = |v: Option<f64>, n: usize| match v {
        Some(e) => format!("{e:>8.4} ({n:>3})"),
        None => format!("{:>14}", "-"),
    };
    for v in r.views {
        println!(
            "{:<24} {} {}",
            v.name,
            cell(v.rms_px[0], v.points[0]),
            cell(v.rms_px[1], v.points[1])
        );
    }
    println!(
        "reprojection error {:.4} px over {} poses ({} pairs, {} images skipped)",
        r.reprojection_error_px,
        r.poses_used,
        r.pairs,
        r.skipped.len()
    );
    println!(
        "baseline {:.2} mm, angle between the cameras {:.2} deg, working distance {:.1} mm, focal length {:.1} / {:.1} px",
        r.baseline_mm,
        r.camera_angle_deg,
        r.working_distance_mm,
        r.focal_length_px[0],
        r.focal_length_px[1]
    );
    println!(
        "predicted z uncertainty +-{:.2} um (with {} px interpolation error); target coverage {:.0}% / {:.0}% of the fields",
        r.z_uncertainty_um,
        r.interpolation_error_px,
        100.0 * r.coverage[0],
        100.0 * r.coverage[1]
    );
    if let Some(p) = &r.platform {
        println!(
            "world levelled on the platform: {} points, {:.2} um rms off the plane, tilted {:.3} deg from the target's first pose",
            p.points, p.rms_um, p.tilt_deg
        );
    }
    println!("wrote {}", r.out.display());
}

/// The targets `synth --stereo-target` renders.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum TargetArg {
    DotGrid,
    /// The dot grid with hollow markers (rings) instead of larger dots.
    HollowDots,
    Checkerboard,
}

#[derive(serde::Serialize)]
struct SynthTargetSummary<'a> {
    dir: &'a Path,
    poses: usize,
    image_size: [usize; 2],
    target: &'a str,
    truth: PathBuf,
}

/// `stereoct synth --out DIR --stereo-target KIND`: the synthetic target set at the
/// dissertation's geometry on a 640 x 480 sensor, with its true calibration.
pub fn run_synth_target(dir: &Path, kind: TargetArg, seed: u64, json: bool) -> CmdResult {
    let (spec, name) = match kind {
        TargetArg::DotGrid => (TargetSpec::standard_dot_grid(), "dot-grid"),
        TargetArg::HollowDots => (
            TargetSpec::standard_hollow_dot_grid(),
            "dot-grid with hollow markers",
        ),
        TargetArg::Checkerboard => (TargetSpec::standard_checkerboard(), "checkerboard"),
    };
    let mut p = TargetSetParams::standard(spec.clone());
    p.seed = seed;
    let set = synth_target_set(&p)?;
    write_target_set(dir, &set, &spec, p.render.bits)?;
    let s = SynthTargetSummary {
        dir,
        poses: p.views,
        image_size: p.size,
        target: name,
        truth: dir.join("truth.toml"),
    };
    if json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!(
            "wrote {} stereo pairs of a {name} target ({} x {} px) to {}, with target.toml and the true calibration truth.toml",
            s.poses,
            s.image_size[0],
            s.image_size[1],
            dir.display()
        );
    }
    Ok(())
}
