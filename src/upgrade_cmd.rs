//! `stereoct upgrade`: rewrite an older store in place as the current format.

use std::path::PathBuf;

use stereoct_ingest::store::upgrade;

use crate::CmdResult;

#[derive(clap::Args, Debug)]
pub struct UpgradeArgs {
    /// The store to rewrite
    store: PathBuf,
}

pub fn run_upgrade(a: &UpgradeArgs) -> CmdResult {
    let done = upgrade::upgrade(&a.store)?;
    if done.from == done.to {
        println!(
            "{}: already format {}; nothing to do",
            a.store.display(),
            done.to
        );
    } else {
        println!(
            "{}: format {} -> {}: {} layer(s), {} level(s)",
            a.store.display(),
            done.from,
            done.to,
            done.layers,
            done.levels
        );
    }
    Ok(())
}
