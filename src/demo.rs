//! `stereoct demo`: the main job on the built-in sample, from point clouds or (`--stereo`)
//! from camera images.

use std::path::{Path, PathBuf};
use std::time::Instant;

use stereoct_ingest::Manifest;
use stereoct_ingest::matching::{CameraGeometry, LayerMatching};
use stereoct_ingest::pipeline::{self, IngestOptions};
use stereoct_ingest::synth::stereo::{StereoParams, synth_stereo};
use stereoct_ingest::synth::{self, SynthParams};
use stereoct_stereo::calib_file::{read_calibration, to_toml};
use stereoct_stereo::calibrate::CalibrateOptions;
use stereoct_stereo::camera::StereoPair;
use stereoct_stereo::target::TargetSpec;

use stereoct_engine::export::{self, ExportOptions, Format};
use stereoct_engine::render::{Marcher, Preset, RenderSpec};
use stereoct_engine::report::{self, ReportOptions};
use stereoct_ingest::store::Channel;

use crate::{CmdResult, Failure, calibrate_cmd, ingest_cmd, progress, render_cmd};

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Output directory: build/ (the synthetic build), build.zarr (the store), info.json
    #[arg(long)]
    out: PathBuf,
    /// Number of layers of the sample build (default 20; 2 with --stereo)
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=2000))]
    layers: Option<u32>,
    /// From camera images: synthesise the build as stereo image pairs with a calibration
    /// target set, calibrate from the target images, ingest the build from its images
    #[arg(long)]
    stereo: bool,
}

/// The sensor of `demo --stereo`: the middle 34 x 25 mm of the sample's region, at the
/// dissertation's 53 um a pixel, so a layer takes seconds.
const STEREO_SIZE: [usize; 2] = [640, 480];

pub fn run(args: &DemoArgs) -> CmdResult {
    let store_path = if args.stereo {
        stereo_build(&args.out, args.layers.unwrap_or(2))?
    } else {
        point_cloud_build(&args.out, args.layers.unwrap_or(20))?
    };
    finish(&args.out, &store_path)
}

/// The sample build as Vic-3D point clouds, synthesised and ingested.
fn point_cloud_build(out: &Path, layers: u32) -> Result<PathBuf, Failure> {
    let build = out.join("build");
    let params = SynthParams {
        layers,
        ..SynthParams::default()
    };
    let bar = progress(params.layers as u64, "synth");
    let summary = synth::synth(&build, &params, &|| bar.inc(1))?;
    bar.finish_and_clear();
    println!(
        "synth:  {} layers, {} points a surface -> {}",
        summary.layers,
        summary.points_per_surface,
        build.display()
    );
    ingest(&build, &out.join("build.zarr"), layers)
}

/// Ingests `build` into `store_path`, replacing the demo's own store.
fn ingest(build: &Path, store_path: &Path, layers: u32) -> Result<PathBuf, Failure> {
    let mut opts = IngestOptions::new(store_path);
    // The demo owns its output folder, so a rerun replaces its own store.
    opts.force = true;
    let bar = progress(layers as u64, "ingest");
    let t0 = Instant::now();
    let ing = pipeline::ingest(build, &opts, &|| bar.inc(1))?;
    bar.finish_and_clear();
    println!(
        "ingest: {} layers in {:.1} s -> {}",
        ing.layers_written.len(),
        t0.elapsed().as_secs_f64(),
        store_path.display()
    );
    Ok(store_path.to_path_buf())
}

/// The calibration `demo --stereo` writes from the target images, beside build.toml.
const CALIBRATED: &str = "calibrated.toml";

/// The sample build as two cameras record it: synthesised with its calibration-target
/// images, calibrated from those (not from the true cal.xml), ingested from the images.
fn stereo_build(out: &Path, layers: u32) -> Result<PathBuf, Failure> {
    let build = out.join("build");
    let params = SynthParams {
        layers,
        ..SynthParams::default()
    };
    let sp = StereoParams {
        size: Some(STEREO_SIZE),
        ..StereoParams::default()
    };
    let bar = progress(params.layers as u64, "synth");
    let t0 = Instant::now();
    let summary = synth_stereo(&build, &params, &sp, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let target = summary
        .target
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("synth --stereo wrote no target set"))?;
    println!(
        "synth:  {} layers of {} x {} px stereo pairs ({} control points a pair) and {} pairs of a {} mm dot grid in {:.1} s -> {}",
        summary.layers,
        summary.image_size[0],
        summary.image_size[1],
        summary.points_per_pair,
        target.poses,
        target.pitch_mm,
        t0.elapsed().as_secs_f64(),
        build.display()
    );

    let t0 = Instant::now();
    let spec = TargetSpec::read(&target.dir.join("target.toml"))?;
    // The 3-degree field of a 640 px sensor behind the 35 mm lenses cannot measure k3.
    let opts = CalibrateOptions {
        fix_k3: true,
        ..CalibrateOptions::default()
    };
    let c = calibrate_cmd::calibrate_dir(&target.dir, &spec, None, &opts)?;
    // The calibration's world is the target's frame in its first pose, which lay flat on
    // the bed at a known place: moved by that, it is the build's frame.
    let pair = target.to_build_frame(&c.cal.pair);
    let cal_path = build.join(CALIBRATED);
    calibrate_cmd::write_atomically(&cal_path, &to_toml(&pair))?;
    let truth = read_calibration(&build.join(&summary.calibration))?;
    let focal = |p: &StereoPair, k: usize| {
        let i = &p.cameras[k].intrinsics;
        (i.fx + i.fy) / 2.0
    };
    println!(
        "calibrate: {} of {} poses, reprojection error {:.4} px, baseline {:.2} mm (true {:.2}), angle between the cameras {:.2} deg (true {:.2}), focal length {:.0} / {:.0} px (true {:.0} / {:.0}), predicted z uncertainty +-{:.2} um, in {:.1} s -> {}",
        c.cal.stereo_views,
        c.pairs,
        c.cal.rms_px,
        pair.baseline_mm(),
        truth.baseline_mm(),
        pair.camera_angle_deg(),
        truth.camera_angle_deg(),
        focal(&pair, 0),
        focal(&pair, 1),
        focal(&truth, 0),
        focal(&truth, 1),
        calibrate_cmd::predicted_z_error_um(&c.cal),
        t0.elapsed().as_secs_f64(),
        cal_path.display()
    );
    for w in c.cal.warnings() {
        println!("           warning: {w}");
    }

    // The build correlates with the calibration just made, and its uncertainty figures
    // are that calibration's.
    let manifest_path = build.join("build.toml");
    let mut m = Manifest::load(&manifest_path)?;
    let [x0, x1, y0, y1] = m.grid().node_bounds_mm();
    let g = CameraGeometry::of(&pair, [(x0 + x1) / 2.0, (y0 + y1) / 2.0]);
    let cm = &mut m.calibration;
    cm.file = Some(CALIBRATED.into());
    cm.baseline_mm = g.baseline_mm;
    cm.focal_length_px = (g.focal_length_px[0] + g.focal_length_px[1]) / 2.0;
    cm.working_distance_mm = g.working_distance_mm;
    cm.reprojection_error_px = c.cal.rms_px;
    calibrate_cmd::write_atomically(&manifest_path, &m.to_toml())?;

    let store_path = ingest(&build, &out.join("build.zarr"), layers)?;
    let store = crate::open_store(&store_path)?;
    for &layer in store.layers() {
        let Some(lm) = store
            .record(layer)
            .and_then(|r| LayerMatching::from_provenance(&r.provenance))
        else {
            continue;
        };
        for (state, pm) in &lm.pairs {
            println!(
                "        layer {layer} {:<7}: {} points matched, {} failed, median sigma {:.4} px",
                state.name(),
                pm.matched,
                pm.failed,
                pm.median_sigma_px.unwrap_or(f64::NAN)
            );
        }
    }
    Ok(store_path)
}

/// Renders, exports and the report of the store at `store_path`, into `out`.
fn finish(out: &Path, store_path: &Path) -> CmdResult {
    let store = crate::open_store(store_path)?;
    let info = ingest_cmd::info_json(&store);
    let info_path = out.join("info.json");
    std::fs::write(&info_path, serde_json::to_string_pretty(&info)?)
        .map_err(|e| anyhow::anyhow!("{}: {e}", info_path.display()))?;
    println!("info:   {}", info_path.display());

    // Every preset of chapter 4, on the GPU when there is one.
    let marcher = Marcher::open(stereoct_engine::render::Backend::Auto)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let renders = out.join("renders");
    let t0 = std::time::Instant::now();
    for preset in Preset::ALL {
        let mut spec: RenderSpec = preset.spec();
        if preset == Preset::Enhanced || preset == Preset::Overlay || preset == Preset::Raw {
            spec.channel = "unfused".into();
        }
        render_cmd::render_to(
            &store,
            &spec,
            &marcher,
            &renders.join(format!("{}.png", preset.name())),
            None,
        )?;
    }
    let mut fused = Preset::Enhanced.spec();
    fused.channel = "fused".into();
    render_cmd::render_to(
        &store,
        &fused,
        &marcher,
        &renders.join("enhanced-fused.png"),
        None,
    )?;
    println!(
        "render: {} presets with the {} in {:.1} s -> {}",
        Preset::ALL.len() + 1,
        marcher.describe(),
        t0.elapsed().as_secs_f64(),
        renders.display()
    );

    // A Drishti volume set (three channels and the geometry on one grid) and a .vti with
    // every channel, for the reviewers' other tools.
    let exports = out.join("exports");
    std::fs::create_dir_all(&exports).map_err(|e| anyhow::anyhow!("{}: {e}", exports.display()))?;
    let t0 = std::time::Instant::now();
    let mut drishti = ExportOptions::new(Format::Drishti, exports.join("build.pvl.nc"));
    drishti.channels = vec![
        Channel::Unfused,
        Channel::Fused,
        Channel::Thickness,
        Channel::Geometry,
    ];
    drishti.force = true;
    let d = export::export(&store, &drishti)?;
    let mut vti = ExportOptions::new(Format::Vti, exports.join("build.vti"));
    vti.force = true;
    let v = export::export(&store, &vti)?;
    println!(
        "export: {} Drishti files and a {} MB .vti in {:.1} s -> {}",
        d.files.len(),
        v.bytes / 1_000_000,
        t0.elapsed().as_secs_f64(),
        exports.display()
    );

    // The reviewer's report: summary, uncertainty, renders, maps, plots, anomalies.
    let t0 = std::time::Instant::now();
    let report = report::write_report(
        &store,
        &ReportOptions {
            // The demo owns its output folder, so a rerun replaces its own report.
            force: true,
            ..ReportOptions::new(out.join("report"))
        },
        Some(&marcher),
        &|_| {},
    )
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    println!(
        "report: {} anomalies, {} images in {:.1} s -> {}",
        report.detection.anomalies.len(),
        report.images.len(),
        t0.elapsed().as_secs_f64(),
        report.index.display()
    );
    println!("next:   stereoct info {}", store_path.display());
    Ok(())
}
