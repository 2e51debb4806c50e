//! `stereoct bench --store STORE`: how fast a store gives back a layer and a brick, and
//! what its codec costs against gzip, on the store's own data.

use std::io::{Read, Write};
use std::path::Path;
use std::time::Instant;

use rayon::prelude::*;
use stereoct_ingest::store::{Channel, NodeRect, Store};

/// The brick edge, in nodes and layers.
const BRICK: usize = 64;

/// Prints min / median / max of each case over `runs` interleaved rounds.
pub fn run(path: &Path, channel: Channel, runs: u32) -> anyhow::Result<()> {
    let store = Store::open(path)?;
    let grid = store.header().grid;
    let layers = store.layers().to_vec();
    let (Some(&first), Some(&last)) = (layers.first(), layers.last()) else {
        anyhow::bail!("{}: no layers to read", path.display());
    };
    let mid = layers[layers.len() / 2];
    // A brick at the middle of the grid and of the layers, as deep as the store allows.
    let depth = (BRICK as u32).min(last - first + 1);
    let z0 = (mid.saturating_sub(depth / 2)).clamp(first, last + 1 - depth);
    let (i0, j0) = (
        (grid.nx / 2).saturating_sub(BRICK / 2),
        (grid.ny / 2).saturating_sub(BRICK / 2),
    );
    let rect = NodeRect {
        i0,
        i1: (i0 + BRICK).min(grid.nx),
        j0,
        j1: (j0 + BRICK).min(grid.ny),
    };
    let contiguous = (z0..z0 + depth).all(|l| layers.binary_search(&l).is_ok());
    if !contiguous {
        anyhow::bail!(
            "{}: layers {z0}..{} are not all stored",
            path.display(),
            z0 + depth - 1
        );
    }
    let layer_bytes = grid.len() * 4;
    let raw: Vec<u8> = store
        .read_map(channel, mid)?
        .data
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let zstd_bytes = zstd::bulk::compress(&raw, 3)?;
    let gzip_bytes = gzip(&raw, 5)?;

    // Each case returns the bytes it decoded (or encoded), checked against what it should,
    // so nothing is optimised away.
    type Case<'a> = (String, usize, Box<dyn Fn() -> anyhow::Result<usize> + 'a>);
    let (w, h) = (rect.width(), rect.height());
    let brick_layers = || (z0..z0 + depth).into_par_iter();
    let cases: Vec<Case> = vec![
        (
            format!("layer {mid}, whole ({} x {})", grid.nx, grid.ny),
            layer_bytes,
            Box::new(|| Ok(store.read_map(channel, mid)?.data.len() * 4)),
        ),
        (
            format!("layer {mid}, region {w} x {h}"),
            w * h * 4,
            Box::new(|| Ok(store.read_map_region(channel, mid, 0, rect)?.data.len() * 4)),
        ),
        (
            format!("brick {w} x {h} x {depth}, tiles"),
            w * h * depth as usize * 4,
            Box::new(|| {
                let read = |l| {
                    store
                        .read_map_region(channel, l, 0, rect)
                        .map(|m| m.data.len() * 4)
                };
                Ok(brick_layers()
                    .map(read)
                    .try_reduce(|| 0, |a, b| Ok(a + b))?)
            }),
        ),
        (
            format!("brick {w} x {h} x {depth}, whole layers"),
            w * h * depth as usize * 4,
            Box::new(|| {
                // The brick out of each whole layer, as a store without tiles must.
                let read = |l| {
                    let m = store.read_map(channel, l)?;
                    let rows =
                        (rect.j0..rect.j1).map(|j| &m.data[j * m.nx + rect.i0..j * m.nx + rect.i1]);
                    Ok::<_, stereoct_ingest::store::StoreError>(
                        rows.map(|r| r.len() * 4).sum::<usize>(),
                    )
                };
                Ok(brick_layers()
                    .map(read)
                    .try_reduce(|| 0, |a, b| Ok(a + b))?)
            }),
        ),
        (
            "layer zstd-3 decode".into(),
            layer_bytes,
            Box::new(|| Ok(zstd::bulk::decompress(&zstd_bytes, raw.len())?.len())),
        ),
        (
            "layer gzip-5 decode".into(),
            layer_bytes,
            Box::new(|| Ok(gunzip(&gzip_bytes, raw.len())?.len())),
        ),
        (
            "layer zstd-3 encode".into(),
            layer_bytes,
            Box::new(|| Ok(zstd::bulk::compress(&raw, 3).map(|_| raw.len())?)),
        ),
        (
            "layer gzip-5 encode".into(),
            layer_bytes,
            Box::new(|| gzip(&raw, 5).map(|_| raw.len())),
        ),
    ];
    let mut times = vec![Vec::with_capacity(runs as usize); cases.len()];
    for _ in 0..runs {
        for (k, (_, _, f)) in cases.iter().enumerate() {
            let t0 = Instant::now();
            let produced = f()?;
            times[k].push(t0.elapsed().as_secs_f64() * 1000.0);
            if produced != cases[k].1 {
                anyhow::bail!(
                    "{}: read {produced} bytes, expected {}",
                    cases[k].0,
                    cases[k].1
                );
            }
        }
    }
    println!(
        "store read: {} ({} x {} nodes, {} layers, format {}), {channel}, level 0; {runs} interleaved runs, {} threads",
        path.display(),
        grid.nx,
        grid.ny,
        layers.len(),
        store.format_version(),
        rayon::current_num_threads()
    );
    println!(
        "{:<38} {:>9} {:>9} {:>9} {:>11}",
        "case", "min ms", "median", "max", "MB/s (med)"
    );
    for ((name, bytes, _), mut t) in cases.into_iter().zip(times) {
        t.sort_by(f64::total_cmp);
        let med = t[t.len() / 2];
        println!(
            "{name:<38} {:>9.2} {med:>9.2} {:>9.2} {:>11.0}",
            t[0],
            t[t.len() - 1],
            bytes as f64 / 1e3 / med
        );
    }
    println!(
        "compressed layer: zstd-3 {:.1} %, gzip-5 {:.1} % of {:.2} MB",
        100.0 * zstd_bytes.len() as f64 / raw.len() as f64,
        100.0 * gzip_bytes.len() as f64 / raw.len() as f64,
        raw.len() as f64 / 1e6
    );
    Ok(())
}

fn gzip(raw: &[u8], level: u32) -> anyhow::Result<Vec<u8>> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::new(level));
    e.write_all(raw)?;
    Ok(e.finish()?)
}

fn gunzip(bytes: &[u8], size: usize) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::with_capacity(size);
    flate2::read::GzDecoder::new(bytes).read_to_end(&mut out)?;
    Ok(out)
}
