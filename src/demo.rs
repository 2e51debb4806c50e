//! `stereoct demo`: the main job on the built-in sample.

use std::path::PathBuf;

use stereoct_ingest::synth::{self, SynthParams};

use crate::{CmdResult, progress};

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Output directory: build/ (the synthetic build) and what later steps produce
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
        "synth: {} layers, {} points a surface -> {}",
        summary.layers,
        summary.points_per_surface,
        build.display()
    );
    Ok(())
}
