//! Scattered points -> the regular grid (appendix B).
//!
//! Vic-3D exports one (X, Y, Z) control point per correlation subset: a slightly distorted
//! lattice at the correlation step, with gaps where correlation failed. [`resample`] puts such
//! points on the regular [`Grid`] with the same character as MATLAB's / scipy's `griddata`:
//!
//! * a Delaunay triangulation of the distinct points (`delaunator`);
//! * [`Interp::Cubic`]: the Clough-Tocher C1 piecewise cubic (each triangle split into three at
//!   its centroid), with vertex gradients chosen to minimise the approximate curvature of the
//!   surface along the triangle edges (scipy's `estimate_gradients_2d_global`, after Nielson
//!   1983 and Renka & Cline 1984: Gauss-Seidel sweeps, tolerance 1e-6, at most 400 sweeps);
//! * [`Interp::Linear`]: barycentric on the Delaunay triangle; [`Interp::Nearest`]: the value of
//!   the closest input point;
//! * NaN outside the convex hull of the data and inside any triangle with an edge longer than
//!   [`ResampleParams::max_edge_mm`], for all three methods alike.
//!
//! Results are bit-identical across runs and thread counts: every grid row walks from a start
//! triangle found in one sequential pass, and the gradient sweeps update the vertices one
//! colour class at a time (no two neighbours share a colour), so the parallel updates never
//! read each other's results. That order differs from scipy's plain index order only within
//! the iteration tolerance.

use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::hash::{BuildHasherDefault, Hasher};
use std::ops::Range;
use std::time::{Duration, Instant};

use delaunator::{EMPTY, Point, triangulate};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::surface::grid::{Grid, Map2};

/// Nominal pitch of the Vic-3D control points (the correlation step size), mm.
const CONTROL_PITCH_MM: f64 = 0.240;

/// Stopping rule of the gradient iteration, as in scipy's `CloughTocher2DInterpolator`.
const GRADIENT_TOL: f64 = 1e-6;
const GRADIENT_MAXITER: usize = 400;

/// How far beyond a triangle edge, relative to the edge length, a node still counts as on it:
/// nodes exactly on the hull must not flicker to NaN with rounding.
const EDGE_EPS: f64 = 1e-10;

/// Interpolation method of [`resample`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Interp {
    /// Clough-Tocher C1 piecewise cubic (`griddata(..., 'cubic')`).
    #[default]
    Cubic,
    /// Barycentric on the Delaunay triangle (`griddata(..., 'linear')`).
    Linear,
    /// Value of the closest input point; still NaN where the other methods are.
    Nearest,
}

/// Options of [`resample`] and [`resample_many`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ResampleParams {
    pub interp: Interp,
    /// Grid nodes inside a triangle whose longest edge exceeds this are NaN ("hole"), mm.
    pub max_edge_mm: f64,
}

impl Default for ResampleParams {
    fn default() -> Self {
        // Intact data give edges up to ~2 pitches (cell diagonals of the jittered lattice),
        // and one or two dropped control points stretch that to ~3 pitches, still safe to
        // bridge. Longer edges span a real gap in the correlation (spatter, glare, a part
        // edge) or are the slivers the convex hull adds along a ragged outline; both must stay
        // NaN rather than be invented.
        ResampleParams {
            interp: Interp::Cubic,
            max_edge_mm: 4.0 * CONTROL_PITCH_MM,
        }
    }
}

/// Why [`resample`] could not run; bad input never panics.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResampleError {
    #[error("{points} points but {values} values")]
    LengthMismatch { points: usize, values: usize },
    #[error("need at least 3 distinct points with finite coordinates and values, got {0}")]
    TooFewPoints(usize),
    #[error("all {0} distinct points are collinear: there is no area to interpolate over")]
    Collinear(usize),
    #[error("{0} distinct points are more than the triangulation indices can address")]
    TooManyPoints(usize),
    #[error("max_edge_mm must be positive, got {0}")]
    InvalidMaxEdge(f64),
}

/// Resamples the values `z` at the points `xy` (mm) onto `grid`.
///
/// Points with a non-finite coordinate or value are dropped. Points with identical (X, Y) are
/// merged into one carrying the mean of their values: with repeated exports of a point the
/// mean is the better estimate, and it does not favour whichever copy came first. Nodes
/// outside the convex hull of the data, or inside a triangle with an edge longer than
/// `params.max_edge_mm`, are NaN.
///
/// Errors: `xy` and `z` differ in length, fewer than 3 distinct usable points, all of them
/// collinear, more points than the u32 indices allow, or a `max_edge_mm` that is not
/// positive.
pub fn resample(
    xy: &[[f64; 2]],
    z: &[f64],
    grid: &Grid,
    params: &ResampleParams,
) -> Result<Map2, ResampleError> {
    let mut maps = resample_many(xy, &[z], grid, params)?;
    Ok(maps.pop().unwrap_or_else(|| Map2::nan(grid)))
}

/// [`resample`] for several value sets at the same points (e.g. a surface's Z and the left
/// camera's intensity at the same control points), sharing the triangulation and the point
/// location; one map per value set, in order.
///
/// A point is used only if its coordinates and all of its values are finite, so that every
/// value set sees the same triangulation.
pub fn resample_many(
    xy: &[[f64; 2]],
    values: &[&[f64]],
    grid: &Grid,
    params: &ResampleParams,
) -> Result<Vec<Map2>, ResampleError> {
    let (fields, _) = run(xy, values, grid, params)?;
    Ok(fields
        .into_iter()
        .map(|f| Map2 {
            nx: grid.nx,
            ny: grid.ny,
            data: f.into_iter().map(|v| v as f32).collect(),
        })
        .collect())
}

/// Wall time of each stage of one [`run`].
#[derive(Debug, Clone, Default)]
struct Timings {
    prepare: Duration,
    delaunay: Duration,
    mesh: Duration,
    adjacency: Duration,
    system: Duration,
    gradients: Duration,
    evaluate: Duration,
    /// Gauss-Seidel sweeps per value set (cubic only).
    sweeps: Vec<usize>,
}

/// The whole pipeline; the fields stay f64 (row-major, x fastest) so tests can check them
/// below f32 resolution.
fn run(
    xy: &[[f64; 2]],
    values: &[&[f64]],
    grid: &Grid,
    params: &ResampleParams,
) -> Result<(Vec<Vec<f64>>, Timings), ResampleError> {
    if params.max_edge_mm.is_nan() || params.max_edge_mm <= 0.0 {
        return Err(ResampleError::InvalidMaxEdge(params.max_edge_mm));
    }
    let mut timings = Timings::default();
    let clock = Instant::now();
    let prepared = prepare(xy, values)?;
    timings.prepare = clock.elapsed();

    let clock = Instant::now();
    let tri = triangulate(&prepared.pts);
    timings.delaunay = clock.elapsed();

    let clock = Instant::now();
    let pts = prepared.pts.iter().map(|p| [p.x, p.y]).collect();
    let mesh = Mesh::new(pts, tri)?;
    timings.mesh = clock.elapsed();

    let clock = Instant::now();
    let adjacency = match params.interp {
        Interp::Linear => None,
        Interp::Cubic | Interp::Nearest => Some(Adjacency::build(&mesh)),
    };
    timings.adjacency = clock.elapsed();
    let clock = Instant::now();
    let system = match (&adjacency, params.interp) {
        (Some(adj), Interp::Cubic) => Some(Curvature::build(&mesh, adj)),
        _ => None,
    };
    timings.system = clock.elapsed();

    let clock = Instant::now();
    let mut gradients = Vec::new();
    if let (Some(adj), Some(system)) = (&adjacency, &system) {
        // The value sets are independent systems on the same matrix: solve them side by side.
        let solved: Vec<(Vec<[f64; 2]>, usize)> = prepared
            .values
            .par_iter()
            .map(|f| system.solve(adj, f))
            .collect();
        for (g, sweeps) in solved {
            gradients.push(g);
            timings.sweeps.push(sweeps);
        }
    }
    timings.gradients = clock.elapsed();

    let clock = Instant::now();
    let eval = Evaluator {
        mesh: &mesh,
        adjacency: adjacency.as_ref(),
        values: &prepared.values,
        gradients: &gradients,
        interp: params.interp,
        max_edge2: params.max_edge_mm * params.max_edge_mm,
        grid,
    };
    let fields = eval.fields();
    timings.evaluate = clock.elapsed();
    Ok((fields, timings))
}

/// The distinct usable points and their (merged) values.
struct Prepared {
    pts: Vec<Point>,
    values: Vec<Vec<f64>>,
}

fn prepare(xy: &[[f64; 2]], values: &[&[f64]]) -> Result<Prepared, ResampleError> {
    if let Some(v) = values.iter().find(|v| v.len() != xy.len()) {
        return Err(ResampleError::LengthMismatch {
            points: xy.len(),
            values: v.len(),
        });
    }
    let mut slot: HashMap<(u64, u64), usize, BuildHasherDefault<BitsHasher>> =
        HashMap::with_capacity_and_hasher(xy.len(), BuildHasherDefault::default());
    let mut pts = Vec::with_capacity(xy.len());
    let mut count: Vec<u32> = Vec::with_capacity(xy.len());
    let mut sums: Vec<Vec<f64>> = values
        .iter()
        .map(|_| Vec::with_capacity(xy.len()))
        .collect();
    for (i, &[x, y]) in xy.iter().enumerate() {
        if !(x.is_finite() && y.is_finite() && values.iter().all(|v| v[i].is_finite())) {
            continue;
        }
        // `+ 0.0` turns -0.0 into 0.0 so both spellings of one coordinate merge.
        let key = ((x + 0.0).to_bits(), (y + 0.0).to_bits());
        match slot.entry(key) {
            Entry::Occupied(e) => {
                let k = *e.get();
                count[k] += 1;
                for (s, v) in sums.iter_mut().zip(values) {
                    s[k] += v[i];
                }
            }
            Entry::Vacant(e) => {
                e.insert(pts.len());
                pts.push(Point { x, y });
                count.push(1);
                for (s, v) in sums.iter_mut().zip(values) {
                    s.push(v[i]);
                }
            }
        }
    }
    for s in &mut sums {
        for (v, &c) in s.iter_mut().zip(&count) {
            if c > 1 {
                *v /= f64::from(c);
            }
        }
    }
    if pts.len() < 3 {
        return Err(ResampleError::TooFewPoints(pts.len()));
    }
    // Halfedge ids (3 per triangle, up to 2 triangles per point) must fit in u32.
    if pts.len() > (u32::MAX / 8) as usize {
        return Err(ResampleError::TooManyPoints(pts.len()));
    }
    Ok(Prepared { pts, values: sums })
}

/// A cheap deterministic hasher for coordinate bit patterns (SipHash costs more than the
/// rest of the deduplication and its keyed randomness buys nothing here).
#[derive(Default)]
struct BitsHasher(u64);

impl Hasher for BitsHasher {
    fn finish(&self) -> u64 {
        // splitmix64 finaliser: spreads the mantissa bits into the bits the table indexes by.
        let mut h = self.0;
        h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        h ^ (h >> 31)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(23) ^ v).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    }
}

#[inline]
fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

#[inline]
fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

#[inline]
fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

/// Marks a hull edge in [`Tri::twin`].
const NO_TWIN: u32 = u32::MAX;

/// Triangles per parallel work item when building the mesh.
const TRI_CHUNK: usize = 8192;

/// One triangle: edge `k` runs from `v[k]` to `v[(k + 1) % 3]`; `twin[k]` is `3 t + k'` for
/// the same edge as edge `k'` of neighbour `t`, or [`NO_TWIN`] on the hull. One 24-byte record
/// per triangle keeps a walk step to one cache line.
#[derive(Clone, Copy)]
struct Tri {
    v: [u32; 3],
    twin: [u32; 3],
}

/// The Delaunay triangulation of the distinct points.
struct Mesh {
    pts: Vec<[f64; 2]>,
    tri: Vec<Tri>,
    /// +1 when the triangles run counter-clockwise in (x, y), -1 otherwise; measured rather
    /// than assumed because delaunator documents a y-down convention.
    orient: f64,
    /// `[x_min, x_max, y_min, y_max]` of the points, widened by the edge tolerance.
    bbox: [f64; 4],
}

impl Mesh {
    fn new(pts: Vec<[f64; 2]>, dt: delaunator::Triangulation) -> Result<Mesh, ResampleError> {
        let mut bbox = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for p in &pts {
            bbox[0] = bbox[0].min(p[0]);
            bbox[1] = bbox[1].max(p[0]);
            bbox[2] = bbox[2].min(p[1]);
            bbox[3] = bbox[3].max(p[1]);
        }
        let n = pts.len();
        let (w, h) = (bbox[1] - bbox[0], bbox[3] - bbox[2]);
        // Triangles are renumbered in row-major order of their centroids on cells about one
        // point spacing wide. delaunator numbers them in insertion order (a spiral about its
        // seed), so triangles next to each other along a grid row lie far apart in memory;
        // in row order the walks and patch lookups stay in cache. The second bound keeps the
        // cell count near n for very elongated data.
        let cell = (w * h / n as f64).sqrt().max(w.max(h) / n as f64);
        let ncx = ((w / cell) as usize + 1).min(n);
        let ncy = ((h / cell) as usize + 1).min(n);
        let corners = |t: usize| {
            let v = &dt.triangles[3 * t..3 * t + 3];
            [pts[v[0]], pts[v[1]], pts[v[2]]]
        };
        let ntri = dt.triangles.len() / 3;
        let mut keys = vec![0usize; ntri];
        // Per chunk: summed |area| and the largest signed area. Fixed chunks summed in order
        // keep the (rounded) total independent of the thread count.
        let parts: Vec<(f64, f64)> = keys
            .par_chunks_mut(TRI_CHUNK)
            .enumerate()
            .map(|(chunk, keys)| {
                let (mut area2, mut largest) = (0.0, 0.0f64);
                for (t, key) in (chunk * TRI_CHUNK..).zip(keys.iter_mut()) {
                    let [a, b, c] = corners(t);
                    let s = cross(sub(b, a), sub(c, a));
                    area2 += s.abs();
                    if s.abs() > largest.abs() {
                        largest = s;
                    }
                    let cx = (((a[0] + b[0] + c[0]) / 3.0 - bbox[0]) / cell) as usize;
                    let cy = (((a[1] + b[1] + c[1]) / 3.0 - bbox[2]) / cell) as usize;
                    *key = cy.min(ncy - 1) * ncx + cx.min(ncx - 1);
                }
                (area2, largest)
            })
            .collect();
        let (mut area2, mut largest) = (0.0, 0.0f64);
        for (a, l) in parts {
            area2 += a;
            if l.abs() > largest.abs() {
                largest = l;
            }
        }
        // Points collinear in decimal are rarely collinear in binary: delaunator then returns
        // slivers instead of nothing, so the test is on the covered area relative to the
        // extent. The largest triangle, far from degenerate, gives the orientation.
        let extent = w.max(h);
        if area2.is_nan() || area2 <= 1e-10 * extent * extent {
            return Err(ResampleError::Collinear(n));
        }
        // Stable counting sort of the triangles by cell: rank = new index of each old one.
        let mut next = vec![0usize; ncx * ncy + 1];
        for &k in &keys {
            next[k + 1] += 1;
        }
        for k in 0..ncx * ncy {
            next[k + 1] += next[k];
        }
        let mut order = vec![0usize; ntri];
        let mut rank = vec![0u32; ntri];
        for (t, &k) in keys.iter().enumerate() {
            order[next[k]] = t;
            rank[t] = next[k] as u32;
            next[k] += 1;
        }
        // Records in the old order first: neighbours were created close together in time, so
        // the rank look-ups stay local; the reordering then moves one record per triangle.
        let mut old = vec![
            Tri {
                v: [0; 3],
                twin: [NO_TWIN; 3]
            };
            ntri
        ];
        old.par_chunks_mut(TRI_CHUNK)
            .enumerate()
            .for_each(|(chunk, recs)| {
                for (t, rec) in (chunk * TRI_CHUNK..).zip(recs.iter_mut()) {
                    for k in 0..3 {
                        let e = 3 * t + k;
                        rec.v[k] = dt.triangles[e] as u32;
                        let twin = dt.halfedges[e];
                        if twin != EMPTY {
                            rec.twin[k] = 3 * rank[twin / 3] + (twin % 3) as u32;
                        }
                    }
                }
            });
        let tri = order.par_iter().map(|&t| old[t]).collect();
        let slack = 1e-9 * (w + h);
        Ok(Mesh {
            pts,
            tri,
            orient: largest.signum(),
            bbox: [
                bbox[0] - slack,
                bbox[1] + slack,
                bbox[2] - slack,
                bbox[3] + slack,
            ],
        })
    }

    /// Across edge `k` of triangle `t`: the neighbour and the edge's index there, if `k` is
    /// not a hull edge.
    #[inline]
    fn twin(&self, t: usize, k: usize) -> Option<(usize, usize)> {
        let e = self.tri[t].twin[k];
        (e != NO_TWIN).then_some((e as usize / 3, e as usize % 3))
    }

    #[inline]
    fn vertices(&self, t: usize) -> [usize; 3] {
        self.tri[t].v.map(|v| v as usize)
    }

    #[inline]
    fn corners(&self, t: usize) -> [[f64; 2]; 3] {
        let [a, b, c] = self.vertices(t);
        [self.pts[a], self.pts[b], self.pts[c]]
    }

    fn centroid(&self, t: usize) -> [f64; 2] {
        let [a, b, c] = self.corners(t);
        [(a[0] + b[0] + c[0]) / 3.0, (a[1] + b[1] + c[1]) / 3.0]
    }

    fn in_bbox(&self, p: [f64; 2]) -> bool {
        p[0] >= self.bbox[0] && p[0] <= self.bbox[1] && p[1] >= self.bbox[2] && p[1] <= self.bbox[3]
    }

    /// Whether `p` lies beyond edge `k` of triangle `t`, i.e. outside it across that edge.
    #[inline]
    fn beyond(&self, t: usize, k: usize, p: [f64; 2]) -> bool {
        let v = self.tri[t].v;
        let a = self.pts[v[k] as usize];
        let b = self.pts[v[(k + 1) % 3] as usize];
        let ab = sub(b, a);
        self.orient * cross(ab, sub(p, a)) < -EDGE_EPS * dot(ab, ab)
    }

    /// Visibility walk from triangle `t` towards `p`: cross any edge that has `p` beyond it.
    /// Returns `(triangle, true)` for the triangle holding `p`, or `(triangle, false)` when the
    /// walk would leave through a hull edge: the hull is convex, so `p` is then outside it.
    fn locate(&self, p: [f64; 2], mut t: usize) -> (usize, bool) {
        let ntri = self.tri.len();
        // The edge we came in through has `p` on its inner side; skipping it saves a test.
        let mut entry = 3;
        // A walk in a Delaunay triangulation never revisits a triangle; the cap only guards
        // against rounding in degenerate (cocircular) configurations.
        for _ in 0..ntri + 8 {
            let exit = (0..3).find(|&k| k != entry && self.beyond(t, k, p));
            match exit {
                None => return (t, true),
                Some(k) => {
                    let Some((next, back)) = self.twin(t, k) else {
                        return (t, false);
                    };
                    t = next;
                    entry = back;
                }
            }
        }
        match (0..ntri).find(|&s| (0..3).all(|k| !self.beyond(s, k, p))) {
            Some(s) => (s, true),
            None => (t, false),
        }
    }

    fn longest_edge2(&self, t: usize) -> f64 {
        let [a, b, c] = self.corners(t);
        let ab = sub(b, a);
        let bc = sub(c, b);
        let ca = sub(a, c);
        dot(ab, ab).max(dot(bc, bc)).max(dot(ca, ca))
    }

    /// Barycentric coordinates of `p` in triangle `t`, summing to 1 exactly.
    fn barycentric(&self, t: usize, p: [f64; 2]) -> [f64; 3] {
        let [a, b, c] = self.corners(t);
        let det = cross(sub(b, a), sub(c, a));
        let la = cross(sub(b, p), sub(c, p)) / det;
        let lb = cross(sub(c, p), sub(a, p)) / det;
        [la, lb, 1.0 - la - lb]
    }
}

/// Vertex neighbours in the triangulation (compressed rows).
struct Adjacency {
    start: Vec<u32>,
    nbr: Vec<u32>,
}

impl Adjacency {
    fn build(mesh: &Mesh) -> Adjacency {
        let n = mesh.pts.len();
        let mut start = vec![0u32; n + 1];
        for tri in &mesh.tri {
            for k in 0..3 {
                start[tri.v[k] as usize + 1] += 1;
                // A hull edge belongs to one triangle only: count it for its end vertex too.
                if tri.twin[k] == NO_TWIN {
                    start[tri.v[(k + 1) % 3] as usize + 1] += 1;
                }
            }
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        let mut fill: Vec<u32> = start[..n].to_vec();
        let mut nbr = vec![0u32; start[n] as usize];
        let mut push = |from: u32, to: u32| {
            nbr[fill[from as usize] as usize] = to;
            fill[from as usize] += 1;
        };
        for tri in &mesh.tri {
            for k in 0..3 {
                let (a, b) = (tri.v[k], tri.v[(k + 1) % 3]);
                push(a, b);
                if tri.twin[k] == NO_TWIN {
                    push(b, a);
                }
            }
        }
        Adjacency { start, nbr }
    }

    #[inline]
    fn range(&self, i: usize) -> Range<usize> {
        self.start[i] as usize..self.start[i + 1] as usize
    }
}

/// The linear system of the curvature-minimising vertex gradients.
///
/// Along each edge `e = p_j - p_i` (length `L`) the interpolant is the cubic Hermite curve fixed
/// by the values and the gradient projections `g_i . e`, `g_j . e`; its squared second
/// derivative integrated over the edge is a quadratic form in the gradients. Setting the
/// derivative of the sum over all edges to zero gives, per vertex,
/// `(4 sum_j e e^T / L^3) g_i = sum_j (6 (f_j - f_i) - 2 g_j . e) e / L^3`,
/// a symmetric positive definite system that Gauss-Seidel solves vertex by vertex.
struct Curvature {
    /// Inverse of `4 sum_j e e^T / L^3` per vertex as `[xx, xy, yy]`; zero where singular.
    qinv: Vec<[f64; 3]>,
    /// `e / L^(3/2)` per adjacency entry, so that `e e^T / L^3 = w w^T`.
    w: Vec<[f64; 2]>,
    /// The vertices grouped by colour, no two neighbours sharing one: the vertices of one
    /// colour depend only on other colours, so each colour updates in parallel and the result
    /// does not depend on the thread count.
    order: Vec<u32>,
    classes: Vec<Range<usize>>,
}

impl Curvature {
    fn build(mesh: &Mesh, adj: &Adjacency) -> Curvature {
        let n = mesh.pts.len();
        // The colouring is independent of the weights: build both at once.
        let (w, (order, classes)) = rayon::join(|| edge_weights(mesh, adj), || colour(adj, n));
        let qinv = (0..n)
            .into_par_iter()
            .map(|i| {
                let (mut qxx, mut qxy, mut qyy) = (0.0, 0.0, 0.0);
                for wk in &w[adj.range(i)] {
                    qxx += 4.0 * wk[0] * wk[0];
                    qxy += 4.0 * wk[0] * wk[1];
                    qyy += 4.0 * wk[1] * wk[1];
                }
                let det = qxx * qyy - qxy * qxy;
                let trace = qxx + qyy;
                // Singular only for a vertex whose edges are all parallel (or that no triangle
                // uses); its gradient then stays zero instead of poisoning its neighbours.
                if det > 1e-12 * trace * trace {
                    [qyy / det, -qxy / det, qxx / det]
                } else {
                    [0.0; 3]
                }
            })
            .collect();
        Curvature {
            qinv,
            w,
            order,
            classes,
        }
    }

    /// Vertex gradients for the values `f`, and the number of sweeps used.
    fn solve(&self, adj: &Adjacency, f: &[f64]) -> (Vec<[f64; 2]>, usize) {
        let n = f.len();
        // Right-hand side `6 sum_j (f_j - f_i) e / L^3`, with `1 / L^(3/2) = |w|^3`.
        let c: Vec<[f64; 2]> = (0..n)
            .into_par_iter()
            .map(|i| {
                let r = adj.range(i);
                let (mut cx, mut cy) = (0.0, 0.0);
                for (&j, wk) in adj.nbr[r.clone()].iter().zip(&self.w[r]) {
                    let w2 = dot(*wk, *wk);
                    let d = 6.0 * (f[j as usize] - f[i]) * w2 * w2.sqrt();
                    cx += d * wk[0];
                    cy += d * wk[1];
                }
                [cx, cy]
            })
            .collect();
        // Start from the weighted least-squares plane through the neighbours. It is what the
        // update gives when every neighbour's slope matches its edge's difference quotient, so
        // linear data are solved before the first sweep (exact to rounding instead of to the
        // tolerance), and smooth data need fewer sweeps.
        let mut g: Vec<[f64; 2]> = self
            .qinv
            .par_iter()
            .zip(&c)
            .map(|(q, ci)| {
                let (rx, ry) = (2.0 / 3.0 * ci[0], 2.0 / 3.0 * ci[1]);
                [q[0] * rx + q[1] * ry, q[1] * rx + q[2] * ry]
            })
            .collect();
        let widest = self.classes.iter().map(|r| r.len()).max().unwrap_or(0);
        let mut updated = vec![([0.0; 2], true); widest];
        for sweep in 1..=GRADIENT_MAXITER {
            let mut converged = true;
            for class in &self.classes {
                let verts = &self.order[class.clone()];
                let out = &mut updated[..verts.len()];
                out.par_iter_mut()
                    .zip(verts.par_iter())
                    .with_min_len(1024)
                    .for_each(|(o, &i)| *o = self.update(adj, &c, &g, i as usize));
                for (&i, &(new, ok)) in verts.iter().zip(out.iter()) {
                    g[i as usize] = new;
                    converged &= ok;
                }
            }
            if converged {
                return (g, sweep);
            }
        }
        // Like scipy, keep the last iterate if the tolerance was not reached.
        (g, GRADIENT_MAXITER)
    }

    /// The Gauss-Seidel update of vertex `i`, and whether it moved by less than the tolerance
    /// (scipy's rule: absolute for gradients below 1, relative above).
    #[inline]
    fn update(
        &self,
        adj: &Adjacency,
        c: &[[f64; 2]],
        g: &[[f64; 2]],
        i: usize,
    ) -> ([f64; 2], bool) {
        let q = self.qinv[i];
        if q == [0.0; 3] {
            return (g[i], true);
        }
        let r = adj.range(i);
        let (mut ax, mut ay) = (0.0, 0.0);
        for (&j, wk) in adj.nbr[r.clone()].iter().zip(&self.w[r]) {
            let gj = g[j as usize];
            let d = wk[0] * gj[0] + wk[1] * gj[1];
            ax += d * wk[0];
            ay += d * wk[1];
        }
        let rx = c[i][0] - 2.0 * ax;
        let ry = c[i][1] - 2.0 * ay;
        let new = [q[0] * rx + q[1] * ry, q[1] * rx + q[2] * ry];
        let change = (new[0] - g[i][0]).abs().max((new[1] - g[i][1]).abs());
        let scale = new[0].abs().max(new[1].abs()).max(1.0);
        (new, change < GRADIENT_TOL * scale)
    }
}

/// `e / L^(3/2)` for every adjacency entry (edge `e` of length `L`).
fn edge_weights(mesh: &Mesh, adj: &Adjacency) -> Vec<[f64; 2]> {
    const CHUNK: usize = 4096;
    let mut w = vec![[0.0; 2]; adj.nbr.len()];
    w.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(chunk, out)| {
            let k0 = chunk * CHUNK;
            // The vertex whose row holds entry k0 (start[0] = 0, so the point is at least 1).
            let mut i = adj.start.partition_point(|&s| s as usize <= k0) - 1;
            for (k, wk) in (k0..).zip(out.iter_mut()) {
                while adj.start[i + 1] as usize <= k {
                    i += 1;
                }
                let e = sub(mesh.pts[adj.nbr[k] as usize], mesh.pts[i]);
                let len = dot(e, e).sqrt();
                let sk = 1.0 / (len * len.sqrt());
                *wk = [e[0] * sk, e[1] * sk];
            }
        });
    w
}

/// Greedy colouring of the vertex graph in index order; returns the vertices sorted by colour
/// (by index within a colour) and each colour's range in that list.
fn colour(adj: &Adjacency, n: usize) -> (Vec<u32>, Vec<Range<usize>>) {
    let mut colour = vec![usize::MAX; n];
    // seen[c] == i: colour c is taken by a neighbour of vertex i.
    let mut seen: Vec<usize> = Vec::new();
    for i in 0..n {
        for &j in &adj.nbr[adj.range(i)] {
            let cj = colour[j as usize];
            if cj != usize::MAX {
                seen[cj] = i;
            }
        }
        let c = (0..seen.len())
            .find(|&c| seen[c] != i)
            .unwrap_or(seen.len());
        if c == seen.len() {
            seen.push(usize::MAX);
        }
        colour[i] = c;
    }
    let mut next = vec![0usize; seen.len() + 1];
    for &c in &colour {
        next[c + 1] += 1;
    }
    for c in 0..seen.len() {
        next[c + 1] += next[c];
    }
    let classes = (0..seen.len()).map(|c| next[c]..next[c + 1]).collect();
    let mut order = vec![0u32; n];
    for (i, &c) in colour.iter().enumerate() {
        order[next[c]] = i as u32;
        next[c] += 1;
    }
    (order, classes)
}

/// The value-independent part of the Clough-Tocher patch at one grid node.
struct Patch {
    v: [usize; 3],
    p: [[f64; 2]; 3],
    centroid: [f64; 2],
    lambda: [f64; 3],
    /// Per edge `m` (from corner `m` to `m + 1`): where, as a fraction of the edge, the
    /// cross-edge direction through the centroid meets the edge.
    sigma: [f64; 3],
}

impl Patch {
    fn new(mesh: &Mesh, t: usize, lambda: [f64; 3]) -> Patch {
        let v = mesh.vertices(t);
        let p = mesh.corners(t);
        let centroid = mesh.centroid(t);
        let mut sigma = [0.5; 3];
        for (m, s) in sigma.iter_mut().enumerate() {
            // The cross-edge derivative is made linear along each edge in the direction from
            // this triangle's centroid to its neighbour's: both triangles pick the same
            // direction (so the surface is C1 across the edge) and the choice is affine
            // invariant (no blow-up on slivers), as in scipy. On the hull the direction is
            // from the edge midpoint to the centroid, i.e. sigma = 1/2.
            let Some((twin, _)) = mesh.twin(t, m) else {
                continue;
            };
            let dir = sub(mesh.centroid(twin), centroid);
            let pm = p[m];
            let pn = p[(m + 1) % 3];
            let q = cross(sub(centroid, pm), dir) / cross(sub(pn, pm), dir);
            if q.is_finite() {
                *s = q;
            }
        }
        Patch {
            v,
            p,
            centroid,
            lambda,
            sigma,
        }
    }

    /// The Clough-Tocher cubic for vertex values `f` and gradients `g`.
    ///
    /// Each of the three sub-triangles (corner `m`, corner `m + 1`, centroid) carries a cubic
    /// in Bernstein-Bezier form. Corner values and gradients fix the control points next to
    /// the corners; the one next to each outer edge midpoint makes the cross-edge derivative
    /// linear along that edge; the rest follow from C1 continuity between the sub-triangles.
    fn eval(&self, f: &[f64], g: &[[f64; 2]]) -> f64 {
        let fv = [f[self.v[0]], f[self.v[1]], f[self.v[2]]];
        let gv = [g[self.v[0]], g[self.v[1]], g[self.v[2]]];
        let c = self.centroid;
        // Edge control points near corner m (ep) and near corner m + 1 (em) of edge m; the
        // point one third from each corner towards the centroid (s1).
        let mut ep = [0.0; 3];
        let mut em = [0.0; 3];
        let mut s1 = [0.0; 3];
        for m in 0..3 {
            let n = (m + 1) % 3;
            let e = sub(self.p[n], self.p[m]);
            ep[m] = fv[m] + dot(gv[m], e) / 3.0;
            em[m] = fv[n] - dot(gv[n], e) / 3.0;
            s1[m] = fv[m] + dot(gv[m], sub(c, self.p[m])) / 3.0;
        }
        // Interior point of sub-triangle m. With the cross-edge direction scaled to run from
        // the edge point q = p_m + sigma (p_n - p_m) to the centroid, linearity of that
        // derivative along the edge fixes it.
        let mut inner = [0.0; 3];
        for m in 0..3 {
            let n = (m + 1) % 3;
            let sg = self.sigma[m];
            let e = sub(self.p[n], self.p[m]);
            let q = [self.p[m][0] + sg * e[0], self.p[m][1] + sg * e[1]];
            let gsum = [gv[m][0] + gv[n][0], gv[m][1] + gv[n][1]];
            inner[m] = dot(gsum, sub(c, q)) / 6.0 + (1.0 - sg) * ep[m] + sg * em[m];
        }
        // C1 across the spokes: the point two thirds out along spoke m averages s1 and the
        // interior points of the two sub-triangles sharing that spoke; the centroid value
        // averages the three.
        let mut s2 = [0.0; 3];
        for m in 0..3 {
            s2[m] = (s1[m] + inner[m] + inner[(m + 2) % 3]) / 3.0;
        }
        let z = (s2[0] + s2[1] + s2[2]) / 3.0;

        // The sub-triangle holding the node is the one opposite the smallest coordinate.
        let l = self.lambda;
        let k = if l[0] <= l[1] && l[0] <= l[2] {
            0
        } else if l[1] <= l[2] {
            1
        } else {
            2
        };
        let m = (k + 1) % 3;
        let n = (k + 2) % 3;
        let ui = l[m] - l[k];
        let uj = l[n] - l[k];
        let uc = 3.0 * l[k];
        ui * ui * ui * fv[m]
            + uj * uj * uj * fv[n]
            + uc * uc * uc * z
            + 3.0 * ui * ui * uj * ep[m]
            + 3.0 * ui * uj * uj * em[m]
            + 3.0 * ui * ui * uc * s1[m]
            + 3.0 * uj * uj * uc * s1[n]
            + 3.0 * ui * uc * uc * s2[m]
            + 3.0 * uj * uc * uc * s2[n]
            + 6.0 * ui * uj * uc * inner[m]
    }
}

struct Evaluator<'a> {
    mesh: &'a Mesh,
    adjacency: Option<&'a Adjacency>,
    values: &'a [Vec<f64>],
    gradients: &'a [Vec<[f64; 2]>],
    interp: Interp,
    max_edge2: f64,
    grid: &'a Grid,
}

impl Evaluator<'_> {
    fn fields(&self) -> Vec<Vec<f64>> {
        let (nx, ny, k) = (self.grid.nx, self.grid.ny, self.values.len());
        if k == 0 || nx == 0 || ny == 0 {
            return vec![Vec::new(); k];
        }
        // Row starts come from one sequential walk down the first column, so each row's walk,
        // and thus which of two triangles a node on their shared edge lands in, does not
        // depend on how rows are spread over threads.
        let mut starts = Vec::with_capacity(ny);
        let mut t = 0;
        for j in 0..ny {
            t = self
                .mesh
                .locate([self.grid.x_mm(0), self.grid.y_mm(j)], t)
                .0;
            starts.push(t);
        }
        // Rows interleave the value sets so one walk serves them all.
        let mut buf = vec![0.0f64; k * nx * ny];
        buf.par_chunks_mut(k * nx)
            .zip(starts.par_iter())
            .enumerate()
            .for_each(|(j, (row, &t0))| self.fill_row(j, t0, row));
        let mut fields: Vec<Vec<f64>> = (0..k).map(|_| Vec::with_capacity(nx * ny)).collect();
        for row in buf.chunks_exact(k * nx) {
            for (field, part) in fields.iter_mut().zip(row.chunks_exact(nx)) {
                field.extend_from_slice(part);
            }
        }
        fields
    }

    fn fill_row(&self, j: usize, mut t: usize, row: &mut [f64]) {
        let nx = self.grid.nx;
        let y = self.grid.y_mm(j);
        for i in 0..nx {
            let p = [self.grid.x_mm(i), y];
            let mut found = false;
            if self.mesh.in_bbox(p) {
                let (tt, inside) = self.mesh.locate(p, t);
                t = tt;
                found = inside && self.mesh.longest_edge2(t) <= self.max_edge2;
            }
            if !found {
                for s in 0..self.values.len() {
                    row[s * nx + i] = f64::NAN;
                }
                continue;
            }
            let lambda = self.mesh.barycentric(t, p);
            match self.interp {
                Interp::Linear => {
                    let v = self.mesh.vertices(t);
                    for (s, f) in self.values.iter().enumerate() {
                        row[s * nx + i] =
                            lambda[0] * f[v[0]] + lambda[1] * f[v[1]] + lambda[2] * f[v[2]];
                    }
                }
                Interp::Nearest => {
                    let v = self.nearest(t, lambda, p);
                    for (s, f) in self.values.iter().enumerate() {
                        row[s * nx + i] = f[v];
                    }
                }
                Interp::Cubic => {
                    let patch = Patch::new(self.mesh, t, lambda);
                    for (s, (f, g)) in self.values.iter().zip(self.gradients).enumerate() {
                        row[s * nx + i] = patch.eval(f, g);
                    }
                }
            }
        }
    }

    /// The input point closest to `p`: start at the triangle's corner with the largest
    /// barycentric weight and step to any closer neighbour. In a Delaunay triangulation a
    /// point that is not the nearest always has a strictly closer neighbour, so this ends at
    /// the nearest point.
    fn nearest(&self, t: usize, lambda: [f64; 3], p: [f64; 2]) -> usize {
        let v = self.mesh.vertices(t);
        let mut best = if lambda[0] >= lambda[1] && lambda[0] >= lambda[2] {
            v[0]
        } else if lambda[1] >= lambda[2] {
            v[1]
        } else {
            v[2]
        };
        let Some(adj) = self.adjacency else {
            return best;
        };
        let d2 = |i: usize| {
            let d = sub(self.mesh.pts[i], p);
            dot(d, d)
        };
        let mut best_d2 = d2(best);
        loop {
            let mut next = best;
            for &j in &adj.nbr[adj.range(best)] {
                let dj = d2(j as usize);
                if dj < best_d2 {
                    best_d2 = dj;
                    next = j as usize;
                }
            }
            if next == best {
                return best;
            }
            best = next;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// splitmix64 -> uniform [0, 1): reproducible without a dependency.
    struct Rng(u64);

    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64
        }

        /// Uniform in [-a, a).
        fn sym(&mut self, a: f64) -> f64 {
            a * (2.0 * self.next() - 1.0)
        }
    }

    /// A `nx` x `ny` lattice at `pitch` from the origin, each point moved by up to
    /// `jitter * pitch` in x and y.
    fn lattice(nx: usize, ny: usize, pitch: f64, jitter: f64, seed: u64) -> Vec<[f64; 2]> {
        let mut rng = Rng(seed);
        let mut pts = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            for i in 0..nx {
                pts.push([
                    i as f64 * pitch + rng.sym(jitter * pitch),
                    j as f64 * pitch + rng.sym(jitter * pitch),
                ]);
            }
        }
        pts
    }

    fn mesh_of(xy: &[[f64; 2]]) -> Mesh {
        let pts: Vec<Point> = xy.iter().map(|&[x, y]| Point { x, y }).collect();
        Mesh::new(xy.to_vec(), triangulate(&pts)).unwrap()
    }

    fn params(interp: Interp) -> ResampleParams {
        ResampleParams {
            interp,
            ..ResampleParams::default()
        }
    }

    fn field(
        xy: &[[f64; 2]],
        z: &[f64],
        grid: &Grid,
        interp: Interp,
    ) -> Result<Vec<f64>, ResampleError> {
        let (mut f, _) = run(xy, &[z], grid, &params(interp))?;
        Ok(f.swap_remove(0))
    }

    /// Largest absolute error over the finite nodes, and how many nodes are finite.
    fn max_error(grid: &Grid, out: &[f64], truth: impl Fn(f64, f64) -> f64) -> (f64, usize) {
        let mut worst: f64 = 0.0;
        let mut finite = 0;
        for j in 0..grid.ny {
            for i in 0..grid.nx {
                let v = out[j * grid.nx + i];
                if v.is_finite() {
                    finite += 1;
                    worst = worst.max((v - truth(grid.x_mm(i), grid.y_mm(j))).abs());
                }
            }
        }
        (worst, finite)
    }

    /// A grid strictly inside the lattice, off the data points.
    fn inner_grid(nx: usize, ny: usize, pitch: f64) -> Grid {
        Grid {
            origin_mm: [pitch * 1.37, pitch * 1.21],
            spacing_mm: pitch * 0.61,
            nx: ((nx - 3) as f64 / 0.61) as usize,
            ny: ((ny - 3) as f64 / 0.61) as usize,
        }
    }

    #[test]
    fn linear_functions_are_reproduced_by_cubic_and_linear() {
        let pitch = 0.24;
        let xy = lattice(40, 30, pitch, 0.3, 1);
        let plane = |x: f64, y: f64| 3.0 + 0.7 * x - 1.3 * y;
        let z: Vec<f64> = xy.iter().map(|p| plane(p[0], p[1])).collect();
        // A grid over the whole data, so nodes on and near the hull are covered too.
        let grid = Grid::over_region([0.0, 40.0 * pitch], [0.0, 30.0 * pitch], pitch / 2.0);
        for interp in [Interp::Cubic, Interp::Linear] {
            let out = field(&xy, &z, &grid, interp).unwrap();
            let (err, finite) = max_error(&grid, &out, plane);
            assert!(finite > grid.len() * 8 / 10, "{interp:?}: {finite} finite");
            assert!(err < 1e-9, "{interp:?}: max error {err}");
        }
        // Nearest is piecewise constant, so its error is a sizeable part of a pitch's rise.
        let out = field(&xy, &z, &grid, Interp::Nearest).unwrap();
        let (err, _) = max_error(&grid, &out, plane);
        assert!(err > 0.05, "nearest max error {err}");
        // The public f32 output is the f64 result rounded.
        let map = resample(&xy, &z, &grid, &params(Interp::Cubic)).unwrap();
        let (j, i) = (grid.ny / 2, grid.nx / 3);
        let want = plane(grid.x_mm(i), grid.y_mm(j)) as f32;
        assert_eq!(map.get(i, j), want);
    }

    #[test]
    fn quadratics_are_reproduced_given_exact_gradients() {
        let pitch = 0.24;
        let xy = lattice(12, 10, pitch, 0.35, 2);
        let mesh = mesh_of(&xy);
        let quad = |x: f64, y: f64| 0.5 + x - 2.0 * y + 1.5 * x * x - 0.8 * x * y + 2.5 * y * y;
        let f: Vec<f64> = xy.iter().map(|p| quad(p[0], p[1])).collect();
        let g: Vec<[f64; 2]> = xy
            .iter()
            .map(|p| {
                [
                    1.0 + 3.0 * p[0] - 0.8 * p[1],
                    -2.0 - 0.8 * p[0] + 5.0 * p[1],
                ]
            })
            .collect();
        let mut rng = Rng(3);
        let mut checked = 0;
        for t in 0..mesh.tri.len() {
            for _ in 0..5 {
                let (a, b) = (rng.next(), rng.next());
                let (a, b) = if a + b > 1.0 {
                    (1.0 - a, 1.0 - b)
                } else {
                    (a, b)
                };
                let lambda = [1.0 - a - b, a, b];
                let [p0, p1, p2] = mesh.corners(t);
                let p = [
                    lambda[0] * p0[0] + lambda[1] * p1[0] + lambda[2] * p2[0],
                    lambda[0] * p0[1] + lambda[1] * p1[1] + lambda[2] * p2[1],
                ];
                let v = Patch::new(&mesh, t, lambda).eval(&f, &g);
                assert!((v - quad(p[0], p[1])).abs() < 1e-12, "{v} at {p:?}");
                checked += 1;
            }
        }
        assert!(checked > 500);
    }

    #[test]
    fn cubic_is_far_more_accurate_than_linear_on_smooth_surfaces() {
        let pitch = 0.24;
        let (nx, ny) = (120, 90);
        let xy = lattice(nx, ny, pitch, 0.3, 4);
        let grid = inner_grid(nx, ny, pitch);
        type Surface = fn(f64, f64) -> f64;
        let surfaces: [(&str, Surface); 2] = [
            ("gentle", |x, y| (x / 7.0).sin() * (y / 5.0).cos()),
            ("wavy", |x, y| {
                0.2 * (x / 1.1).sin() * (y / 0.9).cos() + 0.05 * x
            }),
        ];
        for (name, fun) in surfaces {
            let z: Vec<f64> = xy.iter().map(|p| fun(p[0], p[1])).collect();
            // (max, rms) error over the grid, which lies inside the data: no NaN allowed.
            let stats = |out: &[f64]| {
                let (mut max, mut sum2) = (0.0f64, 0.0);
                for j in 0..grid.ny {
                    for i in 0..grid.nx {
                        let (x, y) = (grid.x_mm(i), grid.y_mm(j));
                        let e = (out[j * grid.nx + i] - fun(x, y)).abs();
                        assert!(e.is_finite(), "{name}: NaN at ({x}, {y})");
                        max = max.max(e);
                        sum2 += e * e;
                    }
                }
                (max, (sum2 / grid.len() as f64).sqrt())
            };
            let c = stats(&field(&xy, &z, &grid, Interp::Cubic).unwrap());
            let l = stats(&field(&xy, &z, &grid, Interp::Linear).unwrap());
            let msg = format!("{name}: cubic (max, rms) {c:?}, linear {l:?}");
            assert!(c.0 < l.0 / 5.0, "{msg}");
            assert!(c.1 < l.1 / 8.0, "{msg}");
        }
    }

    #[test]
    fn surface_is_c1_along_a_fine_transect() {
        // Rough data make every kink or step at a triangle edge stand out.
        let pitch = 0.24;
        let xy = lattice(30, 20, pitch, 0.3, 5);
        let mut rng = Rng(6);
        let z: Vec<f64> = xy.iter().map(|_| rng.sym(1.0)).collect();
        let dx = 2e-4;
        let grid = Grid {
            origin_mm: [1.0, 2.345],
            spacing_mm: dx,
            nx: 20_000,
            ny: 1,
        };
        let second_diff = |out: &[f64]| {
            let mut worst_step: f64 = 0.0;
            let mut worst_curv: f64 = 0.0;
            for w in out.windows(3) {
                assert!(w.iter().all(|v| v.is_finite()));
                worst_step = worst_step.max((w[1] - w[0]).abs());
                worst_curv = worst_curv.max((w[2] - 2.0 * w[1] + w[0]).abs() / (dx * dx));
            }
            (worst_step / dx, worst_curv)
        };
        let (slope_c, curv_c) = second_diff(&field(&xy, &z, &grid, Interp::Cubic).unwrap());
        let (slope_l, curv_l) = second_diff(&field(&xy, &z, &grid, Interp::Linear).unwrap());
        // No steps: difference quotients stay at slope scale (values +-1 over ~0.2 mm).
        assert!(slope_c < 60.0, "cubic max |dz/dx| {slope_c}");
        assert!(slope_l < 60.0, "linear max |dz/dx| {slope_l}");
        // No kinks: a slope jump s shows as s / dx in the second difference quotient, which
        // linear interpolation (C0 only) exhibits and the C1 cubic must not.
        assert!(curv_l > 5e3, "linear kinks {curv_l}");
        assert!(curv_c < 1.5e3, "cubic max |d2z/dx2| {curv_c}");
    }

    #[test]
    fn nodes_outside_the_hull_are_nan() {
        // Interior points jittered, the outer ring exact: the hull is the square [0, 9.6]^2.
        let pitch = 0.24;
        let n = 41;
        let mut rng = Rng(7);
        let mut xy = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let edge = i == 0 || j == 0 || i == n - 1 || j == n - 1;
                let (dx, dy) = if edge {
                    (0.0, 0.0)
                } else {
                    (rng.sym(0.07), rng.sym(0.07))
                };
                xy.push([i as f64 * pitch + dx, j as f64 * pitch + dy]);
            }
        }
        let side = (n - 1) as f64 * pitch;
        let z: Vec<f64> = xy.iter().map(|p| p[0] + 2.0 * p[1]).collect();
        // Nodes at odd multiples of 0.05 mm never sit on the hull itself.
        let grid = Grid {
            origin_mm: [-2.025, -1.975],
            spacing_mm: 0.1,
            nx: 140,
            ny: 140,
        };
        for interp in [Interp::Cubic, Interp::Linear, Interp::Nearest] {
            let out = field(&xy, &z, &grid, interp).unwrap();
            let mut inside = 0;
            for j in 0..grid.ny {
                for i in 0..grid.nx {
                    let (x, y) = (grid.x_mm(i), grid.y_mm(j));
                    let hull = (0.0..=side).contains(&x) && (0.0..=side).contains(&y);
                    let v = out[j * grid.nx + i];
                    assert_eq!(v.is_finite(), hull, "{interp:?} at ({x}, {y}): {v}");
                    inside += usize::from(hull);
                }
            }
            assert!(inside > 9000);
        }
    }

    #[test]
    fn holes_in_the_data_stay_nan() {
        let pitch = 0.24;
        let centre = [6.0, 4.0];
        let radius = 1.5;
        let dist = |p: [f64; 2]| ((p[0] - centre[0]).powi(2) + (p[1] - centre[1]).powi(2)).sqrt();
        let xy: Vec<[f64; 2]> = lattice(50, 35, pitch, 0.3, 8)
            .into_iter()
            .filter(|&p| dist(p) > radius)
            .collect();
        let z: Vec<f64> = xy.iter().map(|p| (p[0] / 3.0).sin() + p[1]).collect();
        let grid = inner_grid(50, 35, pitch);
        for interp in [Interp::Cubic, Interp::Linear, Interp::Nearest] {
            let out = field(&xy, &z, &grid, interp).unwrap();
            let mut nan_in_disc = 0;
            for j in 0..grid.ny {
                for i in 0..grid.nx {
                    let d = dist([grid.x_mm(i), grid.y_mm(j)]);
                    let v = out[j * grid.nx + i];
                    if d < radius - 0.5 {
                        assert!(
                            v.is_nan(),
                            "{interp:?}: value {v} inside the hole (d = {d})"
                        );
                        nan_in_disc += 1;
                    } else if d > radius + 0.3 {
                        assert!(v.is_finite(), "{interp:?}: NaN outside the hole (d = {d})");
                    }
                }
            }
            assert!(nan_in_disc > 50);
        }
        // Without the edge limit the hole is bridged: it is the limit that keeps it empty.
        let bridged = ResampleParams {
            interp: Interp::Cubic,
            max_edge_mm: f64::INFINITY,
        };
        let (out, _) = run(&xy, &[&z], &grid, &bridged).unwrap();
        assert!(out[0].iter().all(|v| v.is_finite()));
    }

    #[test]
    fn duplicate_points_are_merged_to_their_mean() {
        let pitch = 0.24;
        let base = lattice(20, 15, pitch, 0.3, 9);
        let plane = |p: &[f64; 2]| 1.0 + 0.5 * p[0] + 0.25 * p[1];
        let mut xy = base.clone();
        let mut z: Vec<f64> = base.iter().map(plane).collect();
        // Every point again with +1, every third a third time with +2: means +0.5 and +1.
        for (k, p) in base.iter().enumerate() {
            xy.push(*p);
            z.push(plane(p) + 1.0);
            if k % 3 == 0 {
                xy.push(*p);
                z.push(plane(p) + 2.0);
            }
        }
        // Summed and divided as the merge does, so the comparison below can be exact.
        let mean: Vec<f64> = base
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let (a, b) = (plane(p), plane(p) + 1.0);
                if k % 3 == 0 {
                    (a + b + (a + 2.0)) / 3.0
                } else {
                    (a + b) / 2.0
                }
            })
            .collect();
        let grid = inner_grid(20, 15, pitch);
        for interp in [Interp::Cubic, Interp::Linear, Interp::Nearest] {
            let dup = field(&xy, &z, &grid, interp).unwrap();
            let single = field(&base, &mean, &grid, interp).unwrap();
            assert!(dup.iter().all(|v| v.is_finite()), "{interp:?}");
            assert_eq!(dup, single, "{interp:?}");
        }
        // -0.0 and 0.0 are one point.
        let xy = [[0.0, 0.0], [-0.0, 0.0], [1.0, 0.0], [0.0, 1.0]];
        let z = [1.0, 3.0, 2.0, 2.0];
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 1.0,
            nx: 1,
            ny: 1,
        };
        let wide = ResampleParams {
            interp: Interp::Linear,
            max_edge_mm: 2.0,
        };
        let (out, _) = run(&xy, &[&z], &grid, &wide).unwrap();
        assert_eq!(out, vec![vec![2.0]]);
    }

    #[test]
    fn too_few_or_collinear_points_are_errors() {
        let grid = Grid::over_region([0.0, 1.0], [0.0, 1.0], 0.25);
        let p = ResampleParams::default();
        assert_eq!(
            resample(&[[0.0, 0.0], [1.0, 0.0]], &[1.0, 2.0], &grid, &p),
            Err(ResampleError::TooFewPoints(2))
        );
        // Three points, but two are one point.
        assert_eq!(
            resample(
                &[[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]],
                &[1.0, 2.0, 3.0],
                &grid,
                &p
            ),
            Err(ResampleError::TooFewPoints(2))
        );
        // A NaN value or coordinate removes its point.
        assert_eq!(
            resample(
                &[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
                &[1.0, f64::NAN, 3.0],
                &grid,
                &p
            ),
            Err(ResampleError::TooFewPoints(2))
        );
        assert_eq!(
            resample(
                &[[0.0, 0.0], [f64::NAN, 0.0], [0.0, 1.0]],
                &[1.0, 2.0, 3.0],
                &grid,
                &p
            ),
            Err(ResampleError::TooFewPoints(2))
        );
        let line: Vec<[f64; 2]> = (0..50)
            .map(|i| [i as f64 * 0.1, 0.5 + i as f64 * 0.05])
            .collect();
        let z = vec![1.0; line.len()];
        for interp in [Interp::Cubic, Interp::Linear, Interp::Nearest] {
            assert_eq!(
                resample(&line, &z, &grid, &params(interp)),
                Err(ResampleError::Collinear(50))
            );
        }
        assert_eq!(
            resample(&line, &z[1..], &grid, &p),
            Err(ResampleError::LengthMismatch {
                points: 50,
                values: 49
            })
        );
        let bad = ResampleParams {
            max_edge_mm: 0.0,
            ..p
        };
        let tri = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]];
        assert_eq!(
            resample(&tri, &[1.0, 2.0, 3.0], &grid, &bad),
            Err(ResampleError::InvalidMaxEdge(0.0))
        );
    }

    #[test]
    fn results_are_bit_identical_across_runs_and_thread_counts() {
        let pitch = 0.24;
        let xy = lattice(60, 45, pitch, 0.3, 10);
        let mut rng = Rng(11);
        let z: Vec<f64> = xy
            .iter()
            .map(|p| (p[0] / 2.0).sin() + 0.01 * rng.sym(1.0))
            .collect();
        let intensity: Vec<f64> = xy.iter().map(|_| rng.next()).collect();
        let grid = Grid::over_region([-0.5, 15.0], [-0.5, 11.0], 0.11);
        let bits = |maps: Vec<Map2>| -> Vec<u32> {
            maps.iter()
                .flat_map(|m| m.data.iter().map(|v| v.to_bits()))
                .collect()
        };
        for interp in [Interp::Cubic, Interp::Linear, Interp::Nearest] {
            let p = params(interp);
            let go = || bits(resample_many(&xy, &[&z, &intensity], &grid, &p).unwrap());
            let first = go();
            assert_eq!(first, go(), "{interp:?}");
            let one_thread = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap()
                .install(go);
            assert_eq!(first, one_thread, "{interp:?}");
            // Each value set of resample_many equals its own resample.
            let alone = bits(vec![resample(&xy, &intensity, &grid, &p).unwrap()]);
            assert_eq!(&first[first.len() / 2..], &alone[..], "{interp:?}");
        }
    }

    #[test]
    fn nearest_picks_the_nearest_point() {
        let mut rng = Rng(12);
        let xy: Vec<[f64; 2]> = (0..400)
            .map(|_| [rng.next() * 5.0, rng.next() * 4.0])
            .collect();
        let z: Vec<f64> = (0..xy.len()).map(|k| k as f64).collect();
        let grid = Grid::over_region([0.0, 5.0], [0.0, 4.0], 0.037);
        let p = ResampleParams {
            interp: Interp::Nearest,
            max_edge_mm: f64::INFINITY,
        };
        let map = resample(&xy, &z, &grid, &p).unwrap();
        let mut checked = 0;
        let mut not_a_corner = 0;
        let mesh = mesh_of(&xy);
        for j in 0..grid.ny {
            for i in 0..grid.nx {
                let v = map.get(i, j);
                if v.is_nan() {
                    continue;
                }
                let q = [grid.x_mm(i), grid.y_mm(j)];
                let d2 = |p: &[f64; 2]| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
                let (best, _) = xy
                    .iter()
                    .enumerate()
                    .map(|(k, p)| (k, d2(p)))
                    .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
                assert_eq!(v as usize, best, "at {q:?}");
                checked += 1;
                // Count the nodes whose nearest point is not a corner of their triangle, so
                // the test shows the walk beyond the triangle is exercised.
                let (t, _) = mesh.locate(q, 0);
                not_a_corner += usize::from(!mesh.vertices(t).contains(&best));
            }
        }
        assert!(checked > 10_000, "{checked}");
        assert!(not_a_corner > 0);
    }

    #[test]
    fn many_value_sets_keep_their_order() {
        let pitch = 0.24;
        let xy = lattice(15, 12, pitch, 0.3, 13);
        let a: Vec<f64> = xy.iter().map(|p| p[0]).collect();
        let b: Vec<f64> = xy.iter().map(|p| 10.0 + p[1]).collect();
        let grid = inner_grid(15, 12, pitch);
        let maps = resample_many(&xy, &[&a, &b], &grid, &ResampleParams::default()).unwrap();
        assert_eq!(maps.len(), 2);
        let (i, j) = (3, 4);
        assert!((f64::from(maps[0].get(i, j)) - grid.x_mm(i)).abs() < 1e-5);
        assert!((f64::from(maps[1].get(i, j)) - 10.0 - grid.y_mm(j)).abs() < 1e-5);
        assert!(
            resample_many(&xy, &[], &grid, &ResampleParams::default())
                .unwrap()
                .is_empty()
        );
    }

    /// Each vertex's neighbours read straight off the triangles, sorted.
    fn neighbours(mesh: &Mesh) -> Vec<Vec<usize>> {
        let mut nb = vec![Vec::new(); mesh.pts.len()];
        for t in 0..mesh.tri.len() {
            let v = mesh.vertices(t);
            for a in 0..3 {
                for b in 0..3 {
                    if a != b && !nb[v[a]].contains(&v[b]) {
                        nb[v[a]].push(v[b]);
                    }
                }
            }
        }
        for list in &mut nb {
            list.sort_unstable();
        }
        nb
    }

    #[test]
    fn invalid_max_edge_is_an_error() {
        let tri = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]];
        let grid = Grid::over_region([0.0, 1.0], [0.0, 1.0], 0.25);
        for bad in [0.0, -0.0, -1.0, f64::NEG_INFINITY, f64::NAN] {
            let p = ResampleParams {
                interp: Interp::Linear,
                max_edge_mm: bad,
            };
            let r = resample(&tri, &[1.0, 2.0, 3.0], &grid, &p);
            // Matched rather than compared: NaN never equals itself.
            assert!(
                matches!(r, Err(ResampleError::InvalidMaxEdge(v)) if v.to_bits() == bad.to_bits()),
                "{bad}: {r:?}"
            );
        }
    }

    #[test]
    fn max_edge_limit_includes_an_edge_of_exactly_that_length() {
        // One triangle with longest edge 2 mm (squared 4, exact); z = x + y.
        let xy = [[0.0, 0.0], [2.0, 0.0], [1.0, 1.0]];
        let z = [0.0, 2.0, 2.0];
        let grid = Grid {
            origin_mm: [1.0, 0.5],
            spacing_mm: 1.0,
            nx: 1,
            ny: 1,
        };
        // (1, 0.5) is 0.5 from (1, 1) and farther from the others.
        for (interp, want) in [
            (Interp::Linear, 1.5),
            (Interp::Cubic, 1.5),
            (Interp::Nearest, 2.0),
        ] {
            let at = |max_edge_mm| {
                let p = ResampleParams {
                    interp,
                    max_edge_mm,
                };
                run(&xy, &[&z], &grid, &p).unwrap().0[0][0]
            };
            let v = at(2.0);
            assert!((v - want).abs() < 1e-12, "{interp:?}: {v}");
            assert!(at(2.0 - 1e-9).is_nan(), "{interp:?}");
        }
    }

    #[test]
    fn points_with_any_non_finite_part_are_dropped() {
        let grid = Grid::over_region([0.0, 1.0], [0.0, 1.0], 0.25);
        let p = ResampleParams::default();
        let tri = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]];
        let z = [1.0, 2.0, 3.0];
        for k in 0..3 {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                for axis in 0..2 {
                    let mut xy = tri;
                    xy[k][axis] = bad;
                    assert_eq!(
                        resample(&xy, &z, &grid, &p),
                        Err(ResampleError::TooFewPoints(2)),
                        "point {k}, axis {axis} = {bad}"
                    );
                }
                let mut zz = z;
                zz[k] = bad;
                assert_eq!(
                    resample(&tri, &zz, &grid, &p),
                    Err(ResampleError::TooFewPoints(2)),
                    "value {k} = {bad}"
                );
                // A gap in one value set removes the point from every set.
                assert_eq!(
                    resample_many(&tri, &[&z, &zz], &grid, &p),
                    Err(ResampleError::TooFewPoints(2)),
                    "second set, value {k} = {bad}"
                );
            }
        }
    }

    #[test]
    fn nodes_on_the_hull_and_its_corners_have_values() {
        // An exact 5 x 5 lattice: the hull is its bounding square. Nodes at half the pitch put
        // the outer nodes on the hull edges, at products that round differently from the data.
        let pitch = 0.24;
        let mut xy = Vec::new();
        for j in 0..5 {
            for i in 0..5 {
                xy.push([i as f64 * pitch, j as f64 * pitch]);
            }
        }
        let plane = |x: f64, y: f64| 1.0 + x - 2.0 * y;
        let z: Vec<f64> = xy.iter().map(|p| plane(p[0], p[1])).collect();
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: pitch / 2.0,
            nx: 9,
            ny: 9,
        };
        for interp in [Interp::Cubic, Interp::Linear, Interp::Nearest] {
            let out = field(&xy, &z, &grid, interp).unwrap();
            let (err, finite) = max_error(&grid, &out, plane);
            assert_eq!(finite, grid.len(), "{interp:?}");
            if interp != Interp::Nearest {
                assert!(err < 1e-9, "{interp:?}: {err}");
            }
        }
    }

    #[test]
    fn empty_grids_give_empty_maps() {
        let xy = lattice(5, 5, 0.24, 0.3, 22);
        let z: Vec<f64> = xy.iter().map(|p| p[0]).collect();
        for (nx, ny) in [(0, 3), (3, 0), (0, 0)] {
            let grid = Grid {
                origin_mm: [0.3, 0.3],
                spacing_mm: 0.1,
                nx,
                ny,
            };
            for interp in [Interp::Cubic, Interp::Linear, Interp::Nearest] {
                let map = resample(&xy, &z, &grid, &params(interp)).unwrap();
                assert_eq!((map.nx, map.ny), (nx, ny));
                assert!(map.data.is_empty());
            }
        }
    }

    #[test]
    fn bands_far_from_square_keep_each_axis_extent() {
        // Each band lies farther from the origin along one axis than it extends along the
        // other, so a bounding box that took one axis's limits from the other would cut it.
        let pitch = 0.24;
        for (x0, y0, nx, ny) in [(0.0, 10.0, 17, 5), (10.0, 0.0, 5, 17)] {
            let xy: Vec<[f64; 2]> = lattice(nx, ny, pitch, 0.3, 23)
                .into_iter()
                .map(|p| [p[0] + x0, p[1] + y0])
                .collect();
            let plane = |x: f64, y: f64| 0.5 * x + 0.25 * y;
            let z: Vec<f64> = xy.iter().map(|p| plane(p[0], p[1])).collect();
            let g = inner_grid(nx, ny, pitch);
            let grid = Grid {
                origin_mm: [g.origin_mm[0] + x0, g.origin_mm[1] + y0],
                ..g
            };
            for interp in [Interp::Cubic, Interp::Linear, Interp::Nearest] {
                let out = field(&xy, &z, &grid, interp).unwrap();
                let (_, finite) = max_error(&grid, &out, plane);
                assert_eq!(finite, grid.len(), "{interp:?} band at ({x0}, {y0})");
            }
        }
    }

    #[test]
    fn longest_edge_is_the_longest_of_all_three() {
        let xy = lattice(10, 8, 0.24, 0.35, 24);
        let mesh = mesh_of(&xy);
        for t in 0..mesh.tri.len() {
            let c = mesh.corners(t);
            let d2 = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
            let want = d2(c[0], c[1]).max(d2(c[1], c[2])).max(d2(c[2], c[0]));
            assert_eq!(mesh.longest_edge2(t), want, "triangle {t}");
        }
    }

    #[test]
    fn adjacency_lists_each_triangle_edge_once_from_both_ends() {
        let xy = lattice(9, 7, 0.24, 0.3, 25);
        let mesh = mesh_of(&xy);
        let adj = Adjacency::build(&mesh);
        for (i, want) in neighbours(&mesh).iter().enumerate() {
            let mut got: Vec<usize> = adj.nbr[adj.range(i)].iter().map(|&j| j as usize).collect();
            got.sort_unstable();
            assert_eq!(&got, want, "vertex {i}");
        }
    }

    #[test]
    fn colour_classes_are_a_greedy_proper_colouring() {
        let xy = lattice(12, 9, 0.24, 0.3, 26);
        let mesh = mesh_of(&xy);
        let adj = Adjacency::build(&mesh);
        let n = mesh.pts.len();
        let (order, classes) = colour(&adj, n);
        let nb = neighbours(&mesh);
        let mut class_of = vec![usize::MAX; n];
        let mut end = 0;
        for (c, r) in classes.iter().enumerate() {
            assert_eq!(r.start, end, "classes are contiguous");
            end = r.end;
            let verts = &order[r.clone()];
            assert!(
                verts.windows(2).all(|w| w[0] < w[1]),
                "class {c} in index order"
            );
            for &v in verts {
                assert_eq!(class_of[v as usize], usize::MAX, "vertex {v} twice");
                class_of[v as usize] = c;
            }
        }
        assert_eq!(end, n);
        for i in 0..n {
            for &j in &nb[i] {
                assert_ne!(class_of[i], class_of[j], "neighbours {i} and {j}");
            }
            // Greedy in index order: every smaller colour is taken by an earlier neighbour.
            for smaller in 0..class_of[i] {
                assert!(
                    nb[i].iter().any(|&j| j < i && class_of[j] == smaller),
                    "vertex {i} skipped colour {smaller}"
                );
            }
        }
    }

    #[test]
    fn gradients_solve_the_curvature_system() {
        // The edge energy differentiated by hand: for the Hermite cubic along e = p_j - p_i
        // (length L) with end slopes a = g_i . e / L, b = g_j . e / L and rise df,
        // d/dg_i of the integral of its squared second derivative is
        // (8 g_i . e + 4 g_j . e - 12 df) e / L^3. Summed over each vertex's edges and halved
        // it is a dense linear system here, solved directly. The iteration must land within
        // its 1e-6 tolerance of that solution, on several meshes.
        for seed in 27..32 {
            let xy = lattice(8, 7, 0.24, 0.3, seed);
            let mesh = mesh_of(&xy);
            let adj = Adjacency::build(&mesh);
            let system = Curvature::build(&mesh, &adj);
            let mut rng = Rng(seed + 100);
            let f: Vec<f64> = xy.iter().map(|_| rng.sym(1.0)).collect();
            let (g, sweeps) = system.solve(&adj, &f);
            assert!(sweeps < GRADIENT_MAXITER, "seed {seed}: {sweeps} sweeps");
            let n = xy.len();
            let m = 2 * n;
            let mut a = vec![vec![0.0f64; m + 1]; m];
            for (i, nb) in neighbours(&mesh).iter().enumerate() {
                for &j in nb {
                    let e = [xy[j][0] - xy[i][0], xy[j][1] - xy[i][1]];
                    let l3 = (e[0] * e[0] + e[1] * e[1]).powf(1.5);
                    for r in 0..2 {
                        for c in 0..2 {
                            a[2 * i + r][2 * i + c] += 4.0 * e[r] * e[c] / l3;
                            a[2 * i + r][2 * j + c] += 2.0 * e[r] * e[c] / l3;
                        }
                        a[2 * i + r][m] += 6.0 * (f[j] - f[i]) * e[r] / l3;
                    }
                }
            }
            // Gaussian elimination with partial pivoting, then back substitution.
            for col in 0..m {
                let p = (col..m)
                    .max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))
                    .unwrap();
                a.swap(col, p);
                let pivot = a[col].clone();
                for row in &mut a[col + 1..] {
                    let k = row[col] / pivot[col];
                    for (v, pv) in row[col..].iter_mut().zip(&pivot[col..]) {
                        *v -= k * pv;
                    }
                }
            }
            let mut x = vec![0.0; m];
            for r in (0..m).rev() {
                let s: f64 = (r + 1..m).map(|c| a[r][c] * x[c]).sum();
                x[r] = (a[r][m] - s) / a[r][r];
            }
            let mut worst: f64 = 0.0;
            for i in 0..n {
                for r in 0..2 {
                    let want = x[2 * i + r];
                    worst = worst.max((g[i][r] - want).abs() / want.abs().max(1.0));
                }
            }
            assert!(
                worst < GRADIENT_TOL,
                "seed {seed}: off the direct solution by {worst}"
            );
        }
    }

    #[test]
    fn linear_data_converge_in_one_sweep() {
        // The starting plane fit is exact for linear data (constants included), so the first
        // sweep changes nothing beyond rounding.
        let xy = lattice(10, 8, 0.24, 0.3, 29);
        let grid = inner_grid(10, 8, 0.24);
        let flat = vec![0.7; xy.len()];
        let plane: Vec<f64> = xy.iter().map(|p| 0.2 + 3.0 * p[0] - 5.0 * p[1]).collect();
        let (_, t) = run(&xy, &[&flat, &plane], &grid, &params(Interp::Cubic)).unwrap();
        assert_eq!(t.sweeps, vec![1, 1]);
    }

    #[test]
    fn cross_edge_derivative_is_linear_along_every_edge() {
        // The Clough-Tocher condition on the outer edges: the derivative across each edge, in
        // the direction both triangles sharing it use (between their centroids; on the hull,
        // from the edge midpoint to the centroid), is linear along the edge. Checked with
        // arbitrary values and gradients by a second difference along the edge of a one-sided
        // difference quotient: for a cubic the quotient's error is linear along the edge too.
        let xy = lattice(6, 5, 0.24, 0.35, 30);
        let mesh = mesh_of(&xy);
        let mut rng = Rng(31);
        let f: Vec<f64> = xy.iter().map(|_| rng.sym(1.0)).collect();
        let g: Vec<[f64; 2]> = xy.iter().map(|_| [rng.sym(5.0), rng.sym(5.0)]).collect();
        let (mut hull, mut inner) = (0, 0);
        for t in 0..mesh.tri.len() {
            let corners = mesh.corners(t);
            let c = mesh.centroid(t);
            let value = |p: [f64; 2]| Patch::new(&mesh, t, mesh.barycentric(t, p)).eval(&f, &g);
            for m in 0..3 {
                let (a, b) = (corners[m], corners[(m + 1) % 3]);
                // Pointing into t.
                let d = match mesh.twin(t, m) {
                    Some((s, _)) => {
                        inner += 1;
                        sub(c, mesh.centroid(s))
                    }
                    None => {
                        hull += 1;
                        sub(c, [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0])
                    }
                };
                let h = 1e-6;
                let deriv = |s: f64| {
                    let p = [a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])];
                    let q = [p[0] + h * d[0], p[1] + h * d[1]];
                    (value(q) - value(p)) / h
                };
                let (d0, d1, d2) = (deriv(0.25), deriv(0.5), deriv(0.75));
                let scale = d0.abs().max(d1.abs()).max(d2.abs()).max(1.0);
                let bend = (d0 - 2.0 * d1 + d2).abs() / scale;
                assert!(bend < 1e-5, "triangle {t} edge {m}: {d0} {d1} {d2}");
            }
        }
        assert!(hull > 0 && inner > 0);
    }

    /// One full surface (425 x 316 jittered control points at 0.240 mm over 102 x 76 mm) onto
    /// the 425 x 316 grid. Run in release mode:
    /// `cargo test --release -p stereoct-ingest resample -- --ignored --nocapture`.
    /// With `STEREOCT_BENCH_DIR` set, also writes `points.csv` (x,y,z), `grid.txt` and
    /// `rust_cubic.csv` there for `tests/python/bench_scipy_griddata.py`.
    #[test]
    #[ignore = "timing of a full surface; run in release with --ignored --nocapture"]
    fn resample_timing_full_surface() {
        let pitch = 0.240;
        let xy = lattice(425, 316, pitch, 0.25, 2024);
        let mut rng = Rng(2025);
        let truth = |x: f64, y: f64| (x / 7.0).sin() * (y / 5.0).cos();
        let smooth: Vec<f64> = xy.iter().map(|p| truth(p[0], p[1])).collect();
        // Powder-like roughness (+-20 um) on a 2 mm offset.
        let rough: Vec<f64> = smooth.iter().map(|z| 2.0 + z + rng.sym(0.02)).collect();
        let intensity: Vec<f64> = xy.iter().map(|_| rng.next()).collect();
        let grid = Grid::over_region([0.0, 102.0], [0.0, 76.0], pitch);
        assert_eq!((grid.nx, grid.ny), (425, 316));
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let report = |name: &str, values: &[&[f64]], interp: Interp| {
            let mut best: Option<(Duration, Timings)> = None;
            let mut fields = Vec::new();
            for _ in 0..5 {
                let clock = Instant::now();
                let (f, t) = run(&xy, values, &grid, &params(interp)).unwrap();
                let total = clock.elapsed();
                if best.as_ref().is_none_or(|b| total < b.0) {
                    best = Some((total, t));
                }
                fields = f;
            }
            let Some((total, t)) = best else {
                return fields;
            };
            println!(
                "{name:<26} total {:6.1} ms | dedup {:4.1} delaunay {:4.1} mesh {:4.1} \
                 adjacency {:4.1} system {:4.1} gradients {:4.1} {:?} sweeps, evaluate {:4.1}",
                ms(total),
                ms(t.prepare),
                ms(t.delaunay),
                ms(t.mesh),
                ms(t.adjacency),
                ms(t.system),
                ms(t.gradients),
                t.sweeps,
                ms(t.evaluate),
            );
            fields
        };
        println!("threads: {}", rayon::current_num_threads());
        let cubic = report("cubic, smooth", &[&smooth], Interp::Cubic);
        report("cubic, rough", &[&rough], Interp::Cubic);
        report(
            "cubic, rough + intensity",
            &[&rough, &intensity],
            Interp::Cubic,
        );
        let linear = report("linear, smooth", &[&smooth], Interp::Linear);
        report("nearest, smooth", &[&smooth], Interp::Nearest);
        let stats = |out: &[f64]| {
            let (mut max, mut sum2, mut n, mut nan) = (0.0f64, 0.0, 0usize, 0usize);
            for j in 0..grid.ny {
                for i in 0..grid.nx {
                    let v = out[j * grid.nx + i];
                    if v.is_nan() {
                        nan += 1;
                        continue;
                    }
                    let e = v - truth(grid.x_mm(i), grid.y_mm(j));
                    max = max.max(e.abs());
                    sum2 += e * e;
                    n += 1;
                }
            }
            (max, (sum2 / n as f64).sqrt(), nan)
        };
        let (cmax, crms, cnan) = stats(&cubic[0]);
        let (lmax, lrms, lnan) = stats(&linear[0]);
        println!("cubic  vs sin(x/7)cos(y/5): max {cmax:.3e} rms {crms:.3e} ({cnan} NaN)");
        println!("linear vs sin(x/7)cos(y/5): max {lmax:.3e} rms {lrms:.3e} ({lnan} NaN)");

        if let Ok(dir) = std::env::var("STEREOCT_BENCH_DIR") {
            use std::fmt::Write as _;
            let dir = std::path::PathBuf::from(dir);
            std::fs::create_dir_all(&dir).unwrap();
            let mut s = String::from("x,y,z\n");
            for (p, z) in xy.iter().zip(&smooth) {
                writeln!(s, "{:.17e},{:.17e},{:.17e}", p[0], p[1], z).unwrap();
            }
            std::fs::write(dir.join("points.csv"), s).unwrap();
            let g = format!(
                "{:.17e} {:.17e} {:.17e} {} {}\n",
                grid.origin_mm[0], grid.origin_mm[1], grid.spacing_mm, grid.nx, grid.ny
            );
            std::fs::write(dir.join("grid.txt"), g).unwrap();
            let mut s = String::new();
            for v in &cubic[0] {
                writeln!(s, "{v:.17e}").unwrap();
            }
            std::fs::write(dir.join("rust_cubic.csv"), s).unwrap();
            println!("wrote {}", dir.display());
        }
    }
}
