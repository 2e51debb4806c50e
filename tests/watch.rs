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
    let events = store.with_extension("events.jsonl");
    let out = fs::File::create(&events).unwrap();
    let child = bin()
        .args([
            "watch",
            build.to_str().unwrap(),
            "--store",
            store.to_str().unwrap(),
        ])
        .args(["--poll-ms", "50", "--settle-ms", "150"])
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
