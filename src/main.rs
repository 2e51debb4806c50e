//! The `stereoct` command: one subcommand per job.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use stereoct_ingest::store::{Store, StoreError};
use stereoct_ingest::synth::{self, Platform, Preset, SurfaceFormat, SynthParams};

mod bench_cmd;
mod calibrate_cmd;
mod correlate_cmd;
mod demo;
mod export_cmd;
mod ingest_cmd;
mod maps_cmd;
mod render_cmd;
mod report_cmd;
#[cfg(unix)]
mod runtime_dir;
mod serve_cmd;
mod stats_cmd;
mod store_bench;
mod uncertainty_cmd;
mod upgrade_cmd;
mod verify_cmd;
mod watch;

#[derive(Parser, Debug)]
#[command(
    name = "stereoct",
    version,
    about = "Stereo-CT: quasi-tomographic build volumes from layer-wise stereo measurements of a powder bed",
    long_about = None,
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Write a deterministic synthetic build (Vic-3D CSVs, camera images, build.toml, truth/)
    Synth(SynthArgs),
    /// Stereo calibration from image pairs of a planar target (dot grid or checkerboard)
    Calibrate(calibrate_cmd::CalibrateArgs),
    /// Stereo DIC of one image pair: subset matching and triangulation to a Vic-3D-style CSV
    Correlate(correlate_cmd::CorrelateArgs),
    /// Resample a build's measurements, compute the build variance metrics, write the store
    Ingest(ingest_cmd::IngestArgs),
    /// Summarise a store: grid, layers, channels, calibration, per-layer means
    Info(ingest_cmd::InfoArgs),
    /// Render a store to PNG (GPU raymarcher with a CPU reference)
    ///
    /// The quantised volume is kept on disk for the next render of the same store and
    /// request: in STEREOCT_CACHE_DIR, else ~/.cache/stereoct/volumes (STEREOCT_CACHE=off
    /// for none, STEREOCT_CACHE_MB for its budget, 4096 by default).
    Render(Box<render_cmd::RenderArgs>),
    /// Export a store for Drishti, ParaView/VTK, NRRD readers, Fiji or raw
    Export(export_cmd::ExportArgs),
    /// 2-D maps of one layer as PNG
    Maps(maps_cmd::MapsArgs),
    /// Measurement uncertainty of the stereo set-up and of the metrics
    Uncertainty(uncertainty_cmd::UncertaintyArgs),
    /// Per-layer statistics of T, D, F and H (table, --json, --csv) and their plots
    Stats(stats_cmd::StatsArgs),
    /// A self-contained HTML report: summary, uncertainty, renders, maps, plots, anomalies
    Report(report_cmd::ReportArgs),
    /// The main job on the built-in sample: synthesise, ingest, render, export, report
    Demo(demo::DemoArgs),
    /// Timing table of the ingest path (parsing, resampling, whole ingest)
    Bench(bench_cmd::BenchArgs),
    /// Check every chunk and record of a store against its layer list
    Verify(verify_cmd::VerifyArgs),
    /// Rewrite a store of an older format in place as the current one (levels included),
    /// crash-safe: built beside it and swapped in
    Upgrade(upgrade_cmd::UpgradeArgs),
    /// Follow a running build: take each layer when its files are complete, analyse it,
    /// refresh renders and report, and print events as JSON lines
    Watch(watch::WatchArgs),
    /// A browser viewer of a store: orbit, thresholds, layers, maps, anomalies, rendered
    /// live by the engine, refreshed as the store grows
    Serve(serve_cmd::ServeArgs),
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum PresetArg {
    Extrusion,
    Turbine,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PlatformArg {
    Sample,
    Full,
}

impl From<PlatformArg> for Platform {
    fn from(p: PlatformArg) -> Platform {
        match p {
            PlatformArg::Sample => Platform::Sample,
            PlatformArg::Full => Platform::Full,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum SurfacesArg {
    Csv,
    Tiff,
}

#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Output directory (created; existing files of the same names are replaced)
    #[arg(long)]
    out: PathBuf,
    /// Number of layers
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    layers: u32,
    /// Seed: the same seed gives byte-identical files
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Part layout and material
    #[arg(long, value_enum, default_value_t = PresetArg::Extrusion)]
    preset: PresetArg,
    /// Fraction of control points left uncorrelated (sigma = -1)
    #[arg(long, default_value_t = 0.01)]
    hole_fraction: f64,
    /// Surfaces as Vic-3D point clouds (csv) or gridded float TIFF height maps (tiff)
    #[arg(long, value_enum, default_value_t = SurfacesArg::Csv)]
    surfaces: SurfacesArg,
    /// Region measured: the sample's 102 x 76 mm at 240 um (425 x 316 nodes), or the whole
    /// 203 x 135 mm platform at 144 um (1410 x 938 nodes)
    #[arg(long, value_enum, default_value_t = PlatformArg::Sample)]
    platform: PlatformArg,
    /// Region measured instead of --platform, WxH in mm (at least the parts' 102x76), on
    /// the grid of --grid-um; e.g. --platform-mm 203x135 --grid-um 144 is --platform full
    #[arg(long, value_parser = parse_mm_pair, requires = "grid_um", conflicts_with = "platform")]
    platform_mm: Option<[f64; 2]>,
    /// Grid spacing of --platform-mm, um (a multiple of the synthetic cameras' 48 um pixel)
    #[arg(long, requires = "platform_mm")]
    grid_um: Option<f64>,
    /// Skip the left-camera images (the manifest then names the true masks)
    #[arg(long)]
    no_images: bool,
    /// Print the summary as JSON
    #[arg(long)]
    json: bool,
    /// Write the build layer by layer, each file in pieces, like a running machine
    #[arg(long)]
    stream: bool,
    /// Seconds between layers with --stream
    #[arg(long, default_value_t = 1.0, requires = "stream")]
    interval: f64,
    /// Instead of a build, write a stereo calibration target set (NAME_0.tif / NAME_1.tif,
    /// target.toml, the true calibration truth.toml) for `stereoct calibrate`
    #[arg(long, value_enum, value_name = "KIND", conflicts_with = "stream")]
    stereo_target: Option<calibrate_cmd::TargetArg>,
    /// Write each layer as the stereo image pairs two calibrated cameras record of its
    /// unfused and fused surfaces, with the true calibration (cal.xml) and a manifest of
    /// image patterns, instead of point clouds; `ingest` correlates them
    #[arg(long, conflicts_with_all = ["stream", "stereo_target"])]
    stereo: bool,
    /// With --stereo: the sensor size WxH in px (default: both cameras see the whole
    /// region; a smaller sensor sees its middle)
    #[arg(long, value_parser = crate::render_cmd::parse_size, requires = "stereo")]
    stereo_size: Option<[u32; 2]>,
    /// With --stereo: bits per pixel, 8 or 12 (12 in 16-bit TIFFs)
    #[arg(long, value_parser = clap::value_parser!(u8).range(8..=12), requires = "stereo")]
    bits: Option<u8>,
    /// With --stereo: the subset (odd, px) and step (px) the manifest asks ingest to correlate with
    #[arg(long, requires = "stereo")]
    subset: Option<u32>,
    #[arg(long, requires = "stereo")]
    step: Option<u32>,
    /// With --stereo: no calibration-target image set (calibration/) beside the build
    #[arg(long, requires = "stereo")]
    no_target: bool,
}

/// `WxH` in mm, e.g. `203x135`.
fn parse_mm_pair(s: &str) -> Result<[f64; 2], String> {
    let bad = || format!("expected WxH in mm, e.g. 203x135, got \"{s}\"");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let num = |t: &str| t.trim().parse::<f64>().ok().filter(|v| v.is_finite());
    Ok([num(w).ok_or_else(bad)?, num(h).ok_or_else(bad)?])
}

impl SynthArgs {
    /// The parameters the flags give; a usage error for a region synth cannot make.
    pub fn params(&self) -> Result<SynthParams, Failure> {
        let platform = match (self.platform_mm, self.grid_um) {
            (Some(size), Some(grid)) => Platform::custom(size, grid)
                .map_err(|e| Failure::Usage(format!("--platform-mm/--grid-um: {e}")))?,
            _ => self.platform.into(),
        };
        Ok(SynthParams {
            layers: self.layers,
            seed: self.seed,
            preset: match self.preset {
                PresetArg::Extrusion => Preset::Extrusion,
                PresetArg::Turbine => Preset::Turbine,
            },
            hole_fraction: self.hole_fraction,
            surfaces: match self.surfaces {
                SurfacesArg::Csv => SurfaceFormat::Csv,
                SurfacesArg::Tiff => SurfaceFormat::Tiff,
            },
            images: !self.no_images,
            platform,
        })
    }
}

/// A progress bar on a terminal, nothing otherwise (CI logs stay clean).
pub fn progress(len: u64, what: &str) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} {eta}") {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(what.to_string());
    bar
}

/// How a command failed: runtime errors exit 1, usage errors 2.
pub enum Failure {
    Runtime(anyhow::Error),
    Usage(String),
}

impl<E: Into<anyhow::Error>> From<E> for Failure {
    fn from(e: E) -> Self {
        let e: anyhow::Error = e.into();
        if let Some(ie) = e.downcast_ref::<stereoct_ingest::IngestError>()
            && ie.is_usage()
        {
            return Failure::Usage(ie.to_string());
        }
        if let Some(stereoct_engine::render::RenderError::Usage(m)) = e.downcast_ref() {
            return Failure::Usage(m.clone());
        }
        Failure::Runtime(e)
    }
}

pub type CmdResult = Result<(), Failure>;

/// Opens a store for reading, warning on stderr when listed layers are being (or were
/// interruptedly) rewritten, so no reader presents possibly stale metrics silently.
pub fn open_store(path: &std::path::Path) -> Result<Store, StoreError> {
    let store = Store::open(path)?;
    if let Some(w) = store.reader_warning() {
        eprintln!("warning: {w}");
    }
    Ok(store)
}

pub fn run_synth(args: &SynthArgs) -> CmdResult {
    if let Some(kind) = args.stereo_target {
        return calibrate_cmd::run_synth_target(&args.out, kind, args.seed, args.json);
    }
    let params = args.params()?;
    if args.stereo {
        return run_synth_stereo(args, &params);
    }
    if args.stream {
        return watch::stream::run_cmd(&args.out, &params, args.interval);
    }
    let bar = progress(params.layers as u64, "synth");
    let summary = synth::synth(&args.out, &params, &|| bar.inc(1))?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "wrote {} layers to {} ({} points a surface, grid {} x {}, {:.2}% uncorrelated)",
            summary.layers,
            summary.dir.display(),
            summary.points_per_surface,
            summary.grid[0],
            summary.grid[1],
            summary.hole_fraction * 100.0
        );
    }
    Ok(())
}

fn run_synth_stereo(args: &SynthArgs, params: &SynthParams) -> CmdResult {
    let d = synth::stereo::StereoParams::default();
    let sp = synth::stereo::StereoParams {
        size: args.stereo_size.map(|[w, h]| [w as usize, h as usize]),
        bits: args.bits.unwrap_or(d.bits),
        subset_px: args.subset.unwrap_or(d.subset_px),
        step_px: args.step.unwrap_or(d.step_px),
        target: !args.no_target,
    };
    let bar = progress(params.layers as u64, "synth");
    let summary = synth::stereo::synth_stereo(&args.out, params, &sp, &|| bar.inc(1))?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "wrote {} layers of stereo pairs to {} ({} x {} px, {} bit, {} control points a pair, grid {} x {}, calibration {})",
            summary.layers,
            summary.dir.display(),
            summary.image_size[0],
            summary.image_size[1],
            summary.bits,
            summary.points_per_pair,
            summary.grid[0],
            summary.grid[1],
            summary.calibration
        );
        if let Some(t) = &summary.target {
            println!(
                "wrote {} stereo pairs of a {} mm dot grid to {} for `stereoct calibrate`; its first pose lies flat with the target's origin at ({:.3}, {:.3}, {:.3}) mm of the build",
                t.poses,
                t.pitch_mm,
                t.dir.display(),
                t.origin_mm[0],
                t.origin_mm[1],
                t.origin_mm[2]
            );
        }
    }
    Ok(())
}

impl Command {
    /// Whether the command may open a GPU adapter.
    fn may_use_gpu(&self) -> bool {
        matches!(
            self,
            Command::Render(_)
                | Command::Report(_)
                | Command::Demo(_)
                | Command::Watch(_)
                | Command::Serve(_)
        )
    }
}

/// A reader that closed the pipe (`stereoct info STORE | head`) ends the command as it
/// would a C tool, with the status of SIGPIPE (128 + 13) and no message: Rust ignores the
/// signal, so `println!` panics on the broken pipe instead.
fn quiet_on_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let text = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if text.starts_with("failed printing to std") && text.contains("Broken pipe") {
            std::process::exit(141);
        }
        default(info);
    }));
}

fn main() -> ExitCode {
    quiet_on_broken_pipe();
    let cli = Cli::parse();
    // Before any thread exists (see runtime_dir::ensure); removed when main returns.
    #[cfg(unix)]
    let _runtime_dir = cli
        .command
        .may_use_gpu()
        .then(runtime_dir::ensure)
        .flatten();
    let result = match &cli.command {
        Command::Synth(a) => run_synth(a),
        Command::Stats(a) => stats_cmd::run_stats(a),
        Command::Report(a) => report_cmd::run_report(a),
        Command::Demo(a) => demo::run(a),
        Command::Bench(a) => bench_cmd::run_bench(a),
        Command::Calibrate(a) => calibrate_cmd::run_calibrate(a),
        Command::Correlate(a) => correlate_cmd::run_correlate(a),
        Command::Ingest(a) => ingest_cmd::run_ingest(a),
        Command::Info(a) => ingest_cmd::run_info(a),
        Command::Render(a) => render_cmd::run_render(a),
        Command::Export(a) => export_cmd::run_export(a),
        Command::Maps(a) => maps_cmd::run_maps(a),
        Command::Uncertainty(a) => uncertainty_cmd::run_uncertainty(a),
        Command::Verify(a) => verify_cmd::run_verify(a),
        Command::Upgrade(a) => upgrade_cmd::run_upgrade(a),
        Command::Watch(a) => watch::run_watch(a),
        Command::Serve(a) => serve_cmd::run_serve(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Runtime(e)) => {
            // Causes whose text the message already holds are not repeated.
            let mut msg = e.to_string();
            for cause in e.chain().skip(1) {
                let c = cause.to_string();
                if !msg.contains(&c) {
                    msg = format!("{msg}: {c}");
                }
            }
            eprintln!("error: {msg}");
            ExitCode::from(1)
        }
        Err(Failure::Usage(msg)) => {
            eprintln!("error: {msg}");
            ExitCode::from(2)
        }
    }
}
