use super::*;

fn header(grid: Grid, first_layer: u32) -> StoreHeader {
    StoreHeader {
        grid,
        layer_spacing_mm: 0.060,
        first_layer,
        manifest: json!({"build": "test", "layers": {"nominal_um": 60}}),
        calibration: json!({"baseline_mm": 687.0}),
    }
}

fn small_grid() -> Grid {
    Grid {
        origin_mm: [1.0, 2.0],
        spacing_mm: 0.24,
        nx: 13,
        ny: 7,
    }
}

/// Distinct values per layer and channel, NaN at a layer-dependent pattern, a NaN with
/// a payload and a negative zero so the round trip must be bit-exact.
fn sample(grid: Grid, layer: u32) -> LayerData {
    let (nx, ny) = (grid.nx, grid.ny);
    let l = layer as f32;
    let field = |k: f32| {
        let mut m = Map2::filled(nx, ny, 0.0);
        for j in 0..ny {
            for i in 0..nx {
                let v = if (i + 2 * j + layer as usize).is_multiple_of(7) {
                    f32::NAN
                } else {
                    0.001 * i as f32 - 0.002 * j as f32 + 0.01 * l + k
                };
                m.set(i, j, v);
            }
        }
        m
    };
    let mut unfused = field(0.0);
    unfused.data[1] = f32::from_bits(0x7fc0_1234);
    unfused.data[2] = -0.0;
    let mut geometry = Mask2 {
        nx,
        ny,
        data: vec![0; nx * ny],
    };
    for j in 2..ny.min(5) {
        for i in 3..nx.min(9) {
            geometry.data[j * nx + i] = 255;
        }
    }
    geometry.data[0] = (layer % 251) as u8;
    LayerData {
        layer,
        unfused,
        fused: field(-0.05),
        thickness: field(0.06),
        densification: field(0.1),
        fused_thickness: field(-0.04),
        height: Map2::nan(&grid),
        geometry,
    }
}

fn bits(m: &Map2) -> Vec<u32> {
    m.data.iter().map(|v| v.to_bits()).collect()
}

fn assert_layer_eq(store: &Store, want: &LayerData) {
    for c in Channel::FLOAT {
        let got = store.read_map(c, want.layer).expect("read_map");
        let w = want.map(c).expect("float channel");
        assert_eq!((got.nx, got.ny), (w.nx, w.ny), "{c}");
        assert_eq!(bits(&got), bits(w), "channel {c} layer {}", want.layer);
    }
    let g = store.read_geometry(want.layer).expect("read_geometry");
    assert_eq!(g, want.geometry, "geometry layer {}", want.layer);
}

/// Every file under `root`, relative path -> bytes.
/// Asserts two snapshots hold the same files with the same bytes, naming those that differ.
fn assert_same_files(got: &BTreeMap<PathBuf, Vec<u8>>, want: &BTreeMap<PathBuf, Vec<u8>>) {
    let differ: Vec<&PathBuf> = got
        .keys()
        .chain(want.keys())
        .filter(|k| got.get(*k) != want.get(*k))
        .collect();
    assert!(differ.is_empty(), "files that differ: {differ:?}");
}

fn snapshot(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for entry in fs::read_dir(dir).expect("read_dir") {
            let p = entry.expect("entry").path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).expect("prefix").to_path_buf();
                out.insert(rel, fs::read(&p).expect("read"));
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

#[test]
fn round_trip_is_bit_exact_including_nan() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("s.zarr");
    // nx > 512 gives two chunks in x, the second padded.
    let grids = [
        small_grid(),
        Grid {
            nx: 600,
            ny: 3,
            ..small_grid()
        },
    ];
    for grid in grids {
        let mut store = Store::create(&path, header(grid, 1), true).expect("create");
        let data: Vec<LayerData> = (1..=2).map(|l| sample(grid, l)).collect();
        for d in &data {
            store
                .write_layer(d, json!({"source": format!("layer{}.csv", d.layer)}))
                .expect("write");
        }
        for d in &data {
            assert_layer_eq(&store, d);
        }
        let reopened = Store::open(&path).expect("open");
        assert_eq!(reopened.header(), store.header());
        assert_eq!(reopened.layers(), &[1, 2]);
        for d in &data {
            assert_layer_eq(&reopened, d);
        }
        let rec = reopened.record(2).expect("record");
        assert_eq!(rec.provenance, json!({"source": "layer2.csv"}));
        assert_eq!(rec.stats, layer_stats(&data[1]));
        assert!(rec.stats.height.mean.is_none());
        assert_eq!(rec.stats.height.nan_fraction, 1.0);
    }
}

#[test]
fn out_of_order_layers_grow_the_arrays() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("s.zarr");
    let grid = small_grid();
    let mut store = Store::create(&path, header(grid, 10), false).expect("create");
    for layer in [12, 10, 15, 11] {
        store
            .write_layer(&sample(grid, layer), json!(layer))
            .expect("write");
    }
    assert_eq!(store.layers(), &[10, 11, 12, 15]);
    drop(store);
    let store = Store::open(&path).expect("open");
    assert_eq!(store.layers(), &[10, 11, 12, 15]);
    for layer in [10, 11, 12, 15] {
        assert_layer_eq(&store, &sample(grid, layer));
        assert_eq!(
            store.record(layer).map(|r| &r.provenance),
            Some(&json!(layer))
        );
    }
    for missing in [13, 14, 16] {
        let err = store
            .read_map(Channel::Fused, missing)
            .expect_err("missing layer");
        assert!(matches!(err, StoreError::LayerNotInStore { layer, .. } if layer == missing));
    }
    let shape = store.arrays[Channel::Height.index()][0].shape().to_vec();
    assert_eq!(shape, vec![6, 7, 13]);

    let mut store = store;
    let err = store
        .write_layer(&sample(grid, 9), json!(null))
        .expect_err("below first");
    assert!(matches!(
        err,
        StoreError::LayerOutOfRange {
            layer: 9,
            first_layer: 10,
            ..
        }
    ));
}

#[test]
fn rewriting_a_layer_is_byte_identical() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("s.zarr");
    let grid = small_grid();
    let mut store = Store::create(&path, header(grid, 1), false).expect("create");
    for layer in 1..=3 {
        store
            .write_layer(&sample(grid, layer), json!({"n": layer}))
            .expect("write");
    }
    let before = snapshot(&path);
    store
        .write_layer(&sample(grid, 2), json!({"n": 2}))
        .expect("rewrite");
    assert_eq!(snapshot(&path), before);
    // Through a reopen too: the metadata survives a JSON round trip unchanged.
    drop(store);
    let mut store = Store::open(&path).expect("open");
    store
        .write_layer(&sample(grid, 3), json!({"n": 3}))
        .expect("rewrite");
    assert_eq!(snapshot(&path), before);

    // Different data does change it, and reads back.
    let mut other = sample(grid, 3);
    other.geometry.data.fill(0);
    store.write_layer(&other, json!({"n": 3})).expect("rewrite");
    assert_ne!(snapshot(&path), before);
    assert_layer_eq(&store, &other);
}

#[test]
fn interrupted_write_lists_only_complete_layers() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("s.zarr");
    let grid = small_grid();
    let mut store = Store::create(&path, header(grid, 1), false).expect("create");
    for layer in 1..=2 {
        store
            .write_layer(&sample(grid, layer), json!(layer))
            .expect("write");
    }
    // Chunks of layer 4 land (and grow the arrays) but the root metadata never does.
    store.write_layer_chunks(&sample(grid, 4)).expect("chunks");
    drop(store);

    let mut store = Store::open(&path).expect("open");
    assert_eq!(store.layers(), &[1, 2]);
    assert!(store.record(4).is_none());
    assert_layer_eq(&store, &sample(grid, 1));
    assert_layer_eq(&store, &sample(grid, 2));
    assert!(matches!(
        store.read_geometry(4),
        Err(StoreError::LayerNotInStore { layer: 4, .. })
    ));
    // Resuming completes it.
    store
        .write_layer(&sample(grid, 4), json!(4))
        .expect("write");
    assert_eq!(Store::open(&path).expect("open").layers(), &[1, 2, 4]);
}

#[test]
fn open_of_a_non_store_names_the_path() {
    let dir = tempfile::tempdir().expect("tempdir");
    let missing = dir.path().join("nothing-here.zarr");
    let err = Store::open(&missing).expect_err("missing");
    assert!(matches!(err, StoreError::NotAStore { .. }));
    assert!(err.to_string().contains("nothing-here.zarr"), "{err}");

    // A plain Zarr group without our attributes.
    let plain = dir.path().join("plain.zarr");
    fs::create_dir(&plain).expect("mkdir");
    fs::write(
        plain.join("zarr.json"),
        r#"{"zarr_format": 3, "node_type": "group", "attributes": {}}"#,
    )
    .expect("write");
    let err = Store::open(&plain).expect_err("plain group");
    assert!(matches!(err, StoreError::NotAStore { .. }));
    assert!(err.to_string().contains("plain.zarr"), "{err}");
}

#[test]
fn wrong_format_version_is_rejected() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("v.zarr");
    Store::create(&path, header(small_grid(), 1), false).expect("create");
    let root = path.join("zarr.json");
    let mut doc: Value = serde_json::from_slice(&fs::read(&root).expect("read")).expect("json");
    doc["attributes"]["stereoct"]["format_version"] = json!(99);
    fs::write(&root, serde_json::to_vec(&doc).expect("ser")).expect("write");
    let err = Store::open(&path).expect_err("version");
    assert!(matches!(err, StoreError::UnsupportedVersion { .. }));
    let msg = err.to_string();
    assert!(msg.contains("v.zarr") && msg.contains("99"), "{msg}");
}

#[test]
fn records_live_beside_the_root_and_format_1_converts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("r.zarr");
    let grid = small_grid();
    let mut store = Store::create(&path, header(grid, 1), false).expect("create");
    for layer in 1..=3 {
        store
            .write_layer(&sample(grid, layer), json!({ "layer": layer }))
            .expect("write");
    }
    let root = path.join("zarr.json");
    let read =
        |p: &Path| -> Value { serde_json::from_slice(&fs::read(p).expect("read")).expect("json") };
    let doc = read(&root);
    let attrs = &doc["attributes"]["stereoct"];
    assert_eq!(attrs["format_version"], json!(6));
    // A grid this small has level 0 only.
    assert_eq!(attrs["levels"], json!(1));
    assert!(attrs.get("layer_records").is_none());
    let rec = read(&path.join("records/2/zarr.json"));
    assert_eq!(
        rec["attributes"]["stereoct"]["provenance"],
        json!({ "layer": 2 })
    );
    // A missing record is named.
    let moved = path.join("records/2.bak");
    fs::rename(path.join("records/2"), &moved).expect("mv");
    let err = Store::open(&path).expect_err("no record");
    assert!(
        err.to_string()
            .contains("layer 2 is listed without a record"),
        "{err}"
    );
    fs::rename(&moved, path.join("records/2")).expect("mv back");
    // Rewrite as format 1 (records in the root, no records group): it opens, and the
    // next write moves the records out.
    let mut v1 = doc.clone();
    let mut records = serde_json::Map::new();
    for layer in 1..=3 {
        let r = read(&path.join(format!("records/{layer}/zarr.json")));
        records.insert(layer.to_string(), r["attributes"]["stereoct"].clone());
    }
    v1["attributes"]["stereoct"]["format_version"] = json!(1);
    v1["attributes"]["stereoct"]
        .as_object_mut()
        .expect("attributes")
        .remove("levels");
    v1["attributes"]["stereoct"]["layer_records"] = Value::Object(records);
    fs::write(&root, serde_json::to_vec(&v1).expect("ser")).expect("write");
    fs::remove_dir_all(path.join("records")).expect("rm");
    drop(store);
    let mut old = Store::open(&path).expect("open format 1");
    assert_eq!(
        old.record(3).expect("record").provenance,
        json!({ "layer": 3 })
    );
    old.write_layer(&sample(grid, 4), json!({ "layer": 4 }))
        .expect("append");
    let doc = read(&root);
    assert_eq!(doc["attributes"]["stereoct"]["format_version"], json!(2));
    assert!(doc["attributes"]["stereoct"].get("layer_records").is_none());
    let back = Store::open(&path).expect("reopen");
    for layer in 1..=4 {
        assert_eq!(
            back.record(layer).expect("record").provenance,
            json!({ "layer": layer })
        );
    }
}

#[test]
fn create_refuses_existing_unless_overwrite() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("e.zarr");
    let grid = small_grid();
    let mut store = Store::create(&path, header(grid, 1), false).expect("create");
    store
        .write_layer(&sample(grid, 1), json!(1))
        .expect("write");
    // While a writer holds the store, a second one is refused, naming it.
    let err = Store::create(&path, header(grid, 1), true).expect_err("locked");
    assert!(matches!(err, StoreError::Locked { .. }), "{err}");
    drop(store);
    let err = Store::create(&path, header(grid, 1), false).expect_err("exists");
    assert!(matches!(err, StoreError::Exists { .. }));
    assert!(err.to_string().contains("e.zarr"));
    let store = Store::create(&path, header(grid, 1), true).expect("overwrite");
    assert!(store.layers().is_empty());
    assert!(Store::open(&path).expect("open").layers().is_empty());

    // A directory that is not a Zarr store is never deleted.
    let precious = dir.path().join("precious");
    fs::create_dir(&precious).expect("mkdir");
    fs::write(precious.join("notes.txt"), "keep").expect("write");
    assert!(Store::create(&precious, header(grid, 1), true).is_err());
    assert!(precious.join("notes.txt").exists());
}

#[test]
fn wrong_map_size_is_a_shape_mismatch() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("m.zarr");
    let grid = small_grid();
    let mut store = Store::create(&path, header(grid, 1), false).expect("create");
    let mut d = sample(grid, 1);
    d.thickness = Map2::filled(grid.nx - 1, grid.ny, 0.0);
    let err = store.write_layer(&d, json!(null)).expect_err("mismatch");
    assert!(matches!(err, StoreError::ShapeMismatch { .. }));
    assert!(err.to_string().contains("thickness"), "{err}");
    assert!(store.layers().is_empty());
}

#[test]
fn stats_ignore_nan_and_split_part_and_powder() {
    let grid = Grid {
        origin_mm: [0.0, 0.0],
        spacing_mm: 1.0,
        nx: 4,
        ny: 1,
    };
    let map = |v: [f32; 4]| Map2 {
        nx: 4,
        ny: 1,
        data: v.to_vec(),
    };
    let d = LayerData {
        layer: 1,
        unfused: map([1.0, f32::NAN, -3.0, 5.0]),
        fused: Map2::nan(&grid),
        thickness: map([0.1, 0.2, 0.3, f32::NAN]),
        densification: map([1.0, 2.0, 4.0, 8.0]),
        fused_thickness: map([0.0; 4]),
        height: map([0.5; 4]),
        geometry: Mask2 {
            nx: 4,
            ny: 1,
            data: vec![0, 255, 1, 0],
        },
    };
    let s = layer_stats(&d);
    assert_eq!(s.unfused.min, Some(-3.0));
    assert_eq!(s.unfused.max, Some(5.0));
    assert_eq!(s.unfused.mean, Some(1.0));
    assert_eq!(s.unfused.nan_fraction, 0.25);
    assert_eq!(s.fused.mean, None);
    assert_eq!(s.fused.nan_fraction, 1.0);
    assert_eq!(s.part_fraction, 0.5);
    let close = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() < 1e-6);
    assert!(close(s.thickness_mean_part, 0.25), "{s:?}");
    assert!(close(s.thickness_mean_powder, 0.1), "{s:?}");
    assert_eq!(s.densification_mean_part, Some(3.0));
    assert_eq!(s.densification_mean_powder, Some(4.5));
    // JSON keeps None as null and reads back equal.
    let back: LayerStats =
        serde_json::from_str(&serde_json::to_string(&s).expect("ser")).expect("de");
    assert_eq!(back, s);
}

#[test]
fn channel_names_parse_back() {
    for c in Channel::ALL {
        assert_eq!(Channel::parse(c.name()), Some(c));
        assert_eq!(serde_json::to_value(c).expect("ser"), json!(c.name()));
    }
    assert_eq!(Channel::parse("nope"), None);
    assert!(!Channel::FLOAT.contains(&Channel::Geometry));
}

#[test]
fn channel_groups_carry_ngff_multiscales() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("o.zarr");
    Store::create(&path, header(small_grid(), 3), false).expect("create");
    let doc: Value =
        serde_json::from_slice(&fs::read(path.join("thickness/zarr.json")).expect("read"))
            .expect("json");
    let ms = &doc["attributes"]["ome"]["multiscales"][0];
    assert_eq!(doc["attributes"]["ome"]["version"], json!("0.5"));
    assert_eq!(ms["datasets"][0]["path"], json!("0"));
    let ct = &ms["datasets"][0]["coordinateTransformations"];
    assert_eq!(ct[0]["scale"], json!([0.06, 0.24, 0.24]));
    let t = ct[1]["translation"].as_array().expect("translation");
    assert!((t[0].as_f64().expect("z") - 0.12).abs() < 1e-12);
    assert_eq!(&t[1..], &[json!(2.0), json!(1.0)]);
    let arr: Value =
        serde_json::from_slice(&fs::read(path.join("thickness/0/zarr.json")).expect("read"))
            .expect("json");
    assert_eq!(arr["dimension_names"], json!(["z", "y", "x"]));
    assert_eq!(arr["shape"], json!([0, 7, 13]));
    assert!(arr["attributes"].get("_zarrs").is_none());
}

/// A store with layers 1..=3 of `sample`, closed.
fn three_layer_store(dir: &Path) -> PathBuf {
    let path = dir.join("d.zarr");
    let grid = small_grid();
    let mut store = Store::create(&path, header(grid, 1), false).expect("create");
    for layer in 1..=3 {
        store
            .write_layer(&sample(grid, layer), json!(layer))
            .expect("write");
    }
    path
}

fn chunk_file(path: &Path, channel: Channel, z: u32) -> PathBuf {
    path.join(channel.name()).join(format!("0/c/{z}/0/0"))
}

#[test]
fn a_missing_chunk_is_an_error_naming_the_file_not_no_data() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = three_layer_store(dir.path());
    let file = chunk_file(&path, Channel::Thickness, 1);
    fs::remove_file(&file).expect("rm");
    let store = Store::open(&path).expect("open");
    let err = store
        .read_map(Channel::Thickness, 2)
        .expect_err("missing chunk");
    assert!(
        matches!(err, StoreError::MissingChunk { layer: 2, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("thickness/0/c/1/0/0"), "{err}");
    // Geometry, whose fill value means "powder", is no exception.
    fs::remove_file(chunk_file(&path, Channel::Geometry, 0)).expect("rm");
    assert!(matches!(
        store.read_geometry(1),
        Err(StoreError::MissingChunk { layer: 1, .. })
    ));
    // Other layers still read.
    assert_layer_eq(&store, &sample(small_grid(), 3));
}

#[test]
fn a_flipped_bit_is_an_error_not_a_value() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = three_layer_store(dir.path());
    let file = chunk_file(&path, Channel::Fused, 2);
    let mut bytes = fs::read(&file).expect("read");
    // A bit in the middle of the compressed data, and separately one in the checksum.
    for at in [bytes.len() / 2, bytes.len() - 1] {
        let original = bytes[at];
        bytes[at] ^= 0x10;
        fs::write(&file, &bytes).expect("write");
        let store = Store::open(&path).expect("open");
        let err = store.read_map(Channel::Fused, 3).expect_err("damaged");
        assert!(
            matches!(err, StoreError::DamagedChunk { layer: 3, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("fused/0/c/2/0/0"), "{err}");
        bytes[at] = original;
    }
    fs::write(&file, &bytes).expect("restore");
    let store = Store::open(&path).expect("open");
    assert_layer_eq(&store, &sample(small_grid(), 3));
}

#[test]
fn a_valid_chunk_of_the_wrong_content_fails_the_record_checksum() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = three_layer_store(dir.path());
    // Layer 1's unfused chunk in layer 2's place: it decodes, but is not layer 2.
    fs::copy(
        chunk_file(&path, Channel::Unfused, 0),
        chunk_file(&path, Channel::Unfused, 1),
    )
    .expect("cp");
    let store = Store::open(&path).expect("open");
    let started = Instant::now();
    let err = store.read_map(Channel::Unfused, 2).expect_err("mismatch");
    assert!(
        matches!(
            err,
            StoreError::ChecksumMismatch {
                layer: 2,
                channel: Channel::Unfused,
                ..
            }
        ),
        "{err}"
    );
    // No writer runs, so there is nothing to wait for.
    assert!(started.elapsed() < Duration::from_secs(2));
    assert!(store.read_map(Channel::Fused, 2).is_ok());
}

#[test]
fn a_reader_opened_before_a_replacement_reads_the_new_layer() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = three_layer_store(dir.path());
    let reader = Store::open(&path).expect("open");
    let mut other = sample(small_grid(), 2);
    other.fused.data.iter_mut().for_each(|v| *v += 1.0);
    let mut writer = Store::open(&path).expect("open");
    writer.write_layer(&other, json!(2)).expect("replace");
    drop(writer);
    let got = reader.read_layer(2).expect("read");
    assert_eq!(bits(&got.fused), bits(&other.fused));
    assert_eq!(bits(&got.unfused), bits(&other.unfused));
}

#[test]
fn garbage_in_a_channel_group_is_noticed() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = three_layer_store(dir.path());
    let group = path.join("height/zarr.json");
    for garbage in [
        "{not json",
        r#"{"zarr_format": 3, "node_type": "array"}"#,
        r#"{"zarr_format": 3, "node_type": "group", "attributes": {}}"#,
    ] {
        fs::write(&group, garbage).expect("write");
        let err = Store::open(&path).expect_err("garbage");
        assert!(matches!(err, StoreError::NotAStore { .. }), "{err}");
        assert!(err.to_string().contains("height/zarr.json"), "{err}");
    }
}

#[test]
fn staged_stores_appear_complete_or_not_at_all() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("new.zarr");
    let grid = small_grid();
    let lock = lock::acquire(&path, "test").expect("lock");
    let mut store = Store::create_staged(&path, header(grid, 1), lock, None).expect("stage");
    store
        .write_layer(&sample(grid, 1), json!(1))
        .expect("write");
    assert_eq!(presence(&path), Presence::Absent);
    store.commit(false).expect("commit");
    assert_layer_eq(&Store::open(&path).expect("open"), &sample(grid, 1));
    drop(store);
    // A replacement swaps in whole; nothing is left beside it.
    let lock = lock::acquire(&path, "test").expect("lock");
    let mut store = Store::create_staged(&path, header(grid, 1), lock, None).expect("stage");
    store
        .write_layer(&sample(grid, 7), json!(7))
        .expect("write");
    assert_eq!(Store::open(&path).expect("old").layers(), &[1]);
    assert!(matches!(
        store.commit(false),
        Err(StoreError::Exists { .. })
    ));
    assert_eq!(Store::open(&path).expect("old kept").layers(), &[1]);
    drop(store);
    let lock = lock::acquire(&path, "test").expect("lock");
    let mut store = Store::create_staged(&path, header(grid, 1), lock, None).expect("stage");
    store
        .write_layer(&sample(grid, 7), json!(7))
        .expect("write");
    store.commit(true).expect("replace");
    assert_eq!(Store::open(&path).expect("new").layers(), &[7]);
    drop(store);
    let names: Vec<String> = fs::read_dir(dir.path())
        .expect("ls")
        .map(|e| e.expect("e").file_name().to_string_lossy().into_owned())
        .collect();
    let mut names = names;
    names.sort();
    assert_eq!(names, vec!["new.zarr"]);
}

#[test]
fn what_a_killed_creation_leaves_is_recognised_and_replaced() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("u.zarr");
    fs::create_dir_all(path.join("fused/0")).expect("mkdir");
    fs::create_dir_all(path.join("records")).expect("mkdir");
    fs::write(path.join(".zarr.json.tmp"), "{").expect("write");
    assert_eq!(presence(&path), Presence::Unfinished);
    let err = Store::open(&path).expect_err("unfinished");
    assert!(matches!(err, StoreError::Unfinished { .. }), "{err}");
    assert!(err.to_string().contains("without --append"), "{err}");
    Store::create(&path, header(small_grid(), 1), true).expect("replace");
    assert!(Store::open(&path).expect("open").layers().is_empty());
    // A stale staging directory of a killed writer goes on the next write.
    let stale = dir.path().join(".u.zarr.partial-999999999");
    fs::create_dir_all(stale.join("fused")).expect("mkdir");
    let lock = lock::acquire(&path, "test").expect("lock");
    let mut store = Store::open_writer(&path, lock).expect("open");
    assert!(!stale.exists());
    store
        .write_layer(&sample(small_grid(), 1), json!(1))
        .expect("write");
    // Other files are never taken for a store.
    let foreign = dir.path().join("f.zarr");
    fs::create_dir(&foreign).expect("mkdir");
    fs::write(foreign.join("notes.txt"), "keep").expect("write");
    assert_eq!(presence(&foreign), Presence::Foreign);
}

#[test]
fn a_rewrite_mark_survives_until_ended_and_readers_see_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = three_layer_store(dir.path());
    let mut store = Store::open(&path).expect("open");
    let mark = Rewrite {
        layers: vec![2, 3],
        from_inputs: vec![2],
        command: "ingest --layers 2..2".into(),
    };
    store.begin_rewrite(mark.clone()).expect("begin");
    // Killed here: the mark stays, and a reader says so.
    drop(store);
    let reader = Store::open(&path).expect("open");
    assert_eq!(reader.rewrite(), Some(&mark));
    let warning = reader.reader_warning().expect("warning");
    assert!(
        warning.contains("interrupted rewrite of layers 2..3"),
        "{warning}"
    );
    let mut store = Store::open(&path).expect("open");
    store.end_rewrite().expect("end");
    drop(store);
    assert!(Store::open(&path).expect("open").rewrite().is_none());
}

#[test]
fn verify_reports_what_is_missing_or_damaged() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = three_layer_store(dir.path());
    let clean = verify::verify(&path);
    assert!(clean.ok(), "{:?}", clean.problems);
    assert_eq!(clean.layers, vec![1, 2, 3]);
    assert_eq!(clean.checked, 3 * Channel::ALL.len());
    fs::remove_file(chunk_file(&path, Channel::Height, 2)).expect("rm");
    let file = chunk_file(&path, Channel::Geometry, 0);
    let mut bytes = fs::read(&file).expect("read");
    bytes[0] ^= 1;
    fs::write(&file, &bytes).expect("write");
    // And an interrupted append: chunks of layer 5, unlisted.
    let mut store = Store::open(&path).expect("open");
    store
        .write_layer_chunks(&sample(small_grid(), 5))
        .expect("chunks");
    drop(store);
    let report = verify::verify(&path);
    assert_eq!(report.problems.len(), 2, "{:?}", report.problems);
    let missing = &report.problems[0];
    assert_eq!(
        (missing.layer, missing.channel),
        (Some(1), Some(Channel::Geometry))
    );
    let second = &report.problems[1];
    assert_eq!(
        (second.layer, second.channel),
        (Some(3), Some(Channel::Height))
    );
    assert_eq!(
        second.file.as_deref(),
        Some(chunk_file(&path, Channel::Height, 2).as_path())
    );
    assert!(
        report.notes.iter().any(|n| n.contains("unlisted layer 5")),
        "{:?}",
        report.notes
    );
    // Not a store at all: one problem, no panic.
    let report = verify::verify(&dir.path().join("nothing"));
    assert_eq!(report.problems.len(), 1);
}

#[test]
fn appending_after_a_reopen_gives_the_bytes_of_one_go() {
    let dir = tempfile::tempdir().expect("tempdir");
    let grid = small_grid();
    let one_go = dir.path().join("a.zarr");
    let mut store = Store::create(&one_go, header(grid, 1), false).expect("create");
    for layer in 1..=2 {
        store
            .write_layer(&sample(grid, layer), json!(layer))
            .expect("write");
    }
    drop(store);
    let reopened = dir.path().join("b.zarr");
    let mut store = Store::create(&reopened, header(grid, 1), false).expect("create");
    store
        .write_layer(&sample(grid, 1), json!(1))
        .expect("write");
    drop(store);
    let mut store = Store::open(&reopened).expect("open");
    store
        .write_layer(&sample(grid, 2), json!(2))
        .expect("write");
    assert_eq!(snapshot(&one_go), snapshot(&reopened));
}

#[test]
fn channel_checksums_are_the_crc32c_of_the_little_endian_bytes() {
    // Layer records of every store so far hold this checksum: a faster computation must
    // give the same value, across its buffer's boundaries and for NaN and signed zero.
    let values: Vec<f32> = (0..10_001)
        .map(|k| match k % 7 {
            0 => f32::NAN,
            1 => -0.0,
            _ => (k as f32 * 0.37).sin() * 0.2,
        })
        .collect();
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    for n in [0, 1, 4095, 4096, 4097, 10_001] {
        assert_eq!(
            crc_f32(&values[..n]),
            format!("{:08x}", crc32c::crc32c(&bytes[..4 * n])),
            "{n} values"
        );
    }
    // The empty slice and one known value pin the format itself.
    assert_eq!(crc_f32(&[]), "00000000");
    assert_eq!(
        crc_f32(&[1.0]),
        format!("{:08x}", crc32c::crc32c(&[0, 0, 0x80, 0x3f]))
    );
}

/// Rewrites `path`'s chunks as format 3 wrote them (gzip then crc32c) and marks it format 3.
/// Rewrites every channel's level 0 (one chunk per layer) unsharded with `compressor` then
/// crc32c, as stores before format 6 were, and drops the records' tile sums.
fn unshard_level_0(path: &Path, compressor: Value) {
    use zarrs::array::Array;
    use zarrs::filesystem::FilesystemStore;
    let fs_store = Arc::new(FilesystemStore::new(path).expect("fs store"));
    for channel in Channel::ALL {
        let node = format!("/{}/0", channel.name());
        let meta_path = path.join(channel.name()).join("0/zarr.json");
        let old = Array::open(fs_store.clone(), &node).expect("open array");
        let chunks: Vec<zarrs::array::ArrayBytes<'static>> = (0..old.shape()[0])
            .map(|z| old.retrieve_chunk(&[z, 0, 0]).expect("chunk"))
            .collect();
        let mut meta: Value = serde_json::from_slice(&fs::read(&meta_path).unwrap()).unwrap();
        let mut bytes = json!({"name": "bytes"});
        if channel != Channel::Geometry {
            bytes["configuration"] = json!({"endian": "little"});
        }
        meta["codecs"] = json!([bytes, compressor, {"name": "crc32c"}]);
        fs::write(&meta_path, serde_json::to_vec(&meta).unwrap()).unwrap();
        let plain = Array::open(fs_store.clone(), &node).expect("reopen array");
        for (z, bytes) in chunks.into_iter().enumerate() {
            let keep = CodecOptions::default().with_store_empty_chunks(true);
            plain
                .store_chunk_opt(&[z as u64, 0, 0], bytes, &keep)
                .expect("store chunk");
        }
    }
    for entry in fs::read_dir(path.join("records")).expect("records") {
        let file = entry.expect("entry").path().join("zarr.json");
        if file.exists() {
            let mut doc: Value = serde_json::from_slice(&fs::read(&file).unwrap()).unwrap();
            doc["attributes"]["stereoct"]
                .as_object_mut()
                .expect("record")
                .remove("tiles");
            fs::write(&file, serde_json::to_vec(&doc).unwrap()).unwrap();
        }
    }
}

fn as_format_3(path: &Path) {
    unshard_level_0(path, json!({"name": "gzip", "configuration": {"level": 5}}));
    let root = path.join("zarr.json");
    let mut doc: Value = serde_json::from_slice(&fs::read(&root).unwrap()).unwrap();
    doc["attributes"]["stereoct"]["format_version"] = json!(3);
    doc["attributes"]["stereoct"]
        .as_object_mut()
        .unwrap()
        .remove("levels");
    fs::write(&root, serde_json::to_vec(&doc).unwrap()).unwrap();
}

#[test]
fn new_stores_are_zstd_and_format_3_gzip_stores_still_read_and_append() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = three_layer_store(dir.path());
    let meta: Value =
        serde_json::from_slice(&fs::read(path.join("fused/0/zarr.json")).unwrap()).unwrap();
    let names: Vec<&str> = meta["codecs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["sharding_indexed"]);
    let inner: Vec<&str> = meta["codecs"][0]["configuration"]["codecs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(inner, ["bytes", "zstd", "crc32c"]);
    // zstd's frame magic: the shard's one tile starts it, its index ends it.
    let chunk = fs::read(chunk_file(&path, Channel::Fused, 0)).unwrap();
    assert_eq!(chunk[..4], [0x28, 0xb5, 0x2f, 0xfd]);

    as_format_3(&path);
    assert_eq!(
        fs::read(chunk_file(&path, Channel::Fused, 0)).unwrap()[..2],
        [0x1f, 0x8b]
    );
    let mut store = Store::open(&path).expect("open format 3");
    assert_eq!(store.format_version(), 3);
    for layer in 1..=3 {
        assert_layer_eq(&store, &sample(small_grid(), layer));
    }
    // An append keeps the array's own codecs: the new layer is gzip too, and reads back.
    store
        .write_layer(&sample(small_grid(), 4), json!(4))
        .expect("append to format 3");
    assert_eq!(
        fs::read(chunk_file(&path, Channel::Fused, 3)).unwrap()[..2],
        [0x1f, 0x8b]
    );
    let store = Store::open(&path).expect("reopen");
    assert_eq!(store.format_version(), 3);
    for layer in 1..=4 {
        assert_layer_eq(&store, &sample(small_grid(), layer));
    }
}

/// 261 x 131 nodes: odd both ways, so the last column and row of every level cover what
/// the edge leaves (1 x 1, 1 x 3, ... level-0 nodes). Three levels: 131 x 66, 66 x 33.
fn level_grid_0() -> Grid {
    Grid {
        origin_mm: [1.0, 2.0],
        spacing_mm: 0.25,
        nx: 261,
        ny: 131,
    }
}

/// Integers `i + 1000 j (+ 10^6 layer)` (sums of them are exact in f64, and their means of
/// 2^k values exact in f32), NaN at `i % 7 == 3 && j % 3 == 1`; `fused` NaN on the 4 x 4
/// corner block too, and geometry part on an odd-sided rectangle with one stray node.
fn level_layer(layer: u32) -> LayerData {
    let g = level_grid_0();
    let base = 1.0e6 * layer as f32;
    let field = |k: f32, hole: &dyn Fn(usize, usize) -> bool| {
        let mut m = Map2::filled(g.nx, g.ny, 0.0);
        for j in 0..g.ny {
            for i in 0..g.nx {
                let hole = (i % 7 == 3 && j % 3 == 1) || hole(i, j);
                let v = base + k + i as f32 + 1000.0 * j as f32;
                m.set(i, j, if hole { f32::NAN } else { v });
            }
        }
        m
    };
    let none = |_: usize, _: usize| false;
    let mut geometry = Mask2 {
        nx: g.nx,
        ny: g.ny,
        data: vec![0; g.len()],
    };
    for j in 5..40 {
        for i in (10 + layer as usize)..77 {
            geometry.data[j * g.nx + i] = 255;
        }
    }
    geometry.data[100 * g.nx + 200] = 9;
    LayerData {
        layer,
        unfused: field(0.0, &none),
        fused: field(0.5, &|i, j| i < 4 && j < 4),
        thickness: field(-3.0, &none),
        densification: field(2.0, &none),
        fused_thickness: field(7.0, &none),
        height: Map2::nan(&g),
        geometry,
    }
}

/// Level `level` of `m` computed the plain way: every node's block of level 0, its finite
/// values summed in f64 and divided by their count.
fn block_means(m: &Map2, level: usize) -> Map2 {
    let b = 1usize << level;
    let (nx, ny) = (m.nx.div_ceil(b), m.ny.div_ceil(b));
    let mut out = Map2::filled(nx, ny, f32::NAN);
    for jj in 0..ny {
        for ii in 0..nx {
            let (mut s, mut n) = (0.0f64, 0u32);
            for j in jj * b..((jj + 1) * b).min(m.ny) {
                for i in ii * b..((ii + 1) * b).min(m.nx) {
                    let v = m.get(i, j);
                    if v.is_finite() {
                        s += f64::from(v);
                        n += 1;
                    }
                }
            }
            if n > 0 {
                out.set(ii, jj, (s / f64::from(n)) as f32);
            }
        }
    }
    out
}

fn block_majority(m: &Mask2, level: usize) -> Mask2 {
    let b = 1usize << level;
    let (nx, ny) = (m.nx.div_ceil(b), m.ny.div_ceil(b));
    let mut data = vec![0u8; nx * ny];
    for jj in 0..ny {
        for ii in 0..nx {
            let mut block = Vec::new();
            for j in jj * b..((jj + 1) * b).min(m.ny) {
                for i in ii * b..((ii + 1) * b).min(m.nx) {
                    block.push(m.data[j * m.nx + i]);
                }
            }
            let part = block.iter().filter(|&&g| g != 0).count();
            if 2 * part >= block.len() {
                data[jj * nx + ii] = block.iter().copied().max().unwrap_or(0);
            }
        }
    }
    Mask2 { nx, ny, data }
}

fn level_store(dir: &Path, layers: std::ops::RangeInclusive<u32>) -> (PathBuf, Store) {
    let path = dir.join("levels.zarr");
    let mut store = Store::create(&path, header(level_grid_0(), 1), false).expect("create");
    for layer in layers {
        store
            .write_layer(&level_layer(layer), json!(layer))
            .expect("write");
    }
    (path, store)
}

fn assert_levels_of(store: &Store, want: &LayerData) {
    for level in 0..store.level_count() {
        for c in Channel::FLOAT {
            let got = store
                .read_map_level(c, want.layer, level)
                .expect("read level");
            let w = block_means(want.map(c).expect("float"), level);
            assert_eq!((got.nx, got.ny), (w.nx, w.ny), "{c} level {level}");
            assert_eq!(
                bits(&got),
                bits(&w),
                "{c} layer {} level {level}",
                want.layer
            );
        }
        let got = store
            .read_geometry_level(want.layer, level)
            .expect("geometry level");
        assert_eq!(
            got,
            block_majority(&want.geometry, level),
            "geometry layer {} level {level}",
            want.layer
        );
    }
}

#[test]
fn levels_are_the_block_means_of_level_0_cut_by_the_edge() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (path, store) = level_store(dir.path(), 1..=2);
    assert_eq!(store.level_count(), 3);
    let l1 = store.level_grid(1).expect("level 1");
    let l2 = store.level_grid(2).expect("level 2");
    assert_eq!((l1.nx, l1.ny, l1.spacing_mm), (131, 66, 0.5));
    assert_eq!((l2.nx, l2.ny, l2.spacing_mm), (66, 33, 1.0));
    assert!(store.level_grid(3).is_none());
    let reopened = Store::open(&path).expect("open");
    for layer in 1..=2 {
        assert_levels_of(&store, &level_layer(layer));
        assert_levels_of(&reopened, &level_layer(layer));
    }

    // By hand, layer 1 (base 10^6). Level 1, node (1, 0): nodes (2..4, 0..2) less the hole
    // at (3, 1): (2 + 3 + 1002) / 3.
    let u1 = store
        .read_map_level(Channel::Unfused, 1, 1)
        .expect("level 1");
    assert_eq!(u1.get(1, 0), (1.0e6 + 1007.0f64 / 3.0) as f32);
    // The corner of level 1 covers node (260, 130) alone; of level 2, (260, 128..131).
    assert_eq!(u1.get(130, 65), 1.0e6 + 260.0 + 130_000.0);
    let u2 = store
        .read_map_level(Channel::Unfused, 1, 2)
        .expect("level 2");
    assert_eq!(u2.get(65, 32), 1.0e6 + 260.0 + 129_000.0);
    // Level 2, node (2, 1): the full block i 8..12, j 4..8 less its holes (10, 4), (10, 7).
    let sum: f64 = (8..12)
        .flat_map(|i| (4..8).map(move |j| (i, j)))
        .filter(|&(i, j)| (i, j) != (10, 4) && (i, j) != (10, 7))
        .map(|(i, j)| 1.0e6 + f64::from(i) + 1000.0 * f64::from(j))
        .sum();
    assert_eq!(u2.get(2, 1), (sum / 14.0) as f32);
    // All NaN below: NaN above, at every level.
    for level in 1..=2 {
        let f = store
            .read_map_level(Channel::Fused, 1, level)
            .expect("fused");
        assert!(f.get(0, 0).is_nan(), "level {level}");
        assert!(!f.get(2, 2).is_nan(), "level {level}");
    }
    // Height is all NaN: so is each level.
    let h = store.read_map_level(Channel::Height, 2, 2).expect("height");
    assert!(h.data.iter().all(|v| v.is_nan()));
    // Geometry: the rectangle x 11..77, y 5..40 of layer 1. Level 1 node (5, 2) covers
    // x 10..12 (x 11 part), y 4..6 (y 5 part): 1 of 4, powder; (38, 19) covers x 76..78:
    // 2 of 4, part. The stray node of value 9 is outvoted.
    let g1 = store.read_geometry_level(1, 1).expect("geometry 1");
    assert_eq!(g1.data[2 * g1.nx + 5], 0);
    assert_eq!(g1.data[3 * g1.nx + 6], 255);
    assert_eq!(g1.data[19 * g1.nx + 38], 255);
    assert_eq!(g1.data[50 * g1.nx + 100], 0);

    // A volume at a level is the level's slices stacked.
    let vol = store
        .read_volume_level(Channel::Thickness, 2, (1, 2))
        .expect("volume");
    assert_eq!((vol.grid.nx, vol.grid.ny, vol.nz), (66, 33, 2));
    assert_eq!(vol.values.len(), 2 * 66 * 33);
    let second = block_means(&level_layer(2).thickness, 2);
    assert_eq!(
        vol.values[66 * 33..]
            .iter()
            .map(|v| v.to_bits())
            .collect::<Vec<_>>(),
        bits(&second)
    );
    assert!(matches!(
        store.read_volume_level(Channel::Thickness, 2, (1, 3)),
        Err(StoreError::LayerNotInStore { layer: 3, .. })
    ));
    let err = store
        .read_map_level(Channel::Fused, 1, 3)
        .expect_err("no level 3");
    assert!(
        matches!(
            err,
            StoreError::NoSuchLevel {
                level: 3,
                count: 3,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("levels 0 to 2"), "{err}");
}

#[test]
fn level_metadata_is_ngff_multiscales_with_doubling_xy_scale() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (path, _store) = level_store(dir.path(), 1..=2);
    let read =
        |p: &Path| -> Value { serde_json::from_slice(&fs::read(p).expect("read")).expect("json") };
    assert_eq!(
        read(&path.join("zarr.json"))["attributes"]["stereoct"]["levels"],
        json!(3)
    );
    for channel in Channel::ALL {
        let doc = read(&path.join(channel.name()).join("zarr.json"));
        let ms = &doc["attributes"]["ome"]["multiscales"][0];
        assert_eq!(ms["type"], json!("mean"));
        let datasets = ms["datasets"].as_array().expect("datasets");
        assert_eq!(datasets.len(), 3);
        for (level, d) in datasets.iter().enumerate() {
            assert_eq!(d["path"], json!(level.to_string()));
            let f = (1u32 << level) as f64;
            let ct = &d["coordinateTransformations"];
            assert_eq!(ct[0]["scale"], json!([0.06, 0.25 * f, 0.25 * f]));
            // Node 0 of level l sits at the centre of level-0 nodes 0..2^l.
            let shift = (f - 1.0) / 2.0 * 0.25;
            assert_eq!(ct[1]["translation"], json!([0.0, 2.0 + shift, 1.0 + shift]));
            let arr = read(&path.join(format!("{}/{level}/zarr.json", channel.name())));
            let (nx, ny) = (261usize.div_ceil(1 << level), 131usize.div_ceil(1 << level));
            assert_eq!(arr["shape"], json!([2, ny, nx]), "{channel} {level}");
            // One shard per layer, of whole 256-node tiles where the grid is larger.
            let shard = |n: usize| if n > 256 { n.next_multiple_of(256) } else { n };
            assert_eq!(
                arr["chunk_grid"]["configuration"]["chunk_shape"],
                json!([1, shard(ny), shard(nx)])
            );
        }
    }
    let rec = read(&path.join("records/2/zarr.json"));
    let sums = &rec["attributes"]["stereoct"]["level_checksums"];
    assert_eq!(
        sums.as_object()
            .expect("level checksums")
            .keys()
            .collect::<Vec<_>>(),
        ["1", "2"]
    );
    assert_eq!(
        sums["2"]["unfused"],
        json!(crc_f32(&block_means(&level_layer(2).unfused, 2).data))
    );
}

/// Every file under `root` with its bytes and modification time.
fn snapshot_times(root: &Path) -> BTreeMap<PathBuf, (Vec<u8>, std::time::SystemTime)> {
    snapshot(root)
        .into_iter()
        .map(|(rel, bytes)| {
            let mtime = fs::metadata(root.join(&rel))
                .and_then(|m| m.modified())
                .expect("mtime");
            (rel, (bytes, mtime))
        })
        .collect()
}

/// The files that differ (added, removed, other bytes or a new mtime) between snapshots.
fn changed(
    before: &BTreeMap<PathBuf, (Vec<u8>, std::time::SystemTime)>,
    after: &BTreeMap<PathBuf, (Vec<u8>, std::time::SystemTime)>,
) -> Vec<String> {
    let mut out: Vec<String> = after
        .iter()
        .filter(|(p, v)| before.get(*p) != Some(v))
        .chain(before.iter().filter(|(p, _)| !after.contains_key(*p)))
        .map(|(p, _)| p.display().to_string())
        .collect();
    out.sort();
    out.dedup();
    out
}

#[test]
fn an_append_writes_its_own_chunks_at_every_level_and_no_other_chunk() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (path, mut store) = level_store(dir.path(), 1..=2);
    let before = snapshot_times(&path);
    // Past the file system's timestamp granularity, so a rewrite would show.
    std::thread::sleep(Duration::from_millis(50));
    store
        .write_layer(&level_layer(3), json!(3))
        .expect("append");
    let mut want: Vec<String> = vec!["records/3/zarr.json".into(), "zarr.json".into()];
    for c in Channel::ALL {
        for level in 0..3 {
            want.push(format!("{c}/{level}/c/2/0/0"));
            // The z extent grows: the array's metadata, not another layer's chunk.
            want.push(format!("{c}/{level}/zarr.json"));
        }
    }
    want.sort();
    assert_eq!(changed(&before, &snapshot_times(&path)), want);

    // Replacing a layer in the middle rewrites its chunks at every level and its record.
    let before = snapshot_times(&path);
    std::thread::sleep(Duration::from_millis(50));
    let mut other = level_layer(2);
    other.unfused.data.iter_mut().for_each(|v| *v += 0.5);
    other.geometry.data.fill(0);
    store.write_layer(&other, json!(2)).expect("replace");
    let got = changed(&before, &snapshot_times(&path));
    let mut want: Vec<String> = vec!["records/2/zarr.json".into(), "zarr.json".into()];
    for c in Channel::ALL {
        for level in 0..3 {
            want.push(format!("{c}/{level}/c/1/0/0"));
        }
    }
    want.sort();
    assert_eq!(got, want);
    assert_levels_of(&store, &other);
    assert_levels_of(&store, &level_layer(3));
}

#[test]
fn a_replaced_layer_caught_before_its_record_fails_at_every_level_and_verify_says_so() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (path, mut store) = level_store(dir.path(), 1..=3);
    // An interrupted replacement of layer 2 (chunks of other data, old record) and an
    // interrupted append of layer 5.
    let mut other = level_layer(2);
    other.densification.data.iter_mut().for_each(|v| *v *= 2.0);
    store.write_layer_chunks(&other).expect("chunks");
    store.write_layer_chunks(&level_layer(5)).expect("chunks");
    drop(store);
    let store = Store::open(&path).expect("open");
    for level in 0..3 {
        let err = store
            .read_map_level(Channel::Densification, 2, level)
            .expect_err("stale record");
        assert!(
            matches!(
                err,
                StoreError::ChecksumMismatch {
                    layer: 2,
                    channel: Channel::Densification,
                    ..
                }
            ),
            "{err}"
        );
        assert_eq!(
            err.to_string().contains(&format!("level {level}:")),
            level > 0,
            "{err}"
        );
        assert!(matches!(
            store.read_map_level(Channel::Unfused, 5, level),
            Err(StoreError::LayerNotInStore { layer: 5, .. })
        ));
    }
    let report = verify::verify(&path);
    let bad: Vec<_> = report
        .problems
        .iter()
        .map(|p| (p.layer, p.channel))
        .collect();
    // Level 0 fails its record; levels 1 and 2 are not checked against a level 0 that
    // failed, so one problem.
    assert_eq!(bad, vec![(Some(2), Some(Channel::Densification))]);
    assert!(
        report.notes.iter().any(|n| n.contains("unlisted layer 5")),
        "{:?}",
        report.notes
    );
    // The next write of the layer repairs every level.
    let mut store = Store::open(&path).expect("open");
    store.write_layer(&other, json!(2)).expect("rewrite");
    assert_levels_of(&store, &other);
    assert!(verify::verify(&path).ok());
}

#[test]
fn verify_checks_level_chunks_and_that_levels_are_level_0_downsampled() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (path, store) = level_store(dir.path(), 1..=3);
    drop(store);
    let clean = verify::verify(&path);
    assert!(clean.ok(), "{:?}", clean.problems);
    assert_eq!(clean.checked, 3 * Channel::ALL.len());
    // A missing level-2 chunk, named.
    let missing = path.join("thickness/2/c/0/0/0");
    fs::remove_file(&missing).expect("rm");
    // A flipped bit in a level-1 chunk.
    let flipped = path.join("geometry/1/c/1/0/0");
    let mut bytes = fs::read(&flipped).expect("read");
    let at = bytes.len() / 2;
    bytes[at] ^= 0x08;
    fs::write(&flipped, &bytes).expect("write");
    // A level that agrees with its record but is not level 0 downsampled: layer 2's
    // level-1 fused chunk in layer 3's place, and the record's checksums to match it.
    fs::copy(path.join("fused/1/c/1/0/0"), path.join("fused/1/c/2/0/0")).expect("cp");
    let rec_path = path.join("records/3/zarr.json");
    let mut rec: Value = serde_json::from_slice(&fs::read(&rec_path).expect("read")).expect("json");
    let layer_2 = block_means(&level_layer(2).fused, 1).data;
    rec["attributes"]["stereoct"]["level_checksums"]["1"]["fused"] = json!(crc_f32(&layer_2));
    // 131 x 66 nodes: one tile.
    rec["attributes"]["stereoct"]["tiles"]["levels"]["1"]["fused"] = json!([crc_f32(&layer_2)]);
    fs::write(&rec_path, serde_json::to_vec(&rec).expect("ser")).expect("write");

    let report = verify::verify(&path);
    let found: Vec<_> = report
        .problems
        .iter()
        .map(|p| (p.layer, p.channel, p.file.clone()))
        .collect();
    assert_eq!(
        found,
        vec![
            (Some(1), Some(Channel::Thickness), Some(missing)),
            (Some(2), Some(Channel::Geometry), Some(flipped)),
            (Some(3), Some(Channel::Fused), None),
        ],
        "{:?}",
        report.problems
    );
    assert!(
        report.problems[2]
            .message
            .contains("not level 0 downsampled"),
        "{}",
        report.problems[2].message
    );
}

/// Turns a format-5 store into what format 4 wrote: level 0 only.
fn as_format_4(path: &Path) {
    unshard_level_0(
        path,
        json!({"name": "zstd", "configuration": {"level": 3, "checksum": false}}),
    );
    let read =
        |p: &Path| -> Value { serde_json::from_slice(&fs::read(p).expect("read")).expect("json") };
    for channel in Channel::ALL {
        for level in 1.. {
            let dir = path.join(channel.name()).join(level.to_string());
            if !dir.exists() {
                break;
            }
            fs::remove_dir_all(dir).expect("rm level");
        }
        let group = path.join(channel.name()).join("zarr.json");
        let mut doc = read(&group);
        let ms = &mut doc["attributes"]["ome"]["multiscales"][0];
        ms["datasets"].as_array_mut().expect("datasets").truncate(1);
        let ms = ms.as_object_mut().expect("multiscales");
        ms.remove("type");
        ms.remove("metadata");
        fs::write(&group, serde_json::to_vec(&doc).expect("ser")).expect("write");
    }
    for entry in fs::read_dir(path.join("records")).expect("records") {
        let file = entry.expect("entry").path().join("zarr.json");
        if file.exists() {
            let mut doc = read(&file);
            doc["attributes"]["stereoct"]
                .as_object_mut()
                .expect("record")
                .remove("level_checksums");
            fs::write(&file, serde_json::to_vec(&doc).expect("ser")).expect("write");
        }
    }
    let root = path.join("zarr.json");
    let mut doc = read(&root);
    doc["attributes"]["stereoct"]["format_version"] = json!(4);
    doc["attributes"]["stereoct"]
        .as_object_mut()
        .expect("attrs")
        .remove("levels");
    fs::write(&root, serde_json::to_vec(&doc).expect("ser")).expect("write");
}

#[test]
fn a_format_4_store_reads_and_appends_at_level_0_only() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (path, store) = level_store(dir.path(), 1..=2);
    drop(store);
    as_format_4(&path);
    let mut store = Store::open(&path).expect("open format 4");
    assert_eq!((store.format_version(), store.level_count()), (4, 1));
    store
        .write_layer(&level_layer(3), json!(3))
        .expect("append");
    drop(store);
    let store = Store::open(&path).expect("reopen");
    assert_eq!((store.format_version(), store.level_count()), (4, 1));
    for layer in 1..=3 {
        assert_levels_of(&store, &level_layer(layer));
    }
    assert!(matches!(
        store.read_map_level(Channel::Fused, 3, 1),
        Err(StoreError::NoSuchLevel {
            level: 1,
            count: 1,
            ..
        })
    ));
    assert!(!path.join("fused/1").exists());
    assert!(store.record(3).expect("record").level_checksums.is_none());
    let root: Value =
        serde_json::from_slice(&fs::read(path.join("zarr.json")).expect("read")).expect("json");
    assert!(root["attributes"]["stereoct"].get("levels").is_none());
    assert!(verify::verify(&path).ok());
    // A root whose level count disagrees with its format is refused, naming it.
    let mut bad = root.clone();
    bad["attributes"]["stereoct"]["levels"] = json!(3);
    fs::write(
        path.join("zarr.json"),
        serde_json::to_vec(&bad).expect("ser"),
    )
    .expect("write");
    let err = Store::open(&path).expect_err("format 4 with levels");
    assert!(err.to_string().contains("levels"), "{err}");
}

#[test]
fn upgrade_rewrites_a_format_4_store_as_a_fresh_current_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (path, store) = level_store(dir.path(), 1..=3);
    drop(store);
    let fresh = snapshot(&path);
    as_format_4(&path);
    let done = upgrade::upgrade(&path).expect("upgrade");
    assert_eq!(
        done,
        upgrade::Upgraded {
            from: 4,
            to: FORMAT_VERSION,
            layers: 3,
            levels: 3
        }
    );
    // Every level, record and checksum as a store written at this format from the start.
    assert_same_files(&snapshot(&path), &fresh);
    let names: Vec<_> = fs::read_dir(dir.path())
        .expect("ls")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("levels.zarr")]);
    let again = upgrade::upgrade(&path).expect("no-op");
    assert_eq!((again.from, again.to), (FORMAT_VERSION, FORMAT_VERSION));
    assert_same_files(&snapshot(&path), &fresh);

    // An unfinished rewrite is resumed by ingest, not papered over by an upgrade.
    as_format_4(&path);
    let mut store = Store::open(&path).expect("open");
    store
        .begin_rewrite(Rewrite {
            layers: vec![2],
            from_inputs: vec![2],
            command: "ingest".into(),
        })
        .expect("mark");
    drop(store);
    let before = snapshot(&path);
    let err = upgrade::upgrade(&path).expect_err("rewrite pending");
    assert!(
        err.to_string().contains("interrupted rewrite of layer 2"),
        "{err}"
    );
    assert_eq!(snapshot(&path), before);
}

/// 300 x 270 nodes: 2 x 2 tiles at level 0 (the right and bottom ones 44 and 14 wide),
/// one at levels 1 (150 x 135) and 2 (75 x 68).
fn tiled_grid() -> Grid {
    Grid {
        origin_mm: [0.0, 0.0],
        spacing_mm: 0.144,
        nx: 300,
        ny: 270,
    }
}

fn tiled_store(dir: &Path) -> PathBuf {
    let path = dir.join("tiled.zarr");
    let grid = tiled_grid();
    let mut store = Store::create(&path, header(grid, 1), false).expect("create");
    for layer in 1..=2 {
        store
            .write_layer(&sample(grid, layer), json!(layer))
            .expect("write");
    }
    path
}

fn rect(i0: usize, i1: usize, j0: usize, j1: usize) -> NodeRect {
    NodeRect { i0, i1, j0, j1 }
}

fn crop_bits(m: &Map2, r: &NodeRect) -> Vec<u32> {
    (r.j0..r.j1)
        .flat_map(|j| (r.i0..r.i1).map(move |i| m.data[j * m.nx + i].to_bits()))
        .collect()
}

/// The (offset, size) of each tile in a shard file: the index of u64 pairs and its 4-byte
/// crc32c end the file.
fn shard_index(bytes: &[u8], tiles: usize) -> Vec<(usize, usize)> {
    let index = &bytes[bytes.len() - 4 - 16 * tiles..bytes.len() - 4];
    index
        .chunks_exact(16)
        .map(|p| {
            let word = |b: &[u8]| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize;
            (word(&p[..8]), word(&p[8..]))
        })
        .collect()
}

#[test]
fn region_reads_equal_the_crop_of_a_whole_read_across_tile_edges() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = tiled_store(dir.path());
    let store = Store::open(&path).expect("open");
    let meta: Value =
        serde_json::from_slice(&fs::read(path.join("fused/0/zarr.json")).unwrap()).unwrap();
    // The shard holds whole tiles, the grid's edge padded.
    assert_eq!(
        meta["chunk_grid"]["configuration"]["chunk_shape"],
        json!([1, 512, 512])
    );
    assert_eq!(
        meta["codecs"][0]["configuration"]["chunk_shape"],
        json!([1, 256, 256])
    );
    let regions = [
        rect(255, 257, 0, 1),     // the two columns either side of the first tile edge
        rect(0, 256, 0, 256),     // exactly the first tile
        rect(256, 300, 256, 270), // the corner tile, cut by both grid edges
        rect(10, 290, 255, 257),  // rows either side of the tile edge, across all tiles
        rect(299, 300, 0, 270),   // the last column
        rect(280, 400, 260, 900), // past the grid: clipped to it
    ];
    for layer in 1..=2 {
        let want = sample(tiled_grid(), layer);
        for r in regions {
            let clip = rect(r.i0, r.i1.min(300), r.j0, r.j1.min(270));
            for c in Channel::FLOAT {
                let got = store.read_map_region(c, layer, 0, r).expect("region");
                assert_eq!((got.nx, got.ny), (clip.width(), clip.height()), "{c} {r:?}");
                assert_eq!(
                    bits(&got),
                    crop_bits(want.map(c).unwrap(), &clip),
                    "{c} {r:?}"
                );
            }
            let g = store.read_geometry_region(layer, 0, r).expect("geometry");
            let whole = &want.geometry;
            let wg: Vec<u8> = (clip.j0..clip.j1)
                .flat_map(|j| (clip.i0..clip.i1).map(move |i| whole.data[j * whole.nx + i]))
                .collect();
            assert_eq!(g.data, wg, "geometry {r:?}");
        }
        // At a level, a region is on that level's grid.
        let l1 = store
            .read_map_level(Channel::Unfused, layer, 1)
            .expect("level 1");
        let r = rect(70, 150, 100, 135);
        let got = store
            .read_map_region(Channel::Unfused, layer, 1, r)
            .expect("level region");
        assert_eq!(bits(&got), crop_bits(&l1, &r));
    }
}

#[test]
fn a_region_read_decodes_only_the_tiles_it_touches() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = tiled_store(dir.path());
    let file = chunk_file(&path, Channel::Thickness, 1);
    let mut bytes = fs::read(&file).expect("read");
    let index = shard_index(&bytes, 4);
    // Damage the first tile's compressed data.
    let (offset, size) = index[0];
    bytes[offset + size / 2] ^= 0x10;
    fs::write(&file, &bytes).expect("write");
    let store = Store::open(&path).expect("open");
    let want = sample(tiled_grid(), 2);
    let corner = rect(256, 300, 256, 270);
    let got = store
        .read_map_region(Channel::Thickness, 2, 0, corner)
        .expect("the corner tile is intact");
    assert_eq!(bits(&got), crop_bits(&want.thickness, &corner));
    for damaged in [rect(0, 1, 0, 1), rect(255, 257, 10, 11)] {
        let err = store
            .read_map_region(Channel::Thickness, 2, 0, damaged)
            .expect_err("a damaged tile");
        assert!(
            matches!(err, StoreError::DamagedChunk { layer: 2, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("thickness/0/c/1/0/0"), "{err}");
    }
    assert!(store.read_map(Channel::Thickness, 2).is_err());
}

#[test]
fn tile_sums_that_disagree_fail_region_reads_of_that_tile_and_verify() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = tiled_store(dir.path());
    let record = path.join("records/1/zarr.json");
    let mut doc: Value = serde_json::from_slice(&fs::read(&record).unwrap()).unwrap();
    let sums = &mut doc["attributes"]["stereoct"]["tiles"]["levels"]["0"]["fused"];
    assert_eq!(sums.as_array().map(Vec::len), Some(4));
    // The recorded tile sums are those of the values written.
    let want = sample(tiled_grid(), 1);
    let tile3 = rect(256, 300, 256, 270);
    let values: Vec<f32> = crop_bits(&want.fused, &tile3)
        .into_iter()
        .map(f32::from_bits)
        .collect();
    assert_eq!(sums[3], json!(crc_f32(&values)));
    sums[3] = json!("00000000");
    fs::write(&record, serde_json::to_vec(&doc).unwrap()).unwrap();

    let store = Store::open(&path).expect("open");
    let err = store
        .read_map_region(Channel::Fused, 1, 0, rect(260, 270, 260, 261))
        .expect_err("tile 3 disagrees");
    assert!(
        matches!(err, StoreError::ChecksumMismatch { layer: 1, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("tile 3: crc32c"), "{err}");
    // Other tiles, and the whole layer (checked by its own checksum), still read.
    let r = rect(0, 10, 0, 10);
    let got = store
        .read_map_region(Channel::Fused, 1, 0, r)
        .expect("tile 0");
    assert_eq!(bits(&got), crop_bits(&want.fused, &r));
    assert!(store.read_map(Channel::Fused, 1).is_ok());
    let report = verify::verify(&path);
    let found: Vec<&str> = report.problems.iter().map(|p| p.message.as_str()).collect();
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].contains("tile sums: tile 3"), "{found:?}");
}

#[test]
fn a_region_of_a_missing_shard_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = tiled_store(dir.path());
    let file = chunk_file(&path, Channel::Height, 0);
    fs::remove_file(&file).expect("rm");
    let store = Store::open(&path).expect("open");
    // Height is all NaN, the fill value: only the check for the file tells it from data.
    let err = store
        .read_map_region(Channel::Height, 1, 0, rect(0, 5, 0, 5))
        .expect_err("missing shard");
    assert!(
        matches!(err, StoreError::MissingChunk { layer: 1, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("height/0/c/0/0/0"), "{err}");
}

#[test]
fn layers_without_tile_sums_are_read_whole_for_a_region() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = tiled_store(dir.path());
    as_format_4(&path);
    let store = Store::open(&path).expect("open");
    assert!(store.record(1).expect("record").tiles.is_none());
    let want = sample(tiled_grid(), 2);
    let r = rect(250, 260, 250, 260);
    let got = store
        .read_map_region(Channel::Densification, 2, 0, r)
        .expect("region");
    assert_eq!(bits(&got), crop_bits(&want.densification, &r));
    // Checked against the layer's whole checksum: damage anywhere in the layer is found.
    let file = chunk_file(&path, Channel::Densification, 1);
    let mut bytes = fs::read(&file).expect("read");
    bytes[10] ^= 0x01;
    fs::write(&file, &bytes).expect("write");
    assert!(
        store
            .read_map_region(Channel::Densification, 2, 0, r)
            .is_err()
    );
}

#[test]
fn shards_of_several_tiles_are_the_same_bytes_every_time() {
    // Tiles are encoded in parallel: their order in the shard must not follow the threads.
    let (a, b) = (
        tempfile::tempdir().expect("a"),
        tempfile::tempdir().expect("b"),
    );
    let first = snapshot(&tiled_store(a.path()));
    for _ in 0..3 {
        let again = tempfile::tempdir().expect("again");
        assert_same_files(&snapshot(&tiled_store(again.path())), &first);
    }
    assert_same_files(&snapshot(&tiled_store(b.path())), &first);
}

#[test]
fn a_region_read_during_a_rewrite_sees_the_old_layer_or_the_new_never_a_mix() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("live.zarr");
    let grid = tiled_grid();
    let mut writer = Store::create(&path, header(grid, 1), false).expect("create");
    let old = sample(grid, 2);
    let mut new = old.clone();
    new.layer = 2;
    new.fused.data.iter_mut().for_each(|v| *v += 1.0);
    for layer in [sample(grid, 1), old.clone()] {
        writer.write_layer(&layer, json!(1)).expect("write");
    }
    // Across all four tiles, so a read spans several parts of the shard. A partial read
    // takes the shard's index and its tiles in separate reads, which can straddle the
    // rename of a new version ("incomplete frame"): the reader must read again, not fail.
    let r = rect(250, 262, 250, 262);
    let (want_old, want_new) = (crop_bits(&old.fused, &r), crop_bits(&new.fused, &r));
    let reader = Store::open(&path).expect("open");
    let stop = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| {
        scope.spawn(|| {
            for k in 0..30 {
                let layer = if k % 2 == 0 { &new } else { &old };
                writer.write_layer(layer, json!(k)).expect("rewrite");
            }
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        });
        let mut reads = 0;
        while !stop.load(std::sync::atomic::Ordering::SeqCst) || reads < 5 {
            let got = reader
                .read_map_region(Channel::Fused, 2, 0, r)
                .expect("a consistent read");
            let b = bits(&got);
            assert!(b == want_old || b == want_new, "a mix of two versions");
            reads += 1;
        }
    });
}
