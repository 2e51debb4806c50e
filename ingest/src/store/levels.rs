//! The resolution levels of a channel: level `l` halves x and y `l` times.
//!
//! A node of level `l` covers the `2^l x 2^l` block of level-0 nodes below it, cut by the
//! grid's edge (the last row and column of a level cover what is left). Its value is the
//! mean of the finite level-0 values in that block, NaN where none is finite: the exact
//! mean of what was measured there, whatever the pattern of holes, so a level does not
//! depend on the levels between it and level 0.
//!
//! Geometry goes by majority: a node is part where at least half of its block's nodes
//! are part (then it holds the largest value in the block, 255 for the masks ingest
//! writes), powder otherwise. The largest value alone ("any part") would grow every part
//! by up to a coarse node on each side: at level 3 of a 144 um grid a 1 mm gap between
//! parts would close, and the part fraction and the part/powder means that a coarse
//! view masks with it would lean to the part. A tie goes to part so that a wall one
//! coarse node wide survives at any alignment.
//!
//! z is not halved: layers arrive one at a time, and a z level would need pairs of them.

use crate::surface::grid::Grid;

/// Levels stop at the first one whose larger side is at most this many nodes: the
/// coarsest level of any grid is then 65 to 128 nodes across, an overview a viewer can
/// hold whole.
const COARSEST_EDGE: usize = 128;

/// The number of levels (level 0 included) a new store of `grid` gets.
pub(crate) fn level_count(grid: &Grid) -> usize {
    let (mut nx, mut ny) = (grid.nx, grid.ny);
    let mut count = 1;
    while nx.max(ny) > COARSEST_EDGE {
        nx = nx.div_ceil(2);
        ny = ny.div_ceil(2);
        count += 1;
    }
    count
}

/// The most levels `grid` can have: down to a level one node across in x or y (the
/// larger side of the one before it is 2).
pub(crate) fn max_level_count(grid: &Grid) -> usize {
    let (mut side, mut count) = (grid.nx.max(grid.ny), 1);
    while side > 1 && count < super::MAX_LEVELS {
        side = side.div_ceil(2);
        count += 1;
    }
    count
}

/// The grid of level `level` of `grid`: `2^level` times the spacing, each node at the
/// centre of the level-0 block it covers (were the block not cut by the edge).
pub fn level_grid(grid: &Grid, level: usize) -> Grid {
    let f = 1usize << level;
    let shift = (f as f64 - 1.0) / 2.0 * grid.spacing_mm;
    Grid {
        origin_mm: [grid.origin_mm[0] + shift, grid.origin_mm[1] + shift],
        spacing_mm: grid.spacing_mm * f as f64,
        nx: grid.nx.div_ceil(f),
        ny: grid.ny.div_ceil(f),
    }
}

/// Sums of 2x2 blocks of a `nx x ny` grid of accumulators, cut by the edge.
fn halve<T: Copy>(
    acc: &[T],
    nx: usize,
    ny: usize,
    zero: T,
    add: impl Fn(T, T) -> T,
) -> (Vec<T>, usize, usize) {
    let (hx, hy) = (nx.div_ceil(2), ny.div_ceil(2));
    let mut out = vec![zero; hx * hy];
    for j in 0..ny {
        let row = &acc[j * nx..(j + 1) * nx];
        let dst = &mut out[(j / 2) * hx..(j / 2 + 1) * hx];
        for (i, &v) in row.iter().enumerate() {
            dst[i / 2] = add(dst[i / 2], v);
        }
    }
    (out, hx, hy)
}

/// Levels 1 to `count - 1` of a float slice (see the module doc).
pub(crate) fn float_levels(values: &[f32], nx: usize, ny: usize, count: usize) -> Vec<Vec<f32>> {
    // (sum, finite count) per node; f64 sums keep the mean of a big block exact to f32.
    let mut acc: Vec<(f64, u32)> = values
        .iter()
        .map(|&v| {
            if v.is_finite() {
                (f64::from(v), 1)
            } else {
                (0.0, 0)
            }
        })
        .collect();
    let (mut nx, mut ny) = (nx, ny);
    let mut out = Vec::with_capacity(count.saturating_sub(1));
    for _ in 1..count {
        let (next, hx, hy) = halve(&acc, nx, ny, (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        out.push(
            next.iter()
                .map(|&(s, n)| {
                    if n == 0 {
                        f32::NAN
                    } else {
                        (s / f64::from(n)) as f32
                    }
                })
                .collect(),
        );
        (acc, nx, ny) = (next, hx, hy);
    }
    out
}

/// Levels 1 to `count - 1` of a geometry mask (see the module doc).
pub(crate) fn mask_levels(values: &[u8], nx: usize, ny: usize, count: usize) -> Vec<Vec<u8>> {
    // (part nodes, nodes, largest value) per node.
    let mut acc: Vec<(u32, u32, u8)> = values.iter().map(|&g| (u32::from(g != 0), 1, g)).collect();
    let (mut nx, mut ny) = (nx, ny);
    let mut out = Vec::with_capacity(count.saturating_sub(1));
    for _ in 1..count {
        let (next, hx, hy) = halve(&acc, nx, ny, (0, 0, 0), |a, b| {
            (a.0 + b.0, a.1 + b.1, a.2.max(b.2))
        });
        out.push(
            next.iter()
                .map(|&(part, n, max)| if 2 * part >= n { max } else { 0 })
                .collect(),
        );
        (acc, nx, ny) = (next, hx, hy);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(nx: usize, ny: usize) -> Grid {
        Grid {
            origin_mm: [1.0, 2.0],
            spacing_mm: 0.25,
            nx,
            ny,
        }
    }

    #[test]
    fn levels_stop_at_the_first_with_at_most_128_nodes_a_side() {
        assert_eq!(level_count(&grid(128, 128)), 1);
        assert_eq!(level_count(&grid(129, 3)), 2);
        assert_eq!(level_count(&grid(3, 257)), 3);
        assert_eq!(level_count(&grid(256, 256)), 2);
        // The sample (2 halvings: 107 x 79) and the full platform at 144 um (4: 89 x 59).
        assert_eq!(level_count(&grid(425, 316)), 3);
        assert_eq!(level_count(&grid(1410, 938)), 5);
        // 425 -> 213 -> 107 -> 54 -> 27 -> 14 -> 7 -> 4 -> 2 -> 1.
        assert_eq!(max_level_count(&grid(425, 316)), 10);
        assert_eq!(max_level_count(&grid(1, 1)), 1);
        assert_eq!(max_level_count(&grid(2, 1)), 2);
        assert_eq!(
            level_grid(&grid(1410, 938), 4)
                .nx
                .max(level_grid(&grid(1410, 938), 4).ny),
            89
        );
    }

    #[test]
    fn a_level_grid_doubles_the_spacing_and_centres_nodes_on_their_blocks() {
        let g = level_grid(&grid(5, 3), 1);
        assert_eq!((g.nx, g.ny), (3, 2));
        assert_eq!(g.spacing_mm, 0.5);
        // The block of nodes 0 and 1 (at 1.0 and 1.25 mm) is centred at 1.125 mm.
        assert_eq!(g.origin_mm, [1.125, 2.125]);
        let g = level_grid(&grid(5, 3), 2);
        assert_eq!((g.nx, g.ny, g.spacing_mm), (2, 1, 1.0));
        assert_eq!(g.origin_mm, [1.375, 2.375]);
        assert_eq!(level_grid(&grid(5, 3), 0), grid(5, 3));
    }

    #[test]
    fn float_levels_are_means_of_the_finite_nodes_cut_by_the_edge() {
        // 5 x 3, values chosen so every mean is exact in f32.
        let nan = f32::NAN;
        #[rustfmt::skip]
        let v = [
            1.0, 3.0,  5.0, nan,   8.0,
            5.0, 7.0,  nan, nan,   2.0,
            nan, 4.0,  nan, nan,   -6.0,
        ];
        let levels = float_levels(&v, 5, 3, 3);
        assert_eq!(levels.len(), 2);
        // Level 1 is 3 x 2: full 2x2 blocks, a block of one finite node, a 1-column edge
        // block, a 2x1 bottom block with one NaN, a bottom block all NaN, a corner node.
        let want1 = [4.0, 5.0, 5.0, 4.0, nan, -6.0];
        let got1 = &levels[0];
        for (k, (g, w)) in got1.iter().zip(want1).enumerate() {
            assert!(
                g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()),
                "{k}: {g} vs {w}"
            );
        }
        // Level 2 is 2 x 1: the mean of the 4 x 3 block's 6 finite values (25 / 6), not
        // the mean of its level-1 means (13 / 3); then the last column's 3 values.
        let l2 = &levels[1];
        assert_eq!(l2.len(), 2);
        assert_eq!(l2[0], (25.0_f64 / 6.0) as f32);
        assert_eq!(l2[1], (4.0_f64 / 3.0) as f32);
        // Infinities are not measurements either.
        let inf = float_levels(&[f32::INFINITY, 2.0, nan, nan], 2, 2, 2);
        assert_eq!(inf, vec![vec![2.0]]);
        assert!(float_levels(&v, 5, 3, 1).is_empty());
    }

    #[test]
    fn mask_levels_go_by_majority_with_ties_to_part() {
        #[rustfmt::skip]
        let g = [
            255, 0,    0, 0,    1,
            255, 0,    9, 0,    0,
            0,   0,    7, 7,    0,
        ];
        let levels = mask_levels(&g, 5, 3, 3);
        // Blocks: 2 of 4 part (tie: part), 1 of 4 (powder), 1 of 2 (tie: part, value 1),
        // 0 of 2, 2 of 2 (part, largest 7), 0 of 1.
        assert_eq!(levels[0], vec![255, 0, 1, 0, 7, 0]);
        // Level 2 counts level-0 nodes: 5 of 12 part is powder; the right column 1 of 3.
        assert_eq!(levels[1], vec![0, 0]);
        let mostly = mask_levels(&[0, 3, 3, 3, 0, 3, 3, 3], 4, 2, 3);
        assert_eq!(mostly, vec![vec![3, 3], vec![3]]);
    }
}
