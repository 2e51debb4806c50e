//! Writes a small deterministic store for the Python reader tests
//! (`tests/python/test_store.py`), or a larger one to time the writer.
//!
//! ```text
//! cargo run -p stereoct-ingest --example write_sample_store -- OUT.zarr [NX NY LAYERS]
//! ```
//!
//! Defaults: 40 x 30 nodes, 3 layers, 0.24 mm spacing, origin (1.0, 2.0) mm, 0.06 mm layers,
//! first layer 1. With z = layer - 1 and node (x, y):
//! - unfused = 0.001 x - 0.002 y + 0.01 z, NaN where (x + y + z) % 17 == 0
//! - fused = unfused - 0.05 (NaN likewise), thickness = 0.06 + 0.0001 x,
//!   densification = 0.1 + 0.001 y, fused_thickness = thickness - densification,
//! - height = 0.06 (z + 1), except all NaN in the first layer,
//! - geometry = 255 for 10 <= x < 20 + z and 5 <= y < 15, else 0.
//!
//! Values are computed in f64 and rounded to f32 once, as numpy's
//! `(expr).astype(np.float32)` does, so the test can compare exactly.

use std::path::PathBuf;
use std::time::Instant;

use serde_json::json;
use stereoct_ingest::store::{LayerData, Store, StoreHeader};
use stereoct_ingest::{Grid, Map2, Mask2};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(out) = args.first().map(PathBuf::from) else {
        return Err("usage: write_sample_store OUT.zarr [NX NY LAYERS]".into());
    };
    let num = |i: usize, default: usize| -> Result<usize, Box<dyn std::error::Error>> {
        Ok(args
            .get(i)
            .map(|s| s.parse())
            .transpose()?
            .unwrap_or(default))
    };
    let (nx, ny, layers) = (num(1, 40)?, num(2, 30)?, num(3, 3)?);

    let grid = Grid {
        origin_mm: [1.0, 2.0],
        spacing_mm: 0.24,
        nx,
        ny,
    };
    let header = StoreHeader {
        grid,
        layer_spacing_mm: 0.06,
        first_layer: 1,
        manifest: json!({"build": "sample", "material": "316L"}),
        calibration: json!({"baseline_mm": 687.0, "focal_px": 51521.0}),
    };

    let start = Instant::now();
    let mut store = Store::create(&out, header, true)?;
    for layer in 1..=layers as u32 {
        let data = sample_layer(grid, layer);
        store.write_layer(
            &data,
            json!({"source": "write_sample_store", "layer": layer}),
        )?;
    }
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "wrote {} layers of {nx} x {ny} to {} in {seconds:.3} s",
        store.layers().len(),
        out.display()
    );
    Ok(())
}

fn sample_layer(grid: Grid, layer: u32) -> LayerData {
    let (nx, ny) = (grid.nx, grid.ny);
    let z = (layer - 1) as usize;
    let map = |f: &dyn Fn(usize, usize) -> f64| Map2 {
        nx,
        ny,
        data: (0..ny)
            .flat_map(|y| (0..nx).map(move |x| (x, y)))
            .map(|(x, y)| f(x, y) as f32)
            .collect(),
    };
    let hole = |x: usize, y: usize| (x + y + z).is_multiple_of(17);
    let unfused_at = |x: usize, y: usize| 0.001 * x as f64 - 0.002 * y as f64 + 0.01 * z as f64;
    let thickness_at = |x: usize| 0.06 + 0.0001 * x as f64;
    let densification_at = |y: usize| 0.1 + 0.001 * y as f64;
    LayerData {
        layer,
        unfused: map(&|x, y| {
            if hole(x, y) {
                f64::NAN
            } else {
                unfused_at(x, y)
            }
        }),
        fused: map(&|x, y| {
            if hole(x, y) {
                f64::NAN
            } else {
                unfused_at(x, y) - 0.05
            }
        }),
        thickness: map(&|x, _| thickness_at(x)),
        densification: map(&|_, y| densification_at(y)),
        fused_thickness: map(&|x, y| thickness_at(x) - densification_at(y)),
        height: map(&|_, _| {
            if z == 0 {
                f64::NAN
            } else {
                0.06 * (z + 1) as f64
            }
        }),
        geometry: Mask2 {
            nx,
            ny,
            data: (0..ny)
                .flat_map(|y| (0..nx).map(move |x| (x, y)))
                .map(|(x, y)| u8::from((10..20 + z).contains(&x) && (5..15).contains(&y)) * 255)
                .collect(),
        },
    }
}
