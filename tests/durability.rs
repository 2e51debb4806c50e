//! The store as a measurement archive: kill -9 at random moments of every kind of write,
//! two writers at once, and readers during appends and re-ingests.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use common::{all_bytes, bin, csv_build, run};
use stereoct_ingest::Map2;
use stereoct_ingest::store::{Channel, Store, StoreError, lock};

/// Wide enough for a second resolution level (70 x 35), so every kill below also lands
/// among level chunks.
const NX: usize = 140;
const NY: usize = 70;
const LAYERS: u32 = 8;

/// The powder and fused surfaces of the "old" build; `bump` raises layers 3 and 4 of the
/// "new" one, so re-ingesting them changes 3..4 and the metrics of 5..8.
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

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    old: PathBuf,
    new: PathBuf,
    /// Clean stores: every layer of `old`, and of `new`.
    ref_old: Vec<(String, Vec<u8>)>,
    ref_new: Vec<(String, Vec<u8>)>,
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let old = build(&root.join("old"), 0.0);
    let new = build(&root.join("new"), 0.02);
    let ingest_to = |b: &Path, out: &Path| {
        let (code, _, err) = run(&[
            "ingest",
            b.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(code, 0, "{err}");
        all_bytes(out)
    };
    let ref_old = ingest_to(&old, &root.join("ref-old.zarr"));
    let ref_new = ingest_to(&new, &root.join("ref-new.zarr"));
    assert_ne!(ref_old, ref_new);
    Fixture {
        _dir: dir,
        root,
        old,
        new,
        ref_old,
        ref_new,
    }
}

/// A small deterministic generator for kill times.
struct Lcg(u64);

impl Lcg {
    fn unit(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn spawn(args: &[&str]) -> Child {
    bin()
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Runs `args` to the end and returns how long it took.
fn timed(args: &[&str]) -> Duration {
    let t0 = Instant::now();
    let status = spawn(args).wait().unwrap();
    assert!(status.success(), "{args:?}");
    t0.elapsed()
}

/// Starts `args`, kills it with SIGKILL after `after`, and says whether it had finished.
fn kill_after(args: &[&str], after: Duration) -> bool {
    let mut child = spawn(args);
    std::thread::sleep(after);
    let finished = child.try_wait().unwrap().is_some();
    let _ = child.kill();
    let _ = child.wait();
    finished
}

fn verify(store: &Path) -> (i32, String) {
    let (code, out, err) = run(&["verify", store.to_str().unwrap()]);
    (code, format!("{out}{err}"))
}

fn copy_dir(from: &Path, to: &Path) {
    let _ = std::fs::remove_dir_all(to);
    for (rel, bytes) in all_bytes(from) {
        let p = to.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
}

fn as_str(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// Kills at random moments of one kind of write; after each kill the store must verify as
/// the old or the new state (or report an interrupted rewrite), and `finish` must then give
/// the clean run's bytes.
#[allow(clippy::too_many_arguments)]
fn crash_each(
    fx: &Fixture,
    name: &str,
    kills: usize,
    seed: u64,
    prepare: &dyn Fn(&Path),
    write: &[&str],
    check_killed: &dyn Fn(&Path, i32, &str),
    finish: &[&str],
    want: &[(String, Vec<u8>)],
) {
    let store = fx.root.join(format!("{name}.zarr"));
    let s = store.to_str().unwrap();
    let args = |a: &[&str]| -> Vec<String> { a.iter().map(|x| x.replace("STORE", s)).collect() };
    let (write, finish) = (args(write), args(finish));
    prepare(&store);
    let full = timed(&as_str(&write));
    let mut rng = Lcg(seed);
    for k in 0..kills {
        prepare(&store);
        let at = full.mul_f64(rng.unit() * 1.1);
        let finished = kill_after(&as_str(&write), at);
        let (code, report) = verify(&store);
        check_killed(&store, code, &report);
        let t0 = Instant::now();
        let status = bin().args(as_str(&finish)).output().unwrap();
        assert!(
            status.status.success(),
            "{name} kill {k} at {at:?} (finished: {finished}): re-run failed: {}",
            String::from_utf8_lossy(&status.stderr)
        );
        assert!(t0.elapsed() < Duration::from_secs(60));
        assert!(
            all_bytes(&store) == want,
            "{name} kill {k} at {at:?}: the re-run's store differs from a clean run"
        );
        let (code, report) = verify(&store);
        assert_eq!(code, 0, "{report}");
    }
}

#[test]
fn kill_minus_9_anywhere_loses_nothing() {
    let fx = fixture();
    let old = fx.old.to_str().unwrap().to_string();
    let new = fx.new.to_str().unwrap().to_string();
    let old_bytes = fx.ref_old.clone();
    let new_bytes = fx.ref_new.clone();

    // Creation: afterwards nothing is there, or the whole store.
    let absent_or_whole = |store: &Path, code: i32, report: &str| {
        if store.exists() {
            assert_eq!(code, 0, "{report}");
            assert!(all_bytes(store) == old_bytes, "a partial store appeared");
        }
    };
    let remove = |store: &Path| {
        let _ = std::fs::remove_dir_all(store);
    };
    crash_each(
        &fx,
        "create",
        5,
        1,
        &remove,
        &["ingest", &old, "--out", "STORE"],
        &absent_or_whole,
        // --force: the killed run may have finished.
        &["ingest", &old, "--out", "STORE", "--force"],
        &fx.ref_old,
    );

    // --force over the new build's store: the new store, or the old one, never a mix.
    let ref_new_dir = fx.root.join("ref-new.zarr");
    let put_new = |store: &Path| copy_dir(&ref_new_dir, store);
    let old_or_new = |store: &Path, code: i32, report: &str| {
        assert_eq!(code, 0, "{report}");
        let b = all_bytes(store);
        assert!(
            b == old_bytes || b == new_bytes,
            "--force left a mixed store"
        );
    };
    crash_each(
        &fx,
        "force",
        5,
        2,
        &put_new,
        &["ingest", &old, "--out", "STORE", "--force"],
        &old_or_new,
        &["ingest", &old, "--out", "STORE", "--force"],
        &fx.ref_old,
    );

    // Re-ingest of 3..4 and the recompute of 5..8 above: complete, or reported as
    // interrupted, and the next write resumes it.
    let ref_old_dir = fx.root.join("ref-old.zarr");
    let put_old = |store: &Path| copy_dir(&ref_old_dir, store);
    let whole_or_reported = |store: &Path, code: i32, report: &str| {
        if code == 0 {
            let b = all_bytes(store);
            assert!(b == old_bytes || b == new_bytes, "unreported mixed store");
        } else {
            assert!(report.contains("interrupted rewrite"), "{report}");
            // Every reader says so too.
            let (code, _, err) = run(&["info", store.to_str().unwrap()]);
            assert_eq!(code, 0, "{err}");
            assert!(
                err.contains("warning") && err.contains("interrupted rewrite"),
                "{err}"
            );
        }
    };
    crash_each(
        &fx,
        "reingest",
        6,
        3,
        &put_old,
        &[
            "ingest", &new, "--out", "STORE", "--append", "--layers", "3..4",
        ],
        &whole_or_reported,
        // Any later write resumes it: here an append of the last layer only.
        &[
            "ingest", &new, "--out", "STORE", "--append", "--layers", "8..8",
        ],
        &fx.ref_new,
    );

    // Appends: only complete layers are listed, each at every level.
    let first_half = |store: &Path| {
        remove(store);
        let (code, _, err) = run(&[
            "ingest",
            &old,
            "--out",
            store.to_str().unwrap(),
            "--layers",
            "1..4",
        ]);
        assert_eq!(code, 0, "{err}");
    };
    let listed_complete = |store: &Path, code: i32, report: &str| {
        assert_eq!(code, 0, "{report}");
        assert_whole_at_every_level(store);
    };
    crash_each(
        &fx,
        "append",
        4,
        4,
        &first_half,
        &[
            "ingest", &old, "--out", "STORE", "--append", "--layers", "5..8",
        ],
        &listed_complete,
        &[
            "ingest", &old, "--out", "STORE", "--append", "--layers", "5..8",
        ],
        &fx.ref_old,
    );
}

#[test]
fn a_killed_export_leaves_no_partial_file() {
    let fx = fixture();
    let store = fx.root.join("ref-old.zarr");
    let out = fx.root.join("x.vti");
    let args = [
        "export",
        store.to_str().unwrap(),
        "--format",
        "vti",
        "--out",
        out.to_str().unwrap(),
    ];
    let full = timed(&args);
    let clean = std::fs::read(&out).unwrap();
    let mut rng = Lcg(9);
    for _ in 0..4 {
        std::fs::remove_file(&out).unwrap();
        let at = full.mul_f64(rng.unit());
        kill_after(&args, at);
        if out.exists() {
            assert!(std::fs::read(&out).unwrap() == clean, "a partial export");
        }
        let (code, _, err) = run(&[&args[..], &["--force"]].concat());
        assert_eq!(code, 0, "{err}");
        assert!(std::fs::read(&out).unwrap() == clean);
    }
}

#[test]
fn a_second_writer_is_refused_naming_the_first() {
    let fx = fixture();
    let store = fx.root.join("ref-old.zarr");
    let held = lock::acquire(&store, "test-holder").unwrap();
    let (code, _, err) = run(&[
        "ingest",
        fx.new.to_str().unwrap(),
        "--out",
        store.to_str().unwrap(),
        "--append",
        "--layers",
        "3..4",
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("being written by")
            && err.contains(&format!("pid {}", std::process::id()))
            && err.contains("test-holder"),
        "{err}"
    );
    drop(held);
    assert!(all_bytes(&store) == fx.ref_old, "the refused writer wrote");

    // Two real processes at once: exactly one of them writes.
    let s = store.to_str().unwrap();
    let mut a = bin()
        .args([
            "ingest",
            fx.new.to_str().unwrap(),
            "--out",
            s,
            "--append",
            "--layers",
            "3..4",
        ])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut b = bin()
        .args([
            "ingest",
            fx.new.to_str().unwrap(),
            "--out",
            s,
            "--append",
            "--layers",
            "3..4",
        ])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (sa, sb) = (a.wait().unwrap(), b.wait().unwrap());
    let out_a = a.wait_with_output().unwrap();
    let out_b = b.wait_with_output().unwrap();
    let refused = [(&sa, &out_a), (&sb, &out_b)]
        .iter()
        .filter(|(s, o)| {
            !s.success() && String::from_utf8_lossy(&o.stderr).contains("being written by")
        })
        .count();
    // They may also run one after the other; then both succeed.
    assert!(sa.success() || sb.success());
    assert!(refused <= 1);
    assert_eq!(refused + [sa, sb].iter().filter(|s| s.success()).count(), 2);
    assert!(all_bytes(&store) == fx.ref_new);
}

/// Level 1 computed plainly from level 0: means of the finite values of 2 x 2 blocks.
fn halved(m: &Map2) -> Vec<u32> {
    let (nx, ny) = (m.nx.div_ceil(2), m.ny.div_ceil(2));
    let mut out = Vec::with_capacity(nx * ny);
    for jj in 0..ny {
        for ii in 0..nx {
            let (mut s, mut n) = (0.0f64, 0u32);
            for j in 2 * jj..(2 * jj + 2).min(m.ny) {
                for i in 2 * ii..(2 * ii + 2).min(m.nx) {
                    let v = m.get(i, j);
                    if v.is_finite() {
                        s += f64::from(v);
                        n += 1;
                    }
                }
            }
            let mean = if n == 0 {
                f32::NAN
            } else {
                (s / f64::from(n)) as f32
            };
            out.push(mean.to_bits());
        }
    }
    out
}

/// Every listed layer is there at both levels, level 1 the halving of level 0; every
/// unlisted one is at neither.
fn assert_whole_at_every_level(path: &Path) {
    let store = Store::open(path).unwrap();
    assert_eq!(store.level_count(), 2);
    for layer in 1..=LAYERS {
        let listed = store.layers().contains(&layer);
        for c in Channel::FLOAT {
            let level0 = store.read_map(c, layer);
            let level1 = store.read_map_level(c, layer, 1);
            if listed {
                let bits: Vec<u32> = level1.unwrap().data.iter().map(|v| v.to_bits()).collect();
                assert_eq!(bits, halved(&level0.unwrap()), "layer {layer} {c}");
            } else {
                for r in [level0.map(|_| ()), level1.map(|_| ())] {
                    assert!(
                        matches!(r, Err(StoreError::LayerNotInStore { .. })),
                        "unlisted layer {layer} {c}: {r:?}"
                    );
                }
            }
        }
    }
}

/// A digest of every channel of one layer.
fn layer_digest(store: &Store, layer: u32) -> Vec<u32> {
    let data = store.read_layer(layer).unwrap();
    let mut out: Vec<u32> = Channel::ALL
        .iter()
        .filter_map(|&c| data.map(c))
        .map(|m| {
            m.data
                .iter()
                .fold(17u32, |h, v| h.rotate_left(5) ^ v.to_bits())
        })
        .collect();
    out.push(data.geometry.data.iter().map(|&g| u32::from(g)).sum());
    out
}

#[test]
fn readers_see_the_old_layer_or_the_new_one_never_a_mix() {
    let fx = fixture();
    let ref_old = Store::open(&fx.root.join("ref-old.zarr")).unwrap();
    let ref_new = Store::open(&fx.root.join("ref-new.zarr")).unwrap();
    let mut allowed: BTreeMap<u32, BTreeSet<Vec<u32>>> = BTreeMap::new();
    for l in 1..=LAYERS {
        allowed
            .entry(l)
            .or_default()
            .insert(layer_digest(&ref_old, l));
        allowed
            .entry(l)
            .or_default()
            .insert(layer_digest(&ref_new, l));
    }
    let store = fx.root.join("live.zarr");
    let s = store.to_str().unwrap().to_string();
    let (old, new) = (
        fx.old.to_str().unwrap().to_string(),
        fx.new.to_str().unwrap().to_string(),
    );
    let (code, _, err) = run(&["ingest", &old, "--out", &s, "--layers", "1..4"]);
    assert_eq!(code, 0, "{err}");
    let stop = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| {
        let reader = scope.spawn(|| {
            let mut reads = 0usize;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let st = Store::open(&store).unwrap();
                for &l in st.layers() {
                    let d = layer_digest(&st, l);
                    assert!(allowed[&l].contains(&d), "layer {l} read as a mix");
                    reads += 1;
                }
            }
            reads
        });
        // Appends, then re-ingests that flip layers 3..8 between the two builds.
        for layer in 5..=LAYERS {
            let l = layer.to_string();
            let (code, _, err) = run(&["ingest", &old, "--out", &s, "--append", "--layers", &l]);
            assert_eq!(code, 0, "{err}");
        }
        for k in 0..6 {
            let b = if k % 2 == 0 { &new } else { &old };
            let (code, _, err) = run(&["ingest", b, "--out", &s, "--append", "--layers", "3..4"]);
            assert_eq!(code, 0, "{err}");
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let reads = reader.join().unwrap();
        assert!(reads > 20, "the reader ran only {reads} layer reads");
    });
    assert!(all_bytes(&store) == fx.ref_old);
}

#[test]
fn a_failed_force_keeps_the_old_store_and_a_rerun_replaces_an_unfinished_one() {
    let fx = fixture();
    let store = fx.root.join("kept.zarr");
    copy_dir(&fx.root.join("ref-new.zarr"), &store);
    // The old build with one truncated input in the middle.
    let broken = fx.root.join("broken");
    copy_dir(&fx.old, &broken);
    let bad = broken.join("layers/0005-fused.csv");
    let text = std::fs::read_to_string(&bad).unwrap();
    // Cut after the first field of a line in the middle: a row with columns missing.
    let line = text.len() / 2 + text[text.len() / 2..].find('\n').unwrap() + 1;
    let cut = line + text[line..].find(',').unwrap() + 1;
    std::fs::write(&bad, &text[..cut]).unwrap();
    let s = store.to_str().unwrap();
    let (code, _, err) = run(&["ingest", broken.to_str().unwrap(), "--out", s, "--force"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("0005-fused.csv"), "{err}");
    assert!(
        all_bytes(&store) == fx.ref_new,
        "a failed --force changed the store"
    );

    // What an interrupted creation of an older version left: no root, only partial files.
    let unfinished = fx.root.join("unfinished.zarr");
    std::fs::create_dir_all(unfinished.join("fused/0/c/0")).unwrap();
    std::fs::write(unfinished.join(".zarr.json.tmp"), "{").unwrap();
    let u = unfinished.to_str().unwrap();
    let (code, _, err) = run(&["info", u]);
    assert_eq!(code, 1);
    assert!(err.contains("unfinished store creation"), "{err}");
    let (code, _, err) = run(&["ingest", fx.old.to_str().unwrap(), "--out", u]);
    assert_eq!(code, 0, "{err}");
    assert!(all_bytes(&unfinished) == fx.ref_old);
}

#[test]
fn a_killed_upgrade_leaves_the_old_store_or_the_new_one() {
    let fx = fixture();
    // The old build as format 4 wrote it: level 0 only, no level count in the root.
    let v4 = fx.root.join("v4.zarr");
    let (code, _, err) = run(&[
        "ingest",
        fx.old.to_str().unwrap(),
        "--out",
        v4.to_str().unwrap(),
        "--levels",
        "1",
    ]);
    assert_eq!(code, 0, "{err}");
    let root = v4.join("zarr.json");
    let mut doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&root).unwrap()).unwrap();
    let attrs = doc["attributes"]["stereoct"].as_object_mut().unwrap();
    attrs.insert("format_version".into(), 4.into());
    attrs.remove("levels");
    std::fs::write(&root, serde_json::to_vec_pretty(&doc).unwrap()).unwrap();
    assert_eq!(Store::open(&v4).unwrap().format_version(), 4);
    let v4_bytes = all_bytes(&v4);

    // Upgraded, it is byte for byte the store a fresh ingest writes: same layers, same
    // provenance, every level.
    let put_v4 = |store: &Path| copy_dir(&v4, store);
    let old_bytes = fx.ref_old.clone();
    let old_or_upgraded = |store: &Path, code: i32, report: &str| {
        assert_eq!(code, 0, "{report}");
        let b = all_bytes(store);
        assert!(
            b == v4_bytes || b == old_bytes,
            "a killed upgrade left neither the old store nor the new one"
        );
    };
    crash_each(
        &fx,
        "upgrade",
        6,
        5,
        &put_v4,
        &["upgrade", "STORE"],
        &old_or_upgraded,
        &["upgrade", "STORE"],
        &fx.ref_old,
    );
    // Once upgraded, again is a no-op.
    let store = fx.root.join("upgrade.zarr");
    let (code, out, err) = run(&["upgrade", store.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("already format 6"), "{out}");
    assert!(all_bytes(&store) == fx.ref_old);
    // A damaged layer stops it before anything changes, naming the chunk.
    copy_dir(&v4, &store);
    let chunk = store.join("height/0/c/2/0/0");
    let mut bytes = std::fs::read(&chunk).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 1;
    std::fs::write(&chunk, &bytes).unwrap();
    let before = all_bytes(&store);
    let (code, _, err) = run(&["upgrade", store.to_str().unwrap()]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("height/0/c/2/0/0"), "{err}");
    assert!(all_bytes(&store) == before);
}
