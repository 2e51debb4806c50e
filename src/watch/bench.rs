//! `stereoct bench --watch`: a synthetic build replayed at a fixed cadence into a real
//! `watch` (both as child processes of this binary), and the latency of each layer from
//! its files being complete to its being stored, analysed and refreshed.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

use serde_json::Value;

use crate::PlatformArg;

/// One case: the extra `watch` arguments, and its label.
fn cases(dir: &Path) -> Vec<(String, Vec<String>)> {
    let renders = dir.join("renders").display().to_string();
    let report = dir.join("report").display().to_string();
    let cpu = || ["--backend".to_string(), "cpu".to_string()];
    vec![
        ("store + statistics + detectors".to_string(), vec![]),
        (
            "... + maps and 2 volume renders (CPU)".to_string(),
            [vec!["--renders".into(), renders], cpu().to_vec()].concat(),
        ),
        (
            "... + the report, 5 renders (CPU)".to_string(),
            [vec!["--report".into(), report], cpu().to_vec()].concat(),
        ),
    ]
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    let k = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[k.min(sorted.len() - 1)]
}

/// Streams `layers` layers at `interval_s` into a watch per case and prints p50 / p95 /
/// max of the per-layer latency and processing time.
pub fn run(dir: &Path, layers: u32, interval_s: f64, platform: PlatformArg) -> anyhow::Result<()> {
    let exe = std::env::current_exe()?;
    let (name, grid) = match platform {
        PlatformArg::Sample => ("sample", "425 x 316"),
        PlatformArg::Full => ("full", "1410 x 938"),
    };
    println!(
        "watch latency: {layers} layers of a {grid} synthetic build, one every {interval_s} s, settle 1000 ms"
    );
    println!(
        "{:<40} {:>24} {:>24}",
        "case", "latency s p50/p95/max", "work s p50/p95/max"
    );
    for (k, (label, extra)) in cases(dir).into_iter().enumerate() {
        let build = dir.join(format!("watch-build-{k}"));
        let store = dir.join(format!("watch-{k}.zarr"));
        let _ = std::fs::remove_dir_all(&build);
        let _ = std::fs::remove_dir_all(&store);
        let mut synth = Command::new(&exe)
            .args([
                "synth",
                "--no-images",
                "--stream",
                "--platform",
                name,
                "--out",
            ])
            .arg(&build)
            .args([
                "--layers",
                &layers.to_string(),
                "--interval",
                &interval_s.to_string(),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()?;
        while !build.join("build.toml").exists() {
            if let Some(status) = synth.try_wait()? {
                anyhow::bail!("synth --stream exited ({status}) before writing build.toml");
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let mut watch = Command::new(&exe)
            .arg("watch")
            .arg(&build)
            .arg("--store")
            .arg(&store)
            .args(&extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()?;
        let out = watch
            .stdout
            .take()
            .ok_or_else(|| anyhow::anyhow!("no watch stdout"))?;
        let (mut latency, mut work) = (Vec::new(), Vec::new());
        for line in BufReader::new(out).lines() {
            let e: Value = serde_json::from_str(&line?)?;
            // With outputs to refresh, a layer is done when they are.
            let done = if extra.is_empty() {
                "layer"
            } else {
                "refreshed"
            };
            if e["event"] == done {
                latency.push(e["latency_s"].as_f64().unwrap_or(f64::NAN));
                work.push(e["seconds"].as_f64().unwrap_or(f64::NAN));
            } else if e["event"] == "error" {
                anyhow::bail!("watch reported an error: {e}");
            }
        }
        synth.wait()?;
        let status = watch.wait()?;
        if !status.success() || latency.len() != layers as usize {
            anyhow::bail!("watch exited with {status} after {} layers", latency.len());
        }
        let row = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            format!(
                "{:.2} / {:.2} / {:.2}",
                quantile(v, 0.5),
                quantile(v, 0.95),
                quantile(v, 1.0)
            )
        };
        println!(
            "{label:<40} {:>24} {:>24}",
            row(&mut latency),
            row(&mut work)
        );
    }
    Ok(())
}
