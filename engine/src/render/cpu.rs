//! The CPU reference raymarcher: the same integration as `shaders/raymarch.wgsl`, written
//! to be read side by side with it (same names, same order, f32 arithmetic). It is the
//! oracle the GPU images are tested against and the fallback when no adapter exists.
//!
//! It composites sample by sample, where the shader takes the samples in a row that read
//! one voxel in one step (the sums agree up to rounding): here a core overlaps independent
//! samples, and finding where a run ends puts a chain of conversions between one step and
//! the next (the enhanced frame measured 53 ms so, 62 ms in runs).

use rayon::prelude::*;

use crate::render::scene::{
    BRICK, FLAG_GEOMETRY, FLAG_GRID, FLAG_JITTER, FLAG_SKIP, FLAG_SPANS, GpuBox, GpuNode,
    RayParams, Scene,
};
use crate::render::tf::lut_index;
use crate::render::volume::Packed;

const STACK: usize = 64;
/// A ray never takes more samples than this (a guard, far above any real volume).
const MAX_SAMPLES: u32 = 1 << 20;

#[inline]
fn pcg(v: u32) -> u32 {
    let state = v.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

/// Per-pixel jitter of the first sample, in [0, 1).
#[inline]
pub fn jitter(px: u32, py: u32) -> f32 {
    (pcg(px.wrapping_add(pcg(py))) >> 8) as f32 / 16_777_216.0
}

#[derive(Clone, Copy)]
struct Ray {
    o: [f32; 3],
    d: [f32; 3],
    inv: [f32; 3],
    /// Origin and direction in voxel units from the box corner: a sample's voxel is
    /// floor(ov + dv * t), with no division per sample.
    ov: [f32; 3],
    dv: [f32; 3],
    /// Sample spacing (mm): the step fraction of a voxel along the axis the ray crosses
    /// fastest, so no axis advances more than that fraction of a voxel per sample.
    step: f32,
    inv_step: f32,
}

fn safe_inv(d: f32) -> f32 {
    // Axis-parallel rays: a tiny slope keeps the slab test free of 0 * inf.
    let s = if d.abs() < 1e-9 {
        if d < 0.0 { -1e-9 } else { 1e-9 }
    } else {
        d
    };
    1.0 / s
}

/// Entry and exit distance of a ray through a box.
#[inline]
fn slab(r: &Ray, bmin: [f32; 3], bmax: [f32; 3]) -> (f32, f32) {
    let mut t0 = f32::NEG_INFINITY;
    let mut t1 = f32::INFINITY;
    for c in 0..3 {
        let ta = (bmin[c] - r.o[c]) * r.inv[c];
        let tb = (bmax[c] - r.o[c]) * r.inv[c];
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    (t0, t1)
}

fn camera_ray(p: &RayParams, px: u32, py: u32) -> Ray {
    let u = (px as f32 + 0.5) / p.image[0] as f32 * 2.0 - 1.0;
    let v = 1.0 - (py as f32 + 0.5) / p.image[1] as f32 * 2.0;
    let (r, up, f) = (p.cam_right, p.cam_up, p.cam_forward);
    let (o, d) = if p.cam_origin[3] > 0.5 {
        let d = [
            f[0] + r[0] * u * r[3] + up[0] * v * up[3],
            f[1] + r[1] * u * r[3] + up[1] * v * up[3],
            f[2] + r[2] * u * r[3] + up[2] * v * up[3],
        ];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        (
            [p.cam_origin[0], p.cam_origin[1], p.cam_origin[2]],
            [d[0] / n, d[1] / n, d[2] / n],
        )
    } else {
        let o = [
            p.cam_origin[0] + r[0] * u * r[3] + up[0] * v * up[3],
            p.cam_origin[1] + r[1] * u * r[3] + up[1] * v * up[3],
            p.cam_origin[2] + r[2] * u * r[3] + up[2] * v * up[3],
        ];
        (o, [f[0], f[1], f[2]])
    };
    let (b, v) = (p.box_min, p.voxel);
    let dv = [d[0] / v[0], d[1] / v[1], d[2] / v[2]];
    let step = v[3] / dv[0].abs().max(dv[1].abs()).max(dv[2].abs());
    Ray {
        o,
        d,
        inv: [safe_inv(d[0]), safe_inv(d[1]), safe_inv(d[2])],
        ov: [
            (o[0] - b[0]) / v[0],
            (o[1] - b[1]) / v[1],
            (o[2] - b[2]) / v[2],
        ],
        dv,
        step,
        inv_step: 1.0 / step,
    }
}

/// Occupied intervals gathered by one BVH traversal.
pub const INTERVALS: usize = 8;

/// One traversal of the BVH: the (up to) [`INTERVALS`] earliest occupied intervals of the
/// ray after `t`, sorted by entry (clamped to `t`); `true` when more lie beyond them. Boxes
/// are disjoint, so walking the intervals in order visits exactly the occupied space, front
/// to back; after an overflow the caller collects again from the last exit.
fn collect(
    r: &Ray,
    t: f32,
    nodes: &[GpuNode],
    boxes: &[GpuBox],
    list: &mut [[f32; 2]; INTERVALS],
) -> (usize, bool) {
    let mut n = 0usize;
    let mut overflow = false;
    let mut stack = [0u32; STACK];
    let mut sp = 1usize;
    while sp > 0 {
        sp -= 1;
        let node = nodes[stack[sp] as usize];
        let (a, b) = slab(r, node.min, node.max);
        if b <= t || a > b {
            continue;
        }
        if n == INTERVALS && a.max(t) >= list[INTERVALS - 1][0] {
            overflow = true;
            continue;
        }
        if node.count > 0 {
            for k in node.first..node.first + node.count {
                let bx = boxes[k as usize];
                let (pa, pb) = slab(r, bx.min, bx.max);
                let pa = pa.max(t);
                if pb <= t || pa > pb {
                    continue;
                }
                if n == INTERVALS {
                    overflow = true;
                    if pa >= list[INTERVALS - 1][0] {
                        continue;
                    }
                    n -= 1;
                }
                // insertion into the sorted list
                let mut i = n;
                while i > 0 && list[i - 1][0] > pa {
                    list[i] = list[i - 1];
                    i -= 1;
                }
                list[i] = [pa, pb];
                n += 1;
            }
        } else if sp + 2 <= STACK {
            stack[sp] = node.first;
            stack[sp + 1] = node.first + 1;
            sp += 2;
        }
    }
    (n, overflow)
}

struct Acc {
    rgb: [f32; 3],
    t: f32,
    best: u32,
    found: bool,
    /// The last sample's extinction and opacity: neighbouring samples mostly read the
    /// same voxel, and the exp() of the same product is the same opacity (the shader, whose
    /// lanes would run both sides of the test, recomputes it).
    last: [f32; 2],
}

/// `x.ceil()` for |x| < 2^31, beyond it at least 2^31 with the sign of `x` (a jump past
/// any ray's end either way), and 0 for NaN: without SSE4.1, `ceil` is a libm call.
#[inline]
fn ceil(x: f32) -> f32 {
    let i = x as i32 as f32;
    if i < x { i + 1.0 } else { i }
}

/// The voxel a sample at `t` reads (clamped into the volume).
#[inline]
fn voxel(p: &RayParams, r: &Ray, t: f32) -> [usize; 3] {
    // Truncating a non-negative value is its floor (and NaN maxes to 0): no floorf call,
    // which x86-64 without SSE4.1 makes a libm call per sample.
    std::array::from_fn(|c| {
        (((r.ov[c] + r.dv[c] * t).max(0.0)) as i32).min(p.dims[c] as i32 - 1) as usize
    })
}

/// The brick distance of [`Scene::cells`] at brick `b` (0: occupied).
#[inline]
fn jump(p: &RayParams, cells: &[u32], b: [usize; 3]) -> u32 {
    let i = (b[2] * p.grid[1] as usize + b[1]) * p.grid[0] as usize + b[0];
    (cells[i >> 2] >> ((i & 3) * 8)) & 0xff
}

/// One sample at `t` in voxel `ijk`; true when it has extinction (it is visible). The
/// shader keeps the last voxel's value and LUT entry for the next sample; here the test
/// costs more than the loads it saves.
#[inline(always)]
fn sample(
    p: &RayParams,
    vol: &Packed,
    lut: &[[f32; 4]],
    r: &Ray,
    t: f32,
    ijk: [usize; 3],
    acc: &mut Acc,
) -> bool {
    let cn = [p.clip[0], p.clip[1], p.clip[2]];
    if cn != [0.0; 3] {
        let pos = [
            r.o[0] + r.d[0] * t,
            r.o[1] + r.d[1] * t,
            r.o[2] + r.d[2] * t,
        ];
        if cn[0] * pos[0] + cn[1] * pos[1] + cn[2] * pos[2] > p.clip[3] {
            return false;
        }
    }
    let Some(idx) = vol.locate(ijk[0], ijk[1], ijk[2]) else {
        return false; // a page with no data: transparent, as NO_DATA is
    };
    let q = vol.value(idx);
    let mut sigma_v = 0.0f32;
    let mut col_v = [0.0f32; 3];
    if q != 0 {
        let e = lut[lut_index(q)];
        sigma_v = e[3];
        col_v = [e[0], e[1], e[2]];
    }
    let mode = p.image[2];
    if mode != 0 {
        if sigma_v > 0.0 {
            let better = if mode == 1 {
                q as u32 > acc.best
            } else {
                (q as u32) < acc.best
            };
            if !acc.found || better {
                acc.best = q as u32;
                acc.found = true;
            }
        }
        return sigma_v > 0.0;
    }
    let sigma_g = if p.dims[3] & FLAG_GEOMETRY != 0 && vol.geometry(idx) != 0 {
        p.geometry[3]
    } else {
        0.0
    };
    let sigma = sigma_v + sigma_g;
    if sigma > 0.0 {
        if sigma != acc.last[0] {
            acc.last = [sigma, 1.0 - (-sigma * r.step).exp()];
        }
        let alpha = acc.last[1];
        for (c, rgb) in acc.rgb.iter_mut().enumerate() {
            let col = if sigma_g != 0.0 {
                (col_v[c] * sigma_v + p.geometry[c] * sigma_g) / sigma
            } else {
                col_v[c]
            };
            *rgb += acc.t * alpha * col;
        }
        acc.t *= 1.0 - alpha;
    }
    sigma > 0.0
}

/// What a march counts, for the benchmark's floor; `()` counts nothing and compiles away.
pub trait Probe {
    /// A ray begins.
    fn ray(&mut self) {}
    /// A sample of voxel `ijk` taken; `visible` when it has extinction.
    fn sampled(&mut self, _ijk: [usize; 3], _visible: bool) {}
    /// A jump over clear bricks.
    fn jumped(&mut self) {}
}

impl Probe for () {}

/// The steps of a frame's march.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    pub samples: u64,
    /// Samples with extinction: what no skipping can save.
    pub visible: u64,
    /// Runs of samples that read one voxel, one after the other: the GPU takes each run in
    /// one step.
    pub runs: u64,
    /// Runs with extinction.
    pub visible_runs: u64,
    pub jumps: u64,
    /// GPU steps (runs and jumps) of the slowest ray in each row of 8 pixels of a
    /// workgroup, summed: what a software adapter's 8-lane vectors step.
    pub lane_steps: u64,
    /// The voxel of the ray's last sample.
    last: Option<[usize; 3]>,
}

impl Probe for Counts {
    fn ray(&mut self) {
        self.last = None;
    }
    fn sampled(&mut self, ijk: [usize; 3], visible: bool) {
        self.samples += 1;
        self.visible += visible as u64;
        if self.last != Some(ijk) {
            self.runs += 1;
            self.visible_runs += visible as u64;
        }
        self.last = Some(ijk);
    }
    fn jumped(&mut self) {
        self.jumps += 1;
    }
}

impl std::ops::Add for Counts {
    type Output = Counts;
    fn add(self, o: Counts) -> Counts {
        Counts {
            samples: self.samples + o.samples,
            visible: self.visible + o.visible,
            runs: self.runs + o.runs,
            visible_runs: self.visible_runs + o.visible_runs,
            jumps: self.jumps + o.jumps,
            lane_steps: self.lane_steps + o.lane_steps,
            last: None,
        }
    }
}

/// Colour of one pixel, [r, g, b] in 0-1 over the background.
pub fn pixel(scene: &Scene, vol: &Packed, px: u32, py: u32) -> [f32; 3] {
    march(scene, vol, px, py, &mut ())
}

/// A pixel's ray where it enters the volume's box.
struct Entry {
    r: Ray,
    t_enter: f32,
    t_exit: f32,
    /// Where in the first step the first sample lies, in steps.
    jit: f32,
}

/// Pixel (px, py)'s ray, if it meets the box.
fn entry(p: &RayParams, px: u32, py: u32) -> Option<Entry> {
    let r = camera_ray(p, px, py);
    let (t_enter, t_exit) = slab(
        &r,
        [p.box_min[0], p.box_min[1], p.box_min[2]],
        [p.box_max[0], p.box_max[1], p.box_max[2]],
    );
    let t_enter = t_enter.max(0.0);
    let jit = if p.dims[3] & FLAG_JITTER != 0 {
        jitter(px, py)
    } else {
        0.5
    };
    (t_enter < t_exit).then_some(Entry {
        r,
        t_enter,
        t_exit,
        jit,
    })
}

/// [`pixel`], telling `probe` of every step.
fn march<P: Probe>(scene: &Scene, vol: &Packed, px: u32, py: u32, probe: &mut P) -> [f32; 3] {
    probe.ray();
    let p = &scene.params;
    let bg = [p.background[0], p.background[1], p.background[2]];
    let Some(Entry {
        r,
        t_enter,
        t_exit,
        jit,
    }) = entry(p, px, py)
    else {
        return bg;
    };
    let step = r.step;
    let mut acc = Acc {
        rgb: [0.0; 3],
        t: 1.0,
        best: 0,
        found: false,
        last: [0.0; 2],
    };
    let stop = p.misc[0];
    let composite = p.image[2] == 0;
    let mut taken = 0u32;
    if p.dims[3] & FLAG_GRID != 0 {
        // Samples stay on the brute-force grid t_enter + (k + jit) * step. One whose voxel
        // lies in a clear brick at distance d from the nearest occupied one is skipped along
        // with the rest of the ray's path through the clear cube of bricks within d - 1 of
        // it (which, up to rounding at its faces, reads only clear voxels).
        let idv = [
            p.voxel[0] * r.inv[0],
            p.voxel[1] * r.inv[1],
            p.voxel[2] * r.inv[2],
        ];
        let mut k = 0.0f32;
        let mut steps = 0u32;
        loop {
            let tk = t_enter + (k + jit) * step;
            if tk >= t_exit || steps >= MAX_SAMPLES {
                break;
            }
            steps += 1;
            let ijk = voxel(p, &r, tk);
            let b = [ijk[0] / BRICK[0], ijk[1] / BRICK[1], ijk[2] / BRICK[2]];
            let d = jump(p, &scene.cells, b);
            if d == 0 {
                probe.sampled(ijk, sample(p, vol, &scene.lut, &r, tk, ijk, &mut acc));
                k += 1.0;
                if composite && acc.t < stop {
                    break;
                }
            } else {
                probe.jumped();
                let mut t_out = f32::INFINITY;
                for c in 0..3 {
                    let far = if r.dv[c] >= 0.0 {
                        (b[c] + d as usize) * BRICK[c]
                    } else {
                        (b[c] + 1).saturating_sub(d as usize) * BRICK[c]
                    };
                    t_out = t_out.min((far as f32 - r.ov[c]) * idv[c]);
                }
                // The GPU's arithmetic, which steps runs and jumps alike (raymarch.wgsl).
                let t0 = t_enter + jit * step;
                k = (k + 1.0).max(ceil((t_out.min(t_exit) - t0) * r.inv_step));
            }
        }
    } else if p.dims[3] & FLAG_SPANS != 0 {
        // The samples of the ray's spans, and no others (see `spans_scene`).
        let [x0, y0, w, h] = p.rect;
        if let (Some(i), Some(j)) = (px.checked_sub(x0), py.checked_sub(y0))
            && i < w
            && j < h
        {
            let pixel = (j * w + i) as usize;
            let spans = &scene.cells[(w * h + 1) as usize..];
            'spans: for s in scene.cells[pixel]..scene.cells[pixel + 1] {
                let [ka, kb] = [spans[2 * s as usize], spans[2 * s as usize + 1]];
                for k in ka..kb {
                    let tk = t_enter + (k as f32 + jit) * step;
                    let ijk = voxel(p, &r, tk);
                    probe.sampled(ijk, sample(p, vol, &scene.lut, &r, tk, ijk, &mut acc));
                    if composite && acc.t < stop {
                        break 'spans;
                    }
                }
            }
        }
    } else if p.dims[3] & FLAG_SKIP != 0 {
        if p.image[3] > 0 {
            let mut t = t_enter;
            let mut k_next = 0.0f32;
            let mut list = [[0.0f32; 2]; INTERVALS];
            'rays: loop {
                let (n, more) = collect(&r, t, &scene.nodes, &scene.boxes, &mut list);
                for &[a, b] in &list[..n] {
                    let b = b.min(t_exit);
                    if a >= t_exit {
                        break 'rays;
                    }
                    // The same sample positions as the brute-force march, restricted to [a, b).
                    let mut k = k_next.max(((a - t_enter) / step - jit).floor());
                    loop {
                        let tk = t_enter + (k + jit) * step;
                        if tk >= b || taken >= MAX_SAMPLES {
                            break;
                        }
                        if tk >= t_enter {
                            let ijk = voxel(p, &r, tk);
                            probe.sampled(ijk, sample(p, vol, &scene.lut, &r, tk, ijk, &mut acc));
                            taken += 1;
                        }
                        k += 1.0;
                        if composite && acc.t < stop {
                            break;
                        }
                    }
                    k_next = k;
                    t = b;
                    if (composite && acc.t < stop) || b >= t_exit {
                        break 'rays;
                    }
                }
                if !more {
                    break;
                }
            }
        }
    } else {
        let mut k = 0.0f32;
        loop {
            let tk = t_enter + (k + jit) * step;
            if tk >= t_exit || taken >= MAX_SAMPLES {
                break;
            }
            let ijk = voxel(p, &r, tk);
            probe.sampled(ijk, sample(p, vol, &scene.lut, &r, tk, ijk, &mut acc));
            taken += 1;
            k += 1.0;
            if composite && acc.t < stop {
                break;
            }
        }
    }
    if composite {
        [
            acc.rgb[0] + acc.t * bg[0],
            acc.rgb[1] + acc.t * bg[1],
            acc.rgb[2] + acc.t * bg[2],
        ]
    } else if acc.found {
        let e = scene.lut[lut_index(acc.best as u16)];
        [e[0], e[1], e[2]]
    } else {
        bg
    }
}

/// The benchmark's measured floor: a grid scene whose rays take the samples in occupied
/// bricks and no others, as a skipping that costs nothing would. Each footprint ray's
/// spans of such samples (the grid march's sample positions, worked out here one by one)
/// take the place of the brick distances in [`Scene::cells`]: first each pixel's first
/// span (the footprint row by row, and one past the last span at the end), then the
/// spans, two words each (first sample, one past the last). Its image is the grid march's,
/// up to rounding where a jump lands. None for a scene that does not skip on the grid.
pub fn spans_scene(scene: &Scene) -> Option<Scene> {
    let p = &scene.params;
    if p.dims[3] & FLAG_GRID == 0 {
        return None;
    }
    let [x0, y0, x1, y1] = scene.footprint();
    let rows: Vec<Vec<Vec<[u32; 2]>>> = (y0..y1)
        .into_par_iter()
        .map(|py| (x0..x1).map(|px| ray_spans(scene, px, py)).collect())
        .collect();
    let mut cells: Vec<u32> = Vec::new();
    let mut spans: Vec<u32> = Vec::new();
    for ray in rows.iter().flatten() {
        cells.push((spans.len() / 2) as u32);
        spans.extend(ray.iter().flatten());
    }
    cells.push((spans.len() / 2) as u32);
    cells.extend(spans);
    let mut out = scene.clone();
    out.params.dims[3] = (p.dims[3] & !FLAG_GRID) | FLAG_SPANS;
    out.params.rect = [x0, y0, x1 - x0, y1 - y0];
    out.cells = cells;
    Some(out)
}

/// The spans of pixel (px, py)'s samples whose voxels lie in occupied bricks.
fn ray_spans(scene: &Scene, px: u32, py: u32) -> Vec<[u32; 2]> {
    let p = &scene.params;
    let mut out: Vec<[u32; 2]> = Vec::new();
    let Some(Entry {
        r,
        t_enter,
        t_exit,
        jit,
    }) = entry(p, px, py)
    else {
        return out;
    };
    for k in 0..MAX_SAMPLES {
        let tk = t_enter + (k as f32 + jit) * r.step;
        if tk >= t_exit {
            break;
        }
        let ijk = voxel(p, &r, tk);
        let b = [ijk[0] / BRICK[0], ijk[1] / BRICK[1], ijk[2] / BRICK[2]];
        if jump(p, &scene.cells, b) == 0 {
            match out.last_mut() {
                Some(s) if s[1] == k => s[1] = k + 1,
                _ => out.push([k, k + 1]),
            }
        }
    }
    out
}

/// Renders the whole frame: RGB floats, row-major, top row first. Only the rays of the
/// volume's [`Scene::footprint`] are cast; the other pixels are background.
pub fn render(scene: &Scene, vol: &Packed) -> Vec<[f32; 3]> {
    let p = &scene.params;
    let [w, h, ..] = p.image;
    let [x0, y0, x1, y1] = scene.footprint();
    let bg = [p.background[0], p.background[1], p.background[2]];
    let mut out = vec![bg; (w * h) as usize];
    out.par_chunks_mut(w as usize)
        .enumerate()
        .skip(y0 as usize)
        .take((y1 - y0) as usize)
        .for_each(|(py, row)| {
            for (px, o) in row
                .iter_mut()
                .enumerate()
                .take(x1 as usize)
                .skip(x0 as usize)
            {
                *o = pixel(scene, vol, px as u32, py as u32);
            }
        });
    out
}

/// The pixels of one 8-lane vector of a software adapter's workgroup: a block of
/// `LANES[0]` x `LANES[1]` (see `main` in raymarch.wgsl).
pub const LANES: [u32; 2] = [8, 1];

/// The steps a march of the frame takes (the same march as [`render`]).
pub fn count(scene: &Scene, vol: &Packed) -> Counts {
    let [x0, y0, x1, y1] = scene.footprint();
    let [lw, lh] = LANES;
    (0..(y1 - y0).div_ceil(lh))
        .into_par_iter()
        .map(|band| {
            let mut row = Counts::default();
            for bx in (x0..x1).step_by(lw as usize) {
                let mut slowest = 0;
                for py in (y0 + band * lh..y1).take(lh as usize) {
                    for px in bx..(bx + lw).min(x1) {
                        let mut c = Counts::default();
                        march(scene, vol, px, py, &mut c);
                        slowest = slowest.max(c.runs + c.jumps);
                        row = row + c;
                    }
                }
                row.lane_steps += slowest;
            }
            row
        })
        .reduce(Counts::default, |a, b| a + b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ceil_is_the_library_ceil_where_the_march_uses_it() {
        for x in [
            0.0f32,
            -0.0,
            1.0,
            -1.0,
            0.25,
            -0.25,
            2.999_999_8,
            3.000_000_2,
            -7.5,
            1e6,
            1e9,
            -1e9,
            12_345.5,
        ] {
            assert_eq!(ceil(x), x.ceil(), "{x}");
        }
        // Out of i32's range the jump still lands past the ray's end; NaN gives 0, which
        // max() then ignores, as it ignores NaN.
        assert!(ceil(3e9) >= 2.147e9 && ceil(-3e9) <= -2.147e9);
        assert_eq!(ceil(f32::NAN), 0.0);
    }

    /// Every pixel whose ray enters the box is in the footprint, which is at most three
    /// pixels wider each side than those pixels' bounds; an eye inside the box gets the
    /// whole image, a box out of view none of it.
    #[test]
    fn the_footprint_holds_every_ray_that_enters_the_box_and_little_else() {
        use crate::render::scene::{CameraSpec, Projection, SceneSpec, Skipping};
        use crate::render::tf::{Mode, TransferSpec};
        use crate::render::volume::{Quantizer, Volume};
        let vol = Volume {
            dims: [30, 20, 10],
            voxel_mm: [0.24, 0.24, 0.06],
            box_min_mm: [1.0, -2.0, 0.5],
            values: vec![0.01; 6000],
            geometry: Vec::new(),
            first_layer: 1,
            channel: "fused".into(),
            level: 0,
        };
        let packed = Packed::new(&vol, Quantizer::HEIGHTS);
        let lut = TransferSpec::default().lut(&Quantizer::HEIGHTS);
        let (w, h) = (97u32, 61u32);
        let (ortho, persp) = (Projection::Orthographic, Projection::Perspective);
        // (projection, azimuth, elevation, zoom, target, eye inside the box)
        let cases = [
            (ortho, -60.0, 30.0, 1.0, None, false),
            (ortho, 10.0, 90.0, 1.0, None, false),
            (ortho, -90.0, 0.0, 1.0, None, false),
            (ortho, 30.0, 45.0, 3.0, None, false),
            (persp, -60.0, 30.0, 1.0, None, false),
            (persp, 135.0, 60.0, 2.5, Some([2.0, -1.0, 0.5]), false),
            (ortho, -60.0, 30.0, 1.0, Some([400.0, 0.0, 0.0]), false),
            (persp, -60.0, 30.0, 1.0, None, true),
        ];
        for (k, (projection, az, el, zoom, target, inside)) in cases.into_iter().enumerate() {
            let camera = CameraSpec {
                projection,
                azimuth_deg: az,
                elevation_deg: el,
                zoom,
                target_mm: target,
                ..CameraSpec::default()
            };
            let spec = SceneSpec {
                width: w,
                height: h,
                camera,
                z_exaggeration: 1.0,
                mode: Mode::Composite,
                step_fraction: 0.5,
                skipping: Skipping::Off,
                jitter: false,
                geometry: None,
                background: [0.0; 3],
                clip_plane: None,
            };
            let mut scene = Scene::build(&packed, vol.box_min_mm, vol.voxel_mm, lut.clone(), &spec);
            let p = &mut scene.params;
            let (bmin, bmax) = (p.box_min, p.box_max);
            if inside {
                p.cam_origin = [2.0, -1.0, 0.7, 1.0];
            }
            let [x0, y0, x1, y1] = scene.footprint();
            let mut hit = [u32::MAX, u32::MAX, 0, 0];
            for py in 0..h {
                for px in 0..w {
                    let r = camera_ray(&scene.params, px, py);
                    let (a, b) = slab(&r, [bmin[0], bmin[1], bmin[2]], [bmax[0], bmax[1], bmax[2]]);
                    if a.max(0.0) < b {
                        assert!(
                            (x0..x1).contains(&px) && (y0..y1).contains(&py),
                            "case {k}: pixel ({px}, {py}) sees the box, footprint {:?}",
                            [x0, y0, x1, y1]
                        );
                        hit = [
                            hit[0].min(px),
                            hit[1].min(py),
                            hit[2].max(px + 1),
                            hit[3].max(py + 1),
                        ];
                    }
                }
            }
            if inside {
                assert_eq!([x0, y0, x1, y1], [0, 0, w, h], "case {k}");
            } else if hit[2] == 0 {
                assert!(
                    x0 == x1 || y0 == y1,
                    "case {k}: {:?} of no ray",
                    [x0, y0, x1, y1]
                );
            } else {
                let slack = [hit[0] - x0, hit[1] - y0, x1 - hit[2], y1 - hit[3]];
                assert!(slack.iter().all(|&s| s <= 3), "case {k}: slack {slack:?}");
            }
        }
    }

    #[test]
    fn jitter_is_deterministic_and_spread() {
        assert_eq!(jitter(3, 4), jitter(3, 4));
        let mean: f32 = (0..64)
            .flat_map(|x| (0..64).map(move |y| jitter(x, y)))
            .sum::<f32>()
            / 4096.0;
        assert!((mean - 0.5).abs() < 0.03, "{mean}");
        assert!((0..1000).all(|k| (0.0..1.0).contains(&jitter(k, 7))));
    }
}
