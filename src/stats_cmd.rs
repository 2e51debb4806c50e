//! `stereoct stats`: per-layer statistics of the build variance metrics (table, JSON or
//! CSV) and their plots.

use std::path::PathBuf;

use stereoct_engine::analysis::stats;

use crate::CmdResult;

#[derive(clap::Args, Debug)]
pub struct StatsArgs {
    /// The store (written by `stereoct ingest`)
    store: PathBuf,
    /// Print the statistics as JSON
    #[arg(long, conflicts_with = "csv")]
    json: bool,
    /// Print the statistics as CSV (one row per layer)
    #[arg(long)]
    csv: bool,
    /// Also write the plots as PNG into this directory: build height vs nominal, T, D and F
    /// per layer, and the map of the largest thickness deviation
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
}

pub fn run_stats(a: &StatsArgs) -> CmdResult {
    let store = crate::open_store(&a.store)?;
    let bar = crate::progress(store.layers().len() as u64, "stats");
    let st = stats::compute(&store, &|_| bar.inc(1))?;
    bar.finish_and_clear();
    let written = match &a.plots {
        Some(dir) => stats::write_plots(&st, dir)?,
        None => Vec::new(),
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&st)?);
    } else if a.csv {
        print!("{}", st.to_csv());
    } else {
        print!("{}", st.to_table());
    }
    if !written.is_empty() {
        // Keep stdout machine-readable for --json and --csv.
        eprintln!(
            "wrote {} plots to {}",
            written.len(),
            a.plots
                .as_ref()
                .map_or_else(String::new, |d| d.display().to_string())
        );
    }
    Ok(())
}
