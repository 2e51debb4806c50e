//! `stereoct report`: a self-contained HTML report of a store (build summary, calibration
//! and uncertainty, volume renders, flagged layers' maps, plots, statistics, anomalies).

use std::path::PathBuf;

use serde_json::json;
use stereoct_engine::render::{Marcher, RenderError};
use stereoct_engine::report::{self, ReportError, ReportOptions};

use crate::render_cmd::{BackendArg, parse_size};
use crate::{CmdResult, Failure};

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// The store (written by `stereoct ingest`)
    store: PathBuf,
    /// Output directory: index.html with renders/, plots/, maps/ and the data beside it.
    /// Written beside it under a temporary name and renamed into place when complete
    #[arg(long)]
    out: PathBuf,
    /// Replace an existing output directory (the old one is removed once the new one is
    /// in place)
    #[arg(long)]
    force: bool,
    /// Size of each volume render
    #[arg(long, value_parser = parse_size, default_value = "960x720")]
    size: [u32; 2],
    /// Renderer for the volume renders
    #[arg(long, value_enum, default_value_t = BackendArg::Auto)]
    backend: BackendArg,
    /// Leave the volume renders out
    #[arg(long)]
    no_renders: bool,
    /// Most flagged layers that get maps
    #[arg(long, default_value_t = 8)]
    max_layer_maps: usize,
    /// Width of the layer maps in pixels
    #[arg(long, default_value_t = 900, value_parser = clap::value_parser!(u32).range(320..=8192))]
    map_width: u32,
    /// Print what was written, and the anomalies, as JSON
    #[arg(long)]
    json: bool,
}

pub fn run_report(a: &ReportArgs) -> CmdResult {
    let opts = ReportOptions {
        render_size: a.size,
        max_layer_maps: a.max_layer_maps,
        map_width: a.map_width,
        force: a.force,
        ..ReportOptions::new(&a.out)
    };
    // Bad arguments are refused before the store is even opened (exit 2).
    opts.validate().map_err(report_err)?;
    let store = crate::open_store(&a.store)?;
    let marcher = if a.no_renders {
        None
    } else {
        let backend = a.backend.backend();
        Some(Marcher::open(backend).map_err(|e| match e {
            RenderError::Usage(m) => Failure::Usage(m),
            other => Failure::Runtime(other.into()),
        })?)
    };
    let bar = crate::progress(0, "report");
    let summary = report::write_report(&store, &opts, marcher.as_ref(), &|what| {
        bar.set_message(what.to_string())
    });
    bar.finish_and_clear();
    let summary = summary.map_err(report_err)?;
    for p in &summary.stale_removed {
        eprintln!(
            "note: removed {}, left by an interrupted report",
            p.display()
        );
    }
    let det = &summary.detection;
    if a.json {
        let files: Vec<String> = summary
            .images
            .iter()
            .map(|p| p.display().to_string())
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "index": summary.index.display().to_string(),
                "images": files,
                "backend": summary.backend,
                "anomalies": det.anomalies,
            }))?
        );
    } else {
        print!("{}", det.to_table());
        println!(
            "wrote {} ({} images, {} anomalies{})",
            summary.index.display(),
            summary.images.len(),
            det.anomalies.len(),
            summary.backend.as_ref().map_or_else(
                || ", no renders".to_string(),
                |b| format!(", rendered with the {b}")
            )
        );
    }
    Ok(())
}

fn report_err(e: ReportError) -> Failure {
    match e {
        ReportError::Usage(m) => Failure::Usage(m),
        other => Failure::Runtime(other.into()),
    }
}
