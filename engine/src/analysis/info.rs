//! What `stereoct info --json` prints about a store (and `stereoct serve` answers at
//! `/api/info`): grid, layers, channels and their ranges, calibration, per-layer means.

use serde_json::{Value, json};
use stereoct_ingest::store::{Channel, Store};

fn fold_channel(store: &Store, ch: Channel) -> Value {
    let (mut lo, mut hi, mut nan, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0usize);
    for &l in store.layers() {
        if let Some(s) = store.record(l).and_then(|r| r.stats.channel(ch)) {
            if let Some(v) = s.min {
                lo = lo.min(v);
            }
            if let Some(v) = s.max {
                hi = hi.max(v);
            }
            nan += s.nan_fraction;
            n += 1;
        }
    }
    json!({
        "name": ch.name(),
        "dtype": if ch == Channel::Geometry { "uint8" } else { "float32" },
        "unit": if ch == Channel::Geometry { "mask" } else { "mm" },
        "min_mm": lo.is_finite().then_some(lo),
        "max_mm": hi.is_finite().then_some(hi),
        "nan_fraction": if n > 0 { nan / n as f64 } else { 1.0 },
    })
}

pub fn info_json(store: &Store) -> Value {
    let h = store.header();
    let g = h.grid;
    let layers = store.layers();
    let channels: Vec<Value> = Channel::FLOAT
        .iter()
        .map(|&c| fold_channel(store, c))
        .collect();
    let per_layer: Vec<Value> = layers
        .iter()
        .filter_map(|&l| store.record(l).map(|r| (l, &r.stats)))
        .map(|(l, s)| {
            let um = |v: Option<f64>| v.map(|v| v * 1000.0);
            json!({
                "layer": l,
                "part_fraction": s.part_fraction,
                "thickness_mean_um": { "part": um(s.thickness_mean_part), "powder": um(s.thickness_mean_powder) },
                "densification_mean_um": { "part": um(s.densification_mean_part), "powder": um(s.densification_mean_powder) },
            })
        })
        .collect();
    let nz = layers
        .last()
        .map_or(0, |&l| (l - h.first_layer + 1) as usize);
    let z0 = (h.first_layer as f64 - 1.0) * h.layer_spacing_mm;
    // Each level as its `multiscales` dataset describes it: path, shape, scale, origin.
    let levels: Vec<Value> = (0..store.level_count())
        .filter_map(|level| store.level_grid(level).map(|lg| (level, lg)))
        .map(|(level, lg)| {
            json!({
                "level": level,
                "path": level.to_string(),
                "grid": [nz, lg.ny, lg.nx],
                "spacing_mm": [h.layer_spacing_mm, lg.spacing_mm, lg.spacing_mm],
                "origin_mm": [z0, lg.origin_mm[1], lg.origin_mm[0]],
            })
        })
        .collect();
    json!({
        "store": store.path().display().to_string(),
        "format_version": store.format_version(),
        "rewrite": store.rewrite(),
        "name": h.manifest["name"],
        "layers": layers,
        "layer_range": [layers.first(), layers.last()],
        "grid": [nz, g.ny, g.nx],
        "spacing_mm": [h.layer_spacing_mm, g.spacing_mm, g.spacing_mm],
        "origin_mm": [z0, g.origin_mm[1], g.origin_mm[0]],
        "levels": levels,
        "channels": channels,
        "geometry": { "dtype": "uint8", "values": {"0": "powder", "255": "part"} },
        "calibration": h.calibration,
        "per_layer": per_layer,
    })
}
