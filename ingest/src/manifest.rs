//! `build.toml`: the manifest that describes one build's measurements.
//!
//! The same file describes a real machine's exports and a synthetic build; every key is
//! documented in README.md ("The manifest").

use std::io::Read as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::Grid;
use crate::error::{IngestError, Result};
use crate::formats::vic3d::{PointRules, ZRange};

/// The manifest format this version reads and writes.
pub const MANIFEST_VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Manifest format version (1).
    #[serde(default = "default_version")]
    pub format_version: u32,
    /// Build name, shown in titles and reports.
    pub name: String,
    /// Powder material.
    #[serde(default)]
    pub material: String,
    /// Nominal layer thickness in um.
    pub layer_thickness_um: f64,
    /// Platform drop per layer in um (dZ_platform in the thickness formula).
    pub platform_drop_um: f64,
    /// Spacing of the regular grid the surfaces are resampled onto, in um.
    #[serde(default = "default_spacing")]
    pub grid_spacing_um: f64,
    /// First and last layer numbers, inclusive.
    pub first_layer: u32,
    pub last_layer: u32,
    pub region: Region,
    pub calibration: Calibration,
    /// The area of the camera images that is correlated (`correlate --roi / --mask`).
    #[serde(default, skip_serializing_if = "is_default")]
    pub correlation: CorrelationArea,
    pub spread: Spread,
    pub files: Files,
}

fn default_version() -> u32 {
    MANIFEST_VERSION
}

fn default_spacing() -> f64 {
    240.0
}

/// The analysed sub-region of the platform in world mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    pub x_mm: [f64; 2],
    pub y_mm: [f64; 2],
}

/// Stereo calibration figures that decide the measurement uncertainty (chapter 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub baseline_mm: f64,
    pub focal_length_px: f64,
    pub working_distance_mm: f64,
    pub reprojection_error_px: f64,
    /// Sub-pixel interpolation error of the correlation (about 1/16 px).
    #[serde(default = "default_interp_error")]
    pub interpolation_error_px: f64,
    /// Sensor pixel size, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixel_size_um: Option<f64>,
    /// DIC subset size and step in pixels (55 and 5 in the reference set-up).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subset_px: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_px: Option<u32>,
    /// The cameras' stereo calibration (stereoct TOML, Vic-3D `cal.xml` or OpenCV YAML),
    /// relative to the build directory: needed when `[files]` gives camera images, which
    /// ingest then correlates with `subset_px` and `step_px`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
}

fn default_interp_error() -> f64 {
    // 1/16 px, rounded as the dissertation quotes it.
    0.063
}

impl Calibration {
    /// Pointwise out-of-plane uncertainty `Z^2 (min_dD + eps) / (B f)`, in um.
    pub fn z_error_um(&self) -> f64 {
        let z = self.working_distance_mm;
        z * z * (self.interpolation_error_px + self.reprojection_error_px)
            / (self.baseline_mm * self.focal_length_px)
            * 1000.0
    }
}

/// Where in the left camera image control points are placed, for a build of camera
/// images: what `stereoct correlate --roi` and `--mask` select.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CorrelationArea {
    /// Left-image rectangle `[x0, y0, x1, y1]`, px, inclusive.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub roi: Option<[usize; 4]>,
    /// An image of the left image's size, relative to the build directory, whose non-zero
    /// pixels select the control points.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<String>,
    /// Feature-informed subsets (`correlate --informed`, `subset_px` the largest), from a
    /// `[correlation.informed]` table with optional `min_px` and `target_sigma_px`; the
    /// regions come from each left image.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub informed: Option<stereoct_stereo::correlate::Informed>,
}

impl CorrelationArea {
    fn is_given(&self) -> bool {
        self.roi.is_some() || self.mask.is_some() || self.informed.is_some()
    }
}

/// Which way the spreader moves on each layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spread {
    /// Axis the blade travels along: "x" or "y".
    pub axis: Axis,
    /// Direction on `first_layer`: "+" or "-".
    pub first_direction: Sign,
    /// "alternate" (direction flips every layer) or "constant".
    pub rule: SpreadRule,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    X,
    Y,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Sign {
    #[serde(rename = "+")]
    Plus,
    #[serde(rename = "-")]
    Minus,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SpreadRule {
    Alternate,
    Constant,
}

/// The spread direction of one layer as a unit vector in world XY.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpreadDir {
    pub axis: Axis,
    pub sign: Sign,
}

impl SpreadDir {
    pub fn vector(&self) -> [f64; 2] {
        let s = match self.sign {
            Sign::Plus => 1.0,
            Sign::Minus => -1.0,
        };
        match self.axis {
            Axis::X => [s, 0.0],
            Axis::Y => [0.0, s],
        }
    }

    pub fn label(&self) -> &'static str {
        match (self.axis, self.sign) {
            (Axis::X, Sign::Plus) => "+X",
            (Axis::X, Sign::Minus) => "-X",
            (Axis::Y, Sign::Plus) => "+Y",
            (Axis::Y, Sign::Minus) => "-Y",
        }
    }
}

/// File-name patterns relative to the build directory. `{layer}` is the layer number,
/// `{layer:04}` the same zero-padded to 4 digits. A `.tif`/`.tiff` surface is a float32
/// height map already on the grid, anything else a point-cloud export (Vic-3D, DICe, ARAMIS).
/// Instead of a surface file, a state may name its left and right camera images.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Files {
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub unfused: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub fused: String,
    /// Left and right camera images of the unfused and fused surfaces (8- or 16-bit grey
    /// TIFF or PNG), correlated with `[calibration] file` instead of reading a point cloud.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unfused_left: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unfused_right: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fused_left: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fused_right: Option<String>,
    /// Left-camera grayscale image of the fused surface (8-bit TIFF/PNG), registered through
    /// the control points' pixel coordinates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<String>,
    /// Gray level above which a registered image pixel counts as part (0-255).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_threshold: Option<f64>,
    /// A geometry mask already on the grid (8-bit PNG/TIFF, non-zero = part); wins over `image`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<String>,
    /// A powder-thickness map on the grid (float32 TIFF, mm) used instead of computing T.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thickness: Option<String>,
    /// The platform surface Z_fused,0 on the grid (float32 TIFF, mm); zeros when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub platform: Option<String>,
    /// Which exporter wrote the point clouds; `auto` tells them apart by their header.
    #[serde(default, skip_serializing_if = "is_default")]
    pub format: PointFormat,
    /// Whether to add a series export's displacements to its reference coordinates.
    #[serde(default, skip_serializing_if = "is_default")]
    pub coordinates: Coordinates,
    /// What a non-finite or implausible coordinate on a correlated point does.
    #[serde(default, skip_serializing_if = "is_default")]
    pub outliers: OutlierPolicy,
    /// Plausible surface heights `[lo, hi]` in mm; when absent, the median height plus or
    /// minus half the region's larger side.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plausible_z_mm: Option<[f64; 2]>,
    /// Whether isolated spikes (a point or a small group far off its neighbours) are dropped.
    #[serde(default, skip_serializing_if = "is_default")]
    pub spikes: SpikePolicy,
    /// A marker file the machine writes when a layer's files are complete (`watch` then
    /// takes the layer at once instead of waiting for its files to settle).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ready: Option<String>,
}

/// The two surfaces of a layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    /// The powder just spread.
    Unfused,
    /// The same layer after the laser.
    Fused,
}

impl State {
    pub const BOTH: [State; 2] = [State::Unfused, State::Fused];

    pub fn name(self) -> &'static str {
        match self {
            State::Unfused => "unfused",
            State::Fused => "fused",
        }
    }
}

/// Where a surface comes from: a surface file (point cloud or height map), or a stereo
/// image pair that ingest correlates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source<'a> {
    Surface(&'a str),
    Images { left: &'a str, right: &'a str },
}

impl Files {
    /// The patterns `state`'s surface is read from (a checked manifest has exactly one kind).
    pub fn source(&self, state: State) -> Source<'_> {
        let (surface, left, right) = self.of(state);
        match (left, right) {
            (Some(left), Some(right)) if surface.is_empty() => Source::Images { left, right },
            _ => Source::Surface(surface),
        }
    }

    /// Whether any state is given as camera images.
    pub fn has_images(&self) -> bool {
        State::BOTH
            .iter()
            .any(|&s| matches!(self.source(s), Source::Images { .. }))
    }

    fn of(&self, state: State) -> (&str, Option<&str>, Option<&str>) {
        match state {
            State::Unfused => (
                &self.unfused,
                self.unfused_left.as_deref(),
                self.unfused_right.as_deref(),
            ),
            State::Fused => (
                &self.fused,
                self.fused_left.as_deref(),
                self.fused_right.as_deref(),
            ),
        }
    }
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

/// The exporter of a point-cloud file.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PointFormat {
    /// Recognised by the header's column names.
    #[default]
    Auto,
    /// Correlated Solutions Vic-3D CSV (`X`, `Y`, `Z`, `sigma`, `x`, `y`, optional units).
    Vic3d,
    /// Sandia DICe `DICe_solution_*.txt` (`MODEL_COORDINATES_X`, ..., `SIGMA`).
    Dice,
    /// GOM/ZEISS ARAMIS point export (`x_undef [mm]`, ...; invalid points NaN).
    Aramis,
}

/// Which coordinates of a point-cloud export become the surface.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Coordinates {
    /// The coordinate columns as written: the surface itself for a single stereo pair, the
    /// reference shape for a series correlated against a reference image.
    #[default]
    AsExported,
    /// Coordinates plus displacements (Vic-3D `U`, `V`, `W`; DICe `MODEL_DISPLACEMENT_*`).
    Deformed,
}

/// What an absurd value on a correlated point does.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OutlierPolicy {
    /// Fail with the file, line and column.
    #[default]
    Error,
    /// Drop the point and count it in the layer's record.
    Drop,
}

/// Whether the spike filter runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SpikePolicy {
    #[default]
    Drop,
    Keep,
}

impl Manifest {
    /// Reads and checks `path`; errors name the file, line and column, and an unknown key
    /// gets the nearest valid one suggested.
    ///
    /// Per-layer files that exist must lie inside the directory that holds `path`, also
    /// through symbolic links.
    pub fn load(path: &Path) -> Result<Manifest> {
        // A manifest is a page of TOML; more than this is the wrong file, not a build.
        const MAX_BYTES: u64 = 16 << 20;
        let mut text = String::new();
        std::fs::File::open(path)
            .and_then(|f| f.take(MAX_BYTES + 1).read_to_string(&mut text))
            .map_err(|e| IngestError::io(path, e))?;
        if text.len() as u64 > MAX_BYTES {
            return Err(IngestError::Limits {
                path: path.to_path_buf(),
                msg: format!(
                    "a build manifest of more than {MAX_BYTES} bytes; is it the right file?"
                ),
            });
        }
        let m = Manifest::parse(&text, path)?;
        m.check_links(path)?;
        Ok(m)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Manifest> {
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let manifest: Manifest = toml::from_str(text).map_err(|e| {
            let (line, column) = e.span().map(|s| line_col(text, s.start)).unwrap_or((1, 1));
            IngestError::Text {
                path: path.to_path_buf(),
                line,
                column,
                msg: with_suggestion(e.message()),
            }
        })?;
        manifest.validate(path)?;
        manifest.check_sources(text, path)?;
        Ok(manifest)
    }

    /// Each surface from one source, and what camera images need: a calibration and
    /// correlation settings that can work. Errors point at the key (or its table).
    fn check_sources(&self, text: &str, path: &Path) -> Result<()> {
        let at = |table: &str, key: Option<&str>, msg: String| {
            let (line, column) = key_position(text, table, key);
            Err(IngestError::Text {
                path: path.to_path_buf(),
                line,
                column,
                msg,
            })
        };
        for state in State::BOTH {
            let n = state.name();
            let (surface, left, right) = self.files.of(state);
            match (surface.is_empty(), left, right) {
                (false, None, None) | (true, Some(_), Some(_)) => {}
                (false, l, _) => {
                    let side = if l.is_some() { "left" } else { "right" };
                    return at(
                        "files",
                        Some(&format!("{n}_{side}")),
                        format!(
                            "files.{n} (a surface file) and files.{n}_{side} (a camera image) are both given; the {n} surface comes from one of them"
                        ),
                    );
                }
                (true, None, None) => {
                    return at(
                        "files",
                        None,
                        format!(
                            "missing files.{n} (a point-cloud or height-map pattern), or files.{n}_left and files.{n}_right (camera image patterns)"
                        ),
                    );
                }
                (true, l, _) => {
                    let (has, lacks) = if l.is_some() {
                        ("left", "right")
                    } else {
                        ("right", "left")
                    };
                    return at(
                        "files",
                        Some(&format!("{n}_{has}")),
                        format!(
                            "files.{n}_{has} needs files.{n}_{lacks}: a stereo pair has two images"
                        ),
                    );
                }
            }
        }
        if let Some(file) = &self.calibration.file
            && let Err(msg) = check_single(file, "file")
        {
            return at(
                "calibration",
                Some("file"),
                format!("calibration.file = {file:?}: {msg}"),
            );
        }
        let area = &self.correlation;
        if let Some(r @ [x0, y0, x1, y1]) = area.roi
            && (x0 > x1 || y0 > y1)
        {
            return at(
                "correlation",
                Some("roi"),
                format!(
                    "correlation.roi = {r:?}: [x0, y0, x1, y1] with x0 <= x1 and y0 <= y1 is required (left-image px, inclusive)"
                ),
            );
        }
        if let Some(mask) = &area.mask
            && let Err(msg) = check_single(mask, "image")
        {
            return at(
                "correlation",
                Some("mask"),
                format!("correlation.mask = {mask:?}: {msg}"),
            );
        }
        if area.informed.is_some()
            && let Err(e) = self.correlate_params().check()
        {
            return at(
                "correlation",
                Some("informed"),
                format!("correlation.informed: {e}"),
            );
        }
        if !self.files.has_images() {
            if area.is_given() {
                return at(
                    "correlation",
                    None,
                    "[correlation] selects control points in camera images, and [files] gives none (point clouds come correlated)".into(),
                );
            }
            return Ok(());
        }
        if self.calibration.file.is_none() {
            return at(
                "calibration",
                None,
                "[files] gives camera images, which need the cameras' stereo calibration: add file = \"cal.xml\" (a Vic-3D cal.xml, stereoct TOML or OpenCV YAML) under [calibration]".into(),
            );
        }
        if let Err(e) = self.correlate_params().check() {
            let key = if self.calibration.subset_px.is_some() {
                "subset_px"
            } else {
                "step_px"
            };
            return at(
                "calibration",
                Some(key),
                format!("calibration.subset_px / step_px: {e}"),
            );
        }
        Ok(())
    }

    /// How camera images are correlated: `calibration.subset_px` and `step_px`, else the
    /// defaults of `stereoct correlate`, within `correlation.roi`.
    pub fn correlate_params(&self) -> stereoct_stereo::correlate::CorrelateParams {
        let d = stereoct_stereo::correlate::CorrelateParams::default();
        stereoct_stereo::correlate::CorrelateParams {
            subset_px: self
                .calibration
                .subset_px
                .map_or(d.subset_px, |v| v as usize),
            step_px: self.calibration.step_px.map_or(d.step_px, |v| v as usize),
            roi: self.correlation.roi,
            informed: self.correlation.informed,
            ..d
        }
    }

    /// The correlation mask under `build_dir`, when the manifest names one.
    pub fn correlation_mask_path(&self, build_dir: &Path) -> Option<PathBuf> {
        self.correlation.mask.as_deref().map(|f| build_dir.join(f))
    }

    /// The calibration file under `build_dir`, when the manifest names one.
    pub fn calibration_path(&self, build_dir: &Path) -> Option<PathBuf> {
        self.calibration.file.as_deref().map(|f| build_dir.join(f))
    }

    fn validate(&self, path: &Path) -> Result<()> {
        let bad = |msg: String| Err(IngestError::format(path, msg));
        if self.format_version != MANIFEST_VERSION {
            return bad(format!(
                "format_version {} is not supported (this version reads {MANIFEST_VERSION})",
                self.format_version
            ));
        }
        if !(self.grid_spacing_um.is_finite() && self.grid_spacing_um > 0.0) {
            return bad(format!(
                "grid_spacing_um must be positive, got {}",
                self.grid_spacing_um
            ));
        }
        for (key, v) in [
            ("layer_thickness_um", self.layer_thickness_um),
            ("platform_drop_um", self.platform_drop_um),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!(
                    "{key} must be a finite non-negative number, got {v}"
                ));
            }
        }
        if self.last_layer < self.first_layer {
            return bad(format!(
                "last_layer {} is before first_layer {}",
                self.last_layer, self.first_layer
            ));
        }
        if self.first_layer == 0 {
            return bad("first_layer must be 1 or more (layer 0 is the platform)".into());
        }
        let [x0, x1] = self.region.x_mm;
        let [y0, y1] = self.region.y_mm;
        if !(x0.is_finite() && x1.is_finite() && y0.is_finite() && y1.is_finite())
            || x1 <= x0
            || y1 <= y0
        {
            return bad(format!(
                "region must have x_mm and y_mm as [min, max] with max > min, got {:?} {:?}",
                self.region.x_mm, self.region.y_mm
            ));
        }
        let g = self.grid();
        if g.nx < 2 || g.ny < 2 {
            return bad(format!(
                "region {:?} x {:?} mm at {} um gives a {} x {} grid; need at least 2 x 2",
                self.region.x_mm, self.region.y_mm, self.grid_spacing_um, g.nx, g.ny
            ));
        }
        // The node count must be a number before any limit can be compared with it.
        if g.nx.checked_mul(g.ny).is_none() {
            return bad(format!(
                "region {:?} x {:?} mm at {:?} um gives more grid nodes than can be counted",
                self.region.x_mm, self.region.y_mm, self.grid_spacing_um
            ));
        }
        let c = &self.calibration;
        for (key, v) in [
            ("calibration.baseline_mm", c.baseline_mm),
            ("calibration.focal_length_px", c.focal_length_px),
            ("calibration.working_distance_mm", c.working_distance_mm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{key} must be positive, got {v}"));
            }
        }
        // correlation.mask is checked with its line and column in `check_sources`.
        for (key, pattern) in self.patterns() {
            if key == "correlation.mask" {
                continue;
            }
            if let Err(msg) = check_pattern(pattern) {
                return bad(format!("{key} = {pattern:?}: {msg}"));
            }
        }
        if let Some([lo, hi]) = self.files.plausible_z_mm
            && !(lo.is_finite() && hi.is_finite() && lo < hi && lo.abs().max(hi.abs()) <= 1e6)
        {
            return bad(format!(
                "files.plausible_z_mm must be [lo, hi] in mm with lo < hi, both within +-1e6, got [{}, {}]",
                crate::formats::vic3d::num(lo),
                crate::formats::vic3d::num(hi)
            ));
        }
        Ok(())
    }

    /// Refuses a file that a symbolic link (of the file or of a directory on its path) takes
    /// out of the build directory; files not there yet are checked by the next load.
    fn check_links(&self, manifest_path: &Path) -> Result<()> {
        let dir = match manifest_path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        let root = dir.canonicalize().map_err(|e| IngestError::io(dir, e))?;
        let mut dirs_seen = std::collections::HashSet::new();
        for (key, pattern) in self.patterns() {
            let layers = if pattern.contains('{') {
                self.layers()
            } else {
                self.first_layer..=self.first_layer
            };
            for layer in layers {
                let rel = expand_pattern(pattern, layer);
                let path = dir.join(&rel);
                let parent = path.parent().map(Path::to_path_buf).unwrap_or_default();
                let check_parent = dirs_seen.insert(parent.clone());
                let is_link = std::fs::symlink_metadata(&path).is_ok_and(|m| m.is_symlink());
                for p in [check_parent.then_some(&parent), is_link.then_some(&path)]
                    .into_iter()
                    .flatten()
                {
                    // A path that does not resolve (not there yet) has nothing to check.
                    if let Ok(real) = p.canonicalize()
                        && !real.starts_with(&root)
                    {
                        return Err(IngestError::format(
                            manifest_path,
                            format!(
                                "{key} = {pattern:?}: {rel} leads out of the build directory (to {}) through a symbolic link; put the files inside {}",
                                real.display(),
                                root.display()
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Every file pattern with its key.
    fn patterns(&self) -> Vec<(&'static str, &str)> {
        let f = &self.files;
        let mut v = Vec::new();
        for (k, p) in [("files.unfused", &f.unfused), ("files.fused", &f.fused)] {
            if !p.is_empty() {
                v.push((k, p.as_str()));
            }
        }
        for (k, p) in [
            ("files.unfused_left", &f.unfused_left),
            ("files.unfused_right", &f.unfused_right),
            ("files.fused_left", &f.fused_left),
            ("files.fused_right", &f.fused_right),
            ("files.image", &f.image),
            ("files.mask", &f.mask),
            ("files.thickness", &f.thickness),
            ("files.platform", &f.platform),
            ("calibration.file", &self.calibration.file),
            ("correlation.mask", &self.correlation.mask),
        ] {
            if let Some(p) = p {
                v.push((k, p.as_str()));
            }
        }
        v
    }

    /// How this build's point clouds are read: the `[files]` keys, and by default plausible
    /// heights of the median plus or minus half the region's larger side.
    pub fn point_rules(&self) -> PointRules {
        let [x0, x1] = self.region.x_mm;
        let [y0, y1] = self.region.y_mm;
        PointRules {
            format: self.files.format,
            coordinates: self.files.coordinates,
            outliers: self.files.outliers,
            z_range: match self.files.plausible_z_mm {
                Some(r) => ZRange::Within(r),
                None => ZRange::AboutMedian(0.5 * (x1 - x0).max(y1 - y0)),
            },
        }
    }

    pub fn grid(&self) -> Grid {
        Grid::over_region(
            self.region.x_mm,
            self.region.y_mm,
            self.grid_spacing_um / 1000.0,
        )
    }

    pub fn layer_spacing_mm(&self) -> f64 {
        self.layer_thickness_um / 1000.0
    }

    pub fn layers(&self) -> std::ops::RangeInclusive<u32> {
        self.first_layer..=self.last_layer
    }

    pub fn spread_dir(&self, layer: u32) -> SpreadDir {
        let flip = self.spread.rule == SpreadRule::Alternate
            && (layer.wrapping_sub(self.first_layer)) % 2 == 1;
        let sign = match (self.spread.first_direction, flip) {
            (s, false) => s,
            (Sign::Plus, true) => Sign::Minus,
            (Sign::Minus, true) => Sign::Plus,
        };
        SpreadDir {
            axis: self.spread.axis,
            sign,
        }
    }

    /// The path of a per-layer file under `build_dir`.
    pub fn layer_path(build_dir: &Path, pattern: &str, layer: u32) -> PathBuf {
        build_dir.join(expand_pattern(pattern, layer))
    }

    pub fn to_toml(&self) -> String {
        // Serialising plain data with no maps keyed by non-strings cannot fail.
        toml::to_string(self).unwrap_or_default()
    }
}

/// Replaces `{layer}` / `{layer:0N}` in `pattern`.
pub fn expand_pattern(pattern: &str, layer: u32) -> String {
    let mut out = String::with_capacity(pattern.len() + 8);
    let mut rest = pattern;
    while let Some(start) = rest.find('{') {
        out.push_str(&rest[..start]);
        let Some(end) = rest[start..].find('}') else {
            out.push_str(&rest[start..]);
            return out;
        };
        let spec = &rest[start + 1..start + end];
        match spec.strip_prefix("layer") {
            Some("") => out.push_str(&layer.to_string()),
            Some(fmt) => {
                let width: usize = fmt
                    .strip_prefix(":0")
                    .and_then(|w| w.parse().ok())
                    .unwrap_or(0);
                out.push_str(&format!("{layer:0width$}"));
            }
            None => out.push_str(&rest[start..=start + end]),
        }
        rest = &rest[start + end + 1..];
    }
    out.push_str(rest);
    out
}

/// A path naming one `what` (file, image) for the whole build: a pattern's checks, and no
/// per-layer placeholder.
fn check_single(path: &str, what: &str) -> std::result::Result<(), String> {
    if path.contains('{') {
        return Err(format!(
            "one {what} for the whole build, not a per-layer pattern"
        ));
    }
    check_pattern(path)
}

fn check_pattern(pattern: &str) -> std::result::Result<(), String> {
    if pattern.trim().is_empty() {
        return Err("empty file pattern".into());
    }
    // Patterns name files of this build only: nothing above or beside its directory.
    let b = pattern.as_bytes();
    if pattern.starts_with(['/', '\\'])
        || (b.len() >= 2 && b[0].is_ascii_alphabetic() && b[1] == b':')
    {
        return Err(
            "an absolute path; patterns are relative to the directory that holds build.toml".into(),
        );
    }
    if pattern.split(['/', '\\']).any(|c| c == "..") {
        return Err("'..' leaves the build directory; patterns are relative to the directory that holds build.toml".into());
    }
    let mut rest = pattern;
    while let Some(start) = rest.find('{') {
        let Some(end) = rest[start..].find('}') else {
            return Err("unclosed '{'".into());
        };
        let spec = &rest[start + 1..start + end];
        let ok = spec == "layer"
            || spec
                .strip_prefix("layer:0")
                .is_some_and(|w| w.parse::<u8>().is_ok_and(|w| (1..=12).contains(&w)));
        if !ok {
            return Err(format!(
                "unknown placeholder {{{spec}}}; use {{layer}} or {{layer:04}}"
            ));
        }
        rest = &rest[start + end + 1..];
    }
    Ok(())
}

/// An error at `table.key` of the manifest at `path` (its line and column, read again from
/// the file; 1, 1 when it cannot be read), for checks that need more than the manifest,
/// such as the size of the images it names.
pub fn key_error(path: &Path, table: &str, key: &str, msg: String) -> IngestError {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let (line, column) = key_position(text, table, Some(key));
    IngestError::Text {
        path: path.to_path_buf(),
        line,
        column,
        msg,
    }
}

/// 1-based line and column of `key` in the manifest's `[table]`, or of the table's header
/// when the key is not there (1, 1 when neither is).
fn key_position(text: &str, table: &str, key: Option<&str>) -> (usize, usize) {
    let mut current = String::new();
    let mut header = None;
    for (k, line) in text.lines().enumerate() {
        let t = line.trim_start();
        if let Some(rest) = t.strip_prefix('[') {
            current = rest
                .split(']')
                .next()
                .unwrap_or_default()
                .trim()
                .to_string();
            if current == table && header.is_none() {
                header = Some((k + 1, line.len() - t.len() + 1));
            }
            continue;
        }
        if current == table
            && let Some(key) = key
            && let Some(rest) = t.strip_prefix(key)
            && rest.trim_start().starts_with('=')
        {
            return (k + 1, line[..line.len() - t.len()].chars().count() + 1);
        }
    }
    header.unwrap_or((1, 1))
}

/// 1-based line and column (in characters) of byte offset `at`.
pub fn line_col(text: &str, at: usize) -> (usize, usize) {
    let at = at.min(text.len());
    let before = &text[..text.floor_char_boundary(at)];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// serde says "unknown field `x`, expected one of `a`, `b`": add the nearest valid key.
fn with_suggestion(msg: &str) -> String {
    let msg = msg.trim_end();
    if !(msg.starts_with("unknown field") || msg.starts_with("unknown variant")) {
        return msg.to_string();
    }
    let quoted: Vec<&str> = msg.split('`').skip(1).step_by(2).collect();
    let Some((unknown, candidates)) = quoted.split_first() else {
        return msg.to_string();
    };
    let best = candidates
        .iter()
        .map(|c| (strsim::damerau_levenshtein(unknown, c), *c))
        .min();
    match best {
        Some((d, c)) if d <= unknown.len().max(3) / 2 + 1 => format!("{msg}; did you mean `{c}`?"),
        _ => msg.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) const SAMPLE: &str = r#"
name = "test build"
material = "316L"
layer_thickness_um = 60.0
platform_drop_um = 60.0
grid_spacing_um = 240.0
first_layer = 1
last_layer = 3

[region]
x_mm = [0.0, 102.0]
y_mm = [0.0, 76.0]

[calibration]
baseline_mm = 676.0
focal_length_px = 11328.0
working_distance_mm = 600.0
reprojection_error_px = 0.064

[spread]
axis = "x"
first_direction = "+"
rule = "alternate"

[files]
unfused = "layers/{layer:04}-unfused.csv"
fused = "layers/{layer:04}-fused.csv"
"#;

    #[test]
    fn parses_and_derives_grid_and_spread() {
        let m = Manifest::parse(SAMPLE, Path::new("build.toml")).unwrap();
        assert_eq!((m.grid().nx, m.grid().ny), (425, 316));
        assert_eq!(m.spread_dir(1).label(), "+X");
        assert_eq!(m.spread_dir(2).label(), "-X");
        assert_eq!(m.spread_dir(3).label(), "+X");
        // Table 2.1, second configuration: +-6.0 um.
        assert!((m.calibration.z_error_um() - 5.97).abs() < 0.01);
    }

    #[test]
    fn typo_gets_line_column_and_suggestion() {
        let text = SAMPLE.replace("layer_thickness_um", "layer_thicknes_um");
        let err = Manifest::parse(&text, Path::new("b/build.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("b/build.toml:4:1:"), "{err}");
        assert!(err.contains("did you mean `layer_thickness_um`?"), "{err}");
    }

    #[test]
    fn typo_in_a_table_is_found_too() {
        let text = SAMPLE.replace("baseline_mm", "baseline_m");
        let err = Manifest::parse(&text, Path::new("build.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("did you mean `baseline_mm`?"), "{err}");
    }

    #[test]
    fn bad_values_are_refused() {
        for (from, to, needle) in [
            ("last_layer = 3", "last_layer = 0", "before first_layer"),
            (
                "grid_spacing_um = 240.0",
                "grid_spacing_um = -1.0",
                "positive",
            ),
            ("{layer:04}-unfused", "{lyr}-unfused", "unknown placeholder"),
            ("x_mm = [0.0, 102.0]", "x_mm = [5.0, 1.0]", "max > min"),
        ] {
            let text = SAMPLE.replace(from, to);
            let err = Manifest::parse(&text, Path::new("build.toml"))
                .unwrap_err()
                .to_string();
            assert!(err.contains(needle), "{from} -> {to}: {err}");
        }
    }

    fn with_images(fused: bool) -> String {
        let mut text = SAMPLE.replace(
            "unfused = \"layers/{layer:04}-unfused.csv\"",
            "unfused_left = \"images/{layer:04}-unfused_0.tif\"\nunfused_right = \"images/{layer:04}-unfused_1.tif\"",
        );
        if fused {
            text = text.replace(
                "fused = \"layers/{layer:04}-fused.csv\"",
                "fused_left = \"images/{layer:04}-fused_0.tif\"\nfused_right = \"images/{layer:04}-fused_1.tif\"",
            );
        }
        text.replace(
            "reprojection_error_px = 0.064",
            "reprojection_error_px = 0.064\nfile = \"cal.xml\"",
        )
    }

    #[test]
    fn image_pairs_are_a_source_per_state() {
        let m = Manifest::parse(&with_images(false), Path::new("build.toml")).unwrap();
        assert_eq!(
            m.files.source(State::Unfused),
            Source::Images {
                left: "images/{layer:04}-unfused_0.tif",
                right: "images/{layer:04}-unfused_1.tif"
            }
        );
        assert_eq!(
            m.files.source(State::Fused),
            Source::Surface("layers/{layer:04}-fused.csv")
        );
        assert_eq!(
            m.calibration_path(Path::new("b")),
            Some(PathBuf::from("b/cal.xml"))
        );
        // The defaults of `stereoct correlate`, or the manifest's.
        assert_eq!(
            (m.correlate_params().subset_px, m.correlate_params().step_px),
            (29, 5)
        );
        let text = with_images(true).replace("file = ", "subset_px = 41\nstep_px = 7\nfile = ");
        let m = Manifest::parse(&text, Path::new("build.toml")).unwrap();
        assert_eq!(
            (m.correlate_params().subset_px, m.correlate_params().step_px),
            (41, 7)
        );
        assert_eq!(
            Manifest::parse(&m.to_toml(), Path::new("build.toml")).unwrap(),
            m
        );
    }

    #[test]
    fn image_sources_are_checked_with_the_place() {
        let err = |text: &str| {
            Manifest::parse(text, Path::new("b/build.toml"))
                .unwrap_err()
                .to_string()
        };
        // A state from a point cloud and an image at once (line 30: fused_left).
        let mixed = with_images(false).replace(
            "fused = \"layers/{layer:04}-fused.csv\"",
            "fused = \"layers/{layer:04}-fused.csv\"\nfused_left = \"images/{layer:04}-fused_0.tif\"",
        );
        let e = err(&mixed);
        assert!(e.starts_with("b/build.toml:30:1: "), "{e}");
        assert!(
            e.contains("files.fused (a surface file) and files.fused_left"),
            "{e}"
        );
        // Images but no calibration file: the [calibration] table is named.
        let e = err(&with_images(true).replace("file = \"cal.xml\"\n", ""));
        assert!(e.starts_with("b/build.toml:14:1: "), "{e}");
        assert!(e.contains("need the cameras' stereo calibration"), "{e}");
        // Half a pair.
        let e = err(
            &with_images(true).replace("fused_right = \"images/{layer:04}-fused_1.tif\"\n", "")
        );
        assert!(
            e.contains("files.fused_left needs files.fused_right"),
            "{e}"
        );
        // Neither source.
        let e = err(&SAMPLE.replace("fused = \"layers/{layer:04}-fused.csv\"\n", ""));
        assert!(e.starts_with("b/build.toml:25:1: "), "{e}");
        assert!(e.contains("missing files.fused"), "{e}");
        // A calibration outside the build, a per-layer calibration, a subset that cannot work.
        let e = err(&with_images(true).replace("\"cal.xml\"", "\"../cal.xml\""));
        assert!(e.contains("calibration.file = \"../cal.xml\": '..'"), "{e}");
        let e = err(&with_images(true).replace("\"cal.xml\"", "\"cal-{layer}.xml\""));
        assert!(e.contains("not a per-layer pattern"), "{e}");
        let e = err(&with_images(true).replace("file = ", "subset_px = 30\nfile = "));
        assert!(e.starts_with("b/build.toml:19:1: "), "{e}");
        assert!(e.contains("odd number of pixels"), "{e}");
    }

    #[test]
    fn patterns_expand() {
        assert_eq!(expand_pattern("l/{layer:04}-u.csv", 7), "l/0007-u.csv");
        assert_eq!(expand_pattern("{layer}.tif", 12), "12.tif");
        assert_eq!(expand_pattern("plain.tif", 12), "plain.tif");
    }

    #[test]
    fn round_trips_through_toml() {
        let m = Manifest::parse(SAMPLE, Path::new("build.toml")).unwrap();
        let again = Manifest::parse(&m.to_toml(), Path::new("build.toml")).unwrap();
        assert_eq!(m, again);
    }
}
