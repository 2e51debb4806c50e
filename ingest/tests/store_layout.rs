//! The store's arrays read straight from their files (zarr.json and sharded zstd chunks),
//! not through `Store`: slice z holds layer `first_layer + z`, whatever order layers arrive
//! in.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use serde_json::{Value, json};
use stereoct_ingest::store::{Channel, LayerData, Store, StoreHeader};
use stereoct_ingest::{Grid, Map2, Mask2};

const FIRST: u32 = 5;

fn grid() -> Grid {
    Grid {
        origin_mm: [1.0, 2.0],
        spacing_mm: 0.24,
        nx: 13,
        ny: 7,
    }
}

/// A value no other (channel, layer, node) has.
fn value(c: usize, layer: u32, i: usize, j: usize) -> f32 {
    c as f32 + 0.01 * layer as f32 + 0.0001 * (j * 13 + i) as f32
}

fn layer_data(layer: u32) -> LayerData {
    let g = grid();
    let map = |c: usize| Map2 {
        nx: g.nx,
        ny: g.ny,
        data: (0..g.len())
            .map(|k| value(c, layer, k % g.nx, k / g.nx))
            .collect(),
    };
    LayerData {
        layer,
        unfused: map(0),
        fused: map(1),
        thickness: map(2),
        densification: map(3),
        fused_thickness: map(4),
        height: map(5),
        geometry: Mask2 {
            nx: g.nx,
            ny: g.ny,
            data: (0..g.len())
                .map(|k| (layer as usize * 10 + k % 3) as u8)
                .collect(),
        },
    }
}

fn json_at(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// Splits off the crc32c codec's last 4 bytes, checking they are the checksum of the rest.
fn checked<'a>(bytes: &'a [u8], what: &str) -> &'a [u8] {
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    assert_eq!(crc, crc32c::crc32c(body).to_le_bytes(), "{what}");
    body
}

/// The decompressed bytes of shard (z, 0, 0) of a channel's array, whose one tile is the
/// whole layer (the grid is smaller than a tile).
fn chunk(store: &Path, channel: Channel, z: u64) -> Vec<u8> {
    let path = store.join(format!("{}/0/c/{z}/0/0", channel.name()));
    let what = path.display().to_string();
    let file = std::fs::read(&path).unwrap_or_else(|e| panic!("{what}: {e}"));
    // The shard index ends the file: one (offset, size) pair of little-endian u64s per
    // tile, then its own crc32c.
    let index = checked(&file[file.len() - 20..], &what);
    let word = |b: &[u8]| u64::from_le_bytes(b.try_into().unwrap()) as usize;
    let (offset, size) = (word(&index[..8]), word(&index[8..]));
    assert_eq!(
        offset + size,
        file.len() - 20,
        "{what}: one tile, then the index"
    );
    // The tile: a zstd frame, then the crc32c of that frame.
    zstd::stream::decode_all(checked(&file[offset..offset + size], &what)).unwrap()
}

#[test]
fn slice_zero_holds_the_first_layer() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.zarr");
    let g = grid();
    let header = StoreHeader {
        grid: g,
        layer_spacing_mm: 0.06,
        first_layer: FIRST,
        manifest: json!({}),
        calibration: json!({}),
    };
    let mut store = Store::create(&path, header, false).unwrap();
    for layer in [FIRST + 1, FIRST, FIRST + 2] {
        store.write_layer(&layer_data(layer), json!(layer)).unwrap();
    }
    drop(store);

    let root = json_at(&path.join("zarr.json"));
    assert_eq!(root["attributes"]["stereoct"]["first_layer"], json!(FIRST));
    assert_eq!(
        root["attributes"]["stereoct"]["layers"],
        json!([FIRST, FIRST + 1, FIRST + 2])
    );
    for (c, channel) in Channel::ALL.into_iter().enumerate() {
        let meta = json_at(&path.join(format!("{}/0/zarr.json", channel.name())));
        assert_eq!(
            meta["chunk_grid"]["configuration"]["chunk_shape"],
            json!([1, g.ny, g.nx]),
            "{channel}"
        );
        // What the raw decoding below assumes: one shard per layer of 256 x 256 tiles (so
        // one tile here), its index at the end, tiles of little-endian elements, zstd, crc32c.
        let sharding = &meta["codecs"][0];
        assert_eq!(sharding["name"], "sharding_indexed", "{channel}");
        let config = &sharding["configuration"];
        assert_eq!(config["chunk_shape"], json!([1, g.ny, g.nx]), "{channel}");
        assert_eq!(config["index_location"], "end", "{channel}");
        let index: Vec<&str> = config["index_codecs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["name"].as_str().unwrap())
            .collect();
        assert_eq!(index, ["bytes", "crc32c"], "{channel}");
        let codecs = &config["codecs"];
        assert_eq!(codecs[0]["name"], "bytes", "{channel}");
        assert_eq!(codecs[1]["name"], "zstd", "{channel}");
        assert_eq!(codecs[2]["name"], "crc32c", "{channel}");
        if channel != Channel::Geometry {
            assert_eq!(codecs[0]["configuration"]["endian"], "little", "{channel}");
        }
        // The image's z translation puts slice 0 at the bottom of the first layer.
        let image = json_at(&path.join(format!("{}/zarr.json", channel.name())));
        let t = &image["attributes"]["ome"]["multiscales"][0]["datasets"][0]["coordinateTransformations"]
            [1]["translation"];
        assert!((t[0].as_f64().unwrap() - f64::from(FIRST - 1) * 0.06).abs() < 1e-12);

        for z in 0..3u64 {
            let layer = FIRST + z as u32;
            let bytes = chunk(&path, channel, z);
            let want = layer_data(layer);
            if channel == Channel::Geometry {
                assert_eq!(bytes, want.geometry.data, "{channel} slice {z}");
            } else {
                let got: Vec<f32> = bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                let expect: Vec<f32> = (0..g.len())
                    .map(|k| value(c, layer, k % g.nx, k / g.nx))
                    .collect();
                assert_eq!(got, expect, "{channel} slice {z} is not layer {layer}");
            }
        }
        assert!(
            !path.join(format!("{}/0/c/3", channel.name())).exists(),
            "{channel}: a slice past the last layer"
        );
        assert_eq!(meta["shape"], json!([3, g.ny, g.nx]), "{channel}");
    }
}
