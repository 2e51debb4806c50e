//! `stereoct export`: every format's files checked byte by byte against what its readers
//! require, values read back against the store, and the failure paths (bad arguments,
//! ranges that cut data, overwrites, a store that breaks mid-export).

#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use std::fs;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};
use stereoct_engine::export::{
    self, Dtype, ExportError, ExportOptions, ExportSummary, Format, ValueMapping,
};
use stereoct_ingest::store::{Channel, LayerData, Store, StoreHeader};
use stereoct_ingest::{Grid, Map2, Mask2};

mod common;

const NX: usize = 13;
const NY: usize = 7;
/// The store holds layers 3..=6: slice k is layer 3 + k, at z = (layer - 1) * 0.06 mm.
const FIRST: u32 = 3;
const LAST: u32 = 6;
const ORIGIN: [f64; 2] = [1.5, -2.25];

/// The value the test store holds (f64 rounded once to f32), NaN = no data.
fn expected(ch: Channel, layer: u32, x: usize, y: usize) -> f32 {
    let z = (layer - FIRST) as usize;
    let (xf, yf, zf) = (x as f64, y as f64, z as f64);
    let hole = (x + 2 * y + z).is_multiple_of(11);
    let unfused = 0.001 * xf - 0.002 * yf + 0.01 * zf;
    let thickness = 0.03 + 0.01 * xf - 0.004 * yf + 0.003 * zf;
    let densification = 0.1 + 0.001 * yf;
    let v = match ch {
        Channel::Unfused if hole => f64::NAN,
        Channel::Unfused => unfused,
        Channel::Fused if hole => f64::NAN,
        Channel::Fused => unfused - 0.05,
        Channel::Thickness if (x * y + z) % 9 == 4 => f64::NAN,
        Channel::Thickness => thickness,
        Channel::Densification => densification,
        Channel::FusedThickness => thickness - densification,
        Channel::Height if z == 0 => f64::NAN,
        Channel::Height => 0.06 * (zf + 1.0) + 0.0005 * xf,
        Channel::Geometry => {
            let part = (3..8 + z).contains(&x) && (2..5).contains(&y);
            return if part { 255.0 } else { 0.0 };
        }
    };
    v as f32
}

/// Every voxel of a channel over `layers`, z-major, x fastest.
fn expected_volume(ch: Channel, layers: std::ops::RangeInclusive<u32>) -> Vec<f32> {
    let mut v = Vec::new();
    for l in layers {
        for y in 0..NY {
            for x in 0..NX {
                v.push(expected(ch, l, x, y));
            }
        }
    }
    v
}

fn build_store(path: &Path, layers: &[u32]) -> Store {
    build_store_of(path, layers, expected)
}

/// A store of layers `layers` holding `value(channel, layer, x, y)`.
fn build_store_of(
    path: &Path,
    layers: &[u32],
    value: impl Fn(Channel, u32, usize, usize) -> f32 + Copy,
) -> Store {
    let grid = Grid {
        origin_mm: ORIGIN,
        spacing_mm: 0.24,
        nx: NX,
        ny: NY,
    };
    let header = StoreHeader {
        grid,
        layer_spacing_mm: 0.06,
        first_layer: FIRST,
        manifest: json!({"name": "export test"}),
        calibration: json!({}),
    };
    let mut store = Store::create(path, header, false).unwrap();
    for &layer in layers {
        let map = |ch: Channel| Map2 {
            nx: NX,
            ny: NY,
            data: (0..NY)
                .flat_map(|y| (0..NX).map(move |x| value(ch, layer, x, y)))
                .collect(),
        };
        let data = LayerData {
            layer,
            unfused: map(Channel::Unfused),
            fused: map(Channel::Fused),
            thickness: map(Channel::Thickness),
            densification: map(Channel::Densification),
            fused_thickness: map(Channel::FusedThickness),
            height: map(Channel::Height),
            geometry: Mask2 {
                nx: NX,
                ny: NY,
                data: map(Channel::Geometry)
                    .data
                    .iter()
                    .map(|&v| v as u8)
                    .collect(),
            },
        };
        store.write_layer(&data, json!({"layer": layer})).unwrap();
    }
    Store::open(path).unwrap()
}

struct Fixture {
    dir: tempfile::TempDir,
    store: Store,
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let store = build_store(&dir.path().join("s.zarr"), &[3, 4, 5, 6]);
    Fixture { dir, store }
}

impl Fixture {
    fn out(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    fn export(&self, opts: &ExportOptions) -> ExportSummary {
        export::export(&self.store, opts).unwrap()
    }

    /// Names of the files beside the store, sorted (the store itself excluded).
    fn outputs(&self) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(self.dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n != "s.zarr")
            .collect();
        v.sort();
        v
    }
}

fn opts(format: Format, out: &Path) -> ExportOptions {
    ExportOptions::new(format, out)
}

fn with(mut o: ExportOptions, f: impl FnOnce(&mut ExportOptions)) -> ExportOptions {
    f(&mut o);
    o
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn u16s(bytes: &[u8]) -> Vec<u16> {
    bytes
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn u64_at(bytes: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap())
}

fn i32_at(bytes: &[u8], at: usize) -> i32 {
    i32::from_le_bytes(bytes[at..at + 4].try_into().unwrap())
}

/// Float data equal bit for bit where there is data, NaN exactly where the store has none.
fn assert_same_f32(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (k, (g, w)) in got.iter().zip(want).enumerate() {
        if w.is_nan() {
            assert!(g.is_nan(), "{what}[{k}]: {g} where the store has no data");
        } else {
            assert_eq!(g.to_bits(), w.to_bits(), "{what}[{k}]: {g} != {w}");
        }
    }
}

/// The span of `values` (mm, NaN skipped) rounded outward to whole 10 um, in um: the range
/// an integer export maps when none is given.
fn span_um(values: &[f32]) -> (f64, f64) {
    let data = values.iter().filter(|v| !v.is_nan()).map(|&v| f64::from(v));
    let lo = data.clone().fold(f64::INFINITY, f64::min);
    let hi = data.fold(f64::NEG_INFINITY, f64::max);
    (
        (lo * 1000.0 / 10.0).floor() * 10.0,
        (hi * 1000.0 / 10.0).ceil() * 10.0,
    )
}

/// Integers decoded with `lo + (p - 1) * step` within half a step; 0 exactly for no data.
fn assert_quantised(stored: &[u32], want: &[f32], lo_mm: f64, step_mm: f64, max: u32) {
    assert_eq!(stored.len(), want.len());
    let mut data = 0;
    for (k, (&p, &w)) in stored.iter().zip(want).enumerate() {
        if w.is_nan() {
            assert_eq!(p, 0, "voxel {k}: no data must be stored as 0");
            continue;
        }
        assert!((1..=max).contains(&p), "voxel {k}: stored {p}");
        let back = lo_mm + f64::from(p - 1) * step_mm;
        assert!(
            (back - f64::from(w)).abs() <= step_mm / 2.0 + 1e-7,
            "voxel {k}: {w} came back as {back} (step {step_mm})"
        );
        data += 1;
    }
    assert!(data > 0);
}

// ---------------------------------------------------------------------------------------
// Drishti

/// The text of `<name>...</name>` in a Drishti header; panics when absent.
fn tag<'a>(text: &'a str, name: &str) -> &'a str {
    let open = format!("<{name}>");
    let close = format!("</{name}>");
    let start = text
        .find(&open)
        .unwrap_or_else(|| panic!("no <{name}> in\n{text}"))
        + open.len();
    let end = text[start..].find(&close).unwrap() + start;
    &text[start..end]
}

fn numbers(s: &str) -> Vec<f64> {
    s.split_whitespace().map(|t| t.parse().unwrap()).collect()
}

/// Checks a `.pvl.nc` pair the way Drishti's reader does and returns (header, voxels).
fn check_drishti(path: &Path, bytes_per_voxel: usize, nz: usize) -> (String, Vec<u8>) {
    let text = fs::read_to_string(path).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "<!DOCTYPE Drishti_Header>");
    assert_eq!(
        lines[1], "<PvlDotNcFileHeader>",
        "line 2 must be exactly this"
    );
    assert!(!text.contains("<?xml"));
    assert!(text.trim_end().ends_with("</PvlDotNcFileHeader>"));
    assert_eq!(tag(&text, "rawfile"), "");
    assert_eq!(
        numbers(tag(&text, "gridsize")),
        [nz as f64, NY as f64, NX as f64]
    );
    assert_eq!(numbers(tag(&text, "voxelsize")), [0.24, 0.24, 0.06]);
    assert_eq!(tag(&text, "voxelunit"), "millimeter");
    let slab: usize = tag(&text, "slabsize").parse().unwrap();
    assert!(slab > nz, "one slab holds every slice");
    let want_type = if bytes_per_voxel == 2 {
        "unsigned short"
    } else {
        "unsigned char"
    };
    assert_eq!(tag(&text, "pvlvoxeltype"), want_type);
    let rawmap = numbers(tag(&text, "rawmap"));
    let pvlmap = numbers(tag(&text, "pvlmap"));
    assert_eq!(rawmap.len(), pvlmap.len());
    assert!(rawmap.len() >= 2);
    assert!(rawmap.windows(2).all(|w| w[0] < w[1]));
    assert!(pvlmap.windows(2).all(|w| w[0] < w[1]));
    assert!(pvlmap.iter().all(|&p| p == p.round() && p >= 0.0));

    let data_path = PathBuf::from(format!("{}.001", path.display()));
    let data = fs::read(&data_path).unwrap();
    let n = nz * NY * NX;
    assert_eq!(data.len(), 13 + n * bytes_per_voxel, "exact .001 size");
    assert_eq!(data[0], if bytes_per_voxel == 2 { 2 } else { 0 });
    assert_eq!(i32_at(&data, 1), nz as i32);
    assert_eq!(i32_at(&data, 5), NY as i32);
    assert_eq!(i32_at(&data, 9), NX as i32);
    (text, data[13..].to_vec())
}

#[test]
fn drishti_channels_follow_the_reader_rules_on_one_grid() {
    let fx = fixture();
    let out = fx.out("vol.pvl.nc");
    let s = fx.export(&with(opts(Format::Drishti, &out), |o| {
        o.channels = vec![Channel::Thickness, Channel::Fused, Channel::Geometry];
    }));
    assert_eq!(s.dims, [NX, NY, 4]);
    assert_eq!(
        fx.outputs(),
        [
            "vol-fused.pvl.nc",
            "vol-fused.pvl.nc.001",
            "vol-geometry.pvl.nc",
            "vol-geometry.pvl.nc.001",
            "vol-thickness.pvl.nc",
            "vol-thickness.pvl.nc.001",
        ]
    );
    let mut grids = Vec::new();
    for ch in [Channel::Thickness, Channel::Fused] {
        let (text, data) = check_drishti(&fx.out(&format!("vol-{ch}.pvl.nc")), 1, 4);
        grids.push(tag(&text, "gridsize").to_string());
        assert_eq!(tag(&text, "voxeltype"), "float");
        let (lo, hi) = span_um(&expected_volume(ch, FIRST..=LAST));
        assert_eq!(numbers(tag(&text, "rawmap")), [lo / 1000.0, hi / 1000.0]);
        assert_eq!(numbers(tag(&text, "pvlmap")), [1.0, 255.0]);
        let desc = tag(&text, "description");
        assert!(desc.contains("0 = no data"), "{desc}");
        assert!(desc.contains(ch.name()), "{desc}");
        let stored: Vec<u32> = data.iter().map(|&b| u32::from(b)).collect();
        let step = (hi - lo) / 1000.0 / 254.0;
        assert_quantised(
            &stored,
            &expected_volume(ch, FIRST..=LAST),
            lo / 1000.0,
            step,
            255,
        );
    }
    let (text, data) = check_drishti(&fx.out("vol-geometry.pvl.nc"), 1, 4);
    grids.push(tag(&text, "gridsize").to_string());
    assert_eq!(numbers(tag(&text, "rawmap")), [0.0, 255.0]);
    let want: Vec<u8> = expected_volume(Channel::Geometry, FIRST..=LAST)
        .iter()
        .map(|&v| v as u8)
        .collect();
    assert_eq!(data, want);
    assert!(grids.iter().all(|g| g == &grids[0]), "{grids:?}");
    // The summary says the same.
    let thick = &s.volumes[0];
    assert_eq!(thick.channel, Channel::Thickness);
    let no_data = expected_volume(Channel::Thickness, FIRST..=LAST)
        .iter()
        .filter(|v| v.is_nan())
        .count();
    assert!(no_data > 0);
    assert_eq!(thick.no_data_voxels, no_data as u64);
    assert!(matches!(
        thick.mapping,
        ValueMapping::Linear { no_data: 0, .. }
    ));
}

#[test]
fn drishti_u16_with_a_given_range() {
    let fx = fixture();
    let out = fx.out("t16.pvl.nc");
    fx.export(&with(opts(Format::Drishti, &out), |o| {
        o.dtype = Some(Dtype::U16);
        o.range_um = Some((-50.0, 250.0));
        o.layers = Some((4, 5));
    }));
    let (text, data) = check_drishti(&out, 2, 2);
    assert_eq!(numbers(tag(&text, "rawmap")), [-0.05, 0.25]);
    assert_eq!(numbers(tag(&text, "pvlmap")), [1.0, 65535.0]);
    let stored: Vec<u32> = u16s(&data).into_iter().map(u32::from).collect();
    assert_quantised(
        &stored,
        &expected_volume(Channel::Thickness, 4..=5),
        -0.05,
        0.3 / 65534.0,
        65535,
    );
}

#[test]
fn drishti_refuses_float_and_more_than_four_volumes() {
    let fx = fixture();
    let out = fx.out("v.pvl.nc");
    let err = export::export(
        &fx.store,
        &with(opts(Format::Drishti, &out), |o| o.dtype = Some(Dtype::F32)),
    )
    .unwrap_err();
    assert!(
        err.is_usage() && err.to_string().contains("8- or 16-bit"),
        "{err}"
    );
    let err = export::export(
        &fx.store,
        &with(opts(Format::Drishti, &out), |o| {
            o.channels = Channel::ALL[..5].to_vec();
        }),
    )
    .unwrap_err();
    assert!(
        err.is_usage() && err.to_string().contains("at most 4"),
        "{err}"
    );
    assert!(fx.outputs().is_empty());
}

// ---------------------------------------------------------------------------------------
// VTK

fn attr<'a>(element: &'a str, name: &str) -> &'a str {
    let key = format!(" {name}=\"");
    let start = element
        .find(&key)
        .unwrap_or_else(|| panic!("no {name} in {element}"))
        + key.len();
    let end = element[start..].find('"').unwrap() + start;
    &element[start..end]
}

struct Vti {
    header: String,
    /// Bytes after the `_` of AppendedData.
    appended: Vec<u8>,
    /// (name, type, offset) of each DataArray.
    arrays: Vec<(String, String, usize)>,
}

fn read_vti(path: &Path) -> Vti {
    let bytes = fs::read(path).unwrap();
    let marker = b"<AppendedData encoding=\"raw\">";
    let at = bytes
        .windows(marker.len())
        .position(|w| w == marker)
        .unwrap();
    let underscore = at + bytes[at..].iter().position(|&b| b == b'_').unwrap();
    let header = String::from_utf8(bytes[..underscore].to_vec()).unwrap();
    assert!(bytes.ends_with(b"</AppendedData>\n</VTKFile>\n"));
    let arrays = header
        .split("<DataArray")
        .skip(1)
        .map(|e| {
            let e = &e[..e.find("/>").unwrap()];
            assert_eq!(attr(e, "format"), "appended");
            (
                attr(e, "Name").to_string(),
                attr(e, "type").to_string(),
                attr(e, "offset").trim().parse().unwrap(),
            )
        })
        .collect();
    Vti {
        header,
        appended: bytes[underscore + 1..].to_vec(),
        arrays,
    }
}

#[test]
fn vti_holds_every_channel_and_decodes_to_the_store() {
    let fx = fixture();
    let out = fx.out("all.vti");
    let s = fx.export(&with(opts(Format::Vti, &out), |o| o.layers = Some((4, 6))));
    assert_eq!(s.files.as_slice(), std::slice::from_ref(&out));
    let v = read_vti(&out);
    let file_tag = &v.header[v.header.find("<VTKFile").unwrap()..];
    assert_eq!(attr(file_tag, "type"), "ImageData");
    assert_eq!(attr(file_tag, "header_type"), "UInt64");
    assert_eq!(attr(file_tag, "byte_order"), "LittleEndian");
    assert!(!file_tag[..file_tag.find('>').unwrap()].contains("compressor"));
    let image = &v.header[v.header.find("<ImageData").unwrap()..];
    assert_eq!(
        attr(image, "WholeExtent"),
        format!("0 {} 0 {} 0 2", NX - 1, NY - 1)
    );
    assert_eq!(numbers(attr(image, "Spacing")), [0.24, 0.24, 0.06]);
    let origin = numbers(attr(image, "Origin"));
    assert_eq!(origin[..2], ORIGIN);
    assert!(
        (origin[2] - 3.0 * 0.06).abs() < 1e-12,
        "layer 4 sits at z = 0.18 mm"
    );
    let names: Vec<&str> = v.arrays.iter().map(|a| a.0.as_str()).collect();
    let all: Vec<&str> = Channel::ALL.iter().map(|c| c.name()).collect();
    assert_eq!(names, all);

    let n = NX * NY * 3;
    let mut expected_offset = 0;
    for (name, ty, offset) in &v.arrays {
        let ch = Channel::parse(name).unwrap();
        assert_eq!(
            *offset, expected_offset,
            "{name}: offsets follow each other"
        );
        let size = u64_at(&v.appended, *offset) as usize;
        let body = &v.appended[offset + 8..offset + 8 + size];
        let want = expected_volume(ch, 4..=6);
        if ch == Channel::Geometry {
            assert_eq!(ty, "UInt8");
            assert_eq!(size, n);
            let want: Vec<u8> = want.iter().map(|&v| v as u8).collect();
            assert_eq!(body, want.as_slice());
        } else {
            assert_eq!(ty, "Float32");
            assert_eq!(size, n * 4);
            assert_same_f32(&f32s(body), &want, name);
        }
        expected_offset = offset + 8 + size;
    }
    assert_eq!(
        expected_offset,
        v.appended.len() - "\n  </AppendedData>\n</VTKFile>\n".len()
    );
}

#[test]
fn vti_zlib_blocks_are_laid_out_as_vtk_reads_them() {
    let fx = fixture();
    let out = fx.out("z.vti");
    fx.export(&with(opts(Format::Vti, &out), |o| {
        o.gzip = true;
        o.channels = vec![Channel::Height, Channel::Geometry];
    }));
    let v = read_vti(&out);
    assert!(v.header.contains("compressor=\"vtkZLibDataCompressor\""));
    let tail = "\n  </AppendedData>\n</VTKFile>\n".len();
    let end = v.appended.len() - tail;
    let mut ends = v.arrays.iter().skip(1).map(|a| a.2).collect::<Vec<_>>();
    ends.push(end);
    for ((name, _, offset), end) in v.arrays.iter().zip(ends) {
        let nblocks = u64_at(&v.appended, *offset) as usize;
        let block = u64_at(&v.appended, offset + 8) as usize;
        let last = u64_at(&v.appended, offset + 16);
        assert_eq!(nblocks, 4, "{name}: one block a layer");
        let bytes = if name == "geometry" { 1 } else { 4 };
        assert_eq!(block, NX * NY * bytes);
        assert_eq!(last, 0, "no partial last block");
        let mut at = offset + 24 + 8 * nblocks;
        for b in 0..nblocks {
            let size = u64_at(&v.appended, offset + 24 + 8 * b) as usize;
            // A zlib stream: CMF 0x78 and a header checksum.
            let (cmf, flg) = (v.appended[at], v.appended[at + 1]);
            assert_eq!(cmf, 0x78, "{name} block {b}");
            assert_eq!(((u16::from(cmf) << 8) | u16::from(flg)) % 31, 0);
            at += size;
        }
        assert_eq!(at, end, "{name}: blocks fill the array exactly");
    }
}

// ---------------------------------------------------------------------------------------
// NRRD

/// Header fields, key/values, comment lines, data after the header.
type Nrrd = (
    Vec<(String, String)>,
    Vec<(String, String)>,
    Vec<String>,
    Vec<u8>,
);

fn read_nrrd(bytes: &[u8]) -> Nrrd {
    let end = bytes
        .windows(2)
        .position(|w| w == b"\n\n")
        .map_or(bytes.len(), |p| p + 2);
    let text = String::from_utf8(bytes[..end].to_vec()).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("NRRD0004"));
    let (mut fields, mut kv, mut comments) = (Vec::new(), Vec::new(), Vec::new());
    for line in lines.filter(|l| !l.is_empty()) {
        if let Some(c) = line.strip_prefix('#') {
            comments.push(c.trim().to_string());
        } else if let Some((k, v)) = line.split_once(":=") {
            kv.push((k.to_string(), v.to_string()));
        } else {
            let (k, v) = line.split_once(": ").unwrap();
            fields.push((k.to_string(), v.to_string()));
        }
    }
    (fields, kv, comments, bytes[end..].to_vec())
}

fn field<'a>(fields: &'a [(String, String)], name: &str) -> &'a str {
    &fields
        .iter()
        .find(|(k, _)| k == name)
        .unwrap_or_else(|| panic!("no {name}: in {fields:?}"))
        .1
}

#[test]
fn nrrd_attached_float_header_and_data() {
    let fx = fixture();
    let out = fx.out("t.nrrd");
    fx.export(&opts(Format::Nrrd, &out));
    let (fields, kv, _, data) = read_nrrd(&fs::read(&out).unwrap());
    assert_eq!(field(&fields, "type"), "float");
    assert_eq!(field(&fields, "dimension"), "3");
    assert_eq!(field(&fields, "sizes"), format!("{NX} {NY} 4"));
    assert_eq!(field(&fields, "endian"), "little");
    assert_eq!(field(&fields, "encoding"), "raw");
    assert_eq!(field(&fields, "space"), "left-posterior-superior");
    assert_eq!(
        field(&fields, "space directions"),
        "(0.24,0,0) (0,0.24,0) (0,0,0.06)"
    );
    assert_eq!(field(&fields, "space origin"), "(1.5,-2.25,0.12)");
    assert_eq!(field(&fields, "space units"), "\"mm\" \"mm\" \"mm\"");
    // dimension comes before the per-axis fields, space before the space fields.
    let pos = |name: &str| fields.iter().position(|(k, _)| k == name).unwrap();
    assert!(pos("dimension") < pos("sizes"));
    assert!(pos("space") < pos("space directions") && pos("space") < pos("space origin"));
    assert!(kv.contains(&("stereoct_no_data".to_string(), "NaN".to_string())));
    assert!(kv.contains(&("stereoct_channel".to_string(), "thickness".to_string())));
    assert_same_f32(
        &f32s(&data),
        &expected_volume(Channel::Thickness, FIRST..=LAST),
        "nrrd",
    );
}

#[test]
fn nrrd_detached_u16_records_its_mapping() {
    let fx = fixture();
    let out = fx.out("d.nhdr");
    let s = fx.export(&with(opts(Format::Nrrd, &out), |o| {
        o.channels = vec![Channel::Densification, Channel::Geometry];
        o.dtype = Some(Dtype::U16);
    }));
    assert_eq!(
        fx.outputs(),
        [
            "d-densification.nhdr",
            "d-densification.raw",
            "d-geometry.nhdr",
            "d-geometry.raw",
        ]
    );
    // Data files are moved into place before their headers.
    let pos = |name: &str| s.files.iter().position(|f| f.ends_with(name)).unwrap();
    assert!(pos("d-densification.raw") < pos("d-densification.nhdr"));
    let header = fs::read(fx.out("d-densification.nhdr")).unwrap();
    let (fields, kv, comments, rest) = read_nrrd(&header);
    assert!(rest.is_empty());
    assert_eq!(field(&fields, "type"), "uint16");
    assert_eq!(field(&fields, "data file"), "d-densification.raw");
    assert!(comments.iter().any(|c| c.starts_with("value mapping:")));
    let get = |k: &str| kv.iter().find(|(key, _)| key == k).unwrap().1.clone();
    assert_eq!(get("stereoct_no_data"), "0");
    // Densification spans 100..106 um: mapped as 100..110 um.
    assert_eq!(get("stereoct_range_mm"), "0.1 0.11");
    assert_eq!(get("stereoct_stored_range"), "1 65535");
    let stored: Vec<u32> = u16s(&fs::read(fx.out("d-densification.raw")).unwrap())
        .into_iter()
        .map(u32::from)
        .collect();
    assert_quantised(
        &stored,
        &expected_volume(Channel::Densification, FIRST..=LAST),
        0.1,
        0.01 / 65534.0,
        65535,
    );
    let (gfields, _, _, _) = read_nrrd(&fs::read(fx.out("d-geometry.nhdr")).unwrap());
    assert_eq!(field(&gfields, "type"), "uint8", "geometry stays 8-bit");
}

// ---------------------------------------------------------------------------------------
// TIFF

#[test]
fn tiff_stack_is_an_imagej_hyperstack_with_contiguous_pages() {
    use tiff::decoder::{Decoder, DecodingResult};
    use tiff::tags::Tag;

    let fx = fixture();
    let out = fx.out("t.tif");
    fx.export(&opts(Format::Tiff, &out));
    let bytes = fs::read(&out).unwrap();
    let mut d = Decoder::new(std::io::Cursor::new(bytes)).unwrap();
    let desc = d.get_tag_ascii_string(Tag::ImageDescription).unwrap();
    assert!(
        desc.starts_with("ImageJ=1.11a\nimages=4\nslices=4\nunit=mm\nspacing=0.06\nloop=false\n"),
        "{desc:?}"
    );
    let (lo, hi) = desc
        .lines()
        .find_map(|l| l.strip_prefix("min="))
        .zip(desc.lines().find_map(|l| l.strip_prefix("max=")))
        .unwrap();
    let want = expected_volume(Channel::Thickness, FIRST..=LAST);
    let finite = want.iter().filter(|v| !v.is_nan());
    let (wlo, whi) = finite.fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!((lo.parse::<f64>().unwrap() - f64::from(wlo)).abs() < 1e-9);
    assert!((hi.parse::<f64>().unwrap() - f64::from(whi)).abs() < 1e-9);
    assert!(desc.contains("stereoct_no_data=NaN\n"));

    let page = NX * NY * 4;
    let mut first_strip = None;
    let mut pages = 0;
    loop {
        assert_eq!(d.dimensions().unwrap(), (NX as u32, NY as u32));
        assert_eq!(
            d.get_tag(Tag::XResolution).unwrap(),
            tiff::decoder::ifd::Value::Rational(25, 6),
            "1 / 0.24 pixels per mm"
        );
        assert_eq!(d.get_tag_u32(Tag::ResolutionUnit).unwrap(), 1);
        assert_eq!(d.get_tag_u32(Tag::SampleFormat).unwrap(), 3);
        let strips = d.get_tag_u32_vec(Tag::StripOffsets).unwrap();
        assert_eq!(strips.len(), 1);
        let first = *first_strip.get_or_insert(strips[0] as usize);
        assert_eq!(
            strips[0] as usize,
            first + pages * page,
            "pages back to back"
        );
        let DecodingResult::F32(img) = d.read_image().unwrap() else {
            panic!("not float32");
        };
        assert_same_f32(
            &img,
            &want[pages * NX * NY..(pages + 1) * NX * NY],
            &format!("page {pages}"),
        );
        pages += 1;
        if !d.more_images() {
            break;
        }
        d.next_image().unwrap();
    }
    assert_eq!(pages, 4);
}

#[test]
fn tiff_u8_carries_an_imagej_calibration() {
    use tiff::decoder::{Decoder, DecodingResult};
    use tiff::tags::Tag;

    let fx = fixture();
    let out = fx.out("c.tiff");
    fx.export(&with(opts(Format::Tiff, &out), |o| {
        o.dtype = Some(Dtype::U8);
        o.channels = vec![Channel::Unfused];
    }));
    let mut d = Decoder::new(fs::File::open(&out).unwrap()).unwrap();
    let desc = d.get_tag_ascii_string(Tag::ImageDescription).unwrap();
    let key = |k: &str| -> f64 {
        desc.lines()
            .find_map(|l| l.strip_prefix(&format!("{k}=")))
            .unwrap()
            .parse()
            .unwrap()
    };
    assert_eq!(key("cf"), 0.0);
    let want = expected_volume(Channel::Unfused, FIRST..=LAST);
    let (lo, hi) = span_um(&want);
    let (lo, hi) = (lo / 1000.0, hi / 1000.0);
    let step = (hi - lo) / 254.0;
    assert!((key("c1") - step).abs() < 1e-12);
    assert!(
        (key("c0") - (lo - step)).abs() < 1e-12,
        "value = c0 + c1 * p"
    );
    assert!(desc.contains("vunit=mm\n") && desc.contains("stereoct_no_data=0\n"));
    let mut stored = Vec::new();
    loop {
        let DecodingResult::U8(img) = d.read_image().unwrap() else {
            panic!("not u8");
        };
        stored.extend(img.into_iter().map(u32::from));
        if !d.more_images() {
            break;
        }
        d.next_image().unwrap();
    }
    assert_quantised(&stored, &want, lo, step, 255);
}

// ---------------------------------------------------------------------------------------
// raw

#[test]
fn raw_sidecar_describes_the_voxels() {
    let fx = fixture();
    let out = fx.out("h.raw");
    fx.export(&with(opts(Format::Raw, &out), |o| {
        o.channels = vec![Channel::Height];
        o.layers = Some((5, 6));
    }));
    assert_eq!(fx.outputs(), ["h.raw", "h.raw.json"]);
    let side: Value = serde_json::from_slice(&fs::read(fx.out("h.raw.json")).unwrap()).unwrap();
    assert_eq!(side["file"], "h.raw");
    assert_eq!(side["dims"], json!([NX, NY, 2]));
    assert_eq!(side["dtype"], "float32");
    assert_eq!(side["byte_order"], "little");
    assert_eq!(side["order"], "x fastest, then y, then z (C order z,y,x)");
    assert_eq!(side["spacing_mm"], json!([0.24, 0.24, 0.06]));
    let origin: Vec<f64> = serde_json::from_value(side["origin_mm"].clone()).unwrap();
    assert_eq!(origin[..2], ORIGIN);
    assert!((origin[2] - 0.24).abs() < 1e-12);
    assert_eq!(side["value_mapping"]["kind"], "identity");
    assert_eq!(side["no_data"], "NaN");
    assert_eq!(side["layers"], json!([5, 6]));
    let data = fs::read(&out).unwrap();
    assert_eq!(data.len(), NX * NY * 2 * 4);
    assert_same_f32(
        &f32s(&data),
        &expected_volume(Channel::Height, 5..=6),
        "raw",
    );
}

#[test]
fn raw_u8_several_channels_and_their_mapping() {
    let fx = fixture();
    let out = fx.out("m");
    fx.export(&with(opts(Format::Raw, &out), |o| {
        o.channels = vec![Channel::Thickness, Channel::Geometry, Channel::Thickness];
        o.dtype = Some(Dtype::U8);
    }));
    assert_eq!(
        fx.outputs(),
        [
            "m-geometry",
            "m-geometry.json",
            "m-thickness",
            "m-thickness.json"
        ]
    );
    let side: Value =
        serde_json::from_slice(&fs::read(fx.out("m-thickness.json")).unwrap()).unwrap();
    assert_eq!(side["dtype"], "uint8");
    assert_eq!(side["no_data"], 0);
    let m = &side["value_mapping"];
    assert_eq!(m["kind"], "linear");
    assert_eq!(
        (m["stored_min"].clone(), m["stored_max"].clone()),
        (json!(1), json!(255))
    );
    let lo = m["lo_mm"].as_f64().unwrap();
    let step = m["step_mm"].as_f64().unwrap();
    let (want_lo, want_hi) = span_um(&expected_volume(Channel::Thickness, FIRST..=LAST));
    assert_eq!(
        (lo, m["hi_mm"].as_f64().unwrap()),
        (want_lo / 1000.0, want_hi / 1000.0)
    );
    let stored: Vec<u32> = fs::read(fx.out("m-thickness"))
        .unwrap()
        .into_iter()
        .map(u32::from)
        .collect();
    assert_quantised(
        &stored,
        &expected_volume(Channel::Thickness, FIRST..=LAST),
        lo,
        step,
        255,
    );
    let geo: Value = serde_json::from_slice(&fs::read(fx.out("m-geometry.json")).unwrap()).unwrap();
    assert_eq!(geo["value_mapping"]["kind"], "mask");
    assert_eq!(geo["dtype"], "uint8");
}

// ---------------------------------------------------------------------------------------
// Ranges, clipping, failures

#[test]
fn an_output_directory_that_does_not_exist_is_named() {
    let fx = fixture();
    let out = fx.out("no/such/dir/v.nrrd");
    let err = export::export(&fx.store, &opts(Format::Nrrd, &out)).unwrap_err();
    assert!(!err.is_usage(), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("no/such/dir:") && msg.contains("does not exist"),
        "{msg}"
    );
    assert!(fx.outputs().is_empty(), "{:?}", fx.outputs());
}

#[test]
fn a_range_that_cuts_data_is_refused_then_clipped() {
    let fx = fixture();
    let out = fx.out("cut.raw");
    let base = with(opts(Format::Raw, &out), |o| {
        o.dtype = Some(Dtype::U8);
        o.range_um = Some((0.0, 100.0));
    });
    let want = expected_volume(Channel::Thickness, FIRST..=LAST);
    let outside = want
        .iter()
        .filter(|v| !v.is_nan() && (**v < 0.0 || **v > 0.1))
        .count() as u64;
    assert!(outside > 0);
    let err = export::export(&fx.store, &base).unwrap_err();
    assert!(err.is_usage(), "{err}");
    match &err {
        ExportError::RangeCutsData {
            outside: n, total, ..
        } => {
            assert_eq!(*n, outside);
            assert_eq!(*total, (NX * NY * 4) as u64);
        }
        other => panic!("{other}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains(&format!("{outside} of")) && msg.contains("--clip"),
        "{msg}"
    );
    assert!(msg.contains("cut.raw"), "{msg}");
    assert!(
        fx.outputs().is_empty(),
        "nothing written: {:?}",
        fx.outputs()
    );

    let s = fx.export(&with(base, |o| o.clip = true));
    assert_eq!(s.volumes[0].clipped_voxels, outside);
    let data = fs::read(&out).unwrap();
    for (k, (&p, &w)) in data.iter().zip(&want).enumerate() {
        if w.is_nan() {
            assert_eq!(p, 0);
        } else if w > 0.1 {
            assert_eq!(p, 255, "voxel {k} clamped to the top");
        } else if w < 0.0 {
            assert_eq!(p, 1, "voxel {k} clamped to the bottom");
        }
    }
    // The default ranges hold the test data.
    fx.export(&with(opts(Format::Drishti, &fx.out("d.pvl.nc")), |o| {
        o.channels = Channel::FLOAT[..4].to_vec();
    }));
}

fn corrupt_chunk(store: &Path, ch: Channel, layer: u32) {
    let chunk = store
        .join(ch.name())
        .join("0/c")
        .join((layer - FIRST).to_string())
        .join("0/0");
    assert!(chunk.is_file(), "{}", chunk.display());
    fs::write(&chunk, b"not gzip at all").unwrap();
}

#[test]
fn an_export_that_fails_midway_leaves_no_files() {
    let fx = fixture();
    corrupt_chunk(&fx.dir.path().join("s.zarr"), Channel::Thickness, 5);
    for (format, name) in [
        (Format::Drishti, "x.pvl.nc"),
        (Format::Vti, "x.vti"),
        (Format::Nrrd, "x.nhdr"),
        (Format::Nrrd, "x.nrrd"),
        (Format::Tiff, "x.tif"),
        (Format::Raw, "x.raw"),
    ] {
        let o = with(opts(format, &fx.out(name)), |o| {
            // Geometry first: one complete volume before the failing one.
            o.channels = vec![Channel::Geometry, Channel::Thickness];
            o.gzip = format == Format::Vti;
        });
        let err = export::export(&fx.store, &o).unwrap_err();
        assert!(!err.is_usage(), "{format}: {err}");
        assert!(matches!(err, ExportError::Store { .. }), "{format}: {err}");
        assert!(err.to_string().contains("s.zarr"), "{err}");
        assert_eq!(fx.outputs(), Vec::<String>::new(), "{format}");
    }
    // Layers before the broken one still export.
    fx.export(&with(opts(Format::Raw, &fx.out("ok.raw")), |o| {
        o.layers = Some((3, 4));
    }));
}

#[test]
fn existing_outputs_need_force() {
    let fx = fixture();
    let out = fx.out("t.pvl.nc");
    // Only the data file exists: still refused, naming it.
    let data = fx.out("t.pvl.nc.001");
    fs::write(&data, b"old").unwrap();
    let err = export::export(&fx.store, &opts(Format::Drishti, &out)).unwrap_err();
    assert!(
        matches!(err, ExportError::Exists { .. }) && !err.is_usage(),
        "{err}"
    );
    assert!(err.to_string().contains("t.pvl.nc.001"), "{err}");
    assert_eq!(fs::read(&data).unwrap(), b"old");
    assert!(!out.exists());
    fx.export(&with(opts(Format::Drishti, &out), |o| o.force = true));
    assert_eq!(fs::read(&data).unwrap().len(), 13 + NX * NY * 4);
    assert!(out.exists());
    let err = export::export(&fx.store, &opts(Format::Drishti, &out)).unwrap_err();
    assert!(matches!(err, ExportError::Exists { .. }), "{err}");
}

#[test]
fn bad_requests_are_usage_errors_naming_the_output() {
    let fx = fixture();
    let usage = |o: ExportOptions, needle: &str| {
        let err = export::export(&fx.store, &o).unwrap_err();
        assert!(err.is_usage(), "{err}");
        let msg = err.to_string();
        assert!(msg.contains(needle), "{msg:?} lacks {needle:?}");
        assert!(msg.contains(&o.out.display().to_string()), "{msg}");
    };
    let raw = opts(Format::Raw, &fx.out("r.raw"));
    usage(
        with(raw.clone(), |o| o.layers = Some((1, 4))),
        "layers 1..2 of 1..4 are not in the store, which holds 3..6",
    );
    usage(
        with(raw.clone(), |o| o.layers = Some((5, 4))),
        "empty layer range",
    );
    usage(
        with(raw.clone(), |o| o.layers = Some((7, 7))),
        "layer 7 of 7..7 is not",
    );
    usage(
        with(raw.clone(), |o| o.gzip = true),
        "--gzip applies to vti and nrrd",
    );
    usage(
        with(raw.clone(), |o| o.range_um = Some((0.0, 1.0))),
        "apply to u8/u16",
    );
    usage(with(raw.clone(), |o| o.clip = true), "apply to u8/u16");
    usage(
        with(raw.clone(), |o| {
            o.dtype = Some(Dtype::U8);
            o.range_um = Some((5.0, 5.0));
        }),
        "LO < HI",
    );
    usage(
        with(opts(Format::Vti, &fx.out("v.vti")), |o| {
            o.dtype = Some(Dtype::U16)
        }),
        "--dtype must be f32",
    );
    usage(
        opts(Format::Tiff, &fx.out("t.png")),
        "ending in .tif or .tiff",
    );
    usage(opts(Format::Nrrd, &fx.out("t.nrd")), ".nrrd or .nhdr");
    assert!(fx.outputs().is_empty());
}

#[test]
fn a_store_with_a_gap_needs_a_layer_range() {
    let dir = tempfile::tempdir().unwrap();
    let store = build_store(&dir.path().join("g.zarr"), &[3, 4, 6]);
    let out = dir.path().join("g.raw");
    let err = export::export(&store, &opts(Format::Raw, &out)).unwrap_err();
    assert!(err.is_usage());
    assert!(err.to_string().contains("layer 5 of 3..6 is not"), "{err}");
    let s = export::export(
        &store,
        &with(opts(Format::Raw, &out), |o| o.layers = Some((3, 4))),
    )
    .unwrap();
    assert_eq!(s.layers, [3, 4]);
}

/// Heights beyond +-200 um (as the synthetic build's fused surface has): -353 to 262 um.
fn tall(ch: Channel, layer: u32, x: usize, y: usize) -> f32 {
    match ch {
        Channel::Fused | Channel::Unfused => {
            let t = (x + NX * y) as f64 / (NX * NY - 1) as f64;
            (-0.3531 + 0.6152 * t + 0.001 * f64::from(layer - FIRST)) as f32
        }
        _ => expected(ch, layer, x, y),
    }
}

#[test]
fn integer_exports_map_the_data_span_without_clipping() {
    let dir = tempfile::tempdir().unwrap();
    let store = build_store_of(&dir.path().join("t.zarr"), &[3, 4, 5, 6], tall);
    // The README's Drishti example: four channels, no range, no --clip.
    let s = export::export(
        &store,
        &with(opts(Format::Drishti, &dir.path().join("b.pvl.nc")), |o| {
            o.channels = vec![
                Channel::Unfused,
                Channel::Fused,
                Channel::Thickness,
                Channel::Geometry,
            ];
        }),
    )
    .unwrap();
    let want_fused: Vec<f32> = (FIRST..=LAST)
        .flat_map(|l| {
            (0..NY).flat_map(move |y| (0..NX).map(move |x| tall(Channel::Fused, l, x, y)))
        })
        .collect();
    // -353.1 .. 265.1 um (the last layer is 3 um higher), rounded outward to 10 um.
    assert_eq!(span_um(&want_fused), (-360.0, 270.0));
    let fused = &s.volumes[1];
    assert_eq!(fused.channel, Channel::Fused);
    assert_eq!(fused.range_from, Some(export::RangeFrom::Data));
    assert_eq!(fused.clipped_voxels, 0);
    let ValueMapping::Linear {
        lo_mm,
        hi_mm,
        step_mm,
        ..
    } = fused.mapping
    else {
        panic!("{:?}", fused.mapping);
    };
    assert_eq!((lo_mm, hi_mm), (-0.36, 0.27));
    let (text, data) = check_drishti(&dir.path().join("b-fused.pvl.nc"), 1, 4);
    assert_eq!(numbers(tag(&text, "rawmap")), [-0.36, 0.27]);
    let stored: Vec<u32> = data.iter().map(|&b| u32::from(b)).collect();
    assert_quantised(&stored, &want_fused, lo_mm, step_mm, 255);
    // The lowest and highest values reach the ends of the stored range, less the rounding.
    assert_eq!(
        *stored.iter().min().unwrap(),
        1 + ((-0.3531 + 0.36) / step_mm).round() as u32
    );
    assert!(stored.iter().max().unwrap() < &255);
    assert_eq!(s.volumes[3].range_from, None, "the mask has no range");

    // A range given that cuts the data is still refused, and clipped only when asked.
    let cut = with(opts(Format::Raw, &dir.path().join("c.raw")), |o| {
        o.channels = vec![Channel::Fused];
        o.dtype = Some(Dtype::U8);
        o.range_um = Some((-200.0, 200.0));
    });
    let outside = want_fused
        .iter()
        .filter(|&&v| !(-0.2..=0.2).contains(&v))
        .count() as u64;
    assert!(outside > 0);
    let err = export::export(&store, &cut).unwrap_err();
    assert!(
        matches!(err, ExportError::RangeCutsData { outside: n, range_from: export::RangeFrom::Given, .. } if n == outside),
        "{err}"
    );
    assert!(err.to_string().contains("as given"), "{err}");
    let s = export::export(&store, &with(cut, |o| o.clip = true)).unwrap();
    assert_eq!(s.volumes[0].clipped_voxels, outside);
}

#[test]
fn stale_partial_files_of_the_same_name_are_removed() {
    let fx = fixture();
    let out = fx.out("p.pvl.nc");
    // No process has this id (Linux ids stay below 2^22); ours (the test's) is running.
    let dead = fx.out(".p.pvl.nc.partial-4000000000");
    let dead_data = fx.out(".p.pvl.nc.001.partial-4000000001");
    let alive = fx.out(&format!(".p.pvl.nc.partial-{}", std::process::id()));
    let other = fx.out(".q.pvl.nc.partial-4000000000");
    let odd = fx.out(".p.pvl.nc.partial-x");
    for p in [&dead, &dead_data, &alive, &other, &odd] {
        fs::write(p, b"left over").unwrap();
    }
    let o = out.to_str().unwrap();
    let store = fx.dir.path().join("s.zarr");
    let (code, _, stderr) = common::run(&[
        "export",
        store.to_str().unwrap(),
        "--format",
        "drishti",
        "--out",
        o,
    ]);
    assert_eq!(code, 0, "{stderr}");
    assert!(!dead.exists() && !dead_data.exists());
    assert!(alive.exists() && other.exists() && odd.exists());
    for p in [&dead, &dead_data] {
        let name = p.file_name().unwrap().to_str().unwrap();
        assert!(
            stderr.contains(&format!("removed {}", p.display())) && stderr.contains(name),
            "{stderr}"
        );
    }
    // The library reports them too. Run in this process, a file named with our own id is
    // stale as well: nothing of ours is written yet, so an earlier process with the same id
    // left it.
    fs::write(&dead, b"again").unwrap();
    let s = fx.export(&with(opts(Format::Drishti, &out), |o| o.force = true));
    let mut removed = s.stale_removed.clone();
    removed.sort();
    let mut want = vec![alive.clone(), dead.clone()];
    want.sort();
    assert_eq!(removed, want);
    assert!(!dead.exists() && !alive.exists() && other.exists());
}

// ---------------------------------------------------------------------------------------
// The CLI (needs `Command::Export` wired to `export_cmd::run_export` in src/main.rs)

#[test]
fn cli_exit_codes_and_messages() {
    let fx = fixture();
    let store = fx.dir.path().join("s.zarr");
    let store = store.to_str().unwrap();
    let out = fx.out("c.pvl.nc");
    let out = out.to_str().unwrap();
    let (code, stdout, stderr) = common::run(&[
        "export", store, "--format", "drishti", "--out", out, "--json",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let v: Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["dims"], json!([NX, NY, 4]));
    assert_eq!(v["volumes"][0]["channel"], "thickness");

    // Overwrite: runtime error (1) naming the file; --force replaces.
    let (code, _, stderr) = common::run(&["export", store, "--format", "drishti", "--out", out]);
    assert_eq!(code, 1, "{stderr}");
    assert!(
        stderr.contains("c.pvl.nc") && stderr.contains("--force"),
        "{stderr}"
    );
    let (code, _, stderr) = common::run(&[
        "export", store, "--format", "drishti", "--out", out, "--force",
    ]);
    assert_eq!(code, 0, "{stderr}");

    // Usage errors: 2.
    let (code, _, stderr) = common::run(&[
        "export",
        store,
        "--format",
        "raw",
        "--out",
        out,
        "--channel",
        "bogus",
    ]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("fused_thickness") && stderr.contains("geometry"),
        "{stderr}"
    );
    let cut = fx.out("cut.raw");
    let (code, _, stderr) = common::run(&[
        "export",
        store,
        "--format",
        "raw",
        "--out",
        cut.to_str().unwrap(),
        "--dtype",
        "u8",
        "--range-um",
        "-10,50",
    ]);
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("voxels of thickness") && stderr.contains("--clip"),
        "{stderr}"
    );
    assert!(!cut.exists());
    let (code, _, stderr) = common::run(&[
        "export",
        store,
        "--format",
        "raw",
        "--out",
        cut.to_str().unwrap(),
        "--dtype",
        "u8",
        "--range-um",
        "-10,50",
        "--clip",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let clipped = expected_volume(Channel::Thickness, FIRST..=LAST)
        .iter()
        .filter(|v| !v.is_nan() && (**v < -0.01 || **v > 0.05))
        .count();
    assert!(clipped > 0);
    assert!(
        stdout_of(&[
            "export",
            store,
            "--format",
            "raw",
            "--out",
            cut.to_str().unwrap(),
            "--dtype",
            "u8",
            "--range-um",
            "-10,50",
            "--clip",
            "--force",
        ])
        .contains(&format!("{clipped} voxels clipped to the range ends")),
        "the summary counts the clamped voxels"
    );
    // Without --range-um the data's span is mapped, and printed as such.
    let span = stdout_of(&[
        "export",
        store,
        "--format",
        "raw",
        "--out",
        cut.to_str().unwrap(),
        "--dtype",
        "u8",
        "--force",
    ]);
    let (lo, hi) = span_um(&expected_volume(Channel::Thickness, FIRST..=LAST));
    assert!(
        span.contains(&format!("1..255 = {lo:.1}..{hi:.1} um (the data's span)")),
        "{span}"
    );
    assert!(!span.contains("clipped"), "{span}");
    // --channel all: every channel.
    let v: Value = serde_json::from_str(&stdout_of(&[
        "export",
        store,
        "--format",
        "vti",
        "--out",
        fx.out("all.vti").to_str().unwrap(),
        "--channel",
        "all",
        "--json",
    ]))
    .unwrap();
    let names: Vec<&str> = v["volumes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["channel"].as_str().unwrap())
        .collect();
    let all: Vec<&str> = Channel::ALL.iter().map(|c| c.name()).collect();
    assert_eq!(names, all);
    let (code, _, stderr) = common::run(&[
        "export",
        store,
        "--format",
        "drishti",
        "--out",
        out,
        "--channel",
        "all",
    ]);
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("at most 4 volumes"), "{stderr}");
    for bad in [
        vec!["--layers", "5..4"],
        vec!["--layers", "1..9"],
        vec!["--dtype", "f32"],
    ] {
        let mut args = vec![
            "export", store, "--format", "drishti", "--out", out, "--force",
        ];
        args.extend(bad.iter());
        let (code, _, stderr) = common::run(&args);
        assert_eq!(code, 2, "{bad:?}: {stderr}");
    }
    let (code, _, stderr) = common::run(&[
        "export",
        fx.dir.path().join("missing.zarr").to_str().unwrap(),
        "--format",
        "vti",
        "--out",
        fx.out("m.vti").to_str().unwrap(),
    ]);
    assert_eq!(code, 1);
    assert!(stderr.contains("missing.zarr"), "{stderr}");
}

/// The CLI's stdout; it must succeed.
fn stdout_of(args: &[&str]) -> String {
    let (code, stdout, stderr) = common::run(args);
    assert_eq!(code, 0, "{args:?}: {stderr}");
    stdout
}

// ---------------------------------------------------------------------------------------
// Bench: cargo test --release --test export -- --ignored --nocapture bench

/// Peak resident set of this process in kB, after `reset_peak` (Linux).
fn peak_rss_kb() -> Option<u64> {
    let status = fs::read_to_string("/proc/self/status").ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

fn reset_peak() {
    let _ = fs::write("/proc/self/clear_refs", "5");
}

#[test]
#[ignore = "benchmark: a 425 x 316 x 100 store"]
fn bench_export_formats() {
    let dir = tempfile::tempdir().unwrap();
    let (nx, ny, layers) = (425usize, 316usize, 100u32);
    let grid = Grid::over_region([0.0, 102.0], [0.0, 76.0], 0.24);
    assert_eq!((grid.nx, grid.ny), (nx, ny));
    let header = StoreHeader {
        grid,
        layer_spacing_mm: 0.06,
        first_layer: 1,
        manifest: json!({}),
        calibration: json!({}),
    };
    let path = dir.path().join("bench.zarr");
    let mut store = Store::create(&path, header, false).unwrap();
    let t0 = std::time::Instant::now();
    for layer in 1..=layers {
        let z = f64::from(layer);
        let map = |f: &dyn Fn(usize, usize) -> f64| Map2 {
            nx,
            ny,
            data: (0..ny)
                .flat_map(|y| (0..nx).map(move |x| (x, y)))
                .map(|(x, y)| {
                    if (x * 7 + y * 3 + layer as usize).is_multiple_of(101) {
                        f32::NAN
                    } else {
                        f(x, y) as f32
                    }
                })
                .collect(),
        };
        let wave = |x: usize, y: usize| 0.02 * ((x as f64 * 0.05).sin() + (y as f64 * 0.07).cos());
        let data = LayerData {
            layer,
            unfused: map(&|x, y| wave(x, y) + 0.001 * z),
            fused: map(&|x, y| wave(x, y) - 0.05),
            thickness: map(&|x, y| 0.06 + wave(x, y)),
            densification: map(&|x, y| 0.1 + 0.5 * wave(x, y)),
            fused_thickness: map(&|x, y| -0.04 + 0.5 * wave(x, y)),
            height: map(&|x, y| 0.06 * z + wave(x, y)),
            geometry: Mask2 {
                nx,
                ny,
                data: (0..nx * ny)
                    .map(|k| if k % 5 == 0 { 255 } else { 0 })
                    .collect(),
            },
        };
        store.write_layer(&data, json!(layer)).unwrap();
    }
    println!(
        "store: {layers} layers written in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let store = Store::open(&path).unwrap();
    let out = dir.path().join("out");
    fs::create_dir(&out).unwrap();
    let cases: Vec<(&str, ExportOptions)> = vec![
        (
            "drishti u8 thickness",
            opts(Format::Drishti, &out.join("a.pvl.nc")),
        ),
        (
            "drishti u16 thickness",
            with(opts(Format::Drishti, &out.join("b.pvl.nc")), |o| {
                o.dtype = Some(Dtype::U16)
            }),
        ),
        ("vti all 7 channels", opts(Format::Vti, &out.join("a.vti"))),
        (
            "vti all 7 channels --gzip",
            with(opts(Format::Vti, &out.join("b.vti")), |o| o.gzip = true),
        ),
        (
            "vti thickness",
            with(opts(Format::Vti, &out.join("c.vti")), |o| {
                o.channels = vec![Channel::Thickness]
            }),
        ),
        (
            "nrrd f32 thickness",
            opts(Format::Nrrd, &out.join("a.nrrd")),
        ),
        (
            "nrrd f32 thickness --gzip",
            with(opts(Format::Nrrd, &out.join("b.nrrd")), |o| o.gzip = true),
        ),
        ("tiff f32 thickness", opts(Format::Tiff, &out.join("a.tif"))),
        ("raw f32 thickness", opts(Format::Raw, &out.join("a.raw"))),
    ];
    println!(
        "{:<28} {:>9} {:>9} {:>8} {:>8} {:>8} {:>9}",
        "export", "voxel MB", "file MB", "s", "MB/s", "Mvox/s", "peak RSS"
    );
    for (name, o) in cases {
        reset_peak();
        let s = export::export(&store, &o).unwrap();
        let rss = peak_rss_kb().map_or("-".to_string(), |kb| format!("{} MB", kb / 1024));
        let voxels = (s.dims[0] * s.dims[1] * s.dims[2] * s.volumes.len()) as f64;
        println!(
            "{name:<28} {:>9.1} {:>9.1} {:>8.3} {:>8.0} {:>8.1} {:>9}",
            s.voxel_bytes as f64 / 1e6,
            s.bytes as f64 / 1e6,
            s.seconds,
            s.voxel_bytes as f64 / 1e6 / s.seconds,
            voxels / 1e6 / s.seconds,
            rss
        );
    }
}

/// The expected voxels of `ch` over the store's layers, nodes x in `xs` and y in `ys` only.
fn expected_crop(ch: Channel, xs: std::ops::Range<usize>, ys: std::ops::Range<usize>) -> Vec<f32> {
    let mut v = Vec::new();
    for l in FIRST..=LAST {
        for y in ys.clone() {
            for x in xs.clone() {
                v.push(expected(ch, l, x, y));
            }
        }
    }
    v
}

#[test]
fn a_crop_exports_the_nodes_inside_it_from_its_first_node() {
    let fx = fixture();
    // x 2.0..3.7 mm is nodes 2..9 (1.5 + 2 x 0.24 = 1.98), y -2.0..-1.0 nodes 1..5.
    let crop = Some([2.0, 3.7, -2.0, -1.0]);
    let out = fx.out("c.nrrd");
    let s = fx.export(&with(opts(Format::Nrrd, &out), |o| o.crop_mm = crop));
    let (fields, _, _, data) = read_nrrd(&fs::read(&out).unwrap());
    assert_eq!(field(&fields, "sizes"), "7 4 4");
    assert_eq!(field(&fields, "space origin"), "(1.98,-2.01,0.12)");
    assert_eq!(s.origin_mm, [1.98, -2.01, 0.12]);
    assert_same_f32(
        &f32s(&data),
        &expected_crop(Channel::Thickness, 2..9, 1..5),
        "cropped nrrd",
    );
    // The mask goes through the same crop.
    let raw = fx.out("g.raw");
    fx.export(&with(opts(Format::Raw, &raw), |o| {
        o.crop_mm = crop;
        o.channels = vec![Channel::Geometry];
    }));
    let want: Vec<u8> = expected_crop(Channel::Geometry, 2..9, 1..5)
        .iter()
        .map(|&v| v as u8)
        .collect();
    assert_eq!(fs::read(&raw).unwrap(), want);
    // A crop that holds no node, or is not a box, is a usage error naming the grid.
    for bad in [
        [10.0, 11.0, -2.0, -1.0],
        [3.0, 2.0, -2.0, -1.0],
        [2.0, f64::NAN, 0.0, 1.0],
    ] {
        let err = export::export(
            &fx.store,
            &with(opts(Format::Nrrd, &fx.out("bad.nrrd")), |o| {
                o.crop_mm = Some(bad)
            }),
        )
        .expect_err("a bad crop");
        assert!(err.is_usage(), "{err}");
        assert!(err.to_string().contains("--crop-mm"), "{err}");
    }
    let err = export::export(
        &fx.store,
        &with(opts(Format::Nrrd, &fx.out("bad.nrrd")), |o| {
            o.crop_mm = Some([10.0, 11.0, -2.0, -1.0])
        }),
    )
    .expect_err("outside");
    assert!(
        err.to_string().contains("the grid spans x 1.50..4.62 mm"),
        "{err}"
    );
    assert!(!fx.out("bad.nrrd").exists());
}
