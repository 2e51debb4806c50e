//! A render, end to end: the spec (presets, a TOML file, overrides) -> the volume from the
//! store -> the scene -> GPU or CPU march -> annotated RGBA image.

pub mod budget;
pub mod cpu;
pub mod gpu;
pub mod lod;
pub mod packed_cache;
pub mod pages;
pub mod query;
pub mod scene;
pub mod tf;
pub mod volume;

use std::borrow::Cow;
use std::path::Path;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use stereoct_ingest::store::{Channel, Store, StoreError};

use self::gpu::{GpuContext, GpuError, GpuStages};
use self::lod::{LevelChoice, Reading};
use self::packed_cache::PackedCache;
use self::pages::TileCache;
use self::scene::{CameraSpec, Scene, SceneSpec, Skipping};
use self::tf::{Mode, TransferSpec, lut_index};
use self::volume::{Extent, Packed, Quantizer, Volume, VolumeCache};
use crate::figures::annotate::{self, Annotation, Canvas, ColorBar};
use crate::figures::colormap::Colormap;

/// The figures of chapter 4 as starting points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Figure 4.7: grayscale, every value shown.
    Raw,
    /// Figure 4.8: values within +-30 um of 0 hidden, the rest cool-warm.
    Enhanced,
    /// Figure 4.9: the registered as-built geometry alone, translucent grey.
    Geometry,
    /// Figure 4.10: the enhanced volume over the geometry.
    Overlay,
    /// Figure 4.12: powder layer thickness, 60 +- 30 um hidden.
    Thickness,
}

impl Preset {
    pub const ALL: [Preset; 5] = [
        Preset::Raw,
        Preset::Enhanced,
        Preset::Geometry,
        Preset::Overlay,
        Preset::Thickness,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Raw => "raw",
            Preset::Enhanced => "enhanced",
            Preset::Geometry => "geometry",
            Preset::Overlay => "overlay",
            Preset::Thickness => "thickness",
        }
    }

    pub fn parse(s: &str) -> Option<Preset> {
        Preset::ALL.into_iter().find(|p| p.name() == s)
    }

    /// The full spec this preset stands for.
    pub fn spec(self) -> RenderSpec {
        let base = RenderSpec::default();
        let enhanced = TransferSpec {
            colormap: Colormap::CoolWarm,
            range_um: [-120.0, 120.0],
            hidden_band_um: Some([0.0, 30.0]),
            opacity: 0.7,
            ..TransferSpec::default()
        };
        match self {
            Preset::Raw => RenderSpec {
                preset: Some(self),
                transfer: TransferSpec {
                    colormap: Colormap::Grayscale,
                    range_um: [-200.0, 200.0],
                    opacity: 0.25,
                    ..TransferSpec::default()
                },
                background: [0.0, 0.0, 0.0],
                ..base
            },
            Preset::Enhanced => RenderSpec {
                preset: Some(self),
                transfer: enhanced,
                ..base
            },
            Preset::Geometry => RenderSpec {
                preset: Some(self),
                channel: "fused".into(),
                transfer: TransferSpec {
                    opacity: 0.0,
                    ..enhanced
                },
                geometry: GeometrySpec {
                    overlay: true,
                    opacity: 0.35,
                    ..GeometrySpec::default()
                },
                ..base
            },
            Preset::Overlay => RenderSpec {
                preset: Some(self),
                transfer: enhanced,
                geometry: GeometrySpec {
                    overlay: true,
                    opacity: 0.12,
                    ..GeometrySpec::default()
                },
                ..base
            },
            Preset::Thickness => RenderSpec {
                preset: Some(self),
                channel: "thickness".into(),
                quant_range_um: Some([-100.0, 300.0]),
                transfer: TransferSpec {
                    colormap: Colormap::CoolWarm,
                    // 60 um, the nominal layer, sits in the middle of the colour range
                    range_um: [-80.0, 200.0],
                    hidden_band_um: Some([60.0, 30.0]),
                    opacity: 0.7,
                    ..TransferSpec::default()
                },
                ..base
            },
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeometrySpec {
    /// Draw the registered as-built mask as a translucent solid.
    pub overlay: bool,
    pub color: [f32; 3],
    /// Opacity over the transfer function's `opacity_ref_mm`.
    pub opacity: f64,
}

impl Default for GeometrySpec {
    fn default() -> Self {
        GeometrySpec {
            overlay: false,
            color: [0.62, 0.62, 0.64],
            opacity: 0.2,
        }
    }
}

/// A clip plane: points with `dot(normal, p) > offset_mm` (world mm) are cut away.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipPlane {
    pub normal: [f64; 3],
    pub offset_mm: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The GPU when an adapter exists, else the CPU reference (with a warning).
    #[default]
    Auto,
    Gpu,
    Cpu,
}

/// Everything a render needs. A TOML spec file fills it (see `samples/*.toml`); presets
/// fill it first and the file's keys override theirs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RenderSpec {
    pub preset: Option<Preset>,
    /// unfused, fused, thickness, densification, fused_thickness or height.
    pub channel: String,
    /// Image width and height in pixels.
    pub size: [u32; 2],
    /// Named view: iso, top, front or side; `camera` refines it.
    pub view: Option<String>,
    pub camera: CameraSpec,
    /// Inclusive layer range; all complete layers when absent.
    pub layers: Option<[u32; 2]>,
    /// XY crop `[x0, x1, y0, y1]` in world mm.
    pub crop_mm: Option<[f64; 4]>,
    /// The store's resolution level: "fit" (the finest within `gpu_memory_mb`), "auto"
    /// (also no finer than the image shows) or a level number (see [`lod`]).
    pub level: LevelChoice,
    /// Memory budget of the marched volume, MB (also capped by the adapter's largest
    /// buffer).
    pub gpu_memory_mb: u64,
    pub clip_plane: Option<ClipPlane>,
    /// Vertical exaggeration; 1 is true proportions.
    pub z_exaggeration: f64,
    /// Values mapped to the 16-bit texture's ends (um); [-200, 200] for heights.
    pub quant_range_um: Option<[f64; 2]>,
    pub transfer: TransferSpec,
    pub geometry: GeometrySpec,
    pub background: [f32; 3],
    /// Sampling step as a fraction of a voxel along the axis a ray crosses fastest (at most 0.5).
    pub step_fraction: f64,
    /// Empty-space skipping: "grid" (default), "bvh" or "off" (true/false also read).
    pub skipping: Skipping,
    /// Per-pixel jitter of the first sample, against wood-grain artefacts.
    pub jitter: bool,
    /// Draw title, colour bar, scale bar, axis triad and spread direction.
    pub annotate: bool,
    pub title: Option<String>,
    pub backend: Backend,
}

impl Default for RenderSpec {
    fn default() -> Self {
        RenderSpec {
            preset: None,
            channel: "unfused".into(),
            size: [1024, 768],
            view: None,
            camera: CameraSpec::default(),
            layers: None,
            crop_mm: None,
            level: LevelChoice::Fit,
            gpu_memory_mb: lod::DEFAULT_GPU_MEMORY_MB,
            clip_plane: None,
            z_exaggeration: 1.0,
            quant_range_um: None,
            transfer: TransferSpec::default(),
            geometry: GeometrySpec::default(),
            background: [0.97, 0.97, 0.98],
            step_fraction: 0.5,
            skipping: Skipping::Grid,
            jitter: true,
            annotate: true,
            title: None,
            backend: Backend::Auto,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The spec file cannot be read or parsed (line and column when known).
    #[error("{path}: {msg}")]
    Spec { path: String, msg: String },
    /// The spec asks for something impossible (unknown channel, empty range, ...).
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Gpu(#[from] GpuError),
    /// The image could not be written.
    #[error("{path}: {msg}")]
    Output { path: String, msg: String },
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

impl RenderSpec {
    /// Parses a spec file: its `preset` (if any) first, then its keys over it.
    pub fn from_toml(text: &str, path: &Path) -> Result<RenderSpec, RenderError> {
        let err = |msg: String| RenderError::Spec {
            path: path.display().to_string(),
            msg,
        };
        // path:line:col: message, the position in the user's own text.
        let toml_err = |e: toml::de::Error| RenderError::Spec {
            path: e
                .span()
                .map(|s| stereoct_ingest::manifest::line_col(text, s.start))
                .map_or(path.display().to_string(), |(l, c)| {
                    format!("{}:{l}:{c}", path.display())
                }),
            msg: e.message().to_string(),
        };
        let table: toml::Table = toml::from_str(text).map_err(toml_err)?;
        // Check every key and value against the user's text first, so an error points at
        // its line and column there (the merge below re-serialises the keys).
        toml::from_str::<RenderSpec>(text).map_err(toml_err)?;
        let preset = match table.get("preset") {
            Some(toml::Value::String(s)) => Some(Preset::parse(s).ok_or_else(|| {
                err(format!(
                    "unknown preset \"{s}\"; presets: raw, enhanced, geometry, overlay, thickness"
                ))
            })?),
            Some(_) => return Err(err("preset must be a string".into())),
            None => None,
        };
        let base = preset.map_or_else(RenderSpec::default, Preset::spec);
        let mut merged = toml::Table::try_from(&base).map_err(|e| err(e.to_string()))?;
        merge(&mut merged, table);
        let text2 = toml::to_string(&merged).map_err(|e| err(e.to_string()))?;
        toml::from_str::<RenderSpec>(&text2).map_err(|e| err(e.message().to_string()))
    }

    /// Refuses every value that cannot give a meaningful image: non-finite numbers, and
    /// sizes, angles and factors outside the ranges below. This is the one place render
    /// numbers are checked, whether they come from flags, a spec file or code; messages
    /// name the spec key and the flag that sets it.
    pub fn validate(&self) -> Result<(), RenderError> {
        let [w, h] = self.size;
        if !(16..=8192).contains(&w) || !(16..=8192).contains(&h) {
            return Err(RenderError::Usage(format!(
                "image size {w} x {h} (size, --size) must be 16-8192 a side"
            )));
        }
        if !(1..=1 << 20).contains(&self.gpu_memory_mb) {
            return Err(RenderError::Usage(format!(
                "gpu_memory_mb (--gpu-memory-mb) {} must be 1-1048576",
                self.gpu_memory_mb
            )));
        }
        let c = &self.camera;
        let t = &self.transfer;
        let g = &self.geometry;
        in_range(
            "camera.azimuth_deg (--azimuth)",
            c.azimuth_deg,
            -3600.0,
            3600.0,
        )?;
        in_range(
            "camera.elevation_deg (--elevation)",
            c.elevation_deg,
            -90.0,
            90.0,
        )?;
        in_range("camera.zoom (--zoom)", c.zoom, ZOOM_RANGE[0], ZOOM_RANGE[1])?;
        in_range("camera.fov_deg", c.fov_deg, 1.0, 170.0)?;
        if let Some(t) = c.target_mm {
            for (axis, v) in ["x", "y", "z"].iter().zip(t) {
                in_range(
                    &format!("camera.target_mm {axis} (--target-mm)"),
                    v,
                    -1e6,
                    1e6,
                )?;
            }
        }
        in_range(
            "z_exaggeration (--z-exaggeration)",
            self.z_exaggeration,
            Z_EXAGGERATION_RANGE[0],
            Z_EXAGGERATION_RANGE[1],
        )?;
        in_range("step_fraction", self.step_fraction, 0.01, 0.5)?;
        increasing("transfer.range_um (--range-um)", &t.range_um)?;
        if let Some(q) = &self.quant_range_um {
            increasing("quant_range_um", q)?;
        }
        if let Some([center, half]) = t.hidden_band_um {
            in_range("transfer.hidden_band_um centre", center, -1e6, 1e6)?;
            in_range(
                "transfer.hidden_band_um half width (--threshold-um)",
                half,
                0.0,
                1e6,
            )?;
        }
        in_range("transfer.opacity", t.opacity, 0.0, 1.0)?;
        in_range("transfer.opacity_ref_mm", t.opacity_ref_mm, 1e-3, 1e3)?;
        for p in t.points.iter().flatten() {
            in_range("transfer.points value_um", p.value_um, -1e6, 1e6)?;
            in_range("transfer.points opacity", p.opacity, 0.0, 1.0)?;
            for &v in &p.color {
                in_range("transfer.points color", f64::from(v), 0.0, 1.0)?;
            }
        }
        for &[v, f] in t.opacity_curve.iter().flatten() {
            in_range("transfer.opacity_curve value_um", v, -1e6, 1e6)?;
            in_range("transfer.opacity_curve factor", f, 0.0, 1e3)?;
        }
        in_range("geometry.opacity", g.opacity, 0.0, 1.0)?;
        for &v in g.color.iter().chain(&self.background) {
            in_range("geometry.color and background", f64::from(v), 0.0, 1.0)?;
        }
        if let Some([x0, x1, y0, y1]) = self.crop_mm {
            increasing("crop_mm x (--crop-mm)", &[x0, x1])?;
            increasing("crop_mm y (--crop-mm)", &[y0, y1])?;
        }
        if let Some(cp) = &self.clip_plane {
            for &v in &cp.normal {
                in_range("clip_plane.normal", v, -1e6, 1e6)?;
            }
            if cp.normal.iter().all(|&v| v == 0.0) {
                return Err(RenderError::Usage(
                    "clip_plane.normal must not be zero".into(),
                ));
            }
            in_range("clip_plane.offset_mm", cp.offset_mm, -1e6, 1e6)?;
        }
        if let Some([a, b]) = self.layers
            && a > b
        {
            return Err(RenderError::Usage(format!("empty layer range {a}..{b}")));
        }
        Ok(())
    }

    /// Whether the frame shows the geometry overlay and nothing of the channel's values
    /// (the `geometry` preset): the transfer function is fully transparent.
    pub fn shows_only_geometry(&self) -> bool {
        let t = &self.transfer;
        let clear = match &t.points {
            Some(points) => points.iter().all(|p| p.opacity == 0.0),
            None => t.opacity == 0.0,
        };
        self.geometry.overlay && clear
    }

    pub fn channel(&self) -> Result<Channel, RenderError> {
        match Channel::parse(&self.channel) {
            Some(c) if c != Channel::Geometry => Ok(c),
            _ => Err(RenderError::Usage(format!(
                "unknown channel \"{}\"; channels: unfused, fused, thickness, densification, fused_thickness, height",
                self.channel
            ))),
        }
    }
}

/// Zoom factors a render accepts: beyond them the build is a speck or one voxel fills the
/// frame.
pub const ZOOM_RANGE: [f64; 2] = [0.01, 100.0];
/// Vertical exaggerations a render accepts.
pub const Z_EXAGGERATION_RANGE: [f64; 2] = [0.01, 100.0];

/// `what` must be a finite number within `[lo, hi]`.
fn in_range(what: &str, v: f64, lo: f64, hi: f64) -> Result<(), RenderError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        return Ok(());
    }
    Err(RenderError::Usage(format!(
        "{what} must be a finite number within {lo}..{hi}, got {v}"
    )))
}

/// `[lo, hi]` must be finite with `lo < hi`.
fn increasing(what: &str, r: &[f64; 2]) -> Result<(), RenderError> {
    let [lo, hi] = *r;
    if lo.is_finite() && hi.is_finite() && lo < hi {
        return Ok(());
    }
    Err(RenderError::Usage(format!(
        "{what} must be finite with LO < HI, got {lo},{hi}"
    )))
}

/// One rendered frame.
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// Straight RGBA8, row-major, top row first.
    pub rgba: Vec<u8>,
    /// Which backend drew it: "gpu: <adapter> (<api>)" or "cpu reference".
    pub backend: String,
}

/// Converts the marchers' float output to 8-bit, rounding half away from zero like
/// `f32::round`, without its libm call per channel. The GPU's frames are converted by the
/// shader, in the same arithmetic.
pub fn to_rgba8(rgb: &[[f32; 3]]) -> Vec<u8> {
    let mut out = vec![255u8; rgb.len() * 4];
    out.par_chunks_mut(4 * 4096)
        .zip(rgb.par_chunks(4096))
        .for_each(|(o, p)| {
            for (px, c) in o.chunks_exact_mut(4).zip(p) {
                for k in 0..3 {
                    px[k] = to_u8(c[k]);
                }
            }
        });
    out
}

/// One channel of [`to_rgba8`]; the shader's `to_u8` repeats its arithmetic.
pub(crate) fn to_u8(c: f32) -> u8 {
    // NaN clamps to NaN and converts to 0, as `round() as u8` does.
    let x = c.clamp(0.0, 1.0) * 255.0;
    let whole = x as u32;
    // x - whole is exact here (x < 256), so the half is decided exactly.
    (whole + u32::from(x - whole as f32 >= 0.5)) as u8
}

/// A volume and its spec turned into what the marchers need, and what a frame says of
/// the volume.
pub struct Prepared {
    pub scene: Scene,
    pub packed: Packed,
    pub quant: Quantizer,
    pub extent: Extent,
}

/// Builds the scene for `volume` under `spec` (the spec's layers/crop are already applied).
pub fn prepare(volume: &Volume, spec: &RenderSpec, camera: CameraSpec) -> Prepared {
    let quant = quantizer(volume, spec);
    let packed = Packed::new(volume, quant);
    prepared(packed, volume.extent(), spec, camera)
}

fn prepared(packed: Packed, extent: Extent, spec: &RenderSpec, camera: CameraSpec) -> Prepared {
    let quant = packed.quant;
    let scene = scene_for(&extent, &packed, quant, spec, camera);
    Prepared {
        scene,
        packed,
        quant,
        extent,
    }
}

/// How `spec` quantises `volume`'s values to 16 bits.
pub fn quantizer(volume: &Volume, spec: &RenderSpec) -> Quantizer {
    quantizer_of(&volume.channel, || volume.finite_range(), spec)
}

/// How `spec` quantises values of `channel` whose finite range `range` gives.
fn quantizer_of(
    channel: &str,
    range: impl FnOnce() -> Option<(f32, f32)>,
    spec: &RenderSpec,
) -> Quantizer {
    match spec.quant_range_um {
        Some([lo, hi]) if hi > lo => Quantizer {
            lo_mm: lo / 1000.0,
            hi_mm: hi / 1000.0,
        },
        _ if channel == "height" => {
            let (lo, hi) = range().unwrap_or((0.0, 1.0));
            Quantizer {
                lo_mm: lo as f64,
                hi_mm: (hi as f64).max(lo as f64 + 1e-3),
            }
        }
        _ => Quantizer::HEIGHTS,
    }
}

/// The scene of `spec` over an already packed volume (several scenes can share one upload).
pub fn scene_for(
    extent: &Extent,
    packed: &Packed,
    quant: Quantizer,
    spec: &RenderSpec,
    camera: CameraSpec,
) -> Scene {
    let lut = spec.transfer.lut(&quant);
    let geo_sigma =
        crate::render::tf::sigma_from_opacity(spec.geometry.opacity, spec.transfer.opacity_ref_mm);
    Scene::build(
        packed,
        extent.box_min_mm,
        extent.voxel_mm,
        lut,
        &SceneSpec {
            width: spec.size[0],
            height: spec.size[1],
            camera,
            z_exaggeration: spec.z_exaggeration,
            mode: spec.transfer.mode,
            step_fraction: spec.step_fraction,
            skipping: spec.skipping,
            jitter: spec.jitter,
            geometry: (spec.geometry.overlay && packed.has_geometry())
                .then_some((spec.geometry.color, geo_sigma)),
            background: spec.background,
            clip_plane: spec.clip_plane.map(|c| (c.normal, c.offset_mm)),
        },
    )
}

/// The camera the spec asks for (named view, then its azimuth/elevation/zoom).
pub fn camera_of(spec: &RenderSpec) -> Result<CameraSpec, RenderError> {
    let mut cam = spec.camera;
    if let Some(v) = &spec.view {
        let named = CameraSpec::view(v).ok_or_else(|| {
            RenderError::Usage(format!(
                "unknown view \"{v}\"; views: iso, top, front, side"
            ))
        })?;
        cam.azimuth_deg = named.azimuth_deg;
        cam.elevation_deg = named.elevation_deg;
    }
    Ok(cam)
}

/// The backend a render will use, opened once (a GPU context can render many frames).
pub enum Marcher {
    Gpu(Box<GpuContext>),
    Cpu,
}

impl Marcher {
    /// Opens the backend; `auto` falls back to the CPU reference with a warning unless
    /// `STEREOCT_REQUIRE_GPU=1`, which makes a missing adapter an error.
    pub fn open(backend: Backend) -> Result<Marcher, RenderError> {
        let require = std::env::var("STEREOCT_REQUIRE_GPU").is_ok_and(|v| v == "1");
        match backend {
            Backend::Cpu => Ok(Marcher::Cpu),
            Backend::Gpu => Ok(Marcher::Gpu(Box::new(GpuContext::new()?))),
            Backend::Auto => match GpuContext::new() {
                Ok(g) => Ok(Marcher::Gpu(Box::new(g))),
                Err(e) if require => Err(e.into()),
                Err(e) => {
                    eprintln!("warning: {e}; rendering with the CPU reference");
                    Ok(Marcher::Cpu)
                }
            },
        }
    }

    /// Opens `backend` on a second thread while the volume of `spec` loads on this one (a
    /// GPU's start, mostly its driver's load, and a volume from the packed-volume cache
    /// take about 30 ms each on lavapipe). The load assumes the volume fits the adapter;
    /// where its limits choose another reading, the volume is loaded again for them. The
    /// volume is [`Marcher::within_limits`]'s for `spec`; pages' tiles go to `tiles`.
    pub fn open_loading(
        backend: Backend,
        store: &Store,
        spec: &RenderSpec,
        tiles: &TileCache,
    ) -> Result<(Marcher, Prepared), RenderError> {
        let (opened, loaded) = std::thread::scope(|scope| {
            let opening = scope.spawn(|| Marcher::open(backend));
            let loaded = load_cached(store, spec, None, tiles);
            let opened = opening
                .join()
                .unwrap_or_else(|p| std::panic::resume_unwind(p));
            (opened, loaded)
        });
        // A backend that cannot open is the first thing to report, as when it opens first.
        let marcher = opened?;
        let limited = marcher.within_limits(spec);
        if reading_for(store, spec)?.serves(&reading_for(store, &limited)?) {
            return Ok((marcher, loaded?));
        }
        let prepared = load_cached(store, &limited, None, tiles)?;
        Ok((marcher, prepared))
    }

    /// `spec` with its memory budget lowered to the adapter's largest buffer, so a volume
    /// over the GPU's limits is read at a coarser level instead of failing.
    pub fn within_limits<'s>(&self, spec: &'s RenderSpec) -> Cow<'s, RenderSpec> {
        let limit_mb = match self {
            Marcher::Gpu(g) => g.max_buffer_bytes() >> 20,
            Marcher::Cpu => u64::MAX,
        };
        if spec.gpu_memory_mb <= limit_mb {
            return Cow::Borrowed(spec);
        }
        let mut s = spec.clone();
        s.gpu_memory_mb = limit_mb.max(1);
        Cow::Owned(s)
    }

    pub fn describe(&self) -> String {
        match self {
            Marcher::Gpu(g) => format!("gpu: {} ({})", g.adapter_name, g.backend),
            Marcher::Cpu => "cpu reference".into(),
        }
    }

    pub fn march(&self, p: &Prepared) -> Result<Vec<[f32; 3]>, RenderError> {
        self.march_scene(&p.scene, &p.packed)
    }

    /// [`Marcher::march_scene`]'s frame as [`to_rgba8`] converts it (the frames' path; a GPU
    /// converts as it writes).
    pub fn march_rgba8(&self, scene: &Scene, packed: &Packed) -> Result<Vec<u8>, RenderError> {
        match self {
            Marcher::Gpu(g) => Ok(g.render_rgba8(scene, packed, &mut GpuStages::default())?),
            Marcher::Cpu => Ok(to_rgba8(&cpu::render(scene, packed))),
        }
    }

    /// Marches `scene` over `packed` (built for it, or for a scene of the same volume).
    pub fn march_scene(
        &self,
        scene: &Scene,
        packed: &Packed,
    ) -> Result<Vec<[f32; 3]>, RenderError> {
        match self {
            Marcher::Gpu(g) => Ok(g.render(scene, packed)?),
            Marcher::Cpu => Ok(cpu::render(scene, packed)),
        }
    }
}

fn channel_label(channel: &str) -> &str {
    match channel {
        "unfused" => "unfused surface Z",
        "fused" => "fused surface Z",
        "thickness" => "powder layer thickness T",
        "densification" => "densification D",
        "fused_thickness" => "fused layer thickness F",
        "height" => "build height H",
        other => other,
    }
}

/// Context a title and annotations need that the volume does not carry.
#[derive(Debug, Clone, Default)]
pub struct FrameInfo {
    pub build_name: String,
    /// Screen-independent spread direction of the top layer, e.g. ([1, 0], "+X").
    pub spread: Option<([f64; 2], String)>,
}

/// Build name and the top layer's spread direction, from the manifest the store keeps.
pub fn frame_info(store: &Store, last_layer: u32) -> FrameInfo {
    let manifest: Option<stereoct_ingest::Manifest> =
        serde_json::from_value(store.header().manifest.clone()).ok();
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

/// The title and subtitle of a frame of `volume` under `spec`.
pub fn frame_titles(volume: &Extent, spec: &RenderSpec, info: &FrameInfo) -> (String, String) {
    let tf = &spec.transfer;
    let mask_only = spec.shows_only_geometry();
    let last = volume.first_layer + volume.dims[2] as u32 - 1;
    let mode = match tf.mode {
        Mode::Composite => "",
        Mode::Mip => " · MIP",
        Mode::Minip => " · MinIP",
    };
    // What the frame shows: the mask alone says nothing about the channel's values.
    let shown = if mask_only {
        "as-built geometry (registered mask)"
    } else {
        channel_label(&volume.channel)
    };
    let title = spec.title.clone().unwrap_or_else(|| {
        let preset = spec
            .preset
            .map_or("custom".to_string(), |p| p.name().to_string());
        if info.build_name.is_empty() {
            format!("{shown} · {preset}")
        } else {
            format!("{} · {shown} · {preset}", info.build_name)
        }
    });
    let hidden = match tf.hidden_band_um {
        Some([c, w]) if !mask_only => format!(" · hidden {c:.0} +- {w:.0} um"),
        _ => String::new(),
    };
    // A coarse level is said, so a reviewer never takes its voxels for the measurement's.
    let level = match volume.levels {
        [0, 0] => String::new(),
        [a, b] if a == b => format!(" (level {a})"),
        [a, b] => format!(" (levels {a}-{b})"),
    };
    let subtitle = format!(
        "layers {}-{} · z x{} · {:.0} x {:.0} x {:.0} um voxels{level}{hidden}{mode}",
        volume.first_layer,
        last,
        spec.z_exaggeration,
        volume.voxel_mm[0] * 1000.0,
        volume.voxel_mm[1] * 1000.0,
        volume.voxel_mm[2] * 1000.0,
    );
    (title, subtitle)
}

/// Draws the annotations of `spec` onto a marched frame.
pub fn annotate_frame(frame: &mut Frame, spec: &RenderSpec, prepared: &Prepared, info: &FrameInfo) {
    if let Some(a) = annotation(spec, prepared, info) {
        draw_annotation(frame, &a);
    }
}

/// Draws an annotation computed by [`annotation`] (it needs nothing else, so a turntable
/// draws one frame's while the next marches).
pub fn draw_annotation(frame: &mut Frame, a: &Annotation) {
    let mut canvas = Canvas {
        width: frame.width,
        height: frame.height,
        rgba: &mut frame.rgba,
    };
    annotate::annotate(&mut canvas, a);
}

/// What `spec` annotates a frame of `prepared` with (None without annotations).
pub fn annotation(spec: &RenderSpec, prepared: &Prepared, info: &FrameInfo) -> Option<Annotation> {
    if !spec.annotate {
        return None;
    }
    let quant = prepared.quant;
    let tf = &spec.transfer;
    let mask_only = spec.shows_only_geometry();
    let colorbar = (!mask_only).then(|| {
        let [lo, hi] = tf.range_um;
        let colors = (0..256)
            .map(|k| {
                let v_um = lo + (hi - lo) * k as f64 / 255.0;
                let q = quant.quantize((v_um / 1000.0) as f32);
                let e = prepared.scene.lut[lut_index(q.max(1))];
                let alpha = 1.0 - (-(e[3] as f64) * tf.opacity_ref_mm).exp();
                [e[0], e[1], e[2], alpha as f32]
            })
            .collect();
        ColorBar {
            colors,
            lo_um: lo,
            hi_um: hi,
            label: format!("{} (um)", channel_label(&prepared.extent.channel)),
        }
    });
    let (title, subtitle) = frame_titles(&prepared.extent, spec, info);
    let axes = prepared.scene.framing.axes;
    let spread = info.spread.as_ref().and_then(|(d, label)| {
        let s = [
            d[0] as f32 * axes[0][0] + d[1] as f32 * axes[1][0],
            d[0] as f32 * axes[0][1] + d[1] as f32 * axes[1][1],
        ];
        let n = (s[0] * s[0] + s[1] * s[1]).sqrt();
        (n > 1e-3).then(|| ([s[0] / n, s[1] / n], format!("spread {label}")))
    });
    let bg = spec.background;
    Some(Annotation {
        title,
        subtitle,
        colorbar,
        scale_bar_mm_per_px: (spec.camera.projection
            == crate::render::scene::Projection::Orthographic)
            .then_some(prepared.scene.framing.mm_per_px),
        triad: Some(axes),
        spread,
        dark_background: (bg[0] + bg[1] + bg[2]) / 3.0 < 0.5,
    })
}

/// Renders `spec` from `store` with an open backend.
pub fn render_store(
    store: &Store,
    spec: &RenderSpec,
    marcher: &Marcher,
    info: &FrameInfo,
) -> Result<Frame, RenderError> {
    render_store_cached(store, spec, marcher, info, None)
}

/// [`render_store`], taking the volume from `cache` where it keeps it.
pub fn render_store_cached(
    store: &Store,
    spec: &RenderSpec,
    marcher: &Marcher,
    info: &FrameInfo,
    cache: Option<&mut VolumeCache>,
) -> Result<Frame, RenderError> {
    let spec = &*marcher.within_limits(spec);
    let prepared = load_cached(
        store,
        spec,
        cache,
        &TileCache::new(TileCache::DEFAULT_BUDGET),
    )?;
    finish(marcher, spec, &prepared, info)
}

/// Marches and annotates a prepared volume (a viewer keeps one resident and swaps its scene).
pub fn finish(
    marcher: &Marcher,
    spec: &RenderSpec,
    prepared: &Prepared,
    info: &FrameInfo,
) -> Result<Frame, RenderError> {
    Ok(march_frame(marcher, spec, prepared, info)?.into_frame())
}

/// A frame marched but not yet annotated: what needs the volume is
/// done, so a second thread can finish it while the next frame marches.
pub struct Marched {
    pub width: u32,
    pub height: u32,
    rgba: Vec<u8>,
    annotation: Option<Annotation>,
    backend: String,
}

impl Marched {
    /// Annotates the frame.
    pub fn into_frame(self) -> Frame {
        let mut frame = Frame {
            width: self.width,
            height: self.height,
            rgba: self.rgba,
            backend: self.backend,
        };
        if let Some(a) = &self.annotation {
            draw_annotation(&mut frame, a);
        }
        frame
    }
}

/// Marches `prepared` under `spec` and works out its annotation (see [`Marched`]).
pub fn march_frame(
    marcher: &Marcher,
    spec: &RenderSpec,
    prepared: &Prepared,
    info: &FrameInfo,
) -> Result<Marched, RenderError> {
    Ok(Marched {
        width: spec.size[0],
        height: spec.size[1],
        rgba: marcher.march_rgba8(&prepared.scene, &prepared.packed)?,
        annotation: annotation(spec, prepared, info),
        backend: marcher.describe(),
    })
}

/// Renders `n` frames of `spec` around the build (azimuth + 360 k / n), loading the volume
/// once (pages at mixed levels follow each view's footprint: a frame that asks for other
/// levels cuts its pages from the tiles the frames before it read), and hands each to
/// `each` as it is done. Frame k is converted, annotated and handed
/// over on a second thread while frame k + 1 marches; `each` sees the frames in order.
pub fn render_turntable(
    store: &Store,
    spec: &RenderSpec,
    marcher: &Marcher,
    info: &FrameInfo,
    n: u32,
    each: impl FnMut(u32, Frame) -> Result<(), RenderError> + Send,
) -> Result<(), RenderError> {
    let spec = &*marcher.within_limits(spec);
    let tiles = TileCache::new(TileCache::DEFAULT_BUDGET);
    let prepared = load_cached(store, spec, None, &tiles)?;
    turntable_of(store, spec, marcher, prepared, &tiles, info, n, each)
}

/// [`render_turntable`] from `prepared`, loaded for `spec` (already within `marcher`'s
/// limits) with its pages' tiles in `tiles`.
#[allow(clippy::too_many_arguments)]
pub fn turntable_of(
    store: &Store,
    spec: &RenderSpec,
    marcher: &Marcher,
    mut prepared: Prepared,
    tiles: &TileCache,
    info: &FrameInfo,
    n: u32,
    mut each: impl FnMut(u32, Frame) -> Result<(), RenderError> + Send,
) -> Result<(), RenderError> {
    let mut reading = reading_for(store, spec)?;
    // The named view is resolved once: each frame turns the camera it gives.
    let start = camera_of(spec)?;
    // One frame waits while one is finished: memory stays at about three frames.
    let (tx, rx) = std::sync::mpsc::sync_channel::<(u32, Marched)>(1);
    std::thread::scope(|scope| {
        let finisher = scope.spawn(move || -> Result<(), RenderError> {
            for (k, marched) in rx {
                each(k, marched.into_frame())?;
            }
            Ok(())
        });
        let marched = (|| {
            for k in 0..n {
                let mut s = spec.clone();
                s.view = None;
                s.camera = start;
                s.camera.azimuth_deg += 360.0 * k as f64 / n.max(1) as f64;
                let now = reading_for(store, &s)?;
                if reading.serves(&now) {
                    prepared.scene.set_camera(&s.camera);
                } else {
                    prepared = load_cached(store, &s, None, tiles)?;
                    reading = now;
                }
                let marched = march_frame(marcher, &s, &prepared, info)?;
                if tx.send((k, marched)).is_err() {
                    break; // the finisher stopped on an error, which it returns
                }
            }
            Ok(())
        })();
        drop(tx);
        let finished = finisher
            .join()
            .unwrap_or_else(|p| std::panic::resume_unwind(p));
        marched.and(finished)
    })
}

/// Loads the spec's volume from the store and prepares its scene.
pub fn load(store: &Store, spec: &RenderSpec) -> Result<Prepared, RenderError> {
    load_cached(
        store,
        spec,
        None,
        &TileCache::new(TileCache::DEFAULT_BUDGET),
    )
}

/// [`load`], taking a whole volume from `cache` where it keeps it and pages' tiles from
/// `tiles`.
pub fn load_cached(
    store: &Store,
    spec: &RenderSpec,
    cache: Option<&mut VolumeCache>,
    tiles: &TileCache,
) -> Result<Prepared, RenderError> {
    // A process with its own volume cache (a viewer, a watch, a report) keeps volumes in
    // memory; a one-shot render keeps them on disk for the next.
    let disk = if cache.is_none() {
        PackedCache::global()
    } else {
        None
    };
    load_with(store, spec, cache, tiles, disk)
}

/// [`load_cached`], with `disk` as the packed-volume cache of whole-volume reads.
pub fn load_with(
    store: &Store,
    spec: &RenderSpec,
    cache: Option<&mut VolumeCache>,
    tiles: &TileCache,
    disk: Option<&PackedCache>,
) -> Result<Prepared, RenderError> {
    let reading = reading_for(store, spec)?;
    let key_of = |s: &Store, level| -> Result<Option<String>, RenderError> {
        Ok(PackedCache::key(s, spec, layer_range(s, spec)?, level))
    };
    let disk = match (&reading, disk) {
        (Reading::Whole(level), Some(d)) => key_of(store, *level)?.map(|k| (d, k, *level)),
        _ => None,
    };
    if let Some((packed, extent)) = disk.as_ref().and_then(|(d, key, _)| d.get(key)) {
        return Ok(prepared(packed, extent, spec, camera_of(spec)?));
    }
    let loaded = read_volume(store, spec, &reading, cache, tiles)?;
    let (packed, extent) = pack(&loaded, spec);
    if let Some((d, key, level)) = &disk {
        // Kept only if no layer changed while it was read: then it is what the records
        // it is keyed by describe.
        let now = Store::open(store.path()).ok().map(|s| key_of(&s, *level));
        if let Some(Ok(Some(now))) = now
            && now == *key
        {
            d.put(key, &packed, &extent);
        }
    }
    Ok(prepared(packed, extent, spec, camera_of(spec)?))
}

/// The pages of `plan` read from the store through `tiles` and prepared under `spec`.
pub fn prepare_pages(
    store: &Store,
    spec: &RenderSpec,
    plan: &pages::PagePlan,
    tiles: &TileCache,
) -> Result<Prepared, RenderError> {
    let loaded = Loaded::Pages(pages::read(
        store,
        spec.channel()?,
        plan,
        spec.geometry.overlay,
        tiles,
    )?);
    let (packed, extent) = pack(&loaded, spec);
    Ok(prepared(packed, extent, spec, camera_of(spec)?))
}

/// A volume as read from the store, before quantisation.
pub enum Loaded<'c> {
    Whole(Cow<'c, Volume>),
    Pages(pages::Pages),
}

/// Reads what `reading` says of the spec's channel, layers and crop.
pub fn read_volume<'c>(
    store: &Store,
    spec: &RenderSpec,
    reading: &Reading,
    cache: Option<&'c mut VolumeCache>,
    tiles: &TileCache,
) -> Result<Loaded<'c>, RenderError> {
    Ok(match reading {
        Reading::Whole(level) => Loaded::Whole(load_volume_at(store, spec, cache, *level)?),
        Reading::Pages(plan) => Loaded::Pages(pages::read(
            store,
            spec.channel()?,
            plan,
            spec.geometry.overlay,
            tiles,
        )?),
    })
}

/// A read volume quantised as `spec` says, in the marchers' layout, and its extent.
pub fn pack(loaded: &Loaded, spec: &RenderSpec) -> (Packed, Extent) {
    match loaded {
        Loaded::Whole(v) => (Packed::new(v, quantizer(v, spec)), v.extent()),
        Loaded::Pages(p) => {
            let quant = quantizer_of(&p.extent.channel, || volume::finite_range(&p.pool), spec);
            let packed = Packed::paged(p.dims, &p.pool, &p.geometry, p.table.clone(), quant);
            (packed, p.extent.clone())
        }
    }
}

/// The spec's volume at `level`, from `cache` when the spec asks for the whole store at
/// level 0 and it keeps it.
fn load_volume_at<'c>(
    store: &Store,
    spec: &RenderSpec,
    cache: Option<&'c mut VolumeCache>,
    level: usize,
) -> Result<Cow<'c, Volume>, RenderError> {
    let channel = spec.channel()?;
    let (a, b) = layer_range(store, spec)?;
    let with_geometry = spec.geometry.overlay;
    if let Some(cache) = cache
        && level == 0
        && spec.crop_mm.is_none()
        && store.layers().first() == Some(&a)
        && store.layers().last() == Some(&b)
        && let Some(v) = cache.get(store, channel, (a, b), with_geometry)?
    {
        return Ok(Cow::Borrowed(v));
    }
    let volume = Volume::from_store(store, channel, (a, b), spec.crop_mm, with_geometry, level)?;
    if let (Some(crop), true) = (spec.crop_mm, volume.dims[0] == 0 || volume.dims[1] == 0) {
        let grid = store.header().grid;
        return Err(RenderError::Usage(volume::empty_crop(&grid, crop)));
    }
    Ok(Cow::Owned(volume))
}

/// How a render of `spec` reads `store`: one level whole or pages at mixed levels (see
/// [`lod`]).
pub fn reading_for(store: &Store, spec: &RenderSpec) -> Result<Reading, RenderError> {
    spec.validate()?;
    let (a, b) = layer_range(store, spec)?;
    let grid = store.header().grid;
    if let Some(crop) = spec.crop_mm {
        let [i0, i1, j0, j1] = volume::crop_nodes(&grid, Some(crop));
        if i1 <= i0 || j1 <= j0 {
            return Err(RenderError::Usage(volume::empty_crop(&grid, crop)));
        }
    }
    lod::choose(
        store,
        &lod::Request {
            choice: spec.level,
            layers: (a, b),
            crop_mm: spec.crop_mm,
            geometry: spec.geometry.overlay,
            budget: spec.gpu_memory_mb << 20,
            camera: &camera_of(spec)?,
            size: spec.size,
            z_exaggeration: spec.z_exaggeration,
        },
    )
}

/// The spec's layers (all complete layers without a range), each checked to be in the store.
fn layer_range(store: &Store, spec: &RenderSpec) -> Result<(u32, u32), RenderError> {
    let layers = store.layers();
    let (first, last) = match (layers.first(), layers.last()) {
        (Some(&a), Some(&b)) => (a, b),
        _ => {
            return Err(RenderError::Usage(format!(
                "{} has no complete layers",
                store.path().display()
            )));
        }
    };
    let (a, b) = match spec.layers {
        Some([a, b]) => (a, b),
        None => (first, last),
    };
    if let Some(missing) = (a..=b).find(|l| !layers.contains(l)) {
        return Err(RenderError::Usage(format!(
            "layer {missing} is not in the store (it has {first}..{last}{})",
            if layers.len() as u32 == last - first + 1 {
                ""
            } else {
                " with gaps"
            }
        )));
    }
    Ok((a, b))
}

/// Writes a frame as PNG via a temporary name, so a failed write leaves no partial file.
pub fn save_png(frame: &Frame, path: &Path) -> Result<(), RenderError> {
    let out_err = |msg: String| RenderError::Output {
        path: path.display().to_string(),
        msg,
    };
    crate::figures::png::write_rgba(path, frame.width, frame.height, &frame.rgba).map_err(out_err)
}

#[cfg(test)]
mod tests {
    /// The 8-bit conversion rounds as `f32::round` does, at every half step, at the ends
    /// and for values a marcher should never give (NaN, negative, above 1).
    #[test]
    fn to_rgba8_rounds_like_round() {
        let mut values: Vec<f32> = (0..=2 * 255 * 8)
            .map(|k| k as f32 / (2.0 * 255.0 * 8.0))
            .collect();
        for k in 0..=255 {
            let half = (k as f32 + 0.5) / 255.0;
            values.extend([
                half,
                f32::from_bits(half.to_bits() - 1),
                f32::from_bits(half.to_bits() + 1),
            ]);
        }
        values.extend([
            f32::NAN,
            -0.3,
            -0.0,
            1.0,
            1.7,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ]);
        let rgb: Vec<[f32; 3]> = values.iter().map(|&v| [v, 1.0 - v, v * 0.5]).collect();
        let got = super::to_rgba8(&rgb);
        for (p, px) in rgb.iter().zip(got.chunks_exact(4)) {
            for k in 0..3 {
                let want = (p[k].clamp(0.0, 1.0) * 255.0).round() as u8;
                assert_eq!(px[k], want, "{}", p[k]);
            }
            assert_eq!(px[3], 255);
        }
    }

    use super::*;

    /// A scene turned and resized in place is the scene built for that camera and size.
    #[test]
    fn set_view_equals_a_scene_built_for_the_view() {
        let dims = [20usize, 16, 6];
        let n = dims.iter().product::<usize>();
        let volume = Volume {
            dims,
            voxel_mm: [0.24, 0.24, 0.06],
            box_min_mm: [1.0, 2.0, 0.0],
            values: (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 500.0)
                .collect(),
            geometry: (0..n).map(|i| u8::from(i % 7 == 0)).collect(),
            first_layer: 1,
            channel: "unfused".into(),
            level: 0,
        };
        let spec = |size: [u32; 2]| RenderSpec {
            size,
            ..Preset::Enhanced.spec()
        };
        let a = CameraSpec {
            azimuth_deg: 20.0,
            ..CameraSpec::default()
        };
        let b = CameraSpec {
            azimuth_deg: -75.0,
            elevation_deg: 50.0,
            zoom: 2.5,
            target_mm: Some([3.0, 4.0, 0.2]),
            ..CameraSpec::default()
        };
        let mut turned = prepare(&volume, &spec([64, 48]), a).scene;
        turned.set_view(&b, 100, 80);
        let built = prepare(&volume, &spec([100, 80]), b).scene;
        assert_eq!(
            bytemuck::bytes_of(&turned.params),
            bytemuck::bytes_of(&built.params)
        );
        assert_eq!(turned.framing, built.framing);
        assert_eq!(turned.cells, built.cells);
    }

    fn usage_of(spec: &RenderSpec) -> String {
        match spec.validate() {
            Err(RenderError::Usage(m)) => m,
            other => panic!("expected a usage error, got {other:?}"),
        }
    }

    #[test]
    fn non_finite_and_absurd_numbers_are_refused() {
        let ok = Preset::Enhanced.spec();
        ok.validate().unwrap();
        let with = |f: &dyn Fn(&mut RenderSpec)| {
            let mut s = ok.clone();
            f(&mut s);
            s
        };
        for (spec, needle) in [
            (with(&|s| s.camera.azimuth_deg = f64::NAN), "--azimuth"),
            (with(&|s| s.camera.azimuth_deg = f64::INFINITY), "--azimuth"),
            (with(&|s| s.camera.elevation_deg = f64::NAN), "--elevation"),
            (with(&|s| s.camera.elevation_deg = 90.001), "--elevation"),
            (with(&|s| s.camera.zoom = f64::NAN), "--zoom"),
            (with(&|s| s.camera.zoom = 0.0), "--zoom"),
            (with(&|s| s.camera.zoom = 100.01), "--zoom"),
            (
                with(&|s| s.camera.target_mm = Some([0.0, f64::NAN, 0.0])),
                "--target-mm",
            ),
            (with(&|s| s.z_exaggeration = 1e30), "--z-exaggeration"),
            (with(&|s| s.z_exaggeration = f64::NAN), "--z-exaggeration"),
            (with(&|s| s.z_exaggeration = 0.0), "--z-exaggeration"),
            (
                with(&|s| s.transfer.range_um = [0.0, f64::NAN]),
                "--range-um",
            ),
            (
                with(&|s| s.transfer.hidden_band_um = Some([0.0, -1.0])),
                "--threshold-um",
            ),
            (
                with(&|s| s.crop_mm = Some([0.0, f64::INFINITY, 0.0, 1.0])),
                "--crop-mm",
            ),
            (with(&|s| s.size = [0, 0]), "16-8192"),
            (with(&|s| s.step_fraction = 0.0), "step_fraction"),
        ] {
            let m = usage_of(&spec);
            assert!(m.contains(needle), "{needle}: {m}");
        }
        // The ends of each range are fine.
        for spec in [
            with(&|s| s.camera.elevation_deg = 90.0),
            with(&|s| s.camera.elevation_deg = -90.0),
            with(&|s| s.camera.zoom = 100.0),
            with(&|s| s.z_exaggeration = 100.0),
            with(&|s| s.camera.azimuth_deg = -3600.0),
        ] {
            spec.validate().unwrap();
        }
    }

    #[test]
    fn a_coarse_level_is_named_in_the_subtitle() {
        let mut volume = Volume {
            dims: [4, 3, 2],
            voxel_mm: [0.96, 0.96, 0.06],
            box_min_mm: [0.0; 3],
            values: vec![0.0; 24],
            geometry: Vec::new(),
            first_layer: 1,
            channel: "thickness".into(),
            level: 2,
        };
        let info = FrameInfo::default();
        let spec = Preset::Thickness.spec();
        let (_, sub) = frame_titles(&volume.extent(), &spec, &info);
        assert!(sub.contains("960 x 960 x 60 um voxels (level 2)"), "{sub}");
        volume.level = 0;
        let (_, sub) = frame_titles(&volume.extent(), &spec, &info);
        assert!(!sub.contains("level"), "{sub}");
        // Pages at mixed levels name both ends.
        let mut mixed = volume.extent();
        mixed.levels = [1, 3];
        let (_, sub) = frame_titles(&mixed, &spec, &info);
        assert!(sub.contains("um voxels (levels 1-3)"), "{sub}");
    }

    #[test]
    fn the_geometry_preset_is_titled_by_what_it_shows() {
        let volume = Volume {
            dims: [4, 3, 12],
            voxel_mm: [0.24, 0.24, 0.06],
            box_min_mm: [0.0; 3],
            values: vec![0.0; 4 * 3 * 12],
            geometry: vec![0; 4 * 3 * 12],
            first_layer: 1,
            channel: "fused".into(),
            level: 0,
        };
        let info = FrameInfo {
            build_name: "b".into(),
            spread: None,
        };
        let spec = Preset::Geometry.spec();
        assert!(spec.shows_only_geometry());
        let (title, sub) = frame_titles(&volume.extent(), &spec, &info);
        assert_eq!(title, "b · as-built geometry (registered mask) · geometry");
        assert!(!title.contains("fused surface"), "{title}");
        assert!(!sub.contains("hidden"), "{sub}");
        assert!(sub.starts_with("layers 1-12 · "), "{sub}");
        // The overlay shows the channel's values over the mask: named by the channel.
        let spec = Preset::Overlay.spec();
        assert!(!spec.shows_only_geometry());
        let (title, sub) = frame_titles(&volume.extent(), &spec, &info);
        assert_eq!(title, "b · fused surface Z · overlay");
        assert!(sub.contains("hidden 0 +- 30 um"), "{sub}");
    }
}
