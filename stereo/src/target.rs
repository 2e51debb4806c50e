//! Planar calibration targets: the plate's description (a TOML file) and where its features
//! lie in the target frame.
//!
//! Target frame: X along increasing column, Y along decreasing row (up on the print), Z out
//! of the plate toward the viewer (right-handed), mm. The origin is the first marker dot of a
//! dot grid, and the top-left inner corner of a checkerboard.
//!
//! ```toml
//! kind = "dot-grid"        # or "checkerboard"
//! rows = 10                # dots (a checkerboard: squares; corners are (rows-1) x (cols-1))
//! cols = 14
//! pitch_mm = 12.0
//! dot_diameter_mm = 6.0    # dot grid only; default half the pitch
//! dots = "white"           # white dots on black, or "black" on white
//! marker_diameter_mm = 9.0 # the three larger dots; default 0.75 pitch
//! markers = [[5, 6], [5, 9], [3, 6]]  # [row, col]: the origin, one on +X, one on +Y
//! ```

use std::path::Path;

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::error::{Result, StereoError};

/// Dot grid or checkerboard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TargetKind {
    DotGrid,
    Checkerboard,
}

/// Bright dots on a dark plate, or dark dots on a bright one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DotColour {
    #[default]
    White,
    Black,
}

/// A planar target as its TOML file describes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetSpec {
    pub kind: TargetKind,
    pub rows: u32,
    pub cols: u32,
    pub pitch_mm: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dot_diameter_mm: Option<f64>,
    #[serde(default)]
    pub dots: DotColour,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub marker_diameter_mm: Option<f64>,
    /// `[row, col]` of the marker dots: the origin, one on the +X side, one on the +Y side.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub markers: Vec<[u32; 2]>,
}

/// A feature of the target: its grid index and its place in the target frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetPoint {
    pub row: u32,
    pub col: u32,
    pub xy_mm: Vector2<f64>,
}

impl TargetSpec {
    /// The dot grid the synthetic target set uses: 10 x 14 dots every 12 mm, markers at the
    /// centre.
    pub fn standard_dot_grid() -> TargetSpec {
        TargetSpec {
            kind: TargetKind::DotGrid,
            rows: 10,
            cols: 14,
            pitch_mm: 12.0,
            dot_diameter_mm: Some(6.0),
            dots: DotColour::White,
            marker_diameter_mm: Some(9.0),
            markers: vec![[5, 6], [5, 9], [3, 6]],
        }
    }

    /// A checkerboard of 9 x 12 squares of 12 mm (8 x 11 inner corners).
    pub fn standard_checkerboard() -> TargetSpec {
        TargetSpec {
            kind: TargetKind::Checkerboard,
            rows: 9,
            cols: 12,
            pitch_mm: 12.0,
            dot_diameter_mm: None,
            dots: DotColour::White,
            marker_diameter_mm: None,
            markers: Vec::new(),
        }
    }

    /// Reads and checks a target file; syntax errors give the line and column.
    pub fn read(path: &Path) -> Result<TargetSpec> {
        let text = std::fs::read_to_string(path).map_err(|source| StereoError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        TargetSpec::parse(path, &text)
    }

    /// [`TargetSpec::read`] on text in memory (`path` names it in errors).
    pub fn parse(path: &Path, text: &str) -> Result<TargetSpec> {
        let spec: TargetSpec = toml::from_str(text).map_err(|e| {
            let at = e.span().map(|s| line_col(text, s.start));
            let msg = e.message().trim().to_string();
            StereoError::Target {
                path: path.to_path_buf(),
                msg: match at {
                    Some((l, c)) => format!("line {l}, column {c}: {msg}"),
                    None => msg,
                },
            }
        })?;
        spec.check().map_err(|msg| StereoError::Target {
            path: path.to_path_buf(),
            msg,
        })?;
        Ok(spec)
    }

    /// The TOML text of the spec ([`TargetSpec::parse`] reads it back).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    /// Why the spec describes no usable target, if it does not.
    pub fn check(&self) -> std::result::Result<(), String> {
        if !(self.pitch_mm.is_finite() && self.pitch_mm > 0.0) {
            return Err(format!("pitch_mm must be > 0, got {}", self.pitch_mm));
        }
        if self.rows < 3 || self.cols < 3 || self.rows > 500 || self.cols > 500 {
            return Err(format!(
                "rows and cols must be 3..=500, got {} x {}",
                self.rows, self.cols
            ));
        }
        match self.kind {
            TargetKind::Checkerboard => {
                if (self.rows + self.cols).is_multiple_of(2) {
                    return Err(format!(
                        "a checkerboard needs one even and one odd count of squares, so its \
                         orientation is unique; got {} x {}",
                        self.rows, self.cols
                    ));
                }
                if self.dot_diameter_mm.is_some()
                    || self.marker_diameter_mm.is_some()
                    || !self.markers.is_empty()
                {
                    return Err("a checkerboard has no dots or markers".into());
                }
            }
            TargetKind::DotGrid => {
                let d = self.dot_diameter_mm();
                let m = self.marker_diameter_mm();
                if !(d > 0.0 && d <= 0.6 * self.pitch_mm) {
                    return Err(format!(
                        "dot_diameter_mm must be > 0 and at most 0.6 pitch ({} mm), got {d}",
                        0.6 * self.pitch_mm
                    ));
                }
                if !(m >= 1.2 * d && m / 2.0 + d / 2.0 <= 0.85 * self.pitch_mm) {
                    return Err(format!(
                        "marker_diameter_mm must be at least 1.2 times the dots' ({} mm) and \
                         leave a gap to the next dot, got {m}",
                        1.2 * d
                    ));
                }
                if self.markers.len() != 3 {
                    return Err(format!(
                        "a dot grid needs 3 markers [row, col] (origin, +X, +Y), got {}",
                        self.markers.len()
                    ));
                }
                for &[r, c] in &self.markers {
                    if r >= self.rows || c >= self.cols {
                        return Err(format!("marker [{r}, {c}] is outside the grid"));
                    }
                }
                let p = self.markers.map_xy(self);
                let cross = (p[1] - p[0]).perp(&(p[2] - p[0]));
                if cross.abs() < 1e-9 {
                    return Err("the three markers lie on one line".into());
                }
            }
        }
        Ok(())
    }

    pub fn dot_diameter_mm(&self) -> f64 {
        self.dot_diameter_mm.unwrap_or(0.5 * self.pitch_mm)
    }

    pub fn marker_diameter_mm(&self) -> f64 {
        self.marker_diameter_mm.unwrap_or(0.75 * self.pitch_mm)
    }

    /// Grid index of the origin feature.
    fn origin(&self) -> [u32; 2] {
        match self.kind {
            TargetKind::DotGrid => self.markers.first().copied().unwrap_or([0, 0]),
            TargetKind::Checkerboard => [0, 0],
        }
    }

    /// Rows and columns of features: dots, or inner corners.
    pub fn feature_dims(&self) -> [u32; 2] {
        match self.kind {
            TargetKind::DotGrid => [self.rows, self.cols],
            TargetKind::Checkerboard => [self.rows - 1, self.cols - 1],
        }
    }

    /// The target-frame position of feature `[row, col]` (may be fractional or outside).
    pub fn xy_of(&self, row: f64, col: f64) -> Vector2<f64> {
        let [r0, c0] = self.origin();
        Vector2::new(
            (col - c0 as f64) * self.pitch_mm,
            (r0 as f64 - row) * self.pitch_mm,
        )
    }

    /// The (fractional) grid index `[row, col]` of a target-frame position.
    pub fn index_of(&self, xy: Vector2<f64>) -> [f64; 2] {
        let [r0, c0] = self.origin();
        [
            r0 as f64 - xy.y / self.pitch_mm,
            c0 as f64 + xy.x / self.pitch_mm,
        ]
    }

    /// Every feature, row by row.
    pub fn points(&self) -> Vec<TargetPoint> {
        let [nr, nc] = self.feature_dims();
        (0..nr)
            .flat_map(|row| {
                (0..nc).map(move |col| TargetPoint {
                    row,
                    col,
                    xy_mm: self.xy_of(row as f64, col as f64),
                })
            })
            .collect()
    }

    /// Whether `[row, col]` is a marker dot.
    pub fn is_marker(&self, row: u32, col: u32) -> bool {
        self.markers.contains(&[row, col])
    }

    /// Reflectance of the plate at a target-frame point, 0 (dark) to 1 (bright), with edges
    /// smoothed over `aa_mm` (the footprint of one sample) so rendering is anti-aliased.
    /// Outside the plate (one pitch beyond the outer features) it is `None`.
    pub fn reflectance(&self, xy: Vector2<f64>, aa_mm: f64) -> Option<f64> {
        let [r, c] = self.index_of(xy);
        let [nr, nc] = self.feature_dims();
        // One pitch of plate beyond the outer dots, or beyond the outer squares.
        let m = match self.kind {
            TargetKind::DotGrid => 1.0,
            TargetKind::Checkerboard => 2.0,
        };
        if r < -m || r > nr as f64 - 1.0 + m || c < -m || c > nc as f64 - 1.0 + m {
            return None;
        }
        let aa = aa_mm.max(1e-9);
        match self.kind {
            TargetKind::DotGrid => {
                let (ri, ci) = (r.round(), c.round());
                let mut inside = 0.0;
                if ri >= 0.0 && ci >= 0.0 && ri < nr as f64 && ci < nc as f64 {
                    let centre = self.xy_of(ri, ci);
                    let radius = if self.is_marker(ri as u32, ci as u32) {
                        self.marker_diameter_mm() / 2.0
                    } else {
                        self.dot_diameter_mm() / 2.0
                    };
                    let d = (xy - centre).norm() - radius;
                    inside = (0.5 - d / aa).clamp(0.0, 1.0);
                }
                Some(match self.dots {
                    DotColour::White => inside,
                    DotColour::Black => 1.0 - inside,
                })
            }
            TargetKind::Checkerboard => {
                // Soft signs of the distance to the nearest square edge along each axis:
                // their product is the anti-aliased checker, edges at integer indices.
                let soft = |u: f64| -> f64 {
                    let frac = u - u.floor();
                    let d_mm = (frac.min(1.0 - frac)) * self.pitch_mm;
                    let s = if (u.floor() as i64).rem_euclid(2) == 0 {
                        1.0
                    } else {
                        -1.0
                    };
                    s * (2.0 * d_mm / aa).min(1.0)
                };
                // Squares span the index range [-1, n]; around them a bright margin.
                let in_board = |u: f64, n: u32| u > -1.0 && u < n as f64;
                if !in_board(r, nr) || !in_board(c, nc) {
                    return Some(1.0);
                }
                // Square (i, j) spans index [i-1, i] x [j-1, j]; (0, 0) is dark.
                let v = soft(r + 1.0) * soft(c + 1.0);
                Some(0.5 - 0.5 * v)
            }
        }
    }
}

trait MapXy {
    fn map_xy(&self, spec: &TargetSpec) -> [Vector2<f64>; 3];
}

impl MapXy for Vec<[u32; 2]> {
    fn map_xy(&self, spec: &TargetSpec) -> [Vector2<f64>; 3] {
        [0, 1, 2].map(|i| {
            let [r, c] = self.get(i).copied().unwrap_or([0, 0]);
            spec.xy_of(r as f64, c as f64)
        })
    }
}

/// 1-based line and column of a byte offset.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_round_trip_and_frame() {
        let s = TargetSpec::standard_dot_grid();
        let back = TargetSpec::parse(Path::new("t.toml"), &s.to_toml()).expect("reads");
        assert_eq!(s, back);
        // Origin at the first marker, +X toward the second, +Y toward the third.
        assert_eq!(s.xy_of(5.0, 6.0), Vector2::zeros());
        assert_eq!(s.xy_of(5.0, 9.0), Vector2::new(36.0, 0.0));
        assert_eq!(s.xy_of(3.0, 6.0), Vector2::new(0.0, 24.0));
        assert_eq!(s.index_of(Vector2::new(36.0, 24.0)), [3.0, 9.0]);
        assert_eq!(s.points().len(), 140);
        // A marker is bright over a larger disc than a dot.
        assert_eq!(s.reflectance(Vector2::new(4.0, 0.0), 0.01), Some(1.0));
        assert_eq!(
            s.reflectance(Vector2::new(12.0 + 4.0, 0.0), 0.01),
            Some(0.0)
        );
        assert_eq!(
            s.reflectance(Vector2::new(12.0 + 2.9, 0.0), 0.01),
            Some(1.0)
        );
        assert_eq!(s.reflectance(Vector2::new(1e4, 0.0), 0.01), None);
    }

    #[test]
    fn checkerboard_squares() {
        let s = TargetSpec::standard_checkerboard();
        assert_eq!(s.feature_dims(), [8, 11]);
        // The top-left square (above-left of the origin corner) is dark, its neighbours bright.
        let v = |x: f64, y: f64| s.reflectance(Vector2::new(x, y), 0.01).expect("on plate");
        assert_eq!(v(-6.0, 6.0), 1.0 - 1.0);
        assert_eq!(v(6.0, 6.0), 1.0);
        assert_eq!(v(-6.0, -6.0), 1.0);
        assert_eq!(v(6.0, -6.0), 0.0);
        // At a corner, the four squares average to grey.
        assert!((v(0.0, 0.0) - 0.5).abs() < 1e-9);
    }

    #[test]
    fn bad_specs_are_named_with_line_and_column() {
        let p = Path::new("target.toml");
        let e = TargetSpec::parse(p, "kind = \"dot-grid\"\nrows = \"nine\"\n").expect_err("type");
        let m = e.to_string();
        assert!(
            m.contains("target.toml") && m.contains("line 2, column 8"),
            "{m}"
        );
        let e = TargetSpec::parse(
            p,
            "kind = \"hexagons\"\nrows = 3\ncols = 3\npitch_mm = 1.0\n",
        )
        .expect_err("kind");
        assert!(e.to_string().contains("line 1"), "{e}");
        let mut s = TargetSpec::standard_checkerboard();
        s.rows = 10;
        assert!(
            s.check()
                .expect_err("even x even")
                .contains("one even and one odd")
        );
        let mut s = TargetSpec::standard_dot_grid();
        s.markers = vec![[5, 6], [5, 7], [5, 8]];
        assert!(s.check().expect_err("collinear").contains("one line"));
        s.markers = vec![[5, 6], [5, 7]];
        assert!(s.check().expect_err("two").contains("3 markers"));
        s.markers = vec![[5, 6], [5, 7], [30, 1]];
        assert!(s.check().expect_err("outside").contains("outside"));
    }
}
