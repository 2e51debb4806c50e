//! `stereoct demo`: the main job on the built-in sample.

use std::path::PathBuf;

use stereoct_ingest::pipeline::{self, IngestOptions};
use stereoct_ingest::synth::{self, SynthParams};

use stereoct_engine::export::{self, ExportOptions, Format};
use stereoct_engine::render::{Marcher, Preset, RenderSpec};
use stereoct_engine::report::{self, ReportOptions};
use stereoct_ingest::store::Channel;

use crate::{CmdResult, ingest_cmd, progress, render_cmd};

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Output directory: build/ (the synthetic build), build.zarr (the store), info.json
    #[arg(long)]
    out: PathBuf,
    /// Number of layers of the sample build
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..=2000))]
    layers: u32,
}

pub fn run(args: &DemoArgs) -> CmdResult {
    let build = args.out.join("build");
    let params = SynthParams {
        layers: args.layers,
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

    let store_path = args.out.join("build.zarr");
    let mut opts = IngestOptions::new(&store_path);
    // The demo owns its output folder, so a rerun replaces its own store.
    opts.force = true;
    let bar = progress(params.layers as u64, "ingest");
    let t0 = std::time::Instant::now();
    let ing = pipeline::ingest(&build, &opts, &|| bar.inc(1))?;
    bar.finish_and_clear();
    println!(
        "ingest: {} layers in {:.1} s -> {}",
        ing.layers_written.len(),
        t0.elapsed().as_secs_f64(),
        store_path.display()
    );

    let store = crate::open_store(&store_path)?;
    let info = ingest_cmd::info_json(&store);
    let info_path = args.out.join("info.json");
    std::fs::write(&info_path, serde_json::to_string_pretty(&info)?)
        .map_err(|e| anyhow::anyhow!("{}: {e}", info_path.display()))?;
    println!("info:   {}", info_path.display());

    // Every preset of chapter 4, on the GPU when there is one.
    let marcher = Marcher::open(stereoct_engine::render::Backend::Auto)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let renders = args.out.join("renders");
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
    let exports = args.out.join("exports");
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
            ..ReportOptions::new(args.out.join("report"))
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
