//! The point-cloud exports labs produce (Vic-3D old and new, German installs, series against
//! a reference, DICe, ARAMIS, odd encodings and line ends), read from the fixtures in
//! `tests/fixtures/dic`; absurd values and spikes through a whole ingest; file patterns that
//! leave the build directory.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use serde_json::Value;
use stereoct_ingest::formats::tiffio;
use stereoct_ingest::formats::vic3d::{
    self, Coordinates, OutlierPolicy, PointCloud, PointFormat, PointRules, ReadOptions, ZRange,
};
use stereoct_ingest::pipeline::{IngestOptions, ingest};
use stereoct_ingest::store::{Channel, Store};
use stereoct_ingest::synth::{self, SynthParams};
use stereoct_ingest::{Limits, Manifest, Map2};

mod common;
use common::{csv_surface, manifest, run};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/dic")
        .join(name)
}

const ALL: ReadOptions = ReadOptions {
    keep_mm: None,
    need_pixels: false,
};

fn read_with(name: &str, rules: PointRules) -> Result<PointCloud, String> {
    vic3d::read_points(&fixture(name), &ALL, &rules, &Limits::default()).map_err(|e| e.to_string())
}

fn read(name: &str) -> PointCloud {
    read_with(name, PointRules::default()).unwrap()
}

fn parse(text: &str, rules: PointRules) -> Result<PointCloud, String> {
    vic3d::parse_points(Path::new("s.csv"), text.as_bytes(), &ALL, &rules)
        .map_err(|e| e.to_string())
}

fn rules(outliers: OutlierPolicy) -> PointRules {
    PointRules {
        outliers,
        ..PointRules::default()
    }
}

fn deformed() -> PointRules {
    PointRules {
        coordinates: Coordinates::Deformed,
        ..PointRules::default()
    }
}

fn assert_close(got: &[[f64; 2]], want: &[[f64; 2]]) {
    assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
    for (g, w) in got.iter().zip(want) {
        assert!(
            (g[0] - w[0]).abs() < 1e-12 && (g[1] - w[1]).abs() < 1e-12,
            "{got:?} vs {want:?}"
        );
    }
}

#[test]
fn vic3d_export_as_the_product_writes_it() {
    // Leading space, comma + two spaces, %g numbers, an uncorrelated point of zeros with
    // sigma -1, a trailing empty line; U, V, W and the pixel displacements u, v beside.
    let c = read("vic3d-export.csv");
    assert_eq!(c.format, PointFormat::Vic3d);
    assert_eq!(
        (c.rows, c.uncorrelated, c.outside, c.outliers),
        (4, 1, 0, 0)
    );
    assert_eq!(
        c.xy,
        vec![
            [-9.86063, -6.89513],
            [-9.62061, -6.89498],
            [-9.86122, -6.65511]
        ]
    );
    assert_eq!(c.z, vec![-4.42238e-05, 0.0118, 0.0236]);
    assert_eq!(c.sigma, vec![0.00731, 0.00694, 0.00702]);
    assert_eq!(
        c.pixel.unwrap(),
        vec![[1027.0, 982.0], [1032.0, 982.0], [1027.0, 987.0]]
    );
}

#[test]
fn vic3d9_units_and_an_object_name_line() {
    // CRLF, a byte-order mark, a line before the header, "X [mm]", "sigma [pixel]".
    let c = read("vic3d9-units.csv");
    assert_eq!(c.format, PointFormat::Vic3d);
    assert_eq!((c.rows, c.uncorrelated), (4, 1));
    assert_eq!(c.xy, vec![[12.5, -3.25], [12.75, -3.25], [12.75, -3.0]]);
    assert_eq!(c.z, vec![0.0625, 0.071, 0.0512]);
    assert_eq!(c.sigma, vec![0.0081, 0.0079, 0.0088]);
    assert_eq!(
        c.pixel.unwrap(),
        vec![[410.0, 233.0], [415.0, 233.0], [415.0, 238.0]]
    );
}

#[test]
fn units_other_than_mm_are_converted_or_refused() {
    // X, Y in metres, Z in micrometres (the micro sign).
    let c = read("vic3d9-m-um.csv");
    assert_close(&c.xy, &[[12.5, -3.25], [12.75, -3.25], [12.5, -3.0]]);
    assert_eq!(c.z, vec![0.0625, 0.071, 0.0585]);
    let text = |unit: &str| format!("\"X [{unit}]\",\"Y\",\"Z\"\n1,2,3\n2,2,3\n1,3,3\n");
    assert_eq!(
        parse(&text("cm"), PointRules::default()).unwrap().xy[1],
        [20.0, 2.0]
    );
    assert_eq!(
        parse(&text("um"), PointRules::default()).unwrap().xy[1],
        [0.002, 2.0]
    );
    assert_eq!(
        parse(&text("in"), PointRules::default()).unwrap().xy[1],
        [50.8, 2.0]
    );
    assert_eq!(
        parse(&text("MM"), PointRules::default()).unwrap().xy[1],
        [2.0, 2.0]
    );
    let e = parse(&text("pixel"), PointRules::default()).unwrap_err();
    assert!(
        e.starts_with("s.csv:1:1: column \"X\" is in \"pixel\", not a length unit"),
        "{e}"
    );
    let e = parse(
        "\"X [mm]\";\"Y [mm]\";\"Z [ft]\"\n1;2;3\n",
        PointRules::default(),
    )
    .unwrap_err();
    assert!(
        e.starts_with("s.csv:1:19: column \"Z\" is in \"ft\""),
        "{e}"
    );
    // Units on other columns do not matter.
    let c = parse(
        "\"X [mm]\",\"Y [mm]\",\"Z [mm]\",\"sigma [pixel]\",\"exx [%]\"\n1,2,3,0.5,7\n2,2,3,-1,7\n1,3,3,0.5,7\n3,3,3,0.25,7\n",
        PointRules::default(),
    )
    .unwrap();
    assert_eq!((c.uncorrelated, c.sigma.clone()), (1, vec![0.5, 0.5, 0.25]));
}

#[test]
fn german_semicolons_and_decimal_commas() {
    let c = read("vic3d-german.csv");
    assert_eq!((c.rows, c.uncorrelated), (4, 1));
    assert_eq!(c.xy, vec![[1.234, -0.005], [1.474, -0.005], [1.474, 0.235]]);
    assert_eq!(c.z, vec![0.0425, -0.0125, 0.001]);
    assert_eq!(c.sigma, vec![0.0061, 0.0064, 0.0072]);
    assert_eq!(
        c.pixel.unwrap(),
        vec![[27.0, 30.0], [32.0, 30.0], [32.0, 35.0]]
    );
    // With comma separators a decimal comma cannot be, so "1,5" is two fields.
    let e = parse("X,Y,Z\n1;5,2,3\n", PointRules::default()).unwrap_err();
    assert!(e.contains("expected a number, found \"1;5\""), "{e}");
}

#[test]
fn series_reference_or_deformed_coordinates() {
    let c = read("vic3d-series.csv");
    assert_eq!(c.xy, vec![[10.0, 20.0], [10.25, 20.0], [10.0, 20.25]]);
    assert_eq!(c.z, vec![0.5, 0.5, 0.75]);
    let d = read_with("vic3d-series.csv", deformed()).unwrap();
    assert_eq!(
        d.xy,
        vec![
            [10.0 + 0.125, 20.0 - 0.25],
            [10.25 + 0.1, 20.0 - 0.2],
            [10.0 + 0.075, 20.25 - 0.15]
        ]
    );
    assert_eq!(d.z, vec![0.5 + 0.0625, 0.5 + 0.05, 0.75 - 0.0375]);
    assert_eq!(d.uncorrelated, 1);
    // Deformed coordinates need displacements.
    let e = read_with("vic3d9-units.csv", deformed()).unwrap_err();
    assert!(e.contains("vic3d9-units.csv:2:1:"), "{e}");
    assert!(
        e.contains("files.coordinates = \"deformed\" adds the displacements U, V, W"),
        "{e}"
    );
    assert!(e.contains("no \"U\", \"V\", \"W\""), "{e}");
    let e = read_with("aramis-points.csv", deformed()).unwrap_err();
    assert!(e.contains("ARAMIS point exports have none"), "{e}");
    // A displacement of inf on a correlated point is named by its own column.
    let e = parse(
        "X,Y,Z,U,V,W,sigma\n1,1,0,0,0,0,0\n2,1,0,0,0,inf,0\n1,2,0,0,0,0,0\n",
        deformed(),
    )
    .unwrap_err();
    assert!(e.starts_with("s.csv:3:11: column \"W\" is inf"), "{e}");
}

#[test]
fn dice_solution_files() {
    let want_xy = [[-51.25, -37.5], [-51.01, -37.5], [-51.01, -37.26]];
    for name in ["DICe_solution_0001.txt", "DICe_solution_0002.txt"] {
        let c = read(name);
        assert_eq!(c.format, PointFormat::Dice, "{name}");
        assert_eq!((c.rows, c.uncorrelated), (4, 1), "{name}");
        assert_eq!(c.xy, want_xy, "{name}");
        assert_eq!(c.z, vec![0.0125, 0.015625, -0.0078125], "{name}");
        assert_eq!(c.sigma, vec![0.00625, 0.005875, 0.0065], "{name}");
        assert_eq!(
            c.pixel.unwrap(),
            vec![[27.0, 30.0], [32.0, 30.0], [32.0, 35.0]],
            "{name}"
        );
        let d = read_with(name, deformed()).unwrap();
        assert_eq!(d.xy[1], [-51.01 + 0.0011, -37.5 + 0.0021], "{name}");
        assert_eq!(d.z[2], -0.0078125 - 0.00032, "{name}");
    }
}

#[test]
fn aramis_point_exports() {
    let c = read("aramis-points.csv");
    assert_eq!(c.format, PointFormat::Aramis);
    assert_eq!((c.rows, c.uncorrelated), (4, 1));
    assert_eq!(c.xy, vec![[30.5, 40.25], [30.74, 40.25], [30.74, 40.49]]);
    assert_eq!(c.z, vec![-0.0315, -0.0298, -0.0277]);
    assert!(c.sigma.iter().all(|s| s.is_nan()));
    assert!(c.pixel.is_none());
    let opts = ReadOptions {
        keep_mm: None,
        need_pixels: true,
    };
    let e = vic3d::read_points(
        &fixture("aramis-points.csv"),
        &opts,
        &PointRules::default(),
        &Limits::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("carry no image pixel columns"), "{e}");
    // Infinite is not ARAMIS's invalid marker: it is bad input.
    let e = parse(
        "# ID; x_undef [mm]; y_undef [mm]; z_undef [mm]\n1; 1; 1; 0\n2; 2; 1; inf\n3; 1; 2; 0\n",
        PointRules::default(),
    )
    .unwrap_err();
    assert!(
        e.starts_with("s.csv:3:9: column \"z_undef [mm]\" is inf on a valid point"),
        "{e}"
    );
}

#[test]
fn forced_format_reads_only_that_exporter() {
    let force = |format| PointRules {
        format,
        ..PointRules::default()
    };
    assert_eq!(
        read_with("aramis-points.csv", force(PointFormat::Aramis))
            .unwrap()
            .format,
        PointFormat::Aramis
    );
    let e = read_with("vic3d-export.csv", force(PointFormat::Dice)).unwrap_err();
    assert!(
        e.contains(
            "no header row in the first 200 lines: expected the columns of a DICe (MODEL_COORDINATES_X, MODEL_COORDINATES_Y, MODEL_COORDINATES_Z) export as files.format = \"dice\" says"
        ),
        "{e}"
    );
    // The file is quoted only as far as its first few dozen characters.
    assert!(
        e.ends_with(
            "the file starts \" \"X\",  \"Y\",  \"Z\",  \"U\",  \"V\",  \"W\",  \"exx\",  \"ey…\""
        ),
        "{e}"
    );
    let e = read_with("DICe_solution_0001.txt", force(PointFormat::Vic3d)).unwrap_err();
    assert!(e.contains("Vic-3D (X, Y, Z)"), "{e}");
    // Not forced, a file of none of them lists all three.
    let e = parse("a,b,c\n1,2,3\n", PointRules::default()).unwrap_err();
    assert!(
        e.contains("Vic-3D (X, Y, Z) or DICe (MODEL_COORDINATES_X, MODEL_COORDINATES_Y, MODEL_COORDINATES_Z) or ARAMIS (x_undef, y_undef, z_undef) export;"),
        "{e}"
    );
}

#[test]
fn line_ends_separators_and_encodings() {
    for name in ["vic3d-mac.csv", "vic3d-tabs.txt"] {
        let c = read(name);
        assert_eq!(c.rows, 3, "{name}");
        assert_eq!(c.xy, vec![[1.5, 2.5], [1.75, 2.5], [1.5, 2.75]], "{name}");
        assert_eq!(c.z, vec![0.03125, 0.0625, 0.09375], "{name}");
    }
    // CR-only files keep their line numbers in errors.
    let e = parse("X,Y,Z\r1,2,3\r1,x,3\r", PointRules::default()).unwrap_err();
    assert!(e.starts_with("s.csv:3:3:"), "{e}");
    let path = fixture("vic3d-utf16.csv");
    let e = read_with("vic3d-utf16.csv", PointRules::default()).unwrap_err();
    assert_eq!(
        e,
        format!("{}: UTF-16 is not supported, save as UTF-8", path.display())
    );
    // Big-endian, and without a byte-order mark.
    let be: Vec<u8> = [0xfe, 0xff]
        .into_iter()
        .chain("X,Y,Z\n".encode_utf16().flat_map(|u| u.to_be_bytes()))
        .collect();
    let le: Vec<u8> = "X,Y,Z\n1,2,3\n"
        .encode_utf16()
        .flat_map(|u| u.to_le_bytes())
        .collect();
    for bytes in [be, le] {
        let e = vic3d::parse_points(Path::new("u.csv"), &bytes, &ALL, &PointRules::default())
            .unwrap_err()
            .to_string();
        assert_eq!(e, "u.csv: UTF-16 is not supported, save as UTF-8");
    }
    // Latin-1 from a Windows install: the micro sign as one byte.
    let latin1 = b"\"X [mm]\",\"Y [mm]\",\"Z [\xb5m]\"\n1,2,30\n2,2,40\n1,3,50\n";
    let c = vic3d::parse_points(Path::new("l.csv"), latin1, &ALL, &PointRules::default()).unwrap();
    assert_eq!(c.z, vec![0.03, 0.04, 0.05]);
}

#[test]
fn messages_quote_little_and_print_numbers_compactly() {
    let long = "q".repeat(5000);
    let e = parse(&format!("{long}\n1,2,3\n"), PointRules::default()).unwrap_err();
    assert!(e.len() < 400, "{} bytes: {e}", e.len());
    assert!(e.contains(&format!("\"{}…\"", "q".repeat(48))), "{e}");
    let e = parse(
        &format!("X,Y,Z\n1,2,3\n1,2,{long}\n"),
        PointRules::default(),
    )
    .unwrap_err();
    assert!(e.len() < 200 && e.ends_with("…\""), "{e}");
    let e = parse(
        "X,Y,Z\n1e308,1,0\n1e308,1,0.5\n5,5,0\n",
        PointRules::default(),
    )
    .unwrap_err();
    assert_eq!(
        e,
        "s.csv:3:1: duplicate point: X = 1e308, Y = 1 was already given on line 2"
    );
    let e = parse(
        "X,Y,Z\n-4.42238e-05,0.1,0\n-4.42238e-05,0.1,0\n5,5,0\n",
        PointRules::default(),
    )
    .unwrap_err();
    assert!(e.contains("X = -4.42238e-5, Y = 0.1"), "{e}");
}

/// A 30 x 30 lattice of points 0.24 mm apart on the plane `0.01 X - 0.005 Y`, as a CSV, with
/// line `k` (0-based data row) given height `z` instead.
fn plane_csv(edits: &[(usize, &str)]) -> String {
    let mut s = String::from("X,Y,Z,sigma\n");
    for k in 0..900 {
        // 24/100 rather than 0.24 so the coordinates print short (2.4, not 2.4000000000000004)
        let (x, y) = (
            (k % 30) as f64 * 24.0 / 100.0,
            (k / 30) as f64 * 24.0 / 100.0,
        );
        let z = match edits.iter().find(|e| e.0 == k) {
            Some(e) => e.1.to_string(),
            None => format!("{}", 0.01 * x - 0.005 * y),
        };
        s.push_str(&format!("{x},{y},{z},0.01\n"));
    }
    s
}

#[test]
fn absurd_heights_are_an_error_with_their_line_or_dropped() {
    for (z, shown) in [("1e308", "1e308"), ("1e39", "1e39"), ("-1000", "-1000")] {
        let text = plane_csv(&[(100, z)]);
        let e = parse(&text, PointRules::default()).unwrap_err();
        // row 100 is line 102; X = 2.4, Y = 0.72 put Z at column 10
        assert!(
            e.starts_with(&format!(
                "s.csv:102:10: Z = {shown} mm is outside the plausible heights"
            )),
            "{e}"
        );
        assert!(e.contains("files.outliers = \"drop\""), "{e}");
        let c = parse(&text, rules(OutlierPolicy::Drop)).unwrap();
        assert_eq!((c.outliers, c.xy.len()), (1, 899), "{z}");
        assert!(c.z.iter().all(|v| v.abs() < 1.0));
    }
    // Non-finite on a correlated point likewise.
    let text = plane_csv(&[(7, "inf"), (8, "NaN")]);
    let e = parse(&text, PointRules::default()).unwrap_err();
    assert!(e.starts_with("s.csv:9:"), "{e}");
    assert_eq!(
        parse(&text, rules(OutlierPolicy::Drop)).unwrap().outliers,
        2
    );
    // The default range: the median +- the given half-width, edges included.
    let about = |half| PointRules {
        z_range: ZRange::AboutMedian(half),
        outliers: OutlierPolicy::Drop,
        ..PointRules::default()
    };
    let text = "X,Y,Z\n0,0,0\n1,0,0\n2,0,0\n3,0,2\n4,0,-2.5\n";
    assert_eq!(parse(text, about(2.0)).unwrap().outliers, 1);
    assert_eq!(parse(text, about(1.99)).unwrap().outliers, 2);
    assert_eq!(parse(text, about(2.5)).unwrap().outliers, 0);
    let within = PointRules {
        z_range: ZRange::Within([-2.5, 1.0]),
        ..PointRules::default()
    };
    let e = parse(text, within).unwrap_err();
    assert!(
        e.starts_with("s.csv:5:5: Z = 2 mm is outside the plausible heights [-2.5, 1] mm (files.plausible_z_mm = [-2.5, 1])"),
        "{e}"
    );
}

// -------------------------------------------------------------------------------------------
// Through ingest

/// A build of `layers` layers over a 24 x 20-node grid whose surfaces are `surface(layer,
/// role)` as file text; `extra` goes into `[files]`.
fn build(dir: &Path, layers: u32, extra: &str, surface: impl Fn(u32, &str) -> String) -> PathBuf {
    std::fs::create_dir_all(dir.join("layers")).unwrap();
    let files = format!(
        "unfused = \"layers/{{layer:04}}-unfused.csv\"\nfused = \"layers/{{layer:04}}-fused.csv\"\n{extra}"
    );
    std::fs::write(
        dir.join("build.toml"),
        manifest(layers, 24, 20, 60.0, &files),
    )
    .unwrap();
    for l in 1..=layers {
        for role in ["unfused", "fused"] {
            std::fs::write(
                dir.join(format!("layers/{l:04}-{role}.csv")),
                surface(l, role),
            )
            .unwrap();
        }
    }
    dir.to_path_buf()
}

/// The unfused plane and a fused plane 80 um lower, as `csv_surface` writes them (pixel
/// columns, jittered), with row `k` of the unfused surface (if any) replaced by `spike`.
fn planes(spikes: &[(usize, f64)]) -> impl Fn(u32, &str) -> String {
    let spikes = spikes.to_vec();
    move |_, role| {
        let text = csv_surface(24, 20, |x, y| {
            if role == "unfused" {
                0.01 * x - 0.005 * y
            } else {
                -0.08 + 0.002 * x
            }
        });
        if role != "unfused" {
            return text;
        }
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        for &(k, dz) in &spikes {
            // x, y, Z, sigma, X, Y
            let mut f: Vec<String> = lines[k + 1].split(',').map(String::from).collect();
            let z: f64 = f[2].parse().unwrap();
            f[2] = format!("{}", z + dz);
            lines[k + 1] = f.join(",");
        }
        lines.join("\n") + "\n"
    }
}

fn ingest_ok(b: &Path) -> Store {
    let out = b.join("s.zarr");
    let mut opts = IngestOptions::new(&out);
    opts.force = true;
    ingest(b, &opts, &|| {}).unwrap();
    Store::open(&out).unwrap()
}

fn points(store: &Store, layer: u32, role: &str) -> Value {
    store.record(layer).unwrap().provenance["files"][role]["points"].clone()
}

/// Largest departure (um) of the stored unfused surface from the plane, and its no-data share.
fn plane_error_um(store: &Store) -> (f64, f64) {
    let m = store.read_map(Channel::Unfused, 1).unwrap();
    let h = store.header();
    let (mut worst, mut nan) = (0.0f64, 0usize);
    for j in 0..m.ny {
        for i in 0..m.nx {
            let v = m.get(i, j);
            assert!(!v.is_infinite(), "infinity in the store at ({i}, {j})");
            if v.is_nan() {
                nan += 1;
                continue;
            }
            let (x, y) = (h.grid.x_mm(i), h.grid.y_mm(j));
            worst = worst.max((v as f64 - (0.01 * x - 0.005 * y)).abs() * 1000.0);
        }
    }
    (worst, nan as f64 / m.data.len() as f64)
}

/// Row of the `csv_surface` lattice (28 x 24 points) at lattice column `i`, row `j`.
fn at(i: usize, j: usize) -> usize {
    j * 28 + i
}

#[test]
fn spikes_and_a_cluster_are_dropped_before_resampling() {
    let dir = tempfile::tempdir().unwrap();
    let spikes = [
        (at(8, 8), 1.0),
        (at(18, 14), 0.5),
        (at(19, 14), 0.5),
        (at(18, 15), 0.5),
        (at(19, 15), 0.5),
    ];
    let b = build(dir.path(), 1, "", planes(&spikes));
    let store = ingest_ok(&b);
    let p = points(&store, 1, "unfused");
    assert_eq!(p["spikes_dropped"], 5, "{p}");
    assert_eq!(p["outliers_dropped"], 0, "{p}");
    assert_eq!(p["used"], 28 * 24 - 5, "{p}");
    assert_eq!(p["format"], "vic3d", "{p}");
    assert_eq!(points(&store, 1, "fused")["spikes_dropped"], 0);
    let (worst, nan) = plane_error_um(&store);
    assert!(worst < 0.5, "{worst} um off the plane");
    assert_eq!(nan, 0.0);
    // Kept, the same spikes ring through the cubic interpolant.
    let b = build(dir.path(), 1, "spikes = \"keep\"", planes(&spikes));
    let store = ingest_ok(&b);
    assert_eq!(points(&store, 1, "unfused")["spikes_dropped"], 0);
    let (worst, _) = plane_error_um(&store);
    assert!(worst > 100.0, "{worst} um");
}

#[test]
fn a_1000_mm_spike_is_an_error_or_an_outlier_and_a_step_stays() {
    let dir = tempfile::tempdir().unwrap();
    let b = build(dir.path(), 1, "", planes(&[(at(8, 8), 1000.0)]));
    let (code, _, e) = run(&[
        "ingest",
        b.to_str().unwrap(),
        "--out",
        b.join("s.zarr").to_str().unwrap(),
    ]);
    assert_eq!(code, 1, "{e}");
    // data row 8 * 28 + 8 is line 234; the Z field starts after "x,y," (pixels 67,67)
    assert!(e.contains("0001-unfused.csv:234:7: Z = 1000"), "{e}");
    let b = build(
        dir.path(),
        1,
        "outliers = \"drop\"",
        planes(&[(at(8, 8), 1000.0)]),
    );
    let store = ingest_ok(&b);
    let p = points(&store, 1, "unfused");
    assert_eq!(
        (p["outliers_dropped"].clone(), p["spikes_dropped"].clone()),
        (1.into(), 0.into())
    );
    let (worst, nan) = plane_error_um(&store);
    assert!(worst < 0.5 && nan == 0.0, "{worst} um, {nan}");
    // A real 100 um step across the surface: nothing is dropped, both sides keep their level.
    let step = |_: u32, role: &str| {
        csv_surface(24, 20, |x, _| {
            let base = if role == "fused" { -0.08 } else { 0.0 };
            if x > 2.9 { base - 0.1 } else { base }
        })
    };
    let b = build(dir.path(), 1, "", step);
    let store = ingest_ok(&b);
    for role in ["unfused", "fused"] {
        assert_eq!(points(&store, 1, role)["spikes_dropped"], 0, "{role}");
    }
    let m = store.read_map(Channel::Unfused, 1).unwrap();
    assert!((m.get(5, 10) - 0.0).abs() < 1e-6 && (m.get(18, 10) + 0.1).abs() < 1e-6);
}

#[test]
fn store_never_holds_infinities_from_absurd_values() {
    let dir = tempfile::tempdir().unwrap();
    for z in ["1e308", "1e39", "inf"] {
        let surface = |_: u32, role: &str| {
            let mut text = planes(&[])(1, role);
            if role == "unfused" {
                let mut lines: Vec<String> = text.lines().map(String::from).collect();
                let mut f: Vec<String> = lines[at(5, 5) + 1].split(',').map(String::from).collect();
                f[2] = z.to_string();
                lines[at(5, 5) + 1] = f.join(",");
                text = lines.join("\n") + "\n";
            }
            text
        };
        let b = build(dir.path(), 1, "", surface);
        let out = b.join("s.zarr");
        let mut opts = IngestOptions::new(&out);
        opts.force = true;
        let e = ingest(&b, &opts, &|| {}).unwrap_err().to_string();
        assert!(e.contains("0001-unfused.csv:147:"), "{z}: {e}");
        let b = build(dir.path(), 1, "outliers = \"drop\"", surface);
        let store = ingest_ok(&b);
        assert_eq!(points(&store, 1, "unfused")["outliers_dropped"], 1, "{z}");
        let (worst, nan) = plane_error_um(&store);
        assert!(worst < 0.5 && nan == 0.0, "{z}: {worst} um, {nan} no data");
        for ch in Channel::ALL {
            if let Ok(m) = store.read_map(ch, 1) {
                assert!(m.data.iter().all(|v| !v.is_infinite()), "{z}: {ch:?}");
            }
        }
    }
}

#[test]
fn height_maps_with_infinities() {
    let dir = tempfile::tempdir().unwrap();
    let (nx, ny) = (6, 4);
    let mut u = Map2::filled(nx, ny, 0.01);
    u.set(2, 1, f32::INFINITY);
    let f = Map2::filled(nx, ny, -0.05);
    tiffio::write_f32_map(&dir.path().join("u1.tif"), &u).unwrap();
    tiffio::write_f32_map(&dir.path().join("f1.tif"), &f).unwrap();
    let files = "unfused = \"u{layer}.tif\"\nfused = \"f{layer}.tif\"";
    std::fs::write(
        dir.path().join("build.toml"),
        manifest(1, nx, ny, 60.0, files),
    )
    .unwrap();
    let out = dir.path().join("s.zarr");
    let e = ingest(dir.path(), &IngestOptions::new(&out), &|| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("u1.tif: value inf mm at pixel (2, 1) is outside the plausible heights"),
        "{e}"
    );
    std::fs::write(
        dir.path().join("build.toml"),
        manifest(1, nx, ny, 60.0, &format!("{files}\noutliers = \"drop\"")),
    )
    .unwrap();
    let mut opts = IngestOptions::new(&out);
    opts.force = true;
    ingest(dir.path(), &opts, &|| {}).unwrap();
    let store = Store::open(&out).unwrap();
    let m = store.read_map(Channel::Unfused, 1).unwrap();
    assert!(m.get(2, 1).is_nan() && m.get(3, 1) == 0.01);
    assert_eq!(
        store.record(1).unwrap().provenance["files"]["unfused"]["outliers_dropped"],
        1
    );
}

#[test]
fn a_clean_synthetic_build_loses_no_real_feature() {
    // Narrow walls (the 0.24 mm comb), pockets, ridges, the gouge, part steps of 60-200 um
    // and 2.5 um of noise: the spike filter must leave every point.
    let dir = tempfile::tempdir().unwrap();
    let params = SynthParams {
        layers: 2,
        images: false,
        ..SynthParams::default()
    };
    synth::synth(dir.path(), &params, &|| {}).unwrap();
    let store = ingest_ok(dir.path());
    for layer in 1..=2 {
        for role in ["unfused", "fused"] {
            let p = points(&store, layer, role);
            assert_eq!(p["spikes_dropped"], 0, "layer {layer} {role}: {p}");
            assert_eq!(p["outliers_dropped"], 0, "layer {layer} {role}: {p}");
        }
    }
}

#[test]
fn deformed_coordinates_and_dice_files_through_ingest() {
    let dir = tempfile::tempdir().unwrap();
    // Vic-3D series: the reference shape is flat, W lifts it by 30 um per layer.
    let series = |l: u32, _: &str| {
        let mut s = String::from("\"X\",\"Y\",\"Z\",\"U\",\"V\",\"W\",\"sigma\"\n");
        for j in 0..24 {
            for i in 0..28 {
                let (x, y) = ((i as f64 - 2.0) * 0.24, (j as f64 - 2.0) * 0.24);
                s.push_str(&format!("{x},{y},0.001,0,0,{},0.01\n", 0.03 * l as f64));
            }
        }
        s
    };
    let b = build(dir.path(), 2, "coordinates = \"deformed\"", series);
    let store = ingest_ok(&b);
    let m = store.read_map(Channel::Unfused, 2).unwrap();
    assert!((m.get(7, 7) as f64 - 0.061).abs() < 1e-6, "{}", m.get(7, 7));
    let b = build(dir.path(), 2, "", series);
    let store = ingest_ok(&b);
    assert!((store.read_map(Channel::Unfused, 2).unwrap().get(7, 7) - 0.001).abs() < 1e-6);
    // Deformed asked of files without displacements: an error naming the file.
    let b = build(dir.path(), 1, "coordinates = \"deformed\"", planes(&[]));
    let (code, _, e) = run(&[
        "ingest",
        b.to_str().unwrap(),
        "--out",
        b.join("s.zarr").to_str().unwrap(),
        "--force",
    ]);
    assert_eq!(code, 1, "{e}");
    assert!(
        e.contains("-unfused.csv:1:1: files.coordinates = \"deformed\""),
        "{e}"
    );

    // DICe solution files named .txt, read by their header.
    let dice = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dice.path().join("dice")).unwrap();
    let files = "unfused = \"dice/DICe_solution_u{layer}.txt\"\nfused = \"dice/DICe_solution_f{layer}.txt\"";
    std::fs::write(
        dice.path().join("build.toml"),
        manifest(1, 24, 20, 60.0, files),
    )
    .unwrap();
    for (role, z0) in [("u", 0.02), ("f", -0.06)] {
        let mut s = String::from(
            "***\n*** DICe\n***\nSUBSET_ID,COORDINATE_X,COORDINATE_Y,MODEL_COORDINATES_X,MODEL_COORDINATES_Y,MODEL_COORDINATES_Z,SIGMA\n",
        );
        for j in 0..24 {
            for i in 0..28 {
                let (x, y) = ((i as f64 - 2.0) * 0.24, (j as f64 - 2.0) * 0.24);
                s.push_str(&format!(
                    "{},{:.4E},{:.4E},{x:.4E},{y:.4E},{:.4E},{:.4E}\n",
                    j * 28 + i,
                    (5 * i + 27) as f64,
                    (5 * j + 27) as f64,
                    z0 + 0.001 * x,
                    if i == 5 && j == 5 { -1.0 } else { 0.01 }
                ));
            }
        }
        std::fs::write(
            dice.path().join(format!("dice/DICe_solution_{role}1.txt")),
            s,
        )
        .unwrap();
    }
    let store = ingest_ok(dice.path());
    let p = points(&store, 1, "unfused");
    assert_eq!(
        (p["format"].clone(), p["uncorrelated"].clone()),
        ("dice".into(), 1.into())
    );
    let m = store.read_map(Channel::Fused, 1).unwrap();
    let x = store.header().grid.x_mm(10);
    assert!((m.get(10, 3) as f64 - (-0.06 + 0.001 * x)).abs() < 1e-5);
    // Forced to another format, the same files are refused.
    std::fs::write(
        dice.path().join("build.toml"),
        manifest(1, 24, 20, 60.0, &format!("{files}\nformat = \"aramis\"")),
    )
    .unwrap();
    let mut opts = IngestOptions::new(dice.path().join("s.zarr"));
    opts.force = true;
    let e = ingest(dice.path(), &opts, &|| {}).unwrap_err().to_string();
    assert!(e.contains("as files.format = \"aramis\" says"), "{e}");
}

#[test]
fn manifest_keys_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    for (extra, needle) in [
        ("format = \"gom\"", "unknown variant `gom`"),
        ("coordinates = \"reference\"", "unknown variant `reference`"),
        ("outliers = \"ignore\"", "unknown variant `ignore`"),
        ("spikes = \"filter\"", "unknown variant `filter`"),
        (
            "plausible_z_mm = [1.0, -1.0]",
            "files.plausible_z_mm must be [lo, hi]",
        ),
        (
            "plausible_z_mm = [-1e308, 1.0]",
            "within +-1e6, got [-1e308, 1]",
        ),
    ] {
        let b = build(dir.path(), 1, extra, planes(&[]));
        let e = Manifest::load(&b.join("build.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("build.toml") && e.contains(needle),
            "{extra}: {e}"
        );
    }
}

#[test]
fn patterns_may_not_leave_the_build_directory() {
    let dir = tempfile::tempdir().unwrap();
    let b = dir.path().join("build");
    build(&b, 1, "", planes(&[]));
    let toml = std::fs::read_to_string(b.join("build.toml")).unwrap();
    let load = || Manifest::load(&b.join("build.toml")).map_err(|e| e.to_string());
    for (from, to, needle) in [
        (
            "\"layers/{layer:04}-unfused.csv\"",
            "\"../elsewhere/{layer:04}-unfused.csv\"",
            "files.unfused = \"../elsewhere/{layer:04}-unfused.csv\": '..' leaves the build directory",
        ),
        (
            "\"layers/{layer:04}-fused.csv\"",
            "\"/tmp/{layer:04}-fused.csv\"",
            "files.fused = \"/tmp/{layer:04}-fused.csv\": an absolute path",
        ),
        (
            "\"layers/{layer:04}-fused.csv\"",
            "\"layers/../../{layer:04}-fused.csv\"",
            "'..' leaves the build directory",
        ),
    ] {
        std::fs::write(b.join("build.toml"), toml.replace(from, to)).unwrap();
        let e = load().unwrap_err();
        assert!(
            e.starts_with(&format!("{}: ", b.join("build.toml").display())),
            "{e}"
        );
        assert!(e.contains(needle), "{e}");
    }
    std::fs::write(b.join("build.toml"), &toml).unwrap();
    assert!(load().is_ok());
    // A symbolic link inside the build directory pointing inside it is fine...
    let outside = dir.path().join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::rename(b.join("layers/0001-fused.csv"), b.join("fused.csv")).unwrap();
    std::os::unix::fs::symlink(b.join("fused.csv"), b.join("layers/0001-fused.csv")).unwrap();
    assert!(load().is_ok(), "{:?}", load());
    // ...one to a file outside is not...
    std::fs::rename(b.join("fused.csv"), outside.join("fused.csv")).unwrap();
    std::fs::remove_file(b.join("layers/0001-fused.csv")).unwrap();
    std::os::unix::fs::symlink(outside.join("fused.csv"), b.join("layers/0001-fused.csv")).unwrap();
    let e = load().unwrap_err();
    assert!(
        e.contains("files.fused = \"layers/{layer:04}-fused.csv\": layers/0001-fused.csv leads out of the build directory"),
        "{e}"
    );
    // ...nor is a linked directory.
    std::fs::remove_file(b.join("layers/0001-fused.csv")).unwrap();
    std::fs::rename(
        b.join("layers/0001-unfused.csv"),
        outside.join("0001-unfused.csv"),
    )
    .unwrap();
    std::fs::rename(outside.join("fused.csv"), outside.join("0001-fused.csv")).unwrap();
    std::fs::remove_dir(b.join("layers")).unwrap();
    std::os::unix::fs::symlink(&outside, b.join("layers")).unwrap();
    let e = load().unwrap_err();
    assert!(
        e.contains("files.unfused") && e.contains("symbolic link"),
        "{e}"
    );
    let (code, _, e) = run(&[
        "ingest",
        b.to_str().unwrap(),
        "--out",
        dir.path().join("s.zarr").to_str().unwrap(),
    ]);
    assert_eq!(code, 1, "{e}");
    assert!(
        e.contains("build.toml") && e.contains("leads out of the build directory"),
        "{e}"
    );
}
