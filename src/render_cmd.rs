//! `stereoct render`: a store to PNG (GPU raymarcher, CPU reference fallback), and its
//! benchmark.

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::ValueEnum;
use serde_json::json;
use stereoct_engine::render::lod::LevelChoice;
use stereoct_engine::render::pages::TileCache;
use stereoct_engine::render::scene::{Projection, Skipping};
use stereoct_engine::render::tf::Mode;
use stereoct_engine::render::{self, Backend, Marcher, Preset, RenderSpec, cpu, query};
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

pub use stereoct_engine::render::query::parse_size;
use stereoct_engine::render::query::{Overrides, parse_box, parse_pair};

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
    /// The view of a `stereoct serve` page (or /api/render.png) URL; flags override it
    #[arg(long, value_name = "URL")]
    from_url: Option<String>,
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
    /// The world point X,Y,Z (mm) the view centres on and orbits around
    #[arg(long, value_parser = query::parse_point, allow_hyphen_values = true)]
    target_mm: Option<[f64; 3]>,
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
    /// Resolution levels of the store: fit (level 0, or pages at mixed levels as fine as
    /// --gpu-memory-mb allows), auto (pages no finer than the image shows) or a level
    /// number
    #[arg(long, value_parser = parse_level)]
    level: Option<LevelChoice>,
    /// Memory budget of the marched volume in MB (default 1024; also capped by the
    /// adapter's largest buffer)
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1_048_576))]
    gpu_memory_mb: Option<u64>,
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

/// The spec: the URL's view (with --from-url), the preset or spec file, then the flags.
fn build_spec(a: &RenderArgs) -> Result<RenderSpec, Failure> {
    let file = match &a.spec {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            Some(RenderSpec::from_toml(&text, path)?)
        }
        None => None,
    };
    let url = match &a.from_url {
        Some(u) => Overrides::from_url(u).map_err(|e| usage(format!("--from-url: {e}")))?,
        None => Overrides::default(),
    };
    let flags = Overrides {
        preset: match &a.preset {
            Some(p) => Some(query::parse_preset(p).map_err(usage)?),
            None => None,
        },
        channel: a.channel.clone(),
        size: a.size,
        view: a.view.clone(),
        azimuth_deg: a.azimuth,
        elevation_deg: a.elevation,
        zoom: a.zoom,
        target_mm: a.target_mm,
        projection: a.projection.map(|p| match p {
            ProjectionArg::Orthographic => Projection::Orthographic,
            ProjectionArg::Perspective => Projection::Perspective,
        }),
        layers: a.layers.map(|r| [r.0, r.1]),
        threshold_um: a.threshold_um,
        range_um: a.range_um,
        colormap: match &a.colormap {
            Some(c) => Some(query::parse_colormap(c).map_err(usage)?),
            None => None,
        },
        geometry: a.geometry.map(|g| matches!(g, OnOff::On)),
        backend: a.backend.map(BackendArg::backend),
        mode: a.mode.map(|m| match m {
            ModeArg::Composite => Mode::Composite,
            ModeArg::Mip => Mode::Mip,
            ModeArg::Minip => Mode::Minip,
        }),
        z_exaggeration: a.z_exaggeration,
        crop_mm: a.crop_mm,
        clip_plane: None,
        title: a.title.clone(),
        annotate: a.no_annotate.then_some(false),
    };
    let mut spec = flags.over(url).spec(file)?;
    if let Some(level) = a.level {
        spec.level = level;
    }
    if let Some(mb) = a.gpu_memory_mb {
        spec.gpu_memory_mb = mb;
    }
    Ok(spec)
}

fn parse_level(s: &str) -> Result<LevelChoice, String> {
    LevelChoice::parse(s)
        .ok_or_else(|| format!("expected fit, auto or a level number, got \"{s}\""))
}

pub use stereoct_engine::render::frame_info;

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
    let spec = marcher.within_limits(spec);
    let tiles = TileCache::new(TileCache::DEFAULT_BUDGET);
    let prepared = render::load_cached(store, &spec, None, &tiles).map_err(render_err)?;
    render_prepared(store, &spec, marcher, prepared, &tiles, out, turntable)
}

/// [`render_to`] from `prepared`, the volume of `spec` (within `marcher`'s limits) with
/// its pages' tiles in `tiles`.
fn render_prepared(
    store: &Store,
    spec: &RenderSpec,
    marcher: &Marcher,
    prepared: render::Prepared,
    tiles: &TileCache,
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
            let frame = render::finish(marcher, spec, &prepared, &info).map_err(render_err)?;
            render::save_png(&frame, out).map_err(render_err)?;
            written.push(out.to_path_buf());
        }
        Some(n) => {
            let stem = out.with_extension("");
            render::turntable_of(
                store,
                spec,
                marcher,
                prepared,
                tiles,
                &info,
                n,
                |k, frame| {
                    let path = PathBuf::from(format!("{}-{k:03}.png", stem.display()));
                    render::save_png(&frame, &path)?;
                    written.push(path);
                    Ok(())
                },
            )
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
    let out = a.out.clone().ok_or_else(|| usage("--out is required"))?;
    let t0 = Instant::now();
    let tiles = TileCache::new(TileCache::DEFAULT_BUDGET);
    let (marcher, prepared) =
        Marcher::open_loading(spec.backend, &store, &spec, &tiles).map_err(render_err)?;
    let limited = marcher.within_limits(&spec);
    let written = render_prepared(
        &store,
        &limited,
        &marcher,
        prepared,
        &tiles,
        &out,
        a.turntable,
    )?;
    let secs = t0.elapsed().as_secs_f64();
    let reading = render::reading_for(&store, &limited).map_err(render_err)?;
    let [level, coarsest] = reading.levels();
    // Pages a level, for a paged frame.
    let pages = match &reading {
        render::lod::Reading::Pages(p) => {
            let mut per = std::collections::BTreeMap::<String, usize>::new();
            for l in &p.levels {
                *per.entry(l.to_string()).or_default() += 1;
            }
            Some(per)
        }
        render::lod::Reading::Whole(_) => None,
    };
    if a.json {
        let files: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"files": files, "backend": marcher.describe(), "level": level, "levels": [level, coarsest], "pages": pages, "seconds": secs, "spec": spec})
            )?
        );
    } else {
        let at = match (level, coarsest) {
            (0, 0) => String::new(),
            (a, b) if a == b => format!(" from level {a}"),
            (a, b) => format!(" from levels {a}-{b}"),
        };
        println!(
            "rendered {} frame(s){at} with the {} in {secs:.2} s -> {}",
            written.len(),
            marcher.describe(),
            out.display()
        );
    }
    // The process ends here: the OS frees the device faster than its teardown (about 7 ms
    // on lavapipe, joining its threads and freeing the volume's textures).
    std::mem::forget(marcher);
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
    /// The measured floor: the grid scene's samples in occupied bricks, given beforehand
    /// (`cpu::spans_scene`).
    spans: bool,
    scene: stereoct_engine::render::scene::Scene,
}

impl BenchCase {
    fn name(&self) -> &'static str {
        if self.spans {
            "spans"
        } else {
            skipping_name(self.skipping)
        }
    }
}

fn bench(store: &Store, base: &RenderSpec, frames: u32) -> CmdResult {
    let gpu = Marcher::open(Backend::Gpu).ok();
    let cpu = Marcher::Cpu;
    // Both backends read what the GPU can hold, so they march the same volume.
    let base = &*gpu
        .as_ref()
        .map_or(Cow::Borrowed(base), |g| g.within_limits(base));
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
            level: base.level,
            gpu_memory_mb: base.gpu_memory_mb,
            ..preset.spec()
        }
    };
    // One volume, uploaded once: the cases differ only in their scenes.
    let first = render::load(store, &spec_of(Preset::Raw, Skipping::Off)).map_err(render_err)?;
    let mut cases = Vec::new();
    for preset in [Preset::Raw, Preset::Enhanced] {
        for skipping in [Skipping::Off, Skipping::Bvh, Skipping::Grid] {
            let spec = spec_of(preset, skipping);
            let camera = render::camera_of(&spec).map_err(render_err)?;
            let scene = render::scene_for(&first.extent, &first.packed, first.quant, &spec, camera);
            let spans = render::cpu::spans_scene(&scene);
            cases.push(BenchCase {
                preset,
                skipping,
                spans: false,
                scene,
            });
            if let Some(scene) = spans {
                cases.push(BenchCase {
                    preset,
                    skipping,
                    spans: true,
                    scene,
                });
            }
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
        m.march_rgba8(&cases[c].scene, &first.packed)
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
        base.size[0], base.size[1], first.extent.dims[2]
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
            _ if case.spans => "each ray's samples in occupied bricks, given".into(),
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
            case.name(),
            Spread::text(gpu.as_ref().and_then(|g| spread(c, g))),
            Spread::text(spread(c, &cpu)),
        );
    }
    let median = |c: usize, m: &Marcher| spread(c, m).map(|s| s.median);
    let counts: Vec<cpu::Counts> = cases
        .iter()
        .map(|case| cpu::count(&case.scene, &first.packed))
        .collect();
    print_floor(&cases, &counts, |c, b| match b {
        Backend::Gpu => gpu.as_ref().and_then(|g| median(c, g)),
        _ => median(c, &cpu),
    });
    print_budget(store, base, frames, gpu.is_some())?;
    print_cache_read(store, base, frames)
}

/// The volume read, quantised and made a scene, from the store and from the packed-volume
/// cache (what a further `render` of the same store pays), interleaved.
fn print_cache_read(store: &Store, spec: &RenderSpec, runs: u32) -> CmdResult {
    use stereoct_engine::render::packed_cache::PackedCache;
    use stereoct_engine::render::pages::TileCache;
    let dir = tempfile::tempdir()?;
    let disk = PackedCache::new(dir.path(), u64::MAX);
    let load = |disk: Option<&PackedCache>| {
        let tiles = TileCache::new(TileCache::DEFAULT_BUDGET);
        render::load_with(store, spec, None, &tiles, disk).map_err(render_err)
    };
    load(Some(&disk))?;
    let samples = round_robin(2, runs, |k| {
        let t0 = Instant::now();
        load([None, Some(&disk)][k])?;
        Ok::<f64, Failure>(t0.elapsed().as_secs_f64() * 1000.0)
    })?;
    println!(
        "\nvolume read, quantised and made a scene, ms as min / median / max: from the store {}, from the packed-volume cache {}",
        Spread::text(Spread::of(&samples[0])),
        Spread::text(Spread::of(&samples[1]))
    );
    Ok(())
}

/// The march's floor on each backend: a frame's visible samples (what no skipping saves)
/// at the rate the backend samples in a brute-force march of the raw preset, where every
/// step is a sample and nearly every sample is composited. `median(case, backend)` is a
/// case's median ms a frame.
fn print_floor(
    cases: &[BenchCase],
    counts: &[cpu::Counts],
    median: impl Fn(usize, Backend) -> Option<f64>,
) {
    println!(
        "\nsteps a frame (counted by the CPU reference; the GPU takes the same samples, each run of them in one voxel in one step)"
    );
    println!(
        "{:<10} {:<10} {:>12} {:>12} {:>12} {:>12} {:>12} {:>12}",
        "preset", "skipping", "samples", "visible", "runs", "visible runs", "jumps", "lane steps"
    );
    for (case, n) in cases.iter().zip(counts) {
        println!(
            "{:<10} {:<10} {:>12} {:>12} {:>12} {:>12} {:>12} {:>12}",
            case.preset.name(),
            case.name(),
            n.samples,
            n.visible,
            n.runs,
            n.visible_runs,
            n.jumps,
            n.lane_steps * 8
        );
    }
    let Some(rate_case) = cases
        .iter()
        .position(|c| c.preset == Preset::Raw && c.skipping == Skipping::Off)
    else {
        return;
    };
    println!(
        "floor: a preset's visible samples at the rate of the raw brute-force march ({} samples, {} visible)",
        counts[rate_case].samples, counts[rate_case].visible
    );
    println!(
        "{:<8} {:>14} {:<10} {:>10} {:>16} {:>14}",
        "backend", "M samples/s", "preset", "floor ms", "fastest march ms", "march / floor"
    );
    for backend in [Backend::Gpu, Backend::Cpu] {
        let Some(brute_ms) = median(rate_case, backend) else {
            continue;
        };
        let rate = counts[rate_case].samples as f64 / brute_ms; // samples per ms
        for preset in [Preset::Raw, Preset::Enhanced] {
            let of_preset =
                || (0..cases.len()).filter(|&c| cases[c].preset == preset && !cases[c].spans);
            // Brute force takes every sample, so its visible ones are the frame's.
            let visible = of_preset()
                .find(|&c| cases[c].skipping == Skipping::Off)
                .map_or(0, |c| counts[c].visible);
            let fastest = of_preset()
                .filter_map(|c| median(c, backend))
                .min_by(f64::total_cmp);
            let floor = visible as f64 / rate;
            println!(
                "{:<8} {:>14.1} {:<10} {:>10.2} {:>16} {:>14}",
                if backend == Backend::Gpu {
                    "gpu"
                } else {
                    "cpu"
                },
                rate / 1000.0,
                preset.name(),
                floor,
                fastest.map_or("-".into(), |f| format!("{f:.2}")),
                fastest.map_or("-".into(), |f| format!("{:.2}", f / floor)),
            );
        }
    }
    print_measured_floor(cases, &median);
}

/// The floor as marched: each spans case (a grid scene's samples in occupied bricks, given,
/// so no time goes to finding them) against its grid march, on each backend.
fn print_measured_floor(cases: &[BenchCase], median: impl Fn(usize, Backend) -> Option<f64>) {
    println!(
        "\nmeasured floor: each ray's samples in occupied bricks marched from spans given beforehand (what a skipping that costs nothing would march)"
    );
    println!(
        "{:<8} {:<10} {:>10} {:>10} {:>14}",
        "backend", "preset", "floor ms", "grid ms", "grid / floor"
    );
    for (c, case) in cases.iter().enumerate().filter(|(_, c)| c.spans) {
        let grid = cases
            .iter()
            .position(|g| g.preset == case.preset && g.skipping == Skipping::Grid && !g.spans);
        for (backend, name) in [(Backend::Gpu, "gpu"), (Backend::Cpu, "cpu")] {
            let (Some(floor), Some(march)) =
                (median(c, backend), grid.and_then(|g| median(g, backend)))
            else {
                continue;
            };
            println!(
                "{name:<8} {:<10} {floor:>10.2} {march:>10.2} {:>14.2}",
                case.preset.name(),
                march / floor
            );
        }
    }
}

fn skipping_name(s: Skipping) -> &'static str {
    if s == Skipping::Off {
        "brute"
    } else {
        s.name()
    }
}

/// The frame budget of `spec` (its own preset and channel): every stage of a first frame
/// from a cold start and of a further frame, GPU and CPU runs interleaved.
fn print_budget(store: &Store, spec: &RenderSpec, runs: u32, gpu: bool) -> CmdResult {
    use stereoct_engine::render::budget::{self, Budget, STAGES};
    let dir = tempfile::tempdir()?;
    let backends: Vec<Backend> = if gpu {
        vec![Backend::Gpu, Backend::Cpu]
    } else {
        vec![Backend::Cpu]
    };
    let mut budgets: Vec<Vec<Budget>> = vec![Vec::new(); backends.len()];
    round_robin(backends.len(), runs, |k| {
        let b = budget::measure(store, spec, backends[k], dir.path()).map_err(render_err)?;
        budgets[k].push(b);
        Ok::<f64, Failure>(0.0)
    })?;
    println!(
        "\nframe budget: {} {}, {} x {} px, {runs} runs, cold start each run; ms as min / median / max",
        spec.channel,
        spec.preset.map_or("custom", Preset::name),
        spec.size[0],
        spec.size[1]
    );
    let mut header = format!("{:<10}", "stage");
    for b in &backends {
        let name = if *b == Backend::Gpu { "gpu" } else { "cpu" };
        header += &format!(
            " {:>24} {:>24}",
            format!("{name} first frame"),
            format!("{name} next frame")
        );
    }
    println!("{header}");
    let cell = |v: Vec<f64>| Spread::text(Spread::of(&v));
    for (i, stage) in STAGES.iter().enumerate() {
        let mut line = format!("{stage:<10}");
        for runs in &budgets {
            line += &format!(
                " {:>24} {:>24}",
                cell(runs.iter().map(|b| b.first[i]).collect()),
                cell(runs.iter().map(|b| b.next[i]).collect())
            );
        }
        println!("{line}");
    }
    let mut line = format!("{:<10}", "total");
    for runs in &budgets {
        line += &format!(
            " {:>24} {:>24}",
            cell(runs.iter().map(|b| b.first.iter().sum()).collect()),
            cell(runs.iter().map(|b| b.next.iter().sum()).collect())
        );
    }
    println!("{line}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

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
