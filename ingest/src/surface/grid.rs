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
}
