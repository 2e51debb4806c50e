//! Stereo subset matching and triangulation: left image control points -> right image
//! positions -> world X, Y, Z.
//!
//! The standard recipe (Pan et al. 2013): control points on a lattice every `step` px;
//! ZNSSD criterion; inverse-compositional Gauss-Newton with a first-order (affine) shape
//! function, the Hessian computed once per subset on the left image; bicubic B-spline
//! interpolation of the right image from prefiltered coefficients. Initial guesses come from
//! an epipolar-constrained ZNCC search at a few seed points, then spread to the lattice
//! neighbours (each point starts from its best-correlated solved neighbour), wave by wave so
//! the waves run in parallel and the result does not depend on the thread count. A
//! [`WaveSolver`] (the engine's GPU one) can match the waves instead of the CPU.

mod informed;
mod spline;
mod subset;

use std::io::Write;

use nalgebra::{Matrix3, Point2, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use self::informed::{Informed, Regions, noise_sigma};
pub use self::spline::Spline;
use self::subset::{Reference, Solved, Texture, Vec6, icgn, zncc};
use crate::camera::StereoPair;
use crate::error::{Result, StereoError};
use crate::image::GrayImage;

/// What to correlate and when a match counts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CorrelateParams {
    /// Subset side, px (odd).
    pub subset_px: usize,
    /// Lattice spacing of the control points, px.
    pub step_px: usize,
    /// Control points only within `[x0, y0, x1, y1]` (left-image px, inclusive); `None`:
    /// wherever a subset fits in the image.
    pub roi: Option<[usize; 4]>,
    /// Matches with a lower ZNCC are failures.
    pub min_zncc: f64,
    /// IC-GN iterations at most.
    pub max_iterations: usize,
    /// IC-GN stops after an update that moves the subset's corners less than this, px.
    /// Gauss-Newton contracts fast from a close start: after an update of 0.05 px the
    /// next one is under 1e-3 px (on rendered pairs the stop lies within 7.5e-4 px of full
    /// convergence), so the default spends no extra pass only to confirm a match.
    pub convergence_px: f64,
    /// Seed points per lattice side (`n x n` seeds).
    pub seeds_per_side: usize,
    /// A subset whose grey-level standard deviation is under this fraction of the image's
    /// has too little texture to match.
    pub min_texture: f64,
    /// Left-right check: each match is matched back from the right image, and fails when
    /// the two disagree by more than this, px. `None`: no check (it doubles the work).
    pub lr_check_px: Option<f64>,
    /// Feature-informed subsets, `subset_px` the largest; `None`: every subset `subset_px`.
    pub informed: Option<Informed>,
}

impl Default for CorrelateParams {
    fn default() -> Self {
        CorrelateParams {
            subset_px: 29,
            step_px: 5,
            roi: None,
            min_zncc: 0.9,
            max_iterations: 40,
            convergence_px: 0.05,
            seeds_per_side: 3,
            min_texture: 0.02,
            lr_check_px: None,
            informed: None,
        }
    }
}

impl CorrelateParams {
    /// Why these settings cannot correlate anything, if they cannot.
    pub fn check(&self) -> Result<()> {
        if self.subset_px < 5 || self.subset_px.is_multiple_of(2) || self.subset_px > 301 {
            return Err(StereoError::Usage(format!(
                "subset must be an odd number of pixels from 5 to 301, got {}",
                self.subset_px
            )));
        }
        if self.step_px == 0 {
            return Err(StereoError::Usage("step must be at least 1 px".into()));
        }
        if !(-1.0..=1.0).contains(&self.min_zncc)
            || self.max_iterations == 0
            || self.convergence_px.is_nan()
            || self.convergence_px <= 0.0
        {
            return Err(StereoError::Usage(
                "min_zncc in [-1, 1], max_iterations >= 1 and convergence_px > 0 are required"
                    .into(),
            ));
        }
        if !self.min_texture.is_finite() || self.min_texture < 0.0 {
            return Err(StereoError::Usage("min_texture must be >= 0".into()));
        }
        if self
            .lr_check_px
            .is_some_and(|t| !(t.is_finite() && t > 0.0))
        {
            return Err(StereoError::Usage(
                "the left-right check tolerance must be a positive number of pixels".into(),
            ));
        }
        if let Some(i) = self.informed
            && (i.min_px < 5
                || i.min_px.is_multiple_of(2)
                || i.min_px > self.subset_px
                || !(i.target_sigma_px.is_finite() && i.target_sigma_px > 0.0))
        {
            return Err(StereoError::Usage(format!(
                "informed subsets need an odd smallest side from 5 px to the subset's {} px \
                 (got {}) and a positive target sigma (got {})",
                self.subset_px, i.min_px, i.target_sigma_px
            )));
        }
        Ok(())
    }
}

/// One control point's result. Failed points have `sigma = -1` and zero coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MatchPoint {
    /// Left-image pixel.
    pub x: f64,
    pub y: f64,
    /// Right-image pixel.
    pub q: f64,
    pub r: f64,
    /// World X, Y, Z, mm.
    pub world_mm: [f64; 3],
    /// Matching confidence, px (1 sigma of the position from the residual and Hessian);
    /// -1 when the point failed.
    pub sigma: f64,
    /// Zero-normalised cross-correlation of the match (0 when failed).
    pub zncc: f64,
}

impl MatchPoint {
    fn failed(x: f64, y: f64) -> MatchPoint {
        MatchPoint {
            x,
            y,
            q: 0.0,
            r: 0.0,
            world_mm: [0.0; 3],
            sigma: -1.0,
            zncc: 0.0,
        }
    }

    pub fn is_valid(&self) -> bool {
        self.sigma >= 0.0
    }
}

/// The points of one pair and how the matching went.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Correlation {
    /// The lattice's points in row-major order, less those a mask leaves out.
    pub points: Vec<MatchPoint>,
    /// Lattice columns and rows.
    pub lattice: [usize; 2],
    /// Lattice points outside the mask (not in `points`).
    pub masked: usize,
    /// Matches the left-right check turned into failures (counted in `failed`).
    pub lr_rejected: usize,
    pub matched: usize,
    pub failed: usize,
    /// Seeds that matched.
    pub seeds: usize,
    /// Median sigma of the matched points, px.
    pub median_sigma_px: f64,
    /// Smallest, median and largest subset side of the matched points, px.
    pub subset_px: [usize; 3],
    /// Matched points whose subset was clipped to its region.
    pub clipped: usize,
}

/// One control point of a propagation wave for a [`WaveSolver`]: its left-image pixel
/// and the shape parameters `(u, ux, uy, v, vx, vy)` IC-GN starts from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubsetTask {
    pub x: u32,
    pub y: u32,
    pub p0: [f64; 6],
}

/// A [`WaveSolver`]'s IC-GN result for one task: the shape parameters it converged to,
/// the ZNCC and the 1-sigma position uncertainty, px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubsetMatch {
    pub p: [f64; 6],
    pub zncc: f64,
    pub sigma: f64,
}

/// What matching fixed square subsets needs, for a [`WaveSolver`] that does it elsewhere
/// (a GPU): the left image with its spline gradients and the right image's cubic B-spline
/// coefficients (mirrored at the border), all row-major `width x height`, and the IC-GN
/// settings. A solver must do what [`correlate`] does on the CPU: the reference subset's
/// texture test (grey-level standard deviation at least `min_std`), IC-GN with an affine
/// shape function on the ZNSSD criterion from the task's start, stopping after an update
/// that moves the subset's corners less than `convergence_px`, and the failures (a sample
/// outside the right image, a flat subset, no convergence).
pub struct Prepared<'a> {
    pub width: usize,
    pub height: usize,
    pub left: &'a [f32],
    pub left_gx: &'a [f32],
    pub left_gy: &'a [f32],
    pub right_coefficients: &'a [f32],
    /// Half the subset side, px.
    pub half: usize,
    pub min_std: f64,
    pub max_iterations: usize,
    pub convergence_px: f64,
}

/// Solves the propagation waves of a correlation: one IC-GN match per task, `None` where
/// it fails. The seeds stay on the CPU, so the result follows the same waves.
pub trait WaveSolver {
    fn solve(&mut self, tasks: &[SubsetTask]) -> Result<Vec<Option<SubsetMatch>>>;
}

/// Opens a [`WaveSolver`] for one pair.
pub trait WaveSolverFactory {
    fn open(&self, prepared: &Prepared) -> Result<Box<dyn WaveSolver>>;
}

/// Everything one pair's matching needs, checked.
struct Setup<'a> {
    pair: &'a StereoPair,
    left: Texture<'a>,
    right: &'a GrayImage,
    rspline: Spline,
    back: Option<Back<'a>>,
    prm: CorrelateParams,
    xs: Vec<usize>,
    ys: Vec<usize>,
    /// Per lattice point, whether the mask selects it (all when there is no mask).
    selected: Vec<bool>,
    min_std: f64,
    /// What informed subsets need: the regions (if the image has two) and the left
    /// image's noise, grey levels.
    regions: Option<Regions>,
    noise: f64,
}

/// What matching from the right image back to the left needs.
struct Back<'a> {
    right: Texture<'a>,
    lspline: Spline,
}

/// Whether the match `p` of the subset at (x, y) holds when matched back: the right
/// subset at the nearest pixel to the match, solved against the left image from the
/// inverse warp, must land where `p` says, within `tol` px.
fn consistent_back(
    s: &Setup,
    back: &Back,
    (x, y): (f64, f64),
    half: usize,
    p: &Vec6,
    tol: f64,
) -> bool {
    let (q, r) = (x + p[0], y + p[3]);
    let (qi, ri) = (q.round(), r.round());
    let (w, h) = (s.right.width as f64, s.right.height as f64);
    if qi < half as f64 || ri < half as f64 || qi + half as f64 >= w || ri + half as f64 >= h {
        return false;
    }
    let Some(rref) = Reference::new(&back.right, qi as usize, ri as usize, half, 0.0, None) else {
        return false;
    };
    // Where the forward warp puts (qi, ri) in the left image, and its local inverse.
    let a = nalgebra::Matrix2::new(1.0 + p[1], p[2], p[4], 1.0 + p[5]);
    let Some(inv) = a.try_inverse() else {
        return false;
    };
    let lx = nalgebra::Vector2::new(x, y) + inv * nalgebra::Vector2::new(qi - q, ri - r);
    let p0 = Vec6::from([
        lx.x - qi,
        inv[(0, 0)] - 1.0,
        inv[(0, 1)],
        lx.y - ri,
        inv[(1, 0)],
        inv[(1, 1)] - 1.0,
    ]);
    icgn(&rref, &back.lspline, p0, &s.prm).is_some_and(|v| {
        let (bx, by) = (qi + v.p[0], ri + v.p[3]);
        v.zncc >= s.prm.min_zncc && ((bx - lx.x).powi(2) + (by - lx.y).powi(2)).sqrt() <= tol
    })
}

fn image_std(img: &GrayImage) -> f64 {
    let n = img.data.len() as f64;
    let mean = img.data.iter().map(|&v| v as f64).sum::<f64>() / n;
    (img.data
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / n)
        .sqrt()
}

/// Correlates a stereo pair: every lattice point's right-image match and world position.
pub fn correlate(
    pair: &StereoPair,
    left: &GrayImage,
    right: &GrayImage,
    prm: &CorrelateParams,
) -> Result<Correlation> {
    correlate_masked(pair, left, right, prm, None)
}

/// [`correlate`] with control points only where `mask` (an image the left image's size)
/// is non-zero at the point, as a DIC area of interest.
pub fn correlate_masked(
    pair: &StereoPair,
    left: &GrayImage,
    right: &GrayImage,
    prm: &CorrelateParams,
    mask: Option<&GrayImage>,
) -> Result<Correlation> {
    correlate_regions(pair, left, right, prm, mask, None)
}

/// [`correlate_masked`] with the regions that informed subsets keep to (non-zero pixels
/// of `regions`, an image the left image's size, against the rest); without them the
/// regions come from the left image. Regions matter only with `prm.informed`.
pub fn correlate_regions(
    pair: &StereoPair,
    left: &GrayImage,
    right: &GrayImage,
    prm: &CorrelateParams,
    mask: Option<&GrayImage>,
    regions: Option<&GrayImage>,
) -> Result<Correlation> {
    correlate_with(pair, left, right, prm, mask, regions, None)
}

/// [`correlate_regions`], the propagation waves solved by `solver` when one is given (fixed
/// subsets only: informed ones have no solver path).
pub fn correlate_with(
    pair: &StereoPair,
    left: &GrayImage,
    right: &GrayImage,
    prm: &CorrelateParams,
    mask: Option<&GrayImage>,
    regions: Option<&GrayImage>,
    solver: Option<&dyn WaveSolverFactory>,
) -> Result<Correlation> {
    let CorrelateParams {
        subset_px,
        step_px,
        roi,
        min_zncc: _,
        max_iterations: _,
        convergence_px: _,
        seeds_per_side: _,
        min_texture,
        lr_check_px,
        informed,
    } = *prm;
    prm.check()?;
    if solver.is_some() && informed.is_some() {
        return Err(StereoError::Usage(
            "informed subsets are matched on the CPU only; drop the GPU backend or --informed"
                .into(),
        ));
    }
    if (left.width, left.height) != (right.width, right.height) {
        return Err(StereoError::Input(format!(
            "left image is {} x {} px, right image {} x {}",
            left.width, left.height, right.width, right.height
        )));
    }
    if let Some([w, h]) = pair.image_size
        && (w as usize, h as usize) != (left.width, left.height)
    {
        return Err(StereoError::Input(format!(
            "the calibration is for {w} x {h} px images, these are {} x {}",
            left.width, left.height
        )));
    }
    for (img, which) in [(left, "left"), (right, "right")] {
        img.check_usable()
            .map_err(|m| StereoError::Input(format!("{which} image: {m}")))?;
    }
    let half = subset_px / 2;
    let (w, h) = (left.width, left.height);
    if w < subset_px || h < subset_px {
        return Err(StereoError::Input(format!(
            "images of {w} x {h} px are smaller than one {subset_px} px subset"
        )));
    }
    // Control points whose subset lies in the left image.
    let [x0, y0, x1, y1] = match roi {
        Some(r) => {
            if r[0] > r[2] || r[1] > r[3] || r[2] >= w || r[3] >= h {
                return Err(StereoError::Input(format!(
                    "region {},{},{},{} is not inside the {w} x {h} px image",
                    r[0], r[1], r[2], r[3]
                )));
            }
            [
                r[0].max(half),
                r[1].max(half),
                r[2].min(w - 1 - half),
                r[3].min(h - 1 - half),
            ]
        }
        None => [half, half, w - 1 - half, h - 1 - half],
    };
    if x0 > x1 || y0 > y1 {
        return Err(StereoError::Input(format!(
            "no {subset_px} px subset fits in the region inside the {w} x {h} px image"
        )));
    }
    // Lattice on multiples of the step, as Vic-3D places its grid.
    let axis = |a: usize, b: usize| -> Vec<usize> {
        (a.div_ceil(step_px) * step_px..=b)
            .step_by(step_px)
            .collect()
    };
    let (xs, ys) = (axis(x0, x1), axis(y0, y1));
    if xs.is_empty() || ys.is_empty() {
        return Err(StereoError::Input(
            "the region holds no lattice point".into(),
        ));
    }
    let selected: Vec<bool> = match mask {
        None => vec![true; xs.len() * ys.len()],
        Some(m) => {
            if (m.width, m.height) != (w, h) {
                return Err(StereoError::Input(format!(
                    "the mask is {} x {} px, the images {w} x {h}",
                    m.width, m.height
                )));
            }
            ys.iter()
                .flat_map(|&y| xs.iter().map(move |&x| m.at(x, y) > 0.0))
                .collect()
        }
    };
    if !selected.contains(&true) {
        return Err(StereoError::Input(
            "the mask selects no control point (it is zero at every lattice point)".into(),
        ));
    }
    if let Some(r) = regions
        && (r.width, r.height) != (w, h)
    {
        return Err(StereoError::Input(format!(
            "the region image is {} x {} px, the images {w} x {h}",
            r.width, r.height
        )));
    }
    let (regions, noise) = match informed {
        None => (None, 0.0),
        Some(_) => (
            regions.map_or_else(
                || Regions::from_image(left),
                |r| Some(Regions::from_mask(r)),
            ),
            noise_sigma(left),
        ),
    };
    let (lspline, rspline) = rayon::join(|| Spline::new(left), || Spline::new(right));
    let min_std = min_texture * image_std(left);
    let left = Texture::new(left, &lspline);
    // The way back, only for the left-right check.
    let back = lr_check_px.map(|_| Back {
        right: Texture::new(right, &rspline),
        lspline,
    });
    let setup = Setup {
        pair,
        left,
        rspline,
        back,
        prm: *prm,
        right,
        xs,
        ys,
        selected,
        min_std,
        regions,
        noise,
    };
    let mut waves = match solver {
        Some(f) => Some(f.open(&Prepared {
            width: w,
            height: h,
            left: &setup.left.img().data,
            left_gx: &setup.left.gx,
            left_gy: &setup.left.gy,
            right_coefficients: setup.rspline.coefficients(),
            half,
            min_std,
            max_iterations: prm.max_iterations,
            convergence_px: prm.convergence_px,
        })?),
        None => None,
    };
    run(&setup, waves.as_deref_mut())
}

#[derive(Clone, Copy)]
enum Node {
    Open,
    Solved(Solved),
    Failed,
    /// Outside the mask: never matched, not written.
    Masked,
}

/// `want` of `ids` spread evenly over it: in each of `want` equal runs of `ids`, the first
/// for which `ok` holds (none where no point of the run passes). `ok` is asked only until
/// it holds, so an expensive test runs on a few points, not on all of them.
fn spread(ids: &[usize], want: usize, ok: impl Fn(usize) -> bool + Sync) -> Vec<usize> {
    let want = want.min(ids.len());
    (0..want)
        .into_par_iter()
        .filter_map(|i| {
            let run = &ids[i * ids.len() / want..(i + 1) * ids.len() / want];
            run.iter().copied().find(|&id| ok(id))
        })
        .collect()
}

/// Half the side of the subset at (x, y), and its mask when clipped to its region.
fn subset_of(s: &Setup, x: usize, y: usize) -> (usize, Option<Vec<f32>>) {
    let half = s.prm.subset_px / 2;
    let Some(inf) = s.prm.informed else {
        return (half, None);
    };
    let shape = informed::shape(
        &s.left.gx,
        &s.left.gy,
        s.regions.as_ref(),
        s.right.width,
        (x, y),
        (inf.min_px / 2, half),
        s.noise,
        inf.target_sigma_px,
    );
    (shape.half, shape.mask)
}

fn run(s: &Setup, mut waves: Option<&mut (dyn WaveSolver + 'static)>) -> Result<Correlation> {
    let (nx, ny) = (s.xs.len(), s.ys.len());
    let reference = |i: usize| {
        let (x, y) = (s.xs[i % nx], s.ys[i / nx]);
        let (half, mask) = subset_of(s, x, y);
        Reference::new(&s.left, x, y, half, s.min_std, mask)
    };
    // Seeds: an n x n spread over the lattice, searched along their epipolar lines.
    let k = s.prm.seeds_per_side.clamp(1, 16);
    let mut seed_ids: Vec<usize> = (0..k)
        .flat_map(|j| (0..k).map(move |i| (i, j)))
        .map(|(i, j)| {
            let gx = ((2 * i + 1) * nx) / (2 * k);
            let gy = ((2 * j + 1) * ny) / (2 * k);
            gy.min(ny - 1) * nx + gx.min(nx - 1)
        })
        .collect();
    seed_ids.sort_unstable();
    seed_ids.dedup();
    let mut nodes: Vec<Node> = s
        .selected
        .iter()
        .map(|&m| if m { Node::Open } else { Node::Masked })
        .collect();
    // Seeds outside the mask give way to selected points spread over the lattice.
    seed_ids.retain(|&id| s.selected[id]);
    if seed_ids.is_empty() {
        let open: Vec<usize> = (0..nodes.len()).filter(|&i| s.selected[i]).collect();
        seed_ids = spread(&open, k * k, |_| true);
    }
    let neighbours = |id: usize| {
        let (i, j) = (id % nx, id / nx);
        let mut out = [usize::MAX; 4];
        if i > 0 {
            out[0] = id - 1;
        }
        if i + 1 < nx {
            out[1] = id + 1;
        }
        if j > 0 {
            out[2] = id - nx;
        }
        if j + 1 < ny {
            out[3] = id + nx;
        }
        out.into_iter().filter(|&n| n != usize::MAX)
    };
    let mut seeds_ok = 0;
    let mut candidates = seed_ids;
    // Rounds: seeds, propagation, then fresh seeds among the points it could not reach
    // (regions cut off by failed points), a few times at most.
    for _round in 0..4 {
        let seeds: Vec<(usize, Option<Solved>)> = candidates
            .par_iter()
            .map(|&id| (id, reference(id).and_then(|r| seed_search(s, &r))))
            .collect();
        let mut wave: Vec<usize> = Vec::new();
        for (id, sol) in seeds {
            match sol {
                Some(v) if v.zncc >= s.prm.min_zncc => {
                    nodes[id] = Node::Solved(v);
                    wave.push(id);
                    seeds_ok += 1;
                }
                _ => nodes[id] = Node::Failed,
            }
        }
        // Fresh seeds that all fail find nothing more: what stays open is out of reach
        // (typically points whose match falls outside the right image).
        if wave.is_empty() {
            break;
        }
        while !wave.is_empty() {
            let mut frontier: Vec<usize> = wave
                .iter()
                .flat_map(|&id| neighbours(id))
                .filter(|&n| matches!(nodes[n], Node::Open))
                .collect();
            frontier.sort_unstable();
            frontier.dedup();
            // Start from the best-correlated solved neighbour, moved to this point.
            let start = |id: usize| {
                let best = neighbours(id)
                    .filter_map(|n| match nodes[n] {
                        Node::Solved(v) => Some((n, v.p, v.zncc)),
                        _ => None,
                    })
                    .max_by(|a, b| a.2.total_cmp(&b.2).then(b.0.cmp(&a.0)));
                best.map(|(n, p, _)| {
                    let dx = s.xs[id % nx] as f64 - s.xs[n % nx] as f64;
                    let dy = s.ys[id / nx] as f64 - s.ys[n / nx] as f64;
                    let mut p0 = p;
                    p0[0] += p[1] * dx + p[2] * dy;
                    p0[3] += p[4] * dx + p[5] * dy;
                    p0
                })
            };
            let good = |v: &Solved| v.zncc >= s.prm.min_zncc;
            let results: Vec<(usize, Option<Solved>)> = match waves.as_deref_mut() {
                Some(solver) => solve_wave(s, solver, &frontier, &start)?
                    .into_iter()
                    .map(|(id, v)| (id, v.filter(good)))
                    .collect(),
                None => frontier
                    .par_iter()
                    .map(|&id| {
                        let sol = start(id).and_then(|p0| {
                            reference(id).and_then(|r| icgn(&r, &s.rspline, p0, &s.prm))
                        });
                        (id, sol.filter(good))
                    })
                    .collect(),
            };
            wave.clear();
            for (id, sol) in results {
                nodes[id] = match sol {
                    Some(v) => {
                        wave.push(id);
                        Node::Solved(v)
                    }
                    None => Node::Failed,
                };
            }
        }
        // Only points with texture can seed; the others stay open for the propagation.
        let open: Vec<usize> = (0..nodes.len())
            .filter(|&i| matches!(nodes[i], Node::Open))
            .collect();
        candidates = spread(&open, (k * k).max(9), |i| reference(i).is_some());
        if candidates.is_empty() {
            break;
        }
    }
    let masked = nodes.iter().filter(|n| matches!(n, Node::Masked)).count();
    let (points, rejected): (Vec<MatchPoint>, Vec<bool>) = nodes
        .par_iter()
        .enumerate()
        .filter(|(_, node)| !matches!(node, Node::Masked))
        .map(|(id, node)| {
            let (x, y) = (s.xs[id % nx] as f64, s.ys[id / nx] as f64);
            let Node::Solved(Solved {
                p,
                zncc,
                sigma,
                half,
                ..
            }) = *node
            else {
                return (MatchPoint::failed(x, y), false);
            };
            if let (Some(back), Some(tol)) = (&s.back, s.prm.lr_check_px)
                && !consistent_back(s, back, (x, y), half, &p, tol)
            {
                return (MatchPoint::failed(x, y), true);
            }
            let (q, r) = (x + p[0], y + p[3]);
            let point = match s.pair.triangulate(Point2::new(x, y), Point2::new(q, r)) {
                Some(t) if t.world_mm.iter().all(|v| v.is_finite()) => MatchPoint {
                    x,
                    y,
                    q,
                    r,
                    world_mm: [t.world_mm.x, t.world_mm.y, t.world_mm.z],
                    sigma,
                    zncc,
                },
                _ => MatchPoint::failed(x, y),
            };
            (point, false)
        })
        .collect();
    let mut sig: Vec<f64> = points
        .iter()
        .filter(|p| p.is_valid())
        .map(|p| p.sigma)
        .collect();
    sig.sort_by(f64::total_cmp);
    let matched = sig.len();
    // Subset sides of the matched points (the points follow the unmasked nodes).
    let mut sides: Vec<(usize, bool)> = nodes
        .iter()
        .filter(|n| !matches!(n, Node::Masked))
        .zip(&points)
        .filter_map(|(n, pt)| match *n {
            Node::Solved(v) if pt.is_valid() => Some((2 * v.half + 1, v.clipped)),
            _ => None,
        })
        .collect();
    sides.sort_unstable();
    let subset_px = match (sides.first(), sides.last()) {
        (Some(lo), Some(hi)) => [lo.0, sides[sides.len() / 2].0, hi.0],
        _ => [0; 3],
    };
    Ok(Correlation {
        subset_px,
        clipped: sides.iter().filter(|v| v.1).count(),
        failed: points.len() - matched,
        matched,
        points,
        lattice: [nx, ny],
        masked,
        lr_rejected: rejected.iter().filter(|&&r| r).count(),
        seeds: seeds_ok,
        median_sigma_px: sig.get(matched / 2).copied().unwrap_or(f64::NAN),
    })
}

/// One propagation wave on a [`WaveSolver`]: the frontier points with a solved neighbour
/// to start from, as tasks; results as the CPU's.
fn solve_wave(
    s: &Setup,
    solver: &mut dyn WaveSolver,
    frontier: &[usize],
    start: &(dyn Fn(usize) -> Option<Vec6> + Sync),
) -> Result<Vec<(usize, Option<Solved>)>> {
    let nx = s.xs.len();
    let starts: Vec<(usize, Option<Vec6>)> = frontier.iter().map(|&id| (id, start(id))).collect();
    let tasks: Vec<SubsetTask> = starts
        .iter()
        .filter_map(|&(id, p0)| {
            p0.map(|p0| SubsetTask {
                x: s.xs[id % nx] as u32,
                y: s.ys[id / nx] as u32,
                p0: p0.into(),
            })
        })
        .collect();
    let solved = solver.solve(&tasks)?;
    if solved.len() != tasks.len() {
        return Err(StereoError::Solver(format!(
            "the wave solver answered {} of {} tasks",
            solved.len(),
            tasks.len()
        )));
    }
    let mut answers = solved.into_iter();
    let half = s.prm.subset_px / 2;
    Ok(starts
        .into_iter()
        .map(|(id, p0)| {
            let sol = p0.and_then(|_| answers.next().flatten()).map(|m| Solved {
                p: Vec6::from(m.p),
                zncc: m.zncc,
                sigma: m.sigma,
                half,
                clipped: false,
            });
            (id, sol)
        })
        .collect())
}

/// The left-image rays a control point's plane guesses go through: the point's four
/// neighbours a quarter subset away, whatever the plane (undistorting them is the costly
/// part of a guess, and the epipolar search makes thousands).
struct GuessRays {
    h: f64,
    /// Rays through (x + h, y), (x - h, y), (x, y + h), (x, y - h).
    rays: [(Vector3<f64>, Vector3<f64>); 4],
}

impl GuessRays {
    fn new(s: &Setup, r: &Reference) -> GuessRays {
        let lc = &s.pair.cameras[0];
        let h = (s.prm.subset_px as f64 / 4.0).max(1.0);
        let at = |dx: f64, dy: f64| lc.ray(Point2::new(r.x0 + dx, r.y0 + dy));
        GuessRays {
            h,
            rays: [at(h, 0.0), at(-h, 0.0), at(0.0, h), at(0.0, -h)],
        }
    }

    /// The shape parameters that a plane through `world` with normal `normal` induces at
    /// the control point: the right-image position and the local affine map left -> right.
    fn guess(
        &self,
        s: &Setup,
        r: &Reference,
        world: &Vector3<f64>,
        normal: &Vector3<f64>,
    ) -> Option<Vec6> {
        let rc = &s.pair.cameras[1];
        let q = rc.project(world)?;
        let map = |(o, d): &(Vector3<f64>, Vector3<f64>)| -> Option<Point2<f64>> {
            let den = d.dot(normal);
            if den.abs() < 1e-12 {
                return None;
            }
            let t = (world - o).dot(normal) / den;
            rc.project(&(o + d * t))
        };
        let [xp, xm, yp, ym] = &self.rays;
        let (xp, xm, yp, ym) = (map(xp)?, map(xm)?, map(yp)?, map(ym)?);
        let h = self.h;
        let ax = (xp - xm) / (2.0 * h);
        let ay = (yp - ym) / (2.0 * h);
        Some(Vec6::from([
            q.x - r.x0,
            ax.x - 1.0,
            ay.x,
            q.y - r.y0,
            ax.y,
            ay.y - 1.0,
        ]))
    }
}

/// Epipolar search of one seed: along the left pixel's ray, one candidate per ~0.7 px of
/// movement in the right image, each scored by ZNCC with the shape a bed-parallel plane
/// there would give; the best candidate is refined by IC-GN.
fn seed_search(s: &Setup, r: &Reference) -> Option<Solved> {
    let [lc, rc] = &s.pair.cameras;
    let (o, d) = lc.ray(Point2::new(r.x0, r.y0));
    // The bed's normal: world Z for a target or bed frame; when the world is the left
    // camera's frame, the plane facing the left camera.
    let normal = if (lc.rotation - Matrix3::identity()).norm() < 1e-9 {
        -d
    } else {
        Vector3::z()
    };
    // Depth range: around where the left ray passes closest to the right optical axis.
    let (ro, rd) = rc.ray(Point2::new(rc.intrinsics.cx, rc.intrinsics.cy));
    let w0 = o - ro;
    let (b, dd, e) = (d.dot(&rd), d.dot(&w0), rd.dot(&w0));
    let den = 1.0 - b * b;
    let t_mid = if den > 1e-12 { (b * e - dd) / den } else { 0.0 };
    if t_mid.is_nan() || t_mid <= 0.0 {
        return None;
    }
    let (t_lo, t_hi) = (0.5 * t_mid, 2.0 * t_mid);
    let (wd, hd) = (s.rspline.width as f64, s.rspline.height as f64);
    let margin = s.prm.subset_px as f64;
    let rays = GuessRays::new(s, r);
    let mut g = Vec::new();
    let mut best: Option<(f64, Vec6)> = None;
    let mut t = t_lo;
    let mut steps = 0;
    while t < t_hi && steps < 200_000 {
        steps += 1;
        let pt = o + d * t;
        let Some(q) = rc.project(&pt) else {
            t *= 1.001;
            continue;
        };
        // Step so the right-image position moves ~0.7 px.
        let dt = 1e-3 * t;
        let speed = rc
            .project(&(o + d * (t + dt)))
            .map_or(0.0, |q2| (q2 - q).norm() / dt);
        let next = if speed > 0.0 {
            t + (0.7 / speed).min(0.05 * t)
        } else {
            t * 1.01
        };
        if q.x >= margin
            && q.y >= margin
            && q.x <= wd - 1.0 - margin
            && q.y <= hd - 1.0 - margin
            && let Some(p) = rays.guess(s, r, &pt, &normal)
            && let Some(c) = zncc(r, &s.rspline, &p, 3, &mut g)
            && best.as_ref().is_none_or(|b| c > b.0)
        {
            best = Some((c, p));
        }
        t = next;
    }
    let (_, p) = best?;
    icgn(r, &s.rspline, p, &s.prm)
}

/// Writes the points as a Vic-3D-style CSV: quoted header `"x","y","X","Y","Z","sigma","q","r"`,
/// failed points with sigma -1 and every other value but x, y zero.
pub fn write_vic3d_csv<W: Write>(out: &mut W, points: &[MatchPoint]) -> std::io::Result<()> {
    writeln!(out, "\"x\",\"y\",\"X\",\"Y\",\"Z\",\"sigma\",\"q\",\"r\"")?;
    for p in points {
        if p.is_valid() {
            writeln!(
                out,
                "{},{},{:.6},{:.6},{:.6},{:.6},{:.4},{:.4}",
                p.x, p.y, p.world_mm[0], p.world_mm[1], p.world_mm[2], p.sigma, p.q, p.r
            )?;
        } else {
            writeln!(out, "{},{},0,0,0,-1,0,0", p.x, p.y)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(super) fn test_image(w: usize, h: usize) -> GrayImage {
        let mut img = GrayImage::filled(w, h, 0.0);
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                img.data[y * w + x] = (100.0
                    + 50.0 * (0.37 * xf).sin() * (0.23 * yf).cos()
                    + 20.0 * (0.11 * (xf + 2.0 * yf)).sin())
                    as f32;
            }
        }
        img
    }

    #[test]
    fn icgn_recovers_a_known_affine_warp() {
        // Right image = left image warped by a known affine map (sampled from the spline).
        let left = test_image(120, 100);
        let lsp = Spline::new(&left);
        let truth = Vec6::from([3.3, 0.02, -0.015, -1.7, 0.01, 0.03]);
        // right(W(x)) = left(x)  =>  right(y) = left(W^-1(y)), about the control point.
        let (cx, cy) = (60.0, 50.0);
        let winv = subset::warp(&truth).try_inverse().expect("invertible");
        let mut right = GrayImage::filled(120, 100, 0.0);
        for y in 0..100 {
            for x in 0..120 {
                let v = winv * Vector3::new(x as f64 - cx, y as f64 - cy, 1.0);
                right.data[y * 120 + x] = lsp.value(cx + v.x, cy + v.y).unwrap_or(0.0) as f32;
            }
        }
        let rsp = Spline::new(&right);
        let ltex = Texture::new(&left, &lsp);
        let r = Reference::new(&ltex, 60, 50, 10, 1.0, None).expect("textured");
        let prm = CorrelateParams::default();
        let sol =
            icgn(&r, &rsp, Vec6::from([3.0, 0.0, 0.0, -2.0, 0.0, 0.0]), &prm).expect("converges");
        assert!(
            (sol.p[0] - truth[0]).abs() < 0.01 && (sol.p[3] - truth[3]).abs() < 0.01,
            "{:?}",
            sol.p
        );
        assert!(
            (sol.p[1] - truth[1]).abs() < 2e-3 && (sol.p[5] - truth[5]).abs() < 2e-3,
            "{:?}",
            sol.p
        );
        assert!(
            sol.zncc > 0.999 && sol.sigma < 0.01,
            "zncc {} sigma {}",
            sol.zncc,
            sol.sigma
        );
        // Matched back from the right image, the solution holds; moved 0.3 px it does not,
        // at a tolerance either side of that.
        let pair = crate::camera::StereoPair::looking_down(
            11328.0,
            [120, 100],
            600.0,
            676.0,
            crate::camera::Distortion::default(),
        );
        let setup = Setup {
            pair: &pair,
            left: Texture::new(&left, &lsp),
            right: &right,
            back: None,
            rspline: rsp.clone(),
            prm: CorrelateParams {
                subset_px: 21,
                ..prm
            },
            xs: Vec::new(),
            ys: Vec::new(),
            selected: Vec::new(),
            min_std: 0.0,
            regions: None,
            noise: 0.0,
        };
        let back = Back {
            right: Texture::new(&right, &rsp),
            lspline: lsp.clone(),
        };
        assert!(consistent_back(
            &setup,
            &back,
            (60.0, 50.0),
            10,
            &sol.p,
            0.05
        ));
        let mut off = sol.p;
        off[0] += 0.3;
        assert!(!consistent_back(&setup, &back, (60.0, 50.0), 10, &off, 0.2));
        assert!(consistent_back(&setup, &back, (60.0, 50.0), 10, &off, 0.4));

        // A flat subset has no texture to match.
        let flat = GrayImage::filled(120, 100, 7.0);
        let ftex = Texture::new(&flat, &Spline::new(&flat));
        assert!(Reference::new(&ftex, 60, 50, 10, 0.1, None).is_none());
    }

    #[test]
    fn the_score_after_the_last_update_is_the_score_at_the_result() {
        // A right image shifted by 0.4 px with noise, so the residual is far from zero; a
        // loose convergence limit ends IC-GN after its first, large update, where the
        // score of the last sample (before the update) would be far off.
        let left = test_image(120, 100);
        let lsp = Spline::new(&left);
        let mut right = GrayImage::filled(120, 100, 0.0);
        let mut state = 7u64;
        for y in 0..100 {
            for x in 0..120 {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let noise = ((state >> 40) as f64 / (1u64 << 24) as f64 - 0.5) * 12.0;
                let v = lsp.value(x as f64 - 2.4, y as f64 + 1.1).unwrap_or(0.0);
                right.data[y * 120 + x] = (v + noise) as f32;
            }
        }
        let rsp = Spline::new(&right);
        let ltex = Texture::new(&left, &lsp);
        let r = Reference::new(&ltex, 60, 50, 10, 1.0, None).expect("textured");
        let start = Vec6::from([2.0, 0.0, 0.0, -1.1, 0.0, 0.0]);
        let mut g = Vec::new();
        let before = zncc(&r, &rsp, &start, 1, &mut g).expect("inside");
        for (convergence_px, tol) in [(1.0, 0.3), (0.05, 0.01)] {
            let prm = CorrelateParams {
                convergence_px,
                ..CorrelateParams::default()
            };
            let sol = icgn(&r, &rsp, start, &prm).expect("converges");
            let at = zncc(&r, &rsp, &sol.p, 1, &mut g).expect("inside");
            assert!(
                (sol.zncc - at).abs() < tol * (at - before),
                "limit {convergence_px}: reported {} against {at} at the result ({before} at the start)",
                sol.zncc
            );
            assert!((sol.p[0] - 2.4).abs() < 0.05, "{:?}", sol.p);
        }
    }

    #[test]
    fn spread_takes_the_first_passing_point_of_each_run_and_tests_few() {
        use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
        let ids: Vec<usize> = (100..130).collect();
        // Everything passes: the first of each of 6 runs of 5, asking 6 times.
        let asked = AtomicUsize::new(0);
        let got = spread(&ids, 6, |_| asked.fetch_add(1, Relaxed) < usize::MAX);
        assert_eq!(got, vec![100, 105, 110, 115, 120, 125]);
        assert_eq!(asked.swap(0, Relaxed), 6);
        // Multiples of 4 pass, in runs of 3: the first passing point of each run that has
        // one (109-111 and 121-123 have none), asking each run only up to it.
        let got = spread(&ids, 10, |id| {
            asked.fetch_add(1, Relaxed);
            id % 4 == 0
        });
        assert_eq!(got, vec![100, 104, 108, 112, 116, 120, 124, 128]);
        assert_eq!(asked.into_inner(), 1 + 2 + 3 + 3 + 1 + 2 + 3 + 3 + 1 + 2);
        // A run with no passing point gives none; more wanted than there are gives each.
        assert_eq!(spread(&ids, 3, |id| id >= 125), vec![125]);
        assert_eq!(spread(&ids[..2], 9, |_| true), vec![100, 101]);
        assert!(spread(&ids, 4, |_| false).is_empty());
    }

    #[test]
    fn csv_has_the_quoted_header_and_failed_rows() {
        let pts = [
            MatchPoint {
                x: 10.0,
                y: 20.0,
                q: 11.5,
                r: 20.25,
                world_mm: [1.0, -2.0, 0.125],
                sigma: 0.01,
                zncc: 0.99,
            },
            MatchPoint::failed(15.0, 20.0),
        ];
        let mut buf = Vec::new();
        write_vic3d_csv(&mut buf, &pts).expect("writes");
        let text = String::from_utf8(buf).expect("utf8");
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "\"x\",\"y\",\"X\",\"Y\",\"Z\",\"sigma\",\"q\",\"r\""
        );
        assert_eq!(
            lines[1],
            "10,20,1.000000,-2.000000,0.125000,0.010000,11.5000,20.2500"
        );
        assert_eq!(lines[2], "15,20,0,0,0,-1,0,0");
    }
}
