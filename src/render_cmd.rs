//! `stereoct render`: a store to PNG (GPU raymarcher, CPU reference fallback), and its
//! benchmark.

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::ValueEnum;
use serde_json::json;
use stereoct_engine::colormap::Colormap;
use stereoct_engine::render::{self, Backend, FrameInfo, Marcher, Preset, RenderSpec};
use stereoct_engine::scene::{Projection, Skipping};
use stereoct_engine::tf::Mode;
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
        .ok_or_else(|| format!("expected WxH, got {s:?}"))?;
    let n = |t: &str| {
        t.trim()
            .parse::<u32>()
            .map_err(|_| format!("expected WxH, got {s:?}"))
    };
    Ok([n(w)?, n(h)?])
}

fn parse_pair(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("expected LO,HI, got {s:?}"))?;
    match v.as_slice() {
        [a, b] if a < b => Ok([*a, *b]),
        [_, _] => Err(format!("LO must be below HI in {s:?}")),
        _ => Err(format!("expected LO,HI, got {s:?}")),
    }
}

fn parse_box(s: &str) -> Result<[f64; 4], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("expected X0,X1,Y0,Y1 in mm, got {s:?}"))?;
    match v.as_slice() {
        [a, b, c, d] if a < b && c < d => Ok([*a, *b, *c, *d]),
        _ => Err(format!(
            "expected X0,X1,Y0,Y1 in mm with X0 < X1 and Y0 < Y1, got {s:?}"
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
    #[arg(long)]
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
    /// Frames per benchmark case (median reported)
    #[arg(long, default_value_t = 10)]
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
                "unknown preset {p:?}; presets: raw, enhanced, geometry, overlay, thickness"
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
    spec.view = None;
    if let Some(v) = a.azimuth {
        spec.camera.azimuth_deg = v;
    }
    if let Some(v) = a.elevation {
        if !(-90.0..=90.0).contains(&v) {
            return Err(usage(format!(
                "--elevation must be within -90..90, got {v}"
            )));
        }
        spec.camera.elevation_deg = v;
    }
    if let Some(z) = a.zoom {
        if !(z.is_finite() && z > 0.0) {
            return Err(usage(format!("--zoom must be positive, got {z}")));
        }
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
        if !(t.is_finite() && t >= 0.0) {
            return Err(usage(format!("--threshold-um must be >= 0, got {t}")));
        }
        let center = spec.transfer.hidden_band_um.map_or(
            if spec.channel == "thickness" {
                60.0
            } else {
                0.0
            },
            |b| b[0],
        );
        spec.transfer.hidden_band_um = (t > 0.0).then_some([center, t]);
    }
    if let Some(r) = a.range_um {
        spec.transfer.range_um = r;
    }
    if let Some(c) = &a.colormap {
        spec.transfer.colormap = Colormap::parse(c).ok_or_else(|| {
            usage(format!(
                "unknown colormap {c:?}; colormaps: coolwarm, viridis, grayscale, jet"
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
        if !(k.is_finite() && k > 0.0) {
            return Err(usage(format!("--z-exaggeration must be positive, got {k}")));
        }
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
        return bench(&store, &spec, a.frames.max(1));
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

fn median_ms(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn bench(store: &Store, base: &RenderSpec, frames: u32) -> CmdResult {
    let gpu = Marcher::open(Backend::Gpu).ok();
    let cpu = Marcher::Cpu;
    println!(
        "render benchmark: {} x {} px, {} layers, median of {frames} frames (ms/frame)",
        base.size[0],
        base.size[1],
        store.layers().len()
    );
    if let Some(g) = &gpu {
        println!("gpu adapter: {}", g.describe());
    } else {
        println!("gpu adapter: none");
    }
    println!(
        "{:<10} {:<10} {:>12} {:>12}  skip structure",
        "preset", "skipping", "gpu ms", "cpu ms"
    );
    for preset in [Preset::Raw, Preset::Enhanced] {
        for skipping in [Skipping::Off, Skipping::Bvh, Skipping::Grid] {
            let spec = RenderSpec {
                skipping,
                annotate: false,
                ..RenderSpec {
                    channel: base.channel.clone(),
                    size: base.size,
                    camera: base.camera,
                    layers: base.layers,
                    z_exaggeration: base.z_exaggeration,
                    ..preset.spec()
                }
            };
            let (_, prepared) = render::load(store, &spec).map_err(render_err)?;
            let time = |m: &Marcher, n: u32| -> Result<f64, Failure> {
                m.march(&prepared).map_err(render_err)?; // warm-up (pipeline, caches)
                let mut t = Vec::new();
                for _ in 0..n {
                    let t0 = Instant::now();
                    m.march(&prepared).map_err(render_err)?;
                    t.push(t0.elapsed().as_secs_f64() * 1000.0);
                }
                Ok(median_ms(t))
            };
            let g = match &gpu {
                Some(g) => format!("{:.1}", time(g, frames)?),
                None => "-".into(),
            };
            let c = time(&cpu, frames)?;
            let sc = &prepared.scene;
            let structure = match skipping {
                Skipping::Off => "-".to_string(),
                Skipping::Bvh => format!("{} boxes", sc.boxes.len()),
                Skipping::Grid if sc.cells.is_empty() => "dense: marched brute force".into(),
                Skipping::Grid => {
                    let [bx, by, bz, _] = sc.params.grid;
                    format!("{} of {} bricks", sc.occupied_bricks(), bx * by * bz)
                }
            };
            println!(
                "{:<10} {:<10} {:>12} {:>12.1}  {structure}",
                preset.name(),
                if skipping == Skipping::Off {
                    "brute"
                } else {
                    skipping.name()
                },
                g,
                c,
            );
        }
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
}
