//! A deterministic synthetic build: the files a real machine's stereo system exports
//! (Vic-3D point-cloud CSVs, left-camera images, `build.toml`) with the truth beside them.
//!
//! The world is a 48 um raster (one camera pixel) per layer. Each surface is the bilinear
//! interpolant of that raster; it carries every phenomenon the stereo system resolves.
//! Particle-scale roughness below the correlation's resolution enters the point clouds as
//! measurement noise only, so `truth/` is what an ideal stereo system would report.

use std::f64::consts::{FRAC_1_SQRT_2, PI};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;

use crate::error::{IngestError, Result};
use crate::formats::tiffio;
use crate::manifest::{
    Axis, Calibration, Files, MANIFEST_VERSION, Manifest, Region, Sign, Spread, SpreadRule,
};
use crate::{Grid, Map2};

pub mod stereo;

/// Camera pixel pitch on the platform (mm): 48 um/px with 35 mm lenses at ~600 mm.
pub const PIXEL_MM: f64 = 0.048;
/// DIC control points every 5 px, 55 px subsets (so points start 27 px from the edge).
pub const STEP_PX: usize = 5;
pub const SUBSET_PX: usize = 55;
/// The world raster's margin beyond the region; a whole number of pixels and of 5-px steps
/// away from the grid so grid nodes fall on raster nodes.
const RASTER_MARGIN_PX: usize = 62;
/// How far the camera image reaches past the region on each side (mm).
const IMAGE_MARGIN_MM: f64 = 2.5;
/// Parallax: a point `Z` mm high is seen this many mm further along X (cameras ~27 deg off
/// vertical) and slightly along Y (a small yaw).
const PARALLAX_X: f64 = 0.51;
const PARALLAX_Y: f64 = 0.04;
/// Standard deviation of the stereo measurement noise on Z (mm).
const NOISE_Z_MM: f64 = 0.0025;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// 316L, 60 um layers: prismatic extrusions, a cylinder and a fine-feature comb.
    Extrusion,
    /// Inconel 718, 30 um layers: a hub with twisted blades and the same comb.
    Turbine,
}

/// How much of the platform the cameras measure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Platform {
    /// 102 x 76 mm on a 240 um grid (425 x 316 nodes): the sample build.
    Sample,
    /// The whole 203 x 135 mm platform on a 144 um grid (1410 x 938 nodes), as the
    /// dissertation's turbine build; the parts stay in one corner of it.
    Full,
    /// `nodes` (x, y) on a `grid_um` grid from the origin (see [`Platform::custom`]).
    Custom { nodes: [usize; 2], grid_um: f64 },
}

impl Platform {
    /// A region of about `size_mm` (x, y) on a `grid_um` grid: the nearest whole number of
    /// nodes. The grid is a multiple of the synthetic cameras' 48 um pixel (so each node
    /// sits on a pixel), and the region holds the parts (at least 102 x 76 mm).
    pub fn custom(size_mm: [f64; 2], grid_um: f64) -> Result<Platform, String> {
        let pixel_um = PIXEL_MM * 1000.0;
        let steps = grid_um / pixel_um;
        if !(1.0..=40.0).contains(&steps) || (steps - steps.round()).abs() > 1e-9 {
            return Err(format!(
                "a grid of {grid_um} um: synth's grids are multiples of its cameras' {pixel_um:.0} um pixel, from {pixel_um:.0} to {:.0} um",
                40.0 * pixel_um
            ));
        }
        let [w, h] = size_mm;
        if !(w >= 102.0 && h >= 76.0 && w <= 2000.0 && h <= 2000.0) {
            return Err(format!(
                "a region of {w} x {h} mm: it holds the build's parts, 102 x 76 mm, and is at most 2000 mm a side"
            ));
        }
        let n = |len: f64| (len / (grid_um / 1000.0)).round() as usize;
        Ok(Platform::Custom {
            nodes: [n(w), n(h)],
            grid_um,
        })
    }

    /// The measured region, [x0, x1, y0, y1] in mm.
    pub fn region(self) -> [f64; 4] {
        match self {
            Platform::Sample => [0.0, 102.0, 0.0, 76.0],
            // 1410 x 938 nodes of 144 um.
            Platform::Full => [0.0, 203.04, 0.0, 135.072],
            Platform::Custom { nodes, grid_um } => {
                let g = grid_um / 1000.0;
                [0.0, nodes[0] as f64 * g, 0.0, nodes[1] as f64 * g]
            }
        }
    }

    pub fn grid_spacing_um(self) -> f64 {
        match self {
            Platform::Sample => 240.0,
            Platform::Full => 144.0,
            Platform::Custom { grid_um, .. } => grid_um,
        }
    }
}

/// How the synthetic surfaces are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SurfaceFormat {
    /// Vic-3D point-cloud CSVs (what a real system exports).
    Csv,
    /// Float32 height maps already on the grid (smaller; for long builds and benchmarks).
    Tiff,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SynthParams {
    pub layers: u32,
    pub seed: u64,
    pub preset: Preset,
    /// Fraction of control points left uncorrelated (sigma = -1), scattered and clustered.
    pub hole_fraction: f64,
    pub surfaces: SurfaceFormat,
    /// Write the left-camera images (and name them in the manifest).
    pub images: bool,
    pub platform: Platform,
}

impl Default for SynthParams {
    fn default() -> Self {
        SynthParams {
            layers: 20,
            seed: 1,
            preset: Preset::Extrusion,
            hole_fraction: 0.01,
            surfaces: SurfaceFormat::Csv,
            images: true,
            platform: Platform::Sample,
        }
    }
}

/// The CSV header synth writes: deliberately not alphabetical, so readers must go by name.
pub const CSV_HEADER: &str = "\"Z\",\"x\",\"Y\",\"sigma\",\"X\",\"y\"";

// ---------------------------------------------------------------------------------------
// Deterministic noise: every value is a hash of (seed, purpose, coordinates), so layers and
// rows can be computed in any order on any number of threads with identical results.

fn mix(mut z: u64) -> u64 {
    // splitmix64 finaliser
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn hash(parts: &[u64]) -> u64 {
    parts.iter().fold(0x9e37_79b9_7f4a_7c15, |h, &p| {
        mix(h ^ p.wrapping_add(0x9e37_79b9))
    })
}

/// Uniform in [0, 1).
fn unit(parts: &[u64]) -> f64 {
    (hash(parts) >> 11) as f64 / (1u64 << 53) as f64
}

/// Standard normal (Box-Muller on two hashes).
fn normal(parts: &[u64]) -> f64 {
    let h = hash(parts);
    let u1 = ((h >> 11) as f64 + 1.0) / ((1u64 << 53) as f64 + 1.0);
    let u2 = unit(&[h, 0x5151]);
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

/// Smooth value noise in [-1, 1] with cells of `cell_mm`.
fn value_noise(key: u64, x: f64, y: f64, cell_mm: f64) -> f64 {
    let (gx, gy) = (x / cell_mm, y / cell_mm);
    let (ix, iy) = (gx.floor(), gy.floor());
    let (fx, fy) = (gx - ix, gy - iy);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let at = |dx: i64, dy: i64| {
        2.0 * unit(&[key, (ix as i64 + dx) as u64, (iy as i64 + dy) as u64]) - 1.0
    };
    let a = at(0, 0) + (at(1, 0) - at(0, 0)) * sx;
    let b = at(0, 1) + (at(1, 1) - at(0, 1)) * sx;
    a + (b - a) * sy
}

/// [`value_noise`] with its lattice hashed once over the world's extent (the hot loops
/// sample millions of points a layer); identical values, much cheaper to evaluate.
struct Lattice {
    key: u64,
    cell_mm: f64,
    i0: i64,
    j0: i64,
    nx: usize,
    ny: usize,
    vals: Vec<f64>,
}

impl Lattice {
    fn new(key: u64, cell_mm: f64, extent: [f64; 4]) -> Lattice {
        let i0 = (extent[0] / cell_mm).floor() as i64 - 1;
        let j0 = (extent[2] / cell_mm).floor() as i64 - 1;
        let nx = ((extent[1] / cell_mm).ceil() as i64 - i0 + 3) as usize;
        let ny = ((extent[3] / cell_mm).ceil() as i64 - j0 + 3) as usize;
        let mut vals = Vec::with_capacity(nx * ny);
        for j in 0..ny as i64 {
            for i in 0..nx as i64 {
                vals.push(2.0 * unit(&[key, (i0 + i) as u64, (j0 + j) as u64]) - 1.0);
            }
        }
        Lattice {
            key,
            cell_mm,
            i0,
            j0,
            nx,
            ny,
            vals,
        }
    }

    fn at(&self, x: f64, y: f64) -> f64 {
        let (gx, gy) = (x / self.cell_mm, y / self.cell_mm);
        let (fi, fj) = (gx.floor(), gy.floor());
        let (i, j) = (fi as i64 - self.i0, fj as i64 - self.j0);
        if i < 0 || j < 0 || i as usize + 1 >= self.nx || j as usize + 1 >= self.ny {
            return value_noise(self.key, x, y, self.cell_mm);
        }
        let (i, j) = (i as usize, j as usize);
        let s = |t: f64| t * t * (3.0 - 2.0 * t);
        let (sx, sy) = (s(gx - fi), s(gy - fj));
        let v = |di: usize, dj: usize| self.vals[(j + dj) * self.nx + i + di];
        let a = v(0, 0) + (v(1, 0) - v(0, 0)) * sx;
        let b = v(0, 1) + (v(1, 1) - v(0, 1)) * sx;
        a + (b - a) * sy
    }
}

// ---------------------------------------------------------------------------------------
// Part geometry as signed-distance primitives (mm).

#[derive(Debug, Clone, Copy, Serialize)]
#[serde(tag = "shape", rename_all = "lowercase")]
pub enum Primitive {
    /// Rectangle centred at (cx, cy), half sizes (hx, hy), rotated by `angle_deg`.
    Rect {
        cx: f64,
        cy: f64,
        hx: f64,
        hy: f64,
        angle_deg: f64,
    },
    Circle {
        cx: f64,
        cy: f64,
        r: f64,
    },
}

impl Primitive {
    /// Signed distance, negative inside.
    fn sdf(&self, x: f64, y: f64) -> f64 {
        match *self {
            Primitive::Rect {
                cx,
                cy,
                hx,
                hy,
                angle_deg,
            } => {
                let (s, c) = angle_deg.to_radians().sin_cos();
                let (dx, dy) = (x - cx, y - cy);
                let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
                let (qx, qy) = (lx.abs() - hx, ly.abs() - hy);
                let outside = (qx.max(0.0).powi(2) + qy.max(0.0).powi(2)).sqrt();
                outside + qx.max(qy).min(0.0)
            }
            Primitive::Circle { cx, cy, r } => ((x - cx).powi(2) + (y - cy).powi(2)).sqrt() - r,
        }
    }

    /// Largest inside distance (the inradius): densification is parabolic in depth / this.
    fn inradius(&self) -> f64 {
        match *self {
            Primitive::Rect { hx, hy, .. } => hx.min(hy),
            Primitive::Circle { r, .. } => r,
        }
    }

    /// Bounding box [x0, x1, y0, y1].
    fn bounds(&self) -> [f64; 4] {
        match *self {
            Primitive::Rect { cx, cy, hx, hy, .. } => {
                let r = (hx * hx + hy * hy).sqrt();
                [cx - r, cx + r, cy - r, cy + r]
            }
            Primitive::Circle { cx, cy, r } => [cx - r, cx + r, cy - r, cy + r],
        }
    }
}

fn rect(x0: f64, x1: f64, y0: f64, y1: f64) -> Primitive {
    Primitive::Rect {
        cx: 0.5 * (x0 + x1),
        cy: 0.5 * (y0 + y1),
        hx: 0.5 * (x1 - x0),
        hy: 0.5 * (y1 - y0),
        angle_deg: 0.0,
    }
}

/// Widths of the fine-feature walls (mm): 10, 5, 2 and 1 grid spacings.
pub const FINE_WIDTHS_MM: [f64; 4] = [2.4, 1.2, 0.48, 0.24];

fn fine_comb() -> Vec<Primitive> {
    let mut x = 58.0;
    FINE_WIDTHS_MM
        .iter()
        .map(|&w| {
            let p = rect(x, x + w, 46.0, 62.0);
            x += w + 3.0;
            p
        })
        .collect()
}

/// The parts present in one layer.
fn parts(preset: Preset, layer: u32) -> Vec<Primitive> {
    let mut v = match preset {
        Preset::Extrusion => vec![
            rect(12.0, 42.0, 10.0, 26.0),
            // an L-shaped extrusion
            rect(50.0, 66.0, 10.0, 16.0),
            rect(50.0, 56.0, 16.0, 32.0),
            Primitive::Circle {
                cx: 82.0,
                cy: 22.0,
                r: 7.0,
            },
            rect(14.0, 34.0, 48.0, 60.0),
        ],
        Preset::Turbine => {
            let (cx, cy) = (30.0, 36.0);
            let mut v = vec![Primitive::Circle { cx, cy, r: 7.0 }];
            let twist = 0.6 * layer as f64;
            for k in 0..10 {
                let a = 36.0 * k as f64 + twist;
                let (s, c) = a.to_radians().sin_cos();
                let mid = 14.5;
                v.push(Primitive::Rect {
                    cx: cx + c * mid,
                    cy: cy + s * mid,
                    hx: 8.5,
                    hy: 0.9,
                    angle_deg: a,
                });
            }
            v
        }
    };
    v.extend(fine_comb());
    v
}

// ---------------------------------------------------------------------------------------
// The planted anomalies, also written to truth/anomalies.json.

#[derive(Debug, Clone, Serialize)]
pub struct Streak {
    pub y_mm: f64,
    pub width_mm: f64,
    /// Amplitude on the first and last layer (um); positive = ridge, negative = groove.
    pub amplitude_first_um: f64,
    pub amplitude_last_um: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Gouge {
    pub y_mm: f64,
    pub width_mm: f64,
    pub depth_um: f64,
    pub first_layer: u32,
    pub last_layer: u32,
}

#[derive(Debug, Clone, Serialize)]
pub struct Lifting {
    /// The lifted corner of a part.
    pub corner_mm: [f64; 2],
    /// Unit vectors along the two part edges that meet at the corner, into the part.
    pub edges: [[f64; 2]; 2],
    pub length_mm: f64,
    pub width_mm: f64,
    pub first_layer: u32,
    pub height_um: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Pocket {
    pub layer: u32,
    pub center_mm: [f64; 2],
    pub radius_mm: [f64; 2],
    pub depth_um: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Band {
    /// Box the depression covers before its smooth falloff: [x0, x1, y0, y1] mm.
    pub box_mm: [f64; 4],
    pub falloff_mm: f64,
    pub depth_um: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Mound {
    pub height_um: f64,
    pub decay_mm: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Anomalies {
    pub streaks: Vec<Streak>,
    pub gouge: Gouge,
    pub lifting: Lifting,
    pub pockets: Vec<Pocket>,
    pub band: Band,
    pub mounds: Mound,
}

/// Per-row parts of the powder surface: (y-only terms in mm, band window in y, undulation
/// (amp cos b, amp sin b) per wave).
type RowTerms = (f64, f64, [(f64, f64); 3]);

struct World {
    params: SynthParams,
    region: [f64; 4],
    anomalies: Anomalies,
    /// Slowly drifting undulation: (kx, ky, amplitude mm, phase).
    waves: Vec<(f64, f64, f64, f64)>,
}

impl World {
    fn new(params: &SynthParams) -> World {
        let s = params.seed;
        let n = params.layers.max(1);
        let region = params.platform.region();
        let streaks = (0..5)
            .map(|k| {
                let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
                let amp = 15.0 + 15.0 * unit(&[s, 11, k]);
                Streak {
                    y_mm: 4.0 + 68.0 * (k as f64 + 0.2 + 0.6 * unit(&[s, 12, k])) / 5.0,
                    width_mm: 0.25 + 0.25 * unit(&[s, 13, k]),
                    amplitude_first_um: sign * amp * 0.25,
                    amplitude_last_um: sign * amp,
                }
            })
            .collect();
        let g0 = (n / 2).max(2).min(n);
        let gouge = Gouge {
            y_mm: match params.preset {
                Preset::Extrusion => 18.0 + 4.0 * unit(&[s, 21]),
                Preset::Turbine => 36.0 + 6.0 * unit(&[s, 21]),
            },
            width_mm: 0.35,
            depth_um: 50.0,
            first_layer: g0,
            last_layer: (g0 + 3).min(n),
        };
        let lifting = match params.preset {
            Preset::Extrusion => Lifting {
                corner_mm: [42.0, 26.0],
                edges: [[-1.0, 0.0], [0.0, -1.0]],
                length_mm: 7.0,
                width_mm: 0.5,
                first_layer: (n * 3 / 10).max(2).min(n),
                height_um: 220.0,
            },
            Preset::Turbine => Lifting {
                corner_mm: [82.0 - 7.0 * FRAC_1_SQRT_2, 22.0 + 7.0 * FRAC_1_SQRT_2],
                edges: [
                    [FRAC_1_SQRT_2, -FRAC_1_SQRT_2],
                    [FRAC_1_SQRT_2, -FRAC_1_SQRT_2],
                ],
                length_mm: 4.0,
                width_mm: 0.5,
                first_layer: (n * 3 / 10).max(2).min(n),
                height_um: 220.0,
            },
        };
        let pocket_count = 2 + n / 10;
        let anchor_parts = parts(params.preset, 1);
        let pockets = (0..pocket_count as u64)
            .map(|k| {
                let layer = 2 + (unit(&[s, 31, k]) * (n.saturating_sub(1)) as f64) as u32;
                // Near an edge perpendicular to the spread: just past a part's x extent.
                let p = anchor_parts[(k as usize) % 2];
                let [x0, x1, y0, y1] = p.bounds();
                let after = unit(&[s, 32, k]) < 0.5;
                let x = if after { x1 + 2.0 } else { x0 - 2.0 };
                Pocket {
                    layer: layer.min(n),
                    center_mm: [x, y0 + (y1 - y0) * (0.3 + 0.4 * unit(&[s, 33, k]))],
                    radius_mm: [1.2 + 0.6 * unit(&[s, 34, k]), 2.0 + 1.0 * unit(&[s, 35, k])],
                    depth_um: 60.0 + 25.0 * unit(&[s, 36, k]),
                }
            })
            .collect();
        let bb = anchor_parts
            .iter()
            .fold([f64::MAX, f64::MIN, f64::MAX, f64::MIN], |a, p| {
                let b = p.bounds();
                [
                    a[0].min(b[0]),
                    a[1].max(b[1]),
                    a[2].min(b[2]),
                    a[3].max(b[3]),
                ]
            });
        // A broad depression across the spread span of the parts it runs over: the lower
        // row of extrusions, or the turbine.
        let band = Band {
            box_mm: match params.preset {
                Preset::Extrusion => [bb[0], bb[1], 12.0, 30.0],
                Preset::Turbine => [bb[0], bb[1], bb[2] + 4.0, bb[3] - 4.0],
            },
            falloff_mm: 4.0,
            depth_um: 50.0,
        };
        let waves = (0..3u64)
            .map(|k| {
                let len = 40.0 + 50.0 * unit(&[s, 41, k]);
                let a = PI * unit(&[s, 42, k]);
                (
                    2.0 * PI * a.cos() / len,
                    2.0 * PI * a.sin() / len,
                    0.006 + 0.006 * unit(&[s, 43, k]),
                    2.0 * PI * unit(&[s, 44, k]),
                )
            })
            .collect();
        World {
            params: params.clone(),
            region,
            anomalies: Anomalies {
                streaks,
                gouge,
                lifting,
                pockets,
                band,
                mounds: Mound {
                    height_um: 25.0,
                    decay_mm: 0.8,
                },
            },
            waves,
        }
    }

    fn spread_sign(&self, layer: u32) -> f64 {
        if layer % 2 == 1 { 1.0 } else { -1.0 }
    }

    fn streak_um(&self, st: &Streak, layer: u32) -> f64 {
        let n = self.params.layers.max(2) as f64;
        let t = (layer as f64 - 1.0) / (n - 1.0);
        st.amplitude_first_um + (st.amplitude_last_um - st.amplitude_first_um) * t.clamp(0.0, 1.0)
    }

    /// Height of the lifted-corner ridge at (x, y) on `layer` (mm, >= 0).
    fn lift_mm(&self, x: f64, y: f64, layer: u32) -> f64 {
        let l = &self.anomalies.lifting;
        if layer < l.first_layer {
            return 0.0;
        }
        let grow = ((layer - l.first_layer + 1) as f64 / 3.0).min(1.0);
        let (dx, dy) = (x - l.corner_mm[0], y - l.corner_mm[1]);
        let reach = l.length_mm + 4.0 * l.width_mm;
        if dx.abs() > reach || dy.abs() > reach {
            return 0.0;
        }
        let mut best: f64 = 0.0;
        for e in &l.edges {
            let along = dx * e[0] + dy * e[1];
            if !(-0.5..=l.length_mm).contains(&along) {
                continue;
            }
            let across = (dx - along * e[0]).hypot(dy - along * e[1]);
            let taper = (1.0 - along.max(0.0) / l.length_mm).max(0.0);
            let r = across / l.width_mm;
            best = best.max(taper * (-r * r).exp());
        }
        grow * l.height_um * 1e-3 * best
    }

    /// Terms of the powder surface that depend on y alone (mm), and the band's y window.
    fn row_terms(&self, y: f64, layer: u32) -> RowTerms {
        let a = &self.anomalies;
        let mut z = 0.0;
        for st in &a.streaks {
            let r = (y - st.y_mm) / st.width_mm;
            z += self.streak_um(st, layer) * 1e-3 * (-r * r).exp();
        }
        let g = &a.gouge;
        if (g.first_layer..=g.last_layer).contains(&layer) {
            let r = (y - g.y_mm) / g.width_mm;
            z -= g.depth_um * 1e-3 * (-r * r).exp();
        }
        let drift = 0.15 * layer as f64;
        let mut waves = [(0.0, 0.0); 3];
        for (w, &(_, ky, amp, ph)) in waves.iter_mut().zip(&self.waves) {
            let b = ky * y + ph + drift;
            *w = (amp * b.cos(), amp * b.sin());
        }
        (z, self.band_window(y, 2), waves)
    }

    /// The x factors of the undulation: (sin, cos) of kx * x per wave.
    fn col_terms(&self, x: f64) -> [(f64, f64); 3] {
        let mut c = [(0.0, 0.0); 3];
        for (c, &(kx, ..)) in c.iter_mut().zip(&self.waves) {
            *c = (kx * x).sin_cos();
        }
        c
    }

    fn band_window(&self, v: f64, axis: usize) -> f64 {
        let b = &self.anomalies.band;
        let (lo, hi) = (b.box_mm[axis], b.box_mm[axis + 1]);
        let d = (lo - v).max(v - hi).max(0.0) / b.falloff_mm;
        (-d * d).exp()
    }

    /// The powder surface before mounds (mm); `row` is [`World::row_terms`] at this y.
    #[allow(clippy::too_many_arguments)]
    fn powder_mm(
        &self,
        x: f64,
        y: f64,
        layer: u32,
        row: &RowTerms,
        cols: &[(f64, f64); 3],
        tex: &[Lattice; 2],
    ) -> f64 {
        let a = &self.anomalies;
        let mut z = row.0;
        for (k, &(sx, cx)) in cols.iter().enumerate() {
            // sin(a + b) = sin a cos b + cos a sin b, with b's factors per row
            z += sx * row.2[k].0 + cx * row.2[k].1;
        }
        // Resolvable powder texture, new every layer.
        z += 0.008 * tex[0].at(x, y) + 0.005 * tex[1].at(x, y);
        let ramp = (layer as f64 / 4.0).min(1.0);
        z -= ramp * a.band.depth_um * 1e-3 * self.band_window(x, 0) * row.1;
        for p in a.pockets.iter().filter(|p| p.layer == layer) {
            let rx = (x - p.center_mm[0]) / p.radius_mm[0];
            let ry = (y - p.center_mm[1]) / p.radius_mm[1];
            let r2 = rx * rx + ry * ry;
            if r2 < 16.0 {
                z -= p.depth_um * 1e-3 * (-r2 * 1.5).exp();
            }
        }
        // Powder over a lifted corner is scraped thin, so it stands up too.
        z + 0.4 * self.lift_mm(x, y, layer)
    }

    /// The world extent every raster and image sample falls in (mm).
    fn extent(&self) -> [f64; 4] {
        let m = RASTER_MARGIN_PX as f64 * PIXEL_MM + 1.0;
        let r = self.region;
        [r[0] - m, r[1] + m, r[2] - m, r[3] + m]
    }
}

/// One layer's surfaces on the 48 um raster.
struct LayerRaster {
    nx: usize,
    ny: usize,
    unfused: Vec<f32>,
    fused: Vec<f32>,
    mask: Vec<u8>,
}

impl LayerRaster {
    fn x_mm(i: usize) -> f64 {
        (i as f64 - RASTER_MARGIN_PX as f64) * PIXEL_MM
    }

    /// Bilinear sample of `field` at world (x, y), clamped to the raster.
    fn sample(&self, field: &[f32], x: f64, y: f64) -> f64 {
        let gx = (x / PIXEL_MM + RASTER_MARGIN_PX as f64).clamp(0.0, (self.nx - 1) as f64);
        let gy = (y / PIXEL_MM + RASTER_MARGIN_PX as f64).clamp(0.0, (self.ny - 1) as f64);
        let (i, j) = (
            (gx as usize).min(self.nx - 2),
            (gy as usize).min(self.ny - 2),
        );
        let (fx, fy) = (gx - i as f64, gy - j as f64);
        let at = |i: usize, j: usize| field[j * self.nx + i] as f64;
        let a = at(i, j) + (at(i + 1, j) - at(i, j)) * fx;
        let b = at(i, j + 1) + (at(i + 1, j + 1) - at(i, j + 1)) * fx;
        a + (b - a) * fy
    }

    fn mask_at(&self, x: f64, y: f64) -> bool {
        let gx = (x / PIXEL_MM + RASTER_MARGIN_PX as f64).round();
        let gy = (y / PIXEL_MM + RASTER_MARGIN_PX as f64).round();
        if gx < 0.0 || gy < 0.0 || gx >= self.nx as f64 || gy >= self.ny as f64 {
            return false;
        }
        self.mask[gy as usize * self.nx + gx as usize] != 0
    }

    /// The raster node under node (i, j) of `grid` (its spacing a whole number of pixels:
    /// 5 px at 240 um, 3 px at 144 um).
    fn node(&self, grid: &Grid, i: usize, j: usize) -> usize {
        let step = (grid.spacing_mm / PIXEL_MM).round() as usize;
        (RASTER_MARGIN_PX + step * j) * self.nx + RASTER_MARGIN_PX + step * i
    }
}

fn raster_dims(region: [f64; 4]) -> (usize, usize) {
    let n = |len: f64| (len / PIXEL_MM).ceil() as usize + 2 * RASTER_MARGIN_PX + 1;
    (n(region[1] - region[0]), n(region[3] - region[2]))
}

/// Inside mask and densification depth (mm, >= 0) of one layer's parts at (x, y).
fn part_at(prims: &[(Primitive, [f64; 4])], x: f64, y: f64, dens_scale: f64) -> (bool, f64) {
    let mut inside = false;
    let mut depth: f64 = 0.0;
    for (p, b) in prims {
        if x < b[0] || x > b[1] || y < b[2] || y > b[3] {
            continue;
        }
        let d = -p.sdf(x, y);
        if d >= 0.0 {
            inside = true;
            // parabolic across the part: 60 um at the edge, 120 um in the middle
            let t = (d / p.inradius()).min(1.0);
            depth = depth.max((0.060 + 0.060 * (1.0 - (1.0 - t) * (1.0 - t))) * dens_scale);
        }
    }
    (inside, depth)
}

fn make_layer(world: &World, layer: u32) -> LayerRaster {
    let (nx, ny) = raster_dims(world.region);
    let s = world.params.seed;
    let prims: Vec<(Primitive, [f64; 4])> = parts(world.params.preset, layer)
        .into_iter()
        .map(|p| (p, p.bounds()))
        .collect();
    // The blade crosses the part edges left by the layer below.
    let below: Vec<(Primitive, [f64; 4])> = parts(world.params.preset, layer.max(2) - 1)
        .into_iter()
        .map(|p| (p, p.bounds()))
        .collect();
    let dens_scale = 1.0 + 0.08 * (2.0 * unit(&[s, 61, layer as u64]) - 1.0);
    let sign = world.spread_sign(layer);
    let mound = &world.anomalies.mounds;
    let ext = world.extent();
    let lk = layer as u64;
    let tex = [
        Lattice::new(hash(&[s, 51, lk]), 0.6, ext),
        Lattice::new(hash(&[s, 52, lk]), 0.3, ext),
    ];
    let melt = Lattice::new(hash(&[s, 71, lk]), 0.3, ext);
    let cols: Vec<[(f64, f64); 3]> = (0..nx)
        .map(|i| world.col_terms(LayerRaster::x_mm(i)))
        .collect();
    let same_below = world.params.preset == Preset::Extrusion;
    let mut unfused = vec![0f32; nx * ny];
    let mut fused = vec![0f32; nx * ny];
    let mut mask = vec![0u8; nx * ny];
    unfused
        .par_chunks_mut(nx)
        .zip(fused.par_chunks_mut(nx))
        .zip(mask.par_chunks_mut(nx))
        .enumerate()
        .for_each(|(j, ((zu, zf), m))| {
            let y = LayerRaster::x_mm(j);
            let row = world.row_terms(y, layer);
            // Mounds: powder piles up just after the blade leaves a part of the layer below,
            // so scan each row in the spread direction.
            let mut since_exit = f64::INFINITY;
            let mut was_inside = false;
            let order: Box<dyn Iterator<Item = usize>> = if sign > 0.0 {
                Box::new(0..nx)
            } else {
                Box::new((0..nx).rev())
            };
            for i in order {
                let x = LayerRaster::x_mm(i);
                let (inside, depth) = part_at(&prims, x, y, dens_scale);
                let inside_below = if same_below {
                    inside
                } else {
                    part_at(&below, x, y, 1.0).0
                };
                since_exit = if inside_below || was_inside {
                    0.0
                } else {
                    since_exit + PIXEL_MM
                };
                was_inside = inside_below;
                let mut z = world.powder_mm(x, y, layer, &row, &cols[i], &tex);
                if !inside_below && since_exit.is_finite() {
                    z += mound.height_um * 1e-3 * (-since_exit / mound.decay_mm).exp();
                }
                zu[i] = z as f32;
                zf[i] = if inside {
                    // Melt-track texture differs from the powder's.
                    let tex = 0.004 * melt.at(x, y);
                    (z - depth + tex + world.lift_mm(x, y, layer)) as f32
                } else {
                    z as f32
                };
                m[i] = u8::from(inside) * 255;
            }
        });
    LayerRaster {
        nx,
        ny,
        unfused,
        fused,
        mask,
    }
}

/// The left camera: pixel (u, v) looks at world (X0, Y0) on the plane Z = 0, with a small
/// rotation and keystone as a real 27-degree oblique view leaves after rectification.
#[derive(Debug, Clone, Copy)]
struct Camera {
    width: usize,
    height: usize,
    center_mm: [f64; 2],
    cos: f64,
    sin: f64,
}

impl Camera {
    fn new(region: [f64; 4]) -> Camera {
        let w = ((region[1] - region[0] + 2.0 * IMAGE_MARGIN_MM) / PIXEL_MM).ceil() as usize;
        let h = ((region[3] - region[2] + 2.0 * IMAGE_MARGIN_MM) / PIXEL_MM).ceil() as usize;
        let (sin, cos) = 0.35f64.to_radians().sin_cos();
        Camera {
            width: w,
            height: h,
            center_mm: [0.5 * (region[0] + region[1]), 0.5 * (region[2] + region[3])],
            cos,
            sin,
        }
    }

    fn plane_point(&self, u: f64, v: f64) -> (f64, f64) {
        let du = u - 0.5 * self.width as f64;
        let dv = v - 0.5 * self.height as f64;
        // keystone: the far side of the view is slightly smaller
        let scale = PIXEL_MM * (1.0 + 0.004 * dv / (0.5 * self.height as f64));
        (
            self.center_mm[0] + scale * (self.cos * du - self.sin * dv),
            self.center_mm[1] + scale * (self.sin * du + self.cos * dv),
        )
    }

    /// The surface point seen at pixel (u, v): the ray through the pixel meets the surface
    /// where its parallax matches the height there (a few fixed-point steps converge).
    fn surface_point(&self, r: &LayerRaster, field: &[f32], u: f64, v: f64) -> (f64, f64, f64) {
        let (x0, y0) = self.plane_point(u, v);
        let (mut x, mut y, mut z) = (x0, y0, 0.0);
        // Slopes are small, so the error shrinks by ~0.5 x slope a step: 3 are plenty.
        for _ in 0..3 {
            z = r.sample(field, x, y);
            x = x0 + PARALLAX_X * z;
            y = y0 + PARALLAX_Y * z;
        }
        (x, y, z)
    }

    fn control_points(&self) -> (usize, usize) {
        let n = |len: usize| (len - SUBSET_PX) / STEP_PX + 1;
        (n(self.width), n(self.height))
    }
}

/// What synth wrote.
#[derive(Debug, Clone, Serialize)]
pub struct SynthSummary {
    pub dir: PathBuf,
    pub layers: u32,
    pub points_per_surface: usize,
    pub hole_fraction: f64,
    pub grid: [usize; 2],
    pub image_size: [usize; 2],
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| IngestError::io(dir, e))?;
    }
    let mut f = std::fs::File::create(path).map_err(|e| IngestError::io(path, e))?;
    f.write_all(bytes).map_err(|e| IngestError::io(path, e))
}

fn manifest_text(m: &Manifest) -> String {
    format!(
        "# stereoct build manifest (keys: see README, \"The manifest\").\n\
         # Written by `stereoct synth`; a real machine's manifest has the same form.\n\n{}",
        m.to_toml()
    )
}

/// The manifest synth writes beside its files.
pub fn manifest_for(params: &SynthParams) -> Manifest {
    let (name, material, layer_um) = match params.preset {
        Preset::Extrusion => ("synthetic extrusion build", "316L stainless steel", 60.0),
        Preset::Turbine => ("synthetic turbine build", "Inconel 718", 30.0),
    };
    let ext = match params.surfaces {
        SurfaceFormat::Csv => "csv",
        SurfaceFormat::Tiff => "tif",
    };
    let images = params.images && params.surfaces == SurfaceFormat::Csv;
    Manifest {
        format_version: MANIFEST_VERSION,
        name: format!("{name} (seed {})", params.seed),
        material: material.into(),
        layer_thickness_um: layer_um,
        platform_drop_um: layer_um,
        grid_spacing_um: params.platform.grid_spacing_um(),
        first_layer: 1,
        last_layer: params.layers,
        region: {
            let r = params.platform.region();
            Region {
                x_mm: [r[0], r[1]],
                y_mm: [r[2], r[3]],
            }
        },
        calibration: Calibration {
            baseline_mm: 676.0,
            focal_length_px: 11328.0,
            working_distance_mm: 600.0,
            reprojection_error_px: 0.064,
            interpolation_error_px: 0.063,
            pixel_size_um: Some(3.1),
            subset_px: Some(SUBSET_PX as u32),
            step_px: Some(STEP_PX as u32),
            file: None,
        },
        correlation: Default::default(),
        spread: Spread {
            axis: Axis::X,
            first_direction: Sign::Plus,
            rule: SpreadRule::Alternate,
        },
        files: Files {
            unfused: format!("layers/{{layer:04}}-unfused.{ext}"),
            fused: format!("layers/{{layer:04}}-fused.{ext}"),
            image: images.then(|| "images/{layer:04}-left.tif".to_string()),
            image_threshold: images.then_some(128.0),
            mask: (!images).then(|| "truth/{layer:04}-mask.tif".to_string()),
            thickness: None,
            platform: None,
            ..Files::default()
        },
    }
}

/// Writes a synthetic build into `out` (created if needed). `tick` is called once a layer.
pub fn synth(out: &Path, params: &SynthParams, tick: &(dyn Fn() + Sync)) -> Result<SynthSummary> {
    let manifest = manifest_for(params);
    let world = start(out, params, &manifest)?;
    let grid = manifest.grid();
    let camera = Camera::new(world.region);
    let (cu, cv) = camera.control_points();

    (1..=params.layers)
        .into_par_iter()
        .try_for_each(|layer| -> Result<()> {
            let raster = make_layer(&world, layer);
            write_truth(out, &grid, &raster, layer)?;
            for (role, field) in [("unfused", &raster.unfused), ("fused", &raster.fused)] {
                match params.surfaces {
                    SurfaceFormat::Csv => {
                        let csv = surface_csv(&world, &camera, &raster, field, layer, role);
                        let name = Manifest::layer_path(
                            out,
                            if role == "unfused" {
                                &manifest.files.unfused
                            } else {
                                &manifest.files.fused
                            },
                            layer,
                        );
                        write_file(&name, csv.as_bytes())?;
                    }
                    SurfaceFormat::Tiff => {
                        let map = measured_map(&world, &grid, &raster, field, layer, role);
                        let pattern = if role == "unfused" {
                            &manifest.files.unfused
                        } else {
                            &manifest.files.fused
                        };
                        tiffio::write_f32_map(&Manifest::layer_path(out, pattern, layer), &map)?;
                    }
                }
            }
            if let Some(pattern) = &manifest.files.image {
                let img = left_image(&world, &camera, &raster, layer);
                tiffio::write_gray8(
                    &Manifest::layer_path(out, pattern, layer),
                    camera.width,
                    camera.height,
                    &img,
                )?;
            }
            tick();
            Ok(())
        })?;
    Ok(SynthSummary {
        dir: out.to_path_buf(),
        layers: params.layers,
        points_per_surface: cu * cv,
        hole_fraction: (params.hole_fraction * (cu * cv) as f64).round() / (cu * cv) as f64,
        grid: [grid.nx, grid.ny],
        image_size: [camera.width, camera.height],
    })
}

/// Checks `params`, and writes the parts every synthetic build has: the manifest, the
/// planted anomalies and the first layer's parts. Returns the world its layers come from.
fn start(out: &Path, params: &SynthParams, manifest: &Manifest) -> Result<World> {
    if params.layers == 0 {
        return Err(IngestError::Usage("--layers must be at least 1".into()));
    }
    if !(0.0..0.9).contains(&params.hole_fraction) {
        return Err(IngestError::Usage(format!(
            "--hole-fraction must be in [0, 0.9), got {}",
            params.hole_fraction
        )));
    }
    let world = World::new(params);
    std::fs::create_dir_all(out).map_err(|e| IngestError::io(out, e))?;
    write_file(&out.join("build.toml"), manifest_text(manifest).as_bytes())?;
    let json = serde_json::to_string_pretty(&world.anomalies).unwrap_or_default();
    write_file(&out.join("truth/anomalies.json"), json.as_bytes())?;
    let parts_json = serde_json::to_string_pretty(&parts(params.preset, 1)).unwrap_or_default();
    write_file(&out.join("truth/parts-layer1.json"), parts_json.as_bytes())?;
    Ok(world)
}

fn write_truth(out: &Path, grid: &Grid, r: &LayerRaster, layer: u32) -> Result<()> {
    let pick = |field: &[f32]| -> Map2 {
        let mut m = Map2::nan(grid);
        for j in 0..grid.ny {
            for i in 0..grid.nx {
                m.set(i, j, field[r.node(grid, i, j)]);
            }
        }
        m
    };
    let dir = out.join("truth");
    tiffio::write_f32_map(
        &dir.join(format!("{layer:04}-unfused.tif")),
        &pick(&r.unfused),
    )?;
    tiffio::write_f32_map(&dir.join(format!("{layer:04}-fused.tif")), &pick(&r.fused))?;
    let mut mask = vec![0u8; grid.len()];
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            mask[j * grid.nx + i] = r.mask[r.node(grid, i, j)];
        }
    }
    tiffio::write_gray8(
        &dir.join(format!("{layer:04}-mask.tif")),
        grid.nx,
        grid.ny,
        &mask,
    )
}

fn surface_key(role: &str) -> u64 {
    if role == "unfused" { 1 } else { 2 }
}

/// Which control points are uncorrelated: a few small clusters plus scattered points, in
/// total exactly `round(fraction * n)` (so the fraction asked for is the fraction written).
fn holes(
    params: &SynthParams,
    n_points: usize,
    cols: usize,
    layer: u32,
    role: &str,
) -> (Vec<bool>, f64) {
    let target = (params.hole_fraction * n_points as f64).round() as usize;
    let mut hole = vec![false; n_points];
    if target == 0 || n_points == 0 {
        return (hole, 0.0);
    }
    let key = [params.seed, 81, layer as u64, surface_key(role)];
    let mut count = 0;
    if let Some(rows) = n_points.checked_div(cols) {
        // Half in clusters of radius 2-4 points.
        let mut c = 0u64;
        while count < target / 2 && c < 10_000 {
            let ci = (unit(&[key[0], key[1], key[2], key[3], c, 1]) * cols as f64) as i64;
            let cj = (unit(&[key[0], key[1], key[2], key[3], c, 2]) * rows as f64) as i64;
            let r = 2.0 + 2.0 * unit(&[key[0], key[1], key[2], key[3], c, 3]);
            let ri = r.ceil() as i64;
            for dj in -ri..=ri {
                for di in -ri..=ri {
                    let (i, j) = (ci + di, cj + dj);
                    if i < 0 || j < 0 || i >= cols as i64 || j >= rows as i64 {
                        continue;
                    }
                    if ((di * di + dj * dj) as f64).sqrt() > r || count >= target {
                        continue;
                    }
                    let k = j as usize * cols + i as usize;
                    if !hole[k] {
                        hole[k] = true;
                        count += 1;
                    }
                }
            }
            c += 1;
        }
    }
    let mut order: Vec<(u64, usize)> = (0..n_points)
        .filter(|&k| !hole[k])
        .map(|k| (hash(&[key[0], key[1], key[2], key[3], k as u64]), k))
        .collect();
    order.sort_unstable();
    for &(_, k) in order.iter().take(target - count) {
        hole[k] = true;
    }
    (hole, target as f64 / n_points as f64)
}

/// One surface's point cloud as Vic-3D CSV text.
fn surface_csv(
    world: &World,
    camera: &Camera,
    raster: &LayerRaster,
    field: &[f32],
    layer: u32,
    role: &str,
) -> String {
    let (cu, cv) = camera.control_points();
    let (hole, _) = holes(&world.params, cu * cv, cu, layer, role);
    let s = world.params.seed;
    let sk = surface_key(role);
    let mut out = String::with_capacity(cu * cv * 52 + 64);
    out.push_str(CSV_HEADER);
    out.push('\n');
    let rows: Vec<String> = (0..cv)
        .into_par_iter()
        .map(|j| {
            let mut line = String::with_capacity(cu * 52);
            for i in 0..cu {
                let u = (SUBSET_PX / 2 + STEP_PX * i) as f64;
                let v = (SUBSET_PX / 2 + STEP_PX * j) as f64;
                let k = j * cu + i;
                if hole[k] {
                    // Vic-3D writes zeros with sigma -1 where correlation failed.
                    let _ = writeln!(line, "0,{u},0,-1,0,{v}");
                    continue;
                }
                let (x, y, z) = camera.surface_point(raster, field, u, v);
                let noise = NOISE_Z_MM * normal(&[s, 91, layer as u64, sk, k as u64]);
                let sigma = 0.006 + 0.02 * unit(&[s, 92, layer as u64, sk, k as u64]);
                let _ = writeln!(line, "{:.6},{u},{y:.5},{sigma:.4},{x:.5},{v}", z + noise);
            }
            line
        })
        .collect();
    for r in rows {
        out.push_str(&r);
    }
    out
}

/// A surface as a gridded height map with the same noise and holes as a point cloud.
fn measured_map(
    world: &World,
    grid: &Grid,
    raster: &LayerRaster,
    field: &[f32],
    layer: u32,
    role: &str,
) -> Map2 {
    let (hole, _) = holes(&world.params, grid.len(), grid.nx, layer, role);
    let s = world.params.seed;
    let sk = surface_key(role);
    let mut m = Map2::nan(grid);
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            let k = j * grid.nx + i;
            if !hole[k] {
                let noise = NOISE_Z_MM * normal(&[s, 91, layer as u64, sk, k as u64]);
                m.set(i, j, (field[raster.node(grid, i, j)] as f64 + noise) as f32);
            }
        }
    }
    m
}

/// sin(2 pi k / 6): laser hatch lines 6 px apart at 45 degrees in the image.
const HATCH: [f64; 6] = [0.0, 0.866_025, 0.866_025, 0.0, -0.866_025, -0.866_025];

/// The left-camera image of the fused surface: fused metal bright with hatch texture and a
/// little spatter, powder darker with grain-scale speckle.
fn left_image(world: &World, camera: &Camera, raster: &LayerRaster, layer: u32) -> Vec<u8> {
    let s = world.params.seed;
    let lk = layer as u64;
    let blobs = Lattice::new(hash(&[s, 103, lk]), 0.1, world.extent());
    let mut img = vec![0u8; camera.width * camera.height];
    img.par_chunks_mut(camera.width)
        .enumerate()
        .for_each(|(v, row)| {
            for (u, px) in row.iter_mut().enumerate() {
                // One parallax step is enough for shading (a fraction of a pixel off).
                let (x0, y0) = camera.plane_point(u as f64, v as f64);
                let z0 = raster.sample(&raster.fused, x0, y0);
                let (x, y) = (x0 + PARALLAX_X * z0, y0 + PARALLAX_Y * z0);
                let h = hash(&[s, 101, lk, u as u64, v as u64]);
                let grain = (h >> 40) as f64 / (1u64 << 24) as f64 - 0.5;
                let val = if raster.mask_at(x, y) {
                    let hatch = HATCH[(u + v) % 6];
                    let spatter = (h & 0xffff) < 262; // 0.4 % of fused pixels
                    if spatter {
                        95.0
                    } else {
                        172.0 + 10.0 * hatch + 18.0 * grain
                    }
                } else {
                    let blob = blobs.at(x, y);
                    80.0 + 44.0 * grain + 10.0 * blob
                };
                let du = u as f64 / camera.width as f64 - 0.5;
                let dv = v as f64 / camera.height as f64 - 0.5;
                let vignette = 1.0 - 0.12 * (du * du + dv * dv);
                *px = (val * vignette).round().clamp(0.0, 255.0) as u8;
            }
        });
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_deterministic_and_bounded() {
        assert_eq!(hash(&[1, 2, 3]), hash(&[1, 2, 3]));
        assert_ne!(hash(&[1, 2, 3]), hash(&[1, 2, 4]));
        for k in 0..1000 {
            let v = value_noise(7, k as f64 * 0.037, k as f64 * 0.011, 0.5);
            assert!((-1.0..=1.0).contains(&v));
            let u = unit(&[k]);
            assert!((0.0..1.0).contains(&u));
        }
        let mean: f64 = (0..20000).map(|k| normal(&[k])).sum::<f64>() / 20000.0;
        assert!(mean.abs() < 0.03, "{mean}");
    }

    #[test]
    fn sdf_signs() {
        let r = rect(0.0, 10.0, 0.0, 4.0);
        assert!((r.sdf(5.0, 2.0) + 2.0).abs() < 1e-12);
        assert!((r.sdf(12.0, 2.0) - 2.0).abs() < 1e-12);
        let c = Primitive::Circle {
            cx: 0.0,
            cy: 0.0,
            r: 3.0,
        };
        assert!((c.sdf(0.0, 0.0) + 3.0).abs() < 1e-12);
    }

    #[test]
    fn camera_gives_about_425_by_316_points_covering_the_region() {
        let cam = Camera::new([0.0, 102.0, 0.0, 76.0]);
        let (cu, cv) = cam.control_points();
        assert!(
            (425..460).contains(&cu) && (316..345).contains(&cv),
            "{cu} x {cv}"
        );
        let (x0, y0) = cam.plane_point(27.0, 27.0);
        let (x1, y1) = cam.plane_point(
            (27 + STEP_PX * (cu - 1)) as f64,
            (27 + STEP_PX * (cv - 1)) as f64,
        );
        assert!(x0 < 0.0 && y0 < 0.0 && x1 > 102.0 && y1 > 76.0);
    }

    #[test]
    fn each_platform_grid_node_samples_the_raster_pixel_under_it() {
        let custom = |size, grid| Platform::custom(size, grid).unwrap();
        for (platform, nodes) in [
            (Platform::Sample, [425, 316]),
            (Platform::Full, [1410, 938]),
            (custom([203.0, 135.0], 144.0), [1410, 938]),
            (custom([150.0, 80.0], 96.0), [1563, 833]),
            (custom([102.0, 76.0], 480.0), [213, 158]),
        ] {
            let params = SynthParams {
                platform,
                ..SynthParams::default()
            };
            let grid = manifest_for(&params).grid();
            assert_eq!([grid.nx, grid.ny], nodes, "{platform:?}");
            let (nx, ny) = raster_dims(platform.region());
            let r = LayerRaster {
                nx,
                ny,
                unfused: Vec::new(),
                fused: Vec::new(),
                mask: Vec::new(),
            };
            for (i, j) in [(0, 0), (7, 3), (grid.nx - 1, grid.ny - 1)] {
                let k = r.node(&grid, i, j);
                assert!(k < nx * ny, "{platform:?} node ({i}, {j}) past the raster");
                let x = LayerRaster::x_mm(k % nx);
                let y = LayerRaster::x_mm(k / nx);
                let want = [i as f64 * grid.spacing_mm, j as f64 * grid.spacing_mm];
                assert!(
                    (x - want[0]).abs() < 1e-9 && (y - want[1]).abs() < 1e-9,
                    "{platform:?} node ({i}, {j}) samples ({x}, {y}), not {want:?}"
                );
            }
        }
    }

    #[test]
    fn custom_platforms_are_checked() {
        assert_eq!(
            Platform::custom([203.0, 135.0], 144.0).map(Platform::region),
            Ok([0.0, 1410.0 * 0.144, 0.0, 938.0 * 0.144])
        );
        for (size, grid, why) in [
            ([203.0, 135.0], 100.0, "multiples"),
            ([203.0, 135.0], 0.0, "multiples"),
            ([203.0, 135.0], f64::NAN, "multiples"),
            ([203.0, 135.0], 48.0 * 41.0, "multiples"),
            ([101.0, 135.0], 144.0, "102 x 76"),
            ([203.0, 75.0], 144.0, "102 x 76"),
            ([203.0, f64::NAN], 144.0, "102 x 76"),
            ([2001.0, 135.0], 144.0, "2000"),
        ] {
            let e = Platform::custom(size, grid).unwrap_err();
            assert!(e.contains(why), "{size:?} at {grid}: {e}");
        }
        assert!(Platform::custom([203.0, 135.0], 48.0).is_ok());
        assert!(Platform::custom([203.0, 135.0], 48.0 * 40.0).is_ok());
    }

    #[test]
    fn hole_count_is_exact() {
        let p = SynthParams {
            hole_fraction: 0.05,
            ..SynthParams::default()
        };
        let (h, f) = holes(&p, 10_000, 100, 3, "fused");
        assert_eq!(h.iter().filter(|&&b| b).count(), 500);
        assert_eq!(f, 0.05);
    }
}
