//! What a layer's record keeps about its stereo front end when it was correlated from
//! camera images: per state the correlation's matched and failed points and median
//! sigma, and the calibration's geometry. Ingest writes these into the record's
//! provenance (`files.<state>.correlation`, `files.calibration.cameras`), which the
//! store writes last, after the layer's chunks; layers read from point clouds, and
//! stores written before these fields, have none of them, so nothing else changes.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use stereoct_stereo::camera::StereoPair;

use crate::manifest::State;
use crate::uncertainty::StereoSetup;

/// How one stereo pair matched (`stereoct correlate`'s summary).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairMatch {
    pub subset_px: usize,
    pub step_px: usize,
    /// Lattice columns and rows.
    pub lattice: [usize; 2],
    pub matched: usize,
    /// Points written with sigma -1.
    pub failed: usize,
    pub seeds: usize,
    /// Median sigma of the matched points, px (null when none matched).
    pub median_sigma_px: Option<f64>,
    /// `correlation.roi` of the manifest, when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub roi: Option<[usize; 4]>,
    /// The `correlation.mask` file's record (file, bytes, sha256), when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<Value>,
    /// Lattice points outside the ROI or mask, when either is given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub masked: Option<usize>,
    /// With feature-informed subsets: the settings, the smallest, median and largest
    /// subset side of the matched points, and how many were clipped to their region.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub informed: Option<Value>,
}

/// The calibration's geometry, as the uncertainty model needs it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraGeometry {
    /// Distance between the camera centres, mm.
    pub baseline_mm: f64,
    /// Angle between the optical axes, degrees.
    pub camera_angle_deg: f64,
    /// Each camera's mean of fx and fy, px.
    pub focal_length_px: [f64; 2],
    /// Mean distance of the camera centres from the middle of the region on Z = 0, mm.
    pub working_distance_mm: f64,
    /// The calibration's reprojection error, when the file gives it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reprojection_error_px: Option<f64>,
}

impl CameraGeometry {
    /// The geometry of `pair` looking at `centre_mm` (world X, Y on Z = 0).
    pub fn of(pair: &StereoPair, centre_mm: [f64; 2]) -> CameraGeometry {
        let centre = nalgebra::Vector3::new(centre_mm[0], centre_mm[1], 0.0);
        let [l, r] = &pair.cameras;
        let focal = |c: &stereoct_stereo::camera::Camera| (c.intrinsics.fx + c.intrinsics.fy) / 2.0;
        CameraGeometry {
            baseline_mm: pair.baseline_mm(),
            camera_angle_deg: pair.camera_angle_deg(),
            focal_length_px: [focal(l), focal(r)],
            working_distance_mm: ((l.centre() - centre).norm() + (r.centre() - centre).norm())
                / 2.0,
            reprojection_error_px: pair.reprojection_error_px,
        }
    }

    /// The set-up of the uncertainty model: this geometry with its reprojection error, or
    /// `fallback_reprojection_px` (the manifest's) when the file gives none.
    pub fn setup(&self, fallback_reprojection_px: f64, interpolation_error_px: f64) -> StereoSetup {
        StereoSetup {
            working_distance_mm: self.working_distance_mm,
            baseline_mm: self.baseline_mm,
            focal_length_px: (self.focal_length_px[0] + self.focal_length_px[1]) / 2.0,
            reprojection_error_px: self
                .reprojection_error_px
                .unwrap_or(fallback_reprojection_px),
            interpolation_error_px,
        }
    }
}

/// The calibration a layer was correlated with.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerCalibration {
    /// The file as the manifest names it, and its sha256.
    pub file: String,
    pub sha256: String,
    /// Absent in layers written before the geometry was recorded.
    pub cameras: Option<CameraGeometry>,
}

/// A layer's stereo front end, from its record's provenance.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerMatching {
    pub calibration: Option<LayerCalibration>,
    /// The states correlated from images, unfused first.
    pub pairs: Vec<(State, PairMatch)>,
}

impl LayerMatching {
    /// What `provenance` (a layer record's) says; `None` for a layer of point clouds or
    /// height maps.
    pub fn from_provenance(provenance: &Value) -> Option<LayerMatching> {
        let files = provenance.get("files")?;
        let pairs: Vec<(State, PairMatch)> = State::BOTH
            .iter()
            .filter_map(|&s| {
                let c = files.get(s.name())?.get("correlation")?;
                Some((s, serde_json::from_value(c.clone()).ok()?))
            })
            .collect();
        if pairs.is_empty() {
            return None;
        }
        let calibration = files.get("calibration").map(|c| LayerCalibration {
            file: c["file"].as_str().unwrap_or_default().to_string(),
            sha256: c["sha256"].as_str().unwrap_or_default().to_string(),
            cameras: c
                .get("cameras")
                .and_then(|v| serde_json::from_value(v.clone()).ok()),
        });
        Some(LayerMatching { calibration, pairs })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn reads_back_what_ingest_writes_and_nothing_from_point_clouds() {
        let m = PairMatch {
            subset_px: 29,
            step_px: 5,
            lattice: [10, 8],
            matched: 75,
            failed: 5,
            seeds: 9,
            median_sigma_px: Some(0.012),
            roi: None,
            mask: None,
            masked: None,
            informed: None,
        };
        let pair = StereoPair::looking_down(11328.0, [640, 480], 600.0, 676.0, Default::default());
        let cams = CameraGeometry::of(&pair, [0.0, 0.0]);
        assert!((cams.working_distance_mm - 600.0).abs() < 1e-9);
        assert!((cams.baseline_mm - 676.0).abs() < 1e-9);
        // Both aimed at the origin from 600 mm, 676 mm apart: 2 asin(338 / 600).
        let angle = 2.0 * (338.0f64 / 600.0).asin().to_degrees();
        assert!((cams.camera_angle_deg - angle).abs() < 1e-9);
        let prov = json!({"files": {
            "unfused": {"points": {}},
            "fused": {"correlation": m},
            "calibration": {"file": "cal.xml", "sha256": "ab", "cameras": cams},
        }});
        let got = LayerMatching::from_provenance(&prov).expect("an image layer");
        assert_eq!(got.pairs, vec![(State::Fused, m)]);
        let cal = got.calibration.expect("calibration");
        assert_eq!((cal.file.as_str(), cal.cameras), ("cal.xml", Some(cams)));
        let points = json!({"files": {"unfused": {"points": {}}, "fused": {"points": {}}}});
        assert_eq!(LayerMatching::from_provenance(&points), None);
        assert_eq!(LayerMatching::from_provenance(&json!(null)), None);
    }
}
