//! What a watch gives out: events on stdout, the `--on-anomaly` command, refreshed renders
//! and report.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::{Value, json};
use stereoct_engine::analysis::detect::{Anomaly, Detection};
use stereoct_engine::analysis::stats::BuildStats;
use stereoct_engine::figures::maps::{self, MapOptions};
use stereoct_engine::render::volume::VolumeCache;
use stereoct_engine::render::{self, Marcher, Preset};
use stereoct_engine::report::{self, ReportOptions};
use stereoct_ingest::Manifest;
use stereoct_ingest::store::{Channel, Store};

/// Prints one event as a line of JSON and flushes, so a reader of the pipe sees it at once.
pub fn emit(event: &Value) {
    let mut out = std::io::stdout().lock();
    // A closed pipe must not stop the watch: the store is what matters.
    let _ = writeln!(out, "{event}");
    let _ = out.flush();
}

/// How long an `--on-anomaly` command may run before it is killed.
const HOOK_TIMEOUT: Duration = Duration::from_secs(30);

/// Runs `cmd` through the shell with `event` on its stdin, on a thread of its own, so a
/// slow or hanging command never holds up the watch; it is killed after [`HOOK_TIMEOUT`].
pub fn run_hook(cmd: &str, event: &Value) -> std::thread::JoinHandle<()> {
    let (cmd, input) = (cmd.to_string(), format!("{event}\n"));
    std::thread::spawn(move || {
        let child = Command::new("sh")
            .arg("-c")
            .arg(&cmd)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .spawn();
        let mut child = match child {
            Ok(c) => c,
            Err(e) => {
                eprintln!("warning: --on-anomaly: cannot run \"{cmd}\": {e}");
                return;
            }
        };
        if let Some(mut stdin) = child.stdin.take() {
            let _ = stdin.write_all(input.as_bytes());
        }
        let start = std::time::Instant::now();
        loop {
            match child.try_wait() {
                Ok(Some(status)) if !status.success() => {
                    eprintln!("warning: --on-anomaly \"{cmd}\" exited with {status}");
                    return;
                }
                Ok(Some(_)) => return,
                Ok(None) if start.elapsed() > HOOK_TIMEOUT => {
                    let _ = child.kill();
                    let _ = child.wait();
                    eprintln!(
                        "warning: --on-anomaly \"{cmd}\" ran over {} s and was killed",
                        HOOK_TIMEOUT.as_secs()
                    );
                    return;
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(20)),
                Err(_) => return,
            }
        }
    })
}

/// Whether two anomalies are the same finding: one kind, overlapping places.
fn same_place(a: &Anomaly, b: &Anomaly) -> bool {
    let (p, q) = (a.bbox_mm, b.bbox_mm);
    a.kind == b.kind && p[0] <= q[1] && q[0] <= p[1] && p[2] <= q[3] && q[2] <= p[3]
}

/// The anomalies of `now` that are new against `before`, or have grown (gained layers),
/// each with "new" or "grown".
pub fn new_or_grown<'a>(
    before: &[Anomaly],
    now: &'a [Anomaly],
) -> Vec<(&'a Anomaly, &'static str)> {
    now.iter()
        .filter_map(|a| match before.iter().find(|b| same_place(a, b)) {
            None => Some((a, "new")),
            Some(b) if a.layers.len() > b.layers.len() => Some((a, "grown")),
            Some(_) => None,
        })
        .collect()
}

/// The event of one anomaly.
pub fn anomaly_event(layer: u32, a: &Anomaly, change: &str) -> Value {
    json!({
        "event": "anomaly",
        "layer": layer,
        "kind": a.kind.name(),
        "change": change,
        "x_mm": a.x_mm,
        "y_mm": a.y_mm,
        "bbox_mm": a.bbox_mm,
        "layers": a.layers,
        "amplitude_um": a.amplitude_um,
        "score": a.score,
    })
}

/// The channels whose maps of the latest layer `--renders` refreshes.
const MAP_CHANNELS: [Channel; 4] = [
    Channel::Unfused,
    Channel::Fused,
    Channel::Thickness,
    Channel::Densification,
];

/// Refreshes `dir`: `latest-CHANNEL.png` maps of `layer` and `PRESET.png` renders of the
/// whole store. Every PNG is written under a temporary name and renamed into place.
pub fn refresh_renders(
    store: &Store,
    layer: u32,
    dir: &Path,
    presets: &[Preset],
    marcher: &Marcher,
    cache: &mut VolumeCache,
) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)
        .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", dir.display()))?;
    let manifest: Option<Manifest> = serde_json::from_value(store.header().manifest.clone()).ok();
    let grid = store.header().grid;
    let mut written = Vec::new();
    for channel in MAP_CHANNELS {
        let map = store.read_map(channel, layer)?;
        let opts = MapOptions::for_channel(channel, layer, manifest.as_ref());
        let path = dir.join(format!("latest-{}.png", channel.name()));
        maps::render_map(&map, &grid, &opts).save_png(&path)?;
        written.push(path);
    }
    let info = crate::render_cmd::frame_info(store, layer);
    for preset in presets {
        let spec = preset.spec();
        let frame = render::render_store_cached(store, &spec, marcher, &info, Some(cache))?;
        let path = dir.join(format!("{}.png", preset.name()));
        render::save_png(&frame, &path)?;
        written.push(path);
    }
    Ok(written)
}

/// Rewrites the report in `dir` (built beside it and renamed into place).
pub fn refresh_report(
    store: &Store,
    stats: &BuildStats,
    detection: &Detection,
    dir: &Path,
    marcher: Option<&Marcher>,
    cache: &mut VolumeCache,
) -> anyhow::Result<PathBuf> {
    let opts = ReportOptions {
        force: true,
        ..ReportOptions::new(dir)
    };
    let summary =
        report::write_report_from(store, stats, detection, &opts, marcher, cache, &|_| {})?;
    Ok(summary.index)
}
