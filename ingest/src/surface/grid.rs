//! The regular measurement grid every surface is resampled onto, and 2-D maps on it.

use serde::{Deserialize, Serialize};

/// A regular XY grid in world millimetres. Node `(i, j)` sits at
/// `(origin_mm[0] + i * spacing_mm, origin_mm[1] + j * spacing_mm)`; maps are row-major
/// with x fastest (`index = j * nx + i`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    pub origin_mm: [f64; 2],
    pub spacing_mm: f64,
    pub nx: usize,
    pub ny: usize,
}

impl Grid {
    /// The grid covering `[x0, x1) x [y0, y1)` at `spacing_mm`, first node on the region's
    /// lower corner (a 102 x 76 mm region at 0.240 mm gives 425 x 316 nodes).
    pub fn over_region(x_mm: [f64; 2], y_mm: [f64; 2], spacing_mm: f64) -> Grid {
        // The small epsilon keeps 102 / 0.24 = 425 from rounding down to 424.
        let count = |lo: f64, hi: f64| (((hi - lo) / spacing_mm) + 1e-9).floor().max(0.0) as usize;
        Grid {
            origin_mm: [x_mm[0], y_mm[0]],
            spacing_mm,
            nx: count(x_mm[0], x_mm[1]),
            ny: count(y_mm[0], y_mm[1]),
        }
    }

    pub fn len(&self) -> usize {
        self.nx * self.ny
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn x_mm(&self, i: usize) -> f64 {
        self.origin_mm[0] + i as f64 * self.spacing_mm
    }

    pub fn y_mm(&self, j: usize) -> f64 {
        self.origin_mm[1] + j as f64 * self.spacing_mm
    }

    /// World extent of the nodes: `[x_min, x_max, y_min, y_max]`.
    pub fn node_bounds_mm(&self) -> [f64; 4] {
        [
            self.x_mm(0),
            self.x_mm(self.nx.saturating_sub(1)),
            self.y_mm(0),
            self.y_mm(self.ny.saturating_sub(1)),
        ]
    }
}

/// One 2-D field on a [`Grid`]: f32 millimetres, NaN = no data.
#[derive(Debug, Clone, PartialEq)]
pub struct Map2 {
    pub nx: usize,
    pub ny: usize,
    pub data: Vec<f32>,
}

impl Map2 {
    pub fn filled(nx: usize, ny: usize, value: f32) -> Map2 {
        Map2 {
            nx,
            ny,
            data: vec![value; nx * ny],
        }
    }

    pub fn nan(grid: &Grid) -> Map2 {
        Map2::filled(grid.nx, grid.ny, f32::NAN)
    }

    pub fn get(&self, i: usize, j: usize) -> f32 {
        self.data[j * self.nx + i]
    }

    pub fn set(&mut self, i: usize, j: usize, v: f32) {
        self.data[j * self.nx + i] = v;
    }

    /// Element-wise combination; NaN in either input gives NaN.
    pub fn zip_with(&self, other: &Map2, f: impl Fn(f32, f32) -> f32) -> Map2 {
        debug_assert_eq!((self.nx, self.ny), (other.nx, other.ny));
        Map2 {
            nx: self.nx,
            ny: self.ny,
            data: self
                .data
                .iter()
                .zip(&other.data)
                .map(|(&a, &b)| f(a, b))
                .collect(),
        }
    }
}

/// A 2-D 8-bit mask on a [`Grid`] (0 = powder, non-zero = part).
#[derive(Debug, Clone, PartialEq)]
pub struct Mask2 {
    pub nx: usize,
    pub ny: usize,
    pub data: Vec<u8>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_region_gives_425_by_316() {
        let g = Grid::over_region([0.0, 102.0], [0.0, 76.0], 0.240);
        assert_eq!((g.nx, g.ny), (425, 316));
        assert!((g.x_mm(424) - 101.76).abs() < 1e-9);
    }

    #[test]
    fn other_spacing_and_origin() {
        let g = Grid::over_region([-10.0, 10.0], [5.0, 6.0], 0.5);
        assert_eq!((g.nx, g.ny), (40, 2));
        assert_eq!(g.y_mm(1), 5.5);
    }

    #[test]
    fn len_counts_nodes_and_one_empty_axis_empties_the_grid() {
        let g = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 1.0,
            nx: 3,
            ny: 4,
        };
        assert_eq!(g.len(), 12);
        assert!(!g.is_empty());
        for e in [Grid { nx: 0, ..g }, Grid { ny: 0, ..g }] {
            assert_eq!(e.len(), 0);
            assert!(e.is_empty());
        }
    }

    #[test]
    fn node_coordinates_and_bounds_keep_their_axes() {
        // Different origins, counts and a spacing exact in binary, so each axis is told apart
        // and the values compare exactly.
        let g = Grid {
            origin_mm: [-3.0, 7.0],
            spacing_mm: 0.5,
            nx: 5,
            ny: 3,
        };
        assert_eq!((g.x_mm(0), g.x_mm(4)), (-3.0, -1.0));
        assert_eq!((g.y_mm(0), g.y_mm(2)), (7.0, 8.0));
        // The last node, not one past it.
        assert_eq!(g.node_bounds_mm(), [-3.0, -1.0, 7.0, 8.0]);
        // An empty grid has its bounds at the origin rather than underflowing.
        let e = Grid { nx: 0, ny: 0, ..g };
        assert_eq!(e.node_bounds_mm(), [-3.0, -3.0, 7.0, 7.0]);
    }

    #[test]
    fn maps_are_row_major_with_x_fastest() {
        // Not square, so a swapped index formula lands elsewhere or out of range.
        let mut m = Map2::filled(3, 2, 0.0);
        m.set(2, 0, 1.0);
        m.set(0, 1, 2.0);
        m.set(1, 1, 3.0);
        assert_eq!(m.data, vec![0.0, 0.0, 1.0, 2.0, 3.0, 0.0]);
        assert_eq!((m.get(2, 0), m.get(0, 1), m.get(1, 1)), (1.0, 2.0, 3.0));
        let g = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 1.0,
            nx: 3,
            ny: 2,
        };
        let n = Map2::nan(&g);
        assert_eq!((n.nx, n.ny, n.data.len()), (3, 2, 6));
        assert!(n.data.iter().all(|v| v.is_nan()));
    }

    #[test]
    fn zip_with_keeps_argument_order_and_propagates_nan() {
        let a = Map2 {
            nx: 3,
            ny: 1,
            data: vec![5.0, 1.0, f32::NAN],
        };
        let b = Map2 {
            nx: 3,
            ny: 1,
            data: vec![2.0, f32::NAN, 4.0],
        };
        let d = a.zip_with(&b, |x, y| x - y);
        assert_eq!((d.nx, d.ny), (3, 1));
        assert_eq!(d.data[0], 3.0);
        assert!(d.data[1].is_nan() && d.data[2].is_nan());
    }
}
