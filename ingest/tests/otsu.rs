//! Otsu's threshold on its own, and the geometry it gives when a build's manifest names
//! camera images but no `image_threshold`.

#![allow(clippy::unwrap_used)]

use stereoct_ingest::pipeline::{IngestOptions, ingest, otsu_threshold};
use stereoct_ingest::store::Store;
use stereoct_ingest::synth::{self, SynthParams};
use stereoct_ingest::{Limits, formats::tiffio};

/// Grey values with `count` pixels at each `level`, and a few NaN (no data) mixed in.
fn pixels(levels: &[(u8, usize)]) -> Vec<f32> {
    let mut v = vec![f32::NAN; 7];
    for &(level, count) in levels {
        v.extend(std::iter::repeat_n(f32::from(level), count));
    }
    v
}

fn mean(v: &[f32]) -> f64 {
    let finite: Vec<f64> = v
        .iter()
        .filter(|x| x.is_finite())
        .map(|&x| x as f64)
        .collect();
    finite.iter().sum::<f64>() / finite.len() as f64
}

/// Otsu's split of three grey levels: which levels fall below the threshold (a pixel at or
/// above it is part).
fn below(t: f64, levels: &[(u8, usize)]) -> Vec<u8> {
    levels
        .iter()
        .filter(|&&(l, _)| f64::from(l) < t)
        .map(|l| l.0)
        .collect()
}

#[test]
fn otsu_splits_three_levels_where_the_mean_would_not() {
    // Between-class variance w0 w1 (m0 - m1)^2: {40} | {200, 230}: 100 x 1100 x 187.3^2
    // = 3.9e9 against 200 x 1000 x 110^2 = 2.4e9 for {40, 200} | {230}. The mean (211.7)
    // lies between 200 and 230, so thresholding at it would split the other way.
    let levels = [(40, 100), (200, 100), (230, 1000)];
    let v = pixels(&levels);
    let t = otsu_threshold(&v);
    assert_eq!(below(t, &levels), [40], "threshold {t}");
    assert_eq!(
        below(mean(&v), &levels),
        [40, 200],
        "the mean splits differently"
    );
}

#[test]
fn otsu_splits_three_levels_where_a_midpoint_would_not() {
    // {10, 60} | {100}: 1100 x 1000 x 44.5^2 = 2.2e9 against 100 x 2000 x 70^2 = 9.8e8
    // for {10} | {60, 100}.
    // The midpoint of the values (55) splits off 10 alone; that of the grey range (127.5)
    // splits nothing off.
    let levels = [(10, 100), (60, 1000), (100, 1000)];
    let v = pixels(&levels);
    let t = otsu_threshold(&v);
    assert_eq!(below(t, &levels), [10, 60], "threshold {t}");
    assert_eq!(below(55.0, &levels), [10]);
    assert_eq!(below(127.5, &levels), [10, 60, 100]);
}

#[test]
fn geometry_from_images_with_otsu_matches_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let params = SynthParams {
        layers: 1,
        seed: 3,
        ..SynthParams::default()
    };
    synth::synth(dir.path(), &params, &|| {}).unwrap();
    let manifest = dir.path().join("build.toml");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| !l.trim_start().starts_with("image_threshold"))
        .collect();
    assert_eq!(
        kept.len() + 1,
        text.lines().count(),
        "one image_threshold line"
    );
    std::fs::write(&manifest, kept.join("\n")).unwrap();

    let out = dir.path().join("s.zarr");
    ingest(dir.path(), &IngestOptions::new(&out), &|| {}).unwrap();
    let store = Store::open(&out).unwrap();
    let threshold = store.record(1).unwrap().provenance["files"]["image"]["threshold"]
        .as_f64()
        .unwrap();
    // Powder is grey 80 +- 22, parts 172 +- 14 (synth's left_image).
    assert!((110.0..140.0).contains(&threshold), "threshold {threshold}");
    let geo = store.read_geometry(1).unwrap();
    let truth =
        tiffio::read_gray8(&dir.path().join("truth/0001-mask.tif"), &Limits::default()).unwrap();
    let part = |v: &u8| *v != 0;
    let wrong = geo
        .data
        .iter()
        .zip(&truth.data)
        .filter(|(a, b)| part(a) != part(b))
        .count();
    let parts = truth.data.iter().filter(|v| part(v)).count();
    // What differs lies along the part edges, where the image is resampled across them.
    assert!(
        wrong * 100 < geo.data.len() && wrong * 20 < parts,
        "{wrong} of {} nodes ({parts} part) differ from the true mask",
        geo.data.len()
    );
}
