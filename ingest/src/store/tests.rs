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
    assert_eq!(attrs["format_version"], json!(5));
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
    let mut store = Store::create_staged(&path, header(grid, 1), lock).expect("stage");
    store
        .write_layer(&sample(grid, 1), json!(1))
        .expect("write");
    assert_eq!(presence(&path), Presence::Absent);
    store.commit(false).expect("commit");
    assert_layer_eq(&Store::open(&path).expect("open"), &sample(grid, 1));
    drop(store);
    // A replacement swaps in whole; nothing is left beside it.
    let lock = lock::acquire(&path, "test").expect("lock");
    let mut store = Store::create_staged(&path, header(grid, 1), lock).expect("stage");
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
    let mut store = Store::create_staged(&path, header(grid, 1), lock).expect("stage");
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
fn as_format_3(path: &Path, layers: u32) {
    use zarrs::array::Array;
    use zarrs::filesystem::FilesystemStore;
    let fs_store = Arc::new(FilesystemStore::new(path).expect("fs store"));
    for channel in Channel::ALL {
        let node = format!("/{}/0", channel.name());
        let meta_path = path.join(channel.name()).join("0/zarr.json");
        let old = Array::open(fs_store.clone(), &node).expect("open array");
        let chunks: Vec<zarrs::array::ArrayBytes<'static>> = (0..u64::from(layers))
            .map(|z| old.retrieve_chunk(&[z, 0, 0]).expect("chunk"))
            .collect();
        let mut meta: Value = serde_json::from_slice(&fs::read(&meta_path).unwrap()).unwrap();
        let codecs = meta["codecs"].as_array_mut().expect("codecs");
        let zstd = codecs
            .iter()
            .position(|c| c["name"] == "zstd")
            .expect("a zstd codec");
        codecs[zstd] = json!({"name": "gzip", "configuration": {"level": 5}});
        fs::write(&meta_path, serde_json::to_vec(&meta).unwrap()).unwrap();
        let gz = Array::open(fs_store.clone(), &node).expect("reopen array");
        for (z, bytes) in chunks.into_iter().enumerate() {
            let keep = CodecOptions::default().with_store_empty_chunks(true);
            gz.store_chunk_opt(&[z as u64, 0, 0], bytes, &keep)
                .expect("store chunk");
        }
    }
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
    assert_eq!(names, ["bytes", "zstd", "crc32c"]);
    // zstd's frame magic, before the 4 checksum bytes' codec ends the chunk.
    let chunk = fs::read(chunk_file(&path, Channel::Fused, 0)).unwrap();
    assert_eq!(chunk[..4], [0x28, 0xb5, 0x2f, 0xfd]);

    as_format_3(&path, 3);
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
