//! `stereoct verify`: check every chunk and record of a store against its layer list.

use std::path::PathBuf;

use stereoct_ingest::store::verify;

use crate::{CmdResult, Failure};

#[derive(clap::Args, Debug)]
pub struct VerifyArgs {
    /// The store to check
    store: PathBuf,
    /// Print the report as JSON
    #[arg(long)]
    json: bool,
}

/// Exit 0 when every listed layer is complete and as recorded, 1 otherwise.
pub fn run_verify(a: &VerifyArgs) -> CmdResult {
    let report = verify::verify(&a.store);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: {} layer(s), {} layer-channel(s) checked",
            report.store.display(),
            report.layers.len(),
            report.checked
        );
        for note in &report.notes {
            println!("note: {note}");
        }
        for p in &report.problems {
            println!("PROBLEM: {}", p.message);
        }
        if report.ok() {
            println!("ok: every listed layer is complete and matches its record");
        }
    }
    if report.ok() {
        Ok(())
    } else {
        Err(Failure::Runtime(anyhow::anyhow!(
            "{}: {} problem(s) found",
            a.store.display(),
            report.problems.len()
        )))
    }
}
