//! `stereoct bench`: timing tables for the ingest path (rendering has `render --bench`).

use std::path::PathBuf;
use std::time::Instant;

use stereoct_ingest::formats::vic3d::{self, ReadOptions};
use stereoct_ingest::pipeline::{self, IngestOptions};
use stereoct_ingest::store::Channel;
use stereoct_ingest::surface::resample::{self, Interp, ResampleParams};
use stereoct_ingest::synth::{self, SurfaceFormat, SynthParams};
use stereoct_ingest::{Limits, Manifest};

use crate::{CmdResult, PlatformArg};

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Work directory for the synthetic inputs (a temporary one when absent)
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Repetitions per case (median reported)
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=1000))]
    runs: u32,
    /// Layers of the whole-ingest case
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    layers: u32,
    /// Instead: the latency of `watch` on a build streamed at --interval (uses --layers)
    #[arg(long)]
    watch: bool,
    /// Seconds between layers of the streamed build for --watch
    #[arg(long, default_value_t = 5.0, requires = "watch")]
    interval: f64,
    /// Region of the streamed build for --watch (as `synth --platform`)
    #[arg(long, value_enum, default_value_t = PlatformArg::Sample, requires = "watch")]
    platform: PlatformArg,
    /// Instead: stereo correlation of one rendered pair at 55 and 29 px subsets (uses --runs)
    #[arg(long, conflicts_with = "watch")]
    correlate: bool,
    /// Image size for --correlate
    #[arg(long, default_value = "1400x1000", value_parser = crate::render_cmd::parse_size, requires = "correlate")]
    size: [u32; 2],
    /// With --correlate: also each subset with its propagation waves on the GPU
    /// (`correlate --backend gpu`), interleaved with the CPU runs
    #[arg(long, requires = "correlate")]
    gpu: bool,
    /// Instead: fixed against feature-informed subsets on appendix C's comb (a rendered
    /// 1400 x 1000 pair against its truth: Z error near part edges, track depths, failures
    /// on metal)
    #[arg(long, conflicts_with_all = ["watch", "correlate"])]
    subsets: bool,
    /// Instead: `stereoct serve` under load on a --layers build: one client dragging
    /// (--frame-size frames), then --clients at once, for --runs rounds
    #[arg(long, conflicts_with_all = ["watch", "correlate", "subsets"])]
    serve: bool,
    /// Concurrent clients for --serve
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..=256), requires = "serve")]
    clients: u32,
    /// Frame size for --serve (the page's drag frame is half its view)
    #[arg(long, default_value = "512x384", value_parser = crate::render_cmd::parse_size, requires = "serve")]
    frame_size: [u32; 2],
    /// Backend of the server for --serve
    #[arg(long, value_enum, default_value_t = crate::render_cmd::BackendArg::Auto, requires = "serve")]
    backend: crate::render_cmd::BackendArg,
    /// Instead: the read speed of a layer and of a 64^3 brick of STORE, and zstd against
    /// gzip on its data (uses --runs)
    #[arg(long, value_name = "STORE", conflicts_with_all = ["watch", "correlate", "subsets", "serve"])]
    store: Option<PathBuf>,
    /// Channel for --store
    #[arg(long, default_value = "thickness", value_parser = parse_channel, requires = "store")]
    channel: Channel,
}

fn parse_channel(s: &str) -> Result<Channel, String> {
    Channel::parse(s).ok_or_else(|| {
        let valid: Vec<&str> = Channel::ALL.iter().map(|c| c.name()).collect();
        format!(
            "unknown channel \"{s}\"; valid channels: {}",
            valid.join(", ")
        )
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Peak resident memory of this process so far (MB), where the OS tells it.
pub fn peak_rss_mb() -> Option<f64> {
    peak_rss_mb_of("self")
}

/// Peak resident memory of process `pid` ("self": this one) so far (MB).
pub fn peak_rss_mb_of(pid: &str) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

pub fn run_bench(a: &BenchArgs) -> CmdResult {
    if let Some(store) = &a.store {
        return Ok(crate::store_bench::run(store, a.channel, a.runs)?);
    }
    if a.subsets {
        let (table, _) = stereoct_stereo::bench::subsets_table([1400, 1000])?;
        println!("{table}");
        return Ok(());
    }
    if a.correlate {
        let [w, h] = a.size.map(|v| v as usize);
        if w < 200 || h < 200 {
            return Err(crate::Failure::Usage(format!(
                "--size must be at least 200x200 for --correlate, got {w}x{h}"
            )));
        }
        let gpu = a.gpu.then_some(
            &stereoct_engine::correlate_gpu::GpuWaves
                as &dyn stereoct_stereo::correlate::WaveSolverFactory,
        );
        let table = stereoct_stereo::bench::correlate_table([w, h], a.runs as usize, gpu)?;
        println!("{table}");
        return Ok(());
    }
    let tmp = tempfile_dir(a.dir.clone())?;
    if a.serve {
        crate::serve_cmd::bench(&tmp, a.layers, a.runs, a.clients, a.frame_size, a.backend)?;
        if a.dir.is_none() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        return Ok(());
    }
    if a.watch {
        if !(a.interval.is_finite() && (0.0..=3600.0).contains(&a.interval)) {
            return Err(crate::Failure::Usage(format!(
                "--interval must be between 0 and 3600 seconds, got {}",
                a.interval
            )));
        }
        crate::watch::bench::run(&tmp, a.layers, a.interval, a.platform)?;
        if a.dir.is_none() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        return Ok(());
    }
    let dir = tmp.join("csv");
    let params = SynthParams {
        layers: 2,
        images: false,
        ..SynthParams::default()
    };
    synth::synth(&dir, &params, &|| {})?;
    let m = Manifest::load(&dir.join("build.toml"))?;
    let grid = m.grid();
    let csv = Manifest::layer_path(&dir, &m.files.fused, 2);
    let bytes = std::fs::read(&csv).map_err(|e| anyhow::anyhow!("{}: {e}", csv.display()))?;
    let opts = ReadOptions {
        keep_mm: None,
        need_pixels: false,
    };
    let cloud = vic3d::parse_csv(&csv, &bytes, &opts)?;
    println!(
        "one surface: {} points ({:.1} MB CSV) -> {} x {} grid, median of {} runs, {} threads",
        cloud.xy.len(),
        bytes.len() as f64 / 1e6,
        grid.nx,
        grid.ny,
        a.runs,
        rayon::current_num_threads()
    );
    println!("{:<28} {:>10}", "case", "ms");
    let time = |f: &dyn Fn() -> anyhow::Result<()>| -> anyhow::Result<f64> {
        let mut t = Vec::new();
        for _ in 0..a.runs {
            let t0 = Instant::now();
            f()?;
            t.push(t0.elapsed().as_secs_f64() * 1000.0);
        }
        Ok(median(t))
    };
    let parse_ms = time(&|| {
        let b = std::fs::read(&csv)?;
        vic3d::parse_csv(&csv, &b, &opts)?;
        Ok(())
    })?;
    println!("{:<28} {:>10.1}", "read + parse CSV", parse_ms);
    for (name, interp) in [
        ("cubic", Interp::Cubic),
        ("linear", Interp::Linear),
        ("nearest", Interp::Nearest),
    ] {
        let p = ResampleParams {
            interp,
            ..ResampleParams::default()
        };
        let ms = time(&|| {
            resample::resample(&cloud.xy, &cloud.z, &grid, &p)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            Ok(())
        })?;
        println!("{:<28} {:>10.1}", format!("resample {name}"), ms);
        if interp == Interp::Cubic {
            println!(
                "{:<28} {:>10.1}",
                "parse + cubic (one surface)",
                parse_ms + ms
            );
        }
    }

    // Whole ingest: gridded TIFF surfaces isolate the pipeline and store from resampling.
    for (label, surfaces) in [("csv", SurfaceFormat::Csv), ("tiff", SurfaceFormat::Tiff)] {
        let bdir = tmp.join(format!("build-{label}"));
        let p = SynthParams {
            layers: a.layers,
            surfaces,
            images: surfaces == SurfaceFormat::Csv,
            ..SynthParams::default()
        };
        synth::synth(&bdir, &p, &|| {})?;
        let mut o = IngestOptions::new(tmp.join(format!("{label}.zarr")));
        o.force = true;
        o.limits = Limits::default();
        let t0 = Instant::now();
        pipeline::ingest(&bdir, &o, &|| {})?;
        let s = t0.elapsed().as_secs_f64();
        println!(
            "{:<28} {:>10.1}   ({:.2} layers/s, {} layers)",
            format!("ingest, {label} surfaces"),
            s * 1000.0 / a.layers as f64,
            a.layers as f64 / s,
            a.layers
        );
    }
    if let Some(mb) = peak_rss_mb() {
        println!("peak RSS {mb:.0} MB");
    }
    if a.dir.is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    Ok(())
}

fn tempfile_dir(dir: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    let d = dir.unwrap_or_else(|| {
        std::env::temp_dir().join(format!("stereoct-bench-{}", std::process::id()))
    });
    std::fs::create_dir_all(&d).map_err(|e| anyhow::anyhow!("{}: {e}", d.display()))?;
    Ok(d)
}
