//! Flags what reviewers look for in a build (chapter 4), layer by layer, with a place in mm
//! and a score:
//!
//! * **streaks** parallel to the spread direction (blade wear or damage): lines across the
//!   bed whose median height, along the spread, stands off the neighbouring lines, and that
//!   persist (a running median over layers keeps them);
//! * a **gouge**: a depressed line that appears for a few layers and is gone again (what
//!   stands below that running median), told apart from streaks that persist and grow;
//! * **part lifting**: part regions whose fused surface rises against its local level
//!   relative to the powder (less powder and less densification over a lifted corner), from
//!   the layer it appears, confirmed when it persists over at least 3 consecutive layers at
//!   the same place;
//! * **low-powder pockets**: compact regions of the unfused surface well below a smoothed
//!   background (default 40 um over at least 1 mm^2) in one layer.
//!
//! Everything is robust statistics: running and windowed medians, noise from the median
//! absolute deviation, so measurement noise (a few um) and powder texture (+-10 um) raise
//! nothing. The store is read one layer at a time; the detector keeps a few layers of
//! history and one height profile per layer.

mod lines;

use std::collections::VecDeque;
use std::fmt::Write as _;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use stereoct_ingest::manifest::Axis;
use stereoct_ingest::store::{Channel, Store, StoreError};
use stereoct_ingest::{Grid, Manifest};

/// What a flag is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Streak,
    Gouge,
    Lifting,
    Pocket,
}

impl Kind {
    pub const ALL: [Kind; 4] = [Kind::Streak, Kind::Gouge, Kind::Lifting, Kind::Pocket];

    pub fn name(self) -> &'static str {
        match self {
            Kind::Streak => "streak",
            Kind::Gouge => "gouge",
            Kind::Lifting => "lifting",
            Kind::Pocket => "pocket",
        }
    }

    /// What the kind means, for tables and reports.
    pub fn describe(self) -> &'static str {
        match self {
            Kind::Streak => "line parallel to the spread that persists (blade wear or damage)",
            Kind::Gouge => "depressed line parallel to the spread that lasts a few layers",
            Kind::Lifting => "part region standing above its local level over consecutive layers",
            Kind::Pocket => "compact low-powder region of the unfused surface",
        }
    }
}

impl std::fmt::Display for Kind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Thresholds and windows. Defaults suit 240 um grids and 30-60 um layers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DetectParams {
    /// Half window (mm) of the smooth background of a line profile.
    pub line_background_mm: f64,
    /// A streak stands at least this far (um) and this many noise sigmas off its neighbours.
    pub streak_min_um: f64,
    pub streak_sigmas: f64,
    /// A gouge lies at least this far (um) and this many sigmas below its persistent level.
    pub gouge_min_um: f64,
    pub gouge_sigmas: f64,
    /// A gouge lasts at least / at most this many layers (the running median spans twice
    /// the most plus one).
    pub gouge_min_layers: u32,
    pub gouge_max_layers: u32,
    /// A pocket lies at least this far (um) below the smoothed background of the unfused
    /// surface over at least this area (mm^2).
    pub pocket_depth_um: f64,
    pub pocket_min_area_mm2: f64,
    /// Half window (mm) of that background.
    pub pocket_background_mm: f64,
    /// A lifted region appears at least this far (um) above its own history and stays at
    /// least `lift_keep_um` above it for `lift_min_layers` consecutive layers.
    pub lift_onset_um: f64,
    pub lift_keep_um: f64,
    pub lift_min_layers: u32,
    pub lift_min_area_mm2: f64,
    /// Half window (mm) of the local level of the part surface.
    pub lift_level_mm: f64,
    /// Earlier layers that make a node's history.
    pub lift_history: usize,
}

impl Default for DetectParams {
    fn default() -> Self {
        DetectParams {
            line_background_mm: 2.4,
            streak_min_um: 4.0,
            streak_sigmas: 6.0,
            gouge_min_um: 15.0,
            gouge_sigmas: 6.0,
            gouge_min_layers: 2,
            gouge_max_layers: 5,
            pocket_depth_um: 40.0,
            pocket_min_area_mm2: 1.0,
            pocket_background_mm: 4.0,
            lift_onset_um: 12.0,
            lift_keep_um: 10.0,
            lift_min_layers: 3,
            lift_min_area_mm2: 0.5,
            lift_level_mm: 2.4,
            lift_history: 4,
        }
    }
}

/// One finding in one layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Flag {
    pub kind: Kind,
    pub layer: u32,
    /// The most pronounced point (mm).
    pub x_mm: f64,
    pub y_mm: f64,
    /// `[x0, x1, y0, y1]` (mm) of what was flagged.
    pub bbox_mm: [f64; 4],
    /// Signed height against the reference (um): negative is below it.
    pub amplitude_um: f64,
    pub area_mm2: f64,
    /// |amplitude| over the layer's robust noise.
    pub score: f64,
}

/// A finding over its layers: the flags of one place grouped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Anomaly {
    pub kind: Kind,
    pub layers: Vec<u32>,
    pub first_layer: u32,
    pub last_layer: u32,
    pub x_mm: f64,
    pub y_mm: f64,
    pub bbox_mm: [f64; 4],
    /// The largest |amplitude| of its flags, signed.
    pub amplitude_um: f64,
    pub score: f64,
}

impl Anomaly {
    /// "10-13", "6", or "2-5, 8" for gaps.
    pub fn layer_text(&self) -> String {
        layer_ranges(&self.layers)
    }
}

/// Noise levels the thresholds were scaled by (um).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerNoise {
    pub layer: u32,
    /// Robust sigma of the line profile residual.
    pub line_um: f64,
    /// Robust sigma of the unfused surface against its background.
    pub pocket_um: f64,
    /// Robust sigma of the part level's change against its history (`None` before there is
    /// history).
    pub lift_um: Option<f64>,
    /// The same for the powder surface.
    pub powder_rise_um: Option<f64>,
}

/// Everything the detector found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// "x" or "y": the axis the spreader travels along (lines run along it).
    pub spread_axis: String,
    pub layers: Vec<u32>,
    pub params: DetectParams,
    pub noise: Vec<LayerNoise>,
    pub flags: Vec<Flag>,
    pub anomalies: Vec<Anomaly>,
}

impl Detection {
    pub fn flags_of(&self, kind: Kind) -> impl Iterator<Item = &Flag> {
        self.flags.iter().filter(move |f| f.kind == kind)
    }

    pub fn anomalies_of(&self, kind: Kind) -> impl Iterator<Item = &Anomaly> {
        self.anomalies.iter().filter(move |a| a.kind == kind)
    }

    /// Layers with at least one flag of `kind`, ascending.
    pub fn layers_flagged(&self, kind: Kind) -> Vec<u32> {
        let mut v: Vec<u32> = self.flags_of(kind).map(|f| f.layer).collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// The anomaly list as a text table.
    pub fn to_table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{:<8} {:<12} {:>8} {:>8} {:>26} {:>10} {:>7}",
            "kind", "layers", "x mm", "y mm", "extent x0..x1, y0..y1 mm", "height um", "score"
        );
        for a in &self.anomalies {
            let b = a.bbox_mm;
            let _ = writeln!(
                s,
                "{:<8} {:<12} {:>8.2} {:>8.2} {:>26} {:>10.1} {:>7.1}",
                a.kind.name(),
                a.layer_text(),
                a.x_mm,
                a.y_mm,
                format!("{:.1}..{:.1}, {:.1}..{:.1}", b[0], b[1], b[2], b[3]),
                a.amplitude_um,
                a.score
            );
        }
        s
    }
}

/// "1-4, 7, 9-10".
pub fn layer_ranges(layers: &[u32]) -> String {
    let mut v = layers.to_vec();
    v.sort_unstable();
    v.dedup();
    let mut parts = Vec::new();
    let mut k = 0;
    while k < v.len() {
        let start = v[k];
        let mut end = start;
        while k + 1 < v.len() && v[k + 1] == end + 1 {
            k += 1;
            end = v[k];
        }
        parts.push(if start == end {
            start.to_string()
        } else {
            format!("{start}-{end}")
        });
        k += 1;
    }
    parts.join(", ")
}

// ---------------------------------------------------------------------------------------------
// Robust helpers

/// Median of finite values (reordered in place); NaN when there are none.
fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    let m = *m;
    if v.len() % 2 == 1 {
        m
    } else {
        let lo = v[..mid].iter().copied().fold(f32::NEG_INFINITY, f32::max);
        0.5 * (lo + m)
    }
}

/// 1.4826 x the median absolute deviation of the finite values (a Gaussian sigma), sampling
/// every `stride`-th value.
fn robust_sigma(values: &[f32], stride: usize) -> f64 {
    let mut v: Vec<f32> = values
        .iter()
        .step_by(stride.max(1))
        .copied()
        .filter(|x| x.is_finite())
        .collect();
    if v.len() < 3 {
        return 0.0;
    }
    let m = median(&mut v);
    for x in &mut v {
        *x = (*x - m).abs();
    }
    1.4826 * median(&mut v) as f64
}

/// Medians of the nodes with `valid` within `radius` nodes, on a coarse lattice every `step`
/// nodes (NaN where fewer than `min_count` are valid), then interpolated back to every node.
fn smooth_level(
    data: &[f32],
    valid: &[bool],
    nx: usize,
    ny: usize,
    step: usize,
    radius: usize,
    min_count: usize,
) -> Vec<f32> {
    let step = step.max(1);
    let (cx, cy) = (nx.div_ceil(step) + 1, ny.div_ceil(step) + 1);
    let coarse: Vec<f32> = (0..cy)
        .into_par_iter()
        .flat_map_iter(|q| {
            let mut buf = Vec::with_capacity((2 * radius + 1).pow(2));
            (0..cx)
                .map(|p| {
                    let (ci, cj) = ((p * step).min(nx - 1), (q * step).min(ny - 1));
                    buf.clear();
                    for j in cj.saturating_sub(radius)..(cj + radius + 1).min(ny) {
                        let row = j * nx;
                        for i in ci.saturating_sub(radius)..(ci + radius + 1).min(nx) {
                            if valid[row + i] {
                                buf.push(data[row + i]);
                            }
                        }
                    }
                    if buf.len() < min_count {
                        f32::NAN
                    } else {
                        median(&mut buf)
                    }
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let mut out = vec![f32::NAN; nx * ny];
    out.par_chunks_mut(nx).enumerate().for_each(|(j, row)| {
        let gy = j as f32 / step as f32;
        let q = (gy.floor() as usize).min(cy - 1);
        let fy = gy - q as f32;
        let q1 = (q + 1).min(cy - 1);
        for (i, o) in row.iter_mut().enumerate() {
            let gx = i as f32 / step as f32;
            let p = (gx.floor() as usize).min(cx - 1);
            let fx = gx - p as f32;
            let p1 = (p + 1).min(cx - 1);
            let mut acc = 0.0f32;
            let mut wsum = 0.0f32;
            for (pp, qq, w) in [
                (p, q, (1.0 - fx) * (1.0 - fy)),
                (p1, q, fx * (1.0 - fy)),
                (p, q1, (1.0 - fx) * fy),
                (p1, q1, fx * fy),
            ] {
                let v = coarse[qq * cx + pp];
                if v.is_finite() && w > 0.0 {
                    acc += w * v;
                    wsum += w;
                }
            }
            *o = if wsum > 1e-6 { acc / wsum } else { f32::NAN };
        }
    });
    out
}

/// Mean of the finite values in each node's 3 x 3 neighbourhood; NaN where the node is.
fn smooth3(data: &[f32], nx: usize, ny: usize) -> Vec<f32> {
    let mut out = vec![f32::NAN; nx * ny];
    out.par_chunks_mut(nx).enumerate().for_each(|(j, row)| {
        for (i, o) in row.iter_mut().enumerate() {
            if !data[j * nx + i].is_finite() {
                continue;
            }
            let (mut s, mut n) = (0.0f32, 0u32);
            for jj in j.saturating_sub(1)..(j + 2).min(ny) {
                for ii in i.saturating_sub(1)..(i + 2).min(nx) {
                    let v = data[jj * nx + ii];
                    if v.is_finite() {
                        s += v;
                        n += 1;
                    }
                }
            }
            *o = s / n as f32;
        }
    });
    out
}

/// Chessboard distance (nodes) of each `true` node to the nearest `false` one, capped at
/// `cap`; 0 on `false` nodes. Two raster passes.
fn edge_depth(mask: &[bool], nx: usize, ny: usize, cap: u8) -> Vec<u8> {
    let mut d: Vec<u8> = mask.iter().map(|&m| if m { cap } else { 0 }).collect();
    for j in 0..ny {
        for i in 0..nx {
            let k = j * nx + i;
            if d[k] == 0 {
                continue;
            }
            let mut m = d[k];
            if i > 0 {
                m = m.min(d[k - 1].saturating_add(1));
            }
            if j > 0 {
                for ii in i.saturating_sub(1)..(i + 2).min(nx) {
                    m = m.min(d[(j - 1) * nx + ii].saturating_add(1));
                }
            }
            if i == 0 || j == 0 || i + 1 == nx {
                m = m.min(1);
            }
            d[k] = m;
        }
    }
    for j in (0..ny).rev() {
        for i in (0..nx).rev() {
            let k = j * nx + i;
            if d[k] == 0 {
                continue;
            }
            let mut m = d[k];
            if i + 1 < nx {
                m = m.min(d[k + 1].saturating_add(1));
            }
            if j + 1 < ny {
                for ii in i.saturating_sub(1)..(i + 2).min(nx) {
                    m = m.min(d[(j + 1) * nx + ii].saturating_add(1));
                }
            }
            if j + 1 == ny {
                m = m.min(1);
            }
            d[k] = m;
        }
    }
    d
}

/// How many nodes of `mask` lie within `radius` (a square) of each node.
fn box_count(mask: &[bool], nx: usize, ny: usize, radius: usize) -> Vec<usize> {
    // Integral image with a zero row and column in front.
    let w = nx + 1;
    let mut sum = vec![0usize; w * (ny + 1)];
    for j in 0..ny {
        let mut row = 0usize;
        for i in 0..nx {
            row += usize::from(mask[j * nx + i]);
            sum[(j + 1) * w + i + 1] = sum[j * w + i + 1] + row;
        }
    }
    let mut out = vec![0usize; nx * ny];
    for j in 0..ny {
        let (j0, j1) = (j.saturating_sub(radius), (j + radius + 1).min(ny));
        for i in 0..nx {
            let (i0, i1) = (i.saturating_sub(radius), (i + radius + 1).min(nx));
            out[j * nx + i] =
                sum[j1 * w + i1] + sum[j0 * w + i0] - sum[j0 * w + i1] - sum[j1 * w + i0];
        }
    }
    out
}

/// 8-connected components of `mask`, as node lists.
fn components(mask: &[bool], nx: usize, ny: usize) -> Vec<Vec<usize>> {
    let mut seen = vec![false; mask.len()];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..mask.len() {
        if !mask[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut comp = Vec::new();
        while let Some(k) = stack.pop() {
            comp.push(k);
            let (i, j) = (k % nx, k / nx);
            for jj in j.saturating_sub(1)..(j + 2).min(ny) {
                for ii in i.saturating_sub(1)..(i + 2).min(nx) {
                    let n = jj * nx + ii;
                    if mask[n] && !seen[n] {
                        seen[n] = true;
                        stack.push(n);
                    }
                }
            }
        }
        out.push(comp);
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Line profiles

/// How lines run: along the spread axis. `across` indexes the profile, `along` the line.
#[derive(Debug, Clone, Copy)]
struct Lines {
    axis: Axis,
    nx: usize,
    ny: usize,
}

impl Lines {
    fn across_len(&self) -> usize {
        match self.axis {
            Axis::X => self.ny,
            Axis::Y => self.nx,
        }
    }

    fn along_len(&self) -> usize {
        match self.axis {
            Axis::X => self.nx,
            Axis::Y => self.ny,
        }
    }

    fn node(&self, along: usize, across: usize) -> usize {
        match self.axis {
            Axis::X => across * self.nx + along,
            Axis::Y => along * self.nx + across,
        }
    }

    fn across_of(&self, k: usize) -> usize {
        match self.axis {
            Axis::X => k / self.nx,
            Axis::Y => k % self.nx,
        }
    }

    /// Median height of each line (NaN with under a quarter of its nodes valid). Every node
    /// counts, parts too: the blade spreads over both, and a powder-only median would shift
    /// wherever a line starts or stops crossing a part.
    fn profile(&self, z: &[f32]) -> Vec<f32> {
        let along = self.along_len();
        (0..self.across_len())
            .into_par_iter()
            .map(|a| {
                let mut v: Vec<f32> = (0..along)
                    .map(|t| self.node(t, a))
                    .filter(|&k| z[k].is_finite())
                    .map(|k| z[k])
                    .collect();
                if v.len() * 4 < along {
                    f32::NAN
                } else {
                    median(&mut v)
                }
            })
            .collect()
    }
}

/// The narrow part of a profile: the profile minus a robust smooth background (a running
/// median, then twice a local quadratic fit over the values that are not outliers, so the
/// background follows broad curvature without following lines).
fn detrend(p: &[f32], half: usize) -> Vec<f32> {
    let n = p.len();
    let half = half.max(2);
    let mut bg: Vec<f32> = (0..n)
        .map(|j| {
            let mut w: Vec<f32> = p[j.saturating_sub(half)..(j + half + 1).min(n)]
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .collect();
            median(&mut w)
        })
        .collect();
    for _ in 0..2 {
        let res: Vec<f32> = p.iter().zip(&bg).map(|(a, b)| a - b).collect();
        let cut = (3.0 * robust_sigma(&res, 1)).max(1.0) as f32;
        let keep: Vec<bool> = res
            .iter()
            .map(|r| r.is_finite() && r.abs() <= cut)
            .collect();
        let next: Vec<f32> = (0..n)
            .map(|j| {
                // Weighted least squares of a + b u + c u^2, u = k - j, tricube weights.
                let mut m = [[0.0f64; 3]; 3];
                let mut rhs = [0.0f64; 3];
                let mut count = 0;
                for k in j.saturating_sub(half)..(j + half + 1).min(n) {
                    if !keep[k] {
                        continue;
                    }
                    let u = (k as f64 - j as f64) / (half as f64 + 1.0);
                    let w = (1.0 - u.abs().powi(3)).powi(3);
                    let basis = [1.0, u, u * u];
                    for r in 0..3 {
                        for c in 0..3 {
                            m[r][c] += w * basis[r] * basis[c];
                        }
                        rhs[r] += w * basis[r] * p[k] as f64;
                    }
                    count += 1;
                }
                if count < 6 {
                    return bg[j];
                }
                solve3(m, rhs).map_or(bg[j], |x| x[0] as f32)
            })
            .collect();
        bg = next;
    }
    p.iter().zip(&bg).map(|(a, b)| a - b).collect()
}

/// Solves a 3 x 3 system by Cramer's rule; `None` when it is (nearly) singular.
fn solve3(m: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |a: [[f64; 3]; 3]| {
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    };
    let d = det(m);
    let scale = m[0][0].abs().max(1e-300);
    if d.abs() < 1e-12 * scale * scale * scale {
        return None;
    }
    let mut x = [0.0; 3];
    for (c, xc) in x.iter_mut().enumerate() {
        let mut a = m;
        for r in 0..3 {
            a[r][c] = b[r];
        }
        *xc = det(a) / d;
    }
    Some(x)
}

/// Peaks of `sign * v` at least `thr`, each the largest within `reach` entries.
fn peaks(v: &[f32], sign: f32, thr: f32, reach: usize) -> Vec<usize> {
    let n = v.len();
    (0..n)
        .filter(|&j| {
            let x = sign * v[j];
            if !(x.is_finite() && x >= thr) {
                return false;
            }
            (j.saturating_sub(reach)..(j + reach + 1).min(n)).all(|k| {
                let y = sign * v[k];
                !(y.is_finite() && (y > x || (y == x && k < j)))
            })
        })
        .collect()
}

/// Sub-sample peak position by a parabola through the neighbours.
fn refine(v: &[f32], j: usize) -> f64 {
    if j == 0 || j + 1 >= v.len() {
        return j as f64;
    }
    let (a, b, c) = (v[j - 1] as f64, v[j] as f64, v[j + 1] as f64);
    let den = a - 2.0 * b + c;
    if !(a.is_finite() && c.is_finite()) || den.abs() < 1e-12 {
        return j as f64;
    }
    j as f64 + (0.5 * (a - c) / den).clamp(-0.5, 0.5)
}

/// How far each entry stands off both of its neighbourhoods: `v[j]` minus the median of
/// `v[j-outer..=j-gap]`, and minus the median of `v[j+gap..=j+outer]`; where both have the
/// same sign, the smaller in size, else 0. A line stands off both sides; the edge of a step
/// (a row where the parts the line crosses change) stands off one side only.
fn two_sided(v: &[f32], gap: usize, outer: usize) -> Vec<f32> {
    let n = v.len();
    (0..n)
        .map(|j| {
            let x = v[j];
            if !x.is_finite() {
                return f32::NAN;
            }
            let side = |lo: usize, hi: usize| {
                let mut w: Vec<f32> = v[lo..hi]
                    .iter()
                    .copied()
                    .filter(|y| y.is_finite())
                    .collect();
                if w.len() < 2 {
                    f32::NAN
                } else {
                    median(&mut w)
                }
            };
            let left = if j >= gap {
                side(j.saturating_sub(outer), j + 1 - gap)
            } else {
                f32::NAN
            };
            let right = if j + gap < n {
                side(j + gap, (j + outer + 1).min(n))
            } else {
                f32::NAN
            };
            let (a, b) = match (left.is_finite(), right.is_finite()) {
                (true, true) => (x - left, x - right),
                (true, false) => (x - left, x - left),
                (false, true) => (x - right, x - right),
                (false, false) => return f32::NAN,
            };
            if a.signum() != b.signum() {
                0.0
            } else if a.abs() < b.abs() {
                a
            } else {
                b
            }
        })
        .collect()
}

/// Half width (entries) at half maximum around a peak.
fn half_width(v: &[f32], j: usize) -> usize {
    let h = 0.5 * v[j].abs();
    let s = v[j].signum();
    let mut lo = j;
    while lo > 0 && (s * v[lo - 1]).is_finite() && s * v[lo - 1] > h {
        lo -= 1;
    }
    let mut hi = j;
    while hi + 1 < v.len() && (s * v[hi + 1]).is_finite() && s * v[hi + 1] > h {
        hi += 1;
    }
    ((hi - lo) / 2).max(1)
}

// ---------------------------------------------------------------------------------------------
// Part lifting

/// Largest [`Patch::change`] a lifted region tolerates.
const MAX_GEOMETRY_CHANGE: f64 = 0.25;

/// The part mask around a region as it was before the region rose.
#[derive(Debug)]
struct Patch {
    i0: usize,
    i1: usize,
    j0: usize,
    j1: usize,
    mask: Vec<bool>,
}

impl Patch {
    fn around(nodes: &[usize], mask: &[bool], nx: usize, ny: usize, margin: usize) -> Patch {
        let (mut i0, mut i1, mut j0, mut j1) = (usize::MAX, 0, usize::MAX, 0);
        for &k in nodes {
            i0 = i0.min(k % nx);
            i1 = i1.max(k % nx);
            j0 = j0.min(k / nx);
            j1 = j1.max(k / nx);
        }
        let (i0, j0) = (i0.saturating_sub(margin), j0.saturating_sub(margin));
        let (i1, j1) = ((i1 + margin).min(nx - 1), (j1 + margin).min(ny - 1));
        let mut m = Vec::with_capacity((i1 - i0 + 1) * (j1 - j0 + 1));
        for j in j0..=j1 {
            m.extend_from_slice(&mask[j * nx + i0..=j * nx + i1]);
        }
        Patch {
            i0,
            i1,
            j0,
            j1,
            mask: m,
        }
    }

    /// Nodes whose class changed since, over the part-edge nodes now in the patch: near 0
    /// for a part that stays put (its edge flickers by a node here and there), large where
    /// parts move or change shape.
    fn change(&self, now: &[bool], depth_now: &[u8], nx: usize) -> f64 {
        let (mut changed, mut edge) = (0usize, 0usize);
        let w = self.i1 - self.i0 + 1;
        for j in self.j0..=self.j1 {
            for i in self.i0..=self.i1 {
                let k = j * nx + i;
                if now[k] != self.mask[(j - self.j0) * w + i - self.i0] {
                    changed += 1;
                }
                if depth_now[k] == 1 {
                    edge += 1;
                }
            }
        }
        changed as f64 / edge.max(4) as f64
    }
}

struct LiftTrack {
    /// The part mask around it before it rose (part surface only).
    patch: Option<Patch>,
    nodes: Vec<usize>,
    /// Each node's level before the region rose.
    base: Vec<f32>,
    /// (layer, flag) per layer the region was up.
    flags: Vec<Flag>,
    active: bool,
}

struct LiftState {
    masks: VecDeque<Vec<u8>>,
    consensus: VecDeque<Vec<bool>>,
    depths: VecDeque<Vec<u8>>,
    /// The part surface (densification deficit) and the powder surface.
    part: Riser,
    powder: Riser,
}

/// The part geometry now and before, for telling lifting from parts that move.
struct Geometry<'a> {
    now: &'a [bool],
    depth: &'a [u8],
    before: Option<&'a [bool]>,
}

/// Thresholds of one layer's rise tracking.
struct Rise {
    onset_um: f64,
    keep_um: f64,
    min_nodes: usize,
    margin: usize,
    grid: Grid,
}

/// Regions of a surface map that rise against each node's own history and stay up.
struct Riser {
    history: VecDeque<Vec<f32>>,
    tracks: Vec<LiftTrack>,
    /// Per node: the active track it belongs to (>= 0), or none.
    owner: Vec<i32>,
}

impl Riser {
    fn new(n: usize) -> Riser {
        Riser {
            history: VecDeque::new(),
            tracks: Vec::new(),
            owner: vec![-1; n],
        }
    }

    fn push(&mut self, s: Vec<f32>, history: usize) {
        self.history.push_back(s);
        while self.history.len() > history.max(2) {
            self.history.pop_front();
        }
    }

    /// Follows the regions already up and starts new ones; returns the noise of the change
    /// (`None` before there are two layers of history).
    fn step(
        &mut self,
        layer: u32,
        s: &[f32],
        geo: Option<Geometry<'_>>,
        rise: &Rise,
    ) -> Option<f64> {
        if self.history.len() < 2 {
            return None;
        }
        let grid = rise.grid;
        let (nx, ny) = (grid.nx, grid.ny);
        let history = &self.history;
        let base: Vec<f32> = (0..nx * ny)
            .into_par_iter()
            .map(|k| {
                if !s[k].is_finite() {
                    return f32::NAN;
                }
                // The upper quartile: a dip in the history (a pocket, a gouge) must not make
                // the level it is measured against low.
                let mut v: Vec<f32> = history
                    .iter()
                    .map(|h| h[k])
                    .filter(|x| x.is_finite())
                    .collect();
                if v.len() < 2 {
                    return f32::NAN;
                }
                v.sort_unstable_by(f32::total_cmp);
                crate::analysis::stats::percentile_sorted(&v, 75.0) as f32
            })
            .collect();
        let change: Vec<f32> = s.iter().zip(&base).map(|(a, b)| a - b).collect();
        let sigma = robust_sigma(&change, 3);
        let keep = rise.keep_um.max(4.0 * sigma) as f32;
        let onset = rise.onset_um.max(5.0 * sigma) as f32;
        // Regions already up: still up against the level they rose from?
        for (t_idx, t) in self.tracks.iter_mut().enumerate() {
            if !t.active {
                continue;
            }
            let vals: Vec<(usize, f32)> = t
                .nodes
                .iter()
                .zip(&t.base)
                .map(|(&k, &b)| (k, s[k] - b))
                .filter(|(_, v)| v.is_finite())
                .collect();
            let mut vs: Vec<f32> = vals.iter().map(|x| x.1).collect();
            let same_parts = match (&t.patch, &geo) {
                (Some(p), Some(g)) => p.change(g.now, g.depth, nx) <= MAX_GEOMETRY_CHANGE,
                _ => true,
            };
            let up = vs.len() * 10 >= t.nodes.len() * 3 && median(&mut vs) > keep && same_parts;
            if !up {
                t.active = false;
                for &k in &t.nodes {
                    self.owner[k] = -2 - t_idx as i32;
                }
                continue;
            }
            t.flags.push(lift_flag(&grid, layer, &vals, keep, sigma));
        }
        // New regions rising.
        let rising: Vec<bool> = change.iter().map(|&c| c.is_finite() && c > onset).collect();
        for comp in components(&rising, nx, ny) {
            if comp.len() < rise.min_nodes {
                continue;
            }
            let joined = comp
                .iter()
                .find_map(|&k| (self.owner[k] >= 0).then_some(self.owner[k] as usize));
            if let Some(idx) = joined {
                let t = &mut self.tracks[idx];
                for &k in &comp {
                    if self.owner[k] < 0 {
                        self.owner[k] = idx as i32;
                        t.nodes.push(k);
                        t.base.push(base[k]);
                    }
                }
                continue;
            }
            // Rising because the parts around it moved is no lifting.
            let patch = match &geo {
                Some(g) => {
                    let Some(before) = g.before else {
                        continue;
                    };
                    let p = Patch::around(&comp, before, nx, ny, rise.margin);
                    if p.change(g.now, g.depth, nx) > MAX_GEOMETRY_CHANGE {
                        continue;
                    }
                    Some(p)
                }
                None => None,
            };
            // A place that rose and fell before may rise again: a new region.
            let idx = self.tracks.len();
            let vals: Vec<(usize, f32)> = comp.iter().map(|&k| (k, change[k])).collect();
            for &k in &comp {
                self.owner[k] = idx as i32;
            }
            self.tracks.push(LiftTrack {
                patch,
                base: comp.iter().map(|&k| base[k]).collect(),
                nodes: comp,
                flags: vec![lift_flag(&grid, layer, &vals, keep, sigma)],
                active: true,
            });
        }
        Some(sigma)
    }

    /// The tracks up for at least `min_layers` layers.
    fn confirmed(&self, min_layers: u32) -> impl Iterator<Item = &LiftTrack> {
        self.tracks
            .iter()
            .filter(move |t| t.flags.len() >= min_layers.max(1) as usize)
    }
}

// ---------------------------------------------------------------------------------------------
// The detector

/// The spread axis of a store's build (X when the manifest does not say).
pub fn spread_axis(store: &Store) -> Axis {
    serde_json::from_value::<Manifest>(store.header().manifest.clone())
        .map(|m| m.spread.axis)
        .unwrap_or(Axis::X)
}

/// Runs every detector over the store's layers, one layer at a time. `tick` is called after
/// each layer with its number.
pub fn detect(
    store: &Store,
    params: &DetectParams,
    tick: &dyn Fn(u32),
) -> Result<Detection, StoreError> {
    let mut detector = Detector::new(store.header().grid, spread_axis(store), params);
    for &layer in store.layers() {
        detector.push_stored(store, layer)?;
        tick(layer);
    }
    Ok(detector.detection())
}

/// Sizes in grid nodes the thresholds in mm come to.
#[derive(Debug, Clone, Copy)]
struct Sizes {
    pocket_radius: usize,
    level_radius: usize,
    line_half: usize,
    min_pocket_nodes: usize,
}

/// The detectors as a build grows, a layer at a time (what `watch` keeps between layers).
///
/// Carried from layer to layer: each layer's line profile (one value per line across the
/// spread) with the line detectors' final per-layer results, its noise levels and its
/// flags; the lifting state of the last `params.lift_history` layers (masks, part
/// consensus, edge depths, surface history) and the regions being tracked. A layer's maps
/// are read once and dropped, and the line detectors rework only the last few layers (see
/// `lines.rs`), so neither [`Detector::push`] nor [`Detector::detection`] does more work on
/// layer 500 than on layer 50.
pub struct Detector {
    params: DetectParams,
    grid: Grid,
    axis: Axis,
    lines: Lines,
    sizes: Sizes,
    rise: Rise,
    layers: Vec<u32>,
    line_track: lines::LineTrack,
    noise: Vec<LayerNoise>,
    /// Pocket flags; lifting and line flags are made by [`Detector::detection`].
    flags: Vec<Flag>,
    lift: LiftState,
}

impl Detector {
    pub fn new(grid: Grid, axis: Axis, params: &DetectParams) -> Detector {
        let (nx, ny) = (grid.nx, grid.ny);
        let sp = grid.spacing_mm;
        let node_area = sp * sp;
        let nodes = |mm: f64, min: usize| ((mm / sp).round() as usize).max(min);
        let area_nodes = |mm2: f64| (mm2 / node_area).ceil().max(1.0) as usize;
        Detector {
            params: params.clone(),
            grid,
            axis,
            lines: Lines { axis, nx, ny },
            sizes: Sizes {
                pocket_radius: nodes(params.pocket_background_mm, 3),
                level_radius: nodes(params.lift_level_mm, 2),
                line_half: nodes(params.line_background_mm, 3),
                min_pocket_nodes: area_nodes(params.pocket_min_area_mm2),
            },
            rise: Rise {
                onset_um: params.lift_onset_um,
                keep_um: params.lift_keep_um,
                min_nodes: area_nodes(params.lift_min_area_mm2),
                margin: nodes(1.0, 2),
                grid,
            },
            layers: Vec::new(),
            line_track: lines::LineTrack::new(grid, axis, params),
            noise: Vec::new(),
            flags: Vec::new(),
            lift: LiftState {
                masks: VecDeque::new(),
                consensus: VecDeque::new(),
                depths: VecDeque::new(),
                part: Riser::new(nx * ny),
                powder: Riser::new(nx * ny),
            },
        }
    }

    /// The layers pushed so far.
    pub fn layers(&self) -> &[u32] {
        &self.layers
    }

    /// [`Detector::push`] with the layer's surfaces and geometry read from `store`.
    pub fn push_stored(&mut self, store: &Store, layer: u32) -> Result<(), StoreError> {
        let um = |c: Channel| -> Result<Vec<f32>, StoreError> {
            Ok(store
                .read_map(c, layer)?
                .data
                .iter()
                .map(|v| v * 1000.0)
                .collect())
        };
        let (zu, zf) = (um(Channel::Unfused)?, um(Channel::Fused)?);
        let geometry = store.read_geometry(layer)?.data;
        self.push(layer, &zu, &zf, geometry);
        Ok(())
    }

    /// Adds the next layer: its unfused and fused surfaces (um) and its geometry mask, on
    /// the detector's grid. Layers come in ascending order.
    pub fn push(&mut self, layer: u32, zu: &[f32], zf: &[f32], geometry: Vec<u8>) {
        // Lines: the profile along the spread and its narrow part.
        let profile = self.lines.profile(zu);
        let residual = detrend(&profile, self.sizes.line_half);
        let line_sigma = robust_sigma(&residual, 1);
        let (rel, pocket_sigma) = self.pockets(layer, zu, &residual);
        let (lift_sigma, powder_sigma) = self.lifting(layer, zu, zf, &rel, geometry);
        self.noise.push(LayerNoise {
            layer,
            line_um: line_sigma,
            pocket_um: pocket_sigma,
            lift_um: lift_sigma,
            powder_rise_um: powder_sigma,
        });
        self.line_track.push(layer, residual, line_sigma);
        self.layers.push(layer);
    }

    /// Flags the low-powder pockets of one layer; returns the unfused surface against its
    /// background (lines taken out) and its noise.
    fn pockets(&mut self, layer: u32, zu: &[f32], residual: &[f32]) -> (Vec<f32>, f64) {
        let (grid, lines, params) = (self.grid, self.lines, &self.params);
        let (nx, ny) = (grid.nx, grid.ny);
        let sp = grid.spacing_mm;
        let node_area = sp * sp;
        let (pocket_radius, min_pocket_nodes) =
            (self.sizes.pocket_radius, self.sizes.min_pocket_nodes);
        let flags = &mut self.flags;
        let valid: Vec<bool> = zu.iter().map(|v| v.is_finite()).collect();
        let level = smooth_level(zu, &valid, nx, ny, 4, pocket_radius, 20);
        let rel: Vec<f32> = (0..nx * ny)
            .map(|k| {
                let r = residual[lines.across_of(k)];
                zu[k] - level[k] - if r.is_finite() { r } else { 0.0 }
            })
            .collect();
        let pocket_sigma = robust_sigma(&rel, 7);
        let low: Vec<bool> = rel
            .iter()
            .map(|&v| v < -params.pocket_depth_um as f32)
            .collect();
        for comp in components(&low, nx, ny) {
            if comp.len() < min_pocket_nodes {
                continue;
            }
            let (mut i0, mut i1, mut j0, mut j1) = (usize::MAX, 0, usize::MAX, 0);
            let (mut wx, mut wy, mut ws) = (0.0f64, 0.0f64, 0.0f64);
            let mut deepest = 0.0f32;
            for &k in &comp {
                let (i, j) = (k % nx, k / nx);
                i0 = i0.min(i);
                i1 = i1.max(i);
                j0 = j0.min(j);
                j1 = j1.max(j);
                let w = (-rel[k]) as f64;
                wx += w * i as f64;
                wy += w * j as f64;
                ws += w;
                deepest = deepest.min(rel[k]);
            }
            let (ex, ey) = ((i1 - i0 + 1) as f64 * sp, (j1 - j0 + 1) as f64 * sp);
            let area = comp.len() as f64 * node_area;
            let compact =
                ex.max(ey) / ex.min(ey) <= 6.0 && area / (ex * ey) >= 0.2 && ex.max(ey) <= 25.0;
            if !compact {
                continue;
            }
            flags.push(Flag {
                kind: Kind::Pocket,
                layer,
                x_mm: grid.x_mm(0) + wx / ws * sp,
                y_mm: grid.y_mm(0) + wy / ws * sp,
                bbox_mm: [grid.x_mm(i0), grid.x_mm(i1), grid.y_mm(j0), grid.y_mm(j1)],
                amplitude_um: deepest as f64,
                area_mm2: area,
                score: if pocket_sigma > 0.0 {
                    -deepest as f64 / pocket_sigma
                } else {
                    0.0
                },
            });
        }

        (rel, pocket_sigma)
    }

    /// Follows part lifting on the part surface and rises of the powder surface; returns
    /// the noise of each (`None` before there is history).
    fn lifting(
        &mut self,
        layer: u32,
        zu: &[f32],
        zf: &[f32],
        rel: &[f32],
        geometry: Vec<u8>,
    ) -> (Option<f64>, Option<f64>) {
        let (grid, params, rise) = (self.grid, &self.params, &self.rise);
        let (nx, ny) = (grid.nx, grid.ny);
        let sp = grid.spacing_mm;
        let level_radius = self.sizes.level_radius;
        let lift = &mut self.lift;
        // Lifting: densification against its local level in parts, against its own history.
        lift.masks.push_back(geometry.clone());
        let votes = lift.masks.len();
        // Where parts move (a turbine's blades turn), a node's densification changes with its
        // place in the part, not with lifting: such places are left out. Static edges only
        // flicker by a node.
        let moved = match lift.masks.front() {
            Some(oldest) if votes >= 3 => {
                let changed: Vec<bool> = oldest
                    .iter()
                    .zip(&geometry)
                    .map(|(a, b)| (*a != 0) != (*b != 0))
                    .collect();
                let radius = ((1.0 / sp).round() as usize).max(2);
                let side = 2 * radius + 1;
                box_count(&changed, nx, ny, radius)
                    .into_iter()
                    .map(|c| c * 5 > side * side)
                    .collect()
            }
            _ => vec![false; nx * ny],
        };
        let consensus: Vec<bool> = (0..nx * ny)
            .map(|k| 2 * lift.masks.iter().filter(|m| m[k] != 0).count() > votes)
            .collect();
        // Densification falls towards a part's edge: a node whose edge came closer (a part
        // beside it shrank or moved away) is no lifting either.
        let depth = edge_depth(&consensus, nx, ny, 8);
        let shallower: Vec<bool> = (0..nx * ny)
            .map(|k| {
                lift.depths
                    .iter()
                    .any(|d| d[k] > depth[k].saturating_add(1))
            })
            .collect();
        let part_ok: Vec<bool> = (0..nx * ny)
            .map(|k| {
                geometry[k] != 0
                    && consensus[k]
                    && !moved[k]
                    && !shallower[k]
                    && zu[k].is_finite()
                    && zf[k].is_finite()
            })
            .collect();
        let dens: Vec<f32> = zu.iter().zip(zf).map(|(u, f)| u - f).collect();
        let dlevel = smooth_level(&dens, &part_ok, nx, ny, 3, level_radius, 12);
        let elev: Vec<f32> = (0..nx * ny)
            .map(|k| {
                if part_ok[k] {
                    dlevel[k] - dens[k]
                } else {
                    f32::NAN
                }
            })
            .collect();
        let s = smooth3(&elev, nx, ny);
        let lift_sigma = lift.part.step(
            layer,
            &s,
            Some(Geometry {
                now: &consensus,
                depth: &depth,
                before: lift.consensus.front().map(|v| v.as_slice()),
            }),
            rise,
        );
        // The powder surface rising and staying up (over a lifted part, or a heap).
        let up: Vec<f32> = smooth3(rel, nx, ny);
        let powder_sigma = lift.powder.step(layer, &up, None, rise);
        lift.powder.push(up, params.lift_history);
        lift.part.push(s, params.lift_history);
        lift.depths.push_back(depth);
        lift.consensus.push_back(consensus);
        while lift.consensus.len() > params.lift_history.max(2) {
            lift.consensus.pop_front();
        }
        while lift.depths.len() > params.lift_history.max(2) {
            lift.depths.pop_front();
        }
        while lift.masks.len() > params.lift_history.max(2) + 1 {
            lift.masks.pop_front();
        }

        (lift_sigma, powder_sigma)
    }

    /// Everything found in the layers pushed so far.
    pub fn detection(&self) -> Detection {
        let mut flags = self.flags.clone();
        let lifted = self.lifted();
        for t in &lifted {
            flags.extend(t.flags.iter().cloned());
        }
        flags.extend(self.line_track.flags());
        flags.sort_by(|a, b| {
            (a.kind, a.layer)
                .cmp(&(b.kind, b.layer))
                .then(a.y_mm.total_cmp(&b.y_mm))
                .then(a.x_mm.total_cmp(&b.x_mm))
        });
        let anomalies = group(&flags, self.axis, &lifted);
        Detection {
            spread_axis: match self.axis {
                Axis::X => "x".into(),
                Axis::Y => "y".into(),
            },
            layers: self.layers.clone(),
            params: self.params.clone(),
            noise: self.noise.clone(),
            flags,
            anomalies,
        }
    }

    /// Lifting: regions up for enough consecutive layers, on the part surface; on the
    /// powder surface where no part region already explains it.
    fn lifted(&self) -> Vec<&LiftTrack> {
        let (lift, params) = (&self.lift, &self.params);
        let mut lifted: Vec<&LiftTrack> = lift.part.confirmed(params.lift_min_layers).collect();
        let near = |a: &[f64; 4], b: &[f64; 4]| {
            a[0] - 1.5 <= b[1] && b[0] - 1.5 <= a[1] && a[2] - 1.5 <= b[3] && b[2] - 1.5 <= a[3]
        };
        let part_boxes: Vec<[f64; 4]> = lifted.iter().filter_map(|t| track_bbox(t)).collect();
        for t in lift.powder.confirmed(params.lift_min_layers) {
            if let Some(b) = track_bbox(t)
                && !part_boxes.iter().any(|p| near(p, &b))
            {
                lifted.push(t);
            }
        }

        lifted
    }
}

/// The union of a track's flagged boxes.
fn track_bbox(t: &LiftTrack) -> Option<[f64; 4]> {
    let first = t.flags.first()?.bbox_mm;
    Some(t.flags.iter().fold(first, |b, f| {
        [
            b[0].min(f.bbox_mm[0]),
            b[1].max(f.bbox_mm[1]),
            b[2].min(f.bbox_mm[2]),
            b[3].max(f.bbox_mm[3]),
        ]
    }))
}

fn lift_flag(grid: &Grid, layer: u32, vals: &[(usize, f32)], keep: f32, sigma: f64) -> Flag {
    let nx = grid.nx;
    let (mut best_k, mut best) = (vals.first().map_or(0, |v| v.0), f32::NEG_INFINITY);
    let (mut i0, mut i1, mut j0, mut j1) = (usize::MAX, 0, usize::MAX, 0);
    let mut count = 0usize;
    for &(k, v) in vals {
        if v > best {
            best = v;
            best_k = k;
        }
        if v > keep {
            let (i, j) = (k % nx, k / nx);
            i0 = i0.min(i);
            i1 = i1.max(i);
            j0 = j0.min(j);
            j1 = j1.max(j);
            count += 1;
        }
    }
    let (bi, bj) = (best_k % nx, best_k / nx);
    if count == 0 {
        (i0, i1, j0, j1) = (bi, bi, bj, bj);
    }
    Flag {
        kind: Kind::Lifting,
        layer,
        x_mm: grid.x_mm(bi),
        y_mm: grid.y_mm(bj),
        bbox_mm: [grid.x_mm(i0), grid.x_mm(i1), grid.y_mm(j0), grid.y_mm(j1)],
        amplitude_um: best.max(0.0) as f64,
        area_mm2: count as f64 * grid.spacing_mm * grid.spacing_mm,
        score: if sigma > 0.0 {
            best.max(0.0) as f64 / sigma
        } else {
            0.0
        },
    }
}

fn anomaly_of(kind: Kind, flags: &[&Flag]) -> Option<Anomaly> {
    let strongest = flags
        .iter()
        .max_by(|a, b| a.amplitude_um.abs().total_cmp(&b.amplitude_um.abs()))?;
    let mut layers: Vec<u32> = flags.iter().map(|f| f.layer).collect();
    layers.sort_unstable();
    layers.dedup();
    let bbox = flags
        .iter()
        .fold([f64::MAX, f64::MIN, f64::MAX, f64::MIN], |b, f| {
            [
                b[0].min(f.bbox_mm[0]),
                b[1].max(f.bbox_mm[1]),
                b[2].min(f.bbox_mm[2]),
                b[3].max(f.bbox_mm[3]),
            ]
        });
    Some(Anomaly {
        kind,
        first_layer: *layers.first()?,
        last_layer: *layers.last()?,
        layers,
        x_mm: strongest.x_mm,
        y_mm: strongest.y_mm,
        bbox_mm: bbox,
        amplitude_um: strongest.amplitude_um,
        score: flags.iter().map(|f| f.score).fold(0.0, f64::max),
    })
}

/// Groups flags into anomalies: lines by place across layers, lifting by region, pockets
/// one by one.
fn group(flags: &[Flag], axis: Axis, tracks: &[&LiftTrack]) -> Vec<Anomaly> {
    let mut out = Vec::new();
    let across = |f: &Flag| match axis {
        Axis::X => f.y_mm,
        Axis::Y => f.x_mm,
    };
    for kind in [Kind::Streak, Kind::Gouge] {
        let mut fs: Vec<&Flag> = flags.iter().filter(|f| f.kind == kind).collect();
        fs.sort_by(|a, b| across(a).total_cmp(&across(b)));
        let mut cluster: Vec<&Flag> = Vec::new();
        let mut centre = f64::NAN;
        for f in fs {
            let c = across(f);
            if !cluster.is_empty() && (c - centre).abs() > 1.0 {
                out.extend(anomaly_of(kind, &cluster));
                cluster.clear();
            }
            cluster.push(f);
            let n = cluster.len() as f64;
            centre = if n == 1.0 {
                c
            } else {
                centre + (c - centre) / n
            };
        }
        out.extend(anomaly_of(kind, &cluster));
    }
    for t in tracks {
        let refs: Vec<&Flag> = t.flags.iter().collect();
        out.extend(anomaly_of(Kind::Lifting, &refs));
    }
    for f in flags.iter().filter(|f| f.kind == Kind::Pocket) {
        out.extend(anomaly_of(Kind::Pocket, &[f]));
    }
    out.sort_by(|a, b| {
        (a.kind, a.first_layer)
            .cmp(&(b.kind, b.first_layer))
            .then(a.y_mm.total_cmp(&b.y_mm))
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;
    use stereoct_ingest::store::{LayerData, StoreHeader};
    use stereoct_ingest::{Map2, Mask2};

    const NX: usize = 100;
    const NY: usize = 80;

    /// A powder-only store (no parts, spread along x: a line is a grid row) whose unfused
    /// surface is `z_um(layer, i, j)`; the fused surface sits 30 um below it.
    fn store_of(
        dir: &std::path::Path,
        layers: u32,
        z_um: impl Fn(u32, usize, usize) -> f32,
    ) -> Store {
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.24,
            nx: NX,
            ny: NY,
        };
        let header = StoreHeader {
            grid,
            layer_spacing_mm: 0.06,
            first_layer: 1,
            manifest: json!({}),
            calibration: json!({}),
        };
        let mut store = Store::create(&dir.join("s.zarr"), header, false).unwrap();
        for layer in 1..=layers {
            let mut unfused = Map2::nan(&grid);
            for j in 0..NY {
                for i in 0..NX {
                    unfused.set(i, j, z_um(layer, i, j) / 1000.0);
                }
            }
            let nan = Map2::nan(&grid);
            let data = LayerData {
                layer,
                fused: unfused.zip_with(&unfused, |u, _| u - 0.03),
                unfused,
                thickness: nan.clone(),
                densification: nan.clone(),
                fused_thickness: nan.clone(),
                height: nan,
                geometry: Mask2 {
                    nx: NX,
                    ny: NY,
                    data: vec![0; NX * NY],
                },
            };
            store.write_layer(&data, json!(null)).unwrap();
        }
        store
    }

    /// Deterministic noise in [-1, 1) for a (layer, line) pair.
    fn noise(layer: u32, j: usize) -> f32 {
        let mut h = (layer as u64) << 32 | j as u64;
        h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        h ^= h >> 31;
        (h >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }

    /// The rows (grid j) flagged as `kind` in some layer.
    fn rows_flagged(d: &Detection, kind: Kind) -> Vec<usize> {
        let mut v: Vec<usize> = d
            .flags_of(kind)
            .map(|f| (f.y_mm / 0.24).round() as usize)
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    fn run(store: &Store, params: &DetectParams) -> Detection {
        detect(store, params, &|_| {}).unwrap()
    }

    /// A deterministic value in [0, 1) per index, for generic test data.
    fn hash01(k: usize) -> f32 {
        noise(7, k) * 0.5 + 0.5
    }

    /// Median by sorting: the textbook definition the helpers are held to.
    fn sorted_median(v: &[f32]) -> f32 {
        let mut w = v.to_vec();
        w.sort_by(f32::total_cmp);
        let n = w.len();
        if n % 2 == 1 {
            w[n / 2]
        } else {
            0.5 * (w[n / 2 - 1] + w[n / 2])
        }
    }

    #[test]
    fn ranges_text_of_unsorted_repeated_layers() {
        assert_eq!(layer_ranges(&[9, 3, 2, 3, 5, 4, 10]), "2-5, 9-10");
        assert_eq!(layer_ranges(&[1, 3]), "1, 3");
    }

    #[test]
    fn median_of_unsorted_even_and_odd_sets() {
        assert_eq!(median(&mut [10.0, 1.0, 7.0, 3.0]), 5.0);
        assert_eq!(median(&mut [9.0, -1.0, 4.0, 8.0, 0.0]), 4.0);
        assert_eq!(median(&mut [6.0]), 6.0);
        assert_eq!(median(&mut [6.0, 2.0]), 4.0);
    }

    #[test]
    fn robust_sigma_needs_three_values_and_samples_every_stride() {
        // |x - 1| = [1, 0, 4]: median 1.
        assert!((robust_sigma(&[0.0, 1.0, 5.0], 1) - 1.4826).abs() < 1e-6);
        assert_eq!(robust_sigma(&[0.0, 5.0], 1), 0.0);
        assert_eq!(robust_sigma(&[0.0, f32::NAN, 5.0], 1), 0.0);
        // Every second value is [0, 1, 5] again; all six would give a larger spread.
        let v = [0.0f32, 100.0, 1.0, 100.0, 5.0, 100.0];
        assert!((robust_sigma(&v, 2) - 1.4826).abs() < 1e-6);
    }

    #[test]
    fn smooth_level_is_the_windowed_median_on_the_lattice_and_bilinear_between() {
        let (nx, ny, step, radius) = (23usize, 17usize, 4usize, 3usize);
        let data: Vec<f32> = (0..nx * ny).map(|k| 100.0 * hash01(k)).collect();
        let valid: Vec<bool> = (0..nx * ny).map(|k| k % 7 != 3 && k % 11 != 5).collect();
        let valid_in = |ci: usize, cj: usize| -> Vec<f32> {
            let mut v = Vec::new();
            for j in 0..ny {
                for i in 0..nx {
                    let k = j * nx + i;
                    if i.abs_diff(ci) <= radius && j.abs_diff(cj) <= radius && valid[k] {
                        v.push(data[k]);
                    }
                }
            }
            v
        };
        // The corner window holds exactly `min_count` valid nodes: it must still count.
        let min_count = valid_in(0, 0).len();
        let out = smooth_level(&data, &valid, nx, ny, step, radius, min_count);
        let coarse = |ci: usize, cj: usize| {
            let v = valid_in(ci, cj);
            if v.len() < min_count {
                f32::NAN
            } else {
                sorted_median(&v)
            }
        };
        assert!(coarse(0, 0).is_finite());
        let mut checked = 0;
        for cj in (0..ny).step_by(step) {
            for ci in (0..nx).step_by(step) {
                let (want, got) = (coarse(ci, cj), out[cj * nx + ci]);
                if want.is_nan() {
                    assert!(got.is_nan(), "({ci}, {cj}): {got}");
                } else {
                    assert!((want - got).abs() < 1e-4, "({ci}, {cj}): {want} {got}");
                    checked += 1;
                }
            }
        }
        assert!(checked > 20);
        // Halfway along x, along y, and in the middle of a lattice cell.
        let mid_x = 0.5 * (coarse(4, 8) + coarse(8, 8));
        assert!((out[8 * nx + 6] - mid_x).abs() < 1e-4);
        let mid_y = 0.5 * (coarse(8, 4) + coarse(8, 8));
        assert!((out[6 * nx + 8] - mid_y).abs() < 1e-4);
        let quarter = 0.75 * coarse(4, 4) + 0.25 * coarse(8, 4);
        assert!((out[4 * nx + 5] - quarter).abs() < 1e-4);
        let centre = 0.25 * (coarse(4, 4) + coarse(8, 4) + coarse(4, 8) + coarse(8, 8));
        assert!((out[6 * nx + 6] - centre).abs() < 1e-4);
    }

    #[test]
    fn smooth3_is_the_mean_of_the_finite_neighbours() {
        let (nx, ny) = (7usize, 5usize);
        let data: Vec<f32> = (0..nx * ny)
            .map(|k| {
                if k % 6 == 2 {
                    f32::NAN
                } else {
                    10.0 * hash01(k)
                }
            })
            .collect();
        let out = smooth3(&data, nx, ny);
        for j in 0..ny {
            for i in 0..nx {
                let k = j * nx + i;
                if data[k].is_nan() {
                    assert!(out[k].is_nan());
                    continue;
                }
                let (mut s, mut n) = (0.0f32, 0);
                for jj in 0..ny {
                    for ii in 0..nx {
                        let v = data[jj * nx + ii];
                        if ii.abs_diff(i) <= 1 && jj.abs_diff(j) <= 1 && v.is_finite() {
                            s += v;
                            n += 1;
                        }
                    }
                }
                assert!((out[k] - s / n as f32).abs() < 1e-5, "({i}, {j})");
            }
        }
    }

    #[test]
    fn edge_depth_is_the_chessboard_distance_to_powder_or_the_border() {
        let (nx, ny) = (13usize, 9usize);
        let mask: Vec<bool> = (0..nx * ny)
            .map(|k| !matches!(k, 30 | 31 | 70 | 88))
            .collect();
        for cap in [3u8, 8] {
            let d = edge_depth(&mask, nx, ny, cap);
            for j in 0..ny {
                for i in 0..nx {
                    let k = j * nx + i;
                    let want = if !mask[k] {
                        0
                    } else {
                        // Outside the grid counts as powder.
                        let mut m = (i + 1).min(j + 1).min(nx - i).min(ny - j);
                        for (kk, &p) in mask.iter().enumerate() {
                            if !p {
                                m = m.min(i.abs_diff(kk % nx).max(j.abs_diff(kk / nx)));
                            }
                        }
                        m.min(cap as usize)
                    };
                    assert_eq!(d[k] as usize, want, "({i}, {j}) cap {cap}");
                }
            }
        }
    }

    #[test]
    fn box_count_counts_the_square_around_each_node() {
        let (nx, ny, r) = (11usize, 7usize, 2usize);
        let mask: Vec<bool> = (0..nx * ny).map(|k| hash01(k) > 0.6).collect();
        let c = box_count(&mask, nx, ny, r);
        for j in 0..ny {
            for i in 0..nx {
                let want = (0..nx * ny)
                    .filter(|&k| mask[k] && (k % nx).abs_diff(i) <= r && (k / nx).abs_diff(j) <= r)
                    .count();
                assert_eq!(c[j * nx + i], want, "({i}, {j})");
            }
        }
    }

    #[test]
    fn components_join_diagonal_neighbours_only() {
        // 6 x 4:  x . . . . x
        //         . x . . . x
        //         . . x . . .
        //         x . . . x x
        let on = [0usize, 5, 7, 11, 14, 18, 22, 23];
        let mask: Vec<bool> = (0..24).map(|k| on.contains(&k)).collect();
        let mut c: Vec<Vec<usize>> = components(&mask, 6, 4)
            .into_iter()
            .map(|mut v| {
                v.sort_unstable();
                v
            })
            .collect();
        c.sort();
        assert_eq!(c, vec![vec![0, 7, 14], vec![5, 11], vec![18], vec![22, 23]]);
    }

    #[test]
    fn lines_run_along_the_spread_axis() {
        // 8 x 3 grid; along x a line is a row, along y a column.
        let (nx, ny) = (8usize, 3usize);
        let lx = Lines {
            axis: Axis::X,
            nx,
            ny,
        };
        let ly = Lines {
            axis: Axis::Y,
            nx,
            ny,
        };
        assert_eq!((lx.across_len(), lx.along_len()), (3, 8));
        assert_eq!((ly.across_len(), ly.along_len()), (8, 3));
        assert_eq!(lx.node(5, 2), 2 * nx + 5);
        assert_eq!(ly.node(2, 5), 2 * nx + 5);
        assert_eq!(lx.across_of(2 * nx + 5), 2);
        assert_eq!(ly.across_of(2 * nx + 5), 5);
        // Value 10 j + i; row 1 has exactly a quarter of its nodes (2 of 8) valid, row 2 one.
        let z: Vec<f32> = (0..nx * ny)
            .map(|k| {
                let (i, j) = (k % nx, k / nx);
                if (j == 1 && i >= 2) || (j == 2 && i >= 1) {
                    f32::NAN
                } else {
                    (10 * j + i) as f32
                }
            })
            .collect();
        let px = lx.profile(&z);
        assert_eq!(px[0], 3.5);
        assert_eq!(px[1], 10.5);
        assert!(px[2].is_nan());
        // Columns have 3 nodes: 1 valid of 3 is under a quarter only when 4 x 1 < 3, never.
        let py = ly.profile(&z);
        assert_eq!(py[0], 10.0);
        assert_eq!(py[1], 6.0);
        assert_eq!(py[5], 5.0);
    }

    #[test]
    fn solve3_solves_and_refuses_singular_systems() {
        let m = [[1.0, 2.0, 3.0], [0.0, 1.0, 4.0], [5.0, 6.0, 0.0]];
        let x = solve3(m, [14.0, 14.0, 17.0]).unwrap();
        for (a, b) in x.iter().zip([1.0, 2.0, 3.0]) {
            assert!((a - b).abs() < 1e-9, "{x:?}");
        }
        let s = [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]];
        assert!(solve3(s, [1.0, 2.0, 3.0]).is_none());
    }

    #[test]
    fn peaks_reach_threshold_ties_and_sign() {
        let v = [0.0f32, 5.0, 3.0, 5.0, 0.0, 0.0, 4.0, 0.0, 2.0, 2.0, 0.0];
        assert_eq!(peaks(&v, 1.0, 4.0, 1), [1, 3, 6]);
        // Within reach 2 the second 5 has the first beside it: the earlier one wins a tie.
        assert_eq!(peaks(&v, 1.0, 4.0, 2), [1, 6]);
        assert_eq!(peaks(&v, 1.0, 2.0, 1), [1, 3, 6, 8]);
        let neg: Vec<f32> = v.iter().map(|x| -x).collect();
        assert_eq!(peaks(&neg, -1.0, 4.0, 1), [1, 3, 6]);
        assert!(peaks(&neg, 1.0, 0.5, 1).is_empty());
        let gaps = [f32::NAN, 6.0, f32::NAN, 1.0, f32::NAN];
        assert_eq!(peaks(&gaps, 1.0, 1.0, 1), [1, 3]);
    }

    #[test]
    fn refine_finds_the_vertex_of_a_parabola() {
        for s in [1.0f32, -1.0] {
            let v: Vec<f32> = (0..6).map(|x| s * -(x as f32 - 2.3).powi(2)).collect();
            assert!((refine(&v, 2) - 2.3).abs() < 1e-5, "{}", refine(&v, 2));
        }
        let v: Vec<f32> = (0..6).map(|x| -(x as f32 - 3.8).powi(2)).collect();
        assert!((refine(&v, 4) - 3.8).abs() < 1e-5);
        assert_eq!(refine(&v, 0), 0.0);
        assert_eq!(refine(&v, 5), 5.0);
        // Far off centre the shift stops at half an entry.
        assert_eq!(refine(&[0.0, 1.0, 100.0], 1), 0.5);
        assert_eq!(refine(&[100.0, 1.0, 0.0], 1), 1.5);
    }

    #[test]
    fn two_sided_takes_the_smaller_offset_from_both_neighbourhoods() {
        let (gap, outer) = (2usize, 5usize);
        let mut v: Vec<f32> = (0..20).map(|k| 20.0 * hash01(k) - 10.0).collect();
        v[9] = f32::NAN;
        let out = two_sided(&v, gap, outer);
        let side = |idx: Vec<usize>| -> Option<f32> {
            let w: Vec<f32> = idx
                .into_iter()
                .map(|i| v[i])
                .filter(|x| x.is_finite())
                .collect();
            (w.len() >= 2).then(|| sorted_median(&w))
        };
        for j in 0..v.len() {
            if v[j].is_nan() {
                assert!(out[j].is_nan());
                continue;
            }
            let left = (j >= gap)
                .then(|| side((j.saturating_sub(outer)..=j - gap).collect()))
                .flatten();
            let right = (j + gap < v.len())
                .then(|| side((j + gap..=(j + outer).min(v.len() - 1)).collect()))
                .flatten();
            let want = match (left, right) {
                (Some(l), Some(r)) => {
                    let (a, b) = (v[j] - l, v[j] - r);
                    if (a > 0.0) != (b > 0.0) {
                        0.0
                    } else if a.abs() < b.abs() {
                        a
                    } else {
                        b
                    }
                }
                (Some(l), None) => v[j] - l,
                (None, Some(r)) => v[j] - r,
                (None, None) => f32::NAN,
            };
            assert!((out[j] - want).abs() < 1e-5, "{j}: {} {want}", out[j]);
        }
        // A line stands off both sides; a step's edge off one side only.
        let mut line = vec![0.0f32; 15];
        line[7] = 10.0;
        let l = two_sided(&line, gap, outer);
        assert_eq!(l[7], 10.0);
        let step: Vec<f32> = (0..15).map(|k| if k >= 7 { 10.0 } else { 0.0 }).collect();
        assert_eq!(two_sided(&step, gap, outer)[7], 0.0);
    }

    #[test]
    fn half_width_counts_entries_strictly_above_half_the_peak() {
        assert_eq!(half_width(&[0.0, 5.0, 6.0, 10.0, 6.0, 5.0, 0.0], 3), 1);
        assert_eq!(half_width(&[0.0, -5.0, -6.0, -10.0, -6.0, -5.0, 0.0], 3), 1);
        assert_eq!(half_width(&[0.0, 8.0, 8.0, 10.0, 8.0, 8.0, 8.0, 0.0], 3), 2);
        assert_eq!(half_width(&[8.0, 8.0, 10.0, 8.0, 8.0, 8.0, 8.0], 2), 3);
        // An entry at exactly half the peak ends the run on either side.
        assert_eq!(half_width(&[0.0, 6.0, 10.0, 6.0, 6.0, 5.0, 0.0], 2), 1);
        assert_eq!(half_width(&[0.0, 5.0, 6.0, 6.0, 10.0, 6.0, 0.0], 4), 1);
        assert_eq!(half_width(&[0.0, 10.0, 0.0], 1), 1);
        assert_eq!(half_width(&[9.0, 10.0, f32::NAN, 9.0], 1), 1);
    }

    #[test]
    fn patch_keeps_the_mask_around_nodes_and_measures_change_per_edge_node() {
        let (nx, ny) = (10usize, 8usize);
        let before: Vec<bool> = (0..nx * ny).map(|k| k % 3 == 0).collect();
        // Nodes (3, 2) and (5, 4) with a margin of 2, clipped at j = 0.
        let p = Patch::around(&[2 * nx + 3, 4 * nx + 5], &before, nx, ny, 2);
        assert_eq!((p.i0, p.i1, p.j0, p.j1), (1, 7, 0, 6));
        assert_eq!(p.mask.len(), 7 * 7);
        for j in 0..=6 {
            for i in 1..=7 {
                assert_eq!(p.mask[j * 7 + i - 1], before[j * nx + i]);
            }
        }
        let q = Patch::around(&[7 * nx + 9], &before, nx, ny, 2);
        assert_eq!((q.i0, q.i1, q.j0, q.j1), (7, 9, 5, 7));
        // Three nodes flip inside the patch and one outside; five edge nodes inside.
        let mut now = before.clone();
        for k in [nx + 1, 3 * nx + 4, 6 * nx + 7, 7 * nx + 8] {
            now[k] = !now[k];
        }
        let mut depth = vec![2u8; nx * ny];
        for k in [1, 2, 3, 4, 5, 7 * nx + 2] {
            depth[k] = 1;
        }
        assert!((p.change(&now, &depth, nx) - 3.0 / 5.0).abs() < 1e-12);
        // Under four edge nodes the change is taken over four.
        let depth = vec![2u8; nx * ny];
        assert!((p.change(&now, &depth, nx) - 3.0 / 4.0).abs() < 1e-12);
        assert_eq!(p.change(&before, &depth, nx), 0.0);
    }

    #[test]
    fn lift_flag_marks_the_highest_node_and_the_box_of_those_above_keep() {
        let grid = Grid {
            origin_mm: [1.0, 2.0],
            spacing_mm: 0.5,
            nx: 6,
            ny: 4,
        };
        // (i, j): (1, 1) 5, (4, 2) 9, (2, 3) 3 = keep (not above), (0, 2) 4.
        let vals = [(7, 5.0f32), (16, 9.0), (20, 3.0), (12, 4.0)];
        let f = lift_flag(&grid, 8, &vals, 3.0, 2.0);
        assert_eq!(f.kind, Kind::Lifting);
        assert_eq!(f.layer, 8);
        assert_eq!((f.x_mm, f.y_mm), (3.0, 3.0));
        assert_eq!(f.bbox_mm, [1.0, 3.0, 2.5, 3.0]);
        assert_eq!(f.amplitude_um, 9.0);
        assert_eq!(f.area_mm2, 0.75);
        assert_eq!(f.score, 4.5);
        // Nothing above keep: the box is the highest node alone; no noise, no score.
        let f = lift_flag(&grid, 8, &[(7, 1.0), (16, 2.0)], 3.0, 0.0);
        assert_eq!(f.bbox_mm, [3.0, 3.0, 3.0, 3.0]);
        assert_eq!((f.area_mm2, f.score, f.amplitude_um), (0.0, 0.0, 2.0));
        let f = lift_flag(&grid, 8, &[(7, -1.0), (16, -2.0)], 3.0, 1.0);
        assert_eq!((f.x_mm, f.y_mm, f.amplitude_um), (1.5, 2.5, 0.0));
    }

    fn flag(kind: Kind, layer: u32, x: f64, y: f64, amp: f64, score: f64) -> Flag {
        Flag {
            kind,
            layer,
            x_mm: x,
            y_mm: y,
            bbox_mm: [x - 0.5, x + 0.5, y - 0.25, y + 0.25],
            amplitude_um: amp,
            area_mm2: 1.0,
            score,
        }
    }

    #[test]
    fn line_flags_group_by_place_across_the_spread() {
        // Along x, y places them: 5.0 and 6.0 (exactly 1 mm apart) join, then 7.5 starts
        // another (over 2 mm off the running centre 5.33); x plays no part.
        let flags = [
            flag(Kind::Streak, 3, 10.0, 5.0, 4.0, 2.0),
            flag(Kind::Streak, 5, 40.0, 6.0, -8.0, 6.0),
            flag(Kind::Streak, 4, 20.0, 5.0, 5.0, 3.0),
            flag(Kind::Streak, 9, 25.0, 7.5, 6.0, 1.0),
            flag(Kind::Gouge, 2, 30.0, 5.2, -20.0, 9.0),
            flag(Kind::Pocket, 7, 1.0, 1.0, -50.0, 4.0),
            flag(Kind::Pocket, 7, 3.0, 0.5, -45.0, 3.0),
        ];
        let a = group(&flags, Axis::X, &[]);
        let kinds: Vec<Kind> = a.iter().map(|a| a.kind).collect();
        assert_eq!(
            kinds,
            [
                Kind::Streak,
                Kind::Streak,
                Kind::Gouge,
                Kind::Pocket,
                Kind::Pocket
            ]
        );
        let s = &a[0];
        assert_eq!(s.layers, [3, 4, 5]);
        assert_eq!((s.first_layer, s.last_layer), (3, 5));
        assert_eq!(
            (s.x_mm, s.y_mm, s.amplitude_um, s.score),
            (40.0, 6.0, -8.0, 6.0)
        );
        assert_eq!(s.bbox_mm, [9.5, 40.5, 4.75, 6.25]);
        assert_eq!(
            (a[1].layers.as_slice(), a[1].y_mm),
            ([9u32].as_slice(), 7.5)
        );
        assert_eq!(a[2].layers, [2]);
        // Pockets one by one, ordered by y within a layer.
        assert_eq!((a[3].y_mm, a[4].y_mm), (0.5, 1.0));
        // Along y the same flags group by x: all streaks lie apart.
        let a = group(&flags, Axis::Y, &[]);
        assert_eq!(a.iter().filter(|a| a.kind == Kind::Streak).count(), 4);
    }

    #[test]
    fn ranges_text() {
        assert_eq!(layer_ranges(&[1, 2, 3, 4, 7, 9, 10]), "1-4, 7, 9-10");
        assert_eq!(layer_ranges(&[5]), "5");
        assert_eq!(layer_ranges(&[]), "");
    }

    #[test]
    fn median_and_sigma() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&mut []).is_nan());
        let v = [-2.0f32, -1.0, 0.0, 1.0, 2.0, f32::NAN];
        assert!((robust_sigma(&v, 1) - 1.4826).abs() < 1e-6);
    }

    #[test]
    fn detrend_keeps_lines_and_drops_curvature() {
        // A broad parabola plus a narrow 10-unit ridge at 50.
        let p: Vec<f32> = (0..120)
            .map(|j| {
                let x = j as f32 - 60.0;
                let ridge = 10.0 * (-((j as f32 - 50.0) / 1.5).powi(2)).exp();
                0.02 * x * x + ridge
            })
            .collect();
        let r = detrend(&p, 10);
        // The ridge's shoulders lift the local fit a little.
        assert!((r[50] - 10.0).abs() < 1.5, "{}", r[50]);
        for (j, v) in r.iter().enumerate() {
            if !(44..=56).contains(&j) {
                assert!(v.abs() < 0.6, "{j}: {v}");
            }
        }
    }

    #[test]
    fn components_are_eight_connected() {
        let m = [
            true, false, false, false, true, false, false, false, true, false, false, true,
        ];
        let c = components(&m, 4, 3);
        assert_eq!(c.len(), 2);
    }

    #[test]
    fn smooth_level_of_a_constant_is_the_constant() {
        let data = vec![5.0f32; 40 * 30];
        let valid = vec![true; 40 * 30];
        let l = smooth_level(&data, &valid, 40, 30, 4, 5, 3);
        assert!(l.iter().all(|&v| (v - 5.0).abs() < 1e-6));
    }

    // Noise-free stores: every noise level is 0, so each threshold is its floor in um
    // (streak 4, gouge 15, pocket 40 um over 1 mm^2). Planted 11-15 % either side of it.

    #[test]
    fn streaks_just_above_the_threshold_are_found_and_just_below_are_not() {
        let dir = tempfile::tempdir().unwrap();
        let lines = [(15, 4.5f32), (30, -4.5), (45, 3.5), (60, -3.5)];
        let store = store_of(dir.path(), 3, |_, _, j| {
            lines.iter().find(|l| l.0 == j).map_or(0.0, |l| l.1)
        });
        let d = run(&store, &DetectParams::default());
        assert_eq!(rows_flagged(&d, Kind::Streak), [15, 30]);
        assert_eq!(d.layers_flagged(Kind::Streak), [1, 2, 3]);
        for f in d.flags_of(Kind::Streak) {
            let want = if f.y_mm < 5.0 { 4.5 } else { -4.5 };
            assert!((f.amplitude_um - want).abs() < 0.01, "{f:?}");
        }
    }

    #[test]
    fn gouges_just_above_the_threshold_are_found_and_just_below_are_not() {
        // Layers 5-7 of 11, 17 um deep at row 20 and 13 um deep at row 55.
        let dir = tempfile::tempdir().unwrap();
        let store = store_of(dir.path(), 11, |layer, _, j| match (layer, j) {
            (5..=7, 20) => -17.0,
            (5..=7, 55) => -13.0,
            _ => 0.0,
        });
        let d = run(&store, &DetectParams::default());
        assert_eq!(rows_flagged(&d, Kind::Gouge), [20]);
        assert_eq!(d.layers_flagged(Kind::Gouge), [5, 6, 7]);
        assert!(d.flags_of(Kind::Streak).next().is_none());
    }

    #[test]
    fn pockets_just_past_the_depth_and_area_are_found_and_just_short_are_not() {
        // (i0, j0, width, height, depth um): 45 and 35 um deep over 6 x 6 nodes (2.1 mm^2);
        // 60 um deep over 4 x 5 nodes (1.15 mm^2) and 4 x 4 nodes (0.92 mm^2).
        let pockets = [
            (20, 20, 6, 6, 45.0f32),
            (60, 20, 6, 6, 35.0),
            (20, 55, 4, 5, 60.0),
            (60, 55, 4, 4, 60.0),
        ];
        let dir = tempfile::tempdir().unwrap();
        let store = store_of(dir.path(), 1, |_, i, j| {
            pockets
                .iter()
                .find(|p| (p.0..p.0 + p.2).contains(&i) && (p.1..p.1 + p.3).contains(&j))
                .map_or(0.0, |p| -p.4)
        });
        let d = run(&store, &DetectParams::default());
        let mut found: Vec<(usize, usize, f64, f64)> = d
            .flags_of(Kind::Pocket)
            .map(|f| {
                (
                    (f.bbox_mm[0] / 0.24).round() as usize,
                    (f.bbox_mm[2] / 0.24).round() as usize,
                    f.amplitude_um,
                    f.area_mm2,
                )
            })
            .collect();
        found.sort_by_key(|f| (f.1, f.0));
        assert_eq!(found.len(), 2, "{found:?}");
        assert_eq!((found[0].0, found[0].1), (20, 20));
        assert!((found[0].2 + 45.0).abs() < 0.01 && (found[0].3 - 36.0 * 0.0576).abs() < 1e-6);
        assert_eq!((found[1].0, found[1].1), (20, 55));
        assert!((found[1].3 - 20.0 * 0.0576).abs() < 1e-6, "{found:?}");
    }

    #[test]
    fn streaks_against_noise_sit_either_side_of_six_sigmas() {
        // Every line carries its own offset (+-3 um, the same in each layer), which puts the
        // line noise near 2 um and the threshold near 12 um, well over its 4 um floor.
        // Rows 20 and 50 (noise-free themselves) stand 14.6 and 11.2 um proud: 6.8 and 5.2
        // sigmas once their neighbours are taken off.
        let dir = tempfile::tempdir().unwrap();
        let store = store_of(dir.path(), 3, |_, _, j| match j {
            20 => 14.6,
            50 => 11.2,
            _ => 3.0 * noise(0, j),
        });
        let d = run(&store, &DetectParams::default());
        assert_eq!(rows_flagged(&d, Kind::Streak), [20]);
        let sigma = d.noise[0].line_um;
        assert!(
            6.0 * sigma > 1.5 * 4.0,
            "noise {sigma} um leaves the floor in charge"
        );
        for f in d.flags_of(Kind::Streak) {
            assert!((6.6..7.2).contains(&f.score), "{} sigmas: {f:?}", f.score);
        }
        // Row 50 is found with a lower bar (4 sigmas): it stands just short of 6.
        let lower = DetectParams {
            streak_sigmas: 4.0,
            ..DetectParams::default()
        };
        let d = run(&store, &lower);
        assert_eq!(rows_flagged(&d, Kind::Streak), [20, 50]);
        for f in d.flags_of(Kind::Streak).filter(|f| f.y_mm > 10.0) {
            assert!((4.9..5.5).contains(&f.score), "{} sigmas: {f:?}", f.score);
        }
    }

    #[test]
    fn gouges_against_noise_sit_either_side_of_six_sigmas() {
        // Every line carries fresh noise (+-12 um) in every layer, which puts the noise of
        // the lines' departures from their running level near 6 um and the threshold near
        // 35 um, well over its 15 um floor. Rows 20 and 55 (noise-free themselves) sink
        // 44.5 and 34 um in layers 5-7 of 11: 6.4-7.2 and 4.8-5.6 sigmas once their
        // neighbours are taken off (which move with the noise from layer to layer).
        let dir = tempfile::tempdir().unwrap();
        let store = store_of(dir.path(), 11, |layer, _, j| match (layer, j) {
            (5..=7, 20) => -44.5,
            (5..=7, 55) => -34.0,
            (_, 20 | 55) => 0.0,
            _ => 12.0 * noise(layer, j),
        });
        let d = run(&store, &DetectParams::default());
        assert_eq!(rows_flagged(&d, Kind::Gouge), [20]);
        assert_eq!(d.layers_flagged(Kind::Gouge), [5, 6, 7]);
        for f in d.flags_of(Kind::Gouge) {
            let sigma = -f.amplitude_um / f.score;
            assert!(
                4.0 * sigma > 15.0,
                "noise {sigma} um leaves the floor in charge"
            );
            assert!((6.2..7.4).contains(&f.score), "{} sigmas: {f:?}", f.score);
        }
        // Row 55 is found with a lower bar (4 sigmas): it lies just short of 6.
        let lower = DetectParams {
            gouge_sigmas: 4.0,
            ..DetectParams::default()
        };
        let d = run(&store, &lower);
        assert_eq!(rows_flagged(&d, Kind::Gouge), [20, 55]);
        let row55: Vec<&Flag> = d.flags_of(Kind::Gouge).filter(|f| f.y_mm > 10.0).collect();
        assert_eq!(row55.iter().map(|f| f.layer).collect::<Vec<_>>(), [5, 6, 7]);
        for f in row55 {
            assert!((4.6..5.8).contains(&f.score), "{} sigmas: {f:?}", f.score);
        }
    }

    #[test]
    fn pockets_at_the_depth_area_and_elongation_limits() {
        // A 0.25 mm grid (exact in binary): 1 mm^2 is 16 nodes, and 18 x 3 nodes is 6:1.
        let grid = Grid {
            origin_mm: [1.0, 2.0],
            spacing_mm: 0.25,
            nx: 100,
            ny: 80,
        };
        // (i0, j0, width, height, depth um).
        let pockets = [
            (10, 10, 18, 3, 50.0f32), // 6:1, kept
            (50, 10, 19, 3, 50.0),    // over 6:1
            (10, 40, 4, 4, 50.0),     // exactly 1 mm^2, kept
            (30, 40, 5, 3, 50.0),     // 15 nodes, short of 1 mm^2
            (50, 40, 6, 6, 40.0),     // exactly the depth, not below it
            (70, 40, 6, 6, 41.0),     // kept
        ];
        let zu: Vec<f32> = (0..grid.len())
            .map(|k| {
                let (i, j) = (k % grid.nx, k / grid.nx);
                pockets
                    .iter()
                    .find(|p| (p.0..p.0 + p.2).contains(&i) && (p.1..p.1 + p.3).contains(&j))
                    .map_or(0.0, |p| -p.4)
            })
            .collect();
        let zf: Vec<f32> = zu.iter().map(|z| z - 30.0).collect();
        let mut d = Detector::new(grid, Axis::X, &DetectParams::default());
        d.push(1, &zu, &zf, vec![0; grid.len()]);
        let mut found: Vec<Flag> = d.detection().flags_of(Kind::Pocket).cloned().collect();
        found.sort_by(|a, b| {
            a.bbox_mm[2]
                .total_cmp(&b.bbox_mm[2])
                .then(a.x_mm.total_cmp(&b.x_mm))
        });
        let boxes: Vec<[f64; 4]> = found.iter().map(|f| f.bbox_mm).collect();
        let bbox = |i0: usize, j0: usize, w: usize, h: usize| {
            [
                grid.x_mm(i0),
                grid.x_mm(i0 + w - 1),
                grid.y_mm(j0),
                grid.y_mm(j0 + h - 1),
            ]
        };
        assert_eq!(
            boxes,
            [bbox(10, 10, 18, 3), bbox(10, 40, 4, 4), bbox(70, 40, 6, 6)]
        );
        // The depth-weighted centre of a flat pocket is its middle.
        let last = &found[2];
        assert!((last.x_mm - (1.0 + 72.5 * 0.25)).abs() < 1e-9, "{last:?}");
        assert!((last.y_mm - (2.0 + 42.5 * 0.25)).abs() < 1e-9, "{last:?}");
        assert_eq!(last.amplitude_um, -41.0);
        assert_eq!(last.area_mm2, 36.0 * 0.0625);
        assert_eq!(found[1].area_mm2, 1.0);
    }

    #[test]
    fn rises_start_above_onset_over_enough_nodes_and_last_while_above_keep() {
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.25,
            nx: 20,
            ny: 20,
        };
        let rise = Rise {
            onset_um: 12.0,
            keep_um: 10.0,
            min_nodes: 8,
            margin: 2,
            grid,
        };
        let n = grid.len();
        let rect = |i0: usize, j0: usize, w: usize, h: usize| -> Vec<usize> {
            (j0..j0 + h)
                .flat_map(|j| (i0..i0 + w).map(move |i| j * 20 + i))
                .collect()
        };
        // A: 9 nodes just above onset; B: 9 nodes at onset; C: 7 nodes (under min_nodes)
        // and D: 8 nodes, both well above; E: back at 0 after a 40 um dip in its history.
        let (a, b, c, d, e) = (
            rect(2, 2, 3, 3),
            rect(10, 2, 3, 3),
            rect(2, 12, 7, 1),
            rect(12, 12, 4, 2),
            rect(2, 16, 3, 3),
        );
        let layer = |parts: &[(&Vec<usize>, f32)]| {
            let mut s = vec![0.0f32; n];
            for (nodes, v) in parts {
                for &k in *nodes {
                    s[k] = *v;
                }
            }
            s
        };
        let mut r = Riser::new(n);
        assert!(r.step(1, &vec![0.0; n], None, &rise).is_none());
        r.push(vec![0.0; n], 4);
        assert!(r.step(2, &vec![0.0; n], None, &rise).is_none());
        r.push(layer(&[(&e, -40.0)]), 4);
        let s3 = layer(&[(&a, 12.5), (&b, 12.0), (&c, 20.0), (&d, 20.0)]);
        assert_eq!(r.step(3, &s3, None, &rise), Some(0.0));
        let started: Vec<Vec<usize>> = r
            .tracks
            .iter()
            .map(|t| {
                let mut v = t.nodes.clone();
                v.sort_unstable();
                v
            })
            .collect();
        assert_eq!(started, [a.clone(), d.clone()]);
        assert_eq!(r.tracks[0].flags[0].amplitude_um, 12.5);
        r.push(s3, 4);
        // A stays above keep (against the level it rose from), D falls to keep exactly.
        let s4 = layer(&[(&a, 11.0), (&d, 10.0)]);
        r.step(4, &s4, None, &rise);
        r.push(s4, 4);
        assert!(r.tracks[0].active && !r.tracks[1].active);
        let s5 = layer(&[(&a, 10.5)]);
        r.step(5, &s5, None, &rise);
        let lens: Vec<usize> = r.tracks.iter().map(|t| t.flags.len()).collect();
        assert_eq!(lens, [3, 1]);
        assert_eq!(r.confirmed(3).count(), 1);
        assert_eq!(r.confirmed(4).count(), 0);
        assert_eq!(r.confirmed(1).count(), 2);
        let layers: Vec<u32> = r.tracks[0].flags.iter().map(|f| f.layer).collect();
        assert_eq!(layers, [3, 4, 5]);
    }

    /// What a growing build carries is bounded: history deques stay at their length and the
    /// line profiles grow by one across-line vector a layer, so layer 500 does the work of
    /// layer 5. Layers are pushed straight from memory, as `watch` does after the store.
    #[test]
    fn a_long_build_carries_bounded_state() {
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.24,
            nx: 24,
            ny: 16,
        };
        let params = DetectParams::default();
        let mut d = Detector::new(grid, Axis::X, &params);
        let n = grid.nx * grid.ny;
        for layer in 1..=500u32 {
            let zu: Vec<f32> = (0..n)
                .map(|k| 60.0 * layer as f32 + (k % 7) as f32)
                .collect();
            let zf: Vec<f32> = zu.iter().map(|z| z - 30.0).collect();
            let geometry: Vec<u8> = (0..n).map(|k| u8::from(k % grid.nx < 8)).collect();
            d.push(layer, &zu, &zf, geometry);
            let keep = params.lift_history.max(2);
            assert!(d.lift.masks.len() <= keep + 1, "layer {layer}");
            assert!(d.lift.consensus.len() <= keep && d.lift.depths.len() <= keep);
            assert!(d.lift.part.history.len() <= keep && d.lift.powder.history.len() <= keep);
        }
        assert_eq!(d.layers().len(), 500);
        assert_eq!(d.detection().layers.len(), 500);
    }
}
