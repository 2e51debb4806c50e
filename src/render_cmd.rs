//! `stereoct render`: a store to PNG (GPU raymarcher, CPU reference fallback), and its
//! benchmark.

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::ValueEnum;
use serde_json::json;
use stereoct_engine::figures::colormap::Colormap;
use stereoct_engine::render::scene::{CameraSpec, Projection, Skipping};
use stereoct_engine::render::tf::Mode;
use stereoct_engine::render::{self, Backend, FrameInfo, Marcher, Preset, RenderSpec};
use stereoct_ingest::Manifest;
use stereoct_ingest::store::Store;

use crate::ingest_cmd::LayerRange;
use crate::{CmdResult, Failure};

#[derive(Clone, Copy, Debug, ValueEnum)]
enum OnOff {
    On,
    Off,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum BackendArg {
    Auto,
    Gpu,
    Cpu,
}

impl BackendArg {
    pub fn backend(self) -> Backend {
        match self {
            BackendArg::Auto => Backend::Auto,
            BackendArg::Gpu => Backend::Gpu,
            BackendArg::Cpu => Backend::Cpu,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ModeArg {
    Composite,
    Mip,
    Minip,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ProjectionArg {
    Orthographic,
    Perspective,
}

pub fn parse_size(s: &str) -> Result<[u32; 2], String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH, got \"{s}\""))?;
    let n = |t: &str| {
        t.trim()
            .parse::<u32>()
            .map_err(|_| format!("expected WxH, got \"{s}\""))
    };
    Ok([n(w)?, n(h)?])
}

fn parse_pair(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("expected LO,HI, got \"{s}\""))?;
    match v.as_slice() {
        [a, b] if a < b => Ok([*a, *b]),
        [_, _] => Err(format!("LO must be below HI in \"{s}\"")),
        _ => Err(format!("expected LO,HI, got \"{s}\"")),
    }
}

fn parse_box(s: &str) -> Result<[f64; 4], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("expected X0,X1,Y0,Y1 in mm, got \"{s}\""))?;
    match v.as_slice() {
        [a, b, c, d] if a < b && c < d => Ok([*a, *b, *c, *d]),
        _ => Err(format!(
            "expected X0,X1,Y0,Y1 in mm with X0 < X1 and Y0 < Y1, got \"{s}\""
        )),
    }
}

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// The store (written by `stereoct ingest`)
    store: PathBuf,
    /// Output PNG (with --turntable N: frames OUT-000.png ... beside it)
    #[arg(long, required_unless_present = "bench")]
    out: Option<PathBuf>,
    /// unfused, fused, thickness, densification, fused_thickness, height
    #[arg(long)]
    channel: Option<String>,
    /// A TOML render spec (see samples/); flags override its fields
    #[arg(long)]
    spec: Option<PathBuf>,
    /// raw, enhanced, geometry, overlay, thickness (figures 4.7-4.12)
    #[arg(long)]
    preset: Option<String>,
    /// Image size, e.g. 1024x768
    #[arg(long, value_parser = parse_size)]
    size: Option<[u32; 2]>,
    /// iso, top, front, side
    #[arg(long)]
    view: Option<String>,
    #[arg(long, allow_hyphen_values = true)]
    azimuth: Option<f64>,
    #[arg(long, allow_hyphen_values = true)]
    elevation: Option<f64>,
    #[arg(long)]
    zoom: Option<f64>,
    #[arg(long, value_enum)]
    projection: Option<ProjectionArg>,
    /// Inclusive layer range A..B
    #[arg(long)]
    layers: Option<LayerRange>,
    /// Half width of the hidden band around its centre (um); 0 shows everything
    #[arg(long, allow_hyphen_values = true)]
    threshold_um: Option<f64>,
    /// Values at the ends of the colormap, LO,HI in um
    #[arg(long, value_parser = parse_pair, allow_hyphen_values = true)]
    range_um: Option<[f64; 2]>,
    /// coolwarm, viridis, grayscale, jet
    #[arg(long)]
    colormap: Option<String>,
    /// Geometry overlay
    #[arg(long, value_enum)]
    geometry: Option<OnOff>,
    #[arg(long, value_enum)]
    backend: Option<BackendArg>,
    /// composite, mip, minip
    #[arg(long, value_enum)]
    mode: Option<ModeArg>,
    /// Vertical exaggeration (1 = true proportions)
    #[arg(long)]
    z_exaggeration: Option<f64>,
    /// XY crop X0,X1,Y0,Y1 in mm
    #[arg(long, value_parser = parse_box, allow_hyphen_values = true)]
    crop_mm: Option<[f64; 4]>,
    /// Frames around the build (azimuth steps of 360/N degrees)
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=3600))]
    turntable: Option<u32>,
    #[arg(long)]
    title: Option<String>,
    /// No title, colour bar, scale bar or triad
    #[arg(long)]
    no_annotate: bool,
    /// Time frames instead of writing them: raw and enhanced, skipping on/off, GPU and CPU
    #[arg(long)]
    bench: bool,
    /// Frames per benchmark case (min, median and max reported)
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    frames: u32,
    /// Print what was written as JSON
    #[arg(long)]
    json: bool,
}

fn usage(e: impl std::fmt::Display) -> Failure {
    Failure::Usage(e.to_string())
}

/// The spec: preset or spec file first, then the flags.
fn build_spec(a: &RenderArgs) -> Result<RenderSpec, Failure> {
    let preset = match &a.preset {
        Some(p) => Some(Preset::parse(p).ok_or_else(|| {
            usage(format!(
                "unknown preset \"{p}\"; presets: raw, enhanced, geometry, overlay, thickness"
            ))
        })?),
        None => None,
    };
    let mut spec = match &a.spec {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            let mut s = RenderSpec::from_toml(&text, path)?;
            if let Some(p) = preset {
                // A preset flag replaces the file's look but keeps its channel and framing.
                let keep = s.clone();
                s = RenderSpec {
                    channel: keep.channel,
                    size: keep.size,
                    view: keep.view,
                    camera: keep.camera,
                    layers: keep.layers,
                    crop_mm: keep.crop_mm,
                    ..p.spec()
                };
            }
            s
        }
        None => preset.map_or_else(|| Preset::Enhanced.spec(), Preset::spec),
    };
    if let Some(c) = &a.channel {
        spec.channel = c.clone();
    }
    spec.channel()?;
    if let Some(s) = a.size {
        spec.size = s;
    }
    if let Some(v) = &a.view {
        spec.view = Some(v.clone());
    }
    spec.camera = render::camera_of(&spec)?;
    if let Some(v) = a.azimuth {
        spec.camera.azimuth_deg = v;
    }
    if let Some(v) = a.elevation {
        spec.camera.elevation_deg = v;
    }
    // The view stays named only while the camera still looks from it.
    spec.view = spec.view.take().filter(|v| {
        CameraSpec::view(v).is_some_and(|n| {
            (n.azimuth_deg, n.elevation_deg) == (spec.camera.azimuth_deg, spec.camera.elevation_deg)
        })
    });
    if let Some(z) = a.zoom {
        spec.camera.zoom = z;
    }
    if let Some(p) = a.projection {
        spec.camera.projection = match p {
            ProjectionArg::Orthographic => Projection::Orthographic,
            ProjectionArg::Perspective => Projection::Perspective,
        };
    }
    if let Some(r) = a.layers {
        spec.layers = Some([r.0, r.1]);
    }
    if let Some(t) = a.threshold_um {
        let center = spec.transfer.hidden_band_um.map_or(
            if spec.channel == "thickness" {
                60.0
            } else {
                0.0
            },
            |b| b[0],
        );
        spec.transfer.hidden_band_um = (t != 0.0).then_some([center, t]);
    }
    if let Some(r) = a.range_um {
        spec.transfer.range_um = r;
    }
    if let Some(c) = &a.colormap {
        spec.transfer.colormap = Colormap::parse(c).ok_or_else(|| {
            usage(format!(
                "unknown colormap \"{c}\"; colormaps: coolwarm, viridis, grayscale, jet"
            ))
        })?;
    }
    if let Some(g) = a.geometry {
        spec.geometry.overlay = matches!(g, OnOff::On);
    }
    if let Some(b) = a.backend {
        spec.backend = b.backend();
    }
    if let Some(m) = a.mode {
        spec.transfer.mode = match m {
            ModeArg::Composite => Mode::Composite,
            ModeArg::Mip => Mode::Mip,
            ModeArg::Minip => Mode::Minip,
        };
    }
    if let Some(k) = a.z_exaggeration {
        spec.z_exaggeration = k;
    }
    if let Some(c) = a.crop_mm {
        spec.crop_mm = Some(c);
    }
    if let Some(t) = &a.title {
        spec.title = Some(t.clone());
    }
    if a.no_annotate {
        spec.annotate = false;
    }
    spec.validate()?;
    Ok(spec)
}

/// Build name and the top layer's spread direction, from the manifest the store keeps.
pub fn frame_info(store: &Store, last_layer: u32) -> FrameInfo {
    let manifest: Option<Manifest> = serde_json::from_value(store.header().manifest.clone()).ok();
    FrameInfo {
        build_name: manifest
            .as_ref()
            .map(|m| m.name.clone())
            .unwrap_or_default(),
        spread: manifest.map(|m| {
            let d = m.spread_dir(last_layer);
            (d.vector(), d.label().to_string())
        }),
    }
}

fn render_err(e: render::RenderError) -> Failure {
    match e {
        render::RenderError::Usage(m) => Failure::Usage(m),
        other => Failure::Runtime(other.into()),
    }
}

/// Renders `spec` to `out` (or a turntable beside it); returns the files written.
pub fn render_to(
    store: &Store,
    spec: &RenderSpec,
    marcher: &Marcher,
    out: &Path,
    turntable: Option<u32>,
) -> Result<Vec<PathBuf>, Failure> {
    let last = spec
        .layers
        .map_or_else(|| store.layers().last().copied().unwrap_or(1), |l| l[1]);
    let info = frame_info(store, last);
    let mut written = Vec::new();
    match turntable {
        None => {
            let frame = render::render_store(store, spec, marcher, &info).map_err(render_err)?;
            render::save_png(&frame, out).map_err(render_err)?;
            written.push(out.to_path_buf());
        }
        Some(n) => {
            let stem = out.with_extension("");
            render::render_turntable(store, spec, marcher, &info, n, |k, frame| {
                let path = PathBuf::from(format!("{}-{k:03}.png", stem.display()));
                render::save_png(&frame, &path)?;
                written.push(path);
                Ok(())
            })
            .map_err(render_err)?;
        }
    }
    Ok(written)
}

pub fn run_render(a: &RenderArgs) -> CmdResult {
    let spec = build_spec(a)?;
    let store = crate::open_store(&a.store)?;
    if a.bench {
        return bench(&store, &spec, a.frames);
    }
    warn_below_uncertainty(&store, &spec);
    let marcher = Marcher::open(spec.backend).map_err(render_err)?;
    let out = a.out.clone().ok_or_else(|| usage("--out is required"))?;
    let t0 = Instant::now();
    let written = render_to(&store, &spec, &marcher, &out, a.turntable)?;
    let secs = t0.elapsed().as_secs_f64();
    if a.json {
        let files: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"files": files, "backend": marcher.describe(), "seconds": secs, "spec": spec})
            )?
        );
    } else {
        println!(
            "rendered {} frame(s) with the {} in {secs:.2} s -> {}",
            written.len(),
            marcher.describe(),
            out.display()
        );
    }
    Ok(())
}

/// A hidden band narrower than the metric uncertainty shows noise as if it were signal.
pub fn warn_below_uncertainty(store: &Store, spec: &RenderSpec) {
    let cal = &store.header().calibration;
    let key = if matches!(spec.channel.as_str(), "unfused" | "fused") {
        "z_error_um"
    } else {
        "metric_error_with_platform_um"
    };
    if let (Some([_, half]), Some(u)) = (spec.transfer.hidden_band_um, cal[key].as_f64())
        && half < u
    {
        eprintln!(
            "warning: the hidden band (+-{half} um) is narrower than the measurement uncertainty of {} (+-{u:.1} um): what it shows may be noise",
            spec.channel
        );
    }
}

/// Min, median and max of a case's frame times (ms).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Spread {
    min: f64,
    median: f64,
    max: f64,
}

impl Spread {
    fn of(samples: &[f64]) -> Option<Spread> {
        let mut v = samples.to_vec();
        v.sort_by(f64::total_cmp);
        Some(Spread {
            min: *v.first()?,
            median: v[v.len() / 2],
            max: *v.last()?,
        })
    }

    fn text(s: Option<Spread>) -> String {
        s.map_or("-".into(), |s| {
            format!("{:.1} / {:.1} / {:.1}", s.min, s.median, s.max)
        })
    }
}

/// Runs `time(case)` `reps` times for each of `cases` cases, round-robin (every case once,
/// then every case again, ...), so a slow spell of the machine spreads over all cases
/// instead of landing on one. Returns each case's samples.
fn round_robin<E>(
    cases: usize,
    reps: u32,
    mut time: impl FnMut(usize) -> Result<f64, E>,
) -> Result<Vec<Vec<f64>>, E> {
    let mut samples = vec![Vec::with_capacity(reps as usize); cases];
    for _ in 0..reps {
        for (case, s) in samples.iter_mut().enumerate() {
            s.push(time(case)?);
        }
    }
    Ok(samples)
}

/// One row of the benchmark: a preset and a skipping structure on one volume.
struct BenchCase {
    preset: Preset,
    skipping: Skipping,
    scene: stereoct_engine::render::scene::Scene,
}

fn bench(store: &Store, base: &RenderSpec, frames: u32) -> CmdResult {
    let gpu = Marcher::open(Backend::Gpu).ok();
    let cpu = Marcher::Cpu;
    let spec_of = |preset: Preset, skipping: Skipping| RenderSpec {
        skipping,
        annotate: false,
        ..RenderSpec {
            channel: base.channel.clone(),
            size: base.size,
            camera: base.camera,
            layers: base.layers,
            crop_mm: base.crop_mm,
            z_exaggeration: base.z_exaggeration,
            ..preset.spec()
        }
    };
    // One volume, uploaded once: the cases differ only in their scenes.
    let (volume, first) =
        render::load(store, &spec_of(Preset::Raw, Skipping::Off)).map_err(render_err)?;
    let mut cases = Vec::new();
    for preset in [Preset::Raw, Preset::Enhanced] {
        for skipping in [Skipping::Off, Skipping::Bvh, Skipping::Grid] {
            let spec = spec_of(preset, skipping);
            let camera = render::camera_of(&spec).map_err(render_err)?;
            let scene = render::scene_for(&volume, &first.packed, first.quant, &spec, camera);
            cases.push(BenchCase {
                preset,
                skipping,
                scene,
            });
        }
    }
    let mut marchers: Vec<&Marcher> = gpu.iter().collect();
    marchers.push(&cpu);
    // Each (case, backend) pair is one column of the round-robin.
    let pairs: Vec<(usize, &Marcher)> = (0..cases.len())
        .flat_map(|c| marchers.iter().map(move |&m| (c, m)))
        .collect();
    let time = |k: usize| -> Result<f64, Failure> {
        let (c, m) = pairs[k];
        let t0 = Instant::now();
        m.march_scene(&cases[c].scene, &first.packed)
            .map_err(render_err)?;
        Ok(t0.elapsed().as_secs_f64() * 1000.0)
    };
    // Warm-up: pipelines, caches and the upload, once for every pair.
    round_robin(pairs.len(), 1, &time)?;
    let samples = round_robin(pairs.len(), frames, &time)?;
    let spread = |c: usize, m: &Marcher| {
        pairs
            .iter()
            .position(|&(pc, pm)| pc == c && std::ptr::eq(pm, m))
            .and_then(|k| Spread::of(&samples[k]))
    };

    println!(
        "render benchmark: {} x {} px, {} layers, {frames} frames a case, cases interleaved; ms/frame as min / median / max",
        base.size[0], base.size[1], volume.dims[2]
    );
    match &gpu {
        Some(g) => println!("gpu adapter: {}", g.describe()),
        None => println!("gpu adapter: none"),
    }
    println!(
        "{:<10} {:<10} {:>26} {:>26}  skip structure",
        "preset", "skipping", "gpu ms", "cpu ms"
    );
    for (c, case) in cases.iter().enumerate() {
        let sc = &case.scene;
        let structure = match case.skipping {
            Skipping::Off => "-".to_string(),
            Skipping::Bvh => format!("{} boxes", sc.boxes.len()),
            Skipping::Grid if sc.cells.is_empty() => "dense: marched brute force".into(),
            Skipping::Grid => {
                let [bx, by, bz, _] = sc.params.grid;
                format!("{} of {} bricks", sc.occupied_bricks(), bx * by * bz)
            }
        };
        println!(
            "{:<10} {:<10} {:>26} {:>26}  {structure}",
            case.preset.name(),
            if case.skipping == Skipping::Off {
                "brute"
            } else {
                case.skipping.name()
            },
            Spread::text(gpu.as_ref().and_then(|g| spread(c, g))),
            Spread::text(spread(c, &cpu)),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flag_parsers() {
        assert_eq!(parse_size("1024x768").unwrap(), [1024, 768]);
        assert!(parse_size("1024").is_err());
        assert_eq!(parse_pair("-30,30").unwrap(), [-30.0, 30.0]);
        assert!(parse_pair("30,-30").is_err());
        assert_eq!(parse_box("0,10,5,6").unwrap(), [0.0, 10.0, 5.0, 6.0]);
        assert!(parse_box("0,10,5").is_err());
    }

    #[test]
    fn benchmark_cases_run_round_robin() {
        let mut order = Vec::new();
        let samples = round_robin(3, 2, |c| {
            order.push(c);
            Ok::<f64, ()>((10 * c + order.len()) as f64)
        })
        .unwrap();
        // Every case once before any case runs again.
        assert_eq!(order, [0, 1, 2, 0, 1, 2]);
        assert_eq!(
            samples,
            [vec![1.0, 4.0], vec![12.0, 15.0], vec![23.0, 26.0]]
        );
    }

    #[test]
    fn spread_is_min_median_max() {
        let s = Spread::of(&[5.0, 1.0, 9.0, 3.0, 7.0]).unwrap();
        assert_eq!((s.min, s.median, s.max), (1.0, 5.0, 9.0));
        assert_eq!(Spread::of(&[]), None);
        assert_eq!(Spread::text(Some(s)), "1.0 / 5.0 / 9.0");
    }
}
