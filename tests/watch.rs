//! `stereoct watch` beside a running build: a streamed build watched to the end equals a
//! batch ingest byte for byte; bad, late, out-of-order and rewritten files; kill -9 and
//! restart; one writer; the anomaly hook.
#![allow(clippy::unwrap_used)]

mod common;

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use common::{all_bytes, bin, csv_build, csv_surface, run};
use serde_json::Value;

/// A watch running in the background, its events going to a file.
struct Running {
    child: Child,
    events: PathBuf,
}

fn spawn_watch(build: &Path, store: &Path, extra: &[&str]) -> Running {
    spawn_watch_settling(build, store, 150, extra)
}

fn spawn_watch_settling(build: &Path, store: &Path, settle_ms: u32, extra: &[&str]) -> Running {
    let events = store.with_extension("events.jsonl");
    let out = fs::File::create(&events).unwrap();
    let child = bin()
        .args([
            "watch",
            build.to_str().unwrap(),
            "--store",
            store.to_str().unwrap(),
        ])
        .args(["--poll-ms", "50", "--settle-ms", &settle_ms.to_string()])
        .args(extra)
        .stdout(out)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    Running { child, events }
}

fn events_of(path: &Path) -> Vec<Value> {
    fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON: {l}: {e}")))
        .collect()
}

impl Running {
    fn events(&self) -> Vec<Value> {
        events_of(&self.events)
    }

    /// Waits until an event satisfies `pred`, failing after `limit`.
    fn wait_for(&mut self, what: &str, limit: Duration, pred: impl Fn(&Value) -> bool) -> Value {
        let t0 = Instant::now();
        loop {
            if let Some(e) = self.events().into_iter().find(&pred) {
                return e;
            }
            if let Some(status) = self.child.try_wait().unwrap() {
                panic!("watch exited ({status}) before {what}: {:?}", self.events());
            }
            assert!(
                t0.elapsed() < limit,
                "no {what} in {limit:?}: {:?}",
                self.events()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn wait_exit(&mut self, limit: Duration) -> i32 {
        let t0 = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status.code().unwrap_or(-1);
            }
            if t0.elapsed() > limit {
                let _ = self.child.kill();
                panic!("watch still running after {limit:?}: {:?}", self.events());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn is(e: &Value, event: &str) -> bool {
    e["event"] == event
}

fn layer_is(e: &Value, event: &str, layer: u64) -> bool {
    is(e, event) && e["layer"] == layer
}

fn batch(build: &Path, store: &Path) {
    let (code, _, err) = run(&[
        "ingest",
        build.to_str().unwrap(),
        "--out",
        store.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
}

/// The store's files, without the events file kept beside it.
fn assert_same_store(watched: &Path, batched: &Path) {
    let (a, b) = (all_bytes(watched), all_bytes(batched));
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&a), names(&b), "the stores hold different files");
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        assert!(x == y, "{name} differs from the batch ingest's");
    }
}

/// A small build of gently sloped, flat surfaces: nothing for the detectors to find.
fn flat_build(dir: &Path, layers: u32) -> PathBuf {
    csv_build(
        dir,
        layers,
        30,
        20,
        |l, x, _| 0.06 * l as f64 + 0.0004 * x,
        |l, x, _| 0.06 * l as f64 - 0.01 + 0.0004 * x,
    )
}

fn layer_file(build: &Path, layer: u32, which: &str) -> PathBuf {
    build.join(format!("layers/{layer:04}-{which}.csv"))
}

#[test]
fn a_streamed_build_watched_to_the_end_equals_a_batch_ingest() {
    let tmp = tempfile::tempdir().unwrap();
    let build = tmp.path().join("build");
    let store = tmp.path().join("watched.zarr");
    let hook = tmp.path().join("hook.jsonl");
    // Each file arrives in pieces 0.05 s apart: a watch that read before the settle time
    // would read a truncated CSV and fail or store other bytes.
    let mut synth = bin()
        .args(["synth", "--out", build.to_str().unwrap(), "--layers", "3"])
        .args(["--no-images", "--stream", "--interval", "0.4"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !build.join("build.toml").exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "synth wrote no build.toml"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let cmd = format!("cat >> '{}'", hook.display());
    let mut w = spawn_watch(&build, &store, &["--on-anomaly", &cmd]);
    assert!(synth.wait().unwrap().success());
    assert_eq!(w.wait_exit(Duration::from_secs(300)), 0);
    let events = w.events();
    let layers: Vec<u64> = events
        .iter()
        .filter(|e| is(e, "layer"))
        .map(|e| e["layer"].as_u64().unwrap())
        .collect();
    assert_eq!(layers, [1, 2, 3], "{events:?}");
    assert!(events.iter().all(|e| !is(e, "error")), "{events:?}");
    assert_eq!(events.last().unwrap()["event"], "done");
    assert_eq!(events.last().unwrap()["layers"], 3);
    for e in events.iter().filter(|e| is(e, "layer")) {
        assert!(e["points"].as_u64().unwrap() > 100_000, "{e}");
        assert!(
            e["latency_s"].as_f64().unwrap() >= 0.15,
            "taken before settling: {e}"
        );
    }

    // The synthetic build plants streaks; the hook hears of each anomaly event.
    let heard = events_of(&hook);
    let told: Vec<&Value> = events.iter().filter(|e| is(e, "anomaly")).collect();
    assert!(
        !told.is_empty(),
        "no anomaly in a build with planted streaks"
    );
    assert_eq!(heard.len(), told.len(), "the hook missed events");
    assert!(heard.iter().any(|e| e["kind"] == "streak"), "{heard:?}");

    let batched = tmp.path().join("batch.zarr");
    batch(&build, &batched);
    assert_same_store(&store, &batched);
}

#[test]
fn a_clean_build_raises_no_anomaly_and_once_takes_what_is_there() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 4);
    let store = tmp.path().join("s.zarr");
    let hook = tmp.path().join("hook.jsonl");
    let cmd = format!("cat >> '{}'", hook.display());
    let mut w = spawn_watch(&build, &store, &["--once", "--on-anomaly", &cmd]);
    assert_eq!(w.wait_exit(Duration::from_secs(120)), 0);
    let events = w.events();
    assert_eq!(events.iter().filter(|e| is(e, "layer")).count(), 4);
    assert!(!events.iter().any(|e| is(e, "anomaly")), "{events:?}");
    assert!(!hook.exists(), "the hook ran on a clean build");
    let batched = tmp.path().join("b.zarr");
    batch(&build, &batched);
    assert_same_store(&store, &batched);
}

/// A layer is read while its files settle (from a third of the settle time on), and that
/// read is stored only if the files are still the ones it read. Here the machine rewrites
/// a file after the read and marks the layer ready at once: the layer is read again.
#[test]
fn a_file_rewritten_after_the_read_ahead_is_read_again() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 1);
    let manifest = build.join("build.toml");
    let text = fs::read_to_string(&manifest).unwrap();
    let fused = "fused = \"layers/{layer:04}-fused.csv\"";
    assert!(text.contains(fused));
    let marked = text.replace(
        fused,
        &format!("{fused}\nready = \"layers/{{layer:04}}.ready\""),
    );
    fs::write(&manifest, marked).unwrap();
    let store = tmp.path().join("s.zarr");
    let unfused = layer_file(&build, 1, "unfused");
    let before = fs::read(&unfused).unwrap();
    // Read ahead 0.2 s after the watch first sees the files; rewritten at 1.5 s.
    let mut w = spawn_watch_settling(&build, &store, 600, &[]);
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        w.events().is_empty(),
        "taken before its marker: {:?}",
        w.events()
    );
    fs::write(&unfused, csv_surface(30, 20, |x, _| 0.07 + 0.0002 * x)).unwrap();
    assert_ne!(fs::read(&unfused).unwrap(), before);
    fs::write(build.join("layers/0001.ready"), "").unwrap();
    assert_eq!(w.wait_exit(Duration::from_secs(120)), 0);
    let taken: Vec<Value> = w.events().into_iter().filter(|e| is(e, "layer")).collect();
    assert_eq!(taken.len(), 1, "{taken:?}");
    assert_eq!(
        taken[0]["read_ahead"], false,
        "the stale read was used: {taken:?}"
    );
    let batched = tmp.path().join("b.zarr");
    batch(&build, &batched);
    assert_same_store(&store, &batched);
}

/// Without a marker, the layer is read while it settles and that read is what is stored.
#[test]
fn a_settling_layer_is_read_ahead_and_stored_as_read() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 2);
    let store = tmp.path().join("s.zarr");
    let mut w = spawn_watch_settling(&build, &store, 600, &[]);
    assert_eq!(w.wait_exit(Duration::from_secs(120)), 0);
    let taken: Vec<Value> = w.events().into_iter().filter(|e| is(e, "layer")).collect();
    assert_eq!(taken.len(), 2, "{taken:?}");
    assert!(taken.iter().all(|e| e["read_ahead"] == true), "{taken:?}");
    let batched = tmp.path().join("b.zarr");
    batch(&build, &batched);
    assert_same_store(&store, &batched);
}

#[test]
fn a_bad_file_is_an_error_and_the_layer_is_taken_when_it_is_replaced() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 3);
    let store = tmp.path().join("s.zarr");
    let bad = layer_file(&build, 2, "unfused");
    let good = fs::read(&bad).unwrap();
    fs::write(
        &bad,
        "\"x\",\"y\",\"Z\",\"sigma\",\"X\",\"Y\"\n27,27,0.1,0.01,oops,0\n",
    )
    .unwrap();
    let mut w = spawn_watch(&build, &store, &[]);
    let err = w.wait_for("an error for layer 2", Duration::from_secs(60), |e| {
        layer_is(e, "error", 2)
    });
    assert!(
        err["file"].as_str().unwrap().ends_with("0002-unfused.csv"),
        "{err}"
    );
    assert!(err["message"].as_str().unwrap().contains(":2:"), "{err}");
    w.wait_for("layer 3 waiting for 2", Duration::from_secs(30), |e| {
        layer_is(e, "waiting", 3) && e["for"] == 2
    });
    assert!(
        !w.events().iter().any(|e| layer_is(e, "layer", 3)),
        "layer 3 was taken above a missing layer 2"
    );
    fs::write(&bad, good).unwrap();
    assert_eq!(w.wait_exit(Duration::from_secs(120)), 0);
    let taken: Vec<u64> = w
        .events()
        .iter()
        .filter(|e| is(e, "layer"))
        .map(|e| e["layer"].as_u64().unwrap())
        .collect();
    assert_eq!(taken, [1, 2, 3]);
    let batched = tmp.path().join("b.zarr");
    batch(&build, &batched);
    assert_same_store(&store, &batched);
}

#[test]
fn one_writer_out_of_order_files_and_a_clean_stop() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 4);
    let store = tmp.path().join("s.zarr");
    // Layer 2 arrives late, after layer 3; layer 4 never does.
    let hold = tmp.path().join("held");
    fs::create_dir_all(&hold).unwrap();
    for l in [2, 4] {
        for which in ["unfused", "fused"] {
            let f = layer_file(&build, l, which);
            fs::rename(&f, hold.join(f.file_name().unwrap())).unwrap();
        }
    }
    let mut w = spawn_watch(&build, &store, &[]);
    w.wait_for("layer 3 waiting for 2", Duration::from_secs(60), |e| {
        layer_is(e, "waiting", 3) && e["for"] == 2
    });
    let (code, _, err) = run(&[
        "watch",
        build.to_str().unwrap(),
        "--store",
        store.to_str().unwrap(),
        "--once",
    ]);
    assert_eq!(code, 1, "a second watch must be refused: {err}");
    assert!(err.contains("watch") && err.contains("pid"), "{err}");
    let (code, _, err) = run(&[
        "ingest",
        build.to_str().unwrap(),
        "--out",
        store.to_str().unwrap(),
        "--append",
        "--layers",
        "1",
    ]);
    assert_eq!(
        code, 1,
        "an ingest into a watched store must be refused: {err}"
    );

    for which in ["unfused", "fused"] {
        let name = format!("0002-{which}.csv");
        fs::rename(hold.join(&name), build.join("layers").join(&name)).unwrap();
    }
    w.wait_for("layer 3", Duration::from_secs(60), |e| {
        layer_is(e, "layer", 3)
    });
    let order: Vec<u64> = w
        .events()
        .iter()
        .filter(|e| is(e, "layer"))
        .map(|e| e["layer"].as_u64().unwrap())
        .collect();
    assert_eq!(order, [1, 2, 3]);
    // SIGTERM: a clean stop with a done event.
    let pid = w.child.id().to_string();
    assert!(
        std::process::Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    assert_eq!(w.wait_exit(Duration::from_secs(30)), 0);
    let last = w.events().last().cloned().unwrap();
    assert!(is(&last, "done") && last["layers"] == 3, "{last}");
    let (code, out, _) = run(&["verify", store.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}");
}

#[test]
fn a_rewritten_layer_is_retaken_and_the_layers_above_recomputed() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 3);
    let store = tmp.path().join("s.zarr");
    let mut w = spawn_watch(&build, &store, &["--once"]);
    assert_eq!(w.wait_exit(Duration::from_secs(120)), 0);
    drop(w);
    // The machine rewrites layer 2's fused surface after it was taken: 30 um lower.
    let f = csv_surface(30, 20, |x, _| 0.12 - 0.04 + 0.0004 * x);
    fs::write(layer_file(&build, 2, "fused"), f).unwrap();
    let mut w = spawn_watch(&build, &store, &["--once"]);
    assert_eq!(w.wait_exit(Duration::from_secs(120)), 0);
    let taken: Vec<Value> = w.events().into_iter().filter(|e| is(e, "layer")).collect();
    assert_eq!(taken.len(), 1, "{taken:?}");
    assert_eq!(taken[0]["layer"], 2);
    assert_eq!(taken[0]["replaced"], true);
    assert_eq!(taken[0]["recomputed"], serde_json::json!([3]));
    let batched = tmp.path().join("b.zarr");
    batch(&build, &batched);
    assert_same_store(&store, &batched);
}

#[test]
fn killed_at_any_moment_a_restarted_watch_gives_the_batch_store() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 6);
    let store = tmp.path().join("s.zarr");
    let batched = tmp.path().join("b.zarr");
    let t0 = Instant::now();
    batch(&build, &batched);
    let clean = t0.elapsed();
    // Kill times spread over a whole run, from a fixed sequence.
    let mut seed = 0x9e37_79b9_u64;
    for _ in 0..5 {
        seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        let frac = (seed >> 11) as f64 / (1u64 << 53) as f64;
        let w = spawn_watch(&build, &store, &["--once"]);
        std::thread::sleep(clean.mul_f64(0.2 + 1.2 * frac));
        drop(w); // SIGKILL
    }
    let mut w = spawn_watch(&build, &store, &["--once"]);
    assert_eq!(w.wait_exit(Duration::from_secs(120)), 0);
    let (code, out, _) = run(&["verify", store.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}");
    assert_same_store(&store, &batched);
}

#[test]
fn bad_arguments_are_usage_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 1);
    let store = tmp.path().join("s.zarr");
    let b = build.to_str().unwrap();
    let s = store.to_str().unwrap();
    for args in [
        vec!["watch", b, "--store", s, "--presets", "nosuch"],
        vec!["watch", b, "--store", s, "--poll-ms", "0"],
        vec!["watch", "/nonexistent/dir", "--store", s],
    ] {
        let (code, _, err) = run(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
    }
    assert!(!store.exists(), "a refused watch created the store");
    let (code, _, err) = run(&["watch", tmp.path().to_str().unwrap(), "--store", s]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("build.toml"), "{err}");
}

/// The report's data files, by name.
fn report_data(dir: &Path) -> Vec<(String, String)> {
    ["stats.json", "stats.csv", "anomalies.json"]
        .iter()
        .map(|n| {
            let text = fs::read_to_string(dir.join(n))
                .unwrap_or_else(|e| panic!("{}: {e}", dir.join(n).display()));
            (n.to_string(), text)
        })
        .collect()
}

/// A batch `report` of `store`'s data files.
fn batch_report_data(store: &Path, out: &Path) -> Vec<(String, String)> {
    let (code, _, err) = run(&[
        "report",
        store.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-renders",
        "--force",
    ]);
    assert_eq!(code, 0, "{err}");
    report_data(out)
}

#[test]
fn the_report_and_renders_follow_the_store_layer_by_layer() {
    let tmp = tempfile::tempdir().unwrap();
    // Layer 2's fused surface sits 40 um low over x > 3 mm: a thickness step the
    // statistics see.
    let build = csv_build(
        &tmp.path().join("build"),
        3,
        30,
        20,
        |l, x, _| 0.06 * l as f64 + 0.0004 * x,
        |l, x, _| 0.06 * l as f64 - 0.01 - if l == 2 && x > 3.0 { 0.04 } else { 0.0 },
    );
    let store = tmp.path().join("s.zarr");
    let (report, renders) = (tmp.path().join("report"), tmp.path().join("renders"));
    let outputs = [
        "--once",
        "--report",
        report.to_str().unwrap(),
        "--renders",
        renders.to_str().unwrap(),
        "--backend",
        "cpu",
    ];
    let mut w = spawn_watch(&build, &store, &outputs);
    assert_eq!(w.wait_exit(Duration::from_secs(180)), 0);
    let events = w.events();
    let refreshed: Vec<u64> = events
        .iter()
        .filter(|e| is(e, "refreshed"))
        .map(|e| e["layer"].as_u64().unwrap())
        .collect();
    assert_eq!(refreshed, [1, 2, 3], "{events:?}");
    assert!(events.iter().all(|e| !is(e, "error")), "{events:?}");
    // The statistics and flags the watch carried from layer to layer are those a batch
    // report computes from the whole store.
    let batch = batch_report_data(&store, &tmp.path().join("batch-report"));
    assert_eq!(report_data(&report), batch);
    for name in ["latest-thickness.png", "enhanced.png", "thickness.png"] {
        let png = image::open(renders.join(name)).unwrap();
        assert!(png.width() > 100, "{name}");
    }
    assert!(report.join("index.html").is_file());

    // Layer 1 rewritten 20 um lower: layers 2 and 3 are recomputed, and the carried
    // statistics must follow, not keep the old layer's numbers.
    let f = csv_surface(30, 20, |x, _| 0.06 - 0.03 + 0.0004 * x);
    fs::write(layer_file(&build, 1, "fused"), f).unwrap();
    let mut w = spawn_watch(&build, &store, &outputs);
    assert_eq!(w.wait_exit(Duration::from_secs(180)), 0);
    let layers: Vec<Value> = w.events().into_iter().filter(|e| is(e, "layer")).collect();
    assert_eq!(layers.len(), 1, "{layers:?}");
    assert_eq!(layers[0]["recomputed"], serde_json::json!([2, 3]));
    let after = report_data(&report);
    assert_ne!(after, batch, "the report did not change with layer 1");
    assert_eq!(
        after,
        batch_report_data(&store, &tmp.path().join("batch-report"))
    );
}

/// Runs `stereoct ARGS` with writes capped at `blocks` x 512 bytes per file (a full
/// disk, as the process sees it: writes past the cap fail with EFBIG, SIGXFSZ ignored).
fn run_with_file_cap(blocks: u32, args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new("sh")
        .arg("-c")
        .arg(format!(
            "ulimit -f {blocks} && trap '' XFSZ && exec \"$0\" \"$@\""
        ))
        .arg(env!("CARGO_BIN_EXE_stereoct"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn stored_layers(store: &Path) -> Value {
    let (code, out, err) = run(&["info", store.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str::<Value>(&out).unwrap()["layers"].clone()
}

#[test]
fn a_full_disk_is_an_error_event_and_loses_no_layer() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 4);
    let store = tmp.path().join("s.zarr");
    // Layers 3 and 4 arrive later.
    let aside = tmp.path().join("aside");
    fs::create_dir_all(&aside).unwrap();
    for l in [3, 4] {
        for which in ["unfused", "fused"] {
            let f = layer_file(&build, l, which);
            fs::rename(&f, aside.join(f.file_name().unwrap())).unwrap();
        }
    }
    let watch = |extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = ["watch", build.to_str().unwrap(), "--store"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        a.push(store.display().to_string());
        a.extend(["--once", "--settle-ms", "100"].map(String::from));
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let args = watch(&[]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let (code, _, err) = run(&args);
    assert_eq!(code, 0, "{err}");
    let before = all_bytes(&store);
    for e in fs::read_dir(&aside).unwrap() {
        let e = e.unwrap();
        fs::rename(e.path(), build.join("layers").join(e.file_name())).unwrap();
    }

    // The disk fills: no file may grow past 512 bytes.
    let (code, out, err) = run_with_file_cap(1, &args);
    assert_eq!(code, 1, "{out}\n{err}");
    let events: Vec<Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let error = events
        .iter()
        .find(|e| is(e, "error"))
        .unwrap_or_else(|| panic!("no error event: {events:?}"));
    assert_eq!(error["layer"], 3, "{error}");
    let message = error["message"].as_str().unwrap();
    assert!(
        message.contains("s.zarr") && message.contains("too large"),
        "{message}"
    );
    assert!(err.contains("s.zarr"), "{err}");
    assert!(!events.iter().any(|e| is(e, "layer")), "{events:?}");
    // Nothing stored was touched, and the store reads as the two layers it had.
    assert_eq!(stored_layers(&store), serde_json::json!([1, 2]));
    let (code, out, _) = run(&["verify", store.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}");
    let now = all_bytes(&store);
    for (name, bytes) in &before {
        let kept = now.iter().find(|(n, _)| n == name);
        assert!(
            kept.is_some_and(|(_, b)| b == bytes),
            "{name} changed or went missing"
        );
    }

    // Space again: the watch takes layers 3 and 4 and the store is the batch one.
    let (code, _, err) = run(&args);
    assert_eq!(code, 0, "{err}");
    let batched = tmp.path().join("b.zarr");
    batch(&build, &batched);
    assert_same_store(&store, &batched);
}

#[test]
fn a_read_only_store_is_an_error_that_names_it() {
    let tmp = tempfile::tempdir().unwrap();
    let build = flat_build(&tmp.path().join("build"), 2);
    let store = tmp.path().join("s.zarr");
    batch(&build, &store);
    let before = all_bytes(&store);
    let csv = csv_surface(30, 20, |x, _| 0.18 + 0.0004 * x);
    fs::write(layer_file(&build, 3, "unfused"), &csv).unwrap();
    fs::write(layer_file(&build, 3, "fused"), &csv).unwrap();
    let text = fs::read_to_string(build.join("build.toml")).unwrap();
    fs::write(
        build.join("build.toml"),
        text.replace("last_layer = 2", "last_layer = 3"),
    )
    .unwrap();

    // Root writes through permissions, so as root the watch runs as nobody; the store is
    // read-only to it either way.
    let root = std::process::Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    let chmod = |mode: &str, p: &Path| {
        let ok = std::process::Command::new("chmod")
            .args(["-R", mode])
            .arg(p)
            .status()
            .unwrap();
        assert!(ok.success());
    };
    chmod("a-w", &store);
    chmod("a+rX", tmp.path());
    let mut cmd = if root {
        let mut c = std::process::Command::new("setpriv");
        c.args(["--reuid=65534", "--regid=65534", "--clear-groups", "--"]);
        c.arg(env!("CARGO_BIN_EXE_stereoct"));
        c
    } else {
        bin()
    };
    let out = cmd
        .args(["watch", build.to_str().unwrap(), "--store"])
        .arg(&store)
        .args(["--once", "--settle-ms", "100"])
        .output()
        .unwrap();
    chmod("u+w", &store);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert_eq!(out.status.code(), Some(1), "{stdout}\n{stderr}");
    assert!(
        stderr.contains("s.zarr") && stderr.to_lowercase().contains("permission denied"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!stdout.contains("\"layer\":3"), "{stdout}");
    assert!(all_bytes(&store) == before, "the read-only store changed");
}
