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

#[cfg(test)]
mod tests {
    use super::*;
    use stereoct_ingest::store::{LayerData, StoreHeader};
    use stereoct_ingest::{Grid, Map2, Mask2};

    /// Layers 3 and 4 of a 3 x 2 grid: T `t_mm[layer]` per node, D 0.1 mm in parts (nodes
    /// 0 and 1) and 0.02 mm in powder, the other channels zero.
    fn store(dir: &std::path::Path) -> Store {
        let grid = Grid {
            origin_mm: [1.5, -2.0],
            spacing_mm: 0.24,
            nx: 3,
            ny: 2,
        };
        let header = StoreHeader {
            grid,
            layer_spacing_mm: 0.05,
            first_layer: 3,
            manifest: json!({"name": "b1"}),
            calibration: json!({"z_error_um": 6.0}),
        };
        let mut s = Store::create(&dir.join("s.zarr"), header, false).unwrap();
        let t_mm = [
            [0.06, 0.08, f32::NAN, 0.05, 0.04, f32::NAN],
            [0.07, -0.01, 0.09, f32::NAN, 0.05, 0.06],
        ];
        let map = |v: [f32; 6]| Map2 {
            nx: 3,
            ny: 2,
            data: v.to_vec(),
        };
        for (layer, t) in [(3u32, t_mm[0]), (4, t_mm[1])] {
            let data = LayerData {
                layer,
                unfused: map([0.0; 6]),
                fused: map([0.0; 6]),
                thickness: map(t),
                densification: map([0.1, 0.1, 0.02, 0.02, 0.02, 0.02]),
                fused_thickness: map([0.0; 6]),
                height: map([0.0; 6]),
                geometry: Mask2 {
                    nx: 3,
                    ny: 2,
                    data: vec![255, 255, 0, 0, 0, 0],
                },
            };
            s.write_layer(&data, json!(null)).unwrap();
        }
        s
    }

    #[test]
    fn info_folds_ranges_over_layers_and_places_the_volume() {
        let dir = tempfile::tempdir().unwrap();
        let st = store(dir.path());
        let v = info_json(&st);
        assert_eq!(v["layers"], json!([3, 4]));
        assert_eq!(v["layer_range"], json!([3, 4]));
        // Two layers, slowest axis first.
        assert_eq!(v["grid"], json!([2, 2, 3]));
        // f32 values: within 1e-6 relative.
        let near =
            |v: &Value, want: f64| (v.as_f64().unwrap() - want).abs() < 1e-6 * want.abs().max(1.0);
        // Layer 1 would start at 0: layer 3 starts two spacings up.
        assert!(near(&v["origin_mm"][0], 0.1), "{}", v["origin_mm"]);
        assert!(near(&v["origin_mm"][1], -2.0) && near(&v["origin_mm"][2], 1.5));
        assert!(near(&v["spacing_mm"][0], 0.05) && near(&v["spacing_mm"][2], 0.24));
        let t = &v["channels"][2];
        assert_eq!(t["name"], json!(Channel::Thickness.name()));
        // Min and max over both layers; the NaN share averaged over them (2/6 and 1/6).
        assert!(near(&t["min_mm"], -0.01) && near(&t["max_mm"], 0.09), "{t}");
        assert!(near(&t["nan_fraction"], 0.25), "{t}");
        assert!(near(&v["channels"][0]["nan_fraction"], 0.0));
        let l = &v["per_layer"][1];
        assert_eq!(l["layer"], json!(4));
        assert!(near(&l["part_fraction"], 1.0 / 3.0));
        // Part T (0.07 and -0.01 mm) and powder T (0.09, 0.05, 0.06 mm) in um.
        assert!(near(&l["thickness_mean_um"]["part"], 30.0), "{l}");
        assert!(near(&l["thickness_mean_um"]["powder"], 200.0 / 3.0), "{l}");
        assert!(near(&l["densification_mean_um"]["part"], 100.0), "{l}");
        assert!(near(&l["densification_mean_um"]["powder"], 20.0), "{l}");
        let level0 = &v["levels"][0];
        assert_eq!(level0["grid"], json!([2, 2, 3]));
        assert!(near(&level0["origin_mm"][0], 0.1));
    }

    #[test]
    fn info_of_a_store_without_layers_has_no_ranges() {
        let dir = tempfile::tempdir().unwrap();
        let header = StoreHeader {
            grid: Grid {
                origin_mm: [0.0, 0.0],
                spacing_mm: 0.24,
                nx: 2,
                ny: 2,
            },
            layer_spacing_mm: 0.06,
            first_layer: 1,
            manifest: json!({}),
            calibration: json!({}),
        };
        let s = Store::create(&dir.path().join("e.zarr"), header, false).unwrap();
        let v = info_json(&s);
        assert_eq!(v["grid"][0], json!(0));
        let t = &v["channels"][2];
        assert!(t["min_mm"].is_null() && t["max_mm"].is_null());
        assert_eq!(t["nan_fraction"], json!(1.0));
    }
}
