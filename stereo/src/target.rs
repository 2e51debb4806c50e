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
//! # marker = "hollow"      # markers as rings instead: the dots' size by default, with
//! # marker_hole_mm = 3.0   # a hole of half their diameter unless given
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

/// How the three marker dots stand out: larger than the others, or hollow (a ring).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MarkerStyle {
    #[default]
    Large,
    Hollow,
}

impl MarkerStyle {
    fn is_large(&self) -> bool {
        *self == MarkerStyle::Large
    }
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
    #[serde(default, skip_serializing_if = "MarkerStyle::is_large")]
    pub marker: MarkerStyle,
    /// Hole diameter of hollow markers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub marker_hole_mm: Option<f64>,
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
            marker: MarkerStyle::Large,
            marker_hole_mm: None,
        }
    }

    /// [`TargetSpec::standard_dot_grid`] with hollow markers: rings the size of a dot.
    pub fn standard_hollow_dot_grid() -> TargetSpec {
        TargetSpec {
            marker: MarkerStyle::Hollow,
            marker_diameter_mm: None,
            ..TargetSpec::standard_dot_grid()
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
            marker: MarkerStyle::Large,
            marker_hole_mm: None,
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
                    || !self.marker.is_large()
                    || self.marker_hole_mm.is_some()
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
                match self.marker {
                    MarkerStyle::Large => {
                        if self.marker_hole_mm.is_some() {
                            return Err("marker_hole_mm is for marker = \"hollow\"".into());
                        }
                        if !(m >= 1.2 * d && m / 2.0 + d / 2.0 <= 0.85 * self.pitch_mm) {
                            return Err(format!(
                                "marker_diameter_mm must be at least 1.2 times the dots' ({} \
                                 mm) and leave a gap to the next dot, got {m}",
                                1.2 * d
                            ));
                        }
                    }
                    MarkerStyle::Hollow => {
                        if !(m >= 0.8 * d && m / 2.0 + d / 2.0 <= 0.85 * self.pitch_mm) {
                            return Err(format!(
                                "marker_diameter_mm of hollow markers must be at least 0.8 \
                                 times the dots' ({} mm) and leave a gap to the next dot, got \
                                 {m}",
                                0.8 * d
                            ));
                        }
                        let hole = self.marker_hole_mm();
                        if !(hole >= 0.3 * m && hole <= 0.7 * m) {
                            return Err(format!(
                                "marker_hole_mm must be 0.3-0.7 times the marker's diameter \
                                 ({:.3}-{:.3} mm), got {hole}",
                                0.3 * m,
                                0.7 * m
                            ));
                        }
                    }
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
        self.marker_diameter_mm.unwrap_or(match self.marker {
            MarkerStyle::Large => 0.75 * self.pitch_mm,
            MarkerStyle::Hollow => self.dot_diameter_mm(),
        })
    }

    /// The hole of a hollow marker (0 for large markers).
    pub fn marker_hole_mm(&self) -> f64 {
        match self.marker {
            MarkerStyle::Large => 0.0,
            MarkerStyle::Hollow => self
                .marker_hole_mm
                .unwrap_or(0.5 * self.marker_diameter_mm()),
        }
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
                    let marker = self.is_marker(ri as u32, ci as u32);
                    let (radius, hole) = if marker {
                        (self.marker_diameter_mm() / 2.0, self.marker_hole_mm() / 2.0)
                    } else {
                        (self.dot_diameter_mm() / 2.0, 0.0)
                    };
                    let r = (xy - centre).norm();
                    let cover = |edge: f64| (0.5 - (r - edge) / aa).clamp(0.0, 1.0);
                    inside = cover(radius) - if hole > 0.0 { cover(hole) } else { 0.0 };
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

    fn hollow() -> TargetSpec {
        TargetSpec::standard_hollow_dot_grid()
    }

    #[test]
    fn hollow_markers_are_rings_the_size_of_a_dot() {
        let s = TargetSpec::parse(
            Path::new("t.toml"),
            "kind = \"dot-grid\"\nrows = 10\ncols = 14\npitch_mm = 12.0\n\
             dot_diameter_mm = 6.0\nmarkers = [[5, 6], [5, 9], [3, 6]]\nmarker = \"hollow\"\n",
        )
        .expect("reads");
        assert_eq!(s, hollow());
        assert_eq!(s.marker_diameter_mm(), 6.0);
        assert_eq!(s.marker_hole_mm(), 3.0);
        let back = TargetSpec::parse(Path::new("t.toml"), &s.to_toml()).expect("reads back");
        assert_eq!(back, s);
        let v = |x: f64| s.reflectance(Vector2::new(x, 0.0), 0.01).expect("on plate");
        // The origin marker: dark inside its 1.5 mm hole, bright out to 3 mm, dark beyond.
        assert_eq!(v(0.0), 0.0);
        assert_eq!(v(1.4), 0.0);
        assert_eq!(v(1.6), 1.0);
        assert_eq!(v(2.9), 1.0);
        assert_eq!(v(3.1), 0.0);
        // A plain dot next to it is solid.
        assert_eq!(v(12.0), 1.0);
        assert_eq!(v(12.0 + 1.4), 1.0);
        // Large markers keep their solid discs.
        let l = TargetSpec::standard_dot_grid();
        assert_eq!(l.marker_hole_mm(), 0.0);
        assert_eq!(l.reflectance(Vector2::new(0.0, 0.0), 0.01), Some(1.0));
    }

    #[test]
    fn hollow_marker_sizes_are_checked() {
        let mut s = hollow();
        s.marker_hole_mm = Some(4.3);
        let e = s.check().expect_err("hole too large");
        assert!(e.contains("0.3-0.7 times") && e.contains("4.3"), "{e}");
        s.marker_hole_mm = Some(1.7);
        assert!(s.check().expect_err("hole too small").contains("0.3-0.7"));
        s.marker_hole_mm = Some(1.8);
        s.check().expect("0.3 of 6 mm is allowed");
        s.marker_hole_mm = None;
        s.marker_diameter_mm = Some(4.7);
        assert!(s.check().expect_err("ring too small").contains("0.8"));
        let mut l = TargetSpec::standard_dot_grid();
        l.marker_hole_mm = Some(3.0);
        assert!(
            l.check()
                .expect_err("hole on a solid marker")
                .contains("hollow")
        );
        let mut c = TargetSpec::standard_checkerboard();
        c.marker = MarkerStyle::Hollow;
        assert!(
            c.check()
                .expect_err("checkerboard")
                .contains("no dots or markers")
        );
    }
}
