//! `stereoct correlate`: one stereo image pair and its calibration to a Vic-3D-style point
//! cloud that `ingest` reads.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use stereoct_engine::correlate_gpu::GpuWaves;
use stereoct_stereo::StereoError;
use stereoct_stereo::calib_file::read_calibration;
use stereoct_stereo::correlate::{
    CorrelateParams, Informed, WaveSolverFactory, correlate_with, write_vic3d_csv,
};
use stereoct_stereo::image::GrayImage;

use crate::{CmdResult, Failure};

#[derive(clap::Args, Debug)]
pub struct CorrelateArgs {
    /// Calibration: stereoct TOML, Vic-3D cal.xml or OpenCV stereo YAML
    #[arg(long, value_name = "CAL")]
    calibration: PathBuf,
    /// Left image (8- or 16-bit grey TIFF or PNG)
    #[arg(long, value_name = "L.tif")]
    left: PathBuf,
    /// Right image, the same size
    #[arg(long, value_name = "R.tif")]
    right: PathBuf,
    /// Output CSV: "x","y","X","Y","Z","sigma","q","r"; failed points have sigma -1
    #[arg(long, value_name = "POINTS.csv")]
    out: PathBuf,
    /// Subset side in pixels (odd); with --informed the largest
    #[arg(long, default_value_t = 29)]
    subset: usize,
    /// Feature-informed subsets: each point's side the smallest (from --min-subset up to
    /// --subset) whose predicted matching noise meets --target-sigma, and subsets that
    /// would cross a region boundary (fused metal against powder) clipped to their own
    /// side of it
    #[arg(long)]
    informed: bool,
    /// Smallest subset side with --informed, pixels (odd)
    #[arg(long, value_name = "PX", requires = "informed")]
    min_subset: Option<usize>,
    /// Predicted matching noise an informed subset must reach, pixels (1 sigma)
    #[arg(long, value_name = "PX", requires = "informed")]
    target_sigma: Option<f64>,
    /// Regions for --informed: an image the left image's size whose non-zero pixels are
    /// one region (the parts) and the rest the other; without it the regions come from
    /// the left image's brightness
    #[arg(long, value_name = "R.png", requires = "informed")]
    regions: Option<PathBuf>,
    /// Control point spacing in pixels
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    step: u32,
    /// Control points only inside this left-image rectangle (pixels, inclusive)
    #[arg(long, value_name = "X0,Y0,X1,Y1", value_parser = parse_roi)]
    roi: Option<[usize; 4]>,
    /// Control points only where this image (the left image's size; PNG or TIFF) is
    /// non-zero: the area of interest
    #[arg(long, value_name = "M.png")]
    mask: Option<PathBuf>,
    /// Match every point back from the right image and fail those that land more than PX
    /// from where they started (doubles the work)
    #[arg(long, value_name = "PX")]
    lr_check: Option<f64>,
    /// Where the propagation waves are matched: `cpu` (the reference) or `gpu` (wgpu, one
    /// workgroup a point; the seeds stay on the CPU; fixed subsets only)
    #[arg(long, value_enum, default_value_t = CorrelateBackend::Cpu)]
    backend: CorrelateBackend,
    /// Print the summary as JSON
    #[arg(long)]
    json: bool,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CorrelateBackend {
    Cpu,
    Gpu,
}

fn parse_roi(s: &str) -> Result<[usize; 4], String> {
    let v: Vec<usize> = s
        .split(',')
        .map(|t| t.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("expected four pixel numbers X0,Y0,X1,Y1, got {s:?}"))?;
    match v[..] {
        [x0, y0, x1, y1] if x0 <= x1 && y0 <= y1 => Ok([x0, y0, x1, y1]),
        [_, _, _, _] => Err(format!("X0 <= X1 and Y0 <= Y1 are required, got {s:?}")),
        _ => Err(format!("expected four numbers X0,Y0,X1,Y1, got {s:?}")),
    }
}

#[derive(serde::Serialize)]
struct Summary {
    out: PathBuf,
    points: usize,
    matched: usize,
    failed: usize,
    lattice: [usize; 2],
    masked: usize,
    lr_rejected: usize,
    seeds: usize,
    median_sigma_px: f64,
    subset_px: usize,
    /// Smallest, median and largest subset side of the matched points.
    subset_px_used: [usize; 3],
    /// Matched points whose subset was clipped to its region.
    clipped: usize,
    step_px: usize,
    backend: CorrelateBackend,
    seconds: f64,
}

pub fn run_correlate(a: &CorrelateArgs) -> CmdResult {
    let usage = |e: StereoError| -> Failure {
        if e.is_usage() {
            Failure::Usage(e.to_string())
        } else {
            Failure::Runtime(e.into())
        }
    };
    let prm = CorrelateParams {
        subset_px: a.subset,
        step_px: a.step as usize,
        roi: a.roi,
        lr_check_px: a.lr_check,
        informed: a.informed.then(|| {
            let d = Informed::default();
            Informed {
                min_px: a.min_subset.unwrap_or(d.min_px.min(a.subset)),
                target_sigma_px: a.target_sigma.unwrap_or(d.target_sigma_px),
            }
        }),
        ..CorrelateParams::default()
    };
    let start = Instant::now();
    let pair = read_calibration(&a.calibration).map_err(usage)?;
    let left = GrayImage::read(&a.left).map_err(usage)?;
    let right = GrayImage::read(&a.right).map_err(usage)?;
    let mask = a
        .mask
        .as_deref()
        .map(GrayImage::read_any)
        .transpose()
        .map_err(usage)?;
    let regions = a
        .regions
        .as_deref()
        .map(GrayImage::read_any)
        .transpose()
        .map_err(usage)?;
    let solver =
        (a.backend == CorrelateBackend::Gpu).then_some(&GpuWaves as &dyn WaveSolverFactory);
    let c = match correlate_with(
        &pair,
        &left,
        &right,
        &prm,
        mask.as_ref(),
        regions.as_ref(),
        solver,
    ) {
        Ok(c) => c,
        Err(e) if e.is_usage() => return Err(Failure::Usage(e.to_string())),
        Err(e) => {
            let masked = a
                .mask
                .as_ref()
                .map(|m| format!(" inside the mask {}", m.display()))
                .unwrap_or_default();
            let regions = a
                .regions
                .as_ref()
                .map(|m| format!(" and the regions {}", m.display()))
                .unwrap_or_default();
            return Err(Failure::Runtime(anyhow::Error::new(e).context(format!(
                "correlating {} and {} with {}{masked}{regions}",
                a.left.display(),
                a.right.display(),
                a.calibration.display()
            ))));
        }
    };
    // Written beside the destination and renamed into place: a failed write leaves no
    // truncated CSV for an ingest to read.
    let dir = a
        .out
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    let out_err = || format!("{}", a.out.display());
    let tmp = tempfile::Builder::new()
        .prefix(".correlate-")
        .tempfile_in(dir)
        .with_context(out_err)?;
    let mut w = std::io::BufWriter::new(tmp);
    write_vic3d_csv(&mut w, &c.points)
        .and_then(|()| w.flush())
        .with_context(out_err)?;
    let tmp = w
        .into_inner()
        .map_err(|e| e.into_error())
        .with_context(out_err)?;
    tmp.persist(&a.out)
        .map_err(|e| e.error)
        .with_context(out_err)?;
    let s = Summary {
        out: a.out.clone(),
        points: c.points.len(),
        matched: c.matched,
        failed: c.failed,
        lattice: c.lattice,
        masked: c.masked,
        lr_rejected: c.lr_rejected,
        seeds: c.seeds,
        median_sigma_px: c.median_sigma_px,
        subset_px: prm.subset_px,
        subset_px_used: c.subset_px,
        clipped: c.clipped,
        step_px: prm.step_px,
        backend: a.backend,
        seconds: start.elapsed().as_secs_f64(),
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!(
            "wrote {} points to {} ({} matched, {} failed with sigma -1; median sigma {:.4} px; {:.2} s)",
            s.points,
            s.out.display(),
            s.matched,
            s.failed,
            s.median_sigma_px,
            s.seconds
        );
        if a.informed {
            let [lo, med, hi] = s.subset_px_used;
            println!(
                "informed subsets: {lo} / {med} / {hi} px (smallest / median / largest), {} clipped to their region",
                s.clipped
            );
        }
    }
    Ok(())
}
