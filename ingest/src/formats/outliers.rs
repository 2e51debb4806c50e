//! Spikes: single points, or small compact groups, that jump off the surface around them.
//!
//! Stereo correlation smooths a real surface over its subset (55 px, eleven control points
//! across), so neighbouring points of a real surface differ by little, while a false match
//! jumps. The test links every pair of neighbours (within 1.6 point spacings) whose heights
//! differ by less than a jump threshold, ten robust standard deviations of all neighbour
//! differences (the median absolute difference scaled by 1.4826; at least 5 um). The linked
//! sets are the surface's pieces: a part, the powder around it, a one-point-wide wall along
//! its length. A piece of at most 9 points that fits in a 2.5-spacing box and is
//! linked to at least 3 neighbours only by jumps is a spike. So a step of any height between
//! two large pieces stays, as do narrow walls and pockets; an isolated point beside a hole
//! (no neighbours to contradict it) stays too.

/// Jump threshold in robust standard deviations of the neighbour differences.
const JUMP_SIGMAS: f64 = 10.0;
/// The jump threshold's floor (mm), for exact or heavily quantised data.
const MIN_JUMP_MM: f64 = 0.005;
/// Largest group of points that can be a spike.
const MAX_GROUP: usize = 9;
/// Largest side of a spike group's bounding box, in point spacings.
const MAX_GROUP_SPAN: f64 = 2.5;
/// Fewest neighbours a spike group must jump away from.
const MIN_RIM: usize = 3;
/// Clouds smaller than this are left alone (too few points for the statistics), and a
/// spike group is at most 1 % of the points.
const MIN_POINTS: usize = 100;
/// Neighbours are points within this many spacings (the median nearest-neighbour distance
/// runs ~10 % short of the lattice pitch on jittered points; this still reaches diagonals).
const LINK_SPACINGS: f64 = 1.6;

/// Points binned into square cells.
struct Buckets {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    /// `start[c]..start[c + 1]` indexes `points` for cell `c`.
    start: Vec<usize>,
    points: Vec<u32>,
}

impl Buckets {
    fn new(xy: &[[f64; 2]], bounds: [f64; 4], cell: f64) -> Buckets {
        let [x0, x1, y0, y1] = bounds;
        let nx = (((x1 - x0) / cell) as usize + 1).max(1);
        let ny = (((y1 - y0) / cell) as usize + 1).max(1);
        let mut b = Buckets {
            x0,
            y0,
            cell,
            nx,
            ny,
            start: vec![0; nx * ny + 1],
            points: vec![0; xy.len()],
        };
        let index = |b: &Buckets, p: [f64; 2]| {
            let (i, j) = b.cell_of(p);
            j * nx + i
        };
        for p in xy {
            let c = index(&b, *p);
            b.start[c + 1] += 1;
        }
        for c in 0..nx * ny {
            b.start[c + 1] += b.start[c];
        }
        let mut fill = b.start.clone();
        for (k, p) in xy.iter().enumerate() {
            let c = index(&b, *p);
            b.points[fill[c]] = k as u32;
            fill[c] += 1;
        }
        b
    }

    /// The points in cell (i, j).
    fn cell(&self, i: usize, j: usize) -> &[u32] {
        let c = j * self.nx + i;
        &self.points[self.start[c]..self.start[c + 1]]
    }

    fn cell_of(&self, p: [f64; 2]) -> (usize, usize) {
        let i = (((p[0] - self.x0) / self.cell) as usize).min(self.nx - 1);
        let j = (((p[1] - self.y0) / self.cell) as usize).min(self.ny - 1);
        (i, j)
    }
}

fn dist2(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
}

/// The pairs of points closer than [`LINK_SPACINGS`] point spacings.
struct Neighbours<'a> {
    xy: &'a [[f64; 2]],
    b: Buckets,
    /// Median distance between nearest neighbours (mm).
    spacing: f64,
    /// Squared link distance (mm^2).
    r2: f64,
    /// Cells to search on each side for a link.
    reach: usize,
}

impl<'a> Neighbours<'a> {
    fn new(xy: &'a [[f64; 2]]) -> Option<Neighbours<'a>> {
        let mut bounds = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for p in xy {
            bounds = [
                bounds[0].min(p[0]),
                bounds[1].max(p[0]),
                bounds[2].min(p[1]),
                bounds[3].max(p[1]),
            ];
        }
        let area = ((bounds[1] - bounds[0]) * (bounds[3] - bounds[2])).max(f64::MIN_POSITIVE);
        let side = (bounds[1] - bounds[0]).max(bounds[3] - bounds[2]);
        // about one point a cell when the points fill their bounding box; at most about three
        // cells a point when they do not (points on a line have no area)
        let cell = (area / xy.len() as f64).sqrt().max(side / xy.len() as f64);
        if !(cell.is_finite() && cell > 0.0) {
            return None;
        }
        let b = Buckets::new(xy, bounds, cell);
        let step = (xy.len() / 4096).max(1);
        let mut nearest: Vec<f64> = (0..xy.len())
            .step_by(step)
            .filter_map(|i| {
                let (ci, cj) = b.cell_of(xy[i]);
                let mut best = f64::INFINITY;
                for nj in cj.saturating_sub(1)..=(cj + 1).min(b.ny - 1) {
                    for ni in ci.saturating_sub(1)..=(ci + 1).min(b.nx - 1) {
                        for &k in b.cell(ni, nj) {
                            if k as usize != i {
                                best = best.min(dist2(xy[i], xy[k as usize]));
                            }
                        }
                    }
                }
                (best.is_finite() && best > 0.0).then(|| best.sqrt())
            })
            .collect();
        let spacing = crate::formats::vic3d::median(&mut nearest);
        if !(spacing.is_finite() && spacing > 0.0) {
            return None;
        }
        let r = LINK_SPACINGS * spacing;
        // Cells of half the link distance: the forward cells searched (12) cover 1.9 times
        // the half disc a point links in. Cells any smaller than half the first grid's would
        // be mostly empty, and where the points come in near-coincident pairs (a spacing of
        // microns over a bed of centimetres) would not fit in memory; larger ones still
        // cover the link distance.
        Some(Neighbours {
            xy,
            b: Buckets::new(xy, bounds, (r / 2.0).max(cell / 2.0)),
            spacing,
            r2: r * r,
            reach: 2,
        })
    }

    /// Calls `f(i, k)` once for each pair of neighbours whose first point lies in every
    /// `step`-th cell (all pairs with `step` 1), in a fixed order.
    fn pairs(&self, step: usize, mut f: impl FnMut(usize, usize)) {
        let (b, reach) = (&self.b, self.reach);
        let mut forward: Vec<&[u32]> = Vec::new();
        for c in (0..b.nx * b.ny).step_by(step.max(1)) {
            let (ci, cj) = (c % b.nx, c / b.nx);
            let here = b.cell(ci, cj);
            if here.is_empty() {
                continue;
            }
            // Each pair once: the cells after this one in its row, and the rows below.
            forward.clear();
            forward.extend((ci + 1..=(ci + reach).min(b.nx - 1)).map(|ni| b.cell(ni, cj)));
            for nj in cj + 1..=(cj + reach).min(b.ny - 1) {
                forward.extend(
                    (ci.saturating_sub(reach)..=(ci + reach).min(b.nx - 1))
                        .map(|ni| b.cell(ni, nj)),
                );
            }
            for (a, &i) in here.iter().enumerate() {
                let (i, p) = (i as usize, self.xy[i as usize]);
                for &k in here[a + 1..]
                    .iter()
                    .chain(forward.iter().copied().flatten())
                {
                    if dist2(p, self.xy[k as usize]) <= self.r2 {
                        f(i, k as usize);
                    }
                }
            }
        }
    }

    /// Height differences above this are jumps (mm): from about 4096 cells' pairs.
    fn jump(&self, z: &[f64]) -> f64 {
        let mut dz = Vec::new();
        self.pairs(self.b.nx * self.b.ny / 4096, |i, k| {
            dz.push((z[i] - z[k]).abs())
        });
        let sigma = 1.4826 * crate::formats::vic3d::median(&mut dz);
        if sigma.is_finite() {
            (JUMP_SIGMAS * sigma).max(MIN_JUMP_MM)
        } else {
            MIN_JUMP_MM
        }
    }
}

/// Union-find with path halving.
struct Sets(Vec<u32>);

impl Sets {
    fn root(&mut self, mut a: usize) -> usize {
        while self.0[a] as usize != a {
            let up = self.0[self.0[a] as usize];
            self.0[a] = up;
            a = up as usize;
        }
        a
    }

    fn join(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.root(a), self.root(b));
        if ra != rb {
            // the smaller index becomes the root: the result does not depend on pair order
            let (lo, hi) = (ra.min(rb), ra.max(rb));
            self.0[hi] = lo as u32;
        }
    }
}

/// Marks the spikes among the points `xy`, `z` (finite values): `true` = drop.
pub(crate) fn spikes(xy: &[[f64; 2]], z: &[f64]) -> Vec<bool> {
    let n = xy.len();
    let mut drop = vec![false; n];
    if n < MIN_POINTS || n > u32::MAX as usize {
        return drop;
    }
    let Some(nb) = Neighbours::new(xy) else {
        return drop;
    };
    let jump = nb.jump(z);
    let mut sets = Sets((0..n as u32).collect());
    let mut jumps: Vec<(u32, u32)> = Vec::new();
    nb.pairs(1, |i, k| {
        if (z[i] - z[k]).abs() <= jump {
            sets.join(i, k);
        } else {
            jumps.push((i as u32, k as u32));
        }
    });
    mark_groups(xy, nb.spacing, &mut sets, &jumps, &mut drop);
    drop
}

/// Marks the pieces of at most [`MAX_GROUP`] points (and 1 % of the cloud) within a
/// [`MAX_GROUP_SPAN`] box that jump to at least [`MIN_RIM`] neighbours.
fn mark_groups(
    xy: &[[f64; 2]],
    spacing: f64,
    sets: &mut Sets,
    jumps: &[(u32, u32)],
    drop: &mut [bool],
) {
    let n = xy.len();
    let roots: Vec<usize> = (0..n).map(|i| sets.root(i)).collect();
    let mut size = vec![0u32; n];
    for &r in &roots {
        size[r] += 1;
    }
    let max_group = MAX_GROUP.min(n / MIN_POINTS) as u32;
    let small = |i: usize| size[roots[i]] <= max_group;
    // (group root, outside neighbour) across each jump out of a small group
    let mut rim: Vec<(u32, u32)> = Vec::new();
    for &(a, b) in jumps {
        let (a, b) = (a as usize, b as usize);
        if roots[a] != roots[b] {
            for (inside, outside) in [(a, b), (b, a)] {
                if small(inside) {
                    rim.push((roots[inside] as u32, outside as u32));
                }
            }
        }
    }
    rim.sort_unstable();
    rim.dedup();
    let mut rim_count = vec![0u32; n];
    for &(root, _) in &rim {
        rim_count[root as usize] += 1;
    }
    // A candidate group's extent: the bounding box of its points.
    let mut extent: Vec<[f64; 4]> = Vec::new();
    let mut slot = vec![u32::MAX; n];
    for i in (0..n).filter(|&i| small(i) && rim_count[roots[i]] as usize >= MIN_RIM) {
        let r = roots[i];
        if slot[r] == u32::MAX {
            slot[r] = extent.len() as u32;
            extent.push([
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ]);
        }
        let e = &mut extent[slot[r] as usize];
        *e = [
            e[0].min(xy[i][0]),
            e[1].max(xy[i][0]),
            e[2].min(xy[i][1]),
            e[3].max(xy[i][1]),
        ];
    }
    for i in 0..n {
        let r = roots[i];
        if slot[r] != u32::MAX {
            let e = extent[slot[r] as usize];
            drop[i] = (e[1] - e[0]).max(e[3] - e[2]) <= MAX_GROUP_SPAN * spacing;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A jittered lattice of `nx` x `ny` points 0.24 mm apart with heights `f(i, j)`.
    fn lattice(nx: usize, ny: usize, f: impl Fn(usize, usize) -> f64) -> (Vec<[f64; 2]>, Vec<f64>) {
        let mut xy = Vec::new();
        let mut z = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                let jitter = |k: usize| ((k * 7919 % 13) as f64 / 13.0 - 0.5) * 0.03;
                xy.push([
                    i as f64 * 0.24 + jitter(i + 3 * j),
                    j as f64 * 0.24 + jitter(2 * i + j + 1),
                ]);
                // uniform noise of 2.5 um standard deviation, hashed from the lattice position
                let mut h = (i as u64) << 32 | j as u64;
                h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
                h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
                let u = (h >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
                z.push(f(i, j) + 0.0025 * 12f64.sqrt() * u);
            }
        }
        (xy, z)
    }

    fn dropped(drop: &[bool], nx: usize) -> Vec<(usize, usize)> {
        (0..drop.len())
            .filter(|&k| drop[k])
            .map(|k| (k % nx, k / nx))
            .collect()
    }

    #[test]
    fn single_spikes_and_a_cluster_are_dropped() {
        let (nx, ny) = (60, 50);
        let (xy, z) = lattice(nx, ny, |i, j| {
            let base = 0.002 * i as f64 - 0.001 * j as f64;
            match (i, j) {
                (10, 10) => base + 1000.0,
                (30, 20) => base + 1.0,
                (45, 30) | (46, 30) | (45, 31) | (46, 31) => base - 0.3,
                _ => base,
            }
        });
        let got = dropped(&spikes(&xy, &z), nx);
        assert_eq!(
            got,
            vec![(10, 10), (30, 20), (45, 30), (46, 30), (45, 31), (46, 31)]
        );
    }

    #[test]
    fn the_jump_threshold_follows_the_noise() {
        let (nx, ny) = (50, 50);
        let (xy, z) = lattice(nx, ny, |_, _| 0.0);
        let nb = Neighbours::new(&xy).unwrap();
        // nearest neighbours of points jittered by +-15 um: a little under the 0.24 mm pitch
        assert!(nb.spacing > 0.2 && nb.spacing < 0.245, "{}", nb.spacing);
        // 2.5 um of noise: neighbour differences of sqrt(2) x 2.5 um, ten times that
        let jump = nb.jump(&z);
        assert!((jump - 0.035).abs() < 0.008, "{jump}");
        for (factor, want) in [(1.5, vec![(25, 25)]), (0.5, vec![])] {
            let (xy, z) = lattice(nx, ny, |i, j| {
                if (i, j) == (25, 25) {
                    factor * jump
                } else {
                    0.0
                }
            });
            assert_eq!(
                dropped(&spikes(&xy, &z), nx),
                want,
                "{factor} x the threshold"
            );
        }
        // Exact data fall back on the 5 um floor.
        let flat = vec![0.0; xy.len()];
        assert_eq!(nb.jump(&flat), MIN_JUMP_MM);
    }

    #[test]
    fn every_pair_of_neighbours_once() {
        // A jittered lattice, and two far-apart patches (coarse cells, binned again).
        let (a, _) = lattice(20, 15, |_, _| 0.0);
        let patches: Vec<[f64; 2]> = a
            .iter()
            .chain(a.iter())
            .enumerate()
            .map(|(k, p)| {
                if k < a.len() {
                    *p
                } else {
                    [p[0] + 500.0, p[1] + 300.0]
                }
            })
            .collect();
        for xy in [a, patches] {
            let nb = Neighbours::new(&xy).unwrap();
            let mut got = Vec::new();
            nb.pairs(1, |i, k| got.push((i.min(k), i.max(k))));
            let mut want = Vec::new();
            for i in 0..xy.len() {
                for k in i + 1..xy.len() {
                    if dist2(xy[i], xy[k]) <= nb.r2 {
                        want.push((i, k));
                    }
                }
            }
            got.sort_unstable();
            assert_eq!(got, want);
            // diagonals of the 0.24 mm lattice are in, two pitches are not
            assert!(
                nb.r2.sqrt() > 0.35 && nb.r2.sqrt() < 0.45,
                "{}",
                nb.r2.sqrt()
            );
        }
    }

    #[test]
    fn steps_walls_and_pockets_stay() {
        let (nx, ny) = (80, 60);
        let (xy, z) = lattice(nx, ny, |i, j| {
            let mut h = if i >= 40 { -0.100 } else { 0.0 };
            // a one-point-wide wall 80 um deep along Y, 20 points long
            if i == 20 && (10..30).contains(&j) {
                h -= 0.080;
            }
            // a 4 x 4-point pocket 150 um deep
            if (60..64).contains(&i) && (40..44).contains(&j) {
                h -= 0.150;
            }
            // a mound 0.2 mm high and 2.4 mm across
            let r2 = (i as f64 - 15.0).powi(2) + (j as f64 - 45.0).powi(2);
            h += 0.2 * (-r2 / 50.0).exp();
            // a ridge along Y whose flanks rise 130 um from one point to the next: steeper than
            // any jump, but its contours run the whole length
            h + 0.3 * (-(i as f64 - 70.0).powi(2) / 2.0).exp()
        });
        assert_eq!(dropped(&spikes(&xy, &z), nx), vec![]);
    }

    #[test]
    fn small_clouds_and_lone_points_are_left_alone() {
        let (xy, mut z) = lattice(9, 9, |_, _| 0.0);
        z[40] = 5.0;
        assert!(spikes(&xy, &z).iter().all(|d| !d), "81 points: too few");
        // A point alone in a 5 x 5 hole has no neighbours to contradict it.
        let (xy, z) = lattice(30, 30, |i, j| if (i, j) == (15, 15) { 2.0 } else { 0.0 });
        let (xy, z): (Vec<[f64; 2]>, Vec<f64>) = xy
            .into_iter()
            .zip(z)
            .enumerate()
            .filter(|(k, _)| {
                let (i, j) = ((k % 30) as i32 - 15, (k / 30) as i32 - 15);
                (i, j) == (0, 0) || i.abs() > 2 || j.abs() > 2
            })
            .map(|(_, p)| p)
            .unzip();
        assert_eq!(xy.len(), 900 - 24);
        assert!(spikes(&xy, &z).iter().all(|d| !d));
    }

    #[test]
    fn a_long_group_is_a_feature_not_a_spike() {
        let (nx, ny) = (40, 40);
        let row = |len: usize| {
            lattice(nx, ny, move |i, j| {
                if j == 20 && (10..10 + len).contains(&i) {
                    1.0
                } else {
                    0.0
                }
            })
        };
        // Five points in a row, 1 mm up: longer than a spike group may be.
        let (xy, z) = row(5);
        assert_eq!(dropped(&spikes(&xy, &z), nx), vec![]);
        // Three in a row fit the box: dropped.
        let (xy, z) = row(3);
        assert_eq!(
            dropped(&spikes(&xy, &z), nx),
            vec![(10, 20), (11, 20), (12, 20)]
        );
    }

    /// An `nx` x `ny` lattice exactly 0.24 mm apart, heights `f(i, j)` without noise.
    fn exact(nx: usize, ny: usize, f: impl Fn(usize, usize) -> f64) -> (Vec<[f64; 2]>, Vec<f64>) {
        (0..ny)
            .flat_map(|j| (0..nx).map(move |i| (i, j)))
            .map(|(i, j)| ([i as f64 * 0.24, j as f64 * 0.24], f(i, j)))
            .unzip()
    }

    fn block(i0: usize, j0: usize, w: usize, h: usize) -> Vec<(usize, usize)> {
        (j0..j0 + h)
            .flat_map(|j| (i0..i0 + w).map(move |i| (i, j)))
            .collect()
    }

    fn raised(nx: usize, ny: usize, group: &[(usize, usize)]) -> (Vec<[f64; 2]>, Vec<f64>) {
        exact(
            nx,
            ny,
            |i, j| if group.contains(&(i, j)) { 1.0 } else { 0.0 },
        )
    }

    #[test]
    fn points_in_near_coincident_pairs_fit_in_memory() {
        // 100 x 100 points 0.24 mm apart, each with a twin 1 um away: the spacing is 1 um,
        // and cells of half the link distance would number 9e8 over the 24 mm square.
        let (mut xy, mut z) = exact(100, 100, |i, j| ((i * 7 + j * 3) % 5) as f64 * 0.01);
        let twins: Vec<[f64; 2]> = xy.iter().map(|p| [p[0] + 0.001, p[1]]).collect();
        z.extend(z.clone());
        xy.extend(twins);
        let nb = Neighbours::new(&xy).unwrap();
        assert!((nb.spacing - 0.001).abs() < 1e-9, "{}", nb.spacing);
        assert!(
            nb.b.nx * nb.b.ny <= 8 * xy.len(),
            "{} cells",
            nb.b.nx * nb.b.ny
        );
        // Each point links only to its twin, which is no rim: nothing is a spike.
        assert!(spikes(&xy, &z).iter().all(|d| !d));
    }

    #[test]
    fn the_jump_is_ten_scaled_median_differences() {
        // Heights rising 2^-10 mm a pitch in X and in Y: of the neighbour pairs, the
        // anti-diagonals differ by 0, the rows and columns (half the pairs) by 2^-10 and the
        // diagonals by 2^-9, so the median difference is 2^-10.
        let step = 1.0 / 1024.0;
        let (xy, z) = exact(40, 40, |i, j| (i + j) as f64 * step);
        let nb = Neighbours::new(&xy).unwrap();
        assert!((nb.spacing - 0.24).abs() < 1e-9, "{}", nb.spacing);
        let want = 10.0 * 1.4826 * step;
        let jump = nb.jump(&z);
        assert!((jump - want).abs() < 1e-12, "{jump} vs {want}");
    }

    #[test]
    fn a_step_of_exactly_the_threshold_is_no_jump() {
        // Exact heights: the threshold is its 5 um floor.
        for (h, want) in [(0.005, vec![]), (0.0051, vec![(10, 10)])] {
            let (xy, z) = exact(20, 20, |i, j| if (i, j) == (10, 10) { h } else { 0.0 });
            assert_eq!(dropped(&spikes(&xy, &z), 20), want, "{h}");
        }
    }

    #[test]
    fn a_spike_group_is_at_most_nine_points_and_one_percent() {
        // 900 points: a 3 x 3 block, nine points two spacings across, is a spike.
        let g = block(10, 12, 3, 3);
        let (xy, z) = raised(30, 30, &g);
        assert_eq!(dropped(&spikes(&xy, &z), 30), g);
        // 400 points: four are 1 %, six are more.
        let g = block(10, 12, 2, 2);
        let (xy, z) = raised(20, 20, &g);
        assert_eq!(dropped(&spikes(&xy, &z), 20), g);
        let (xy, z) = raised(20, 20, &block(10, 12, 3, 2));
        assert_eq!(dropped(&spikes(&xy, &z), 20), vec![]);
        // Four in a row span three spacings: wider than a spike's box.
        let (xy, z) = raised(30, 30, &block(10, 12, 4, 1));
        assert_eq!(dropped(&spikes(&xy, &z), 30), vec![]);
    }

    #[test]
    fn a_spike_must_jump_to_three_neighbours() {
        // A raised corner point has three neighbours: a spike.
        let (xy, z) = raised(20, 20, &[(0, 0)]);
        assert_eq!(dropped(&spikes(&xy, &z), 20), vec![(0, 0)]);
        // Without its diagonal neighbour (1, 1) it has two: too few to contradict it.
        let (xy, z): (Vec<[f64; 2]>, Vec<f64>) = xy
            .into_iter()
            .zip(z)
            .enumerate()
            .filter(|&(k, _)| k != 21)
            .map(|(_, p)| p)
            .unzip();
        assert!(spikes(&xy, &z).iter().all(|d| !d));
    }

    #[test]
    fn a_cloud_of_exactly_100_points_is_checked() {
        let (xy, z) = raised(10, 10, &[(5, 5)]);
        assert_eq!(dropped(&spikes(&xy, &z), 10), vec![(5, 5)]);
    }

    #[test]
    fn points_on_one_line_are_left_alone() {
        // A profile along X or along Y: each point has two neighbours, too few to call one a
        // spike.
        for (nx, ny) in [(150, 1), (1, 150)] {
            let (xy, z) = exact(nx, ny, |i, j| if i + j == 75 { 1.0 } else { 0.0 });
            assert!(spikes(&xy, &z).iter().all(|d| !d), "{nx} x {ny}");
        }
    }

    /// Times the filter on a full surface (436 x 327 points) against the cubic resampling of
    /// the same points, as wall time (best of 5) and as the process's CPU time per run (from
    /// /proc, steady on a busy machine): `RAYON_NUM_THREADS=1 cargo test --release -p
    /// stereoct-ingest --lib spike_timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "a timing, not a check; run by hand"]
    fn spike_timing_full_surface() {
        use std::time::Instant;
        let (xy, z) = lattice(436, 327, |i, j| {
            0.05 * ((i as f64) / 40.0).sin() * ((j as f64) / 30.0).cos()
        });
        let grid = crate::Grid::over_region([0.0, 102.0], [0.0, 76.0], 0.24);
        let cpu_s = || -> f64 {
            let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
            let after = stat.rsplit(')').next().unwrap_or_default();
            let f: Vec<f64> = after
                .split_whitespace()
                .map(|v| v.parse().unwrap_or(0.0))
                .collect();
            // utime + stime, in clock ticks of 10 ms
            (f.get(11).unwrap_or(&0.0) + f.get(12).unwrap_or(&0.0)) / 100.0
        };
        let time = |runs: usize, f: &dyn Fn()| {
            let (mut best, c0) = (f64::INFINITY, cpu_s());
            for _ in 0..runs {
                let t = Instant::now();
                f();
                best = best.min(t.elapsed().as_secs_f64() * 1e3);
            }
            (best, (cpu_s() - c0) * 1e3 / runs as f64)
        };
        let (spike_ms, spike_cpu) = time(20, &|| {
            assert!(spikes(&xy, &z).iter().all(|d| !d));
        });
        let params = crate::surface::resample::ResampleParams::default();
        let (resample_ms, resample_cpu) = time(5, &|| {
            crate::surface::resample::resample(&xy, &z, &grid, &params).unwrap();
        });
        println!(
            "{} points: spike filter {spike_ms:.1} ms ({spike_cpu:.1} ms CPU), cubic resampling {resample_ms:.1} ms ({resample_cpu:.1} ms CPU)",
            xy.len()
        );
    }
}
