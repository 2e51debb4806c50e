//! Following the store while another process (`watch`, `ingest --append`) writes it: the
//! store's layer list and records are read again every poll; when a layer is new or its
//! record changed, the server moves to a new generation and tells every event stream.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use serde_json::json;
use stereoct_ingest::store::Store;

use crate::{App, Snapshot};

/// Layers of `new` that `old` lacks ("added") or holds with another record ("replaced").
pub fn changes(old: &Store, new: &Store) -> Vec<(u32, &'static str)> {
    new.layers()
        .iter()
        .filter_map(|&l| match old.record(l) {
            None => Some((l, "added")),
            Some(r) if Some(r) != new.record(l) => Some((l, "replaced")),
            Some(_) => None,
        })
        .collect()
}

pub fn start(app: Arc<App>, path: PathBuf, poll: Duration) {
    let spawned = std::thread::Builder::new()
        .name("follow".into())
        .spawn(move || {
            loop {
                std::thread::sleep(poll);
                look(&app, &path);
            }
        });
    if let Err(e) = spawned {
        eprintln!("warning: cannot follow the store, new layers will not show: {e}");
    }
}

fn look(app: &App, path: &std::path::Path) {
    // A store mid-write or mid-rewrite is looked at again next time.
    let Ok(store) = Store::open(path) else {
        return;
    };
    if store.rewrite().is_some() {
        return;
    }
    let old = app.snapshot();
    let changed: Vec<(u32, &str)> = changes(&old.store, &store);
    let removed = old
        .store
        .layers()
        .iter()
        .any(|l| !store.layers().contains(l));
    if changed.is_empty() && !removed {
        return;
    }
    let generation = old.generation + 1;
    let layers = store.layers().to_vec();
    *app.snapshot.write().unwrap_or_else(|e| e.into_inner()) =
        Arc::new(Snapshot { store, generation });
    for (layer, change) in changed {
        let data = json!({
            "layer": layer,
            "change": change,
            "generation": generation,
            "layers": [layers.first(), layers.last()],
        });
        // No subscriber is fine: nobody is looking.
        let _ = app.events.send(data.to_string());
    }
}
