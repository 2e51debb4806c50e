//! `stereoct watch`: follows a running build, layer by layer.
//!
//! One loop: scan the build directory (woken by file-system notifications, and every
//! `--poll-ms` regardless, for network shares where notifications do not arrive), take the
//! lowest layer that is missing from the store or whose files changed, once its files are
//! complete; append it with the crash-safe ingest, analyse it, refresh the outputs, report
//! events. Layers are taken in order: a layer's metrics build on the one below.

pub mod bench;
mod files;
mod outputs;
pub mod stream;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime};

use serde_json::json;
use stereoct_engine::analysis::detect::{Anomaly, DetectParams, Detection, Detector, spread_axis};
use stereoct_engine::analysis::stats::BuildStats;
use stereoct_engine::render::volume::VolumeCache;
use stereoct_engine::render::{Marcher, Preset};
use stereoct_ingest::pipeline::{self, IngestOptions};
use stereoct_ingest::store::{self, Store};
use stereoct_ingest::{IngestError, Manifest};

use crate::render_cmd::BackendArg;
use crate::{CmdResult, Failure};
use files::{Complete, FileState, LayerFiles, Signature};
use outputs::emit;

#[derive(clap::Args, Debug)]
pub struct WatchArgs {
    /// Build directory holding build.toml and the files it names, as they arrive
    build_dir: PathBuf,
    /// The store to append to (created when absent)
    #[arg(long)]
    store: PathBuf,
    /// Refresh an HTML report here after each layer
    #[arg(long)]
    report: Option<PathBuf>,
    /// Refresh renders here after each layer: maps of the latest layer and volume renders
    #[arg(long)]
    renders: Option<PathBuf>,
    /// Volume renders for --renders, comma-separated presets
    #[arg(long, default_value = "enhanced,thickness", value_delimiter = ',')]
    presets: Vec<String>,
    /// Run this shell command for each new or grown anomaly, with the event JSON on stdin
    #[arg(long)]
    on_anomaly: Option<String>,
    /// Scan the build directory at least this often (ms)
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(10..=600_000))]
    poll_ms: u64,
    /// A file counts as complete once unchanged in size and time for this long (ms)
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(0..=3_600_000))]
    settle_ms: u64,
    /// Take what is complete now, then exit
    #[arg(long)]
    once: bool,
    /// Renderer for --renders and --report
    #[arg(long, value_enum, default_value_t = BackendArg::Auto)]
    backend: BackendArg,
}

fn usage(msg: impl Into<String>) -> Failure {
    Failure::Usage(msg.into())
}

fn ingest_failure(e: IngestError) -> Failure {
    if e.is_usage() {
        Failure::Usage(e.to_string())
    } else {
        Failure::Runtime(e.into())
    }
}

/// A watch in progress: the store it holds open and what it carries between layers.
struct Watch<'a> {
    args: &'a WatchArgs,
    manifest: Manifest,
    store: Store,
    files: LayerFiles,
    opts: IngestOptions,
    detector: Detector,
    /// The per-layer statistics, carried like the detector (the report's trends).
    stats: BuildStats,
    /// Anomalies already reported.
    reported: Vec<Anomaly>,
    /// The files each stored layer was taken from, as they were then.
    taken: BTreeMap<u32, Signature>,
    /// Files that failed, not tried again until they change.
    failed: BTreeMap<u32, Signature>,
    /// Layers said to be waiting, and for which layer.
    waiting: BTreeMap<u32, u32>,
    presets: Vec<Preset>,
    marcher: Option<Marcher>,
    hooks: Vec<std::thread::JoinHandle<()>>,
    /// A layer read while its files settled, the signature they had before it was read,
    /// and the read (`None` when it failed: the files may have been half-written then).
    prepared: Option<(u32, Signature, Option<pipeline::Prepared>)>,
    /// The channel volumes the renders and the report march, grown a layer at a time.
    volumes: VolumeCache,
}

/// What one scan found to do.
enum Step {
    /// A layer was taken (or failed): scan again at once.
    Worked,
    /// The next layer's files are there but still being written: look again after this.
    Settling(Duration),
    /// Nothing to do until files change.
    Idle,
    /// Every layer of the build is in the store and unchanged.
    Finished,
}

pub fn run_watch(a: &WatchArgs) -> CmdResult {
    let presets = a
        .presets
        .iter()
        .filter(|p| !p.is_empty())
        .map(|p| {
            Preset::parse(p).ok_or_else(|| {
                usage(format!(
                    "unknown preset \"{p}\" in --presets; presets: raw, enhanced, geometry, overlay, thickness"
                ))
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    if !a.build_dir.is_dir() {
        return Err(usage(format!(
            "{}: not a directory (the build directory holds build.toml)",
            a.build_dir.display()
        )));
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())
            .map_err(|e| Failure::Runtime(anyhow::anyhow!("cannot handle signals: {e}")))?;
    }
    let mut w = Watch::start(a, presets)?;
    let (_watcher, wake) = notifications(&a.build_dir);
    let poll = Duration::from_millis(a.poll_ms);
    let mut idle_said = false;
    while !stop.load(Ordering::Relaxed) {
        match w.step()? {
            Step::Worked => idle_said = false,
            Step::Settling(wait) => {
                let _ = wake.recv_timeout(wait.min(poll));
                while wake.try_recv().is_ok() {}
            }
            Step::Finished => break,
            Step::Idle if a.once => break,
            Step::Idle => {
                if !idle_said {
                    emit(&json!({"event": "idle"}));
                    idle_said = true;
                }
                // Woken early by a notification; the poll is the fallback.
                let _ = wake.recv_timeout(poll);
                while wake.try_recv().is_ok() {}
            }
        }
    }
    for h in w.hooks.drain(..) {
        let _ = h.join();
    }
    emit(&json!({"event": "done", "layers": w.store.layers().len()}));
    eprintln!(
        "watch: {} layers in {}",
        w.store.layers().len(),
        w.store.path().display()
    );
    Ok(())
}

/// File-system notifications of the build directory as wake-ups; `None` where they do not
/// work (the poll then does all the work).
fn notifications(dir: &Path) -> (Option<notify::RecommendedWatcher>, mpsc::Receiver<()>) {
    use notify::Watcher as _;
    let (tx, rx) = mpsc::channel();
    let watcher = notify::recommended_watcher(move |_res: notify::Result<notify::Event>| {
        let _ = tx.send(());
    });
    let watcher = match watcher {
        Ok(mut w) => match w.watch(dir, notify::RecursiveMode::Recursive) {
            Ok(()) => Some(w),
            Err(e) => {
                eprintln!(
                    "note: no file notifications for {} ({e}); polling",
                    dir.display()
                );
                None
            }
        },
        Err(e) => {
            eprintln!("note: no file notifications ({e}); polling");
            None
        }
    };
    (watcher, rx)
}

impl<'a> Watch<'a> {
    fn start(args: &'a WatchArgs, presets: Vec<Preset>) -> Result<Watch<'a>, Failure> {
        let manifest = pipeline::load_manifest(&args.build_dir).map_err(ingest_failure)?;
        // The renderer first: a watch that cannot start leaves no store behind.
        let marcher = if args.renders.is_some() || args.report.is_some() {
            Some(Marcher::open(args.backend.backend()).map_err(|e| Failure::Runtime(e.into()))?)
        } else {
            None
        };
        let lock = pipeline::take_lock(&args.store, "watch").map_err(ingest_failure)?;
        let store =
            pipeline::open_or_create(&args.store, &manifest, lock).map_err(ingest_failure)?;
        let mut opts = IngestOptions::new(&args.store);
        opts.append = true;
        let files = LayerFiles::new(
            &args.build_dir,
            &manifest,
            Duration::from_millis(args.settle_ms),
        );
        let detector = Detector::new(
            store.header().grid,
            spread_axis(&store),
            &DetectParams::default(),
        );
        let stats = BuildStats::new(&store);
        let mut w = Watch {
            args,
            manifest,
            store,
            files,
            opts,
            stats,
            detector,
            reported: Vec::new(),
            taken: BTreeMap::new(),
            failed: BTreeMap::new(),
            waiting: BTreeMap::new(),
            presets,
            marcher,
            hooks: Vec::new(),
            prepared: None,
            volumes: VolumeCache::new(VolumeCache::DEFAULT_BUDGET),
        };
        w.resume()?;
        Ok(w)
    }

    /// Picks up from the store: finishes an interrupted rewrite, notes which stored layers
    /// still match their files, and runs the detectors over the stored layers (their
    /// anomalies were reported by the watch that stored them).
    fn resume(&mut self) -> Result<(), Failure> {
        if let Some(r) = self.store.rewrite() {
            let layer = r
                .layers
                .first()
                .copied()
                .unwrap_or(self.manifest.first_layer);
            eprintln!(
                "watch: resuming the interrupted rewrite of {}",
                r.describe()
            );
            let done = pipeline::ingest_into(
                &mut self.store,
                &self.manifest,
                &self.args.build_dir,
                (layer, layer),
                &self.opts,
                &|| {},
                None,
            );
            done.map_err(ingest_failure)?;
        }
        for layer in self.store.layers().to_vec() {
            if self.unchanged_since_stored(layer)
                && let Some(sig) = self.files.signature(layer)
            {
                self.taken.insert(layer, sig);
            }
        }
        self.rebuild_analysis()?;
        self.reported = self.detector.detection().anomalies;
        Ok(())
    }

    /// Whether layer `layer`'s files are the ones its record was made from. Files older
    /// than the record are taken as unchanged; newer ones are compared by size and hash.
    fn unchanged_since_stored(&self, layer: u32) -> bool {
        let record_time = std::fs::metadata(store::record_dir(self.store.path(), layer))
            .and_then(|m| m.modified())
            .ok();
        let Some(sig) = self.files.signature(layer) else {
            return false;
        };
        let newest = sig.iter().map(|s| s.mtime).max();
        if let (Some(r), Some(n)) = (record_time, newest)
            && n < r
        {
            return true;
        }
        self.store
            .record(layer)
            .is_some_and(|rec| files::matches_record(&self.args.build_dir, &rec.provenance))
    }

    /// Runs the statistics and the detectors over every stored layer again (on resume, and
    /// when a layer was replaced, so the layers above it changed).
    fn rebuild_analysis(&mut self) -> Result<(), Failure> {
        self.detector = Detector::new(
            self.store.header().grid,
            spread_axis(&self.store),
            &DetectParams::default(),
        );
        self.stats = BuildStats::new(&self.store);
        for layer in self.store.layers().to_vec() {
            self.detector.push_stored(&self.store, layer)?;
            self.stats.push(&self.store, layer)?;
        }
        Ok(())
    }

    /// The lowest layer the store lacks or whose files changed since it was taken.
    fn next_layer(&self) -> Option<u32> {
        let m = &self.manifest;
        (m.first_layer..=m.last_layer).find(|&l| match self.taken.get(&l) {
            None => true,
            Some(sig) => self.files.signature(l).is_some_and(|now| now != *sig),
        })
    }

    fn step(&mut self) -> Result<Step, Failure> {
        let Some(layer) = self.next_layer() else {
            return Ok(Step::Finished);
        };
        let now = Instant::now();
        let complete = match self.files.state(layer, now) {
            FileState::Complete(c) => c,
            FileState::Settling { unchanged, left } => {
                // Read the layer while its files settle (once they have been still for a
                // while, so a file written in pieces is rarely read for nothing); it is
                // stored only if the files are still the ones read when they are complete.
                let early = self.files.settle() / 3;
                if unchanged >= early {
                    self.prepare(layer);
                    return Ok(Step::Settling(left.unwrap_or(Duration::MAX)));
                }
                return Ok(Step::Settling(early - unchanged));
            }
            FileState::Missing => {
                self.say_waiting(layer, now);
                return Ok(Step::Idle);
            }
        };
        if self.failed.get(&layer) == Some(&complete.signature) {
            self.say_waiting(layer, now);
            return Ok(Step::Idle);
        }
        self.take(layer, complete)?;
        Ok(Step::Worked)
    }

    /// Reads layer `layer` ahead of its files' settling, once for each signature they have.
    fn prepare(&mut self, layer: u32) {
        let Some(signature) = self.files.signature(layer) else {
            return;
        };
        if self
            .prepared
            .as_ref()
            .is_some_and(|(l, sig, _)| *l == layer && *sig == signature)
        {
            return;
        }
        let read =
            pipeline::prepare_layer(&self.manifest, &self.args.build_dir, layer, &self.opts).ok();
        self.prepared = Some((layer, signature, read));
    }

    /// The layer read ahead, if it was read from the files as they are now complete.
    fn take_prepared(&mut self, layer: u32, signature: &Signature) -> Option<pipeline::Prepared> {
        match self.prepared.take() {
            Some((l, sig, read)) if l == layer && sig == *signature => read,
            _ => None,
        }
    }

    /// Says once that the complete layers above `blocker` wait for it.
    fn say_waiting(&mut self, blocker: u32, now: Instant) {
        let above = blocker + 1;
        if above > self.manifest.last_layer
            || self.taken.contains_key(&above)
            || self.waiting.get(&above) == Some(&blocker)
            || !matches!(self.files.state(above, now), FileState::Complete(_))
        {
            return;
        }
        self.waiting.insert(above, blocker);
        emit(&json!({
            "event": "waiting", "layer": above, "for": blocker,
            "message": format!("layer {above} is complete and waits for layer {blocker}, which its metrics build on"),
        }));
    }

    /// Ingests one complete layer and everything that follows from it.
    fn take(&mut self, layer: u32, complete: Complete) -> Result<(), Failure> {
        let started = Instant::now();
        let replaced = self.store.layers().contains(&layer);
        let prepared = self.take_prepared(layer, &complete.signature);
        let read_ahead = prepared.is_some();
        let result = pipeline::ingest_into(
            &mut self.store,
            &self.manifest,
            &self.args.build_dir,
            (layer, layer),
            &self.opts,
            &|| {},
            prepared,
        );
        let summary = match result {
            Ok(s) => s,
            Err(e) => return self.failed_layer(layer, complete.signature, e),
        };
        let ingest_s = started.elapsed().as_secs_f64();
        self.failed.remove(&layer);
        self.waiting.retain(|_, b| *b != layer);
        self.taken.insert(layer, complete.signature);
        if replaced || !summary.layers_recomputed.is_empty() {
            self.rebuild_analysis()?;
        } else {
            self.detector.push_stored(&self.store, layer)?;
            self.stats.push(&self.store, layer)?;
        }
        let s = self
            .stats
            .layers
            .iter()
            .find(|s| s.layer == layer)
            .cloned()
            .ok_or_else(|| Failure::Runtime(anyhow::anyhow!("layer {layer} has no statistics")))?;
        let detection = self.detector.detection();
        let seconds = started.elapsed().as_secs_f64();
        let latency = SystemTime::now()
            .duration_since(complete.written)
            .map_or(0.0, |d| d.as_secs_f64());
        emit(&json!({
            "event": "layer", "layer": layer, "seconds": round3(seconds),
            "ingest_s": round3(ingest_s), "analysis_s": round3(seconds - ingest_s),
            "latency_s": round3(latency), "read_ahead": read_ahead, "points": summary.points_read,
            "uncorrelated": summary.points_uncorrelated, "replaced": replaced,
            "recomputed": summary.layers_recomputed,
            "thickness_mean_um": s.thickness.part.mean.or(s.thickness.powder.mean),
            "thickness_powder_mean_um": s.thickness.powder.mean,
            "densification_part_mean_um": s.densification.part.mean,
            "part_fraction": s.part_fraction,
        }));
        eprintln!(
            "watch: layer {layer} in the store ({}{:.2} s, {:.2} s after its files were complete)",
            if replaced { "replaced, " } else { "" },
            seconds,
            latency
        );
        self.report_anomalies(layer, &detection.anomalies);
        if self.args.renders.is_some() || self.args.report.is_some() {
            self.refresh(layer, &detection);
            let latency = SystemTime::now()
                .duration_since(complete.written)
                .map_or(0.0, |d| d.as_secs_f64());
            emit(&json!({
                "event": "refreshed", "layer": layer,
                "seconds": round3(started.elapsed().as_secs_f64()), "latency_s": round3(latency),
            }));
        }
        self.reported = detection.anomalies;
        Ok(())
    }

    fn failed_layer(
        &mut self,
        layer: u32,
        signature: Signature,
        e: IngestError,
    ) -> Result<(), Failure> {
        // A store that cannot be written (full, read-only, locked) ends the watch; bad
        // input only waits for the file to be replaced.
        if let IngestError::Store(_) = e {
            emit(&json!({"event": "error", "layer": layer, "message": e.to_string()}));
            return Err(Failure::Runtime(e.into()));
        }
        let file = e.input_path().map(|p| p.display().to_string());
        emit(&json!({"event": "error", "layer": layer, "file": file, "message": e.to_string()}));
        eprintln!("watch: layer {layer} not taken: {e}");
        self.failed.insert(layer, signature);
        Ok(())
    }

    fn report_anomalies(&mut self, layer: u32, now: &[Anomaly]) {
        for (a, change) in outputs::new_or_grown(&self.reported, now) {
            let event = outputs::anomaly_event(layer, a, change);
            emit(&event);
            if let Some(cmd) = &self.args.on_anomaly {
                self.hooks.push(outputs::run_hook(cmd, &event));
            }
        }
        self.hooks.retain(|h| !h.is_finished());
    }

    /// Refreshes the renders and the report; a failure is an event, not the end.
    fn refresh(&mut self, layer: u32, detection: &Detection) {
        if let (Some(dir), Some(m)) = (&self.args.renders, &self.marcher)
            && let Err(e) = outputs::refresh_renders(
                &self.store,
                layer,
                dir,
                &self.presets,
                m,
                &mut self.volumes,
            )
        {
            emit(
                &json!({"event": "error", "layer": layer, "file": dir.display().to_string(), "message": format!("renders: {e:#}")}),
            );
        }
        if let Some(dir) = &self.args.report
            && let Err(e) = outputs::refresh_report(
                &self.store,
                &self.stats,
                detection,
                dir,
                self.marcher.as_ref(),
                &mut self.volumes,
            )
        {
            emit(
                &json!({"event": "error", "layer": layer, "file": dir.display().to_string(), "message": format!("report: {e:#}")}),
            );
        }
    }
}

fn round3(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}
