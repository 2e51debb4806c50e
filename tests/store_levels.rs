//! Resolution levels through the CLI: `info` lists them, and a re-ingest of middle layers
//! rewrites the levels of those layers and of the layers recomputed above them, as a clean
//! ingest would have written them.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use common::{all_bytes, csv_build, run};
use stereoct_ingest::Map2;
use stereoct_ingest::store::{Channel, Store};

/// 140 x 70 nodes: two levels (70 x 35 is the first at most 128 a side).
const NX: usize = 140;
const NY: usize = 70;
const LAYERS: u32 = 6;

/// `bump` raises layers 3 and 4, so a re-ingest of 3..4 changes them and the thickness and
/// height of 5..6.
fn build(dir: &Path, bump: f64) -> PathBuf {
    csv_build(
        dir,
        LAYERS,
        NX,
        NY,
        move |l, x, y| {
            let b = if (3..=4).contains(&l) { bump } else { 0.0 };
            0.06 * f64::from(l) + 0.01 * (0.7 * x).sin() * (0.5 * y).cos() + b
        },
        move |l, x, y| {
            let b = if (3..=4).contains(&l) { bump } else { 0.0 };
            0.06 * f64::from(l) - 0.04 + 0.008 * (0.3 * x + 0.2 * y).sin() + b
        },
    )
}

fn ingest(args: &[&str]) {
    let (code, _, err) = run(&[&["ingest"], args].concat());
    assert_eq!(code, 0, "{err}");
}

/// Level 1 computed plainly from level 0: the mean of the finite values of each 2 x 2
/// block, cut by the edge.
fn halved(m: &Map2) -> Map2 {
    let (nx, ny) = (m.nx.div_ceil(2), m.ny.div_ceil(2));
    let mut out = Map2::filled(nx, ny, f32::NAN);
    for jj in 0..ny {
        for ii in 0..nx {
            let vals: Vec<f64> = (2 * jj..(2 * jj + 2).min(m.ny))
                .flat_map(|j| (2 * ii..(2 * ii + 2).min(m.nx)).map(move |i| (i, j)))
                .map(|(i, j)| f64::from(m.get(i, j)))
                .filter(|v| v.is_finite())
                .collect();
            if !vals.is_empty() {
                out.set(
                    ii,
                    jj,
                    (vals.iter().sum::<f64>() / vals.len() as f64) as f32,
                );
            }
        }
    }
    out
}

fn bits(m: &Map2) -> Vec<u32> {
    m.data.iter().map(|v| v.to_bits()).collect()
}

#[test]
fn info_lists_the_levels() {
    let dir = tempfile::tempdir().unwrap();
    let b = build(&dir.path().join("b"), 0.0);
    let out = dir.path().join("s.zarr");
    let s = out.to_str().unwrap();
    ingest(&[b.to_str().unwrap(), "--out", s, "--layers", "1..2"]);
    let (code, text, err) = run(&["info", s, "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["format_version"], 6);
    let levels = v["levels"].as_array().unwrap();
    assert_eq!(levels.len(), 2);
    assert_eq!(levels[0]["grid"], serde_json::json!([2, NY, NX]));
    assert_eq!(levels[1]["grid"], serde_json::json!([2, 35, 70]));
    assert_eq!(levels[1]["path"], "1");
    assert_eq!(
        levels[1]["spacing_mm"],
        serde_json::json!([0.06, 0.48, 0.48])
    );
    // The first node of level 1 sits between the first two of level 0.
    let o = levels[1]["origin_mm"].as_array().unwrap();
    let o0 = v["origin_mm"].as_array().unwrap();
    for k in 1..3 {
        let d = o[k].as_f64().unwrap() - o0[k].as_f64().unwrap();
        assert!((d - 0.12).abs() < 1e-12, "{o:?} vs {o0:?}");
    }
    let (code, text, err) = run(&["info", s]);
    assert_eq!(code, 0, "{err}");
    assert!(
        text.contains("levels      2: 140 x 70 at 0.240 mm, 70 x 35 at 0.480 mm (format 6)"),
        "{text}"
    );
}

#[test]
fn a_reingest_rewrites_the_levels_of_its_layers_and_of_those_above() {
    let dir = tempfile::tempdir().unwrap();
    let old = build(&dir.path().join("old"), 0.0);
    let new = build(&dir.path().join("new"), 0.02);
    let store = dir.path().join("s.zarr");
    let clean = dir.path().join("clean.zarr");
    let s = store.to_str().unwrap();
    ingest(&[old.to_str().unwrap(), "--out", s]);
    ingest(&[new.to_str().unwrap(), "--out", clean.to_str().unwrap()]);
    let before = Store::open(&store).unwrap();
    let old_levels: Vec<Vec<u32>> = (1..=LAYERS)
        .map(|l| bits(&before.read_map_level(Channel::Height, l, 1).unwrap()))
        .collect();
    drop(before);

    ingest(&[
        new.to_str().unwrap(),
        "--out",
        s,
        "--append",
        "--layers",
        "3..4",
    ]);
    let after = Store::open(&store).unwrap();
    for layer in 1..=LAYERS {
        for c in Channel::FLOAT {
            let level0 = after.read_map(c, layer).unwrap();
            let level1 = after.read_map_level(c, layer, 1).unwrap();
            assert_eq!(
                bits(&level1),
                bits(&halved(&level0)),
                "layer {layer} {c}: level 1 is not level 0 halved"
            );
        }
        // Height accumulates: layers 3..6 changed, 1..2 did not, at level 1 too.
        let h = bits(&after.read_map_level(Channel::Height, layer, 1).unwrap());
        assert_eq!(
            h == old_levels[layer as usize - 1],
            layer < 3,
            "layer {layer}"
        );
    }
    // Byte for byte what a clean ingest of the new build writes, every level included.
    assert!(all_bytes(&store) == all_bytes(&clean));
    let (code, out, err) = run(&["verify", s]);
    assert_eq!(code, 0, "{out}{err}");
}

#[test]
fn ingest_levels_sets_the_pyramid_of_a_new_store() {
    let dir = tempfile::tempdir().unwrap();
    let b = build(&dir.path().join("b"), 0.0);
    let b = b.to_str().unwrap();
    let one = dir.path().join("one.zarr");
    ingest(&[
        b,
        "--out",
        one.to_str().unwrap(),
        "--layers",
        "1..1",
        "--levels",
        "1",
    ]);
    let store = Store::open(&one).unwrap();
    assert_eq!((store.format_version(), store.level_count()), (6, 1));
    assert!(!one.join("fused/1").exists());
    let four = dir.path().join("four.zarr");
    ingest(&[
        b,
        "--out",
        four.to_str().unwrap(),
        "--layers",
        "1..1",
        "--levels",
        "4",
    ]);
    let store = Store::open(&four).unwrap();
    let last = store.level_grid(3).unwrap();
    assert_eq!((last.nx, last.ny), (18, 9));
    // 140 -> 70 -> ... -> 2 -> 1: nine levels at most.
    let bad = dir.path().join("bad.zarr");
    let (code, _, err) = run(&[
        "ingest",
        b,
        "--out",
        bad.to_str().unwrap(),
        "--levels",
        "10",
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("bad.zarr") && err.contains("1 to 9"), "{err}");
    assert!(!bad.exists());
    let (code, _, err) = run(&["ingest", b, "--out", s(&one), "--append", "--levels", "2"]);
    assert_eq!(code, 2, "{err}");
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}
